"""Helpers shared by the viewer tests (no tests here): record real episodes, inject device faults, run the CLI and
read .rrd files back with Rerun's own reader."""

from __future__ import annotations

import collections
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller, ScriptedController
from adaptac_collect.devices import synthetic
from adaptac_collect.devices.base import OperatorHandFrame, OperatorHandSource, TactileFrame
from adaptac_collect.session.recorder import Recorder, RecorderConfig
from adaptac_collect.session.rigs import build_sim_rig, build_synthetic_rig, new_episode_info

SMALL = synthetic.SyntheticRigConfig(width=160, height=120, pattern_frames=4)
WRIST_KEYPOINTS = np.array([[0.0, 0.0, 0.0]] + [[0.02 * (f - 2), 0.03 + 0.025 * k, 0.0]
                                                for f in range(5) for k in range(4)], np.float32)


def run_cli(*args, input: str | None = None, check: bool = True, timeout: float = 180):
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *map(str, args)], capture_output=True,
                            text=True, input=input, timeout=timeout, check=False)
    if check and result.returncode != 0:
        raise AssertionError(f"adaptac-collect {' '.join(map(str, args))} failed ({result.returncode}):\n"
                             f"{result.stdout}\n{result.stderr}")
    return result


def record(path: Path, rig_name: str = "synthetic", seconds: float = 2.0, controller: Controller | None = None,
           task: str = "pick_cube", operator: str = "tester", patch=None) -> Path:
    """Record one episode with the real recorder. `patch(rig)` may swap devices (fault injection)."""
    rig = build_sim_rig() if rig_name == "sim" else build_synthetic_rig(SMALL)
    if rig_name == "sim" and controller is None:
        controller = sim_controller()
    if patch is not None:
        patch(rig)
    if rig_name == "sim":  # lockstep, as `record --rig sim`: exact rates and stamps on any machine
        from adaptac_collect.session.runner import EpisodeSetup, SessionConfig, SessionRunner

        runner = SessionRunner(lambda _index: EpisodeSetup(rig, controller), task=task, operator=operator,
                               recorder_config=RecorderConfig(), config=SessionConfig(duration_s=seconds),
                               output=path, quiet=True)
        return runner.run()[0].path
    info = new_episode_info(task, operator, rig)
    try:
        recorder = Recorder(path, info, rig.devices, controller, RecorderConfig(), rig.calibration, rig.robot,
                            rig.hand_model_urdf, rig.static_transforms)
        return recorder.run(seconds)
    finally:
        rig.close()


def sim_controller(period_s: float = 4.0) -> ScriptedController:
    """The sim's scripted pick, sped up so that a 3 s episode reaches the grasp (contact from about 1.5 s)."""
    from adaptac_collect.sim import ScriptedOperator, SimRigConfig
    from adaptac_collect.sim.scripted_operator import ScriptedOperatorConfig

    return ScriptedController(ScriptedOperator(SimRigConfig(), ScriptedOperatorConfig(period_s=period_s)))


class TeleopLikeController(Controller):
    """The sim's scripted operator plus what a teleoperation session adds: the tracked operator hand (every fourth
    frame lost; tracked on a camera `camera` this episode does not record) and the policy's attention weights,
    logged with each command as the teleop/policy controllers do."""

    def __init__(self, inner: Controller, camera: str = "operator"):
        self.inner, self.camera, self.ticks = inner, camera, 0

    def reset(self) -> None:
        self.inner.reset()
        self.ticks = 0

    def step(self, now_ns: int) -> Command | None:
        command = self.inner.step(now_ns)
        k, self.ticks = self.ticks, self.ticks + 1
        pixels = 320 + 400 * WRIST_KEYPOINTS[:, :2] * np.array([1.0, -1.0])
        frame = OperatorHandFrame(WRIST_KEYPOINTS * (1 + 0.1 * np.sin(k / 5)), pixels.astype(np.float32), "right",
                                  0.9, np.eye(4), k % 4 != 3, now_ns, now_ns)
        weight = 0.5 + 0.4 * np.sin(k / 10)
        attention = schema.PolicyAttentionMsg(labels=["visual", "tactile"], weights=[weight, 1 - weight],
                                              observed_force=[0.0, 0.0, 1.0 + k % 3],
                                              predicted_force=[0.0, 0.0, 1.2 + k % 3])
        schema.stamp(attention, now_ns)
        command.extra_messages = [(schema.TOPIC_OPERATOR_HAND, codec.operator_hand_message(frame, self.camera)),
                                  (schema.TOPIC_POLICY_ATTENTION, attention)]
        return command


