"""What a task of the simulated rig is: its scene (objects placed from the seed in a planar workspace), a success
check the policy never sees, stage labels for analysis, and a scripted expert with privileged state.

Every task's episode is judged the same way (`TaskMonitor`): sampled at the policy rate (`step_hz`, 5 Hz as in the
paper) for at most `max_steps` steps (300); it succeeds once the task's goal holds for `hold_s` of sim time, with
the hand off the object where the task says "after" (the lid stays open, the cup stays turned, the sponge stays up).
Stages (reach -> contact -> manipulate) advance on the first hand contact with the object and on the first clear
change of the object's state; they label a rollout for the attention analysis, nothing more.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from adaptac_collect.errors import AdaptacError
from adaptac_collect.sim.config import HingedBoxSpec, ObjectSpec, SimRigConfig
from adaptac_collect.sim.scripted_operator import blend_pose, smooth

STAGES = ("reach", "contact", "manipulate")
NS_PER_S = 1_000_000_000


class TaskError(AdaptacError, ValueError):
    """A task name or task config that cannot work."""


@dataclass(frozen=True)
class TaskConfig:
    """Settings of a sim task (the `task` section of a record/eval config). Unset object fields take the task's
    default object; `object`/`box` replace it (an unseen object for the generalisation table)."""

    name: str = "pick_cube"
    workspace_centre_xy: tuple[float, float] = (0.50, 0.0)
    workspace_size_m: float = 0.35  # the paper's 35 x 35 cm planar workspace of initial object poses
    max_steps: int = 300  # the paper's trial limit at the policy rate
    step_hz: float = 5.0
    hold_s: float = 1.0  # the goal must hold (hand released where the task asks) this long
    depth_noise: bool = True  # the L515 noise model on the sim camera (the paper tasks; pick_cube keeps clean depth)
    object: ObjectSpec | None = None  # reorient, flip, pick_cube: the manipulated object
    box: HingedBoxSpec | None = None  # open_box: the box and its lid
    # reorient
    target_yaw_deg: float = 0.0  # the cup's handle along +x (away from the robot)
    turn_min_deg: float = 30.0  # the initial yaw is target +- U(turn_min, turn_max)
    turn_max_deg: float = 90.0
    yaw_tolerance_deg: float = 10.0
    table_friction: float = 0.15  # reorient: the low-friction surface the cup slides on
    # flip
    upright_tolerance_deg: float = 15.0  # flip: the sponge's thin axis within 90 +- this of the vertical
    # open_box
    open_angle_deg: float = 95.0  # past the vertical the lid rests open on its stop
    # pick_cube
    lift_threshold_m: float = 0.03
    lift_hold_s: float = 0.4
    # scripted experts (open_box, reorient, flip): the chance that a demonstration's first attempt fumbles as a
    # hurried person's does (open_box, flip: the grasp closes too early, above the object; reorient: the turn stops
    # well short); the script's own check then sees it and goes round again, so demonstrations show recoveries.
    # Drawn from a stream of its own: every other choice of a demonstration is the same as with 0 (the default, with
    # which the paper tables' demonstrations were recorded).
    expert_fumble_probability: float = 0.0

    def __post_init__(self):
        if self.workspace_size_m <= 0 or self.max_steps < 1 or self.step_hz <= 0 or self.hold_s < 0:
            raise TaskError(f"task {self.name!r}: workspace_size_m > 0, max_steps >= 1, step_hz > 0 and hold_s >= 0 "
                            f"needed; got {self.workspace_size_m}, {self.max_steps}, {self.step_hz}, {self.hold_s}")
        if not 0 <= self.turn_min_deg <= self.turn_max_deg <= 180:
            raise TaskError(f"task {self.name!r}: need 0 <= turn_min_deg <= turn_max_deg <= 180")
        if self.table_friction <= 0:
            raise TaskError(f"task {self.name!r}: table_friction must be positive, got {self.table_friction}")
        if not 0.0 <= self.expert_fumble_probability <= 1.0:
            raise TaskError(f"task {self.name!r}: expert_fumble_probability must be in [0, 1], got "
                            f"{self.expert_fumble_probability}")

    @property
    def duration_s(self) -> float:
        return self.max_steps / self.step_hz


@dataclass(frozen=True)
class TaskOutcome:
    task: str
    success: bool
    detail: str
    steps: int  # policy steps to success; the steps run when it failed

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))


class Task(abc.ABC):
    """One task of the sim rig. Subclasses name themselves, their default object and their goal."""

    name: str = ""
    release_required = True  # the goal counts only with the hand off the object
    noisy_depth = True  # TaskConfig.depth_noise turns the L515 noise model on (the paper tasks)
    object_name = "object"  # the object of the goal, contacts and stages

    def __init__(self, config: TaskConfig | None = None):
        self.config = config or TaskConfig(name=self.name)

    # ---- scene ------------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def scene(self, sim: SimRigConfig, rng: np.random.Generator) -> SimRigConfig:
        """The rig config of one episode: the task's objects placed with `rng`."""

    def rig_config(self, sim: SimRigConfig, seed: int) -> SimRigConfig:
        """The rig config of the episode with placement seed `seed` (also the rig's seed: depth noise)."""
        rng = np.random.default_rng([_stable_hash(self.name), seed])
        config = self.scene(dataclasses.replace(sim, seed=seed), rng)
        if self.config.depth_noise and self.noisy_depth:
            config = dataclasses.replace(config, depth_noise=dataclasses.replace(config.depth_noise, enabled=True))
        return config

    def place_xy(self, rng: np.random.Generator, footprint_m: float) -> np.ndarray:
        """A uniform position in the workspace square (the object's footprint kept inside it)."""
        half = self.config.workspace_size_m / 2 - footprint_m
        if half <= 0:
            raise TaskError(f"task {self.name!r}: the object (footprint radius {100 * footprint_m:.1f} cm) does not "
                            f"fit the {100 * self.config.workspace_size_m:.0f} cm workspace")
        return np.asarray(self.config.workspace_centre_xy) + rng.uniform(-half, half, 2)

    def in_workspace(self, xy) -> bool:
        half = self.config.workspace_size_m / 2
        return bool(np.all(np.abs(np.asarray(xy[:2]) - self.config.workspace_centre_xy) <= half))

    # ---- judging ----------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def goal(self, sim, start_state: np.ndarray) -> tuple[bool, str]:
        """(goal reached now, what the check sees) from privileged state (`start_state`: `object_state` when the
        episode began)."""

    @property
    def hold_s(self) -> float:
        return self.config.hold_s

    @abc.abstractmethod
    def object_state(self, sim) -> np.ndarray:
        """A small vector of the object's task state (angle, pose): its change marks the manipulate stage."""

    manipulate_threshold = 0.05  # change of `object_state` (its units: rad or m) that starts the manipulate stage

    def monitor(self, sim) -> "TaskMonitor":
        return TaskMonitor(self, sim)

    # ---- the expert -------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def expert(self, sim, seed: int) -> "Expert":
        """A scripted expert with privileged access to `sim` (a SimRig)."""


