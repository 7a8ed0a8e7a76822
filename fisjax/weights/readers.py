"""Lazy, tensor-by-tensor readers of checkpoints on disk (no torch).

:func:`open_checkpoint` accepts what Hugging Face and timm write:

- one ``*.safetensors`` file;
- a directory with ``model.safetensors.index.json`` (sharded; its ``weight_map`` names the shard
  of every tensor), or with one or more ``*.safetensors`` files (all read as one key space);
- a timm-style state dict saved with ``safetensors`` (``timm`` and ``save_file(model.state_dict())``
  write the same format, only the key names differ).

Nothing is read until :meth:`Checkpoint.read` asks for one tensor, so a 7B conversion holds one
source tensor at a time. A tensor is read with one ``readinto`` of its byte range (the offsets
of the file's JSON header) into a fresh buffer that becomes the array, viewed with the
``ml_dtypes`` types where NumPy has none: the same bytes, no rounding, no second copy. Why not
``safetensors.safe_open(framework="numpy")``: it raises ``TypeError: data type 'bfloat16' not
understood`` on bf16 (and float8) tensors, the dtype 7B checkpoints ship in; and it reads
through a memory map whose touched pages count in the process's resident set until the file is
closed (measured: a 3.2 GiB float32 conversion peaked at 2.27x the checkpoint through
``safe_open``; benchmarks/convert_memory.py). Tensors come back in their stored dtype: the
caller casts.
"""

from __future__ import annotations

import glob
import json
import os
import struct
from collections.abc import Iterator

import ml_dtypes
import numpy as np

INDEX_FILE = "model.safetensors.index.json"

# safetensors dtype names -> NumPy dtypes (the ones NumPy lacks come from ml_dtypes).
_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
    "F8_E4M3": ml_dtypes.float8_e4m3fn, "F8_E5M2": ml_dtypes.float8_e5m2,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8,
    "BOOL": np.bool_,
}


