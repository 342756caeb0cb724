"""What README.md promises, through the CLI as a user runs it (a real `python -m adaptac_collect.cli` subprocess, or
`adaptac_collect.cli.main([...])` where a fake must live in this process): real files, real signals, real pty fakes."""

from __future__ import annotations

import collections
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from episode_checks import assert_clean_stop
from mcap_chunks import complete_chunk_messages

SMALL = ["--set", "synthetic.width=160", "--set", "synthetic.height=120"]


def cli(*args, check=True, timeout=180) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *map(str, args)], capture_output=True,
                            text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"adaptac-collect {' '.join(map(str, args))} failed ({result.returncode}):\n"
                             f"{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="module")
def synthetic_episode(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic") / "syn.mcap"
    cli("record", "--rig", "synthetic", "--duration", "1.5", "--output", out, "--quiet", *SMALL)
    return out


# ---- repair --delete-original ---------------------------------------------------------------------------------------
def test_repair_delete_original_removes_the_damaged_file_after_a_verified_repair(synthetic_episode, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = synthetic_episode.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    expected = complete_chunk_messages(cut)
    stdout = cli("repair", cut, "--delete-original").stdout
    assert not cut.exists()
    assert "the original is kept" not in stdout
    with Episode(tmp_path / "cut.repaired.mcap") as episode:
        assert {t: i.count for t, i in episode.topics().items() if i.count} == expected

    bogus = tmp_path / "bogus.mcap"  # nothing recoverable: the original stays
    bogus.write_text("not mcap")
    result = cli("repair", bogus, "--delete-original", check=False)
    assert result.returncode != 0 and str(bogus) in result.stderr
    assert bogus.read_text() == "not mcap"


# ---- record --duration 0, stopped by Ctrl-C ------------------------------------------------------------------------
def test_record_duration_0_runs_until_sigint_and_leaves_a_complete_episode(tmp_path):
    out = tmp_path / "ctrl_c.mcap"
    process = subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic",
                                "--duration", "0", "--output", str(out), *SMALL],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recording = out.with_name(out.name + ".recording")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (
            recording.exists() and complete_chunk_messages(recording).get(schema.TOPIC_RECORDER_STATS, 0) >= 2):
        assert process.poll() is None, process.communicate()[1]
        time.sleep(0.2)
    assert process.poll() is None  # --duration 0 has not ended by itself
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stderr
    assert "until Ctrl-C" in stdout
    assert out.exists() and not recording.exists()
    assert_clean_stop(out, stdout)
    with Episode(out) as episode:
        assert len(list(episode.messages(schema.TOPIC_RECORDER_STATS))) >= 3  # 2 seen before the signal + the final


# ---- --config YAML / TOML, unknown keys -----------------------------------------------------------------------------
@pytest.mark.parametrize("suffix, text", [
    (".yaml", "synthetic:\n  width: 96\n  height: 64\n  tactile_hz: 50\nrecorder:\n  stats_interval_s: 0.25\n"),
    (".toml", "[synthetic]\nwidth = 96\nheight = 64\ntactile_hz = 50\n[recorder]\nstats_interval_s = 0.25\n"),
])
def test_config_file_in_yaml_and_toml(tmp_path, suffix, text):
    config = tmp_path / f"rig{suffix}"
    config.write_text(text)
    out = tmp_path / "configured.mcap"
    cli("record", "--rig", "synthetic", "--duration", "0.6", "--output", out, "--quiet", "--config", config,
        "--set", "synthetic.height=48")  # --set wins over the file
    with Episode(out) as episode:
        calibration = episode.calibration["camera/main"]
        assert (calibration["width"], calibration["height"]) == (96, 48)
        stamps = [s.publish_time_ns for s in episode.messages("/tactile", decode=False)]
        assert len(stamps) >= 2 and set(np.diff(stamps).tolist()) == {20_000_000}  # 50 Hz device ticks
        image = next(episode.messages("/camera/main/depth")).message
        assert (image.width, image.height) == (96, 48)


@pytest.mark.parametrize("text, bad, valid", [
    ("synthetic:\n  widht: 96\n", "widht", ["width", "height", "camera_hz", "tactile_hz"]),
    ("synthetc:\n  width: 96\n", "synthetc", ["sim", "synthetic", "replay", "recorder"]),
])
def test_config_with_unknown_keys_is_an_error_listing_the_valid_ones(tmp_path, text, bad, valid):
    config = tmp_path / "bad.yaml"
    config.write_text(text)
    result = cli("record", "--rig", "synthetic", "--duration", "0.5", "--output", tmp_path / "x.mcap", "--quiet",
                 "--config", config, check=False)
    assert result.returncode != 0
    assert bad in result.stderr, result.stderr
    for key in valid:
        assert key in result.stderr, (key, result.stderr)
    assert list(tmp_path.iterdir()) == [config]  # nothing recorded


# ---- the end record says whether real-time priority was granted -----------------------------------------------------
def _this_process_may_use_sched_fifo() -> bool:
    outcome = []

    def attempt():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            outcome.append(True)
        except (OSError, AttributeError):
            outcome.append(False)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return outcome[0]


def test_end_record_says_whether_realtime_priority_was_granted(synthetic_episode):
    with Episode(synthetic_episode) as episode:
        text = episode.end_record["realtime_device_loops"]
    granted, denied = map(int, re.fullmatch(r"(\d+) granted, (\d+) denied", text).groups())
    assert granted + denied == 4  # camera, tactile, hand, arm: one loop each
    # the subprocess ran as this user: it got SCHED_FIFO exactly when this process may
    assert (granted, denied) == ((4, 0) if _this_process_may_use_sched_fifo() else (0, 4))


# ---- /tf: the camera pose in base, repeated each second --------------------------------------------------------------
def test_tf_repeats_the_camera_pose_with_every_stats_tick(synthetic_episode):
    with Episode(synthetic_episode) as episode:
        stats_times = [s.log_time_ns for s in episode.messages(schema.TOPIC_RECORDER_STATS, decode=False)]
        camera = [s for s in episode.messages(schema.TOPIC_TF)
                  if any(t.child_frame_id == schema.camera_frame("main") for t in s.message.transforms)]
        calibration = episode.calibration["camera/main"]
    # Written once at the start, then with each once-a-second /recorder/stats; the final stats of the clean stop
    # comes alone. So: as many camera poses as stats messages, the repeats at the stats' own log times.
    assert len(stats_times) >= 2
    assert len(camera) == len(stats_times)
    assert [s.log_time_ns for s in camera[1:]] == stats_times[:-1]
    poses = set()
    for sample in camera:
        (transform,) = [t for t in sample.message.transforms if t.child_frame_id == schema.camera_frame("main")]
        assert transform.parent_frame_id == schema.FRAME_BASE
        poses.add((transform.translation.x, transform.translation.y, transform.translation.z,
                   transform.rotation.w, transform.rotation.x, transform.rotation.y, transform.rotation.z))
    assert len(poses) == 1  # the same static pose every time ...
    x, y, z = poses.pop()[:3]
    np.testing.assert_allclose([x, y, z], np.asarray(calibration["base_from_camera"])[:3, 3])  # ... the calibrated one


# ---- --rig replay ---------------------------------------------------------------------------------------------------
def test_record_rig_replay_re_records_every_sample(synthetic_episode, tmp_path):
    out = tmp_path / "replayed.mcap"
    result = cli("record", "--rig", "replay", "--source", synthetic_episode, "--duration", "60", "--output", out)
    with Episode(out) as copy, Episode(synthetic_episode) as source:
        assert copy.info.rig == "replay"
        for topic in ("/camera/main/color", "/camera/main/depth", "/tactile", "/hand/state", "/arm/state"):
            assert copy.topics()[topic].count == source.topics()[topic].count, topic
        assert copy.metadata[schema.METADATA_ROBOT]["replayed_from"] == str(synthetic_episode)
    assert_clean_stop(out, result.stdout)


# ---- view --save DIR and --full-depth -------------------------------------------------------------------------------
def _depth_rows(rrd: Path) -> int:
    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for chunk in RrdReader(rrd).stream():
        if "DepthImage:buffer" in {field.name for field in chunk.to_record_batch().schema}:
            rows[chunk.entity_path] += chunk.num_rows
    return rows["/cameras/main/depth"]


def test_view_save_folder_and_full_depth(synthetic_episode, tmp_path):
    from viewer.config import ViewConfig

    second = tmp_path / "second.mcap"
    second.write_bytes(synthetic_episode.read_bytes())
    folder = tmp_path / "rrd"
    cli("view", synthetic_episode, second, "--save", folder)
    saved = sorted(p.name for p in folder.iterdir())
    assert len(saved) == 2 and all(name.endswith(".rrd") for name in saved), saved

    with Episode(synthetic_episode) as episode:
        depth_count = episode.topics()["/camera/main/depth"].count
    cli("view", synthetic_episode, "--save", tmp_path / "full.rrd", "--full-depth")
    cli("view", synthetic_episode, "--save", tmp_path / "default.rrd")
    every = ViewConfig().depth_image_every
    assert every > 1
    assert _depth_rows(tmp_path / "full.rrd") == depth_count  # every depth frame
    assert _depth_rows(tmp_path / "default.rrd") == -(-depth_count // every)  # every `every`-th one


# ---- the hand-model hash in the metadata is the hash of the attached model ------------------------------------------
@pytest.mark.slow
def test_hand_model_hash_is_the_hash_of_the_attached_model(tmp_path):
    import hashlib

    from retarget.hand_model import LeapHandModel

    out = tmp_path / "sim.mcap"
    cli("record", "--rig", "sim", "--duration", "0.3", "--output", out, "--quiet", "--set", "sim.image_width=64",
        "--set", "sim.image_height=48", timeout=600)
    with Episode(out) as episode:
        urdf = episode.hand_model_urdf
        robot = episode.metadata[schema.METADATA_ROBOT]
    assert urdf and "<robot" in urdf
    assert robot["hand_model_sha256"] == hashlib.sha256(urdf.encode("utf-8")).hexdigest()
    assert robot["hand_model_sha256"] == LeapHandModel("right").model_hash()


# ---- devices and tactile-zero, against the protocol fakes on pseudo-terminals ---------------------------------------
def test_devices_lists_the_serial_devices_that_answer(tmp_path):
    pytest.importorskip("serial", reason="pyserial is needed for the serial probes (pip install 'adaptac[paxini]')")
    pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk is needed for the Dynamixel probe (adaptac[leap])")
    from fakes.dynamixel_bus import FakeDynamixelBus
    from fakes.paxini_board import FakePaxiniGen1Board, Gen1StreamPlan

    paxini = FakePaxiniGen1Board()
    paxini.start(Gen1StreamPlan(cycles=300, rate_hz=100.0, truncate_probability=0.0, unplug_after=False,
                                truncate_final_frame=False))
    bus = FakeDynamixelBus(motor_ids=range(4))
    missing = "/dev/does-not-exist-adaptac"
    try:
        result = cli("devices", "--port", paxini.path, "--port", bus.path, "--port", missing, timeout=120)
    finally:
        paxini.close()
        bus.close()
    lines = result.stdout.splitlines()
    assert any("paxini_gen1" in line and paxini.path in line for line in lines), result.stdout
    assert any("dynamixel" in line and bus.path in line for line in lines), result.stdout
    assert missing in result.stdout  # the broken port is reported, not a crash


def test_tactile_zero_writes_the_rest_offsets(tmp_path):
    pytest.importorskip("serial", reason="pyserial is needed for the PaXini drivers (pip install 'adaptac[paxini]')")
    from fakes.paxini_board import FakePaxiniGen1Board, Gen1StreamPlan

    board = FakePaxiniGen1Board()
    rig = tmp_path / "rig.yaml"
    out = tmp_path / "zero.npz"
    rig.write_text(
        "tactile:\n  backend: paxini_gen1\n  gen1:\n    idle_gap_s: 0.004\n    ports:\n"
        f"      - {{path: {board.path}, finger_group_ee: middle, finger_group_ff: ring}}\n"
    )
    board.start(Gen1StreamPlan(cycles=400, truncate_probability=0.0, unplug_after=False, truncate_final_frame=False,
                               constant_readings=True))
    try:
        result = cli("tactile-zero", "--config", rig, "--frames", "10", "--output", out, timeout=120)
    finally:
        board.close()
    assert str(out) in result.stdout and out.exists()
    with np.load(out) as data:
        arrays = {k: data[k] for k in data.files}
    offsets = [a for a in arrays.values() if a.shape == (8, 15, 3)]
    assert len(offsets) == 1, {k: a.shape for k, a in arrays.items()}
    offset = offsets[0]
    assert not offset[:4].any()  # thumb and index pads: not on this board, untouched
    assert offset[4:].any()  # middle and ring: measured from the board's constant rest readings

    result = cli("tactile-zero", "--config", tmp_path / "missing.yaml", "--output", tmp_path / "z.npz", check=False)
    assert result.returncode != 0 and "missing.yaml" in result.stderr


# ---- record --rig real --config RIG.yaml (the fakes: RealSense playback, PaXini and Dynamixel ptys, flexivrdk) ------
def test_record_rig_real_with_a_rig_yaml_of_fakes(tmp_path, monkeypatch, capsys):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 cannot be imported (pip install 'adaptac[realsense]')")
    pytest.importorskip("serial", reason="pyserial is needed for the PaXini drivers (pip install 'adaptac[paxini]')")
    pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk is needed for the LEAP driver (adaptac[leap])")
    from fakes import flexivrdk_fake
    from fakes.dynamixel_bus import FakeDynamixelBus
    from fakes.paxini_board import FakePaxiniGen1Board
    from fakes.realsense_recording import record_synthetic_rgbd

    from adaptac_collect.cli import main

    recording = tmp_path / "cam.db3"
    record_synthetic_rgbd(recording, range(20))
    board, bus = FakePaxiniGen1Board(), FakeDynamixelBus()
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)  # flexivrdk is closed: its fake lives in this process, so main() runs here
    flexivrdk_fake.FakeRobotWorld.create("Rizon4-424242")
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text(
        "name: bench\n"
        f"cameras:\n  - {{name: front, width: 64, height: 48, playback_file: {recording}}}\n"
        f"tactile:\n  gen1:\n    ports:\n      - {{path: {board.path}}}\n"
        f"hand:\n  port: {bus.path}\n"
        "arm:\n  robot_sn: Rizon4-424242\n"
    )
    out = tmp_path / "real.mcap"
    try:
        code = main(["record", "--rig", "real", "--config", str(rig_yaml), "--duration", "1", "--output", str(out),
                     "--quiet", "--set", "name=bench_set"])  # --set overrides the RIG.yaml's keys
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        board.close()
        bus.close()
    captured = capsys.readouterr()
    assert code == 0, captured.err
    with Episode(out) as episode:
        assert episode.info.rig == "bench_set"  # the RIG.yaml's name, overridden by --set
        assert episode.end_record["pacing"] == "realtime"  # the real rig is never lockstep
        topics = episode.topics()
        for topic in ("/camera/front/color", "/camera/front/depth", "/hand/state", "/arm/state"):
            assert topics[topic].count > 0, topic
        assert "<robot" in episode.hand_model_urdf
        assert "camera/front" in episode.calibration
    assert_clean_stop_real(out, captured.out)


def assert_clean_stop_real(out: Path, stdout: str) -> None:
    with Episode(out) as episode:
        assert episode.end_record is not None
        streams = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams
        for stream in streams:
            assert stream.written == stream.received - stream.dropped, stream.topic
    assert "drops total" in stdout


def test_set_and_config_in_the_viewer_commands_name_bad_keys(tmp_path):
    """--set is honoured everywhere a command has a config: a bad key in `index` and `view` is an error listing the
    valid ones (and no traceback)."""
    for command in (["index", str(tmp_path)], ["view", str(tmp_path / "x.mcap"), "--save", str(tmp_path / "x.rrd")]):
        result = cli(*command, "--set", "no_such_key=1", check=False)
        assert result.returncode == 1 and "unknown key(s) ['no_such_key']" in result.stderr, result.stderr
        assert "valid keys are" in result.stderr and "Traceback" not in result.stderr
