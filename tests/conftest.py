"""Test-session setup shared by every test file.

torchvision beside the CPU torch build: the parity tests run timm's real ViT code, and timm
imports torchvision (``FrozenBatchNorm2d`` and its transforms, not its C++ operators). PyPI's
torchvision wheel for torch 2.13 is built against CUDA torch, so its ``_C`` extension does not
load beside ``torch==2.13.0+cpu``; torchvision then fails at import with ``RuntimeError:
operator torchvision::nms does not exist``, because ``torchvision/_meta_registrations.py``
registers fake kernels for ``nms`` and ``qnms`` without checking that the extension loaded
(every other registration there does check). ``transformers`` imports torchvision too when it
is installed, so the failure reaches every test that builds a transformers model.

The fix below changes nothing when torchvision imports by itself. Otherwise, on the first
``import torchvision``, it declares the two operator schemas (schemas only, no kernels), so that
torchvision's pure-Python code imports as released; calling ``torchvision.ops.nms`` would still
fail ("no kernel"), which no test does (timm's ViT never calls it). There is no CPU build of
torchvision on PyPI to install instead (those live on PyTorch's own index, out of reach here).
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys


class _TorchvisionSchemas(importlib.abc.MetaPathFinder):
  """On the first ``import torchvision``: declare ``nms``/``qnms`` if its extension won't load."""

  def find_spec(self, name, path=None, target=None):
    if name != "torchvision":
      return None
    sys.meta_path.remove(self)  # once; then the normal finders take over
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
      return None
    import glob
    import os

    import torch

    libs = glob.glob(os.path.join(spec.submodule_search_locations[0], "_C*.so"))
    try:
      for lib in libs:
        torch.ops.load_library(lib)
      loaded = bool(libs)
    except OSError:
      loaded = False
    if not loaded and not hasattr(torch.ops.torchvision, "nms"):
      global _SCHEMAS
      _SCHEMAS = torch.library.Library("torchvision", "DEF")  # kept alive for the session
      _SCHEMAS.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
      _SCHEMAS.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    return None


_SCHEMAS = None
if "torchvision" not in sys.modules:
  sys.meta_path.insert(0, _TorchvisionSchemas())


import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

import pytest  # noqa: E402

#: One persistent XLA compilation cache for the whole test run: the controller makes it (empty:
#: a run is cold) and its xdist workers and their subprocesses inherit it through the
#: environment, so a program that a file compiled on one worker loads on the other (each worker
#: has its own sim_cache and fixtures; MJX programs take 10-60 s to compile here). Set it to
#: keep a cache between runs. A cache made here is also the per-user cache of the run
#: (``$XDG_CACHE_HOME/fisjax/xla``) that train.py with configs/tiny.py and eval.py use.
CACHE_ENV = "FISJAX_TEST_XLA_CACHE"
_MADE_CACHE = None
if CACHE_ENV not in os.environ:
  _MADE_CACHE = os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="fisjax_test_xla_")
  os.environ[CACHE_ENV] = os.path.join(_MADE_CACHE, "fisjax", "xla")
  os.makedirs(os.environ[CACHE_ENV])
# Read by JAX when it is imported (after this file); fisjax.compile_cache's setting, so that the
# key does not depend on the directory.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ[CACHE_ENV])
os.environ.setdefault("JAX_PERSISTENT_CACHE_ENABLE_XLA_CACHES", "none")
if "jax" in sys.modules:  # a plugin imported JAX first: its flags were read already
  import jax

  jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
  jax.config.update("jax_persistent_cache_enable_xla_caches", "none")


def pytest_unconfigure(config):
  if _MADE_CACHE and not hasattr(config, "workerinput"):  # the controller, after its workers
    shutil.rmtree(_MADE_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
  """A real 2-step training run of the micro policy model (tests/_policy_fixtures.py), made once
  per session for the tests that need a trained workdir: ``{"workdir", "config_file", "config",
  "params"}``."""
  import _policy_fixtures  # imports JAX: only when a test asks for the run
  return _policy_fixtures.real_run(str(tmp_path_factory.mktemp("trained_run")))


#: The files of a minute or more (serial, 2-core CPU, 2026-12-21), slowest first: xdist's
#: ``--dist loadfile`` hands files out in collection order, so these go first and the two
#: workers finish the run on short files instead of one waiting on the other's long one.
SLOW_FILES = ("test_collect.py", "test_tasks_b.py", "test_variants.py", "test_tasks_a.py",
              "test_model.py", "test_training_pretrained.py", "test_training_real.py",
              "test_data_finetune.py", "test_weights_prismatic.py", "test_sim_env.py")


def pytest_collection_modifyitems(session, config, items):
  rank = {name: i for i, name in enumerate(SLOW_FILES)}
  # sorted() is stable: the order within a file, and among the other files, stays as collected.
  items[:] = sorted(items, key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))
