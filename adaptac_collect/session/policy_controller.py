"""Closing the loop: a Controller that runs a learned policy on the devices the recorder already drives.

The recorder owns the device loops (one reader per device). To let the policy see the same samples without taking
them from the recorder, the devices are wrapped in taps (``tap_devices``): each read passes through unchanged and
its sample is kept as the newest of its stream in ``LatestSamples``.

Time: every ``step`` is one control tick (5 Hz, the paper's rate: the runner ticks a controller at its ``rate_hz``).
Planning is asynchronous to the tick, as in real-time action chunking: every ``replan_every`` ticks the newest
observation goes to a planner thread while the controller keeps executing the chunks it has; a finished plan covers
the ticks from the one its observation was taken at, so it is used from the tick it is ready, aligned by that
observation's tick (the actions it planned for ticks already past are skipped). Overlapping chunks are blended per
tick (``action_chunks.TemporalEnsembler``), within the buffer a decision names (``info["ensemble_buffer"]``: FoAR
keeps a free-motion and a contact buffer; the newest decision's buffer drives the rig).

Safety on every tick, before the command leaves: the TCP position is clamped into the rig's workspace box
(``PolicyControllerConfig.workspace_*``, from the rig's config in ``run-policy``) and the orientation moves at most
``max_rotation_step_rad`` from the previous command (RISE's eval interpolates rotations in pi/16 steps); the arm
driver applies its own limits on top. A plan that needed more than ``replan_every`` ticks is late; late plans,
ticks with no action, plan times and the tick periods go into the episode's end record. In lockstep (sim time waits
for the plan) planning runs in the tick itself, so a rollout is deterministic on any machine.

This module knows nothing of the policy's code (``adaptac_collect`` imports no policy code): anything with
``reset()`` and ``plan(Observation) -> PolicyDecision`` drives the rig (``policy.inference.Policy`` does).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from adaptac_collect.contract import schema
from adaptac_collect.session.action_chunks import ENSEMBLE_MODES, TemporalEnsembler, action_targets
from adaptac_collect.session.controllers import Command, Controller
from adaptac_collect.devices.safety import WorkspaceBox, quaternion_angle, slerp
from adaptac_collect.devices.base import (
    Arm,
    ArmState,
    Camera,
    CameraIntrinsics,
    Hand,
    HandState,
    RGBDFrame,
    TactileFrame,
    TactileSensor,
)
from adaptac_collect.devices.rig import RigDevices

NS_PER_S = 1_000_000_000
DEFAULT_BUFFER = "default"  # the ensemble buffer of a decision that names none
ATTENTION_LABELS = ("visual", "tactile")  # order of AdapTacPolicy's attention weights


@dataclass
class Observation:
    """What the policy sees at one decision: the newest sample of every stream, plus the camera's calibration."""

    rgbd: RGBDFrame
    intrinsics: CameraIntrinsics
    base_from_camera: np.ndarray  # (4, 4) camera pose in the robot base frame
    tactile: TactileFrame
    hand: HandState
    arm: ArmState

    @property
    def time_ns(self) -> int:
        """Newest host stamp of the bundle (the decision time)."""
        return max(s.host_time_ns for s in (self.rgbd, self.tactile, self.hand, self.arm))

    @property
    def oldest_ns(self) -> int:
        return min(s.host_time_ns for s in (self.rgbd, self.tactile, self.hand, self.arm))


@dataclass
class PolicyDecision:
    """One planning step of a policy: the actions to execute next, one per control period, and what it attended to.

    ``actions`` (k, 25) = TCP xyz (3) + rot6d (6, first two columns of R) + 16 joint targets, base frame;
    ``tcp_targets`` (k, 7) x, y, z, qw, qx, qy, qz and ``hand_targets`` (k, 16) are the same, ready to send."""

    actions: np.ndarray
    tcp_targets: np.ndarray
    hand_targets: np.ndarray
    attention: np.ndarray | None = None  # (2,) visual, tactile weights (sum 1) for force-guided fusion variants
    observed_force: np.ndarray | None = None  # (3,) N, camera frame
    predicted_force: np.ndarray | None = None  # (H, 3) N, camera frame
    labels: tuple[str, ...] = ATTENTION_LABELS
    info: dict = field(default_factory=dict)


