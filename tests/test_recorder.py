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
from episode_checks import assert_clean_stop
from mcap_chunks import complete_chunk_messages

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
        stats = [s.message for s in episode.messages(schema.TOPIC_RECORDER_STATS)]
        assert len(stats) >= 2
        streams = {s.topic: s for s in stats[-1].streams}
        for topic, rate in [("/camera/main/color", 30), ("/camera/main/depth", 30), ("/tactile", 100),
                            ("/hand/state", 100), ("/arm/state", 100)]:
            # The device's own stamps are its ticks: every tick it produced is in the file, one period apart
            # (a lost sample would leave a gap of two periods), whatever the machine's load.
            stamps = [s.publish_time_ns for s in episode.messages(topic, decode=False)]
            assert len(stamps) == topics[topic].count >= 2, topic
            assert set(np.diff(stamps).tolist()) == {int(1e9 / rate)}, topic
            # Every sample the recorder received was written, and the stats count exactly what is in the file.
            assert streams[topic].received == streams[topic].written == topics[topic].count, topic
            assert streams[topic].dropped == 0 and streams[topic].device_dropped == 0, topic
        summary = summarize(episode)
        assert summary.total_dropped == 0
        assert summary.complete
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


class _ScriptedTactile(TactileSensor):
    """A handful of samples, then unplugged: far too few to fill the writer queue, so every one is recorded."""

    def __init__(self, frames: list[tuple[np.ndarray, np.ndarray]]):
        self.frames = list(frames)

    def read(self, timeout_s):
        if not self.frames:
            raise DeviceDisconnected("scripted tactile unplugged")
        forces, valid = self.frames.pop(0)
        t = time.time_ns()
        return TactileFrame(forces, valid, t, t)

    def close(self):
        pass


