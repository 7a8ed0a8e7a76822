"""Open X-Embodiment / DROID mappings on fake datasets written in each dataset's feature spec
(names, dtypes, shapes, nesting as in its published features.json) through the real tfds
writer and reader; mapped actions, states, images and text against hand computations."""

import _data_fixtures as fx
import numpy as np
import pytest
import tensorflow_datasets as tfds

from fisjax.data import images as image_ops
from fisjax.data import oxe, rlds_writer
from fisjax.data.pipeline import dataset_entries, open_datasets

f = tfds.features
T = 5  # steps per episode
# RT-1 style relative gripper commands (+1 close, -1 open) and the absolute state they leave
# the gripper in (1 open): closed by step 1, reopened at step 3.
COMMAND = np.array([0.0, 1.0, 0.0, -1.0, 0.0], np.float32)
OPEN = np.array([1.0, 0.0, 0.0, 1.0, 1.0], np.float32)


def _img(shape):
  return f.Image(shape=shape, dtype=np.uint8, encoding_format="jpeg")


def _t(*shape, dtype=np.float32):
  return f.Tensor(shape=shape, dtype=dtype)


def _rlds(steps: dict, metadata: dict | None = None) -> f.FeaturesDict:
  fields = {"steps": f.Dataset({**steps, "is_first": np.bool_, "is_last": np.bool_,
                                "is_terminal": np.bool_, "reward": f.Scalar(np.float32)})}
  if metadata:
    fields["episode_metadata"] = f.FeaturesDict(metadata)
  return f.FeaturesDict(fields)


def _frames(i, shape):
  rng = np.random.default_rng(i * 7 + shape[0])
  return rng.integers(0, 256, (T, *shape), dtype=np.uint8)


def _vec(i, d, dtype=np.float32, scale=1.0):
  return (np.random.default_rng(100 + i * 11 + d).normal(size=(T, d)) * scale).astype(dtype)


# name -> (features, episode(i) -> stacked episode, cameras, hand(i, episode) -> (action, state,
# texts, {camera: images [T, H, W, 3]}))
def _fractal():
  features = _rlds({
      "observation": f.FeaturesDict({
          "image": _img((256, 320, 3)), "base_pose_tool_reached": _t(7),
          "gripper_closed": _t(1), "natural_language_instruction": f.Text(),
          "natural_language_embedding": _t(512)}),
      "action": f.FeaturesDict({
          "world_vector": _t(3), "rotation_delta": _t(3), "gripper_closedness_action": _t(1),
          "terminate_episode": _t(3, dtype=np.int32), "base_displacement_vector": _t(2),
          "base_displacement_vertical_rotation": _t(1)})})

  def episode(i):
    obs = {"image": _frames(i, (256, 320, 3)), "base_pose_tool_reached": _vec(i, 7),
           "gripper_closed": _vec(i, 1), "natural_language_instruction": f"pick {i}",
           "natural_language_embedding": np.zeros((T, 512), np.float32)}
    act = {"world_vector": _vec(i, 3), "rotation_delta": _vec(i, 4)[:, :3],
           "gripper_closedness_action": COMMAND[:, None],
           "terminate_episode": np.zeros((T, 3), np.int32),
           "base_displacement_vector": _vec(i, 2), "base_displacement_vertical_rotation":
           _vec(i, 5)[:, :1]}
    return {"steps": {"observation": obs, "action": act}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a["world_vector"], a["rotation_delta"], OPEN[:, None]], 1)
    state = np.concatenate([o["base_pose_tool_reached"], o["gripper_closed"]], 1)
    return action, state, [f"pick {i}"] * T, {"front": o["image"]}
  return features, episode, ("front",), hand


