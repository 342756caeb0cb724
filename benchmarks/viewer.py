"""Viewer throughput: a 60 s sim episode to .rrd, against `rerun mcap convert` on the same file in the same run.

    python benchmarks/viewer.py                       # records a 60 s sim episode first (about 70 s)
    python benchmarks/viewer.py --episode EP.mcap     # reuse an episode
    python benchmarks/viewer.py --depth-encoding png  # record the episode with 16-bit PNG depth
    python benchmarks/viewer.py --compare-tree DIR    # also time `view` from another checkout (before/after)
    python benchmarks/viewer.py --goal-only           # only convert and `view` (shorter rounds: less load drift)

Goal (issue 14): `adaptac-collect view EP --save out.rrd` no slower than twice `rerun mcap convert EP -o out.rrd`,
wall time of whole processes, on a 2-core machine. Runs alternate between the tools so that background load hits all
alike; the table shows medians. Our .rrd holds more than the convert's (point cloud, hand model animated by forward
kinematics, tactile heatmaps and force arrows, plots); `--full-depth` also logs every depth frame at full resolution,
as convert does.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOAL_SECONDS = 5.0
GOAL_RATIO_TO_CONVERT = 2.0


def rerun_cli() -> str:
    local = Path(sys.executable).with_name("rerun")
    if not local.exists():
        sys.exit("the `rerun` CLI (rerun-sdk) is not installed next to this Python")
    return str(local)


def record_episode(path: Path, seconds: float, depth_encoding: str) -> Path:
    print(f"recording a {seconds:g} s sim episode ({depth_encoding} depth) to {path} ...", flush=True)
    subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                    str(seconds), "--output", str(path), "--quiet", "--set",
                    f"recorder.depth_encoding={depth_encoding}"], check=True, capture_output=True,
                   env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    return path


def timed(command: list[str], env: dict | None = None, cwd: Path | None = None) -> tuple[float, float]:
    """-> (wall s, CPU s of the child: user + system, all its threads)."""
    before = os.times()
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, check=False, env=env, cwd=cwd)
    wall = time.perf_counter() - start
    after = os.times()
    if result.returncode != 0:
        sys.exit(f"{' '.join(command)} failed:\n{result.stdout}\n{result.stderr}")
    return wall, (after.children_user - before.children_user) + (after.children_system - before.children_system)


def in_process(episode: Path, out: Path, full_depth: bool) -> tuple[float, float]:
    """The library call alone (no interpreter start-up or imports): open, log, flush."""
    import dataclasses

    from viewer.config import ViewConfig
    from viewer.view import save_rrd

    config = ViewConfig()
    if full_depth:
        config = dataclasses.replace(config, depth_image_every=1, depth_image_stride=1)
    cpu, start = time.process_time(), time.perf_counter()
    save_rrd(episode, out, config, untrimmed=True)
    return time.perf_counter() - start, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episode", type=Path, help="an existing episode (default: record a sim one)")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of the recorded sim episode")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--depth-encoding", choices=("raw", "png"), default="raw",
                        help="depth encoding of the recorded sim episode (RecorderConfig.depth_encoding)")
    parser.add_argument("--compare-tree", type=Path,
                        help="another adaptac checkout (e.g. `git worktree add /tmp/before HEAD~3`) whose `view` is "
                             "timed in the same alternation: before/after in one run")
    parser.add_argument("--goal-only", action="store_true",
                        help="time only convert and `view` (and --compare-tree): no --full-depth or in-process rows")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episode = (args.episode or record_episode(tmp / "bench.mcap", args.seconds, args.depth_encoding)).resolve()
        from adaptac_collect.contract.reader import Episode

        with Episode(episode) as opened:
            duration, size_mb = opened.duration_s, episode.stat().st_size / 1e6
            counts = {t: i.count for t, i in opened.topics().items()}
        rerun = rerun_cli()
        load_before = os.getloadavg()[0]
        adaptac = [sys.executable, "-m", "adaptac_collect.cli", "view", str(episode), "--untrimmed", "--save"]
        runs: dict[str, list[tuple[float, float]]] = {}
        outputs = {"convert": tmp / "convert.rrd", "view": tmp / "view.rrd", "view --full-depth": tmp / "full.rrd",
                   "view (in-process)": tmp / "inproc.rrd", "view (--compare-tree)": tmp / "before.rrd"}
        for _ in range(args.repeats):
            runs.setdefault("convert", []).append(timed([rerun, "mcap", "convert", str(episode), "-o",
                                                         str(outputs["convert"])]))
            runs.setdefault("view", []).append(timed([*adaptac, str(outputs["view"])]))
            if not args.goal_only:
                runs.setdefault("view --full-depth", []).append(timed([*adaptac, str(outputs["view --full-depth"]),
                                                                       "--full-depth"]))
                runs.setdefault("view (in-process)", []).append(in_process(episode, outputs["view (in-process)"],
                                                                           False))
            if args.compare_tree is not None:
                tree = args.compare_tree.resolve()  # run from it: `python -m` puts the working folder first
                runs.setdefault("view (--compare-tree)", []).append(timed(
                    [*adaptac, str(outputs["view (--compare-tree)"])], {**os.environ, "PYTHONPATH": str(tree)}, tree))
        load_after = os.getloadavg()[0]
        median = {name: (statistics.median(w for w, _ in r), statistics.median(c for _, c in r))
                  for name, r in runs.items()}
        convert_wall = median["convert"][0]

        print(f"\nepisode {episode.name}: {duration:.1f} s, {size_mb:.1f} MB, "
              f"{counts.get('/camera/main/color', 0)} colour + {counts.get('/camera/main/depth', 0)} depth frames, "
              f"{counts.get('/tactile', 0)} tactile, {counts.get('/hand/state', 0)} hand states")
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
              f"{platform.python_version()}; median of {args.repeats} alternating runs; 1-min load average "
              f"{load_before:.2f} before, {load_after:.2f} after (other processes share the cores)\n")
        print(f"{'tool':22s} {'wall s':>8s} {'CPU s':>7s} {'x convert':>10s} {'.rrd MB':>8s}  runs (wall s)")
        for name, (wall, cpu) in median.items():
            walls = ", ".join(f"{w:.2f}" for w, _ in runs[name])
            print(f"{name:22s} {wall:8.2f} {cpu:7.2f} {wall / convert_wall:10.2f} "
                  f"{outputs[name].stat().st_size / 1e6:8.1f}  {walls}")
        print()
        for name in [n for n in ("view", "view (in-process)", "view (--compare-tree)") if n in median]:
            wall = median[name][0]
            print(f"goal: {name} <= {GOAL_SECONDS:g} s: {wall:.2f} s {'PASS' if wall <= GOAL_SECONDS else 'FAIL'}; "
                  f"<= {GOAL_RATIO_TO_CONVERT:g} x convert: {wall / convert_wall:.2f} x "
                  f"{'PASS' if wall <= GOAL_RATIO_TO_CONVERT * convert_wall else 'FAIL'}")
        print("(`view` includes ~0.6 s of Python start-up and imports that the native convert does not pay: "
              "`python -X importtime -m adaptac_collect.cli view EP --save out.rrd` itemises them)")


if __name__ == "__main__":
    main()