def _stable_hash(text: str) -> int:
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") % (2 ** 31)


class TaskMonitor:
    """Judges one episode of a task: call `sample()` after every control tick (lockstep) or policy step."""

    def __init__(self, task: Task, sim):
        self.task, self.sim = task, sim
        self.start_ns = sim.sim_time_ns
        self.start_state = task.object_state(sim)
        self.stage = STAGES[0]
        self.stages: list[tuple[str, int]] = [(STAGES[0], sim.now_ns())]  # (stage, rig clock ns when it began)
        self._held_since_ns: int | None = None
        self.success_steps: int | None = None
        self.detail = "not sampled"
        self.samples = 0

    @property
    def steps(self) -> int:
        return int(math.floor((self.sim.sim_time_ns - self.start_ns) / NS_PER_S * self.task.config.step_hz + 1e-9))

    @property
    def succeeded(self) -> bool:
        return self.success_steps is not None

    @property
    def done(self) -> bool:
        return self.succeeded or self.steps >= self.task.config.max_steps

    def sample(self) -> None:
        task, sim = self.task, self.sim
        self.samples += 1
        touching = sim.hand_touches(task.object_name)
        changed = float(np.max(np.abs(task.object_state(sim) - self.start_state), initial=0.0))
        if self.stage == "reach" and touching:
            self._enter("contact")
        if self.stage == "contact" and changed > task.manipulate_threshold:
            self._enter("manipulate")
        if self.succeeded:
            return
        reached, self.detail = task.goal(sim, self.start_state)
        if reached and not (task.release_required and touching):
            t = sim.sim_time_ns
            if self._held_since_ns is None:
                self._held_since_ns = t
            if (t - self._held_since_ns) / NS_PER_S >= task.hold_s:
                self.success_steps = min(self.steps, task.config.max_steps)
        else:
            self._held_since_ns = None

    def _enter(self, stage: str) -> None:
        self.stage = stage
        self.stages.append((stage, self.sim.now_ns()))

    def outcome(self) -> TaskOutcome:
        steps = self.success_steps if self.succeeded else min(self.steps, self.task.config.max_steps)
        verdict = "success" if self.succeeded else "failure"
        return TaskOutcome(self.task.name, self.succeeded, f"{verdict}: {self.detail}", int(steps))

    def end_record(self) -> dict[str, str]:
        """The episode end record's task keys: `task_outcome` (JSON task, success, detail, steps) and
        `task_stages` (JSON list of [stage, rig clock ns it began])."""
        return {"task_outcome": self.outcome().to_json(),
                "task_stages": json.dumps([[name, int(ns)] for name, ns in self.stages])}


# ---- scripted experts ----------------------------------------------------------------------------------------------
Target = tuple[np.ndarray, np.ndarray]  # (TCP pose (7,), hand joint targets (16,))
# A fumbled grasp closes this far above where it should: well clear of a 1.5-4 cm tall object's top for the
# LEAP fingertips' curl, so it is a clean miss, never half a grasp.
FUMBLE_HEIGHT_M = 0.05


