"""Configuration of one `adaptac-collect record` session, and building the rig + controller it names."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from adaptac_collect import config_io
from adaptac_collect.devices.replay import ReplayConfig
from adaptac_collect.devices.synthetic import SyntheticRigConfig
from adaptac_collect.errors import UsageError
from adaptac_collect.session.controllers import Command, Controller
from adaptac_collect.session.recorder import RecorderConfig
from adaptac_collect.sim.config import SimRigConfig
from adaptac_collect.sim.tasks.base import TaskConfig

RECORD_SECTIONS = ("sim", "synthetic", "replay", "recorder", "task")
DEFAULT_DURATION_S = 10.0  # `record` on a rig without a sim task
EXPERT_SETTLE_S = 0.5  # a task episode ends this long after its expert is done


@dataclass(frozen=True)
class RecordConfig:
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    synthetic: SyntheticRigConfig = field(default_factory=SyntheticRigConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    task: TaskConfig = field(default_factory=TaskConfig)  # the sim task (its name comes from --task)

    def with_hand(self, side: str) -> RecordConfig:
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, hand_side=side))

    def for_episode(self, index: int) -> RecordConfig:
        """Episode `index` of a session: the sim scene re-seeded (seed + index draws the object placement)."""
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, seed=self.sim.seed + index))


def load_record_config(path: str | None, overrides: list[str] | None) -> RecordConfig:
    """The sim/synthetic/replay/recorder sections of a YAML/TOML file, with `--set section.key=value` overrides."""
    data = config_io.load_file(path) if path else {}
    return config_io.from_dict(RecordConfig, config_io.apply_overrides(data, overrides or []))


def default_duration_s(rig: str, task: str) -> float:
    """`record`'s episode length when --duration is not given: a sim task's own limit (its episode ends when the
    expert is done), else DEFAULT_DURATION_S."""
    from adaptac_collect.sim.tasks import LEGACY_ALIASES, make_task

    if rig != "sim" or task in LEGACY_ALIASES:
        return DEFAULT_DURATION_S
    return make_task(task).config.duration_s


def build_task_rig(task_name: str, config: RecordConfig):
    """-> (Rig, Task) of one episode of sim task `task_name`: the scene placed from `config.sim.seed`."""
    from adaptac_collect.session import rigs
    from adaptac_collect.sim.tasks import make_task

    task = make_task(dataclasses.replace(config.task, name=task_name))
    rig = rigs.build_sim_rig(task.rig_config(config.sim, config.sim.seed))
    rig.robot.update(sim_task=task.name, sim_task_seed=str(config.sim.seed))
    return rig, task


def build_recording_rig(name: str, config: RecordConfig, replay_source: str | None = None,
                        real_rig_file: str | None = None, real_overrides: list[str] | None = None,
                        task: str = "demo"):
    """-> (Rig, Controller | None) for `adaptac-collect record --rig NAME --task TASK`; on the sim rig TASK names
    the sim task ("demo": the pick demonstration) whose scripted expert records."""
    from adaptac_collect.session import rigs

    if name == "sim":
        rig, sim_task = build_task_rig(task, config)
        return rig, TaskExpertController(sim_task, rig.handle, config.sim.seed)
    if name == "synthetic":
        return rigs.build_synthetic_rig(config.synthetic), None
    if name == "replay":
        if not replay_source:
            raise UsageError("--rig replay needs --source EPISODE (the episode to play back)")
        return rigs.build_replay_rig(replay_source, config.replay), None
    if name == "real":
        return rigs.build_real_rig(real_rig_file, real_overrides), None
    raise UsageError(f"unknown rig {name!r}: choose one of {rigs.RIG_NAMES}")


class TaskExpertController(Controller):
    """Plays a sim task's scripted expert (privileged state) and judges the episode with the task's check: the
    outcome goes into the end record (`task_outcome`, `task_stages`); the episode is over once the expert is."""

    def __init__(self, task, sim, seed: int):
        self.task, self.sim, self.seed = task, sim, seed
        self.expert = self.monitor = None
        self._start_ns: int | None = None
        self._finished_ns: int | None = None

    def reset(self) -> None:
        self.expert = self.task.expert(self.sim, self.seed)
        self.monitor = self.task.monitor(self.sim)
        self._start_ns = self._finished_ns = None

    def step(self, now_ns: int) -> Command:
        if self.expert is None:
            self.reset()
        if self._start_ns is None:
            self._start_ns = now_ns
        self.monitor.sample()
        tcp, hand_q = self.expert.act((now_ns - self._start_ns) / 1e9)
        if self.expert.finished and self._finished_ns is None:
            self._finished_ns = now_ns
        return Command(tcp_target=np.asarray(tcp, float), hand_q=np.asarray(hand_q, float), source="scripted")

    @property
    def episode_done(self) -> bool:
        if self.monitor is None:
            return False
        settled = self._finished_ns is not None and self.sim.now_ns() - self._finished_ns >= EXPERT_SETTLE_S * 1e9
        return settled or self.monitor.steps >= self.task.config.max_steps

    def end_record(self) -> dict[str, str]:
        """The task check's keys, and the expert's: `expert_attempts` (grasps it made) and `expert_fumbled`
        ("true" when its first grasp was a deliberate miss: `task.expert_fumble_probability`)."""
        if self.monitor is None:
            return {}
        return {**self.monitor.end_record(), "expert_attempts": str(self.expert.attempts),
                "expert_fumbled": "true" if self.expert.fumbled else "false"}


class TaskCheckedController(Controller):
    """Wraps another controller (a policy) with a sim task's check: the check samples at every tick, its outcome
    goes into the end record, and the episode is over on success or at the task's step limit."""

    def __init__(self, inner: Controller, task, sim):
        self.inner, self.task, self.sim = inner, task, sim
        self.monitor = None

    def __getattr__(self, name):  # rate_hz, stats, close, ... of the wrapped controller
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.monitor = self.task.monitor(self.sim)
        self.inner.reset()

    def step(self, now_ns: int):
        if self.monitor is None:
            self.monitor = self.task.monitor(self.sim)
        self.monitor.sample()
        return self.inner.step(now_ns)

    @property
    def episode_done(self) -> bool:
        return self.monitor is not None and self.monitor.done

    def end_record(self) -> dict[str, str]:
        inner = self.inner.end_record() if hasattr(self.inner, "end_record") else {}
        return {**inner, **(self.monitor.end_record() if self.monitor is not None else {})}
