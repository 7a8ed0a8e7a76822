"""The policy server's websocket transport: each connection read, handled and answered in one
thread.

websockets' own sync server (``websockets.sync.server``) reads every connection in a thread of
its own and hands each message to the handler's thread through a condition variable: one more
thread wake-up and GIL hand-off per request. Here the handler's thread reads its socket itself
through websockets' sans-I/O protocol (``websockets.server.ServerProtocol``: the same
handshake, framing, size limit, ping/pong and close handshake), so a request wakes one server
thread, not two: 0.1 ms less added per request on the development machine (1.25 against 1.37
ms median, benchmarks/serve_latency.py, docs/benchmarks.md). The wire is unchanged: any
websocket client (openpi-client's ``WebsocketClientPolicy``) talks to it. Pings are answered
when the thread next reads, i.e. between requests: a single request longer than the client's
ping timeout (openpi-client: 20 s) would lose the connection.

A connection (:class:`Connection`) has the interface of websockets' ``ServerConnection`` that
the handler uses: ``recv()`` (bytes for a binary message, str for a text one), ``send(bytes |
str)``, both raising ``websockets.exceptions.ConnectionClosed`` once the connection is closed.
"""

from __future__ import annotations

import collections
import logging
import selectors
import socket
import threading
import time

from websockets import exceptions as ws_exceptions
from websockets.frames import CloseCode, Opcode
from websockets.http11 import Request
from websockets.protocol import CLOSED, OPEN
from websockets.server import ServerProtocol

#: Bytes asked of the socket per read (a 160 KB observation arrives in 1-3 reads).
RECV_BUFSIZE = 1 << 18

_log = logging.getLogger("fisjax.serve")


class Connection:
  """One client's websocket, served by the thread that reads it.

  Args:
    sock: the accepted TCP socket.
    max_size: a larger message is refused from its frame header (close code 1009), unread.
    ping_interval: seconds without a message before a ping; a client that then stays silent
      as long again is dropped (a dead network: no TCP reset ever comes).
    close_timeout: seconds to wait for the client's side of the closing handshake.
  """

  def __init__(self, sock: socket.socket, *, max_size: int | None, ping_interval: float = 20.0,
               close_timeout: float = 5.0):
    self.sock = sock
    self.protocol = ServerProtocol(max_size=max_size)  # no extensions: no compression
    self.ping_interval, self.close_timeout = ping_interval, close_timeout
    self.request: Request | None = None
    self._messages: collections.deque = collections.deque()
    self._fragments: list[bytes] = []
    self._text = False
    self._pinged = False
    self._closed = self._eof = False
    # The protocol and the socket's writes: shutdown() closes from another thread.
    self._lock = threading.Lock()

  # --- the opening handshake ----------------------------------------------------------------------

  def handshake(self, timeout: float, reject: bool = False) -> bool:
    """Reads the HTTP upgrade request and answers it; True once the websocket is open.

    Args:
      timeout: seconds the client has to send its request.
      reject: answer 503 (the server is shutting down).
    """
    deadline = time.monotonic() + timeout
    while self.request is None:
      remaining = deadline - time.monotonic()
      if remaining <= 0:
        return False
      self.sock.settimeout(remaining)
      try:
        data = self.sock.recv(RECV_BUFSIZE)
      except OSError:
        return False
      if not self._receive(data):
        return False
    with self._lock:
      if reject:
        response = self.protocol.reject(503, "Server is shutting down.\n")
      else:
        response = self.protocol.accept(self.request)
      self.protocol.send_response(response)
      self._flush()
    return self.protocol.state is OPEN

  # --- messages -----------------------------------------------------------------------------------

  def recv(self) -> bytes | str:
    """The next message (bytes: a binary frame, str: a text frame).

    Raises:
      ConnectionClosed: the client closed, the connection broke or failed (e.g. 1009).
    """
    while not self._messages:
      if self.protocol.state is not OPEN or self._eof:
        raise self._closed_exc()
      self.sock.settimeout(self.ping_interval)
      try:
        data = self.sock.recv(RECV_BUFSIZE)
      except TimeoutError:
        if self._pinged:  # silent for two intervals: the client is gone
          self.close(CloseCode.INTERNAL_ERROR, "keepalive ping timeout")
          raise self._closed_exc() from None
        with self._lock:
          if self.protocol.state is OPEN:
            self.protocol.send_ping(b"fisjax")
            self._flush()
        self._pinged = True
        continue
      except OSError:
        data = b""
      self._pinged = False
      self._receive(data)
    return self._messages.popleft()

  def send(self, message: bytes | str) -> None:
    """Sends one message (a binary frame for bytes, a text frame for str).

    Raises:
      ConnectionClosed: the connection is closed or broke.
    """
    with self._lock:
      if self.protocol.state is not OPEN:
        raise self._closed_exc()
      if isinstance(message, str):
        self.protocol.send_text(message.encode())
      else:
        self.protocol.send_binary(message)
      self._flush()
    if self.protocol.state is not OPEN:
      raise self._closed_exc()

  def close(self, code: int = CloseCode.NORMAL_CLOSURE, reason: str = "") -> None:
    """The connection's own thread: the closing handshake (if still open), the client's side of
    it awaited at most ``close_timeout``, the socket closed; idempotent."""
    if self._closed:
      return
    self.send_close(code, reason)
    deadline = time.monotonic() + self.close_timeout
    try:
      while not self._eof and (remaining := deadline - time.monotonic()) > 0:
        self.sock.settimeout(remaining)
        self._receive(self.sock.recv(RECV_BUFSIZE))
    except OSError:
      pass
    finally:
      with self._lock:
        self._closed = True
        self.sock.close()

  def send_close(self, code: int = CloseCode.GOING_AWAY, reason: str = "") -> None:
    """Starts the closing handshake; safe from any thread (the server's shutdown)."""
    with self._lock:
      if self.protocol.state is OPEN and not self._closed:
        self.protocol.send_close(code, reason)
        self._flush()

  def abort(self) -> None:
    """Wakes the connection's thread from a read with the end of data (any thread)."""
    try:
      self.sock.shutdown(socket.SHUT_RDWR)
    except OSError:
      pass

  # --- the protocol -------------------------------------------------------------------------------

  def _receive(self, data: bytes) -> bool:
    """Feeds ``data`` (b"": the client's EOF) to the protocol and files its events; False on EOF."""
    with self._lock:
      if self._closed or self._eof:
        return False
      if data:
        self.protocol.receive_data(data)
      else:
        self._eof = True
        self.protocol.receive_eof()
      events = self.protocol.events_received()
      self._flush()  # pongs, the close handshake's answer, a refusal (1009)
    for event in events:
      if isinstance(event, Request):
        self.request = event
      elif event.opcode in (Opcode.TEXT, Opcode.BINARY, Opcode.CONT):
        if event.opcode is not Opcode.CONT:
          self._text, self._fragments = event.opcode is Opcode.TEXT, []
        self._fragments.append(event.data)
        if event.fin:
          message = b"".join(self._fragments) if len(self._fragments) > 1 else self._fragments[0]
          self._fragments = []
          try:
            self._messages.append(bytes(message).decode() if self._text else bytes(message))
          except UnicodeDecodeError:  # as websockets' own connections: fail with 1007
            with self._lock:
              self.protocol.fail(CloseCode.INVALID_DATA, "invalid UTF-8 in a text frame")
              self._flush()
            break
    return bool(data)

  def _flush(self) -> None:
    """Writes what the protocol has to send (lock held); the empty chunk is the end of data."""
    for chunk in self.protocol.data_to_send():
      try:
        if chunk:
          self.sock.sendall(chunk)
        else:
          self.sock.shutdown(socket.SHUT_WR)
      except OSError:  # the client is gone: the next read says so
        break

  def _closed_exc(self) -> ws_exceptions.ConnectionClosed:
    # websockets knows the close's exception only once CLOSED (a client gone mid-close: CLOSING).
    exc = self.protocol.close_exc if self.protocol.state is CLOSED else None
    if isinstance(exc, ws_exceptions.ConnectionClosed):
      return exc
    p = self.protocol
    return ws_exceptions.ConnectionClosedError(
        p.close_rcvd, p.close_sent,
        p.close_rcvd_then_sent if p.close_rcvd and p.close_sent else None)


