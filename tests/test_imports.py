"""What a policy needs on a robot's computer: no dataset libraries."""

import subprocess
import sys


def test_serving_a_policy_imports_no_dataset_library():
  # The policy reads only the normalisation and transforms of fisjax.data; tensorflow_datasets
  # (and TensorFlow through it) is the training loader's, and must not be needed to serve.
  code = ("import sys, fisjax.inference, fisjax.serve; "
          "print(sorted(m for m in ('tensorflow_datasets', 'tensorflow', 'pyarrow') "
          "if m in sys.modules))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_fisjax_data_names_resolve_lazily():
  import fisjax.data
  from fisjax.data import pipeline, rlds
  assert fisjax.data.make_train_loader is pipeline.make_train_loader
  assert fisjax.data.RldsSource is rlds.RldsSource
  for name in fisjax.data.__all__:
    assert getattr(fisjax.data, name) is not None
