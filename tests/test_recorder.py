"""The recorder on real threads, real files and a real subprocess killed with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.contract import schema
from adaptac_collect.devices import synthetic
from adaptac_collect.devices.base import DeviceDisconnected, DeviceTimeout, TactileFrame, TactileSensor
from adaptac_collect.devices.replay import ReplayConfig, ReplayRig
from adaptac_collect.contract.reader import Episode, TruncatedEpisodeError
from adaptac_collect.contract.summary import summarize
from adaptac_collect.contract.writer import EpisodeExistsError
from adaptac_collect.session.recorder import Recorder, RecorderConfig, RigDevices
from adaptac_collect.contract.repair import repair
from adaptac_collect.session.rigs import build_synthetic_rig, new_episode_info

SMALL = synthetic.SyntheticRigConfig(width=160, height=120, pattern_frames=4)


def record_synthetic(path: Path, seconds: float, config=SMALL, recorder_config=RecorderConfig()) -> Path:
    rig = build_synthetic_rig(config)
    info = new_episode_info("unit", "tester", rig)
    recorder = Recorder(path, info, rig.devices, None, recorder_config, rig.calibration, rig.robot, None,
                        rig.static_transforms)
    return recorder.run(seconds)


def test_synthetic_recording_has_every_stream_at_its_rate(tmp_path):
    path = record_synthetic(tmp_path / "syn.mcap", 2.0)
    with Episode(path) as episode:
        topics = episode.topics()
        for topic, rate in [("/camera/main/color", 30), ("/camera/main/depth", 30), ("/tactile", 100),
                            ("/hand/state", 100), ("/arm/state", 100)]:
            assert topics[topic].rate_hz == pytest.approx(rate, rel=0.05), topic
            assert topics[topic].count >= rate * 1.7
        summary = summarize(episode)
        assert summary.total_dropped == 0
        assert summary.complete
        stats = [s.message for s in episode.messages(schema.TOPIC_RECORDER_STATS)]
        assert len(stats) >= 2
        streams = {s.topic: s for s in stats[-1].streams}
        assert streams["/tactile"].written == topics["/tactile"].count
        assert streams["/tactile"].received == streams["/tactile"].written
        assert "camera/main" in episode.calibration
        assert not path.with_name(path.name + ".recording").exists()


class _BurstyTactile(TactileSensor):
    """Delivers samples far faster than a tiny writer queue can take them, then disconnects."""

    def __init__(self, count: int):
        self.count = count
        self.sent = 0

    def read(self, timeout_s):
        if self.sent >= self.count:
            raise DeviceDisconnected("bursty tactile unplugged")
        self.sent += 1
        t = time.time_ns()
        forces = np.zeros((8, 15, 3), np.float32)
        if self.sent == 5:
            forces[2, 3, 0] = np.nan
        return TactileFrame(forces, np.ones(8, bool), t, t)

    def close(self):
        pass


def test_drops_are_counted_and_disconnect_is_reported(tmp_path):
    device = _BurstyTactile(20000)
    config = RecorderConfig(writer_queue_capacity=4)
    info = new_episode_info("unit", "tester", build_synthetic_rig(SMALL))
    recorder = Recorder(tmp_path / "drops.mcap", info, RigDevices(tactile=device), None, config)
    path = recorder.run(30.0)  # ends early: every sensing device disconnected
    with Episode(path) as episode:
        written = episode.topics()["/tactile"].count
        stats = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message
        tactile = next(s for s in stats.streams if s.topic == "/tactile")
        assert tactile.received == 20000
        assert tactile.dropped > 0
        assert tactile.written == written == tactile.received - tactile.dropped
        assert tactile.disconnected
        assert episode.end_record["disconnected"] == "/tactile"
        nan_samples = [s for s in episode.messages("/tactile") if np.isnan(s.message.forces).any()]
        assert tactile.nan_samples == 1
        for sample in nan_samples:  # kept as recorded, but the pad is marked invalid
            assert list(sample.message.valid) == [True, False] + [True] * 6 or not sample.message.valid[1]


def test_existing_episode_is_never_overwritten(tmp_path):
    path = record_synthetic(tmp_path / "once.mcap", 0.3)
    before = path.read_bytes()
    with pytest.raises(EpisodeExistsError):
        record_synthetic(path, 0.3)
    assert path.read_bytes() == before


def test_replay_reproduces_the_recording(tmp_path):
    source = record_synthetic(tmp_path / "source.mcap", 1.0)
    rig = ReplayRig(source, ReplayConfig(realtime=False, restamp=False))
    got = []
    try:
        while True:
            got.append(rig.tactile.read(2.0))
    except DeviceDisconnected:
        pass
    with Episode(source) as episode:
        recorded = list(episode.messages("/tactile"))
    assert len(got) == len(recorded)
    assert [f.host_time_ns for f in got] == [s.log_time_ns for s in recorded]
    rig.close()

    # At recorded timing, re-recorded through the recorder: same counts, and wall time ~ episode time.
    rig = ReplayRig(source, ReplayConfig(realtime=True))
    info = new_episode_info("replayed", "tester", build_synthetic_rig(SMALL))
    devices = RigDevices(cameras=rig.cameras, tactile=rig.tactile, hand=rig.hand, arm=rig.arm)
    start = time.monotonic()
    copy = Recorder(tmp_path / "copy.mcap", info, devices).run(10.0)
    assert 0.8 < time.monotonic() - start < 3.0
    rig.close()
    with Episode(copy) as a, Episode(source) as b:
        for topic in ("/tactile", "/camera/main/color", "/hand/state", "/arm/state"):
            assert a.topics()[topic].count == b.topics()[topic].count, topic


def test_replay_timeout_then_end(tmp_path):
    source = record_synthetic(tmp_path / "s.mcap", 0.3)
    rig = ReplayRig(source, ReplayConfig(realtime=True, speed=0.01))  # 100x slower: reads time out
    with pytest.raises(DeviceTimeout):
        rig.hand.read_state(0.05)
    rig.close()


@pytest.mark.slow
def test_sigkill_then_repair_loses_at_most_one_second(tmp_path):
    out = tmp_path / "killed.mcap"
    command = [sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic", "--duration", "60",
               "--output", str(out), "--quiet", "--set", "synthetic.width=320", "--set", "synthetic.height=240"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    recording = out.with_name(out.name + ".recording")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (recording.exists() and recording.stat().st_size > 2_000_000):
        assert process.poll() is None, process.communicate()[1].decode()
        time.sleep(0.1)
    time.sleep(2.0)
    killed_at_ns = time.time_ns()
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not out.exists() and recording.exists()
    with pytest.raises(TruncatedEpisodeError):
        Episode(recording)
    report = repair(recording)
    assert report.output == out
    with Episode(out) as episode:
        assert episode.verify() == report.messages
        topics = episode.topics()
        for topic in ("/camera/main/color", "/tactile", "/hand/state", "/arm/state"):
            lost_s = (killed_at_ns - topics[topic].last_ns) / 1e9
            assert lost_s <= 1.0, f"{topic} lost {lost_s:.2f} s"
            assert topics[topic].count > 50
        assert episode.info.rig == "synthetic"


def test_sigterm_finishes_the_file_cleanly(tmp_path):
    out = tmp_path / "term.mcap"
    command = [sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic", "--duration", "60",
               "--output", str(out), "--quiet", "--set", "synthetic.width=160", "--set", "synthetic.height=120"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recording = out.with_name(out.name + ".recording")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (recording.exists() and recording.stat().st_size > 200_000):
        assert process.poll() is None, process.communicate()[1]
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 0, stderr
    assert "drops total 0" in stdout
    with Episode(out) as episode:
        assert episode.end_record is not None
        assert episode.verify() > 0


class _UnpluggedCamera(synthetic.SyntheticCamera):
    def start(self):
        raise DeviceDisconnected("camera front (serial 123) is not connected")


def test_device_failing_to_start_leaves_no_file(tmp_path):
    rig = build_synthetic_rig(SMALL)
    devices = RigDevices(cameras={"main": _UnpluggedCamera(SMALL)}, tactile=rig.devices.tactile)
    recorder = Recorder(tmp_path / "x.mcap", new_episode_info("unit", "t", rig), devices)
    with pytest.raises(DeviceDisconnected, match="not connected"):
        recorder.run(1.0)
    assert list(tmp_path.iterdir()) == []


class _LossyTactile(synthetic.SyntheticTactile):
    """A tactile device that loses every third sample on its side (like a driver queue overflowing)."""

    def __init__(self):
        super().__init__(SMALL)
        self.dropped = 7  # lost before the recording started: not this episode's

    def read(self, timeout_s):
        frame = super().read(timeout_s)
        if self._ticker.index % 3 == 0:
            self.dropped += 1
        return frame


def test_device_drops_during_the_recording_reach_the_stats(tmp_path):
    device = _LossyTactile()
    info = new_episode_info("unit", "t", build_synthetic_rig(SMALL))
    path = Recorder(tmp_path / "lossy.mcap", info, RigDevices(tactile=device)).run(0.6)
    with Episode(path) as episode:
        stream = next(s for s in list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams
                      if s.topic == "/tactile")
        assert stream.device_dropped == device.dropped - 7 > 0
        assert episode.end_record["total_dropped"] == str(device.dropped - 7)


class _FaultyArm(synthetic.SyntheticArm):
    def command_tcp(self, tcp_pose):
        raise RuntimeError("Flexiv: the E-stop is pressed; release it, then call clear_fault()")


def test_command_errors_are_recorded_and_the_control_loop_goes_on(tmp_path):
    from adaptac_collect.session.controllers import Command, Controller

    class Wave(Controller):
        def step(self, now_ns):
            return Command(np.array([0.5, 0, 0.3, 1, 0, 0, 0.0]), np.full(16, 0.1), "test")

    rig = build_synthetic_rig(SMALL)
    devices = RigDevices(hand=rig.devices.hand, arm=_FaultyArm(SMALL))
    path = Recorder(tmp_path / "faulty.mcap", new_episode_info("unit", "t", rig), devices, Wave()).run(0.5)
    with Episode(path) as episode:
        topics = episode.topics()
        streams = {s.topic: s for s in list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams}
        assert topics["/hand/command"].count >= 10  # the hand kept being commanded
        assert "/arm/command" not in topics and "/action" not in topics  # nothing was applied to the arm
        assert streams["/arm/command"].errors >= 10 and "E-stop" in streams["/arm/command"].last_error
        assert "E-stop" in episode.end_record["errors"]
        summary = summarize(episode)
        assert "E-stop" in summary.errors["/arm/command"]


def test_a_spinning_device_loop_gives_up_realtime_priority(tmp_path):
    """The bursty tactile never blocks: its loop must not keep SCHED_FIFO (it would starve the writer)."""
    import threading

    from adaptac_collect.session import recorder as recorder_module

    dropped_back = threading.Event()
    original = recorder_module._drop_realtime_priority

    def spy():
        dropped_back.set()
        original()

    recorder_module._drop_realtime_priority = spy
    try:
        device = _BurstyTactile(200000)
        info = new_episode_info("unit", "tester", build_synthetic_rig(SMALL))
        recorder = Recorder(tmp_path / "spin.mcap", info, RigDevices(tactile=device), None,
                            RecorderConfig(realtime_max_rate_hz=1000.0))
        recorder.run(1.5)
    finally:
        recorder_module._drop_realtime_priority = original
    if recorder.realtime_loops["granted"] == 0:
        pytest.skip("this process may not use SCHED_FIFO (no CAP_SYS_NICE), so there is no priority to give up")
    assert dropped_back.is_set()
