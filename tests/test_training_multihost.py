"""Two processes on localhost, joined by jax.distributed.initialize (CPU collectives through
gloo), train together through the real trainer: each reads its own data shard, both end with the
same params, equal to one process training on the two shards' rows together, and the checkpoint
holds both processes' data positions."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
import training_toy as toy

import fisjax  # noqa: F401  (XLA flags)
from fisjax.training import trainer

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "training_toy.py")


def _free_port():
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_agree_and_match_one_process(tmp_path):
  workdir, port = str(tmp_path / "run"), _free_port()
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one CPU device per process
  procs = [subprocess.Popen(
      [sys.executable, SCRIPT, "--workdir", workdir, "--steps", "4",
       "--coordinator", f"localhost:{port}", "--num_processes", "2", "--process_id", str(i),
       "--save_params", str(tmp_path / f"params_{i}.npz")],
      cwd=toy.ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
      for i in range(2)]
  outputs = []
  try:
    for p in procs:
      outputs.append(p.communicate(timeout=400)[0])
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for p, out in zip(procs, outputs):
    assert p.returncode == 0, out[-5000:]
  assert "fisjax train: step 4/4" in outputs[0]
  assert "fisjax train" not in outputs[1]  # only process 0 reports

  p0, p1 = (dict(np.load(tmp_path / f"params_{i}.npz")) for i in range(2))
  assert sorted(p0) == sorted(p1)
  for k in p0:
    np.testing.assert_array_equal(p0[k], p1[k])

  # One process, one device, fed both shards' rows in process order, gives the same params.
  config = toy.toy_config(steps=4)
  single = trainer.train(config, str(tmp_path / "single"), init_fn=toy.init_fn,
                         loss_fn=toy.loss_fn, loader=toy.ConcatLoader(16, 2), progress=False)
  flat = {jax.tree_util.keystr(k): np.asarray(v)
          for k, v in jax.tree_util.tree_flatten_with_path(single["state"]["params"])[0]}
  for k in p0:
    np.testing.assert_allclose(p0[k], flat[k], rtol=0, atol=1e-5)

  with open(os.path.join(workdir, "checkpoints", "4", "data", "metadata")) as f:
    data = json.load(f)
  assert data == {"process_count": 2, "positions": [{"position": 4, "process_index": 0},
                                                    {"position": 4, "process_index": 1}]}
  assert os.path.exists(os.path.join(workdir, "metrics.jsonl"))
