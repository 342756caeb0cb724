"""Each real driver on its protocol fake, recorded end to end through the Recorder, then read back from the episode.

The fakes speak the real wire protocols (PaXini GEN1 frames and the Dynamixel Protocol 2.0 bus on pseudo-terminals,
a RealSense recording played through librealsense, a behavioural flexivrdk 1.x), so what these tests check is the
whole path: driver -> device loop -> queues -> writer -> MCAP -> reader -> codec, against what the fake sent.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fakes import flexivrdk_fake
from fakes.flexivrdk_fake import HOME_Q, HOME_TCP_POSE, FakeRobotWorld

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.summary import summarize
from adaptac_collect.contract.writer import recording_path_for
from adaptac_collect.session.recorder import Recorder, RecorderConfig, RigDevices
from adaptac_collect.session.rigs import camera_calibration, new_episode_info

REALSENSE_REASON = (
    "pyrealsense2 cannot be imported: pip install 'adaptac[realsense]' (and apt-get install libusb-1.0-0)"
)
PAXINI_REASON = "pyserial is needed by the PaXini GEN1 driver: pip install 'adaptac[paxini]'"
LEAP_REASON = "dynamixel-sdk is needed by the LEAP hand driver: pip install 'adaptac[leap]'"

RECORD_S = 1.5  # recording length where a device does not end the episode by itself
UNTIL_THE_DEVICE_ENDS = math.inf  # the recording can only end by its device disconnecting (else pytest's timeout)
CAMERA_NAME = "front"
CAMERA_FPS = 30
CAMERA_FRAMES = 45  # 1.5 s of playback
CAMERA_WIDTH, CAMERA_HEIGHT = 64, 48
CAMERA_FX = 50.0  # what fakes.realsense_recording writes by default
ALIGN_EDGE_MARGIN_PX = 2  # pixels next to the plate's outline: align's rounding and the plate's depth shadow
JPEG_EDGE_MARGIN_PX = 4  # JPEG rings next to the plate's edge; the median of a flat region keeps its colour
JPEG_TOLERANCE = 2  # per channel, on that median (adjacent frames' walls differ by 5)
JPEG_SATURATED_TOLERANCE = 4  # the plate's saturated yellow comes back a little less exact
TACTILE_CYCLES = 120  # board cycles at 100 Hz before the unplug
TACTILE_RATE_HZ = 100.0
TACTILE_IDLE_GAP_S = 0.004
ARM_SERIAL = "Rizon4-777001"
EXTERNAL_WRENCH = (1.5, -2.0, 3.25, 0.1, -0.2, 0.3)
RDK_STATE_RATE_HZ = 1000.0  # the RDK refreshes robot states at 1 kHz: more distinct states per second cannot exist
DYNAMIXEL_CENTER_TICKS = 2048  # joint angle 0 = motor at pi
DYNAMIXEL_TICKS_PER_RAD = 4096 / (2 * math.pi)
HAND_WAVE_HZ = 0.5
HAND_WAVE_AMPLITUDES = np.linspace(0.1, 0.3, 16)  # rad; well inside every joint's limits around 0
ONE_TICK_RAD = 2 * math.pi / 4096  # a commanded angle is rounded to the nearest tick
ARM_WAVE_M = 0.02  # TCP target swing along y around the home pose
UNREACHABLE_TIMEOUT_S = 30.0  # a command watchdog that cannot fire during these recordings, however loaded the machine


class SteppingClock:
    """Advances by `step_s` on every read. As a rate limiter's clock with a step past its `max_step_dt_s`, every
    command may move a full capped step (hand: 8 rad/s x 0.2 s, arm: 0.25 m/s x 0.2 s), more than the waves here
    ever change between two commands: the limiter then never clips them, whatever the thread scheduling."""

    def __init__(self, step_s: float):
        self.step_s = step_s
        self.now_s = 0.0

    def __call__(self) -> float:
        self.now_s += self.step_s
        return self.now_s


# ---- recording and reading helpers -----------------------------------------------------------------------------------
def record(path: Path, devices: RigDevices, seconds: float, controller: Controller | None = None, rig=None,
           config: RecorderConfig | None = None) -> Path:
    rig_like = rig or SimpleNamespace(name="bench", hand_side="right")
    # What rigs.build_real_rig adds to build_real_devices' rig: the cameras' calibration and base->camera poses.
    calibration = {f"camera/{name}": camera_calibration(name, cam) for name, cam in devices.cameras.items()}
    camera_poses = [(schema.FRAME_BASE, schema.camera_frame(name), cam.extrinsics_base_from_camera)
                    for name, cam in devices.cameras.items()]
    recorder = Recorder(
        path,
        new_episode_info("driver-recording", "pytest", rig_like),
        devices,
        controller,
        config or RecorderConfig(),
        calibration,
        getattr(rig, "robot", None),
        getattr(rig, "hand_model_urdf", None),
        camera_poses,
    )
    return recorder.run(seconds)


def final_stats(episode: Episode) -> dict:
    stats = [s.message for s in episode.messages(schema.TOPIC_RECORDER_STATS)]
    assert stats, "the episode has no /recorder/stats"
    return {s.topic: s for s in stats[-1].streams}


# The cameras play in real time and the recorder's encoder runs niced: on a loaded machine a frame queue of the
# default size fills and the recorder drops frames, by design (a device loop never blocks). Room for every frame of
# the playback keeps "the recorder loses none it received" exact however slow the machine is.
ROOMY_FRAME_QUEUE = RecorderConfig(frame_queue_capacity=CAMERA_FRAMES + 1)


def messages(episode: Episode, topic: str) -> list:
    return list(episode.messages(topic))


def log_rate_hz(samples: list) -> float:
    times = np.array([s.log_time_ns for s in samples], dtype=np.int64)
    return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)


def assert_closed_cleanly(path: Path, episode: Episode) -> None:
    assert not recording_path_for(path).exists(), "the .recording file was left behind"
    assert episode.end_record is not None and summarize(episode).complete
    assert episode.verify() == sum(t.count for t in episode.topics().values())  # every chunk CRC-checks


def assert_lossless(episode: Episode, stats: dict, topics: list[str]) -> None:
    counts = episode.topics()
    for topic in topics:
        stream = stats[topic]
        assert stream.dropped == 0 and stream.device_dropped == 0, (topic, stream)
        assert stream.written == counts[topic].count, topic
        if stream.received:  # derived topics (/tf from /arm/state) have no receive count of their own
            assert stream.received == stream.written, topic


# ---- RealSense -------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def camera_recording(tmp_path_factory) -> Path:
    pytest.importorskip("pyrealsense2", reason=REALSENSE_REASON, exc_type=ImportError)
    from fakes.realsense_recording import record_synthetic_rgbd

    path = tmp_path_factory.mktemp("realsense") / "front.db3"
    record_synthetic_rgbd(path, range(CAMERA_FRAMES), width=CAMERA_WIDTH, height=CAMERA_HEIGHT, fps=CAMERA_FPS)
    return path


def test_realsense_playback_recorded_frame_for_frame(camera_recording, tmp_path):
    from fakes.realsense_recording import (
        PLATE_COLOR,
        SyntheticScene,
        frame_number_from_wall_color,
        frame_number_from_wall_depth,
        synthetic_frame,
    )

    from adaptac_collect.devices.real_config import RealSenseConfig
    from adaptac_collect.devices.realsense import RealSenseCamera

    camera = RealSenseCamera(
        RealSenseConfig(name=CAMERA_NAME, width=CAMERA_WIDTH, height=CAMERA_HEIGHT, fps=CAMERA_FPS,
                        playback_file=str(camera_recording))
    )
    camera.start()  # the calibration record needs the intrinsics before recording (start() is idempotent)
    try:  # the end of the file is what ends the episode
        path = record(tmp_path / "realsense.mcap", RigDevices(cameras={CAMERA_NAME: camera}), UNTIL_THE_DEVICE_ENDS,
                      config=ROOMY_FRAME_QUEUE)
    finally:
        camera.close()
    color_topic, depth_topic = schema.camera_color_topic(CAMERA_NAME), schema.camera_depth_topic(CAMERA_NAME)
    with Episode(path) as episode:
        colors, depths = messages(episode, color_topic), messages(episode, depth_topic)
        (calibration,) = messages(episode, schema.camera_calibration_topic(CAMERA_NAME))
        stats = final_stats(episode)
        # The recorder loses nothing it received. Real-time playback on a loaded 2-core machine may skip frames
        # inside librealsense: those must be counted (device_dropped), checked against the frame numbers below.
        for topic in (color_topic, depth_topic):
            stream = stats[topic]
            assert stream.dropped == 0 and stream.written == episode.topics()[topic].count, (topic, stream)
        assert_closed_cleanly(path, episode)
        assert episode.calibration[f"camera/{CAMERA_NAME}"]["fx"] == CAMERA_FX
        end = episode.end_record

    assert len(colors) == len(depths) == camera.frames  # every frame the driver delivered is in the episode
    skipped = stats[color_topic].device_dropped
    scene = SyntheticScene(CAMERA_WIDTH, CAMERA_HEIGHT, CAMERA_FX)
    reliable = scene.away_from_plate_edges(ALIGN_EDGE_MARGIN_PX)
    wall, plate = reliable & ~scene.plate_in_color(), reliable & scene.plate_in_color()
    jpeg_wall, jpeg_plate = (scene.away_from_plate_edges(JPEG_EDGE_MARGIN_PX) & m for m in (wall, plate))
    numbers = []
    for color_sample, depth_sample in zip(colors, depths):
        assert color_sample.log_time_ns == depth_sample.log_time_ns
        color = codec.decode_color(color_sample.message)
        assert color.shape == (CAMERA_HEIGHT, CAMERA_WIDTH, 3)
        # the fake encodes the frame number in the wall's colour (and, separately, in the wall's depth)
        number, error = frame_number_from_wall_color(np.median(color[jpeg_wall].astype(int), axis=0), CAMERA_FPS)
        assert error <= JPEG_TOLERANCE, (number, error)
        plate_median = np.median(color[jpeg_plate].astype(int), axis=0)
        assert np.abs(plate_median - PLATE_COLOR).max() <= JPEG_SATURATED_TOLERANCE, plate_median
        depth = codec.decode_depth(depth_sample.message)
        assert depth.shape == (CAMERA_HEIGHT, CAMERA_WIDTH)
        # The colour frame's own depth frame, or (when librealsense lost that one under load) its neighbour: the
        # driver keeps the pairing closest in time.
        depth_spec = synthetic_frame(frame_number_from_wall_depth(depth[wall][0]), CAMERA_FPS)
        assert abs(depth_spec.number - number) <= 1, (number, depth_spec.number)
        # depth aligned to colour, losslessly: plate and wall where the colour image shows them
        np.testing.assert_array_equal(depth[reliable], scene.depth_seen_from_color(depth_spec)[reliable])
        numbers.append(number)
    assert numbers == sorted(set(numbers)) and numbers[-1] == CAMERA_FRAMES - 1  # in order, no repeats, to the end
    gaps = (numbers[-1] - numbers[0] + 1) - len(numbers)
    # The playback runs in real time from camera.start() on (before the recording: the calibration needs the
    # intrinsics); librealsense drops the frames nobody has read yet, so on a loaded machine the first frame the driver
    # gets may be a few (in CI under load, 9) into the file. From that frame on, each frame of the file is recorded or
    # counted as dropped (the assertion on the driver's count below): nothing in between is lost silently.
    assert len(numbers) >= CAMERA_FRAMES // 2, numbers[0]
    # Every frame missing in the middle was counted as dropped, and nothing else was (the driver's own count covers
    # the camera's whole life, as `numbers` does: every frame it delivered is in the episode). The episode is charged
    # those of them that happened once it was recording.
    assert camera.dropped_samples() == gaps and skipped <= gaps
    # Publish times are the camera's own clock (the recording's stamps) plus the mapper's offset, which only ever
    # drops (it keeps the least-delayed arrival), and never run ahead of arrival (log time).
    camera_ns = np.array([round(synthetic_frame(n, CAMERA_FPS).timestamp_ms * 1e6) for n in numbers], dtype=np.int64)
    publish_ns = np.array([s.publish_time_ns for s in colors], dtype=np.int64)
    assert np.all(np.diff(publish_ns - camera_ns) <= 0)
    assert np.all(publish_ns <= np.array([s.log_time_ns for s in colors], dtype=np.int64))
    assert calibration.message.K[0] == CAMERA_FX and calibration.message.width == CAMERA_WIDTH
    assert stats[color_topic].disconnected and stats[depth_topic].disconnected  # end of the recording
    assert color_topic in end["disconnected"].split(",")


# ---- PaXini GEN1 -----------------------------------------------------------------------------------------------------
def test_paxini_gen1_stream_with_unplug_recorded_bit_exact(tmp_path):
    pytest.importorskip("serial", reason=PAXINI_REASON)
    from fakes.paxini_board import FakePaxiniGen1Board, Gen1StreamPlan

    from adaptac_collect.devices.paxini import GROUP_EE, PaxiniGen1Tactile
    from adaptac_collect.devices.real_config import PaxiniGen1Config, PaxiniGen1PortConfig
    from retarget.tactile_layout import PAD_NAMES

    board = FakePaxiniGen1Board()
    sensor = PaxiniGen1Tactile(
        PaxiniGen1Config(ports=(PaxiniGen1PortConfig(board.path, "thumb", "index"),), idle_gap_s=TACTILE_IDLE_GAP_S)
    )
    # Mid-stream truncations, then the cable is pulled in the middle of one more frame.
    plan = Gen1StreamPlan(cycles=TACTILE_CYCLES, rate_hz=TACTILE_RATE_HZ, seed=21, unplug_after=True,
                          truncate_final_frame=True)
    try:
        sensor.start()  # the port must be open before the board streams (start() discards stale input)
        board.start(plan)
        path = record(tmp_path / "paxini.mcap", RigDevices(tactile=sensor), UNTIL_THE_DEVICE_ENDS)  # the unplug ends it
        board.join()
    finally:
        sensor.close()
        board.close()
    driver = sensor.stats()
    with Episode(path) as episode:
        samples = messages(episode, schema.TOPIC_TACTILE)
        stats = final_stats(episode)
        assert_lossless(episode, stats, [schema.TOPIC_TACTILE])
        assert_closed_cleanly(path, episode)
        end = episode.end_record
    assert stats[schema.TOPIC_TACTILE].disconnected
    assert schema.TOPIC_TACTILE in end["disconnected"].split(",")
    assert len(samples) == driver["emitted"] and driver["queue_dropped"] == 0  # every frame before the unplug

    board_pads = {PAD_NAMES.index(f"{finger}_{side}") for finger in ("thumb", "index") for side in ("tip", "pulp")}
    recorded = {pad: set() for pad in range(len(PAD_NAMES))}
    for sample in samples:
        assert sample.log_time_ns == sample.publish_time_ns  # the boards have no clock of their own
        forces, valid = codec.tactile_from_message(sample.message)
        assert forces.shape == (8, 15, 3) and forces.dtype == np.float32
        assert set(np.flatnonzero(valid)) <= board_pads  # pads of the unconnected board are never valid
        for pad in np.flatnonzero(valid):
            recorded[pad].add(forces[pad].tobytes())
    ledger = board.ledger
    intact = [f for f in ledger.frames if f.intact]
    assert driver["ports"][board.path]["frames"] == len(intact)
    assert ledger.truncated_midstream > 0 and ledger.truncated_final == 1
    assert driver["ports"][board.path]["malformed"] == ledger.truncated_midstream + ledger.truncated_final
    for sent in ledger.frames:
        finger = "thumb" if sent.group == GROUP_EE else "index"
        pad = PAD_NAMES.index(f"{finger}_{sent.segment}")
        # newtons in the canonical layout, bit-exact; a truncated frame's reading never appears
        assert (sent.forces.astype(np.float32).tobytes() in recorded[pad]) == sent.intact, (sent.cycle, pad)
    assert len(samples) <= len(intact)  # every sample brings at least one new pad reading


def test_paxini_drops_before_the_recording_are_not_charged_to_it(tmp_path):
    pytest.importorskip("serial", reason=PAXINI_REASON)
    from fakes.paxini_board import FakePaxiniGen1Board, Gen1StreamPlan

    from adaptac_collect.devices.paxini import PaxiniGen1Tactile
    from adaptac_collect.devices.real_config import PaxiniGen1Config, PaxiniGen1PortConfig

    board = FakePaxiniGen1Board()
    sensor = PaxiniGen1Tactile(
        PaxiniGen1Config(ports=(PaxiniGen1PortConfig(board.path, "thumb", "index"),), idle_gap_s=TACTILE_IDLE_GAP_S,
                         queue_size=4)
    )
    try:
        sensor.start()
        # Nobody reads for 30 board cycles (a stalled consumer): the 4-frame queue must drop the oldest.
        board.start(Gen1StreamPlan(cycles=30, truncate_probability=0.0, unplug_after=True, truncate_final_frame=False))
        board.join()
        time.sleep(0.2)
        path = record(tmp_path / "paxini_drops.mcap", RigDevices(tactile=sensor), UNTIL_THE_DEVICE_ENDS)
    finally:
        sensor.close()
        board.close()
    driver_dropped = sensor.stats()["queue_dropped"]
    assert driver_dropped > 0
    with Episode(path) as episode:
        stream = final_stats(episode)[schema.TOPIC_TACTILE]
        end = episode.end_record
    # The driver's drops are visible to the recorder (dropped_samples), but these all happened before the recording
    # started, so the episode is charged none of them; the frames still queued are recorded.
    assert sensor.dropped_samples() == driver_dropped
    assert stream.device_dropped == 0 and end["total_dropped"] == "0"
    assert stream.written == 4


# ---- LEAP hand over Dynamixel ----------------------------------------------------------------------------------------
@pytest.fixture
def dynamixel_bus():
    pytest.importorskip("dynamixel_sdk", reason=LEAP_REASON)
    from fakes.dynamixel_bus import FakeDynamixelBus

    bus = FakeDynamixelBus()
    yield bus
    bus.close()


def leap_hand(bus, **kwargs):
    from adaptac_collect.devices.leap_dynamixel import LeapDynamixelHand
    from adaptac_collect.devices.real_config import LeapHandConfig

    return LeapDynamixelHand(LeapHandConfig(port=bus.path), **kwargs)


def joint_ticks(q: np.ndarray) -> np.ndarray:
    """Goal/present position ticks for joint angles (motor k = q[k] + pi, 4096 ticks per turn)."""
    return DYNAMIXEL_CENTER_TICKS + np.rint(np.asarray(q) * DYNAMIXEL_TICKS_PER_RAD).astype(int)


def test_leap_hand_state_recorded_as_the_fake_motors_ticks(dynamixel_bus, tmp_path):
    from fakes.dynamixel_bus import ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION, INST_SYNC_READ

    hand = leap_hand(dynamixel_bus)
    # Every motor at its own position inside the joint limits: start() holds it there, so nothing moves.
    fractions = np.linspace(0.2, 0.8, 16)
    ticks = joint_ticks(hand.model.lower + fractions * (hand.model.upper - hand.model.lower))
    for motor, tick in enumerate(ticks):
        dynamixel_bus.set_register(motor, ADDR_PRESENT_POSITION, 4, int(tick))
        dynamixel_bus.set_register(motor, ADDR_GOAL_POSITION, 4, int(tick))
    expected_q = (ticks - DYNAMIXEL_CENTER_TICKS) / DYNAMIXEL_TICKS_PER_RAD
    hand.start()  # its start-up reads (holding the present pose) are not the recording's (start() is idempotent)
    reads_before = len(dynamixel_bus.instructions(INST_SYNC_READ))
    path = record(tmp_path / "leap_state.mcap", RigDevices(hand=hand), RECORD_S)
    reads_during = len(dynamixel_bus.instructions(INST_SYNC_READ)) - reads_before
    with Episode(path) as episode:
        states = messages(episode, schema.TOPIC_HAND_STATE)
        stats = final_stats(episode)
        assert_lossless(episode, stats, [schema.TOPIC_HAND_STATE])
        assert_closed_cleanly(path, episode)
        assert schema.TOPIC_HAND_COMMAND not in episode.topics()  # no controller, no commands
    # every recorded state is a bus read (the driver also reads outside the recorder's loop, so not all reads are
    # samples); none was lost on the way: received == written == recorded (assert_lossless above)
    assert 0 < len(states) <= reads_during
    for sample in states:
        assert list(sample.message.names) == [str(k) for k in range(16)]
        np.testing.assert_allclose(codec.joints_from_message(sample.message, hand.joint_names), expected_q, atol=1e-12)
        assert np.all(np.asarray(sample.message.velocity) == 0) and np.all(np.asarray(sample.message.effort) == 0)
        assert sample.log_time_ns == sample.publish_time_ns


class JointWave(Controller):
    """Slow sine on every joint from the flat pose; remembers what it sent (a hand-only controller)."""

    def __init__(self, amplitudes: np.ndarray, wave_hz: float, arm_home: np.ndarray | None = None):
        self.amplitudes = np.asarray(amplitudes, float)
        self.wave_hz = wave_hz
        self.arm_home = arm_home
        self.sent: list[Command] = []
        self._start_ns: int | None = None

    def reset(self) -> None:
        self._start_ns = None
        self.sent.clear()

    def step(self, now_ns: int) -> Command:
        if self._start_ns is None:
            self._start_ns = now_ns
        phase = math.sin(2 * math.pi * self.wave_hz * (now_ns - self._start_ns) / 1e9)
        tcp = None
        if self.arm_home is not None:
            tcp = self.arm_home.copy()
            tcp[1] += ARM_WAVE_M * phase
        command = Command(tcp_target=tcp, hand_q=self.amplitudes * phase, source="pytest-wave")
        self.sent.append(command)
        return command


def test_leap_hand_commands_reach_the_bus_and_the_episode(dynamixel_bus, tmp_path):
    """Nothing here depends on how fast the machine runs the control loop: the watchdog cannot fire, the rate
    limiter cannot clip the wave (see SteppingClock), and the state is checked against the commands by order only."""
    from fakes.dynamixel_bus import ADDR_GOAL_POSITION, INST_SYNC_WRITE

    from adaptac_collect.devices.real_config import SafetyConfig

    hand = leap_hand(dynamixel_bus, safety=SafetyConfig(command_timeout_s=UNREACHABLE_TIMEOUT_S),
                     limiter_clock=SteppingClock(1.0))
    controller = JointWave(HAND_WAVE_AMPLITUDES, HAND_WAVE_HZ)
    hand.start()  # start() is idempotent: the recorder's own call does nothing more
    start_q = hand.read_state(1.0).position  # where the fingers rest before any command
    path = record(tmp_path / "leap_command.mcap", RigDevices(hand=hand), RECORD_S, controller)
    with Episode(path) as episode:
        commands = messages(episode, schema.TOPIC_HAND_COMMAND)
        states = messages(episode, schema.TOPIC_HAND_STATE)
        stats = final_stats(episode)
        assert_lossless(episode, stats, [schema.TOPIC_HAND_COMMAND, schema.TOPIC_HAND_STATE])
        assert_closed_cleanly(path, episode)
        topics = episode.topics()
    assert schema.TOPIC_ACTION not in topics and schema.TOPIC_ARM_COMMAND not in topics  # /action needs the arm too
    sent = controller.sent
    assert sent and len(commands) == len(sent)  # every command the controller made is in the episode
    for sample, command in zip(commands, sent):
        # the command as the driver applied it (clamped and rate-limited): the wave stays inside both, so equal
        np.testing.assert_allclose(codec.joints_from_message(sample.message, hand.joint_names), command.hand_q,
                                   rtol=0, atol=1e-12)
    # One sync write of the goal per command, after the one that holds the start pose (and no watchdog holds).
    goal_writes = [p for _, p in dynamixel_bus.instructions(INST_SYNC_WRITE)
                   if int.from_bytes(p[0:2], "little") == ADDR_GOAL_POSITION]
    assert hand.holds == 0 and len(goal_writes) == len(sent) + 1
    goals = np.array([dynamixel_bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
    np.testing.assert_array_equal(goals, joint_ticks(sent[-1].hand_q))  # the wave is within limits and rate
    # The recorded state follows the recorded commands: a fake servo moves from where it was towards its goal,
    # never past it, so each state lies between the start pose and the goals commanded before it was read.
    command_times = np.array([s.log_time_ns for s in commands])
    command_q = np.array([c.hand_q for c in sent])
    state_q = np.array([codec.joints_from_message(s.message, hand.joint_names) for s in states])
    for sample, q in zip(states, state_q):
        earlier = command_q[: np.searchsorted(command_times, sample.log_time_ns, side="left")]
        low = np.minimum(start_q, earlier.min(axis=0)) if len(earlier) else start_q
        high = np.maximum(start_q, earlier.max(axis=0)) if len(earlier) else start_q
        assert np.all(q >= low - ONE_TICK_RAD) and np.all(q <= high + ONE_TICK_RAD), (sample.log_time_ns, q)
    assert np.abs(command_q).max() > 0.25  # the wave did move the fingers ...
    assert np.abs(state_q).max() > 0.5 * np.abs(command_q).max()  # ... and the recorded state shows it


# ---- Flexiv ----------------------------------------------------------------------------------------------------------
@pytest.fixture
def robot_world(monkeypatch):
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)  # no flexivrdk wheel exists for Python 3.11: the fake stands in for it
    world = FakeRobotWorld.create(ARM_SERIAL)
    world.ext_wrench = np.array(EXTERNAL_WRENCH)
    yield world
    flexivrdk_fake.reset()


def test_flexiv_arm_state_and_tcp_recorded(robot_world, tmp_path):
    from adaptac_collect.devices.flexiv import FlexivArm
    from adaptac_collect.devices.real_config import FlexivConfig

    arm = FlexivArm(FlexivConfig(robot_sn=ARM_SERIAL))
    path = record(tmp_path / "flexiv.mcap", RigDevices(arm=arm), 1.0)
    with Episode(path) as episode:
        states = messages(episode, schema.TOPIC_ARM_STATE)
        transforms = messages(episode, schema.TOPIC_TF)
        stats = final_stats(episode)
        assert_closed_cleanly(path, episode)
    assert robot_world.ft_zeroed and robot_world.stops >= 1  # brought up, and stopped on close
    assert states and transforms
    home_tcp = codec.pose7_to_matrix(np.array(HOME_TCP_POSE))
    for sample in states:  # the home plan ran before recording: the arm rests at the fake's home pose
        np.testing.assert_allclose(sample.message.tcp_pose, HOME_TCP_POSE, atol=1e-12)
        np.testing.assert_allclose(sample.message.joint_positions, HOME_Q, atol=1e-12)
        np.testing.assert_allclose(sample.message.external_wrench, EXTERNAL_WRENCH, atol=1e-12)
        assert sample.message.frame_id == schema.FRAME_BASE
    for sample in transforms:
        (key, matrix), = codec.transforms_from_message(sample.message).items()
        assert key == (schema.FRAME_BASE, schema.FRAME_TCP)
        np.testing.assert_allclose(matrix, home_tcp, atol=1e-9)
    rate = log_rate_hz(states)
    stream = stats[schema.TOPIC_ARM_STATE]
    assert (
        rate <= RDK_STATE_RATE_HZ * 1.1 and stream.dropped == 0
    ), (
        f"/arm/state recorded at {rate:.0f} Hz (the RDK updates at {RDK_STATE_RATE_HZ:.0f} Hz) with "
        f"{stream.dropped} dropped of {stream.received} received",
    )
    assert_lossless(episode, stats, [schema.TOPIC_ARM_STATE, schema.TOPIC_TF])
    assert [s.log_time_ns for s in transforms] == [s.log_time_ns for s in states]  # one /tf per state


# ---- the whole real rig from a RIG.yaml ------------------------------------------------------------------------------
def test_full_real_rig_from_rig_yaml(camera_recording, robot_world, tmp_path):
    pytest.importorskip("serial", reason=PAXINI_REASON)
    pytest.importorskip("dynamixel_sdk", reason=LEAP_REASON)
    from fakes.dynamixel_bus import ADDR_GOAL_POSITION, FakeDynamixelBus
    from fakes.paxini_board import FakePaxiniGen1Board, Gen1StreamPlan

    from adaptac_collect.devices.real_config import build_real_devices
    from retarget.tactile_layout import PAD_NAMES

    board, bus = FakePaxiniGen1Board(), FakeDynamixelBus()
    rig_yaml = tmp_path / "RIG.yaml"
    rig_yaml.write_text(
        "name: fake-bench\n"
        f"cameras:\n  - {{name: {CAMERA_NAME}, width: {CAMERA_WIDTH}, height: {CAMERA_HEIGHT}, fps: {CAMERA_FPS}, "
        f"playback_file: {camera_recording}}}\n"
        "tactile:\n  backend: paxini_gen1\n  gen1:\n"
        f"    idle_gap_s: {TACTILE_IDLE_GAP_S}\n"
        f"    ports:\n      - {{path: {board.path}, finger_group_ee: middle, finger_group_ff: ring}}\n"
        f"hand:\n  port: {bus.path}\n  side: right\n"
        f"arm:\n  robot_sn: {ARM_SERIAL}\n"
        f"safety:\n  command_timeout_s: {UNREACHABLE_TIMEOUT_S}\n"
    )
    controller = JointWave(HAND_WAVE_AMPLITUDES, HAND_WAVE_HZ, arm_home=np.array(HOME_TCP_POSE))
    rig = None
    try:
        rig = build_real_devices(rig_yaml)  # starts the camera (its intrinsics go into the calibration record)
        devices = rig.devices
        devices.arm.limiter_clock = SteppingClock(1.0)  # the host-side limiter never clips the arm's wave
        devices.tactile.start()
        board.start(Gen1StreamPlan(cycles=int(TACTILE_RATE_HZ * RECORD_S * 2), truncate_probability=0.0,
                                   unplug_after=False, truncate_final_frame=False))
        path = record(tmp_path / "rig.mcap", devices, RECORD_S, controller, rig=rig, config=ROOMY_FRAME_QUEUE)
    finally:
        if rig is not None:
            rig.close()
        board.close()
        bus.close()
    color_topic, depth_topic = schema.camera_color_topic(CAMERA_NAME), schema.camera_depth_topic(CAMERA_NAME)
    sensor_topics = [color_topic, depth_topic, schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE]
    command_topics = [schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_COMMAND, schema.TOPIC_ACTION]
    with Episode(path) as episode:
        topics = episode.topics()
        stats = final_stats(episode)
        actions = messages(episode, schema.TOPIC_ACTION)
        arm_commands = messages(episode, schema.TOPIC_ARM_COMMAND)
        tactile = messages(episode, schema.TOPIC_TACTILE)
        arm_rate = log_rate_hz(messages(episode, schema.TOPIC_ARM_STATE))
        # Checked first: while the arm loop spins, nothing below is meaningful.
        assert arm_rate <= RDK_STATE_RATE_HZ * 1.1, f"/arm/state recorded at {arm_rate:.0f} Hz"
        assert_closed_cleanly(path, episode)
        assert episode.info.rig == "fake-bench" and episode.info.hand_side == "right"
        assert "<robot" in episode.hand_model_urdf
        assert episode.metadata[schema.METADATA_ROBOT]["arm"] == f"Flexiv Rizon 4 {ARM_SERIAL}"
        assert episode.calibration[f"camera/{CAMERA_NAME}"]["fx"] == CAMERA_FX
    for topic in sensor_topics + command_topics + [schema.TOPIC_TF, schema.camera_calibration_topic(CAMERA_NAME)]:
        assert topics[topic].count > 0, topic
    assert topics[color_topic].count == topics[depth_topic].count  # every colour frame with its aligned depth
    # The controller's every command went to both devices and into /action.
    sent = controller.sent
    assert len(actions) == len(arm_commands) == len(sent)
    for action, arm_command, command in zip(actions, arm_commands, sent):
        np.testing.assert_allclose(action.message.values, codec.action_vector(command.tcp_target, command.hand_q))
        np.testing.assert_allclose(arm_command.message.tcp_target, command.tcp_target)
        assert action.message.source == "pytest-wave"
    # The arm streams the newest target at its own rate: every target the robot got is one the controller sent,
    # in the order they were sent (the stream skips the ones that a newer target replaced before its tick).
    assert robot_world.commands
    sent_targets = np.array([c.tcp_target for c in sent])
    position = 0
    for _, streamed, _ in robot_world.commands:
        matches = np.flatnonzero(np.all(np.abs(sent_targets[position:] - streamed) <= 1e-12, axis=1))
        assert matches.size, f"the robot got {streamed}, which the controller did not send (after #{position})"
        position += int(matches[0])
    goals = np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
    np.testing.assert_array_equal(goals, joint_ticks(sent[-1].hand_q))
    valid_pads = {int(p) for s in tactile for p in np.flatnonzero(codec.tactile_from_message(s.message)[1])}
    assert valid_pads == {PAD_NAMES.index(f"{f}_{s}") for f in ("middle", "ring") for s in ("tip", "pulp")}
    assert_lossless(episode, stats, [t for t in sensor_topics + command_topics if t not in (color_topic, depth_topic)])
    # The camera plays in real time from build_real_devices on: on a loaded machine librealsense or the driver's
    # queue may lose frames before the recorder reads them. Those are the device's (counted in device_dropped, checked
    # exactly in test_realsense_playback_recorded_frame_for_frame); the recorder itself loses none it received.
    for topic in (color_topic, depth_topic):
        stream = stats[topic]
        assert stream.dropped == 0 and stream.written == topics[topic].count, (topic, stream)
    assert stats[color_topic].received == stats[color_topic].written
