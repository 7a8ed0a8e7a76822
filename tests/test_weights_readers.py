"""The lazy safetensors reader against safetensors' own loader, and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fisjax.weights.readers import open_checkpoint

torch = pytest.importorskip("torch")
from safetensors.torch import load_file, save_file  # noqa: E402


def test_every_dtype_reads_as_safetensors_loads_it(tmp_path):
  g = torch.Generator().manual_seed(0)
  tensors = {"bf16": torch.randn(3, 5, generator=g).to(torch.bfloat16),
             "f16": torch.randn(7, generator=g).half(), "f32": torch.randn(2, 3, 4, generator=g),
             "f64": torch.randn(2, generator=g).double(), "i64": torch.arange(6).reshape(2, 3),
             "i8": torch.tensor([-3, 4], dtype=torch.int8), "bool": torch.tensor([True, False]),
             "scalar": torch.tensor(2.5), "empty": torch.zeros(0, 4)}
  save_file(tensors, str(tmp_path / "a.safetensors"))
  ref = load_file(str(tmp_path / "a.safetensors"))
  with open_checkpoint(tmp_path / "a.safetensors") as ckpt:
    assert sorted(ckpt.keys()) == sorted(tensors)
    assert ckpt.dtype("bf16") == "BF16" and ckpt.shape("f32") == (2, 3, 4)
    for k, v in ref.items():
      x = ckpt.read(k)
      want = v.float().numpy() if k == "bf16" else v.numpy()
      assert x.shape == want.shape, k
      np.testing.assert_array_equal(np.asarray(x, want.dtype), want, err_msg=k)
      x.reshape(-1)[:0] = 0  # writable: no read-only buffer left to copy later


def test_directory_without_index_and_errors(tmp_path):
  save_file({"a": torch.zeros(2)}, str(tmp_path / "one.safetensors"))
  save_file({"b": torch.ones(3)}, str(tmp_path / "two.safetensors"))
  with open_checkpoint(tmp_path) as ckpt:  # all files read as one key space
    assert sorted(ckpt.keys()) == ["a", "b"] and ckpt.nbytes() == 20
  save_file({"a": torch.ones(2)}, str(tmp_path / "three.safetensors"))
  with pytest.raises(ValueError, match=r"'a' is in both one.safetensors and three.safetensors"):
    open_checkpoint(tmp_path)
  (tmp_path / "model.safetensors.index.json").write_text(json.dumps(
      {"weight_map": {"a": "one.safetensors", "b": "missing.safetensors"}}))
  with pytest.raises(FileNotFoundError, match="shard 'missing.safetensors'"):
    open_checkpoint(tmp_path)
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    open_checkpoint(tmp_path / "nope")
  data = (tmp_path / "one.safetensors").read_bytes()
  (tmp_path / "cut.safetensors").write_bytes(data[:-4])
  with pytest.raises(ValueError, match="'a' is truncated"):
    open_checkpoint(tmp_path / "cut.safetensors").read("a")
