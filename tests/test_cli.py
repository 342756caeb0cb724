"""The CLI as a user runs it: a real subprocess records on the sim rig; Rerun's own importer reads the file."""

from __future__ import annotations

import collections
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from mcap_chunks import complete_chunk_messages

RERUN = Path(sys.executable).with_name("rerun")


def run_cli(*args, check=True, timeout=180):
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *args], capture_output=True, text=True,
                            timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"adaptac-collect {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="module")
def sim_episode(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("dataset")
    result = run_cli("record", "--rig", "sim", "--task", "pick_cube", "--duration", "3", "--out", str(out))
    episodes = sorted((out / "pick_cube").glob("*.mcap"))
    assert len(episodes) == 1, result.stdout
    return episodes[0], result.stdout


def test_record_sim_prints_progress_and_summary(sim_episode):
    path, stdout = sim_episode
    assert "recording" in stdout and "[" in stdout  # progress lines
    assert "lockstep" in stdout and "real-time factor" in stdout and "worst stamp skew 0.00 ms" in stdout
    assert "/camera/main/color" in stdout and "drops total 0" in stdout
    with Episode(path) as episode:
        topics = episode.topics()
        for topic in ("/camera/main/color", "/camera/main/depth", "/tactile", "/hand/state", "/hand/command",
                      "/arm/state", "/arm/command", "/action", "/tf", "/recorder/stats"):
            assert topics[topic].count > 0, topic
        # lockstep on sim time: every stream at exactly its configured rate, on any machine
        assert (topics["/tactile"].count, topics["/hand/state"].count, topics["/arm/state"].count) == (300, 300, 300)
        assert (topics["/camera/main/color"].count, topics["/camera/main/depth"].count) == (90, 90)
        assert topics["/action"].count == 90  # the scripted operator at the recorder's 30 Hz control rate
        stamps = np.array([s.publish_time_ns for s in episode.messages(["/tactile"], decode=False)])
        assert set(np.diff(stamps)) == {10_000_000}  # 100 Hz on a 500 Hz physics clock: exact
        assert episode.end_record["pacing"] == "lockstep" and float(episode.end_record["real_time_factor"]) > 0
        assert episode.info.rig == "sim" and episode.info.task == "pick_cube"
        assert episode.hand_model_urdf and "<robot" in episode.hand_model_urdf
        assert "camera/main" in episode.calibration


def test_info_prints_every_topic(sim_episode):
    path, _ = sim_episode
    stdout = run_cli("info", str(path)).stdout
    for token in ("/tactile", "/camera/main/depth", "duration", "drops total", "5 Hz alignment skew"):
        assert token in stdout


def test_info_and_repair_errors_name_the_file(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("not mcap")
    result = run_cli("info", str(bogus), check=False)
    assert result.returncode == 1 and str(bogus) in result.stderr and "not an MCAP file" in result.stderr
    result = run_cli("repair", str(bogus), check=False)
    assert result.returncode == 1 and "bad magic" in result.stderr


def test_repair_cli_recovers_a_cut_file(sim_episode, tmp_path):
    path, _ = sim_episode
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    stdout = run_cli("repair", str(cut)).stdout
    assert "repaired" in stdout and "the original is kept" in stdout
    with Episode(tmp_path / "cut.repaired.mcap") as episode:
        # exactly the messages of the complete chunks before the cut, every topic
        assert {t: i.count for t, i in episode.topics().items() if i.count} == complete_chunk_messages(cut)


@pytest.mark.skipif(not RERUN.exists(), reason="the rerun CLI (rerun-sdk) is not installed in this environment")
def test_rerun_mcap_convert_reads_the_camera_images(sim_episode, tmp_path):
    path, _ = sim_episode
    rrd = tmp_path / "out.rrd"
    subprocess.run([str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)], check=True, capture_output=True,
                   timeout=120)
    from rerun.chunk import RrdReader

    rows = collections.Counter()
    for chunk in RrdReader(rrd).stream():
        names = {field.name for field in chunk.to_record_batch().schema}
        for column in ("EncodedImage:blob", "Image:buffer", "Transform3D:translation"):
            if column in names:
                rows[(chunk.entity_path, column)] += chunk.num_rows
    with Episode(path) as episode:
        topics = episode.topics()
    assert rows[("/camera/main/color", "EncodedImage:blob")] == topics["/camera/main/color"].count
    assert rows[("/camera/main/depth", "Image:buffer")] == topics["/camera/main/depth"].count
    assert rows[("/tf", "Transform3D:translation")] > 0


def test_help_everywhere():
    assert "record" in run_cli("--help").stdout
    for command in ("record", "info", "repair"):
        assert "usage" in run_cli(command, "--help").stdout
    # every sub-command's help renders (a bare % in a help string breaks argparse only when help is printed)
    import argparse
    from adaptac_collect.cli.main import build_parser
    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert len(subparsers.choices) > 10
    for name, parser in subparsers.choices.items():
        assert parser.format_help().startswith("usage"), name
    assert f"(schema v{schema.SCHEMA_VERSION})" in (Path(__file__).parents[1] / "README.md").read_text()  # documented
