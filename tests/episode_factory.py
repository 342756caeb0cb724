"""Real episodes for tests: the sim rig's scripted grasp, recorded by the real CLI in parallel subprocesses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def record_sim_episodes(out: Path, stems: list[str], seconds: float, timeout_s: float = 120.0) -> list[Path]:
    paths = [out / f"{stem}.mcap" for stem in stems]
    procs = [subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                               str(seconds), "--output", str(p), "--quiet"], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for p in paths]
    for proc in procs:
        output, _ = proc.communicate(timeout=timeout_s)
        assert proc.returncode == 0, output.decode()
    return paths
