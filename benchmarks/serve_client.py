"""The robot's side of benchmarks/serve_latency.py: a policy client in a process of its own.

    python benchmarks/serve_client.py OBS_FILE PORT [PORT ...]

Connects to each port on 127.0.0.1 with openpi-client's ``WebsocketClientPolicy`` (without
openpi-client: fisjax.protocol.Client), reads the observation (msgpack-numpy) from OBS_FILE,
then per line of stdin holding a port's index: sleeps the pause, sends the observation, waits
for the answer, and prints one JSON line (``rt_ms``: the round trip, ``policy_ms`` and
``server_ms``: the reply's ``policy_timing`` / ``server_timing`` ``infer_ms``, ``system2``).
The pause (``--pause_ms`` of the benchmark) is the second argument of each line.
"""

from __future__ import annotations

import json
import sys
import time


def connect(port: int):
  """A client of the server at 127.0.0.1:port, and its name."""
  try:
    from openpi_client import websocket_client_policy
  except ImportError:
    from fisjax import protocol

    return protocol.Client(f"ws://127.0.0.1:{port}"), "fisjax.protocol.Client"
  return (websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port),
          "openpi_client.WebsocketClientPolicy")


def request(client, obs, pause_s: float) -> dict:
  """One timed request after ``pause_s`` idle seconds (a control period's rest)."""
  time.sleep(pause_s)
  t0 = time.perf_counter()
  reply = client.infer(obs)
  rt = (time.perf_counter() - t0) * 1e3
  return {"rt_ms": rt, "policy_ms": reply.get("policy_timing", {}).get("infer_ms", 0.0),
          "server_ms": reply.get("server_timing", {}).get("infer_ms", 0.0),
          "system2": bool(reply.get("system2", False))}


def unpack(data: bytes):
  try:
    from openpi_client import msgpack_numpy
  except ImportError:
    from fisjax import protocol

    return protocol.unpackb(data)
  return msgpack_numpy.unpackb(data)


def main(argv) -> int:
  with open(argv[1], "rb") as f:
    obs = unpack(f.read())
  clients = [connect(int(p)) for p in argv[2:]]
  print(json.dumps({"client": clients[0][1]}), flush=True)
  for line in sys.stdin:
    j, pause_ms = line.split()
    print(json.dumps(request(clients[int(j)][0], obs, float(pause_ms) / 1e3)), flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv))
