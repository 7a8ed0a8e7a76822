"""The policy server (fisjax.serve) driven by the real openpi-client, and eval through it.

One server (the shared 2-step training run's policy, on CPU) serves the whole module. The
reference for its actions is the local control loop (fisjax.inference.runner.ControlLoop, the
evaluation's own code path built from policy_fn's pieces), stepped with the same keys.
"""

from __future__ import annotations

import base64
import os
import socket
import struct
import threading
import time

import _policy_fixtures as pfx
import flax.struct
import jax
import numpy as np
import pytest

from fisjax import protocol
from fisjax.eval import remote, rollout
from fisjax.inference import policy as policy_lib
from fisjax.inference.runner import ControlLoop

openpi = pytest.importorskip("openpi_client.websocket_client_policy")
PROMPT = "close the box"


@pytest.fixture(scope="module")
def served(trained_run):
  policy = policy_lib.load_policy(trained_run["workdir"])
  policy_fn = policy.policy_fn()
  from fisjax import serve

  box, stop = {}, threading.Event()
  thread = threading.Thread(target=serve.serve, args=(policy,), kwargs=dict(
      port=0, ready=lambda srv, addr: box.update(server=srv, port=addr[1]), stop=stop,
      max_message_mb=1.0, policy_fn=policy_fn, jit=pfx.fast_jit, log=lambda *_: None),
      daemon=True)
  thread.start()
  for _ in range(600):
    if "port" in box or not thread.is_alive():
      break
    time.sleep(0.5)
  assert "port" in box, "the server did not start"
  loop = ControlLoop(policy_fn)  # execute = H: one chunk per request, as the server answers
  yield {"policy": policy, "policy_fn": policy_fn, "server": box["server"], "port": box["port"],
         "url": f"ws://127.0.0.1:{box['port']}", "loop": loop,
         "step": pfx.fast_jit(loop.step)}
  stop.set()
  thread.join(timeout=60)


def _wire(obs, nested=False):
  """A pfx.robot_obs observation in the wire format (flat ``images/<camera>`` keys)."""
  out = {"state": obs["state"], "point_cloud": obs["point_cloud"], "prompt": PROMPT}
  if nested:
    out["images"] = dict(obs["images"])
  else:
    out.update({f"images/{c}": v for c, v in obs["images"].items()})
  return out


def _reference(served, observations, rng):
  """Chunks [R, H, A] of the local control loop on ``observations`` (one per chunk), and each
  request's key (the loop's carry key at that step)."""
  loop, pf, params = served["loop"], served["policy_fn"], served["policy"].params
  batch = [jax.tree.map(lambda x: np.asarray(x)[None], {**o, **pf.tokenize(PROMPT)})
           for o in observations]
  state = loop.init(params, batch[0], rng)
  chunks, keys = [], []
  for obs in batch:
    keys.append(np.asarray(state.rng))
    actions = []
    for _ in range(loop.horizon):  # the chunk's steps; only the first runs System 1
      state, action, _ = served["step"](params, state, obs)
      actions.append(np.asarray(action[0]))
    chunks.append(np.stack(actions))
  return np.stack(chunks), keys


