"""Config loading, overrides and the XLA flag fisjax sets before JAX starts."""

import os
import subprocess
import sys

import pytest

import fisjax
from fisjax import _xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["tiny", "fis7b", "sim_gpu"])
def test_configs_load(name):
  config = fisjax.load_config(os.path.join(ROOT, "configs", f"{name}.py"))
  assert config.model.s1_blocks < config.model.llm.depth
  assert config.model.image_size % config.model.vision.patch_size == 0


def test_a_config_built_on_another_passes_its_option_on():
  # configs/sim_gpu.py is tiny.py's config for the same option, resized: ":dagger" adds the
  # DAgger round's dataset there as in tiny.py.
  tiny = fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py:dagger"))
  gpu = fisjax.load_config(os.path.join(ROOT, "configs", "sim_gpu.py:dagger"))
  assert [d.name for d in gpu.data.datasets] == [d.name for d in tiny.data.datasets] == [
      "fisjax_sim", "fisjax_sim_dagger"]
  assert (gpu.data.batch_size, tiny.data.batch_size) == (64, 16)
  with pytest.raises(ValueError, match=r"sim_gpu.py:dager \(options as tiny.py's\).*dager"):
    fisjax.load_config(os.path.join(ROOT, "configs", "sim_gpu.py:dager"))


def test_the_wrist_option_renders_both_views_into_a_dataset_of_its_own():
  # The collection renders config.model.cameras; a two-view dataset beside the one-view one in
  # the same folder would be refused by train.py, so ":wrist" reads (and builds) its own.
  gpu = fisjax.load_config(os.path.join(ROOT, "configs", "sim_gpu.py:wrist"))
  plain = fisjax.load_config(os.path.join(ROOT, "configs", "sim_gpu.py"))
  assert (gpu.model.cameras, plain.model.cameras) == (("front", "wrist"), ("front",))
  assert (gpu.data.datasets[0].data_dir, plain.data.datasets[0].data_dir) == ("data_wrist", "data")
  with pytest.raises(ValueError, match=r"tiny.py:wrist,oracle: .*at most one of them"):
    fisjax.load_config(os.path.join(ROOT, "configs", "tiny.py:wrist,oracle"))


def test_bare_name_and_overrides():
  config = fisjax.load_config("tiny", {"model.s1_blocks": 3, "train": {"steps": 7}})
  assert config.model.s1_blocks == 3 and config.train.steps == 7


def test_unknown_override_names_the_key():
  with pytest.raises(KeyError, match=r"s1_blokcs.*valid keys"):
    fisjax.load_config("tiny", {"model.s1_blokcs": 3})


def test_train_flags_reach_one_dataset_of_the_tuple():
  # config.data.datasets is a tuple of ConfigDicts: train.py's parser (ml_collections'
  # config_flags) indexes it, as configs/tiny.py's data_dir comment tells users.
  from absl import flags as absl_flags
  from ml_collections import config_flags

  path = os.path.join(ROOT, "configs", "tiny.py")
  argv = ["train.py", f"--config={path}", "--config.data.datasets[0].data_dir=/elsewhere",
          "--config.data.datasets[0].weight=0.5"]
  values = absl_flags.FlagValues()
  config_flags.DEFINE_config_file("config", path, flag_values=values, sys_argv=argv)
  values(argv)
  dataset = values.config.data.datasets[0]
  assert (dataset.data_dir, dataset.weight, dataset.name) == ("/elsewhere", 0.5, "fisjax_sim")


def test_missing_config_file():
  with pytest.raises(FileNotFoundError, match="nope.py"):
    fisjax.load_config("configs/nope.py")


def test_xla_flag_appended_without_clobbering_user_flags():
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=8"}
  _xla_flags.apply(env)
  assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=8",
                                      "--xla_cpu_use_fusion_emitters=false"]
  env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
  _xla_flags.apply(env)  # the user's own choice wins
  assert env["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_xla_flag_only_for_jaxlib_versions_that_know_it():
  # jaxlib 0.11's XLA aborts on the unknown flag at backend start.
  assert _xla_flags.default_flags((0, 10)) == ("--xla_cpu_use_fusion_emitters=false",)
  assert _xla_flags.default_flags((0, 11)) == ()
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=8"}
  _xla_flags.apply(env, flags=_xla_flags.default_flags((1, 2)))
  assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=8"


def test_import_sets_flag_in_a_fresh_process():
  code = ("import os, fisjax, jax; jax.numpy.zeros(1).block_until_ready(); "
          "print(os.environ['XLA_FLAGS'])")
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                       text=True, check=True).stdout
  assert "--xla_cpu_use_fusion_emitters=false" in out.split()


def test_fps_field():
  from fisjax.models import check_config
  assert fisjax.load_config("tiny").model.pointcloud.fps == "xla"
  assert fisjax.load_config("fis7b").model.pointcloud.fps == "auto"  # Pallas on the GPU
  config = fisjax.load_config("tiny", {"model.pointcloud.fps": "cuda"})
  with pytest.raises(ValueError, match=r"config\.model\.pointcloud\.fps: expected one of "
                                       r"\('xla', 'pallas', 'auto'\), got 'cuda'"):
    check_config(config.model)
  del config.model.pointcloud["fps"]  # a config saved before the field existed
  check_config(config.model)


def test_parse_overrides_reads_literals_and_bare_strings():
  got = fisjax.parse_overrides(["model.s1_blocks=4", "train.learning_rate=2e-5",
                                "model.vision.pack_points=False", "model.cameras=('front',)",
                                "model.diffusion.sample_timesteps=ddim20"])
  assert got == {"model.s1_blocks": 4, "train.learning_rate": 2e-5,
                 "model.vision.pack_points": False, "model.cameras": ("front",),
                 "model.diffusion.sample_timesteps": "ddim20"}
  with pytest.raises(ValueError, match="expected FIELD=VALUE, got 'model.s1_blocks'"):
    fisjax.parse_overrides(["model.s1_blocks"])
