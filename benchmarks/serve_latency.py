"""What the policy server adds to a request: loopback round trip against the in-process call.

    PYTHONPATH=$PWD python benchmarks/serve_latency.py --config configs/tiny.py --requests 200
    PYTHONPATH=$PWD python benchmarks/serve_latency.py --config configs/fis7b.py --requests 200

The client runs in a process of its own (benchmarks/serve_client.py, openpi-client's
``WebsocketClientPolicy``), as a robot's does: a client thread in the server's process would
share its GIL and cores (``--same_process`` measures that, the setup before 2026-12-21). What
is timed, request by request, rotating through the paths so that all see the same load on a
shared machine, each call after ``--pause_ms`` idle:

- ``in-process``: ``Session.handle(obs)`` in the server's process: key map, validation, the
  jitted policy step, the actions back on the host (what a user's own Python process runs).
- ``fisjax.serve``: the same observation through ``ws://127.0.0.1`` to the server
  (fisjax.serve.transport: each connection read and answered by one thread).
- ``websockets.sync``: the same ``PolicyServer.handle`` behind ``websockets.sync.server`` (the
  server before 2026-12-21: a reader thread per connection hands each message to the handler).
- ``fisjax.serve, obs not read``: fisjax's transport whose handler runs the same policy call
  on the observation decoded beforehand (the message is received, not decoded nor checked):
  the transport with the policy's after-effects (on a CPU, XLA's threads still busy while the
  reply goes out), without fisjax's protocol work.
- ``echo``: a bare server that answers every message with a reply of the real reply's bytes,
  behind each of the two transports: the floor of the wire, the websocket library and the
  client (packing the observation and unpacking the reply included) without any policy.

``added`` is, per request, the round trip less the policy time the server measured inside it
(``policy_timing.infer_ms``: the same ``Session`` code the in-process path runs); for the echo
rows the round trip itself. With ``--ratio 2`` every other request refreshes System 2; the rows
split the requests by the ``system2`` flag of their reply. Random params of the config's shapes
and synthetic statistics.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # isort: skip  (XLA flags before JAX starts)

import json
import subprocess
import tempfile
import threading
import time

import jax
import numpy as np
import tqdm
from absl import app, flags, logging
from ml_collections import config_flags
from synthetic import synthetic_stats  # benchmarks/, the script's own folder

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_REQUESTS = flags.DEFINE_integer("requests", 400, "Timed requests per path.")
_WARMUP = flags.DEFINE_integer("warmup", 10, "Untimed requests per path first.")
_RATIO = flags.DEFINE_integer("ratio", 2, "Requests per System 2 refresh.")
_SAME_PROCESS = flags.DEFINE_bool("same_process", False, "The client in a thread of the server's "
                                   "process (shares its GIL and cores) instead of its own.")
_PAUSE = flags.DEFINE_float("pause_ms", 20.0, "Idle time before each timed call (a control "
                            "period's rest; XLA's CPU threads spin a while after a call).")


def wire_obs(model, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  s = model.image_size
  obs = {f"images/{c}": rng.integers(0, 256, (s, s, 3), np.uint8) for c in model.cameras}
  obs["point_cloud"] = rng.uniform(-0.5, 0.5, (model.pointcloud.num_points, 3)).astype(np.float32)
  obs["state"] = rng.uniform(0.0, 0.5, (model.state_dim,)).astype(np.float32)
  obs["prompt"] = "close the box"
  return obs


def _stats(ms) -> dict:
  ms = np.asarray(ms)
  return {"n": int(ms.size), "median_ms": round(float(np.median(ms)), 3),
          "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def _echo(reply: bytes):
  """A handler answering every message with ``reply`` (metadata first, as the client expects)."""
  from fisjax import protocol

  def handle(ws):
    ws.send(protocol.packb({"server": "echo"}))
    try:
      while True:
        ws.recv()
        ws.send(reply)
    except Exception:  # the client went away
      pass
  return handle


def _policy_only(server, obs):
  """A handler that runs the policy on ``obs`` (decoded beforehand) for every message, without
  reading it: the server less the observation's decoding and checks."""
  from fisjax import protocol, serve

  def handle(ws):
    session = serve.Session(server)
    ws.send(protocol.packb(server.metadata))
    try:
      while True:
        ws.recv()
        t0 = time.perf_counter()
        reply = session.handle(obs)
        reply["server_timing"] = {"infer_ms": (time.perf_counter() - t0) * 1e3}
        ws.send(protocol.packb(reply))
    except Exception:  # the client went away
      pass
  return handle