def test_openpi_client_gets_the_local_loops_actions(served):
  mc = served["policy_fn"].model_config
  client = openpi.WebsocketClientPolicy(host="127.0.0.1", port=served["port"])
  meta = client.get_server_metadata()
  assert meta["server"] == "fisjax" and meta["action_chunk"] == mc.action_chunk == 2
  assert meta["slow_fast_ratio"] == mc.slow_fast_ratio
  assert meta["observation"]["images/front"] == f"[{mc.image_size}, {mc.image_size}, 3] uint8"
  n = mc.slow_fast_ratio
  observations = [pfx.robot_obs(mc, None, seed=s) for s in range(n + 1)]
  want, keys = _reference(served, observations, jax.random.PRNGKey(3))
  replies = [client.infer({**_wire(o, nested=i % 2 == 1), "rng": k})
             for i, (o, k) in enumerate(zip(observations, keys))]
  got = np.stack([r["actions"] for r in replies])
  assert got.shape == (n + 1, mc.action_chunk, mc.action_dim) and got.dtype == np.float32
  np.testing.assert_array_equal(got, want)
  # System 2 on request 0 and n; the latent of request 0 serves requests 1 .. n-1.
  assert [r["system2"] for r in replies] == [True] + [False] * (n - 1) + [True]
  assert [r["latent_age"] for r in replies] == list(range(n)) + [0]
  assert all(r["server_timing"]["infer_ms"] > 0 for r in replies)
  assert "prev_total_ms" in replies[1]["server_timing"]

  # Without "rng", request i of an episode takes key_i: key_0 = PRNGKey(seed), key_{i+1} =
  # split(key_i, 4)[0] (the loop's schedule with execute=1); a reset starts it again.
  keys = [jax.random.PRNGKey(3)]
  keys.append(jax.random.split(keys[0], 4)[0])
  runs = []
  for explicit in (False, True):
    r = client.infer({"reset": True, "seed": 3})
    assert r["reset"] and r["episode"] == 2 + explicit
    runs.append(np.stack([client.infer({**_wire(o), **({"rng": np.asarray(k)} if explicit else {})})
                          ["actions"] for o, k in zip(observations[:2], keys)]))
  np.testing.assert_array_equal(runs[0], runs[1])
  # A changed prompt refreshes the latent between System 2's turns.
  r = client.infer({**_wire(observations[2]), "prompt": "open the drawer"})
  assert r["system2"] and r["latent_age"] == 0 and r["step"] == 2


def test_bad_messages_are_answered_and_the_connection_stays_usable(served):
  mc = served["policy_fn"].model_config
  s = mc.image_size
  client = openpi.WebsocketClientPolicy(host="127.0.0.1", port=served["port"])
  good = _wire(pfx.robot_obs(mc, None, seed=1))
  no_state = {k: v for k, v in good.items() if k != "state"}
  nan_state = {**good, "state": np.full(mc.state_dim, np.nan, np.float32)}
  cases = [
      (no_state, "obs['state']: missing, expected [7] float32"),
      ({**good, "images/front": np.zeros((8, 8, 3), np.uint8)},
       f"obs['images']['front']: expected [{s}, {s}, 3] uint8, got [8, 8, 3] uint8"),
      ({**good, "images/front": np.zeros((s, s, 3), np.float32)},
       f"expected [{s}, {s}, 3] uint8, got [{s}, {s}, 3] float32"),
      (nan_state, "obs['state']: 7 non-finite values"),
      ({**good, "prompt": 3}, "obs['prompt']: expected the instruction as a string"),
      ({k: v for k, v in good.items() if k != "prompt"}, "obs['prompt']: missing"),
      ({**good, "rng": np.zeros(3, np.int32)}, "obs['rng']: expected [2] uint32"),
  ]
  for message, want in cases:
    with pytest.raises(RuntimeError, match="Error in inference server") as e:
      client.infer(message)
    assert want in str(e.value), (want, str(e.value))
    assert client.infer(good)["actions"].shape == (mc.action_chunk, mc.action_dim)
  # Not msgpack, not a map, a text frame: the same on a plain websocket.
  from websockets.sync import client as ws_client

  with ws_client.connect(served["url"], max_size=None) as ws:
    protocol.unpackb(ws.recv())
    for frame, want in ((b"\xc1 not msgpack", "is not msgpack"),
                        (protocol.packb([1, 2]), "expected a map"),
                        ("a text frame", "expected a binary msgpack frame")):
      ws.send(frame)
      reply = ws.recv()
      assert isinstance(reply, str) and want in reply, reply
    ws.send(protocol.packb(good))
    assert protocol.unpackb(ws.recv())["actions"].shape == (mc.action_chunk, mc.action_dim)
  assert served["server"].errors == []


