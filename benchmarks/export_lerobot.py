"""LeRobot export: our pyarrow + PyAV writer against LeRobot's own writer (in its separate venv) on the same frames.

    python benchmarks/export_lerobot.py                          # records a 10 s, 640x480, 30 Hz sim episode first
    python benchmarks/export_lerobot.py --seconds 20 --repeats 3
    ADAPTAC_LEROBOT_PYTHON=/path/to/lerobot-venv/bin/python python benchmarks/export_lerobot.py

Rows (medians over the repeats, runs alternating):
- `adaptac export-lerobot`: the whole command in one process: read + decode the episode, write the dataset.
- `read + decode only`: the part of that the two writers share (the frames handed to LeRobot's writer come from it).
- `LeRobot writer`: LeRobotDataset.create / add_frame / save_episode / finalize (benchmarks/lerobot_writer_anchor.py),
  plus its process's import of lerobot (torch) shown apart. Its total = read + decode + hand-off + its write.
Both encode colour with libsvtav1 (LeRobot's default: CRF 30, GOP 2, preset 12) and store depth as 16-bit PNG.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LEROBOT_VENVS = (ROOT / ".venv-lerobot", Path("/tmp/lerobot-venv"))


def lerobot_python() -> str | None:
    if os.environ.get("ADAPTAC_LEROBOT_PYTHON"):
        return os.environ["ADAPTAC_LEROBOT_PYTHON"]
    return next((str(v / "bin/python") for v in LEROBOT_VENVS if (v / "bin/python").exists()), None)


def record_dataset(root: Path, seconds: float, width: int, height: int, hz: int) -> Path:
    from adaptac_collect.cli.main import main

    episode = root / "bench/ep0.mcap"
    print(f"recording a {seconds:g} s sim episode ({width}x{height}, camera {hz} Hz) ...", flush=True)
    subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration", str(seconds),
                    "--output", str(episode), "--quiet", "--set", f"sim.image_width={width}", "--set",
                    f"sim.image_height={height}", "--set", f"sim.camera_hz={hz}"], check=True, capture_output=True)
    assert main(["index", str(root)]) == 0 and main(["label", "--success", str(episode)]) == 0
    return episode


def cpu_now() -> float:
    t = os.times()
    return t.user + t.system


def ours(dataset: Path, out: Path) -> tuple[float, float, int]:
    from policy.lerobot_export import export_lerobot

    wall, cpu = time.perf_counter(), cpu_now()
    report = export_lerobot(dataset, out)
    return time.perf_counter() - wall, cpu_now() - cpu, report.frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--hz", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    anchor = lerobot_python()
    import_s = import_seconds()
    for module in ("av", "pandas", "pyarrow", "policy.data.extract"):  # warm: the imports are a row of their own
        importlib.import_module(module)
    results: dict[str, list] = {"ours": [], "read": [], "lerobot": [], "import": [import_s]}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episode = record_dataset(tmp / "dataset", args.seconds, args.width, args.height, args.hz)
        frames_npz = tmp / "frames.npz"
        for k in range(args.repeats):
            wall, cpu, frames = ours(tmp / "dataset", tmp / f"ours_{k}")
            results["ours"].append((wall, cpu))
            results["read"].append(read_decode_to_npz(episode, args.hz, frames_npz))
            if anchor:
                results["lerobot"].append(run_anchor(anchor, frames_npz, tmp / f"lerobot_{k}"))
        sizes = {"ours": folder_mb(tmp / "ours_0"), "lerobot": folder_mb(tmp / "lerobot_0") if anchor else None}
    print_table(args, frames, results, sizes, anchor)


def import_seconds() -> float:
    """What a fresh `adaptac-collect export-lerobot` process spends importing (torch comes with policy.data)."""
    code = ("import time; t = time.perf_counter(); import av, pandas, pyarrow, policy.lerobot_export, "
            "policy.data.extract; print(time.perf_counter() - t)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return float(done.stdout.strip())


def read_decode_to_npz(episode_path: Path, fps: int, npz: Path) -> tuple[float, float]:
    """Read + decode (timed), then the frames saved for the anchor (not timed: a hand-off cost of its own)."""
    from adaptac_collect.contract.reader import Episode
    from policy.lerobot_export import ACTION_KEY, STATE_KEY, TACTILE_KEY, TACTILE_VALID_KEY, ExportConfig, \
        episode_frames

    wall, cpu = time.perf_counter(), cpu_now()
    frames = []
    with Episode(episode_path) as episode:
        task = episode.info.task
        frames = list(episode_frames(episode, fps, ExportConfig()))
    elapsed = (time.perf_counter() - wall, cpu_now() - cpu)
    stack = lambda key: np.stack([f[key] for f, _ in frames])  # noqa: E731
    np.savez(npz, fps=fps, task=task, color=stack("observation.images.main"), depth=stack("observation.depth.main"),
             state=stack(STATE_KEY).astype(np.float32), action=stack(ACTION_KEY).astype(np.float32),
             tactile=stack(TACTILE_KEY),
             tactile_valid=stack(TACTILE_VALID_KEY))
    return elapsed


def run_anchor(python: str, npz: Path, out: Path) -> tuple[float, float, float]:
    """-> (write wall s, write CPU s, import s) of LeRobot's writer, measured inside its process."""
    done = subprocess.run([python, str(ROOT / "benchmarks/lerobot_writer_anchor.py"), str(npz), str(out)],
                          capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    if done.returncode != 0:
        sys.exit(f"LeRobot's writer failed:\n{done.stderr[-3000:]}")
    line = json.loads(done.stdout.strip().splitlines()[-1])
    return line["write_wall_s"], line["write_cpu_s"], line["import_s"]


def folder_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def print_table(args, frames: int, results: dict, sizes: dict, anchor: str | None) -> None:
    med = lambda rows, i: statistics.median(r[i] for r in rows)  # noqa: E731
    print(f"\n{args.seconds:g} s sim episode, {args.width}x{args.height} at {args.hz} fps: {frames} frames; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; load {os.getloadavg()[0]:.2f}; "
          f"medians of {args.repeats}")
    print(f"{'path':44s} {'wall s':>8s} {'CPU s':>8s} {'frames/s':>9s} {'MB':>7s}")
    ours_wall, ours_cpu = med(results["ours"], 0), med(results["ours"], 1)
    read_wall, read_cpu = med(results["read"], 0), med(results["read"], 1)
    ours_import = results["import"][0]
    print(f"{'adaptac export-lerobot (read + write)':44s} {ours_wall:8.2f} {ours_cpu:8.2f} {frames / ours_wall:9.1f} "
          f"{sizes['ours']:7.1f}")
    print(f"{'  of which read + decode':44s} {read_wall:8.2f} {read_cpu:8.2f}")
    print(f"{'  of which its write':44s} {ours_wall - read_wall:8.2f} {ours_cpu - read_cpu:8.2f}")
    print(f"{'  + imports of a fresh process (torch too)':44s} {ours_import:8.2f}")
    if not anchor:
        print("LeRobot writer: no LeRobot venv (examples/requirements-lerobot.txt; or ADAPTAC_LEROBOT_PYTHON)")
        return
    write_wall, write_cpu, lerobot_import = (med(results["lerobot"], i) for i in range(3))
    total = read_wall + write_wall
    print(f"{'LeRobot writer (our read + decode, its write)':44s} {total:8.2f} {read_cpu + write_cpu:8.2f} "
          f"{frames / total:9.1f} {sizes['lerobot']:7.1f}")
    print(f"{'  of which its write':44s} {write_wall:8.2f} {write_cpu:8.2f}")
    print(f"{'  + imports: ours to read, lerobot in its venv':44s} {ours_import + lerobot_import:8.2f}")
    print(f"ratio LeRobot / ours: write {write_wall / max(ours_wall - read_wall, 1e-9):.2f}x wall, "
          f"{write_cpu / max(ours_cpu - read_cpu, 1e-9):.2f}x CPU; end to end with imports "
          f"{(total + ours_import + lerobot_import) / (ours_wall + ours_import):.2f}x wall "
          f"(the frames' hand-off between the two venvs not counted)")


if __name__ == "__main__":
    main()
