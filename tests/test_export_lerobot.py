"""`adaptac-collect export-lerobot`: curated sim episodes (recorded in lockstep by the real CLI) -> a LeRobot v3.0
dataset, read back with pyarrow and PyAV here, and with LeRobot's own `LeRobotDataset` in its separate venv.

Every value is checked against the episode reader: state, action and tactile to float32 rounding, depth bit-exact,
colour within the video codec's loss, frame counts and timestamps per episode, tasks, statistics.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")
pd = pytest.importorskip("pandas")

from adaptac_collect.cli.main import main  # noqa: E402
from adaptac_collect.contract import codec, schema  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402
from policy.lerobot_export import (ExportConfig, ExportError, aligned_in_blocks, export_lerobot,  # noqa: E402
                                   write_dataset_card)
from policy.lerobot_format import LeRobotWriter, LeRobotWriterConfig, aggregate_stats, feature_stats  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SECONDS = 2.0
FPS = 15  # the recording's camera rate: the export's default fps
SIM_SETTINGS = ["sim.image_width=96", "sim.image_height=64", f"sim.camera_hz={FPS}"]
# (relative path, task) recorded; labels and trims below. ep1 records depth as PNG (the contract's v1.1 encoding)
EPISODES = (("pick/ep0.mcap", "pick_cube"), ("pick/ep1.mcap", "pick_cube"),
            ("box/ep2.mcap", "open_box"))
PNG_DEPTH = {"pick/ep1.mcap"}
TRIM = (0.5, 1.5)  # on ep1
TASK_TEXT = "pick up the cube"  # the dataset's task string for pick_cube
FLOAT32_RTOL = 1e-6
VIDEO_MEAN_ABS_MAX = 8.0  # AV1 at LeRobot's CRF 30 on a 96x64 sim frame, 0-255 levels
LEROBOT_VENVS = (REPO / ".venv-lerobot", Path("/tmp/lerobot-venv"))
LEROBOT_SETUP = ("python3.11 -m venv .venv-lerobot && .venv-lerobot/bin/pip install -r "
                 "examples/requirements-lerobot.txt (or set ADAPTAC_LEROBOT_PYTHON to a python that has lerobot)")


def _record(path: Path, task: str, png_depth: bool) -> subprocess.Popen:
    path.parent.mkdir(parents=True, exist_ok=True)
    settings = SIM_SETTINGS + (["recorder.depth_encoding=png"] if png_depth else [])
    sets = [arg for s in settings for arg in ("--set", s)]
    return subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                             str(SECONDS), "--task", task, "--output", str(path), "--quiet", *sets], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """ep0 success, ep1 success trimmed to TRIM, ep2 failure (a different task)."""
    root = tmp_path_factory.mktemp("lerobot_source")
    procs = [_record(root / rel, task, rel in PNG_DEPTH) for rel, task in EPISODES]
    for proc in procs:
        output, _ = proc.communicate(timeout=180)
        assert proc.returncode == 0, output.decode()
    assert main(["index", str(root)]) == 0
    assert main(["label", "--success", str(root / EPISODES[0][0]), str(root / EPISODES[1][0])]) == 0
    assert main(["label", "--failure", str(root / EPISODES[2][0])]) == 0
    assert main(["trim", str(root / EPISODES[1][0]), "--start", str(TRIM[0]), "--end", str(TRIM[1])]) == 0
    return root


@pytest.fixture(scope="module")
def exported(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot_out") / "cube"
    assert main(["export-lerobot", str(dataset), "--out", str(out), "--quiet", "--task-text",
                 f"pick_cube={TASK_TEXT}"]) == 0  # 2 s episodes: 1 block of the default 10 s
    return out


def _reference(path: Path, trim, fps: int, start_offset_s: float, frames: int) -> dict[str, np.ndarray]:
    """What each exported frame must hold, rebuilt from the reader's raw messages (not through the exporter's code):
    at each frame time the newest message of every topic at or before it."""
    with Episode(path, trim_s=trim) as episode:
        record = episode.calibration["camera/main"]
        camera_from_base = np.linalg.inv(np.asarray(record["base_from_camera"]))
        times = episode.start_ns + round(start_offset_s * 1e9) + np.round(np.arange(frames) * 1e9 / fps).astype(
            np.int64)
        topics = ["/camera/main/color", "/camera/main/depth", schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE,
                  schema.TOPIC_ARM_STATE, schema.TOPIC_ACTION]
        latest: dict[str, object] = {}
        rows: dict[str, list] = {k: [] for k in ("color", "depth", "tactile", "joints", "tcp", "action")}
        messages = episode.messages(topics, start_ns=episode.start_ns)
        pending = next(messages, None)
        for t in times:
            while pending is not None and pending.log_time_ns <= t + 1:  # +1 ns: the grid's rounding
                latest[pending.topic] = pending.message
                pending = next(messages, None)
            forces, valid = codec.tactile_from_message(latest[schema.TOPIC_TACTILE])
            rows["tactile"].append(np.where(valid[:, None, None], forces, 0))
            rows["joints"].append(np.asarray(latest[schema.TOPIC_HAND_STATE].position))
            tcp = camera_from_base @ codec.pose7_to_matrix(np.asarray(latest[schema.TOPIC_ARM_STATE].tcp_pose))
            rows["tcp"].append(tcp)
            action = np.asarray(latest[schema.TOPIC_ACTION].values)
            commanded = np.eye(4)
            commanded[:3, 3] = action[:3]
            a, b = action[3:6], action[6:9]  # 6-D rotation: the first two columns of R
            commanded[:3, 0], commanded[:3, 1], commanded[:3, 2] = a, b, np.cross(a, b)
            rows["action"].append((camera_from_base @ commanded, action[9:]))
            rows["color"].append(codec.decode_color(latest["/camera/main/color"]))
            rows["depth"].append(codec.decode_depth(latest["/camera/main/depth"]))
        return rows


def _episodes_table(root: Path) -> list[dict]:
    return pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()


def _frames(root: Path) -> dict[str, np.ndarray]:
    table = pa.concat_tables([pq.read_table(path) for path in sorted((root / "data").glob("chunk-*/file-*.parquet"))])
    out = {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if pa.types.is_struct(column.type):  # an image: PNG bytes
            out[name] = [r["bytes"] for r in column.to_pylist()]
            continue
        shape = [len(column)]
        while pa.types.is_fixed_size_list(column.type):  # nested fixed-size lists: the feature's shape
            shape.append(column.type.list_size)
            column = column.flatten()
        out[name] = column.to_numpy(zero_copy_only=False).reshape(shape)
    return out


def _video_frames(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames, pts = [], []
        for frame in container.decode(stream):
            frames.append(frame.to_ndarray(format="rgb24"))
            pts.append(float(frame.pts * stream.time_base))
    return np.stack(frames), np.array(pts)


def test_export_holds_the_curated_episodes_with_their_trims_tasks_and_frame_counts(dataset, exported):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    episodes = _episodes_table(exported)
    assert [e["adaptac/source"] for e in episodes] == [EPISODES[0][0], EPISODES[1][0]]  # success only, ep2 is failure
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(e["length"] for e in episodes)
    assert info["splits"] == {"train": "0:2"}
    # frame counts: the reader's fps grid over the (trimmed) window, from the first time every topic has spoken
    for e, trim in zip(episodes, (None, TRIM)):
        with Episode(dataset / e["adaptac/source"], trim_s=trim) as episode:
            start, end = episode.window_ns
        first = episode.start_ns + round(e["adaptac/start_offset_s"] * 1e9)
        period = 1e9 / FPS
        skipped = round((first - start) / period)
        assert 0 <= skipped <= 2 and skipped == e["adaptac/frames_before_all_topics"]
        assert e["length"] == int((end - start) // period) + 1 - skipped  # the reader's grid over the window
    assert episodes[1]["adaptac/start_offset_s"] >= TRIM[0]
    assert episodes[1]["length"] <= (TRIM[1] - TRIM[0]) * FPS + 1  # the trim is honoured
    assert episodes[0]["length"] > episodes[1]["length"]
    assert [e["dataset_from_index"] for e in episodes] == [0, episodes[0]["length"]]
    tasks = pd.read_parquet(exported / "meta/tasks.parquet")
    assert list(tasks.index) == [TASK_TEXT] and list(tasks["task_index"]) == [0]
    assert [e["tasks"] for e in episodes] == [[TASK_TEXT]] * 2


def test_state_action_tactile_and_depth_round_trip_against_the_reader(dataset, exported):
    frames = _frames(exported)
    episodes = _episodes_table(exported)
    for k, (e, trim) in enumerate(zip(episodes, (None, TRIM))):
        rows = slice(e["dataset_from_index"], e["dataset_to_index"])
        n = e["length"]
        np.testing.assert_array_equal(frames["episode_index"][rows], k)
        np.testing.assert_array_equal(frames["frame_index"][rows], np.arange(n))
        np.testing.assert_allclose(frames["timestamp"][rows], np.arange(n) / FPS, rtol=0, atol=1e-6)
        ref = _reference(dataset / e["adaptac/source"], trim, FPS, e["adaptac/start_offset_s"], n)
        state, action, tactile = (frames[key][rows] for key in ("observation.state", "action", "observation.tactile"))
        assert tactile.shape == (n, 8, 15, 3)
        np.testing.assert_allclose(tactile, np.stack(ref["tactile"]).astype(np.float32), rtol=FLOAT32_RTOL, atol=0)
        np.testing.assert_allclose(state[:, 9:], np.stack(ref["joints"]), rtol=FLOAT32_RTOL, atol=1e-7)
        tcp = np.stack(ref["tcp"])
        np.testing.assert_allclose(state[:, :3], tcp[:, :3, 3], rtol=FLOAT32_RTOL, atol=1e-7)
        np.testing.assert_allclose(state[:, 3:9], np.concatenate([tcp[:, :3, 0], tcp[:, :3, 1]], 1), atol=1e-6)
        commanded = np.stack([p for p, _ in ref["action"]])
        np.testing.assert_allclose(action[:, :3], commanded[:, :3, 3], rtol=FLOAT32_RTOL, atol=1e-7)
        np.testing.assert_allclose(action[:, 3:9], np.concatenate([commanded[:, :3, 0], commanded[:, :3, 1]], 1),
                                   atol=1e-6)
        np.testing.assert_allclose(action[:, 9:], np.stack([q for _, q in ref["action"]]), rtol=FLOAT32_RTOL,
                                   atol=1e-7)
        depth = [frames["observation.depth.main"][i] for i in range(rows.start, rows.stop)]
        import cv2

        decoded = np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED) for b in depth])
        assert decoded.dtype == np.uint16
        np.testing.assert_array_equal(decoded, np.stack(ref["depth"]))  # lossless, from raw or PNG depth
        with Episode(dataset / e["adaptac/source"]) as episode:
            depth_schema = episode.topics()["/camera/main/depth"].schema_name
        assert depth_schema.endswith("CompressedImage" if e["adaptac/source"] in PNG_DEPTH else "RawImage")


def test_colour_video_frames_sit_at_their_episodes_timestamps(dataset, exported):
    episodes = _episodes_table(exported)
    video, pts = _video_frames(exported / "videos/observation.images.main/chunk-000/file-000.mp4")
    assert len(video) == sum(e["length"] for e in episodes)  # both episodes in one stream
    np.testing.assert_allclose(pts, np.arange(len(video)) / FPS, atol=1e-4)  # LeRobot's tolerance
    for e, trim in zip(episodes, (None, TRIM)):
        key = "videos/observation.images.main/"
        assert e[key + "to_timestamp"] - e[key + "from_timestamp"] == pytest.approx(e["length"] / FPS)
        first = round(e[key + "from_timestamp"] * FPS)
        ref = np.stack(_reference(dataset / e["adaptac/source"], trim, FPS, e["adaptac/start_offset_s"],
                                  e["length"])["color"]).astype(float)
        error = np.abs(video[first:first + e["length"]].astype(float) - ref).mean()
        assert error < VIDEO_MEAN_ABS_MAX, error


def test_statistics_are_lerobots_over_the_exported_frames(exported):
    frames = _frames(exported)
    stats = json.loads((exported / "meta/stats.json").read_text())
    for key in ("observation.state", "action", "observation.tactile"):
        values = frames[key].astype(np.float64)
        assert stats[key]["count"] == [len(values)]
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(stats[key]["std"], values.std(0), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(stats[key]["min"], values.min(0), rtol=1e-6)
        np.testing.assert_allclose(stats[key]["max"], values.max(0), rtol=1e-6)
        assert {"q01", "q10", "q50", "q90", "q99"} <= set(stats[key])
    assert np.shape(stats["observation.images.main"]["mean"]) == (3, 1, 1)  # per channel, in [0, 1]
    assert stats["observation.images.main"]["count"] == [len(frames["index"])]  # episodes < 100 frames: all of them
    assert 0 < np.min(stats["observation.images.main"]["mean"]) <= np.max(stats["observation.images.main"]["max"]) <= 1
    assert np.shape(stats["observation.depth.main"]["mean"]) == (1, 1, 1)  # millimetres
    # and, as LeRobot's writer, the frame bookkeeping columns
    assert stats["index"]["max"] == [len(frames["index"]) - 1] and stats["episode_index"]["max"] == [1]
    assert stats["timestamp"]["min"] == [0] and stats["frame_index"]["count"] == [len(frames["index"])]
    assert np.max(stats["observation.depth.main"]["max"]) > 255


def test_the_hub_dataset_card_carries_lerobots_metadata(exported, tmp_path):
    import shutil

    import yaml

    copy = tmp_path / "card"
    shutil.copytree(exported, copy)
    text = write_dataset_card(copy, "lab/pick").read_text()
    front = yaml.safe_load(text.split("---\n")[1])
    assert "LeRobot" in front["tags"] and front["task_categories"] == ["robotics"]
    assert front["configs"] == [{"config_name": "default", "data_files": "data/*/*.parquet"}]
    assert '"codebase_version": "v3.0"' in text and "2 episodes" in text


def test_image_statistics_sample_frames_as_lerobot_does(tmp_path):
    writer = LeRobotWriter(tmp_path / "w", 30, {"x": {"dtype": "float32", "shape": [1], "names": None}})
    # LeRobot's estimate_num_samples: all frames up to 100, then n ** 0.75 (177 of 1000), evenly spaced
    assert [len(writer._stats_frame_indices(n)) for n in (1, 29, 100, 500, 1000, 20000)] == [1, 29, 100, 105, 177,
                                                                                             1681]
    assert writer._stats_frame_indices(1000)[[0, -1]].tolist() == [0, 999]


def test_aggregated_statistics_equal_those_of_the_pooled_frames():
    rng = np.random.default_rng(0)
    parts = [rng.normal(k, 1 + k, size=(n, 3)) for k, n in enumerate((5, 17, 40))]
    merged = aggregate_stats([{"x": feature_stats(p)} for p in parts])["x"]
    pooled = np.concatenate(parts)
    np.testing.assert_allclose(merged["mean"], pooled.mean(0))
    np.testing.assert_allclose(merged["std"], pooled.std(0))
    np.testing.assert_allclose(merged["min"], pooled.min(0))
    assert merged["count"] == [len(pooled)]


@pytest.mark.parametrize("lookback_s", [1.0, 0.05])  # 0.05 s: shorter than a camera period, so blocks re-read
def test_block_wise_alignment_is_the_one_pass_alignment(dataset, lookback_s):
    topics = ["/camera/main/color", "/camera/main/depth", schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE,
              schema.TOPIC_ARM_STATE, schema.TOPIC_ACTION]
    for trim in (None, TRIM):
        with Episode(dataset / EPISODES[1][0], trim_s=trim) as episode:
            one_pass = episode.aligned(FPS, topics, mode="previous")
            blocks = list(aligned_in_blocks(episode, FPS, topics, block_s=1, lookback_s=lookback_s))
        assert len(one_pass) > FPS
        assert [(s.time_ns, {t: m.log_time_ns for t, m in s.messages.items()}) for s in blocks] == \
            [(s.time_ns, {t: m.log_time_ns for t, m in s.messages.items()}) for s in one_pass]


def test_state_and_action_are_the_policys_own(dataset, tmp_path):
    """At the policy's 5 Hz, the exported state and action equal the policy dataset's extraction of the same frames."""
    from policy.data.extract import extract_episode
    from policy.data_config import DataConfig

    out = tmp_path / "five_hz"
    export_lerobot(dataset, out, ExportConfig(fps=5, block_s=1))  # aligned in 1 s blocks
    frames = _frames(out)
    e = _episodes_table(out)[0]
    arrays, _ = extract_episode(dataset / e["adaptac/source"], DataConfig(rate_hz=5.0))
    skipped = e["adaptac/frames_before_all_topics"]
    rows = slice(0, e["length"])
    policy_rows = slice(skipped, skipped + e["length"])
    assert arrays["action_valid"][policy_rows].all()
    np.testing.assert_allclose(frames["action"][rows], arrays["action"][policy_rows], rtol=FLOAT32_RTOL, atol=1e-7)
    np.testing.assert_allclose(frames["observation.state"][rows], arrays["state"][policy_rows], rtol=FLOAT32_RTOL,
                               atol=1e-7)
    np.testing.assert_allclose(frames["observation.tactile"][rows], arrays["taxel_forces"][policy_rows])


def test_other_labels_fps_and_codec(dataset, tmp_path):
    out = tmp_path / "failures"
    report = export_lerobot(dataset, out, ExportConfig(label="failure", fps=10,
                                                       writer=LeRobotWriterConfig(video_codec="h264")))
    assert [p.name for p in (e.source for e in report.episodes)] == ["ep2.mcap"]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["fps"] == 10 and info["features"]["observation.images.main"]["info"]["video.codec"] == "h264"
    assert list(pd.read_parquet(out / "meta/tasks.parquet").index) == ["open_box"]
    video, _ = _video_frames(out / "videos/observation.images.main/chunk-000/file-000.mp4")
    assert len(video) == report.frames
    everything = export_lerobot(dataset, tmp_path / "all", ExportConfig(label=None))
    assert len(everything.episodes) == 3
    assert list(pd.read_parquet(tmp_path / "all/meta/tasks.parquet")["task_index"]) == [0, 1]


@pytest.fixture(scope="module")
def rolled_over(dataset, tmp_path_factory) -> Path:
    """Every episode in files of its own, one file a chunk: the size limits and chunks of LeRobot's layout."""
    out = tmp_path_factory.mktemp("lerobot_rolled") / "all"
    tiny = LeRobotWriterConfig(data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6, chunks_size=1)
    export_lerobot(dataset, out, ExportConfig(label=None, writer=tiny))
    return out


