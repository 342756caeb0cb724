"""A task episode driven in-process (lockstep, no camera, no recorder): the scripted expert, nothing at all, or the
expert's arm motion with the hand held open. What the expert benchmark and the task tests measure success with."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from adaptac_collect.sim.config import SimRigConfig
from adaptac_collect.sim.scripted_operator import OPEN_HAND_Q
from adaptac_collect.sim.tasks.base import TaskConfig, TaskMonitor, TaskOutcome

MODES = ("expert", "nothing", "open_hand")
TICK_S = 0.05  # how often the expert is asked and the check samples (the recorder ticks faster)


def scripted_rollout(config: TaskConfig, seed: int, mode: str = "expert",
                     rig_config: SimRigConfig | None = None) -> tuple[TaskOutcome, TaskMonitor, int]:
    """-> (outcome, monitor, the expert's attempts) of one episode on placement `seed`."""
    from adaptac_collect.sim.rig import SimRig
    from adaptac_collect.sim.tasks import make_task

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    task = make_task(config)
    rig = SimRig(task.rig_config(rig_config or SimRigConfig(camera_enabled=False), seed))
    try:
        rig.use_lockstep()
        monitor, expert = task.monitor(rig), task.expert(rig, seed)
        drive(rig, expert, monitor, 0.0, lambda: monitor.done, mode)
        return monitor.outcome(), monitor, expert.attempts
    finally:
        rig.close()


def drive(rig, expert, monitor: TaskMonitor, t_s: float, until: Callable[[], bool], mode: str = "expert",
          on_tick: Callable[[], None] | None = None, tick_s: float = TICK_S) -> float:
    """Tick the expert (as `mode` says) and the check every `tick_s` until `until()`; -> the episode time reached."""
    while not until():
        pose, q = expert.act(t_s)
        if mode != "nothing":
            rig.set_tcp_target(pose)
            rig.set_hand_target(np.asarray(OPEN_HAND_Q) if mode == "open_hand" else q)
        rig.advance(tick_s)
        t_s += tick_s
        monitor.sample()
        if on_tick is not None:
            on_tick()
    return t_s