class FaultyTactile(synthetic.SyntheticTactile):
    """A synthetic tactile sensor that misbehaves like a real one can: it loses every `drop_every`-th frame
    (counted in `dropped`, as a driver counts missed frames), reports NaN on one pad, pins a taxel at the normal-force
    rail, and stalls once."""

    def __init__(self, config=SMALL, drop_every=20, nan_every=10, saturate_every=5, stall_at=120, stall_s=0.5):
        super().__init__(config)
        self.drop_every, self.nan_every, self.saturate_every = drop_every, nan_every, saturate_every
        self.stall_at, self.stall_s, self.frames = stall_at, stall_s, 0

    def read(self, timeout_s: float) -> TactileFrame:
        frame = super().read(timeout_s)
        self.frames += 1
        if self.frames == self.stall_at:
            time.sleep(self.stall_s)
        if self.frames % self.drop_every == 0:
            self.dropped += 1
            frame = super().read(timeout_s)
        if self.frames % self.nan_every == 0:
            frame.forces[2, 4] = np.nan
            frame.valid[2] = False
        if self.frames % self.saturate_every == 0:
            frame.forces[0, 7, 2] = 25.5
        return frame


class BlinkingOperator(OperatorHandSource):
    """An operator-hand source at a fixed rate that loses the hand in `lost_fraction` of its frames."""

    name = "blinking operator"

    def __init__(self, rate_hz: float = 30.0, lost_fraction: float = 0.5):
        self.period_s, self.lost_every, self.k, self.next = 1 / rate_hz, round(1 / lost_fraction), 0, None
        self.closed = False

    def read(self, timeout_s: float) -> OperatorHandFrame:
        from adaptac_collect import clock
        from adaptac_collect.devices.base import DeviceDisconnected

        if self.closed:
            raise DeviceDisconnected("closed")
        self.next = time.monotonic() + self.period_s if self.next is None else self.next + self.period_s
        time.sleep(max(0.0, self.next - time.monotonic()))
        self.k += 1
        now = clock.now_ns()
        tracked = self.k % self.lost_every != 0
        return OperatorHandFrame(WRIST_KEYPOINTS, np.zeros((21, 2), np.float32), "right" if tracked else "", 0.8,
                                 np.eye(4), tracked, now, now)

    def close(self) -> None:
        self.closed = True


class HoldStill(Controller):
    """Commands a fixed pose for `hold_s` at the start and the end, and a moving one in between (for idle checks)."""

    def __init__(self, hold_s: float, total_s: float):
        self.hold_s, self.total_s, self.start = hold_s, total_s, None

    def step(self, now_ns: int) -> Command:
        self.start = now_ns if self.start is None else self.start
        t = (now_ns - self.start) / 1e9
        active = min(max(t - self.hold_s, 0.0), self.total_s - 2 * self.hold_s)
        q = 0.4 * np.sin(2 * active) * np.ones(16)
        return Command(np.array([0.5, 0.1 * np.sin(active), 0.3, 1.0, 0.0, 0.0, 0.0]), q)


def rrd_rows(path: Path, store=None) -> tuple[collections.Counter, collections.Counter, dict]:
    """-> (temporal rows, static rows) keyed by (entity, column), and {(entity, column): [arrow column pieces]}."""
    from rerun.chunk import RrdReader

    temporal, static, data = collections.Counter(), collections.Counter(), collections.defaultdict(list)
    for chunk in RrdReader(path).stream(store=store):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" not in name:
                continue
            key = (chunk.entity_path.lstrip("/"), name)
            (static if chunk.is_static else temporal)[key] += chunk.num_rows
            data[key].append(batch.column(name))
    return temporal, static, data


def blueprint_origins(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    origins = set()
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:space_origin" in batch.schema.names:
                origins.update(v for row in batch.column("ViewBlueprint:space_origin").to_pylist() for v in row)
    return origins


def column_values(data: dict, entity: str, column: str) -> list:
    """Every row of one column, in file order (chunks of one entity are written in time order)."""
    return [row for piece in data[(entity, column)] for row in piece.to_pylist()]
