"""Automatic quality flags on episodes recorded by the real recorder from devices that misbehave on purpose."""

from __future__ import annotations

import pytest
from test_viewer_support import BlinkingOperator, FaultyTactile, HoldStill, record, run_cli

from adaptac_collect.contract.reader import Episode
from viewer.config import QualityConfig
from viewer.index import CurationIndex
from viewer.quality import FLAG_NAMES, analyze


def _flags(analysis) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for flag in analysis.flags:
        assert flag.name in FLAG_NAMES
        out.setdefault(flag.name, []).append(flag.detail)
    return out


def test_faulty_devices_raise_drop_gap_skew_nan_saturation_and_tracking_flags(tmp_path):
    tactile = FaultyTactile()

    def patch(rig):
        rig.devices.tactile = tactile
        rig.devices.operator = BlinkingOperator(lost_fraction=0.5)

    path = record(tmp_path / "dataset" / "faulty.mcap", "synthetic", 2.5, patch=patch)
    with Episode(path) as episode:
        analysis = analyze(episode)
        flags = _flags(analysis)
        hands = [s.message for s in episode.messages("/operator/hand")]
    assert tactile.dropped > 0
    assert f"{tactile.dropped} samples dropped (/tactile {tactile.dropped})" in flags["dropped_frames"][0]
    assert any(d.startswith("/tactile: no message for") for d in flags["stream_gap"])
    assert "hold NaN" in flags["tactile_nan"][0] and "index_tip" in flags["tactile_nan"][0]  # pad 2
    assert "normal >= 25.4 N" in flags["tactile_saturation"][0]
    # every other frame is lost: half the frames, give or take the odd one (the frame count is wall-clock)
    lost = sum(not h.tracked for h in hands)
    assert abs(lost - len(hands) / 2) <= 0.5 and len(hands) > 20
    assert analysis.tracking_loss_ratio == pytest.approx(lost / len(hands))
    assert f"hand not tracked in {lost / len(hands):.0%} of /operator/hand frames" in flags["tracking_loss"][0]
    # after the stall the sensor delivers its backlog: samples received ~0.5 s after their device stamp
    assert any(d.startswith("/tactile: host receive - device stamp up to") for d in flags["excessive_skew"])
    assert not {"idle_start", "idle_end", "too_short", "incomplete", "no_motion"} & set(flags)
    # the index stores them, and `ls --flag` finds the episode by any of them
    run_cli("index", tmp_path / "dataset")
    with CurationIndex(tmp_path / "dataset", create=False) as index:
        stored = {f for f, _ in index.get(path).flags}
    assert {"dropped_frames", "stream_gap", "excessive_skew", "tactile_nan", "tactile_saturation",
            "tracking_loss"} <= stored
    assert "faulty.mcap" in run_cli("ls", tmp_path / "dataset", "--flag", "tracking_loss").stdout


def test_idle_start_and_end_are_flagged_with_a_suggested_trim(tmp_path):
    hold_s, total_s = 1.5, 5.0
    path = record(tmp_path / "idle.mcap", "synthetic", total_s, controller=HoldStill(hold_s, total_s))
    config = QualityConfig()
    with Episode(path) as episode:
        analysis = analyze(episode, config)
        duration = episode.duration_s
    flags = _flags(analysis)
    assert set(flags) == {"idle_start", "idle_end"}, flags
    start, end = analysis.suggested_trim
    # the command starts moving hold_s after the control loop's first tick; bins are activity_bin_s wide
    assert start == pytest.approx(hold_s - config.trim_margin_s, abs=2 * config.activity_bin_s)
    assert end == pytest.approx(duration - hold_s + config.trim_margin_s, abs=2 * config.activity_bin_s)
    # the review offers it, and accepting it stores it as the trim
    run_cli("index", tmp_path)
    result = run_cli("review", tmp_path, "--no-viewer", input="a\ns\n")
    assert "suggested trim" in result.stdout and "-> success" in result.stdout
    with CurationIndex(tmp_path, create=False) as index:
        assert index.get(path).trim == (start, end)


def test_short_and_clean_episodes(tmp_path):
    short = record(tmp_path / "short.mcap", "synthetic", 1.0)
    clean = record(tmp_path / "clean.mcap", "synthetic", 2.2)
    with Episode(short) as episode:
        assert set(_flags(analyze(episode))) == {"too_short"}
    with Episode(clean) as episode:
        analysis = analyze(episode)
    assert analysis.flags == [] and analysis.suggested_trim is None and analysis.tracking_loss_ratio is None
    assert analysis.summary.total_dropped == 0 and analysis.force_profile[0][0] == 0.0
