"""A policy server any openpi client can drive (``openpi_client.WebsocketClientPolicy``).

::

    python -m fisjax.serve --workdir runs/tiny                  # ws://127.0.0.1:8000
    fisjax.serve.serve(fisjax.load_policy("runs/tiny"), port=8000)

The wire format is :mod:`fisjax.protocol` (openpi's websocket + msgpack-numpy). Per message:

- an observation (one robot, no batch axis; keys in docs/design.md, "Policy server") ->
  ``{"actions": [H, A] float32 robot units, "step", "system2", "latent_age", "episode",
  "policy_timing": {"infer_ms"}, "server_timing": {"infer_ms", "prev_total_ms"}}``;
- ``{"reset": True}`` (optionally ``"seed": int``) -> ``{"reset": True, "episode": k}``: a new
  episode (the latent, the request counter and the noise keys start again);
- anything else (not msgpack, a missing key, a wrong shape or dtype, NaN) -> a text frame
  naming the key, the expected and the received shape; the connection stays open.

Each connection is its own episode (a :class:`Session`): its own System 2 latent, request
counter and PRNG key. Every request runs System 1 and answers a whole chunk; System 2 refreshes
the latent on every ``slow_fast_ratio``-th request of the episode and whenever the prompt
changes. The keys of request ``i`` are those of the ``i``-th control step of
:class:`~fisjax.inference.runner.ControlLoop` with ``execute=1`` (``rng, k_obs, k2, k1 =
split(rng, 4)``, ``rng`` from ``PRNGKey(seed)``), so one session reproduces a local control
loop; a request may carry ``"rng"`` (uint32 [2], a raw PRNG key) to set the step's key instead
(fisjax's evaluation does, to reproduce its local rollouts). With ``asynchronous=True``
System 2 runs in a background thread per connection (the Runner's worker): a request submits
the observation every ``slow_fast_ratio`` requests and uses the newest finished latent, waiting
only for the first of an episode or a prompt, or when the newest is older than
``max_staleness`` requests.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import traceback
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from websockets import exceptions as ws_exceptions

from fisjax import protocol
from fisjax.inference.runner import _System2Worker
from fisjax.serve import transport

#: Observation keys whose floating arrays are cast to float32 (robot stacks often send float64).
FLOAT_KEYS = ("state", "point_cloud", "depth", "intrinsics", "extrinsics")
#: Request fields that are not observations.
CONTROL_KEYS = ("reset", "seed", "rng")


def _batch(tree):
  return jax.tree.map(lambda x: np.asarray(x)[None], tree)


class PolicyServer:
  """The policy behind the server: validation, key map, jitted steps, sessions.

  Args:
    policy_fn: a :class:`~fisjax.inference.policy.PolicyFn`.
    params: its params.
    slow_fast_ratio: System 1 requests per System 2 refresh; default the config's.
    asynchronous: System 2 in a background thread per connection.
    obs_keys: client key -> fisjax key (``"observation/image=images/front,..."`` or a dict;
      :func:`fisjax.protocol.rename`).
    seed: each episode's ``PRNGKey(seed)`` unless its reset gives one.
    max_staleness: async only: the oldest latent a request uses, in requests; default
      ``2 * slow_fast_ratio - 1`` (the Runner's).
    metadata: extra entries of the metadata sent on connect.
    jit: the ``jax.jit`` to compile with (tests pass a faster-compiling one).
  """

  def __init__(self, policy_fn, params, *, slow_fast_ratio: int | None = None,
               asynchronous: bool = False, obs_keys=None, seed: int = 0,
               max_staleness: int | None = None, metadata: Mapping[str, Any] | None = None,
               jit=jax.jit):
    self.policy, self.params = policy_fn, params
    mc = policy_fn.model_config
    self.n = int(mc.slow_fast_ratio if slow_fast_ratio is None else slow_fast_ratio)
    if self.n < 1:
      raise ValueError(f"slow_fast_ratio: expected an integer >= 1, got {self.n}")
    self.asynchronous = bool(asynchronous)
    self.max_staleness = 2 * self.n - 1 if max_staleness is None else int(max_staleness)
    if self.max_staleness < self.n - 1:
      raise ValueError(f"max_staleness: expected at least slow_fast_ratio - 1 = {self.n - 1} "
                       f"requests, got {self.max_staleness}")
    self.obs_keys = protocol.parse_key_map(obs_keys)
    self.seed = int(seed)
    self._refresh_fn = jit(self._refresh)
    self._act_fn = jit(self._act)
    self._obs_fn = jit(self._prepare)
    self._s1_fn = jit(self._system1)
    self._s2_fn = jit(policy_fn.system2)
    self._prompts: dict[str, dict] = {}
    self.errors: list[str] = []  # unexpected failures in connection threads (tests read it)
    self.metadata = self._metadata(dict(metadata or {}))

  # --- jitted pieces (obs batched [1, ...]) -----------------------------------------------------

  def _post(self, chunk, obs):
    return self.policy.postprocess(chunk, obs["state"] if self.policy.absolute else None)

  # Each returns the next request's key too: split eagerly on the host, it was two more XLA
  # calls per request (~1 ms on the development CPU).

  def _refresh(self, params, obs, rng):
    rng, k_obs, _, k1 = jax.random.split(rng, 4)  # ControlLoop.step's keys
    chunk, aux = self.policy.refresh(params, self.policy.model_obs(obs, k_obs), k1)
    return self._post(chunk, obs), aux, rng

  def _act(self, params, obs, aux, rng):
    rng, k_obs, _, k1 = jax.random.split(rng, 4)
    chunk = self.policy.system1(params, self.policy.model_obs(obs, k_obs), aux, k1)
    return self._post(chunk, obs), rng

  def _prepare(self, obs, rng):
    rng, k_obs, k2, k1 = jax.random.split(rng, 4)
    return self.policy.model_obs(obs, k_obs), k2, k1, rng

  def _system1(self, params, model_obs, aux, k1, obs):
    return self._post(self.policy.system1(params, model_obs, aux, k1), obs)

  # --- metadata and observations ----------------------------------------------------------------

  def _metadata(self, extra: dict) -> dict:
    mc = self.policy.model_config
    s, n = int(mc.image_size), int(mc.pointcloud.num_points)
    spec = {f"images/{c}": f"[{s}, {s}, 3] uint8" for c in mc.cameras}
    if "state" in self.policy.inputs or self.policy.absolute:
      spec["state"] = f"[{int(mc.state_dim)}] float32"
    if "point_cloud" in self.policy.inputs:
      spec["point_cloud"] = f"[{n}, 3] float32 (or depth/<camera> + intrinsics/<camera> + " \
                            "extrinsics/<camera>)"
    spec["prompt"] = "str"
    meta = {"server": "fisjax", "protocol": "openpi websocket msgpack-numpy",
            "action_chunk": int(mc.action_chunk), "action_dim": int(mc.action_dim),
            "variant": str(mc.variant), "slow_fast_ratio": self.n,
            "asynchronous": self.asynchronous, "observation": spec,
            "obs_keys": dict(self.obs_keys), "model": mc.to_dict()}
    meta.update(extra)
    return meta

  def tokens(self, prompt) -> dict:
    if not isinstance(prompt, str):
      raise ValueError(f"obs['prompt']: expected the instruction as a string, got "
                       f"{type(prompt).__name__}")
    if prompt not in self._prompts:
      self._prompts[prompt] = self.policy.tokenize(prompt)
    return self._prompts[prompt]

  def observation(self, message: Mapping[str, Any]):
    """A client message -> ``(obs, prompt, rng)``: keys mapped, the prompt tokenised, floats
    cast to float32, validated (:meth:`PolicyFn.check_obs`).

    Raises:
      ValueError: naming the key, the expected and the received shape/dtype.
    """
    flat = protocol.flatten(message)
    renamed = protocol.rename(flat, self.obs_keys)
    hint = (f" (the client's keys {sorted(flat)}, mapped by obs_keys {self.obs_keys})"
            if self.obs_keys else "")
    rng = renamed.pop("rng", None)
    if rng is not None:
      rng = np.asarray(rng)
      if rng.shape != (2,) or rng.dtype != np.uint32:
        raise ValueError(f"obs['rng']: expected [2] uint32 (a raw PRNG key), got "
                         f"{list(rng.shape)} {rng.dtype}")
    prompt = renamed.pop("prompt", None)
    for k in CONTROL_KEYS:
      renamed.pop(k, None)
    obs = protocol.unflatten(renamed)
    for k in FLOAT_KEYS:
      if k in obs:
        obs[k] = jax.tree.map(
            lambda x: x.astype(np.float32) if isinstance(x, np.ndarray) and x.dtype.kind == "f"
            else x, obs[k])
    try:
      if "tokens" not in obs:
        if prompt is None:
          raise ValueError(f"obs['prompt']: missing, expected the instruction as a string; got "
                           f"keys {sorted(renamed)}")
        obs.update(self.tokens(prompt))
      if self.policy.check_obs(obs):
        raise ValueError("obs: expected one robot's observation without a batch axis, got "
                         f"tokens {list(np.shape(obs['tokens']))}")
    except ValueError as e:
      raise ValueError(f"{e}{hint}") from e
    return obs, prompt, rng

  # --- one connection ---------------------------------------------------------------------------

  def handle(self, ws) -> None:
    """Serves one websocket connection until it closes (a :class:`transport.Connection`, or
    anything with its ``send`` / ``recv``, e.g. a ``websockets.sync`` server connection)."""
    session = Session(self)
    prev_total = None
    try:
      ws.send(protocol.packb(self.metadata))
      while True:
        message = ws.recv()
        t0 = time.perf_counter()
        try:
          reply = session.handle(protocol.unpackb(message))
        except (ValueError, TypeError) as e:  # the client's mistake: say so, keep serving
          ws.send(f"fisjax server: {e}")
          continue
        except Exception as e:
          self.errors.append(traceback.format_exc())
          ws.send(f"fisjax server: internal error {type(e).__name__}: {e}")
          continue
        timing = {"infer_ms": (time.perf_counter() - t0) * 1e3}
        if prev_total is not None:
          timing["prev_total_ms"] = prev_total
        reply["server_timing"] = timing
        ws.send(protocol.packb(reply))
        prev_total = (time.perf_counter() - t0) * 1e3
    except ws_exceptions.ConnectionClosed:
      pass  # the client went away (possibly mid-request): its session ends here
    finally:
      session.close()

  def warm_up(self) -> float:
    """Compiles the steps on a zero observation; returns the seconds it took."""
    t0 = time.perf_counter()
    mc = self.policy.model_config
    s = int(mc.image_size)
    obs = {"images": {c: np.zeros((s, s, 3), np.uint8) for c in mc.cameras},
           "state": np.zeros((int(mc.state_dim),), np.float32),
           "point_cloud": np.zeros((int(mc.pointcloud.num_points), 3), np.float32),
           **self.tokens("")}
    session = Session(self)
    try:
      session.handle({**obs, "rng": np.zeros(2, np.uint32)})
      if self.n > 1:
        session.handle({**obs, "rng": np.zeros(2, np.uint32)})
    finally:
      session.close()
    return time.perf_counter() - t0


class Session:
  """One connection's episode: its latent, request counter and PRNG key."""

  def __init__(self, server: PolicyServer):
    self.server = server
    self.episode = 0
    self._worker = None
    self.reset()

  def reset(self, seed=None) -> None:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
      raise ValueError(f"obs['seed']: expected an integer, got {type(seed).__name__}")
    self.rng = jax.random.PRNGKey(self.server.seed if seed is None else int(seed))
    self.aux, self.latent_step, self.requests, self.prompt = None, -1, 0, None
    self.episode += 1
    self.close()

  def close(self) -> None:
    if self._worker is not None:
      self._worker.close()
      self._worker = None

  def handle(self, message) -> dict:
    """One decoded message -> the reply dict (without ``server_timing``)."""
    if not isinstance(message, Mapping):
      raise ValueError(f"message: expected a map (the observation dict), got "
                       f"{type(message).__name__}")
    if message.get("reset", False):
      self.reset(message.get("seed"))
      if not any(k not in CONTROL_KEYS for k in message):
        return {"reset": True, "episode": self.episode}
    return self.infer(message)

  def infer(self, message) -> dict:
    t0 = time.perf_counter()
    srv = self.server
    obs, prompt, rng = srv.observation(message)
    rng = self.rng if rng is None else rng
    batched = _batch(obs)
    i = self.requests
    fresh = self.aux is None or (prompt is not None and prompt != self.prompt)
    system2 = fresh or i % srv.n == 0
    if fresh or (system2 and not srv.asynchronous):
      actions, self.aux, self.rng = srv._refresh_fn(srv.params, batched, rng)
      self.latent_step = i
    elif not srv.asynchronous:
      actions, self.rng = srv._act_fn(srv.params, batched, self.aux, rng)
    else:
      actions, system2, self.rng = self._act_async(batched, rng, i, system2)
    self.requests += 1
    self.prompt = prompt if prompt is not None else self.prompt
    # Indexed on the host: actions[0] on the jax array would be one more XLA call (~0.5 ms).
    actions = np.asarray(actions)[0].astype(np.float32, copy=False)
    return {"actions": actions, "step": i, "system2": bool(system2),
            "latent_age": i - self.latent_step, "episode": self.episode,
            "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}

  def _act_async(self, batched, rng, i, submit):
    srv = self.server
    model_obs, k2, k1, next_rng = srv._obs_fn(batched, rng)
    if self._worker is None:
      self._worker = _System2Worker(srv._s2_fn, srv.params)
    if submit:
      self._worker.submit(model_obs, k2, i)
    newer = False
    try:  # a latent newer than ours, without waiting
      aux, step, _ = self._worker.newest(self.latent_step + 1, timeout=0)
      newer = True
    except TimeoutError:
      if i - self.latent_step > srv.max_staleness:
        aux, step, _ = self._worker.newest(i - srv.max_staleness)
        newer = True
    if newer:
      self.aux, self.latent_step = aux, step
    return srv._s1_fn(srv.params, model_obs, self.aux, k1, batched), newer, next_rng


# ------------------------------------------------------------------------------------------------
# Running it.


def serve(policy, *, host: str = "127.0.0.1", port: int = 8000, slow_fast_ratio=None,
          asynchronous: bool = False, obs_keys=None, seed: int = 0,
          max_message_mb: float = 64.0, warm_up: bool = True, ready=None, stop=None,
          policy_fn=None, log=print, **server_options):
  """Serves ``policy`` (a :class:`~fisjax.inference.policy.Policy`) until Ctrl-C / SIGTERM.

  Args:
    policy: the trained policy (``fisjax.load_policy``).
    host, port: where to listen (127.0.0.1: this machine only; 0.0.0.0: every interface;
      port 0: any free port).
    slow_fast_ratio, asynchronous, obs_keys, seed: see :class:`PolicyServer`; ``obs_keys``
      default ``policy.config.serve.obs_keys`` where the run's config has it.
    max_message_mb: a larger message is refused from its frame header (close code 1009)
      without being read.
    warm_up: compile the steps before accepting connections.
    ready: called with ``(server, (host, port))`` once listening (tests: to learn the port).
    stop: a ``threading.Event`` that stops the server when set (default: signals only).
    policy_fn: default ``policy.policy_fn()``.
    **server_options: more :class:`PolicyServer` arguments.
  """
  if obs_keys is None:
    obs_keys = policy.config.get("serve", {}).get("obs_keys", None)
  policy_fn = policy.policy_fn() if policy_fn is None else policy_fn
  server = PolicyServer(policy_fn, policy.params, slow_fast_ratio=slow_fast_ratio,
                        asynchronous=asynchronous, obs_keys=obs_keys, seed=seed,
                        metadata={"step": int(policy.step), "checkpoint": str(policy.path)},
                        **server_options)
  if warm_up:
    log(f"fisjax.serve: compiled the policy in {server.warm_up():.1f} s")
  ws = transport.Server(server.handle, host, port, max_size=int(max_message_mb * 2**20))
  address = ws.socket.getsockname()[:2]
  stop = threading.Event() if stop is None else stop
  previous = {}
  if threading.current_thread() is threading.main_thread():
    for sig in (signal.SIGINT, signal.SIGTERM):
      previous[sig] = signal.signal(sig, lambda *_: stop.set())
  thread = threading.Thread(target=ws.serve_forever, name="fisjax-serve", daemon=True)
  thread.start()
  meta = {k: v for k, v in server.metadata.items() if k != "model"}
  log(f"fisjax.serve: listening on ws://{address[0]}:{address[1]}  metadata {meta}")
  sys.stdout.flush()
  if ready is not None:
    ready(server, address)
  try:
    while not stop.wait(0.2):
      pass
  finally:
    ws.shutdown()
    thread.join(timeout=30)
    for sig, handler in previous.items():
      signal.signal(sig, handler)
    log("fisjax.serve: stopped")
  return server