def _kuka():
  z = lambda *shape: f.Tensor(shape=shape, dtype=np.float32,
                              encoding=tfds.features.Encoding.ZLIB)
  features = _rlds({
      "observation": f.FeaturesDict({
          "image": _img((512, 640, 3)), "clip_function_input/base_pose_tool_reached": z(7),
          "clip_function_input/workspace_bounds": z(3, 3), "gripper_closed": z(1),
          "height_to_bottom": z(1), "natural_language_instruction": f.Text(),
          "natural_language_embedding": _t(512)}),
      "action": f.FeaturesDict({
          "world_vector": _t(3), "rotation_delta": _t(3), "gripper_closedness_action": _t(1),
          "terminate_episode": _t(3, dtype=np.int32), "base_displacement_vector": _t(2),
          "base_displacement_vertical_rotation": _t(1)})})

  def episode(i):
    obs = {"image": _frames(i, (512, 640, 3)),
           "clip_function_input/base_pose_tool_reached": _vec(i, 7),
           "clip_function_input/workspace_bounds": np.zeros((T, 3, 3), np.float32),
           "gripper_closed": _vec(i, 1), "height_to_bottom": _vec(i, 2)[:, :1],
           "natural_language_instruction": "pick anything",
           "natural_language_embedding": np.zeros((T, 512), np.float32)}
    act = {"world_vector": _vec(i, 3), "rotation_delta": _vec(i, 4)[:, :3],
           "gripper_closedness_action": COMMAND[:, None],
           "terminate_episode": np.zeros((T, 3), np.int32),
           "base_displacement_vector": _vec(i, 2), "base_displacement_vertical_rotation":
           _vec(i, 5)[:, :1]}
    return {"steps": {"observation": obs, "action": act}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a["world_vector"], a["rotation_delta"], OPEN[:, None]], 1)
    state = np.concatenate([o["clip_function_input/base_pose_tool_reached"],
                            o["gripper_closed"]], 1)
    return action, state, ["pick anything"] * T, {"front": o["image"]}
  return features, episode, ("front",), hand


def _bridge_oxe():
  features = _rlds({
      "observation": f.FeaturesDict({
          "image": _img((256, 256, 3)), "state": _t(7),
          "natural_language_instruction": f.Text(), "natural_language_embedding": _t(512)}),
      "action": f.FeaturesDict({
          "world_vector": _t(3), "rotation_delta": _t(3), "open_gripper": np.bool_,
          "terminate_episode": np.float32})})

  def episode(i):
    obs = {"image": _frames(i, (256, 256, 3)), "state": _vec(i, 7),
           "natural_language_instruction": f"put {i}",
           "natural_language_embedding": np.zeros((T, 512), np.float32)}
    act = {"world_vector": _vec(i, 3), "rotation_delta": _vec(i, 4)[:, :3],
           "open_gripper": OPEN > 0, "terminate_episode": np.zeros(T, np.float32)}
    return {"steps": {"observation": obs, "action": act}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a["world_vector"], a["rotation_delta"], OPEN[:, None]], 1)
    s = o["state"]
    state = np.concatenate([s[:, :6], np.zeros((T, 1)), s[:, 6:]], 1)
    return action, state, [f"put {i}"] * T, {"front": o["image"]}
  return features, episode, ("front",), hand


