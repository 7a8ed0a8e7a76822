"""fisjax.serve.transport (one thread reads, handles and answers a connection) against the
websockets library's own client: what tests/test_serve.py's policy server does not exercise."""

from __future__ import annotations

import socket
import threading

import pytest
from websockets import exceptions as ws_exceptions
from websockets.sync import client as ws_client

from fisjax.serve import transport


def test_transport_frames_pings_and_shutdown():
  seen, finished = [], []

  def echo(conn):  # answers each message with its type and length
    try:
      while True:
        message = conn.recv()
        seen.append(message)
        conn.send(f"{type(message).__name__} {len(message)}")
    finally:
      finished.append(conn)

  server = transport.Server(echo, "127.0.0.1", 0, max_size=2**20)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  port = server.socket.getsockname()[1]
  with ws_client.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
    ws.send([b"a" * 70000, b"b" * 5, b"c"])  # one message in three frames
    assert ws.recv() == "bytes 70006"
    assert seen[-1] == b"a" * 70000 + b"b" * 5 + b"c"
    ws.send("héllo")
    assert ws.recv() == "str 5" and seen[-1] == "héllo"
    assert ws.ping().wait(10)  # answered by the reading thread's protocol
    # A plain HTTP request is refused; the server goes on serving.
    with socket.create_connection(("127.0.0.1", port), timeout=10) as plain:
      plain.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
      assert plain.recv(1024).split(b" ")[1].startswith(b"4")
    ws.send(b"x")
    assert ws.recv() == "bytes 1"
  with ws_client.connect(f"ws://127.0.0.1:{port}", compression=None) as bad:
    bad.send(b"\xff\xfe", text=True)  # a text frame that is not UTF-8: failed with 1007
    with pytest.raises(ws_exceptions.ConnectionClosed) as e:
      bad.recv(timeout=10)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1007
  with ws_client.connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
    ws.send(b"y")  # its handler is running (not still starting) when the shutdown comes
    assert ws.recv() == "bytes 1"
    server.shutdown(timeout=10)  # open connections are closed with 1001 (going away)
    with pytest.raises(ws_exceptions.ConnectionClosed) as e:
      ws.recv(timeout=10)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1001
  assert len(finished) == 3  # the three websocket clients' handlers ended; shutdown waited


def test_a_client_that_closes_and_keeps_its_socket_open_ends_the_handler_cleanly(caplog):
  """A close frame with the TCP connection left open (the protocol CLOSING, not CLOSED) ends
  ``recv`` with ConnectionClosed, as a clean close does, and nothing is logged as a failure."""
  from websockets.client import ClientProtocol
  from websockets.uri import parse_uri

  raised = []

  def handler(conn):
    try:
      conn.recv()
    except BaseException as e:  # what the server's handler sees
      raised.append(e)
      raise

  server = transport.Server(handler, "127.0.0.1", 0, max_size=2**20)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  port = server.socket.getsockname()[1]
  client = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}"))
  with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
    client.send_request(client.connect())
    for chunk in client.data_to_send():
      sock.sendall(chunk)
    while client.handshake_exc is None and not client.events_received():
      client.receive_data(sock.recv(65536))
      if client.state.name == "OPEN":
        break
    client.send_close(1000, "bye")
    for chunk in client.data_to_send():
      sock.sendall(chunk)
    sock.settimeout(10)
    assert sock.recv(65536)  # the server's close frame: the handler has seen the close
    for _ in range(100):
      if raised:
        break
      threading.Event().wait(0.05)
  server.shutdown(timeout=10)
  assert len(raised) == 1 and isinstance(raised[0], ws_exceptions.ConnectionClosed), raised
  assert not [r for r in caplog.records if r.levelname == "ERROR"], caplog.text