def test_files_roll_over_at_their_size_limit_into_new_chunks(rolled_over):
    episodes = _episodes_table(rolled_over)
    assert len(episodes) == 3
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in episodes] == [(0, 0), (1, 0), (2, 0)]
    for e in episodes:
        path = rolled_over / f"data/chunk-{e['data/chunk_index']:03d}/file-{e['data/file_index']:03d}.parquet"
        table = pq.read_table(path)
        assert table.num_rows == e["length"]
        assert table.column("index").to_pylist() == list(range(e["dataset_from_index"], e["dataset_to_index"]))
    key = "videos/observation.images.main/"
    files = sorted({(e[key + "chunk_index"], e[key + "file_index"]) for e in episodes})
    assert len(files) >= 2  # the encoder holds a few frames back, so a file's size on disk lags: at least one roll
    for chunk, file in files:
        video, _ = _video_frames(rolled_over / f"videos/observation.images.main/chunk-{chunk:03d}/file-{file:03d}.mp4")
        inside = [e for e in episodes if (e[key + "chunk_index"], e[key + "file_index"]) == (chunk, file)]
        assert inside[0][key + "from_timestamp"] == 0
        assert len(video) == round(inside[-1][key + "to_timestamp"] * FPS) == sum(e["length"] for e in inside)


