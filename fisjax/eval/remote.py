"""Evaluating whatever policy answers at ``ws://HOST:PORT`` (``eval.py --server``).

:class:`RemoteController` drives the batched suite through any server of the openpi websocket
protocol (:mod:`fisjax.protocol`): a fisjax server (``python -m fisjax.serve``) or another
openpi-protocol one. openpi servers take one robot's observation, so each env of the batch has
its own connection (its own episode: latent, request counter), opened at each seed's start, and
every decision sends one request per env, all sent before any answer is read (the server
serves connections in parallel). Each answer is a chunk ``[H, A]`` executed open loop, as the
local :class:`~fisjax.inference.runner.ControlLoop` does with ``execute = H``.

Observations travel under fisjax's key names (``images/<camera>``, ``state``, ``point_cloud``,
``prompt``; docs/design.md, "Policy server"); a server for other names maps them with its own
key map. A fisjax server (its metadata says ``"server": "fisjax"``) is also sent each step's
PRNG key: env ``b`` gets the key the local control loop would use at that step (folded with
``b`` when the batch has several envs), so a batch of one env reproduces the local evaluation's
actions exactly.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from fisjax import geometry, protocol


class RemoteController:
  """The evaluation controller of a policy server (``init`` / ``act`` of
  :func:`fisjax.eval.rollout.rollout_task`).

  Args:
    url: ``ws://HOST:PORT``.
    send_rng: send each step's PRNG key (default: when the server is a fisjax one).
    timeout: seconds to wait for the server when connecting.

  Attributes:
    metadata: the server's metadata (read from a first connection).
    requests: requests sent so far.
  """

  policy = None  # prompts travel as text: rollout_task tokenizes nothing
  traces = None  # unknown: the first call of each task counts as compiling

  def __init__(self, url: str, *, send_rng: bool | None = None, timeout: float = 30.0):
    self.url, self.timeout = url, timeout
    with protocol.Client(url, open_timeout=timeout) as c:
      self.metadata = c.metadata if isinstance(c.metadata, dict) else {}
    self.fisjax = self.metadata.get("server") == "fisjax"
    self.send_rng = self.fisjax if send_rng is None else bool(send_rng)
    chunk = self.metadata.get("action_chunk")
    self.horizon = int(chunk) if chunk is not None else None
    self._clients: list[protocol.Client] = []
    self.requests = 0

  def model_config(self) -> dict | None:
    """The served model's config (a fisjax server's metadata), else None."""
    return self.metadata.get("model")

  def _connect(self, b: int) -> None:
    self.close()
    self._clients = [protocol.Client(self.url, open_timeout=self.timeout) for _ in range(b)]

  def init(self, env, state, prompt, rng) -> dict:
    del prompt
    b = int(np.shape(state.done)[0])
    self._connect(b)
    return {"rng": rng, "chunks": None, "since": 0}

  def _obs(self, env, state, b: int) -> dict[str, Any]:
    sim_obs = state.obs
    instructions = env.task.instructions
    which = np.asarray(state.info["instruction"])
    obs = {"prompt": instructions[int(which[b])]}
    for i, name in enumerate(env.camera_names):
      key = geometry.sim_obs_key("image", i, name)
      if key in sim_obs:
        obs[f"images/{name}"] = np.asarray(sim_obs[key][b])
    for key in ("state", "point_cloud"):
      if key in sim_obs:
        obs[key] = np.asarray(sim_obs[key][b])
    return obs

  def act(self, env, carry, state, prompt):
    """``(carry, action [B, A] float32)``: a request per env when the chunk is spent."""
    del prompt
    rng = carry["rng"]
    chunks, since = carry["chunks"], carry["since"]
    if chunks is None or since >= chunks.shape[1]:
      n = len(self._clients)
      for b, client in enumerate(self._clients):
        obs = self._obs(env, state, b)
        if self.send_rng:
          key = rng if n == 1 else jax.random.fold_in(rng, b)
          obs["rng"] = np.asarray(jax.random.key_data(key) if jax.dtypes.issubdtype(
              key.dtype, jax.dtypes.prng_key) else key, np.uint32)
        client.send(obs)
      replies = [c.recv() for c in self._clients]
      self.requests += n
      for b, r in enumerate(replies):
        a = np.asarray(r.get("actions")) if isinstance(r, dict) else None
        if a is None or a.ndim != 2 or a.shape[0] < 1:
          raise protocol.ServerError(f"the server at {self.url}: expected a reply with actions "
                                     f"[H, A] for env {b}, got {r!r:.200}")
      chunks = np.stack([np.asarray(r["actions"], np.float32) for r in replies])
      since = 0
    action = chunks[:, since]
    # The local control loop splits its key at every control step, with a request or not.
    rng = jax.random.split(rng, 4)[0]
    return {"rng": rng, "chunks": chunks, "since": since + 1}, action

  def close(self) -> None:
    for c in getattr(self, "_clients", ()):
      try:
        c.close()
      except Exception:
        pass
    self._clients = []

  def __del__(self):
    self.close()