class ActionPolicy(Protocol):
    def reset(self) -> None: ...

    def plan(self, observation: Observation) -> PolicyDecision:
        """A chunk of actions for the ticks from the observation's on (``PolicyDecision.actions`` (H, 25))."""


# ------------------------------------------------------------------------------------------------------- taps
class LatestSamples:
    """The newest sample of each stream, written by the device loops' reads, read by the controller."""

    def __init__(self):
        self._lock = threading.Lock()
        self._samples: dict[str, object] = {}

    def put(self, stream: str, sample) -> None:
        with self._lock:
            self._samples[stream] = sample

    def get(self, stream: str):
        with self._lock:
            return self._samples.get(stream)


class _Tap:
    """Delegates everything to the wrapped device; reads also record the sample."""

    def __init__(self, device, latest: LatestSamples, stream: str):
        self._device = device
        self._latest = latest
        self._stream = stream
        self.name = getattr(device, "name", stream)

    def start(self) -> None:
        self._device.start()

    def close(self) -> None:
        self._device.close()

    def _record(self, sample):
        self._latest.put(self._stream, sample)
        return sample

    def __getattr__(self, item):  # dropped / published counters and driver extras
        return getattr(self._device, item)


class TappedCamera(_Tap, Camera):
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._device.intrinsics

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        return self._device.extrinsics_base_from_camera

    def read(self, timeout_s: float) -> RGBDFrame:
        return self._record(self._device.read(timeout_s))


class TappedTactile(_Tap, TactileSensor):
    def read(self, timeout_s: float) -> TactileFrame:
        return self._record(self._device.read(timeout_s))


class TappedHand(_Tap, Hand):
    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._device.joint_names

    def read_state(self, timeout_s: float) -> HandState:
        return self._record(self._device.read_state(timeout_s))

    def command(self, joint_positions: np.ndarray) -> np.ndarray | None:
        return self._device.command(joint_positions)  # what the device applied (the recorder logs it)


class TappedArm(_Tap, Arm):
    def read_state(self, timeout_s: float) -> ArmState:
        return self._record(self._device.read_state(timeout_s))

    def command_tcp(self, tcp_pose: np.ndarray) -> np.ndarray | None:
        return self._device.command_tcp(tcp_pose)


def camera_stream(name: str) -> str:
    return f"camera/{name}"


def tap_devices(devices: RigDevices, latest: LatestSamples) -> RigDevices:
    """The same devices, each read also stored in ``latest`` (streams camera/<name>, tactile, hand, arm)."""
    missing = [kind for kind, device in (("tactile sensor", devices.tactile), ("hand", devices.hand),
                                         ("arm", devices.arm)) if device is None]
    if not devices.cameras:
        missing.insert(0, "camera")
    if missing:
        raise ValueError(f"the policy needs a camera, tactile sensor, hand and arm; this rig has no {', '.join(missing)}")
    return RigDevices(
        cameras={n: TappedCamera(c, latest, camera_stream(n)) for n, c in devices.cameras.items()},
        tactile=TappedTactile(devices.tactile, latest, "tactile"),
        hand=TappedHand(devices.hand, latest, "hand"),
        arm=TappedArm(devices.arm, latest, "arm"),
        operator=devices.operator,
        operator_camera=devices.operator_camera,
    )