def _taco_play():
  features = _rlds({
      "observation": f.FeaturesDict({
          "rgb_static": _img((150, 200, 3)), "rgb_gripper": _img((84, 84, 3)),
          "depth_static": _t(150, 200), "depth_gripper": _t(84, 84), "robot_obs": _t(15),
          "natural_language_instruction": f.Text(), "natural_language_embedding": _t(512),
          "structured_language_instruction": f.Text()}),
      "action": f.FeaturesDict({
          "actions": _t(7), "rel_actions_world": _t(7), "rel_actions_gripper": _t(7),
          "terminate_episode": np.float32})})
  gripper = np.array([1, -1, -1, 1, 1], np.float32)  # taco: +1 open, -1 close

  def episode(i):
    rel = _vec(i, 7)
    rel[:, 6] = gripper
    obs = {"rgb_static": _frames(i, (150, 200, 3)), "rgb_gripper": _frames(i, (84, 84, 3)),
           "depth_static": np.ones((T, 150, 200), np.float32),
           "depth_gripper": np.ones((T, 84, 84), np.float32), "robot_obs": _vec(i, 15),
           "natural_language_instruction": f"open drawer {i}",
           "natural_language_embedding": np.zeros((T, 512), np.float32),
           "structured_language_instruction": "open_drawer"}
    act = {"actions": _vec(i, 8)[:, :7], "rel_actions_world": rel,
           "rel_actions_gripper": _vec(i, 9)[:, :7], "terminate_episode": np.zeros(T, np.float32)}
    return {"steps": {"observation": obs, "action": act}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    rel = a["rel_actions_world"]
    action = np.concatenate([rel[:, :6], np.array([1, 0, 0, 1, 1.0])[:, None]], 1)
    r = o["robot_obs"]
    state = np.concatenate([r[:, :6], np.zeros((T, 1)), r[:, 7:8]], 1)
    return action, state, [f"open drawer {i}"] * T, {"front": o["rgb_static"],
                                                      "wrist": o["rgb_gripper"]}
  return features, episode, ("front", "wrist"), hand


def _jaco_play():
  features = _rlds({
      "observation": f.FeaturesDict({
          "image": _img((224, 224, 3)), "image_wrist": _img((224, 224, 3)),
          "end_effector_cartesian_pos": _t(7), "end_effector_cartesian_velocity": _t(6),
          "joint_pos": _t(8), "natural_language_instruction": f.Text(),
          "natural_language_embedding": _t(512)}),
      "action": f.FeaturesDict({
          "world_vector": _t(3), "gripper_closedness_action": _t(1),
          "terminate_episode": _t(3, dtype=np.int32)})})

  def episode(i):
    obs = {"image": _frames(i, (224, 224, 3)), "image_wrist": _frames(i + 50, (224, 224, 3)),
           "end_effector_cartesian_pos": _vec(i, 7),
           "end_effector_cartesian_velocity": _vec(i, 6), "joint_pos": _vec(i, 8),
           "natural_language_instruction": f"pick milk {i}",
           "natural_language_embedding": np.zeros((T, 512), np.float32)}
    act = {"world_vector": _vec(i, 3), "gripper_closedness_action": COMMAND[:, None],
           "terminate_episode": np.zeros((T, 3), np.int32)}
    return {"steps": {"observation": obs, "action": act}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a["world_vector"], np.zeros((T, 3)), OPEN[:, None]], 1)
    p = o["end_effector_cartesian_pos"]
    state = np.concatenate([p[:, :6], np.zeros((T, 1)), p[:, 6:]], 1)
    return action, state, [f"pick milk {i}"] * T, {"front": o["image"],
                                                   "wrist": o["image_wrist"]}
  return features, episode, ("front", "wrist"), hand


def _language_table():
  features = _rlds({
      "observation": f.FeaturesDict({
          "rgb": _img((360, 640, 3)), "effector_translation": _t(2),
          "effector_target_translation": _t(2), "instruction": _t(512, dtype=np.int32)}),
      "action": _t(2)})

  def episode(i):
    text = f"push the block {i} left"
    codes = np.zeros((T, 512), np.int32)
    codes[:, :len(text)] = [ord(c) for c in text]
    obs = {"rgb": _frames(i, (360, 640, 3)), "effector_translation": _vec(i, 2),
           "effector_target_translation": _vec(i, 3)[:, :2], "instruction": codes}
    return {"steps": {"observation": obs, "action": _vec(i, 4)[:, :2]}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a, np.zeros((T, 4)), np.ones((T, 1))], 1)
    state = np.concatenate([o["effector_translation"], np.zeros((T, 6))], 1)
    return action, state, [f"push the block {i} left"] * T, {"front": o["rgb"]}
  return features, episode, ("front",), hand


