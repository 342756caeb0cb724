"""Smoke run of benchmarks/policy_tick.py on the tiny config: the report's fields exist and agree with each other.
No wall-clock bound is asserted (the figures depend on the machine and its load)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import policy_tick  # noqa: E402


@pytest.mark.slow
def test_policy_tick_benchmark_reports_consistent_fields(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    out = tmp_path / "report.json"
    assert policy_tick.main(["--size", "tiny", "--duration", "2", "--work", str(tmp_path / "work"),
                             "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["size"] == "tiny" and report["slowdown"] == "nothing (config as is)"
    realtime, lockstep = report["rows"]
    assert (realtime["pacing"], lockstep["pacing"]) == ("realtime", "lockstep")
    for row in (realtime, lockstep):
        assert row["plans"] >= 1 and row["actions_sent"] >= 1
        assert 0 <= row["late_plans"] <= row["plans"] and row["starved_ticks"] >= 0
        assert row["plan_ms_median"] > 0 and row["plan_ms_p90"] >= row["plan_ms_median"] * (1 - 1e-3) - 0.1
        assert row["plan_ms_max"] >= row["plan_ms_p90"] - 0.1
        assert row["plan_longer_than_tick"] == (row["plan_ms_median"] > policy_tick.TICK_MS)
        assert int(row["end_record"]["policy_plans"]) == row["plans"]
        assert int(row["end_record"]["policy_late_plans"]) == row["late_plans"]
    p1, p50, p99 = realtime["tick_period_ms_p1_p50_p99"]  # realtime only: lockstep ticks in sim time
    assert 0 < p1 <= p50 <= p99
    assert realtime["tick_p99_error_ms"] == pytest.approx(abs(p99 - policy_tick.TICK_MS))
    assert realtime["tick_p99_within_10ms"] == (realtime["tick_p99_error_ms"] <= policy_tick.P99_TOLERANCE_MS)
    assert "tick_period_ms_p1_p50_p99" not in lockstep and "control_tick_period_ms" in realtime["end_record"]
    assert "| realtime |" in printed and "| lockstep |" in printed and "tick p99 within 10 ms" in printed
    # the checkpoint is cached: a second write returns the same file without writing it again
    first = policy_tick.write_checkpoint(tmp_path / "work", "tiny", None, log=lambda *_: None)
    mtime = first.stat().st_mtime_ns
    assert policy_tick.write_checkpoint(tmp_path / "work", "tiny", None, log=lambda *_: None) == first
    assert first.stat().st_mtime_ns == mtime
