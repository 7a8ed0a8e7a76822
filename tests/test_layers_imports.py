"""tools/check_layers.py: fisjax's modules import only downward, with no cycle (docs/design.md,
"Layers"); and the checker itself fails on each kind of violation, shown on small made-up
packages whose every import is known."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOOL = os.path.join(ROOT, "tools", "check_layers.py")


def _run(root) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, TOOL, "--root", str(root)], capture_output=True,
                        text=True, timeout=120)


def _package(root, files: dict[str, str]) -> None:
  """``files``: path under ``root`` -> source; every folder under fisjax/ gets an __init__.py."""
  for rel, source in {"fisjax/__init__.py": "", **files}.items():
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    for folder in path.relative_to(root).parents[:-1]:  # fisjax/sim, fisjax (not root itself)
      (root / folder / "__init__.py").touch()
    path.write_text(textwrap.dedent(source))


def test_the_package_imports_only_downward_without_cycles():
  proc = _run(ROOT)
  assert proc.returncode == 0, proc.stdout + proc.stderr
  assert "go only downward, no cycles" in proc.stdout
  # The crossings issue 25 named, by the checker's own reading of every import.
  sys.path.insert(0, os.path.dirname(TOOL))
  try:
    import check_layers
  finally:
    sys.path.remove(os.path.dirname(TOOL))
  errors, edges = check_layers.check(ROOT)
  assert errors == []
  pairs = {(e.importer.split(".")[1], e.imported.split(".")[1]) for e in edges
           if e.imported.count(".") >= 1 and e.importer.count(".") >= 1}
  for low, high in (("sim", "data"), ("data", "sim"), ("training", "sim"), ("training", "eval"),
                    ("training", "inference"), ("eval", "training"), ("eval", "datagen")):
    assert (low, high) not in pairs, (low, high)
  assert ("datagen", "sim") in pairs and ("datagen", "data") in pairs  # the edges are read
  assert any(not e.top_level for e in edges)  # function-level imports are read too


CLEAN = {
    "fisjax/utils.py": "import os\n",
    "fisjax/sim/env.py": "from fisjax import utils\nfrom . import tasks\n",
    "fisjax/sim/tasks.py": "import fisjax  # the bootstrap: allowed everywhere\n",
    "fisjax/data/rlds.py": "from fisjax.utils import os\n",
    "fisjax/training/trainer.py": "from fisjax.data import rlds\n",
    "fisjax/eval/evaluate.py": "from fisjax.sim import env\nfrom fisjax.inference import policy\n",
    "fisjax/inference/policy.py": "def load():\n  from fisjax.training import trainer\n",
    "fisjax/datagen/collect.py": ("from fisjax.sim import env\nfrom fisjax.data import rlds\n"
                                  "from fisjax.eval import evaluate\n"),
}


def test_a_package_importing_only_downward_passes(tmp_path):
  _package(tmp_path, CLEAN)
  proc = _run(tmp_path)
  assert proc.returncode == 0, proc.stdout + proc.stderr
  # 15 modules (8 files and 7 package __init__s), 11 imports (counted by hand above).
  assert "11 imports of 15 modules go only downward" in proc.stdout


@pytest.mark.parametrize("files, expected", [
    # Upward at module level: training (4) -> eval (6), the crossing issue 25 found.
    ({"fisjax/training/dagger.py": "from fisjax.eval import evaluate\n"},
     ["fisjax/training/dagger.py:1: fisjax.training.dagger (4 training) -> "
      "fisjax.eval.evaluate (6 eval): upward import"]),
    # Upward hidden in a function, `from pkg import submodule` read as the submodule.
    ({"fisjax/training/logger.py": "import os\n\ndef f():\n  from fisjax.datagen import collect\n"},
     ["fisjax/training/logger.py:4: fisjax.training.logger (4 training) -> "
      "fisjax.datagen.collect (7 datagen): upward import"]),
    # Between the independent groups of layer 1: sim -> data.
    ({"fisjax/sim/env.py": "import fisjax.data.rlds as r\n"},
     ["fisjax/sim/env.py:1: fisjax.sim.env (1 models/data/sim, fisjax.sim) -> fisjax.data.rlds "
      "(fisjax.data): import between independent groups of one layer"]),
    # A relative import that climbs out of its package: core -> sim.
    ({"fisjax/geometry.py": "from .sim import env\n"},
     ["fisjax/geometry.py:1: fisjax.geometry (0 core) -> fisjax.sim.env (1 models/data/sim): "
      "upward import"]),
    # Downward, but refused: eval -> training.
    ({"fisjax/eval/imitation.py": "from fisjax.training.trainer import data\n"},
     ["fisjax/eval/imitation.py:1: fisjax.eval.imitation -> fisjax.training.trainer: refused"]),
    # The root imports only core modules at module level (lazily, anything).
    ({"fisjax/__init__.py": "from fisjax import utils\nfrom fisjax.sim import env\n"
                            "def f():\n  from fisjax.datagen import collect\n"},
     ["fisjax/__init__.py:2: fisjax (root) -> fisjax.sim.env (1 models/data/sim): the package "
      "root imports only core modules"]),
    # A subpackage the table does not place.
    ({"fisjax/robots/arm.py": "import os\n"},
     ["fisjax/robots/__init__.py:1: fisjax.robots is in no layer",
      "fisjax/robots/arm.py:1: fisjax.robots.arm is in no layer"]),
])
def test_each_violation_fails_with_its_file_line_and_layers(tmp_path, files, expected):
  _package(tmp_path, {**CLEAN, **files})
  proc = _run(tmp_path)
  assert proc.returncode == 1, proc.stdout + proc.stderr
  lines = [line for line in proc.stdout.splitlines() if line]
  assert len(lines) == len(expected), proc.stdout
  for line, want in zip(lines, expected):
    assert line.startswith(want), (line, want)


def test_a_cycle_fails_even_within_one_group_and_through_functions(tmp_path):
  _package(tmp_path, {**CLEAN, **{
      "fisjax/models/pointcloud.py": "def fps():\n  from fisjax.models import fps_pallas\n",
      "fisjax/models/fps_pallas.py": "from fisjax.models import pointcloud\n",
      # A longer one, through a package __init__ named by `from fisjax.eval import name`.
      "fisjax/eval/__init__.py": "from fisjax.eval.report import table\n",
      "fisjax/eval/report.py": "import numpy\n\nfrom fisjax.eval.rollout import run\n",
      "fisjax/eval/rollout.py": "from fisjax.eval import resolve_tasks\n"}})
  proc = _run(tmp_path)
  assert proc.returncode == 1, proc.stdout + proc.stderr
  out = proc.stdout
  assert "import cycle among fisjax.eval, fisjax.eval.report, fisjax.eval.rollout:" in out
  for edge in ("fisjax/eval/__init__.py:1: fisjax.eval -> fisjax.eval.report",
               "fisjax/eval/report.py:3: fisjax.eval.report -> fisjax.eval.rollout",
               "fisjax/eval/rollout.py:1: fisjax.eval.rollout -> fisjax.eval",
               "fisjax/models/fps_pallas.py:1: fisjax.models.fps_pallas -> "
               "fisjax.models.pointcloud",
               "fisjax/models/pointcloud.py:2: fisjax.models.pointcloud -> "
               "fisjax.models.fps_pallas"):
    assert edge in out, edge
  assert "import cycle among fisjax.models.fps_pallas, fisjax.models.pointcloud:" in out
  assert "upward" not in out  # cycles alone: nothing crosses a layer
