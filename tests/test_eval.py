"""`adaptac-collect eval` end to end on a tiny random-weight checkpoint (real MuJoCo, real MCAP episodes), its
statistics (Wilson interval, AEL) against known values, and the attention plot of an evaluated rollout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from policy.evaluate import average_episode_length, summarize_trials, wilson_interval

REPO = Path(__file__).resolve().parents[1]


def test_wilson_interval_and_ael_match_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(9, 10) == pytest.approx((0.5958, 0.9821), abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)
    trials = [{"success": True, "steps": 100, "seed": 0}, {"success": False, "steps": 40, "seed": 1}]
    assert average_episode_length(trials, 300) == 200.0  # a failed run counts the limit, however it ended
    summary = summarize_trials("flip", "c.pt", "ours", trials, 300)
    assert summary["success_rate"] == 0.5 and summary["ael"] == 200.0 and summary["seeds"] == [0, 1]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        from policy_tick import write_checkpoint
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    return write_checkpoint(tmp_path_factory.mktemp("ckpt"), "tiny", None, log=lambda *_: None)


def _cli(*args, check=True):
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *args], capture_output=True, text=True,
                            timeout=600, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    if check:
        assert result.returncode == 0, f"{args}: {result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return result


@pytest.mark.slow
def test_eval_end_to_end_on_a_tiny_checkpoint(tiny_checkpoint, tmp_path):
    out = tmp_path / "eval"
    result = _cli("eval", "--task", "open_box", "--checkpoint", str(tiny_checkpoint), "--trials", "2", "--seed", "500",
                  "--out", str(out), "--threads", "1", "--quiet", "--set", "task.max_steps=6",
                  "--set", "sim.image_width=96", "--set", "sim.image_height=72", "--set", "sim.camera_hz=10")
    summary = json.loads((out / "eval.json").read_text())
    assert summary["task"] == "open_box" and summary["trials"] == 2 and summary["seeds"] == [500, 501]
    assert summary["successes"] == 0 and summary["ael"] == 6.0  # a random policy opens no box in 6 steps
    assert summary["wilson95"] == pytest.approx(list(wilson_interval(0, 2)))
    assert "open_box: success 0/2 = 0 % (95 % Wilson 0-66 %), AEL 6 steps" in result.stdout
    for k, seed in enumerate((500, 501)):
        trial = json.loads((out / "trials" / f"trial_{k:03d}.json").read_text())
        assert trial["seed"] == seed and trial["success"] is False and trial["steps"] == 6
        with Episode(trial["episode"]) as episode:
            outcome = json.loads(episode.end_record["task_outcome"])
            assert outcome == {"task": "open_box", "success": False, "detail": trial["detail"], "steps": 6}
            assert episode.metadata["robot"]["sim_task_seed"] == str(seed)
            attention = list(episode.messages(schema.TOPIC_POLICY_ATTENTION))
            assert len(attention) >= 1 and list(attention[0].message.labels) == ["visual", "tactile"]
            assert 1.2 <= episode.duration_s < 2.0  # ended by the check at 6 steps of 5 Hz
    plot = _cli("plot-attention", trial["episode"], "--out", str(tmp_path / "plots"))
    png = tmp_path / "plots" / (Path(trial["episode"]).stem + ".attention.png")
    assert f"wrote {png}" in plot.stdout and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = _cli("report", trial["episode"], "--output", str(tmp_path / "report.png"))  # `report` on a rollout
    assert f"wrote {tmp_path / 'report.png'}" in report.stdout
    assert (tmp_path / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = _cli("eval", "--task", "open_door", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "x"),
               check=False)
    assert bad.returncode != 0 and "unknown sim task 'open_door'" in bad.stderr


@pytest.mark.slow
def test_run_policy_view_shows_the_rollout_live(tiny_checkpoint, tmp_path, monkeypatch):
    """`run-policy --view`: the live view taps the rollout as it records (saved here through the view's save mode,
    read back with Rerun's reader): the hand the policy drives is animated in it."""
    pytest.importorskip("rerun", reason="the live view needs rerun-sdk")
    import viewer.live
    from test_viewer_support import rrd_rows

    from adaptac_collect.cli.main import main
    from viewer import entities as E

    saved = tmp_path / "live"
    monkeypatch.setattr(viewer.live, "open_live_view",
                        lambda _mode, *_a, **_k: viewer.live.LiveView(f"save:{saved}", announce=lambda _l: None))
    out = tmp_path / "rollout.mcap"
    assert main(["run-policy", "--checkpoint", str(tiny_checkpoint), "--rig", "sim", "--duration", "1.0",
                 "--output", str(out), "--threads", "1", "--quiet", "--view", "--set", "sim.image_width=96",
                 "--set", "sim.image_height=72", "--set", "sim.camera_hz=10"]) == 0
    assert out.exists()
    rrds = list(saved.glob("*.rrd"))
    assert len(rrds) == 1
    temporal, _, _ = rrd_rows(rrds[0])
    hand_rows = [n for (entity, _column), n in temporal.items() if entity.startswith(E.HAND + "/")]
    assert hand_rows and min(hand_rows) > 0