def _droid():
  img = _img((180, 320, 3))
  f64 = lambda d: _t(d, dtype=np.float64)
  features = _rlds({
      "observation": f.FeaturesDict({
          "exterior_image_1_left": img, "exterior_image_2_left": img, "wrist_image_left": img,
          "cartesian_position": f64(6), "gripper_position": f64(1), "joint_position": f64(7)}),
      "action_dict": f.FeaturesDict({
          "cartesian_position": f64(6), "cartesian_velocity": f64(6), "gripper_position": f64(1),
          "gripper_velocity": f64(1), "joint_position": f64(7), "joint_velocity": f64(7)}),
      "action": f64(7), "discount": f.Scalar(np.float32), "language_instruction": f.Text(),
      "language_instruction_2": f.Text(), "language_instruction_3": f.Text()},
      metadata={"file_path": f.Text(), "recording_folderpath": f.Text()})

  def episode(i):
    obs = {"exterior_image_1_left": _frames(i, (180, 320, 3)),
           "exterior_image_2_left": _frames(i + 50, (180, 320, 3)),
           "wrist_image_left": _frames(i + 90, (180, 320, 3)),
           "cartesian_position": _vec(i, 6, np.float64), "gripper_position":
           np.linspace(0, 1, T)[:, None], "joint_position": _vec(i, 7, np.float64)}
    act = {"cartesian_position": _vec(i, 8, np.float64)[:, :6],
           "cartesian_velocity": _vec(i, 9, np.float64)[:, :6],
           "gripper_position": np.array([0, 0, 1, 1, 0.25])[:, None],
           "gripper_velocity": np.zeros((T, 1)), "joint_position": _vec(i, 10, np.float64)[:, :7],
           "joint_velocity": np.zeros((T, 7))}
    return {"steps": {"observation": obs, "action_dict": act,
                      "action": _vec(i, 11, np.float64)[:, :7],
                      "language_instruction": f"wipe the table {i}",
                      "language_instruction_2": "", "language_instruction_3": ""},
            "episode_metadata": {"file_path": f"ep{i}", "recording_folderpath": f"rec{i}"}}

  def hand(i, ep):
    s = ep["steps"]
    o, a = s["observation"], s["action_dict"]
    action = np.concatenate([a["cartesian_velocity"], 1 - a["gripper_position"]], 1)
    state = np.concatenate([o["cartesian_position"], np.zeros((T, 1)), o["gripper_position"]],
                           1)
    return action, state, [f"wipe the table {i}"] * T, {
        "front": o["exterior_image_1_left"], "secondary": o["exterior_image_2_left"],
        "wrist": o["wrist_image_left"]}
  return features, episode, ("front", "secondary", "wrist"), hand


