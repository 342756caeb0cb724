"""Pick: lift the rig's first object (by default the cylinder of DEFAULT_OBJECTS) off the table: the sim rig's
original closed-loop benchmark task. The scene is the rig config as given (object placement jitter from the seed);
the goal is the lift check of `adaptac_collect.sim.task_check` (held >= lift_threshold_m above its rest for
lift_hold_s, in the hand); the expert is the repeating `ScriptedOperator` pick motion."""

from __future__ import annotations

import dataclasses

import numpy as np

from adaptac_collect.sim.config import SimRigConfig
from adaptac_collect.sim.scripted_operator import ScriptedOperator
from adaptac_collect.sim.tasks.base import Expert, Segment, Task, TaskError


class PickCube(Task):
    name = "pick_cube"
    release_required = False  # the object is lifted in the hand
    noisy_depth = False  # the closed-loop pick benchmark's clean depth, as before the tasks existed
    manipulate_threshold = 0.01  # m of lift

    def scene(self, sim: SimRigConfig, rng: np.random.Generator) -> SimRigConfig:
        if self.config.object is not None:
            sim = dataclasses.replace(sim, objects=(self.config.object, *sim.objects[1:]))
        if not sim.objects:
            raise TaskError("task 'pick_cube' needs an object on the rig (sim.objects is empty)")
        return sim

    def rig_config(self, sim: SimRigConfig, seed: int) -> SimRigConfig:
        config = super().rig_config(sim, seed)
        self.object_name = config.objects[0].name
        return config

    @property
    def hold_s(self) -> float:
        return self.config.lift_hold_s

    def object_state(self, sim) -> np.ndarray:
        self.object_name = sim.config.objects[0].name
        return np.array([sim.object_pose(self.object_name)[2]])

    def goal(self, sim, start_state: np.ndarray) -> tuple[bool, str]:
        lift = float(sim.object_pose(self.object_name)[2] - start_state[0])
        return lift >= self.config.lift_threshold_m, f"{self.object_name!r} {100 * lift:.1f} cm above its rest"

    def expert(self, sim, seed: int) -> Expert:
        return _PickExpert(sim, self, seed)


class _PickExpert(Expert):
    """The rig's scripted operator, unchanged (open loop, one pick every period)."""

    def __init__(self, sim, task: Task, seed: int):
        self.operator = ScriptedOperator(sim.config)
        super().__init__(sim, task, seed)

    def act(self, t_s: float):
        self.stage_name = self.operator.phase(t_s)[0]
        return self.operator.target(t_s)

    def script(self):
        yield Segment("pick", self.operator.config.period_s, lambda s: self.operator.target(s))
