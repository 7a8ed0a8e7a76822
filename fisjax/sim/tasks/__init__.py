"""The ten tasks of the suite, named after the paper's RLBench tasks.

To add a task: write ``fisjax/sim/tasks/<name>.py`` with one :class:`base.Task` subclass (see
``close_box.py`` for an articulated task, ``phone_on_base.py`` for pick and place) and add its
class to ``_IMPLEMENTED`` below. ``docs/sim.md`` describes the pattern.
"""

from __future__ import annotations

import importlib

from fisjax.sim.tasks.base import Task

#: The ten task names, in the paper's order.
TASKS = ("close_box", "close_laptop_lid", "toilet_seat_down", "sweep_to_dustpan", "close_fridge",
         "phone_on_base", "take_umbrella_out", "frame_off_hanger", "wine_at_rack", "water_plants")

# name -> "module:Class" of the tasks written so far.
_IMPLEMENTED = {
    "close_box": "fisjax.sim.tasks.close_box:CloseBox",
    "close_laptop_lid": "fisjax.sim.tasks.close_laptop_lid:CloseLaptopLid",
    "toilet_seat_down": "fisjax.sim.tasks.toilet_seat_down:ToiletSeatDown",
    "sweep_to_dustpan": "fisjax.sim.tasks.sweep_to_dustpan:SweepToDustpan",
    "close_fridge": "fisjax.sim.tasks.close_fridge:CloseFridge",
    "phone_on_base": "fisjax.sim.tasks.phone_on_base:PhoneOnBase",
    "frame_off_hanger": "fisjax.sim.tasks.frame_off_hanger:FrameOffHanger",
    "take_umbrella_out": "fisjax.sim.tasks.take_umbrella_out:TakeUmbrellaOut",
    "wine_at_rack": "fisjax.sim.tasks.wine_at_rack:WineAtRack",
    "water_plants": "fisjax.sim.tasks.water_plants:WaterPlants",
}


def get_task(name: str) -> type[Task]:
  """The :class:`Task` subclass of a task name.

  Raises:
    ValueError: ``name`` is not one of :data:`TASKS`.
    NotImplementedError: the task is in the suite but not written yet.
  """
  if name not in TASKS:
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
  if name not in _IMPLEMENTED:
    raise NotImplementedError(
        f"task {name!r} is part of the suite but not implemented yet "
        f"(implemented: {', '.join(sorted(_IMPLEMENTED))})")
  module, cls = _IMPLEMENTED[name].split(":")
  return getattr(importlib.import_module(module), cls)


def implemented() -> tuple[str, ...]:
  """Names of the tasks that :func:`get_task` can build now, in :data:`TASKS` order."""
  return tuple(t for t in TASKS if t in _IMPLEMENTED)