def test_key_map_lets_a_libero_style_client_talk_unchanged(served):
  srv = served["server"]
  mc = served["policy_fn"].model_config
  obs = pfx.robot_obs(mc, None, seed=4)
  libero = {"observation/image": obs["images"]["front"],
            "observation/state": obs["state"].astype(np.float64),  # cast to float32
            "observation/points": obs["point_cloud"], "prompt": PROMPT}
  keys = protocol.parse_key_map("observation/image=images/front,observation/state=state,"
                                "observation/points=point_cloud")
  old = srv.obs_keys
  srv.obs_keys = keys
  try:
    mapped, prompt, _ = srv.observation(libero)
    with pytest.raises(ValueError, match=r"obs\['state'\]: missing.*observation/state"):
      srv.observation({k: v for k, v in libero.items() if k != "observation/state"})
  finally:
    srv.obs_keys = old
  direct, _, _ = srv.observation(_wire(obs))
  assert prompt == PROMPT
  for k in ("state", "point_cloud", "tokens", "token_mask"):
    np.testing.assert_array_equal(mapped[k], direct[k])
    assert mapped[k].dtype == direct[k].dtype
  np.testing.assert_array_equal(mapped["images"]["front"], obs["images"]["front"])
  with pytest.raises(ValueError, match="client_key=fisjax_key"):
    protocol.parse_key_map("observation/image")


def test_two_clients_keep_their_own_latents(served):
  mc = served["policy_fn"].model_config
  a = openpi.WebsocketClientPolicy(host="127.0.0.1", port=served["port"])
  b = openpi.WebsocketClientPolicy(host="127.0.0.1", port=served["port"])
  obs_a = [pfx.robot_obs(mc, None, seed=10 + i) for i in range(2)]
  obs_b = [pfx.robot_obs(mc, None, seed=20 + i) for i in range(2)]
  want_a, keys_a = _reference(served, obs_a, jax.random.PRNGKey(5))
  want_b, keys_b = _reference(served, obs_b, jax.random.PRNGKey(6))
  got = {"a": [], "b": []}
  for i in range(2):  # interleaved: b's System 2 runs between a's two requests
    got["a"].append(a.infer({**_wire(obs_a[i]), "rng": keys_a[i]})["actions"])
    got["b"].append(b.infer({**_wire(obs_b[i]), "rng": keys_b[i]})["actions"])
  np.testing.assert_array_equal(np.stack(got["a"]), want_a)
  np.testing.assert_array_equal(np.stack(got["b"]), want_b)


def _raw_handshake(port):
  sock = socket.create_connection(("127.0.0.1", port), timeout=30)
  key = base64.b64encode(os.urandom(16)).decode()
  sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n").encode())
  buf = b""
  while b"\r\n\r\n" not in buf:
    buf += sock.recv(4096)
  assert b" 101 " in buf.split(b"\r\n")[0]
  return sock, buf.split(b"\r\n\r\n", 1)[1]


def _read_frame(sock, buf):
  def need(n):
    nonlocal buf
    while len(buf) < n:
      chunk = sock.recv(65536)
      if not chunk:
        raise EOFError
      buf += chunk
  need(2)
  opcode, length = buf[0] & 0x0F, buf[1] & 0x7F
  start = 2
  if length == 126:
    need(4)
    length, start = struct.unpack(">H", buf[2:4])[0], 4
  elif length == 127:
    need(10)
    length, start = struct.unpack(">Q", buf[2:10])[0], 10
  need(start + length)
  payload, buf = buf[start:start + length], buf[start + length:]
  return opcode, payload, buf