def test_no_curated_episodes_or_an_unknown_label_is_a_clear_error(dataset, tmp_path, capsys):
    empty = tmp_path / "unlabelled"
    (empty / "pick").mkdir(parents=True)
    (empty / "pick/ep0.mcap").write_bytes((dataset / EPISODES[0][0]).read_bytes())
    assert main(["index", str(empty)]) == 0
    capsys.readouterr()
    assert main(["export-lerobot", str(empty), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "lists no readable episodes labelled 'success'" in err and "adaptac-collect label" in err
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob("x.partial-*"))
    with pytest.raises(SystemExit) as exit_info:  # argparse: the choices are named
        main(["export-lerobot", str(dataset), "--out", str(tmp_path / "y"), "--label", "great"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'great'" in capsys.readouterr().err
    assert main(["export-lerobot", str(dataset), "--out", str(tmp_path / "v"), "--task-text", "pick_cube"]) == 1
    assert "--task-text takes NAME=TEXT" in capsys.readouterr().err
    assert main(["export-lerobot", str(dataset), "--out", str(tmp_path / "u"), "--push-to-hub"]) == 1
    assert "--push-to-hub needs --repo-id" in capsys.readouterr().err
    assert not (tmp_path / "u").exists()
    with pytest.raises(ExportError, match="label must be one of"):
        export_lerobot(dataset, tmp_path / "z", ExportConfig(label="great"))
    with pytest.raises(ExportError, match="run `adaptac-collect index"):
        export_lerobot(tmp_path, tmp_path / "w")  # no index at all
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken/file").write_text("x")
    with pytest.raises(ExportError, match="not an empty folder"):
        export_lerobot(dataset, tmp_path / "taken")


def test_an_episode_without_actions_is_named_and_leaves_no_dataset(dataset, tmp_path, capsys):
    root = tmp_path / "mixed"
    (root / "pick").mkdir(parents=True)
    (root / "pick/ep0.mcap").write_bytes((dataset / EPISODES[0][0]).read_bytes())
    synthetic = root / "pick/synthetic.mcap"  # test patterns: camera, tactile, hand and arm, but no commands
    assert main(["record", "--rig", "synthetic", "--duration", "0.5", "--output", str(synthetic), "--quiet",
                 "--set", "synthetic.width=64", "--set", "synthetic.height=48"]) == 0
    assert main(["index", str(root)]) == 0
    assert main(["label", "--success", str(root / "pick/ep0.mcap"), str(synthetic)]) == 0
    capsys.readouterr()
    assert main(["export-lerobot", str(root), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "synthetic.mcap" in err and "no action messages" in err
    assert not list(tmp_path.glob("out*"))  # neither the dataset nor its partial folder


def _lerobot_python() -> str | None:
    configured = os.environ.get("ADAPTAC_LEROBOT_PYTHON")
    if configured:
        return configured
    for venv in LEROBOT_VENVS:
        if (venv / "bin/python").exists():
            return str(venv / "bin/python")
    return None


@pytest.mark.slow
@pytest.mark.parametrize("which", ["exported", "rolled_over"])
def test_lerobots_own_loader_reads_every_frame(which, request, tmp_path):
    python = _lerobot_python()
    if python is None:
        pytest.skip(f"LeRobot's own loader runs in a separate venv, absent here; create it: {LEROBOT_SETUP}")
    exported = request.getfixturevalue(which)
    dump = tmp_path / "dump.npz"
    # LeRobot's default video decoder (torchcodec) loads FFmpeg's shared libraries; without them, its PyAV backend
    backend = [] if ctypes.util.find_library("avcodec") else ["pyav"]
    done = subprocess.run([python, str(REPO / "tests/lerobot_load.py"), str(exported), str(dump), *backend],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    loaded = np.load(dump)
    meta = json.loads(str(loaded["meta"]))
    assert meta["video_backend"] == (backend[0] if backend else "torchcodec")
    frames = _frames(exported)
    episodes = _episodes_table(exported)
    assert meta["num_episodes"] == len(episodes) and meta["lengths"] == [e["length"] for e in episodes]
    assert meta["num_frames"] == len(frames["index"]) and meta["fps"] == FPS
    for key in ("observation.state", "action", "observation.tactile", "observation.tactile_valid", "timestamp",
                "episode_index", "frame_index"):
        np.testing.assert_array_equal(loaded[key], frames[key], err_msg=key)
    tasks = pd.read_parquet(exported / "meta/tasks.parquet")
    assert meta["tasks"] == [tasks.index[i] for i in frames["task_index"]]
    if which == "exported":
        assert meta["tasks"] == [TASK_TEXT] * meta["num_frames"]
    depth = np.stack([__import__("cv2").imdecode(np.frombuffer(b, np.uint8), -1) for b in
                      frames["observation.depth.main"]])
    np.testing.assert_array_equal(loaded["image:observation.depth.main"][..., 0], depth)
    key = "videos/observation.images.main/"
    files = sorted({(e[key + "chunk_index"], e[key + "file_index"]) for e in episodes})
    folder = exported / "videos/observation.images.main"
    video = np.concatenate([_video_frames(folder / f"chunk-{c:03d}/file-{f:03d}.mp4")[0] for c, f in files])
    assert np.abs(loaded["image:observation.images.main"].astype(int) - video.astype(int)).max() <= 1