@dataclass
class Segment:
    """A stretch of an expert's motion: `target(s)` for s in 0..1 over `duration_s`."""

    name: str
    duration_s: float
    target: Callable[[float], Target]


class Expert:
    """A scripted expert: `script()` yields Segments, and may look at the sim (privileged state) between them, so
    it can re-plan and recover. `act(t_s)` is the (TCP pose, hand q) target at episode time t_s."""

    def __init__(self, sim, task: Task, seed: int):
        self.sim, self.task = sim, task
        self.rng = np.random.default_rng([_stable_hash(task.name) + 1, seed])
        self.speed = float(self.rng.uniform(0.8, 1.25))  # a person's pace varies from demonstration to demonstration
        home = np.asarray(sim.config.arm.home_tcp_pose, dtype=float)
        self.home = np.concatenate([home[:3], home[3:] / np.linalg.norm(home[3:])])
        self.pose = self.home.copy()  # the last commanded targets: where the next segment starts
        self.hand_q = np.asarray(sim.config.hand.home_joint_positions, dtype=float)
        self.stage_name = "start"
        self.attempts = 0
        fumble_rng = np.random.default_rng([_stable_hash(task.name) + 2, seed])
        self.fumble_first_grasp = bool(fumble_rng.random() < task.config.expert_fumble_probability)
        self.fumbled = False  # a fumbled grasp was played (the first attempt then misses)
        self._script: Iterator[Segment] = self.script()
        self._segment: Segment | None = None
        self._segment_t0 = 0.0
        self._finished = False

    @property
    def finished(self) -> bool:
        """The script has run out (the expert holds its last targets)."""
        return self._finished

    def script(self) -> Iterator[Segment]:
        raise NotImplementedError
        yield  # pragma: no cover

    def act(self, t_s: float) -> Target:
        while not self._finished:
            if self._segment is not None:
                s = (t_s - self._segment_t0) / self._segment.duration_s if self._segment.duration_s > 0 else 1.0
                if s < 1.0:
                    self.pose, self.hand_q = self._segment.target(max(s, 0.0))
                    return self.pose.copy(), self.hand_q.copy()
                self.pose, self.hand_q = self._segment.target(1.0)
                self._segment_t0 += self._segment.duration_s
            else:
                self._segment_t0 = t_s
            try:
                self._segment = next(self._script)
                self.stage_name = self._segment.name
            except StopIteration:
                self._finished = True
        return self.pose.copy(), self.hand_q.copy()

    # helpers for scripts
    def fumbles(self, attempt: int) -> bool:
        """Whether this attempt is the demonstration's fumble (its first, with `expert_fumble_probability`); the
        task's expert decides what a fumble is (a grasp closed too early, a turn stopped short)."""
        if attempt == 0 and self.fumble_first_grasp:
            self.fumbled = True
            return True
        return False

    def grasp_for_attempt(self, grasp: np.ndarray, attempt: int) -> np.ndarray:
        """The grasp pose an attempt closes at: ``grasp``, or on a fumbled attempt FUMBLE_HEIGHT_M above it."""
        return grasp + np.r_[0, 0, FUMBLE_HEIGHT_M, 0, 0, 0, 0] if self.fumbles(attempt) else grasp

    def seconds(self, nominal_s: float) -> float:
        return nominal_s / self.speed

    def move(self, name: str, pose, hand_q=None, nominal_s: float = 1.0) -> Segment:
        """Smoothly from the current targets to `pose` (and `hand_q`)."""
        pose0, q0 = self.pose.copy(), self.hand_q.copy()
        pose1 = np.asarray(pose, dtype=float)
        q1 = q0 if hand_q is None else np.asarray(hand_q, dtype=float)
        return Segment(name, self.seconds(nominal_s),
                       lambda s: (blend_pose(pose0, pose1, smooth(s)), (1 - smooth(s)) * q0 + smooth(s) * q1))

    def hold(self, name: str, nominal_s: float) -> Segment:
        pose, q = self.pose.copy(), self.hand_q.copy()
        return Segment(name, self.seconds(nominal_s), lambda s: (pose, q))


def quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_quat(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def quat_rotate(q, v) -> np.ndarray:
    return quat_mul(quat_mul(q, np.concatenate([[0.0], v])), [q[0], -q[1], -q[2], -q[3]])[1:]


def rotate_pose_about(pose: np.ndarray, pivot, q) -> np.ndarray:
    """`pose` moved rigidly by rotation `q` about the point `pivot` (world frame)."""
    pivot = np.asarray(pivot, dtype=float)
    position = pivot + quat_rotate(q, pose[:3] - pivot)
    return np.concatenate([position, quat_mul(q, pose[3:])])


def yaw_of(quat) -> float:
    """Yaw (rad) of the body's x axis about the world z."""
    x_axis = quat_rotate(np.asarray(quat, dtype=float), [1.0, 0.0, 0.0])
    return math.atan2(x_axis[1], x_axis[0])


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