class Server:
  """Accepts websocket connections and serves each in its own thread with ``handler(conn)``.

  ``serve_forever()`` in one thread, ``shutdown()`` from another: no new connections, open ones
  closed with 1001 (going away), handlers waited for.

  Args:
    handler: called with each open :class:`Connection`; the connection is closed after it.
    host, port: where to listen (port 0: any free port).
    max_size: see :class:`Connection`.
    open_timeout: seconds a client has to complete the opening handshake.
  """

  def __init__(self, handler, host: str, port: int, *, max_size: int | None,
               open_timeout: float = 10.0, **connection_options):
    self.handler = handler
    self.max_size, self.open_timeout = max_size, open_timeout
    self.connection_options = connection_options
    self.socket = socket.create_server((host, port))
    self._wake_r, self._wake_w = socket.socketpair()
    self._lock = threading.Lock()
    self._connections: set[Connection] = set()
    self._threads: set[threading.Thread] = set()
    self._closing = False

  def serve_forever(self) -> None:
    poller = selectors.DefaultSelector()
    poller.register(self._wake_r, selectors.EVENT_READ)
    poller.register(self.socket, selectors.EVENT_READ)
    try:
      while True:
        events = poller.select()
        if any(key.fileobj is self._wake_r for key, _ in events):
          break
        try:
          sock, _ = self.socket.accept()
        except OSError:
          break
        thread = threading.Thread(target=self._serve, args=(sock,), daemon=True,
                                  name="fisjax-serve-connection")
        with self._lock:
          self._threads.add(thread)
        thread.start()
    finally:
      poller.close()
      self._wake_r.close()
      self._wake_w.close()

  def _serve(self, sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, True)
    conn = Connection(sock, max_size=self.max_size, **self.connection_options)
    try:
      with self._lock:
        self._connections.add(conn)
        closing = self._closing
      if conn.handshake(self.open_timeout, reject=closing):
        if self._closing:  # shutdown began during the handshake: going away, as the others
          conn.send_close(CloseCode.GOING_AWAY)
        else:
          self.handler(conn)
    except ws_exceptions.ConnectionClosed:
      pass  # the client went away while the handler read or wrote
    except Exception:  # the handler's own errors are its business; never kill the server
      _log.exception("fisjax.serve: a connection failed")
    finally:
      conn.close()
      with self._lock:
        self._connections.discard(conn)
        self._threads.discard(threading.current_thread())

  def shutdown(self, timeout: float = 30.0) -> None:
    """Stops accepting, closes open connections with 1001, waits for their handlers."""
    with self._lock:
      self._closing = True
      connections, threads = list(self._connections), list(self._threads)
    try:
      self._wake_w.send(b"x")
    except OSError:
      pass
    self.socket.close()
    for conn in connections:
      conn.send_close(CloseCode.GOING_AWAY)
    deadline = time.monotonic() + timeout
    for thread in threads:  # the clients answer the close; a silent one is cut off
      thread.join(timeout=max(0.0, min(deadline, time.monotonic() + 2.0) - time.monotonic()))
      if thread.is_alive():
        for conn in connections:
          conn.abort()
        thread.join(timeout=max(0.0, deadline - time.monotonic()))

