"""The policy-server wire format: openpi's websocket + msgpack-numpy protocol, both ends.

A client connects to ``ws://HOST:PORT``; the server first sends its metadata (one binary
frame, a msgpack map); then each client message is one binary frame holding a msgpack map (an
observation, or ``{"reset": True}``) and each answer one binary frame holding a map with
``actions`` ``[H, A]``, or a TEXT frame with an error message (openpi-client's
``WebsocketClientPolicy`` raises ``RuntimeError`` with it). Arrays travel as openpi-client's
``msgpack_numpy`` packs them: a map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype":
numpy dtype string, b"shape": [...]}`` (NumPy scalars ``{b"__npgeneric__": True, b"data",
b"dtype"}``); object, void and complex arrays are refused, so nothing is ever unpickled.

This module is the low layer both ends share: the server (``fisjax.serve``) and the
evaluation's remote controller (``fisjax.eval.remote``) import it; it imports neither.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
from websockets import exceptions as ws_exceptions
from websockets.sync import client as ws_client

_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"


class ProtocolError(ValueError):
  """A message that is not a msgpack-numpy map (names what came)."""


class ServerError(RuntimeError):
  """The server answered with an error message (a text frame) instead of actions."""


# ------------------------------------------------------------------------------------------------
# msgpack-numpy.


def _encode(obj):
  if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
    raise ProtocolError(f"cannot send a {obj.dtype} array: only numeric and bool dtypes travel")
  if isinstance(obj, np.ndarray):
    return {_ARRAY: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
            b"shape": list(obj.shape)}
  if isinstance(obj, np.generic):
    return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
  if hasattr(obj, "__array__"):  # jax arrays
    return _encode(np.asarray(obj))
  if isinstance(obj, tuple):
    return list(obj)
  raise TypeError(f"cannot pack a {type(obj).__name__}")


def _decode(obj):
  if _ARRAY in obj:
    try:
      dtype = np.dtype(obj[b"dtype"])
      if dtype.kind in "VOc":
        raise ProtocolError(f"an array of dtype {dtype}: only numeric and bool dtypes travel")
      return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))
    except (KeyError, TypeError) as e:
      raise ProtocolError(f"a malformed array entry ({e})") from e
  if _SCALAR in obj:
    return np.dtype(obj[b"dtype"]).type(obj[b"data"])
  return obj


def packb(obj: Any) -> bytes:
  """msgpack-numpy bytes of ``obj`` (dicts, lists, numbers, strings, NumPy/JAX arrays)."""
  return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
  """The object of msgpack-numpy ``data`` (arrays are read-only views of the message).

  Raises:
    ProtocolError: ``data`` is not msgpack, or holds a malformed or object array.
  """
  if not isinstance(data, (bytes, bytearray, memoryview)):
    raise ProtocolError(f"expected a binary msgpack frame, got {type(data).__name__}")
  try:
    return msgpack.unpackb(data, object_hook=_decode, strict_map_key=False)
  except ProtocolError:
    raise
  except Exception as e:
    raise ProtocolError(f"the message ({len(data)} bytes) is not msgpack: "
                        f"{type(e).__name__}: {e}") from e


# ------------------------------------------------------------------------------------------------
# Observation keys.


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
  """``{"images": {"front": x}}`` -> ``{"images/front": x}``; keys already flat stay."""
  out = {}
  for k, v in tree.items():
    key = f"{prefix}{k.decode() if isinstance(k, bytes) else k}"
    if isinstance(v, Mapping):
      out.update(flatten(v, key + "/"))
    else:
      out[key] = v
  return out


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
  """``{"images/front": x}`` -> ``{"images": {"front": x}}`` (the inverse of :func:`flatten`)."""
  out: dict[str, Any] = {}
  for key, v in flat.items():
    *parents, leaf = key.split("/")
    node = out
    for p in parents:
      node = node.setdefault(p, {})
      if not isinstance(node, dict):
        raise ProtocolError(f"obs[{key!r}]: {p!r} is both a value and a group of keys")
    node[leaf] = v
  return out


def parse_key_map(spec: str | Mapping[str, str] | None) -> dict[str, str]:
  """``"observation/image=images/front,observation/state=state"`` (or a dict) -> a dict.

  Raises:
    ValueError: an entry without ``=`` or with an empty side.
  """
  if not spec:
    return {}
  if isinstance(spec, Mapping):
    return {str(k): str(v) for k, v in spec.items()}
  out = {}
  for item in str(spec).split(","):
    if not item.strip():
      continue
    src, eq, dst = item.partition("=")
    if not eq or not src.strip() or not dst.strip():
      raise ValueError(f"obs_keys: expected 'client_key=fisjax_key' entries separated by commas, "
                       f"got {item!r} in {spec!r}")
    out[src.strip()] = dst.strip()
  return out


def rename(flat: Mapping[str, Any], key_map: Mapping[str, str]) -> dict[str, Any]:
  """Flat keys renamed by ``key_map``: an entry matches a key or a prefix of it before ``/``
  (``{"observation/images": "images"}`` renames ``observation/images/front``); the longest
  matching entry wins, unmatched keys stay."""
  out = {}
  by_length = sorted(key_map, key=len, reverse=True)
  for key, v in flat.items():
    for src in by_length:
      if key == src or key.startswith(src + "/"):
        key = key_map[src] + key[len(src):]
        break
    if key in out:
      raise ProtocolError(f"obs[{key!r}]: given twice (after the key map {dict(key_map)})")
    out[key] = v
  return out


# ------------------------------------------------------------------------------------------------
# A minimal client (what eval.py --server uses; openpi-client's WebsocketClientPolicy is the same).


class Client:
  """``Client("ws://127.0.0.1:8000")``: ``.metadata``, ``infer(obs) -> dict``, ``close()``.

  Raises ``ConnectionError`` naming the address when nothing answers there.

  ``send`` / ``recv`` split ``infer`` so that requests on several connections overlap.
  """

  def __init__(self, url: str, *, open_timeout: float = 30.0):
    self.url = url if url.startswith("ws") else f"ws://{url}"
    self._stack = contextlib.ExitStack()  # websockets >= 17.1 wants connect() entered
    try:
      self._ws = self._stack.enter_context(ws_client.connect(
          self.url, compression=None, max_size=None, open_timeout=open_timeout))
      self.metadata = unpackb(self._ws.recv())
    except (OSError, ValueError, ws_exceptions.WebSocketException) as e:
      self._stack.close()
      raise ConnectionError(f"no policy server at {self.url}: {type(e).__name__}: {e}") from e

  def send(self, obs: Mapping[str, Any]) -> None:
    self._ws.send(packb(dict(obs)))

  def recv(self) -> dict:
    reply = self._ws.recv()
    if isinstance(reply, str):
      raise ServerError(f"the policy server at {self.url} answered: {reply}")
    return unpackb(reply)

  def infer(self, obs: Mapping[str, Any]) -> dict:
    self.send(obs)
    return self.recv()

  def close(self) -> None:
    self._stack.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
