"""The tasks of the simulated rig, one module each: `--task open_box | reorient | flip | pick_cube`.

    from adaptac_collect.sim.tasks import make_task, TaskConfig
    task = make_task(TaskConfig(name="flip"))
    rig_config = task.rig_config(SimRigConfig(), seed=3)   # the scene of episode seed 3
    rig = SimRig(rig_config); monitor = task.monitor(rig); expert = task.expert(rig, seed=3)
"""

from __future__ import annotations

import dataclasses
import importlib

from adaptac_collect.sim.tasks.base import STAGES, Task, TaskConfig, TaskError, TaskMonitor, TaskOutcome

TASKS = {  # name -> "module:class"
    "pick_cube": "adaptac_collect.sim.tasks.pick_cube:PickCube",
    "open_box": "adaptac_collect.sim.tasks.open_box:OpenBox",
    "reorient": "adaptac_collect.sim.tasks.reorient:Reorient",
    "flip": "adaptac_collect.sim.tasks.flip:Flip",
}
TASK_NAMES = tuple(TASKS)
PAPER_TASKS = ("open_box", "reorient", "flip")
LEGACY_ALIASES = {"demo": "pick_cube"}  # `record --rig sim` without --task records the pick demonstration

__all__ = ["PAPER_TASKS", "STAGES", "TASK_NAMES", "Task", "TaskConfig", "TaskError", "TaskMonitor", "TaskOutcome",
           "make_task", "resolve_task_name"]


def resolve_task_name(name: str) -> str:
    name = LEGACY_ALIASES.get(name, name)
    if name not in TASKS:
        raise TaskError(f"unknown sim task {name!r}: choose one of {', '.join(TASK_NAMES)}")
    return name


def make_task(config: TaskConfig | str) -> Task:
    if isinstance(config, str):
        config = TaskConfig(name=config)
    name = resolve_task_name(config.name)
    module_name, class_name = TASKS[name].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(dataclasses.replace(config, name=name))