def _bridge_orig():
  img = _img((256, 256, 3))
  features = _rlds({
      "observation": f.FeaturesDict({"image_0": img, "image_1": img, "image_2": img,
                                     "image_3": img, "state": _t(7)}),
      "action": _t(7), "language_instruction": f.Text(), "discount": f.Scalar(np.float32)},
      metadata={"file_path": f.Text(), "has_image_0": np.bool_, "has_image_1": np.bool_,
                "has_image_2": np.bool_, "has_image_3": np.bool_, "has_language": np.bool_})
  opening = np.array([1.0, 0.6, 0.02, 0.5, 0.97], np.float32)  # continuous, 1 = open

  def episode(i):
    obs = {f"image_{k}": _frames(i + 10 * k, (256, 256, 3)) for k in range(4)}
    obs["state"] = _vec(i, 7)
    action = _vec(i, 8)[:, :7]
    action[:, 6] = opening
    return {"steps": {"observation": obs, "action": action,
                      "language_instruction": f"put the spoon {i}"},
            "episode_metadata": {"file_path": f"ep{i}", "has_image_0": True,
                                 "has_image_1": True, "has_image_2": True,
                                 "has_image_3": True, "has_language": True}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    action = np.concatenate([a[:, :6], np.array([1, 0, 0, 1, 1.0])[:, None]], 1)
    s = o["state"]
    state = np.concatenate([s[:, :6], np.zeros((T, 1)), s[:, 6:]], 1)
    return action, state, [f"put the spoon {i}"] * T, {"front": o["image_0"],
                                                       "secondary": o["image_1"]}
  return features, episode, ("front", "secondary"), hand


def _euler(q):
  """Roll, pitch, yaw of (x, y, z, w) quaternions by SciPy (R = Rz Ry Rx: extrinsic xyz)."""
  from scipy.spatial.transform import Rotation
  return Rotation.from_quat(q).as_euler("xyz")


def _external(state_dim, action_dim, hand_state, hand_action, wrist=True,
              image=(128, 128, 3)):
  """A "converted externally to RLDS" layout: image [+ wrist_image], state, action [A],
  language_instruction; reward, discount; episode_metadata/file_path."""
  obs = {"image": _img(image), "state": _t(state_dim)}
  if wrist:
    obs["wrist_image"] = _img(image)
  features = _rlds({"observation": f.FeaturesDict(obs), "action": _t(action_dim),
                    "language_instruction": f.Text(), "discount": f.Scalar(np.float32)},
                   metadata={"file_path": f.Text()})
  cameras = ("front", "wrist") if wrist else ("front",)

  def episode(i):
    o = {"image": _frames(i, image), "state": _vec(i, state_dim)}
    if wrist:
      o["wrist_image"] = _frames(i + 5, image)
    action = _vec(i, action_dim + 20)[:, :action_dim]
    action[:, -1] = [1, 0, -1, 0.5, 1][:T]  # gripper commands: closed, open, both clips
    return {"steps": {"observation": o, "action": action, "language_instruction": f"do {i}"},
            "episode_metadata": {"file_path": f"ep{i}"}}

  def hand(i, ep):
    o, a = ep["steps"]["observation"], ep["steps"]["action"]
    images = {"front": o["image"], **({"wrist": o["wrist_image"]} if wrist else {})}
    return hand_action(a, o["state"]), hand_state(o["state"]), [f"do {i}"] * T, images
  return lambda: (features, episode, cameras, hand)


def _rt1_family(obs_extra, action_extra, hand_state, hand_action, cameras):
  """The RT-1-style layout: observation/<cameras>, natural_language_instruction, embedding;
  action/world_vector, rotation_delta + ``action_extra``, terminate_episode."""
  def spec():
    obs = {key: _img((96, 128, 3)) for key in cameras.values()}
    obs.update({k: _t(*shape) for k, shape in obs_extra.items()})
    obs.update({"natural_language_instruction": f.Text(), "natural_language_embedding": _t(512)})
    act = {"world_vector": _t(3), "rotation_delta": _t(3), "terminate_episode": np.float32}
    act.update(action_extra)
    features = _rlds({"observation": f.FeaturesDict(obs), "action": f.FeaturesDict(act)})

    def episode(i):
      o = {key: _frames(i + k, (96, 128, 3)) for k, key in enumerate(cameras.values())}
      o.update({k: _vec(i, shape[0] if shape else 1).reshape(T, *shape)
                for k, shape in obs_extra.items()})
      o.update({"natural_language_instruction": f"route {i}",
                "natural_language_embedding": np.zeros((T, 512), np.float32)})
      a = {"world_vector": _vec(i, 3), "rotation_delta": _vec(i, 4)[:, :3],
           "terminate_episode": np.zeros(T, np.float32)}
      for key, feature in action_extra.items():
        a[key] = (OPEN > 0 if feature is np.bool_
                  else np.array([1, 0, -1, 0.5, 1], np.float32).reshape(T, *feature.shape))
      return {"steps": {"observation": o, "action": a}}

    def hand(i, ep):
      o, a = ep["steps"]["observation"], ep["steps"]["action"]
      return (hand_action(a), hand_state(o), [f"route {i}"] * T,
              {cam: o[key] for cam, key in cameras.items()})
    return features, episode, tuple(cameras), hand
  return spec


def _cat(*xs):
  return np.concatenate([np.asarray(x, np.float64).reshape(T, -1) for x in xs], axis=1)


Z = np.zeros((T, 1))
CLOSED = np.array([1, 0, -1, 0.5, 1.0])[:, None]  # the fakes' gripper column
OPEN_OF_CLOSED = 1 - np.clip(CLOSED, 0, 1)
MORE_SPECS = {
    "berkeley_cable_routing": _rt1_family(
        {"robot_state": (7,)}, {},
        lambda o: _cat(o["robot_state"], Z), lambda a: _cat(a["world_vector"],
                                                             a["rotation_delta"], Z),
        {"front": "image", "secondary": "top_image", "wrist": "wrist45_image"}),
    "roboturk": _rt1_family(
        {}, {"gripper_closedness_action": _t(1)}, lambda o: np.zeros((T, 8)),
        lambda a: _cat(a["world_vector"], a["rotation_delta"], OPEN_OF_CLOSED),
        {"front": "front_rgb"}),
    "viola": _rt1_family(
        {"joint_states": (7,), "gripper_states": (1,)},
        {"gripper_closedness_action": f.Scalar(np.float32)},
        lambda o: _cat(o["joint_states"], o["gripper_states"]),
        lambda a: _cat(a["world_vector"], a["rotation_delta"], OPEN_OF_CLOSED),
        {"front": "agentview_rgb", "wrist": "eye_in_hand_rgb"}),
    "toto": _rt1_family(
        {"state": (7,)}, {"open_gripper": np.bool_}, lambda o: _cat(o["state"], Z),
        lambda a: _cat(a["world_vector"], a["rotation_delta"], OPEN), {"front": "image"}),
    "stanford_hydra_dataset_converted_externally_to_rlds": _external(
        27, 7, lambda s: _cat(s[:, :3], s[:, 7:10], Z, s[:, 24]),
        lambda a, s: _cat(a[:, :6], 1 - a[:, 6])),
    "austin_buds_dataset_converted_externally_to_rlds": _external(
        24, 7, lambda s: s[:, :8], lambda a, s: _cat(a[:, :6], OPEN_OF_CLOSED)),
    "furniture_bench_dataset_converted_externally_to_rlds": _external(
        35, 8, lambda s: _cat(s[:, :7], s[:, 34]),
        lambda a, s: _cat(a[:, :3], _euler(a[:, 3:7]), OPEN_OF_CLOSED), image=(224, 224, 3)),
    "ucsd_kitchen_dataset_converted_externally_to_rlds": _external(
        21, 8, lambda s: _cat(s[:, :7], Z), lambda a, s: a[:, :7], wrist=False),
    "austin_sailor_dataset_converted_externally_to_rlds": _external(
        8, 7, lambda s: s, lambda a, s: _cat(a[:, :6], OPEN_OF_CLOSED)),
    "austin_sirius_dataset_converted_externally_to_rlds": _external(
        8, 7, lambda s: s, lambda a, s: _cat(a[:, :6], OPEN_OF_CLOSED)),
    "dlr_edan_shared_control_converted_externally_to_rlds": _external(
        7, 7, lambda s: _cat(s, Z), lambda a, s: _cat(a[:, :6], 1 - a[:, 6]), wrist=False),
    "iamlab_cmu_pickup_insert_converted_externally_to_rlds": _external(
        20, 8, lambda s: s[:, :8], lambda a, s: _cat(a[:, :3], _euler(a[:, 3:7]), a[:, 7])),
    "utaustin_mutex": _external(24, 7, lambda s: s[:, :8],
                                lambda a, s: _cat(a[:, :6], OPEN_OF_CLOSED)),
    "berkeley_fanuc_manipulation": _external(
        13, 6, lambda s: _cat(s[:, :6], Z, s[:, 6]), lambda a, s: _cat(a, 1 - s[:, 6])),
    "cmu_stretch": _external(4, 8, lambda s: _cat(s[:, :3], np.zeros((T, 4)), s[:, 3]),
                             lambda a, s: a[:, :7], wrist=False),
}


SPECS = {"kuka": _kuka, "bridge_orig": _bridge_orig, "fractal20220817_data": _fractal,
         "bridge_oxe": _bridge_oxe, "taco_play": _taco_play, "jaco_play": _jaco_play,
         "language_table": _language_table, "droid": _droid, **MORE_SPECS}


@pytest.mark.parametrize("name", sorted(SPECS))
def test_mapping_equals_hand_computation(tmp_path, name):
  features, episode, cameras, hand = SPECS[name]()
  episodes = [episode(i) for i in range(2)]
  rlds_writer.write_rlds_dataset(tmp_path, name, iter(episodes), features)
  config = fx.tiny_config(tmp_path, name=name, mapping=name, image_size="any")
  config.model.cameras = cameras
  config.model.state_dim = oxe.STATE_DIM
  config.model.system1_inputs = ("image", "state")
  (d,) = open_datasets(config, dataset_entries(config.data), log=lambda _: None)
  try:
    mapped = list(d.read_action_state())
    block = d.block(d.block_key(0, 0))
  finally:
    d.close()
  size = config.model.image_size
  for k, i in enumerate(block.episode_ids):
    want_action, want_state, texts, images = hand(int(i), episodes[int(i)])
    action, state = mapped[int(i)]
    np.testing.assert_allclose(action, want_action, rtol=0, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(state, want_state, rtol=0, atol=1e-6, err_msg=name)
    rows = slice(block.starts[k], block.starts[k] + block.lengths[k])
    assert list(block.instructions[rows]) == texts
    for camera in cameras:
      np.testing.assert_array_equal(block.images[camera][rows],
                                    image_ops.resize(images[camera], size), err_msg=camera)


def test_gripper_conventions_by_hand():
  np.testing.assert_array_equal(oxe.rel2abs_gripper(COMMAND), OPEN)
  np.testing.assert_array_equal(oxe.rel2abs_gripper(np.zeros(3)), np.ones(3))  # never moved
  np.testing.assert_array_equal(oxe.rel2abs_gripper([0, -1, 0]), [0, 1, 1])  # opened at 1
  np.testing.assert_array_equal(oxe.binarize_gripper([1, 0.5, 0.0, 0.02, 0.6, 0.97]),
                                [1, 0, 0, 0, 1, 1])


def test_named_mixtures():
  import fisjax
  data = fisjax.load_config("tiny", {"data.mixture": "oxe_magic_sop",
                                     "data.mixture_data_dir": "/oxe"}).data
  with pytest.raises(ValueError, match=r"unknown mixture 'oxe_magic_sop'.*Did you mean "
                                       r"'oxe_magic_soup'"):
    dataset_entries(data)
  data.mixture = "oxe_magic_soup"
  with pytest.raises(ValueError, match=r"datasets \['berkeley_autolab_ur5', "):
    dataset_entries(data)
  data.mixture_skip = tuple(m for m, _ in oxe.OXE_MAGIC_SOUP if m not in oxe.OXE_MAPPINGS)
  entries = dataset_entries(data)
  assert [(e["name"], e["weight"]) for e in entries] == [
      (m, w) for m, w in oxe.OXE_MAGIC_SOUP if m in oxe.OXE_MAPPINGS]
  assert all(e["data_dir"] == "/oxe" and e["mapping"] == e["name"] for e in entries)
  for mixture in oxe.MIXTURES.values():
    names = [m for m, _ in mixture]
    assert len(set(names)) == len(names) and all(w > 0 for _, w in mixture)
  assert oxe.canonical("fractal") == "fractal20220817_data"
