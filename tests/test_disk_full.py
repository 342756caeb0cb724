"""A disk that fills up during a recording: one `error:` line naming the problem and the fix, no traceback, and what
reached the disk is kept for `repair` (a file-size limit set on the recorder process stands in for a full disk: its
writes fail in the kernel exactly as on a full one)."""

from __future__ import annotations

import resource
import signal
import subprocess
import sys
from pathlib import Path

from adaptac_collect.contract.reader import Episode

REPO = Path(__file__).resolve().parents[1]
FILE_SIZE_LIMIT = 24 * 1024 * 1024


def _limit_file_size() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG instead of killing
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_SIZE_LIMIT, FILE_SIZE_LIMIT))


def test_a_full_disk_is_one_clear_error_and_the_recording_is_kept_for_repair(tmp_path):
    out = tmp_path / "full.mcap"
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic",
                             "--duration", "30", "--output", str(out), "--quiet"], cwd=REPO, capture_output=True,
                            text=True, timeout=300, preexec_fn=_limit_file_size)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: recording stopped:"), result.stderr
    recording = tmp_path / "full.mcap.recording"
    assert f"adaptac-collect repair {recording}" in lines[0] and not out.exists()
    assert recording.stat().st_size <= FILE_SIZE_LIMIT
    repaired = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "repair", str(recording)], cwd=REPO,
                              capture_output=True, text=True, timeout=300)
    assert repaired.returncode == 0, repaired.stderr
    with Episode(out) as episode:
        assert sum(1 for _ in episode.messages(decode=False)) > 0  # what reached the disk before it filled
