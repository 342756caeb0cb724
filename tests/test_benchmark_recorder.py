"""The recorder benchmark runs, reports its figures, and its replayed sources deliver exactly what they promise.

No wall-clock rate, core count or skew bound is asserted here: those are benchmark figures, and a loaded machine
must pass these tests.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.contract import schema
from adaptac_collect.devices.base import DeviceDisconnected

SENSOR_TOPICS = ("/camera/main/color", "/camera/main/depth", schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE,
                 schema.TOPIC_ARM_STATE)


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "recorder.py"
    spec = importlib.util.spec_from_file_location("recorder_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["recorder_benchmark"] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("recorder_benchmark", None)


def test_smoke_run_reports_every_figure_and_exact_sample_counts(bench, tmp_path, capsys):
    out = tmp_path / "recorder.json"
    result = bench.main(["--duration", "0.5", "--no-sim", "--width", "160", "--height", "120", "--ring", "3",
                         "--json", str(out)])
    table = capsys.readouterr().out
    report = json.loads(out.read_text())
    for key in ("drops", "cpu_cores", "source_cores", "worst_skew_ms", "worst_p99_skew_ms", "mb_per_min",
                "bytes_per_min", "wall_s", "streams", "goals", "machine", "realtime"):
        assert key in report and key in result, key
    assert set(report["goals"]) == {"drops", "cpu_cores", "worst_skew_ms"}
    assert all(isinstance(g["pass"], bool) for g in report["goals"].values())
    for label in ("drops", "recorder process CPU (cores)", "worst stamp skew (ms)", "MB per minute"):
        line = next(line for line in table.splitlines() if line.startswith(label))
        if label != "MB per minute":
            assert line.split()[-1] in ("PASS", "FAIL"), line
    expected = {"/camera/main/color": 15, "/camera/main/depth": 15, schema.TOPIC_TACTILE: 50,
                schema.TOPIC_HAND_STATE: 50, schema.TOPIC_ARM_STATE: 50}  # 0.5 s at 30 Hz and 100 Hz
    assert set(report["streams"]) == set(SENSOR_TOPICS)
    for topic, n in expected.items():
        stream = report["streams"][topic]
        assert stream["expected"] == n, topic
        assert topic in table
        if topic != "/camera/main/depth":  # a depth image is counted once its colour frame reached the encoder
            assert stream["received"] == n, (topic, stream)
        # Every delivered sample is written or counted as dropped by the recorder (a depth image whose colour frame
        # was dropped before the encoder is counted on the colour stream).
        if topic == "/camera/main/depth":
            assert stream["written"] + stream["dropped"] <= n, stream
        else:
            assert stream["written"] + stream["dropped"] == n, (topic, stream)
        if report["drops"] == 0:
            assert stream["written"] == n, (topic, stream)
    assert report["bytes_per_min"] > 0 and report["size_bytes"] > 0
    floor = report["wakeup_floor"]  # the anchor probe ran for the duration before the run
    assert floor["seconds"] == 0.5 and floor["wakeups"] > 0 and floor["max_ms"] >= floor["p99_ms"] >= 0
    assert "this machine's own wake-up lateness" in table
    # The stall monitor ran beside the recording: what of each sample's skew fell outside the machine's stalls can
    # only be less than the skew itself, and the samples over the goal outside stalls are among those over it at all.
    stalls = report["machine_stalls"]
    assert 0 <= stalls["worst_skew_outside_stalls_ms"] <= report["worst_skew_ms"] + 1e-6
    assert 0 <= stalls["samples_over_goal_outside_stalls"] <= stalls["samples_over_goal"]
    assert stalls["stalled_ms"] >= 0 and 0 <= stalls["stalled_fraction"] <= 1
    assert "worst skew outside machine stalls (ms)" in table
    for listed in stalls["worst_outside_stalls"]:
        assert listed["topic"] in SENSOR_TOPICS and listed["outside_stalls_ms"] > bench.GOAL_SKEW_MS


def test_the_stall_monitor_can_be_left_out(bench, tmp_path, capsys):
    result = bench.main(["--duration", "0.2", "--no-sim", "--width", "64", "--height", "48", "--ring", "2",
                         "--floor-seconds", "0", "--no-stall-monitor"])
    assert "machine_stalls" not in result and "wakeup_floor" not in result
    assert "machine stalls" not in capsys.readouterr().out


def test_the_wakeup_probe_sees_a_thread_that_holds_the_interpreter(bench):
    """The probe's figure is lateness as a sleeping thread meets it: with another thread hogging the GIL and a 30 ms
    switch interval, a wake-up waits for the interval, so the probe must report a stall far beyond the 5 ms goal."""
    stop = threading.Event()

    def hog():
        while not stop.is_set():
            pass

    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.03)
    thread = threading.Thread(target=hog)
    thread.start()
    try:
        floor = bench.machine_wakeup_floor(0.3, realtime_priority=0)
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    assert floor["wakeups"] >= 1 and floor["max_ms"] > 2 * bench.GOAL_SKEW_MS, floor


def test_seconds_is_still_accepted(bench, tmp_path, capsys):
    result = bench.main(["--seconds", "0.2", "--no-sim", "--width", "64", "--height", "48", "--ring", "2"])
    assert result["duration_s"] == 0.2
    assert result["streams"][schema.TOPIC_TACTILE]["received"] == 20
    assert result["streams"]["/camera/main/color"]["received"] == 6


def test_replay_sources_hand_over_the_ring_with_scheduled_device_stamps_and_then_end(bench):
    config = bench.ReplayConfig(duration_s=0.1, width=64, height=48, ring_frames=2, ring_samples=4)
    rig, expected, rates = bench.build_replay_rig(config)
    camera = rig.devices.cameras["main"]
    assert expected["/camera/main/color"] == 3 and expected[schema.TOPIC_TACTILE] == 10
    for device in rig.devices.all():
        device.start()
    start = camera._clock.start_ns
    frames = [camera.read(2.0) for _ in range(3)]
    for i, frame in enumerate(frames):
        assert frame.color is camera._colors[i % 2] and frame.depth is camera._depths[i % 2]  # no per-frame copy
        assert frame.frame_index == i
        assert frame.device_time_ns == start + round(i * 1e9 / 30.0)
        assert frame.host_time_ns >= frame.device_time_ns
    with pytest.raises(DeviceDisconnected):
        camera.read(2.0)
    states = [rig.devices.arm.read_state(2.0) for _ in range(10)]
    assert [s.device_time_ns - start for s in states] == [round(i * 1e7) for i in range(10)]
    with pytest.raises(DeviceDisconnected):
        rig.devices.arm.read_state(2.0)
    tactile = [rig.devices.tactile.read(2.0) for _ in range(10)]
    assert tactile[0].forces is tactile[4].forces  # the ring, replayed
    rig.close()
    with pytest.raises(DeviceDisconnected):
        rig.devices.hand.read_state(2.0)


def test_rendered_frames_have_depth_structure_not_noise(bench):
    colors, depths, intrinsics = bench.render_frames(bench.ReplayConfig(ring_frames=2))
    assert colors[0].shape == (720, 1280, 3) and colors[0].dtype == np.uint8
    assert depths[0].shape == (720, 1280) and depths[0].dtype == np.uint16
    assert (intrinsics.width, intrinsics.height) == (1280, 720)
    depth = depths[0].astype(float)
    valid = depth > 0
    assert 0.01 < 1 - valid.mean() < 0.2  # an invalid band and shadows, as a stereo camera has
    assert 300 < depth[valid].min() and depth[valid].max() < 3000
    # Neighbouring pixels differ by a few millimetres (range noise), not by the scene's whole range.
    step = np.abs(np.diff(depth, axis=1))[valid[:, 1:] & valid[:, :-1]]
    assert np.median(step) <= 3
    assert not np.array_equal(depths[0], depths[1]) and not np.array_equal(colors[0], colors[1])