def read_header(path: str) -> dict:
  """The JSON header of a safetensors file: ``{key: {dtype, shape, data_offsets}, ...}``.

  ``data_offsets`` are byte offsets from the end of the header. The ``__metadata__`` entry (a
  str -> str dict) is kept as is.
  """
  with open(path, "rb") as f:
    raw = f.read(8)
    if len(raw) != 8:
      raise ValueError(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
    (n,) = struct.unpack("<Q", raw)
    if n > 100_000_000:
      raise ValueError(f"{path}: not a safetensors file (header length {n} bytes)")
    header = json.loads(f.read(n))
  header["__data_start__"] = 8 + n
  return header


class _File:
  """One safetensors file (its header; tensors are read on demand)."""

  def __init__(self, path: str):
    self.path = path
    self.header = read_header(path)

  def keys(self) -> list[str]:
    return [k for k in self.header if not k.startswith("__")]

  def read(self, key: str) -> np.ndarray:
    info = self.header[key]
    dtype = info["dtype"]
    if dtype not in _DTYPES:
      raise ValueError(f"{self.path}: tensor {key!r} has dtype {dtype}, which fisjax cannot read "
                       f"(known: {sorted(_DTYPES)})")
    start, end = info["data_offsets"]
    shape = tuple(info["shape"])
    np_dtype = np.dtype(_DTYPES[dtype])
    if end - start != int(np.prod(shape)) * np_dtype.itemsize:
      raise ValueError(f"{self.path}: tensor {key!r} has {end - start} bytes for shape "
                       f"{list(shape)} of {dtype}")
    buf = bytearray(end - start)  # writable, so the array needs no second copy
    with open(self.path, "rb") as f:
      f.seek(self.header["__data_start__"] + start)
      if f.readinto(buf) != len(buf):
        raise ValueError(f"{self.path}: tensor {key!r} is truncated")
    return np.frombuffer(buf, dtype=np_dtype).reshape(shape)

  def close(self):
    pass  # nothing stays open between reads


class Checkpoint:
  """A read-only key space over one or several safetensors files.

  ``keys()``, ``shape(key)`` and ``dtype(key)`` come from the headers; ``read(key)`` loads one
  tensor (in its stored dtype, e.g. ``ml_dtypes.bfloat16``). Use as a context manager or call
  :meth:`close`.
  """

  def __init__(self, files: dict[str, str], root: str, metadata: dict | None = None):
    """
    Args:
      files: key -> path of the file holding it.
      root: what the user passed (for messages).
      metadata: the index file's ``metadata`` or the single file's ``__metadata__``.
    """
    self.root = root
    self.metadata = metadata or {}
    self._files: dict[str, _File] = {}
    self._where: dict[str, _File] = {}
    for key, path in files.items():
      if path not in self._files:
        self._files[path] = _File(path)
      f = self._files[path]
      if key not in f.header:
        raise ValueError(f"{root}: the index maps {key!r} to {os.path.basename(path)}, which "
                         "does not hold it")
      self._where[key] = f

  def keys(self) -> list[str]:
    return list(self._where)

  def __contains__(self, key: str) -> bool:
    return key in self._where

  def __iter__(self) -> Iterator[str]:
    return iter(self._where)

  def __len__(self) -> int:
    return len(self._where)

  def shape(self, key: str) -> tuple[int, ...]:
    return tuple(self._where[key].header[key]["shape"])

  def dtype(self, key: str) -> str:
    """The safetensors dtype name ("BF16", "F32", ...)."""
    return self._where[key].header[key]["dtype"]

  def nbytes(self) -> int:
    """Bytes of tensor data in all files (the checkpoint's size, less the headers)."""
    total = 0
    for key, f in self._where.items():
      start, end = f.header[key]["data_offsets"]
      total += end - start
    return total

  def read(self, key: str) -> np.ndarray:
    if key not in self._where:
      raise KeyError(f"{self.root}: no tensor {key!r}")
    return self._where[key].read(key)

  @property
  def files(self) -> list[str]:
    return list(self._files)

  def close(self):
    for f in self._files.values():
      f.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def open_checkpoint(path: str | os.PathLike) -> Checkpoint:
  """Opens a safetensors checkpoint: a file, a sharded directory (index) or a directory of files.

  Raises:
    FileNotFoundError: nothing readable at ``path``.
    ValueError: duplicate keys across files of a directory without an index, or an index that
      maps a key to a file that does not hold it.
  """
  path = os.path.expanduser(os.fspath(path))
  if os.path.isfile(path):
    if path.endswith(".json"):  # the index file itself
      return open_checkpoint(os.path.dirname(path) or ".")
    header = read_header(path)
    keys = [k for k in header if not k.startswith("__")]
    return Checkpoint({k: path for k in keys}, path, header.get("__metadata__"))
  if not os.path.isdir(path):
    raise FileNotFoundError(f"no checkpoint at {path!r}")
  index = os.path.join(path, INDEX_FILE)
  if os.path.isfile(index):
    with open(index) as f:
      data = json.load(f)
    if "weight_map" not in data:
      raise ValueError(f"{index}: expected a 'weight_map' entry (key -> shard file)")
    files = {k: os.path.join(path, v) for k, v in data["weight_map"].items()}
    for p in sorted(set(files.values())):
      if not os.path.isfile(p):
        raise FileNotFoundError(f"{index} names shard {os.path.basename(p)!r}, which is missing "
                                f"from {path}")
    return Checkpoint(files, path, data.get("metadata"))
  shards = sorted(glob.glob(os.path.join(path, "*.safetensors")))
  if not shards:
    raise FileNotFoundError(
        f"{path}: no {INDEX_FILE} and no *.safetensors file (PyTorch .bin/.pt checkpoints are "
        "not read: convert them with safetensors first)")
  files: dict[str, str] = {}
  for shard in shards:
    for key in read_header(shard):
      if key.startswith("__"):
        continue
      if key in files:
        raise ValueError(f"{path}: tensor {key!r} is in both {os.path.basename(files[key])} and "
                         f"{os.path.basename(shard)} (and there is no {INDEX_FILE} to choose)")
      files[key] = shard
  return Checkpoint(files, path)
