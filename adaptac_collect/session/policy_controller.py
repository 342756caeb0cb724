"""Closing the loop: a Controller that runs a learned policy on the devices the recorder already drives.

The recorder owns the device loops (one reader per device). To let the policy see the same samples without taking
them from the recorder, the devices are wrapped in taps (``tap_devices``): each read passes through unchanged and
its sample is kept as the newest of its stream in ``LatestSamples``. At the policy rate (5 Hz, as the paper's
collection and inference) ``PolicyController.step`` bundles the newest samples into an ``Observation``, asks the
policy for a chunk of actions when the previous chunk is used up, and returns one action per tick as a ``Command``;
the recorder sends it through ``Hand.command`` / ``Arm.command_tcp`` and logs ``/action`` (source ``policy``) and,
through ``Command.extra_messages``, ``/policy/attention``.

This module knows nothing of the policy's code (``adaptac_collect`` imports no policy code): anything with
``reset()`` and ``act(Observation) -> PolicyDecision`` drives the rig (``policy.inference.Policy`` does).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller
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
from adaptac_collect.session.recorder import RigDevices

NS_PER_S = 1_000_000_000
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

    def act(self, observation: Observation) -> PolicyDecision: ...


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
    # A bundle whose oldest sample is older than this is not acted on (a stalled stream); the tick is skipped.
    max_observation_age_s: float = 0.25
    source: str = "policy"  # written into /action

    def __post_init__(self):
        if self.rate_hz <= 0 or self.max_observation_age_s <= 0:
            raise ValueError("rate_hz and max_observation_age_s must be positive")


@dataclass
class PolicyControllerStats:
    decisions: int = 0  # policy.act calls
    actions_sent: int = 0
    waiting_ticks: int = 0  # ticks with a stream not yet seen
    stale_ticks: int = 0  # ticks skipped for an old observation
    decision_seconds: list[float] = field(default_factory=list)
    attention: list[np.ndarray] = field(default_factory=list)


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
        self._period_ns = round(NS_PER_S / config.rate_hz)
        self._next_ns: int | None = None
        self._queue: list[tuple[np.ndarray, np.ndarray]] = []
        self.stats = PolicyControllerStats()

    def reset(self) -> None:
        self.policy.reset()
        self._next_ns = None
        self._queue = []
        self.stats = PolicyControllerStats()

    def observation(self, now_ns: int) -> Observation | None:
        samples = [self.latest.get(camera_stream(self.camera_name)), self.latest.get("tactile"),
                   self.latest.get("hand"), self.latest.get("arm")]
        if any(s is None for s in samples):
            self.stats.waiting_ticks += 1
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

    def step(self, now_ns: int) -> Command | None:
        if self._next_ns is not None and now_ns < self._next_ns:
            return None
        extra = []
        if not self._queue:
            obs = self.observation(now_ns)
            if obs is None:
                return None  # try again on the next control tick
            started = self._now()
            decision = self.policy.act(obs)
            self.stats.decision_seconds.append((self._now() - started) / NS_PER_S)
            self.stats.decisions += 1
            self._queue = list(zip(np.asarray(decision.tcp_targets), np.asarray(decision.hand_targets)))
            if not self._queue:
                raise ValueError("the policy returned an empty action chunk")
            if decision.attention is not None:
                self.stats.attention.append(np.asarray(decision.attention, dtype=float).reshape(-1))
                extra.append((schema.TOPIC_POLICY_ATTENTION, self._attention_message(decision, obs.time_ns)))
        # Ticks keep the policy period from the first action on; a late tick (slow inference) restarts the grid.
        self._next_ns = now_ns + self._period_ns if self._next_ns is None or now_ns - self._next_ns > \
            self._period_ns else self._next_ns + self._period_ns
        tcp, hand_q = self._queue.pop(0)
        self.stats.actions_sent += 1
        return Command(tcp_target=np.asarray(tcp, float), hand_q=np.asarray(hand_q, float),
                       source=self.config.source, extra_messages=extra)