def _listen(make, handler):
  """Serves ``handler`` on a free port of 127.0.0.1 in a thread; the server and its port."""
  server = make(handler)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  return server, server.socket.getsockname()[1]


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from websockets.sync import server as ws_server

  from fisjax import protocol, serve
  from fisjax.inference import policy as policy_lib
  from fisjax.serve import transport

  config = _CONFIG.value
  m = config.model
  params = fisjax.init_params(config, jax.random.PRNGKey(0))
  policy_fn = policy_lib.make_policy_fn(config, synthetic_stats(m))
  policy = policy_lib.Policy(params=params, config=config, norm_stats=synthetic_stats(m), step=0,
                             path="(random params)")
  box, stop = {}, threading.Event()
  thread = threading.Thread(target=serve.serve, args=(policy,), daemon=True, kwargs=dict(
      port=0, slow_fast_ratio=_RATIO.value, policy_fn=policy_fn, stop=stop,
      ready=lambda srv, addr: box.update(server=srv, port=addr[1]), log=lambda *_: None))
  thread.start()
  while "port" not in box:
    if not thread.is_alive():
      raise SystemExit("the server did not start")
    time.sleep(0.2)
  session = serve.Session(box["server"])
  obs = wire_obs(m)
  reply = protocol.packb({**serve.Session(box["server"]).handle(obs),
                          "server_timing": {"infer_ms": 1.0, "prev_total_ms": 1.0}})
  size = 64 * 2**20
  sync = lambda h: ws_server.serve(h, "127.0.0.1", 0, compression=None, max_size=size)
  own = lambda h: transport.Server(h, "127.0.0.1", 0, max_size=size)
  servers = [_listen(sync, box["server"].handle), _listen(own, _policy_only(box["server"], obs)),
             _listen(sync, _echo(reply)), _listen(own, _echo(reply))]
  paths = ("in-process", "fisjax.serve", "websockets.sync", "fisjax.serve, obs not read",
           "echo websockets.sync", "echo fisjax.serve")
  policy_paths = paths[1:4]
  ports = [box["port"]] + [port for _, port in servers]
  obs_file = tempfile.NamedTemporaryFile(suffix=".msgpack", delete=False)
  obs_file.write(protocol.packb(obs))
  obs_file.close()
  here = os.path.dirname(os.path.abspath(__file__))
  if _SAME_PROCESS.value:
    sys.path.insert(0, here)
    import serve_client

    clients = [serve_client.connect(p) for p in ports]
    client_name = clients[0][1] + " (a thread of the server's process)"
    remote = lambda j: serve_client.request(clients[j][0], obs, _PAUSE.value / 1e3)
  else:
    child = subprocess.Popen([sys.executable, os.path.join(here, "serve_client.py"),
                              obs_file.name, *map(str, ports)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env={**os.environ,
                                                                     "JAX_PLATFORMS": "cpu"})
    client_name = json.loads(child.stdout.readline())["client"] + " (a process of its own)"

    def remote(j):
      child.stdin.write(f"{j} {_PAUSE.value}\n")
      child.stdin.flush()
      return json.loads(child.stdout.readline())
  times = {}  # (path, system2) -> [(round trip, added)]
  pack_ms, server_ms = [], []
  pause = _PAUSE.value / 1e3
  for i in tqdm.trange(_WARMUP.value + _REQUESTS.value, desc="requests", leave=False):
    got = {}
    for k in range(len(paths)):  # rotated: no path always follows the policy's call
      j = (i + k) % len(paths)
      if j == 0:
        time.sleep(pause)
        t0 = time.perf_counter()
        local = session.handle(obs)
        dt = (time.perf_counter() - t0) * 1e3
        got[paths[0]] = (local["system2"], dt, None)
      else:
        r = remote(j - 1)
        policy = paths[j] in policy_paths
        got[paths[j]] = (r["system2"] if policy else None, r["rt_ms"],
                         r["rt_ms"] - (r["policy_ms"] if policy else 0.0))
        if j == 1:
          server_ms.append(r["server_ms"] - r["policy_ms"])
    t0 = time.perf_counter()
    protocol.unpackb(protocol.packb(obs))
    pack_ms.append((time.perf_counter() - t0) * 1e3)
    if i < _WARMUP.value:
      pack_ms.pop()
      if server_ms:
        server_ms.pop()
      continue
    s2 = got[paths[0]][0]
    for name in policy_paths:
      assert got[name][0] == s2, (name, got[name][0], s2)
    for name, (_, rt, added) in got.items():
      key = (name, None if name.startswith("echo") else s2)
      times.setdefault(key, []).append((rt, added))
  stop.set()
  thread.join(timeout=60)
  if not _SAME_PROCESS.value:
    child.stdin.close()
    child.wait(timeout=60)
  os.unlink(obs_file.name)
  for server, _ in servers:
    server.shutdown()
  rows = {}
  for (name, s2), ts in times.items():
    kind = "" if s2 is None else (", System 2 refresh" if s2 else ", System 1 only")
    rt = _stats([t for t, _ in ts])
    rows[name + kind] = {"round_trip": rt, "added": None if name == "in-process" else
                         _stats([a for _, a in ts])}
  message_kb = len(protocol.packb(obs)) / 1024
  result = {**fisjax.utils.run_info(), "client": client_name, "ratio": _RATIO.value,
            "pause_ms": _PAUSE.value, "message_kb": round(message_kb, 1),
            "reply_kb": round(len(reply) / 1024, 2), "pack_unpack_obs": _stats(pack_ms),
            "server_side_outside_policy": _stats(server_ms),
            "params": fisjax.count_params(params), "rows": rows}
  print(json.dumps(result, indent=1))
  print("| path, request | round trip median / p99 (ms) | added median / p99 (ms) |")
  print("|---|---|---|")
  order = [f"{p}{k}" for k in (", System 1 only", ", System 2 refresh") for p in paths[:4]]
  for name in order + list(paths[4:]):
    r = rows[name]
    a, c = r["round_trip"], r["added"]
    added = "" if c is None else f"{c['median_ms']} / {c['p99_ms']}"
    print(f"| {name} (n={a['n']}) | {a['median_ms']} / {a['p99_ms']} | {added} |")


if __name__ == "__main__":
  app.run(main)