# -------------------------------------------------------------------------------------------------- controller
@dataclass(frozen=True)
class PolicyControllerConfig:
    rate_hz: float = 5.0  # the paper's collection and inference rate
    replan_every: int = 4  # ticks between re-plans (RISE / AdapTac eval: 4)
    ensemble: str = "act"  # temporal ensembling of overlapping chunks: act, new, avg
    ensemble_k: float = 0.01  # ACT / RISE weight decay over the age rank
    # A bundle whose oldest sample is older than this is not planned on (a stalled stream); the re-plan waits.
    max_observation_age_s: float = 0.25
    asynchronous: bool = True  # plan in a thread while the tick goes on (False: plan inside the tick)
    source: str = "policy"  # written into /action
    # Base-frame box (m) the commanded TCP position is clamped into: the rig's workspace (None: no clamp here).
    workspace_lower_m: tuple[float, float, float] | None = None
    workspace_upper_m: tuple[float, float, float] | None = None
    # Largest orientation change per tick between consecutive commands (RISE: pi/16); None: unlimited.
    max_rotation_step_rad: float | None = math.pi / 16

    def __post_init__(self):
        if self.rate_hz <= 0 or self.max_observation_age_s <= 0:
            raise ValueError("rate_hz and max_observation_age_s must be positive")
        if (self.workspace_lower_m is None) != (self.workspace_upper_m is None):
            raise ValueError("set both workspace_lower_m and workspace_upper_m, or neither")
        if self.workspace_lower_m is not None:
            WorkspaceBox(tuple(self.workspace_lower_m), tuple(self.workspace_upper_m))  # validates the box
        if self.max_rotation_step_rad is not None and not self.max_rotation_step_rad > 0:
            raise ValueError(f"max_rotation_step_rad must be positive or None, got {self.max_rotation_step_rad}")

    @property
    def workspace(self) -> WorkspaceBox | None:
        if self.workspace_lower_m is None:
            return None
        return WorkspaceBox(tuple(self.workspace_lower_m), tuple(self.workspace_upper_m))
        if self.replan_every < 1:
            raise ValueError(f"replan_every must be at least 1, got {self.replan_every}")
        if self.ensemble not in ENSEMBLE_MODES:
            raise ValueError(f"ensemble must be one of {ENSEMBLE_MODES}, got {self.ensemble!r}")


@dataclass
class PolicyControllerStats:
    decisions: int = 0  # plans finished
    actions_sent: int = 0
    waiting_ticks: int = 0  # ticks before the first plan was ready, or with a stream not yet seen
    stale_ticks: int = 0  # re-plans put off for an old observation
    starved_ticks: int = 0  # ticks after the first plan with no chunk covering them (plans came too late)
    late_plans: int = 0  # plans ready more than replan_every ticks after their observation
    clamped_ticks: int = 0  # commands whose TCP position the workspace box moved
    rotation_limited_ticks: int = 0  # commands whose orientation step the rotation limit shortened
    decision_seconds: list[float] = field(default_factory=list)  # wall time per plan
    plan_delay_ticks: list[int] = field(default_factory=list)  # ticks from a plan's observation to its use
    tick_times_ns: list[int] = field(default_factory=list)  # monotonic wall time of each tick
    attention: list[np.ndarray] = field(default_factory=list)

    def tick_periods_ms(self) -> np.ndarray:
        return np.diff(np.asarray(self.tick_times_ns, dtype=np.float64)) / 1e6


class _PlannerThread:
    """One plan at a time in a background thread; the tick polls for the result."""

    def __init__(self, plan):
        self._plan = plan
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._job = None  # (observation, tick)
        self._result = None  # (tick, observation, decision | exception, seconds)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="policy-planner", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._job is not None or self._result is not None

    def submit(self, observation, tick: int) -> None:
        with self._lock:
            self._job = (observation, tick)
            self._work.notify()

    def poll(self, wait: bool = False):
        with self._lock:
            while wait and self._result is None and self._job is not None and not self._closed:
                self._work.wait()
            result, self._result = self._result, None
            return result

    def _run(self) -> None:
        import time

        while True:
            with self._lock:
                while self._job is None and not self._closed:
                    self._work.wait()
                if self._closed:
                    return
                observation, tick = self._job
            started = time.perf_counter()
            try:
                outcome = self._plan(observation)
            except Exception as exc:  # noqa: BLE001 - handed to the tick, which reports it
                outcome = exc
            with self._lock:
                self._result = (tick, observation, outcome, time.perf_counter() - started)
                self._job = None
                self._work.notify_all()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._work.notify_all()
        self._thread.join(timeout=30)