def test_a_nan_sample_is_kept_with_exactly_its_nan_pad_marked_invalid(tmp_path):
    rng = np.random.default_rng(3)
    frames = []
    for k in range(10):
        forces = rng.normal(0, 1, (8, 15, 3)).astype(np.float32)
        valid = np.ones(8, bool)
        if k == 4:
            forces[2, 3, 0] = np.nan  # one taxel of pad 2 (middle tip) reads NaN
        if k == 7:
            valid[5] = False  # the device itself marks pad 5 invalid: kept as it is
        frames.append((forces, valid))
    device = _ScriptedTactile(frames)
    info = new_episode_info("unit", "tester", build_synthetic_rig(SMALL))
    path = Recorder(tmp_path / "nan.mcap", info, RigDevices(tactile=device)).run(30.0)  # ends on the disconnect
    with Episode(path) as episode:
        recorded = [s.message for s in episode.messages("/tactile")]
        stats = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message
    tactile = next(s for s in stats.streams if s.topic == "/tactile")
    assert len(recorded) == tactile.received == tactile.written == 10 and tactile.dropped == 0
    assert tactile.nan_samples == 1
    valid = [list(m.valid) for m in recorded]
    all_valid = [True] * 8
    assert valid[4] == [True, True, False, True, True, True, True, True]  # exactly the NaN pad
    assert valid[7] == [True] * 5 + [False] + [True] * 2
    assert [v for k, v in enumerate(valid) if k not in (4, 7)] == [all_valid] * 8
    forces = np.asarray(recorded[4].forces).reshape(8, 15, 3)
    assert np.isnan(forces[2, 3, 0]) and np.isnan(forces).sum() == 1  # kept as recorded
    np.testing.assert_array_equal(forces[[0, 1, 3, 4, 5, 6, 7]], frames[4][0][[0, 1, 3, 4, 5, 6, 7]])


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
        assert tactile.nan_samples == 1  # counted on receipt, even when the queue then drops the sample
        assert len(nan_samples) <= 1  # it may have been dropped; if not, exactly pad 2 is invalid
        for sample in nan_samples:
            assert list(sample.message.valid) == [True, True, False] + [True] * 5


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

    # At recorded timing, re-recorded through the recorder: every sample, each restamped onto now at its recorded
    # offset (one constant shift for the whole episode), none lost by the replay or the recorder.
    rig = ReplayRig(source, ReplayConfig(realtime=True))
    info = new_episode_info("replayed", "tester", build_synthetic_rig(SMALL))
    devices = RigDevices(cameras=rig.cameras, tactile=rig.tactile, hand=rig.hand, arm=rig.arm)
    copy = Recorder(tmp_path / "copy.mcap", info, devices).run(60.0)  # ends when the replay does
    assert sum(device.dropped for device in rig.devices()) == 0
    rig.close()
    with Episode(copy) as a, Episode(source) as b:
        shifts = set()
        for topic in ("/tactile", "/camera/main/color", "/camera/main/depth", "/hand/state", "/arm/state"):
            copied = [(s.log_time_ns, s.publish_time_ns) for s in a.messages(topic, decode=False)]
            original = [(s.log_time_ns, s.publish_time_ns) for s in b.messages(topic, decode=False)]
            assert len(copied) == len(original) > 0, topic
            shifts |= {c[0] - o[0] for c, o in zip(copied, original)}
            shifts |= {c[1] - o[1] for c, o in zip(copied, original)}
        assert len(shifts) == 1 and shifts.pop() > 0
        streams = {s.topic: s for s in list(a.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams}
        for topic in ("/tactile", "/camera/main/color", "/hand/state", "/arm/state"):
            assert streams[topic].received == streams[topic].written == b.topics()[topic].count, topic


def test_replay_timeout_then_end(tmp_path):
    source = record_synthetic(tmp_path / "s.mcap", 0.3)
    rig = ReplayRig(source, ReplayConfig(realtime=True, speed=0.01))  # 100x slower: reads time out
    with pytest.raises(DeviceTimeout):
        rig.hand.read_state(0.05)
    rig.close()


@pytest.mark.slow
def test_sigkill_then_repair_recovers_every_complete_chunk(tmp_path):
    out = tmp_path / "killed.mcap"
    command = [sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic", "--duration", "60",
               "--output", str(out), "--quiet", "--set", "synthetic.width=320", "--set", "synthetic.height=240"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    recording = out.with_name(out.name + ".recording")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (recording.exists() and recording.stat().st_size > 2_000_000):
        assert process.poll() is None, process.communicate()[1].decode()
        time.sleep(0.1)
    # Wait until two /recorder/stats (one per second of recording) are in complete chunks on disk.
    while time.monotonic() < deadline and complete_chunk_messages(recording).get(schema.TOPIC_RECORDER_STATS, 0) < 2:
        assert process.poll() is None, process.communicate()[1].decode()
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not out.exists() and recording.exists()
    with pytest.raises(TruncatedEpisodeError):
        Episode(recording)
    on_disk = complete_chunk_messages(recording)
    report = repair(recording)
    assert report.output == out
    with Episode(out) as episode:
        assert episode.verify() == report.messages == sum(on_disk.values())
        topics = episode.topics()
        # Every message of every complete chunk on disk is recovered, exactly.
        assert {t: info.count for t, info in topics.items() if info.count} == on_disk
        # ... and the loss is bounded by what the recorder had not yet flushed: every message it had written
        # before its last /recorder/stats on disk is in the repaired episode.
        stats = list(episode.messages(schema.TOPIC_RECORDER_STATS))
        assert stats, "no /recorder/stats survived: the writer never flushed a chunk"
        for stream in stats[-1].message.streams:
            if stream.written:
                assert topics[stream.topic].count >= stream.written, stream.topic
        for topic in ("/camera/main/color", "/tactile", "/hand/state", "/arm/state"):
            assert topics[topic].count > 0, topic
        assert episode.info.rig == "synthetic"
        assert episode.end_record is None  # killed: no clean end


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
    assert_clean_stop(out, stdout)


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
        steps = 0

        def step(self, now_ns):
            Wave.steps += 1
            return Command(np.array([0.5, 0, 0.3, 1, 0, 0, 0.0]), np.full(16, 0.1), "test")

    rig = build_synthetic_rig(SMALL)
    devices = RigDevices(hand=rig.devices.hand, arm=_FaultyArm(SMALL))
    path = Recorder(tmp_path / "faulty.mcap", new_episode_info("unit", "t", rig), devices, Wave()).run(0.5)
    steps = Wave.steps
    assert steps >= 2  # the control loop went on after the first failed arm command
    with Episode(path) as episode:
        topics = episode.topics()
        streams = {s.topic: s for s in list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams}
        # Every step: the hand command applied and recorded, the arm command failed and counted, nothing lost.
        assert topics["/hand/command"].count == streams["/hand/command"].written == steps
        assert "/arm/command" not in topics and "/action" not in topics  # nothing was applied to the arm
        assert streams["/arm/command"].errors == steps and "E-stop" in streams["/arm/command"].last_error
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


def test_the_collector_leaves_the_session_objects_alone_while_recording(tmp_path):
    """A full collection walks every tracked object with the GIL held (tens of ms with a live view in the process):
    while recording, what existed at the start is frozen out of the collector's reach, and given back at stop."""
    import gc

    from adaptac_collect.session.controllers import Command, Controller

    session_objects = [{"k": i} for i in range(20_000)]  # what a session holds (Rerun, torch, ...)
    frozen_while_recording = []

    class Probe(Controller):
        def step(self, now_ns):
            frozen_while_recording.append(gc.get_freeze_count())
            return Command(np.array([0.5, 0, 0.3, 1, 0, 0, 0.0]), np.full(16, 0.1), "test")

    rig = build_synthetic_rig(SMALL)
    before = gc.get_freeze_count()
    devices = RigDevices(hand=rig.devices.hand, arm=rig.devices.arm)
    Recorder(tmp_path / "gc.mcap", new_episode_info("unit", "t", rig), devices, Probe()).run(0.3)
    assert frozen_while_recording and min(frozen_while_recording) >= before + len(session_objects)
    assert gc.get_freeze_count() == 0  # given back (the recorder unfreezes at stop)
    off = RecorderConfig(freeze_gc_while_recording=False)
    frozen_while_recording.clear()
    Recorder(tmp_path / "gc_off.mcap", new_episode_info("unit", "t", rig), devices, Probe(), off).run(0.3)
    assert frozen_while_recording and max(frozen_while_recording) == 0
    del session_objects


def test_freed_heap_is_trimmed_off_the_gil_while_recording_and_the_trimmer_ends_with_it(tmp_path):
    """protobuf trims the heap itself with the GIL held every 10,000 freed arena blocks; the recorder's own trimmer
    (session/malloc_trim.py) runs beside every recording so that that trim finds nothing to do, and stops with it."""
    import threading

    from adaptac_collect.session.controllers import Command, Controller
    from adaptac_collect.session.malloc_trim import MallocTrimmer

    if not MallocTrimmer(1.0).available:
        pytest.skip("no glibc malloc_trim here: the recorder trims nothing, by design")
    seen = []

    class Probe(Controller):
        def step(self, now_ns):
            seen.append(any(t.name == "malloc-trim" for t in threading.enumerate()))
            return Command(np.array([0.5, 0, 0.3, 1, 0, 0, 0.0]), np.full(16, 0.1), "test")

    rig = build_synthetic_rig(SMALL)
    devices = RigDevices(hand=rig.devices.hand, arm=rig.devices.arm)
    Recorder(tmp_path / "trim.mcap", new_episode_info("unit", "t", rig), devices, Probe()).run(0.3)
    assert seen and all(seen)
    assert not any(t.name == "malloc-trim" for t in threading.enumerate())
    seen.clear()
    off = RecorderConfig(malloc_trim_interval_s=0.0)
    Recorder(tmp_path / "trim_off.mcap", new_episode_info("unit", "t", rig), devices, Probe(), off).run(0.3)
    assert seen and not any(seen)