def test_huge_message_refused_unread_and_disconnect_mid_request(served):
  mc = served["policy_fn"].model_config
  # A frame header announcing 1 TiB, and no payload at all: refused from the header (1009).
  sock, buf = _raw_handshake(served["port"])
  opcode, _, buf = _read_frame(sock, buf)  # the metadata
  assert opcode == 2
  sock.sendall(bytes([0x82, 0xFF]) + struct.pack(">Q", 2**40) + os.urandom(4))
  t0 = time.perf_counter()
  opcode, payload, _ = _read_frame(sock, buf)
  assert opcode == 8 and struct.unpack(">H", payload[:2])[0] == 1009
  assert time.perf_counter() - t0 < 10
  sock.close()
  # A client that sends a request and leaves before the answer.
  from websockets.sync import client as ws_client

  with ws_client.connect(served["url"], max_size=None) as ws:
    ws.recv()
    ws.send(protocol.packb(_wire(pfx.robot_obs(mc, None, seed=2))))
  time.sleep(1.0)
  client = openpi.WebsocketClientPolicy(host="127.0.0.1", port=served["port"])
  assert client.infer(_wire(pfx.robot_obs(mc, None)))["actions"].shape == (2, mc.action_dim)
  assert served["server"].errors == []


def test_asynchronous_system2_never_blocks_a_request(served):
  from fisjax.serve import server as server_lib

  srv0 = served["server"]
  mc = served["policy_fn"].model_config
  n = mc.slow_fast_ratio
  srv = server_lib.PolicyServer(served["policy_fn"], served["policy"].params, asynchronous=True,
                                jit=pfx.fast_jit)
  srv._refresh_fn = srv0._refresh_fn  # already compiled by the module's server
  s2, gate = srv._s2_fn, threading.Event()

  def slow_system2(*args):  # System 2 finishes only when the test lets it
    gate.wait(60)
    return s2(*args)

  srv._s2_fn = slow_system2
  session = server_lib.Session(srv)
  obs = [pfx.robot_obs(mc, None, seed=30 + i) for i in range(n + 2)]
  try:
    replies = [session.handle(_wire(o)) for o in obs[:n + 1]]  # request n submits System 2
    assert replies[0]["system2"] and replies[0]["latent_age"] == 0
    # Request n did not wait for its System 2: it acted on request 0's latent.
    assert replies[n]["latent_age"] == n and not replies[n]["system2"]
    gate.set()
    for _ in range(200):
      if session._worker.calls:
        break
      time.sleep(0.1)
    last = session.handle(_wire(obs[n + 1]))
    assert last["system2"] and last["latent_age"] == 1  # the latent of request n came in
    assert all(np.isfinite(r["actions"]).all() for r in replies + [last])
  finally:
    session.close()


def test_eval_through_the_server_takes_the_local_actions(served):
  """A short episode of a hand-made env: the local evaluation's controller and the remote one
  (through the server) send identical actions to the env."""
  mc = served["policy_fn"].model_config
  env = _ObsEnv(mc, horizon=5)
  local = rollout.PolicyController(served["policy_fn"], served["policy"].params)
  local.step_fn = rollout.CountingJit(_unjit(local), static_argnums=4,
                                      compiler_options=pfx.fast_jit.keywords["compiler_options"])
  remote_controller = remote.RemoteController(served["url"])
  assert remote_controller.fisjax and remote_controller.send_rng
  runs = {}
  for name, controller in (("local", local), ("remote", remote_controller)):
    env.actions = []
    rollout.rollout_task(env, controller, episodes=1, seeds=1, seed=2,
                         reset=env.reset, step=env.step)
    runs[name] = np.stack(env.actions)
  remote_controller.close()
  assert runs["local"].shape == (5, 1, mc.action_dim)
  np.testing.assert_array_equal(runs["remote"], runs["local"])
  # 5 decisions, chunks of 2: requests at steps 0, 2, 4.
  assert remote_controller.requests == 3


def _unjit(controller):
  """The controller's control step compiled at the tests' optimisation level (as the server)."""
  def step(params, carry, sim_obs, prompt, cameras):
    carry, action, _ = controller.loop.step(
        params, carry, policy_lib.from_sim_obs(sim_obs, prompt, cameras))
    return carry, action
  return step