class PolicyController(Controller):
    """Runs ``policy`` at ``config.rate_hz`` on the newest tapped samples; one action per tick."""

    def __init__(self, policy: ActionPolicy, latest: LatestSamples, camera: Camera, camera_name: str,
                 config: PolicyControllerConfig = PolicyControllerConfig(), clock=None):
        from adaptac_collect import clock as process_clock

        self.policy = policy
        self.latest = latest
        self.camera = camera
        self.camera_name = camera_name
        self.config = config
        self._now = clock or process_clock.now_ns
        self._ensemblers: dict[str, TemporalEnsembler] = {}
        self._buffer = DEFAULT_BUFFER
        self._workspace = config.workspace
        self._last_quat: np.ndarray | None = None
        self._planner: _PlannerThread | None = None
        self._tick = 0
        self._last_plan_tick: int | None = None
        self.stats = PolicyControllerStats()

    @property
    def ensembler(self) -> TemporalEnsembler:
        """The ensemble of the buffer the newest decision named (one for every policy but FoAR)."""
        if self._buffer not in self._ensemblers:
            self._ensemblers[self._buffer] = TemporalEnsembler(self.config.ensemble, self.config.ensemble_k)
        return self._ensemblers[self._buffer]

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    def reset(self) -> None:
        self.policy.reset()
        self._ensemblers.clear()
        self._buffer = DEFAULT_BUFFER
        self._last_quat = None
        self._tick = 0
        self._last_plan_tick = None
        self.stats = PolicyControllerStats()
        if self.config.asynchronous and self._planner is None:
            self._planner = _PlannerThread(self.policy.plan)

    def close(self) -> None:
        if self._planner is not None:
            self._planner.close()
            self._planner = None

    def observation(self, now_ns: int) -> Observation | None:
        samples = [self.latest.get(camera_stream(self.camera_name)), self.latest.get("tactile"),
                   self.latest.get("hand"), self.latest.get("arm")]
        if any(s is None for s in samples):
            return None
        rgbd, tactile, hand, arm = samples
        obs = Observation(rgbd, self.camera.intrinsics, np.asarray(self.camera.extrinsics_base_from_camera),
                          tactile, hand, arm)
        if now_ns - obs.oldest_ns > self.config.max_observation_age_s * NS_PER_S:
            self.stats.stale_ticks += 1
            return None
        return obs

    def _attention_message(self, decision: PolicyDecision, stamp_ns: int):
        message = schema.PolicyAttentionMsg(
            labels=list(decision.labels),
            weights=[float(w) for w in np.asarray(decision.attention).reshape(-1)],
            observed_force=[] if decision.observed_force is None else
            [float(v) for v in np.asarray(decision.observed_force).reshape(-1)],
            predicted_force=[] if decision.predicted_force is None else
            [float(v) for v in np.asarray(decision.predicted_force).reshape(-1)],
        )
        schema.stamp(message, stamp_ns)
        return message

    def _use(self, result, tick: int, extra: list) -> None:
        """A finished plan: its chunk joins the ensemble from its observation's tick on."""
        plan_tick, obs, decision, seconds = result
        if isinstance(decision, Exception):
            raise RuntimeError(f"the policy failed to plan: {decision!r}") from decision
        actions = np.asarray(decision.actions, dtype=np.float64)
        if actions.ndim != 2 or len(actions) == 0:
            raise ValueError(f"the policy returned an empty or malformed action chunk {actions.shape}")
        self._buffer = str(decision.info.get("ensemble_buffer", DEFAULT_BUFFER))
        self.ensembler.add(plan_tick, actions)
        self.stats.decisions += 1
        self.stats.decision_seconds.append(seconds)
        self.stats.plan_delay_ticks.append(tick - plan_tick)
        if tick - plan_tick > self.config.replan_every:
            self.stats.late_plans += 1
        if decision.attention is not None:
            self.stats.attention.append(np.asarray(decision.attention, dtype=float).reshape(-1))
            extra.append((schema.TOPIC_POLICY_ATTENTION, self._attention_message(decision, obs.time_ns)))

    def _plan_now(self, obs: Observation, tick: int, extra: list) -> None:
        import time

        started = time.perf_counter()
        decision = self.policy.plan(obs)
        self._use((tick, obs, decision, time.perf_counter() - started), tick, extra)

    def step(self, now_ns: int) -> Command | None:
        import time

        tick = self._tick
        self._tick += 1
        self.stats.tick_times_ns.append(time.monotonic_ns())
        extra: list = []
        planner = self._planner if self.config.asynchronous else None
        if planner is not None:
            finished = planner.poll()
            if finished is not None:
                self._use(finished, tick, extra)
        due = self._last_plan_tick is None or tick - self._last_plan_tick >= self.config.replan_every
        if due and (planner is None or not planner.busy):
            obs = self.observation(now_ns)
            if obs is not None:
                self._last_plan_tick = tick
                if planner is None:
                    self._plan_now(obs, tick, extra)
                else:
                    planner.submit(obs, tick)  # until the first plan is ready the ticks pass without an action
        if not self.ensembler.covers(tick):
            if self.stats.decisions:
                self.stats.starved_ticks += 1
            else:
                self.stats.waiting_ticks += 1
            return Command(None, None, source=self.config.source, extra_messages=extra) if extra else None
        tcp, hand_q = action_targets(self.ensembler.action(tick))
        for ensembler in self._ensemblers.values():
            ensembler.prune(tick)
        tcp = self._safe(tcp)
        self.stats.actions_sent += 1
        return Command(tcp_target=tcp, hand_q=hand_q, source=self.config.source, extra_messages=extra)

    def _safe(self, tcp: np.ndarray) -> np.ndarray:
        """The workspace clamp and the per-tick rotation limit (from the previous command, or the measured TCP)."""
        if self._workspace is not None:
            clamped = self._workspace.clamp_pose(tcp)
            if not np.array_equal(clamped[:3], tcp[:3]):
                self.stats.clamped_ticks += 1
            tcp = clamped
        limit = self.config.max_rotation_step_rad
        if limit is not None:
            previous = self._last_quat
            if previous is None:
                arm = self.latest.get("arm")
                previous = None if arm is None else np.asarray(arm.tcp_pose[3:], dtype=np.float64)
            if previous is not None and np.all(np.isfinite(previous)) and np.linalg.norm(previous) > 0:
                previous = previous / np.linalg.norm(previous)
                angle = quaternion_angle(previous, tcp[3:])
                if angle > limit:
                    tcp = tcp.copy()
                    tcp[3:] = slerp(previous, tcp[3:], limit / angle)
                    self.stats.rotation_limited_ticks += 1
        self._last_quat = np.asarray(tcp[3:], dtype=np.float64).copy()
        return tcp

    def end_record(self) -> dict[str, str]:
        """What the episode's end record keeps of this rollout's timing."""
        s = self.stats
        periods = s.tick_periods_ms()
        seconds = np.asarray(s.decision_seconds, dtype=np.float64) * 1e3
        out = {
            "policy_plans": str(s.decisions),
            "policy_late_plans": str(s.late_plans),
            "policy_starved_ticks": str(s.starved_ticks),
            "policy_actions_sent": str(s.actions_sent),
            "policy_clamped_ticks": str(s.clamped_ticks),
            "policy_rotation_limited_ticks": str(s.rotation_limited_ticks),
            "policy_planning": "asynchronous" if self.config.asynchronous else "in the tick",
        }
        if len(seconds):
            out["policy_plan_ms"] = (f"median {np.median(seconds):.1f}, p90 {np.percentile(seconds, 90):.1f}, "
                                     f"max {seconds.max():.1f}")
        if len(periods):
            out["control_tick_period_ms"] = (f"median {np.median(periods):.2f}, p1 {np.percentile(periods, 1):.2f}, "
                                             f"p99 {np.percentile(periods, 99):.2f}")
        return out
