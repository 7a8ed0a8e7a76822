"""What the policy server adds to a request: loopback round trip against the in-process call.

    PYTHONPATH=$PWD python benchmarks/serve_latency.py --config configs/tiny.py
    PYTHONPATH=$PWD python benchmarks/serve_latency.py --config configs/fis7b.py --requests 200

What is timed, request by request, alternating between the two paths so that both see the same
load on a shared machine:

- ``in-process``: ``Session.handle(obs)``, the server's own code without the network: key map,
  validation, the jitted policy step, the actions back on the host (what a user's own Python
  process would run).
- ``loopback``: the same observation through ``ws://127.0.0.1`` with openpi-client's
  ``WebsocketClientPolicy.infer`` (fisjax.protocol.Client without openpi-client): msgpack-numpy
  packing both ways, the websocket frames, the server thread.
- ``added``: per loopback request, its round trip less the policy time the server measured
  inside it (``policy_timing.infer_ms``: the same ``Session`` code the in-process path runs),
  i.e. what the wire adds, paired request by request. The difference of the two paths' medians
  is also shown, but on a loaded machine the policy's own spread swamps it.

The server runs in a thread of this process (its own session: latent and keys of its own). With
``--ratio 2`` every other request refreshes System 2; the rows split the requests by the
``system2`` flag of their reply. Random params of the config's shapes and synthetic statistics.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fisjax  # isort: skip  (XLA flags before JAX starts)

import json
import threading
import time

import jax
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags
from synthetic import synthetic_stats  # benchmarks/, the script's own folder

_CONFIG = config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file.")
_REQUESTS = flags.DEFINE_integer("requests", 400, "Timed requests per path.")
_WARMUP = flags.DEFINE_integer("warmup", 10, "Untimed requests per path first.")
_RATIO = flags.DEFINE_integer("ratio", 2, "Requests per System 2 refresh.")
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


def main(argv):
  del argv
  logging.set_verbosity(logging.WARNING)
  from fisjax import protocol, serve
  from fisjax.inference import policy as policy_lib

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
  try:
    from openpi_client import websocket_client_policy
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=box["port"])
    client_name = "openpi_client.WebsocketClientPolicy"
  except ImportError:
    client = protocol.Client(f"ws://127.0.0.1:{box['port']}")
    client_name = "fisjax.protocol.Client"
  session = serve.Session(box["server"])
  obs = wire_obs(m)
  times = {(p, k): [] for p in ("in-process", "loopback", "added") for k in (True, False)}
  pack_ms, server_ms = [], []
  pause = _PAUSE.value / 1e3
  for i in range(_WARMUP.value + _REQUESTS.value):
    time.sleep(pause)
    t0 = time.perf_counter()
    local = session.handle(obs)
    dt_local = time.perf_counter() - t0
    time.sleep(pause)
    t1 = time.perf_counter()
    remote = client.infer(obs)
    t2 = time.perf_counter()
    protocol.unpackb(protocol.packb(obs))
    t3 = time.perf_counter()
    if i < _WARMUP.value:
      continue
    assert local["system2"] == remote["system2"], (local["system2"], remote["system2"])
    times[("in-process", local["system2"])].append(dt_local * 1e3)
    times[("loopback", remote["system2"])].append((t2 - t1) * 1e3)
    times[("added", remote["system2"])].append((t2 - t1) * 1e3
                                               - remote["policy_timing"]["infer_ms"])
    pack_ms.append((t3 - t2) * 1e3)
    server_ms.append(remote["server_timing"]["infer_ms"] - remote["policy_timing"]["infer_ms"])
  stop.set()
  thread.join(timeout=60)
  rows = {}
  for kind in (False, True):
    name = "System 2 refresh" if kind else "System 1 only"
    a, b = _stats(times[("in-process", kind)]), _stats(times[("loopback", kind)])
    rows[name] = {"in_process": a, "loopback": b, "added": _stats(times[("added", kind)]),
                  "difference_of_medians_ms": round(b["median_ms"] - a["median_ms"], 3)}
  message_kb = len(protocol.packb(obs)) / 1024
  result = {**fisjax.utils.run_info(), "client": client_name, "ratio": _RATIO.value,
            "message_kb": round(message_kb, 1), "pack_unpack_obs": _stats(pack_ms),
            "server_side_outside_policy": _stats(server_ms),
            "params": fisjax.count_params(params), "rows": rows}
  print(json.dumps(result, indent=1))
  print("| request | in-process median / p99 (ms) | loopback median / p99 (ms) | "
        "added by the server, median / p99 (ms) | difference of medians (ms) |")
  print("|---|---|---|---|---|")
  for name, r in rows.items():
    a, b, c = r["in_process"], r["loopback"], r["added"]
    print(f"| {name} (n={a['n']}) | {a['median_ms']} / {a['p99_ms']} | {b['median_ms']} / "
          f"{b['p99_ms']} | {c['median_ms']} / {c['p99_ms']} | "
          f"{r['difference_of_medians_ms']} |")


if __name__ == "__main__":
  app.run(main)