class _ObsEnv:
  """A hand-made env with the policy's observations (images, cloud, state from a seeded
  generator per step) whose state follows the actions; never done before its horizon."""

  class task:
    name = "scripted"
    instructions = (PROMPT,)

  camera_names = ("front",)
  cameras = ("front",)

  def __init__(self, mc, horizon):
    self.mc, self.horizon = mc, horizon

  def _state(self, t, robot):
    obs = pfx.robot_obs(self.mc, 1, seed=100 + t)
    obs = {"image": obs["images"]["front"], "point_cloud": obs["point_cloud"],
           "state": robot.astype(np.float32)}
    zero = np.zeros((1,), np.float32)
    return _EnvState(obs=obs, done=zero + (t >= self.horizon), metrics={"success": zero},
                     info={"instruction": np.zeros((1,), np.int32), "t": t})

  def reset(self, keys):
    del keys
    return self._state(0, pfx.robot_obs(self.mc, 1)["state"])

  def step(self, state, action):
    action = np.asarray(action)
    self.actions.append(action)
    return self._state(state.info["t"] + 1, state.obs["state"] + 0.1 * action)


@flax.struct.dataclass
class _EnvState:
  obs: dict
  done: np.ndarray
  metrics: dict
  info: dict


def test_wire_format_is_openpi_clients_both_ways():
  from openpi_client import msgpack_numpy

  rng = np.random.default_rng(0)
  tree = {"images": {"front": rng.integers(0, 256, (4, 5, 3), np.uint8)},
          "state": rng.normal(size=7), "mask": np.array([True, False]),
          "n": np.int64(3), "x": np.float32(0.5), "prompt": "close the box", "ids": [1, 2]}
  for packed in (protocol.packb(tree), msgpack_numpy.packb(tree)):
    for unpack in (protocol.unpackb, msgpack_numpy.unpackb):
      back = unpack(packed)
      assert back["prompt"] == "close the box" and list(back["ids"]) == [1, 2]
      for k in ("state", "mask", "n", "x"):
        assert back[k].dtype == np.asarray(tree[k]).dtype
        np.testing.assert_array_equal(back[k], tree[k])
      np.testing.assert_array_equal(back["images"]["front"], tree["images"]["front"])
  with pytest.raises(protocol.ProtocolError, match="only numeric and bool"):
    protocol.packb({"o": np.array([object()])})
  with pytest.raises(protocol.ProtocolError, match="not msgpack"):
    protocol.unpackb(b"\xc1")
  flat = protocol.flatten({"images": {"front": 1, "wrist": 2}, "state": 3})
  assert flat == {"images/front": 1, "images/wrist": 2, "state": 3}
  assert protocol.unflatten(flat) == {"images": {"front": 1, "wrist": 2}, "state": 3}
  assert protocol.rename({"observation/images/wrist": 1, "observation/state": 2},
                         {"observation/images": "images", "observation/state": "state"}) == {
                             "images/wrist": 1, "state": 2}


def test_serve_and_eval_clis_name_a_missing_run_or_server(tmp_path):
  import subprocess
  import sys

  out = subprocess.run([sys.executable, "-m", "fisjax.serve", "--workdir", str(tmp_path / "no")],
                       capture_output=True, text=True, timeout=300, cwd=pfx.root(),
                       env={**os.environ, "PYTHONPATH": pfx.root()})
  assert out.returncode == 1
  assert "fisjax.serve: cannot load a policy from" in out.stderr and "Traceback" not in out.stderr
  with socket.socket() as s:  # a port nothing listens on
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  out = subprocess.run([sys.executable, "eval.py", "--server", f"ws://127.0.0.1:{port}"],
                       capture_output=True, text=True, timeout=300, cwd=pfx.root(),
                       env={**os.environ, "PYTHONPATH": pfx.root()})
  assert out.returncode == 1 and "Traceback" not in out.stderr
  assert f"eval.py: no policy server at ws://127.0.0.1:{port}" in out.stderr
