"""AdapTac dataset throughput: cache build from real sim-rig episodes, then samples/s served from the cache.

    python benchmarks/policy_data.py                      # 4 sim episodes of 8 s, 2 cores, 10 s per measurement
    python benchmarks/policy_data.py --episodes a.mcap b.mcap --workspace adaptac_l515
    python benchmarks/policy_data.py --seconds 3          # quicker

Goal (issue 5): >= 300 samples/s from the cache on 2 cores (DataLoader, 2 workers, batch 16, collate included), so
training is never bound by data loading. The process is pinned to ``--cores`` CPUs so the figure means "2 cores" on a
bigger machine too. Also reported: the one-off cache build (depth decode -> cloud -> voxels, FK, forces) per frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from policy.data import PolicyDataset, collate  # noqa: E402
from policy.data_config import AugmentationConfig, DataConfig  # noqa: E402

GOAL_SAMPLES_PER_S = 300


def record_sim_episodes(out: Path, count: int, seconds: float) -> list[Path]:
    paths = [out / f"bench_{k}.mcap" for k in range(count)]
    for start in range(0, count, 2):  # two recordings at a time (each is about one core)
        procs = [subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim",
                                   "--duration", str(seconds), "--output", str(p), "--quiet"], cwd=REPO,
                                  stdout=subprocess.DEVNULL, env={**os.environ, "MUJOCO_GL": "egl"})
                 for p in paths[start:start + 2]]
        for proc in procs:
            if proc.wait() != 0:
                raise SystemExit("recording a sim episode failed; run `adaptac-collect record --rig sim` to see why")
    return paths


def _process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), None where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def loader_rate(dataset, workers: int, batch_size: int, seconds: float) -> tuple[float, float | None]:
    """(samples/s, CPU ms per sample of whoever builds the samples: this process with 0 workers, else the workers
    together; None where /proc is unavailable). CPU time holds on a shared machine where samples/s does not."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers, collate_fn=collate,
                        persistent_workers=workers > 0, drop_last=True)
    for _ in loader:  # warm-up epoch: worker start, page cache
        break
    # Persistent workers stay with the loader's iterator (torch keeps them there; not a public API, hence the guard).
    pids = [w.pid for w in getattr(getattr(loader, "_iterator", None), "_workers", [])] if workers else []
    def cpu_s():
        if not workers:
            return time.process_time()
        times = [_process_cpu_s(pid) for pid in pids]
        return None if not pids or None in times else sum(times)
    n, cpu0, start = 0, cpu_s(), time.perf_counter()
    while time.perf_counter() - start < seconds:
        for batch in loader:
            n += batch["batch_size"]
            if time.perf_counter() - start >= seconds:
                break
    rate, cpu1 = n / (time.perf_counter() - start), cpu_s()
    return rate, (None if cpu0 is None or cpu1 is None else 1e3 * (cpu1 - cpu0) / n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", nargs="*", type=Path, help="existing episodes (default: record sim ones)")
    parser.add_argument("--count", type=int, default=4, help="sim episodes to record")
    parser.add_argument("--episode-seconds", type=float, default=8.0)
    parser.add_argument("--workspace", default="sim", help="workspace preset (sim | adaptac_l515)")
    parser.add_argument("--seconds", type=float, default=10.0, help="per throughput measurement")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cores", type=int, default=2, help="pin the process (and its workers) to this many CPUs")
    parser.add_argument("--profile", type=int, default=200, metavar="N",
                        help="CPU-time profile of N augmented samples in-process: where a sample's time goes (0: off)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))[: args.cores]
        os.sched_setaffinity(0, cpus)
    torch.set_num_threads(1)
    print(f"machine: {os.cpu_count()} cores ({len(os.sched_getaffinity(0))} used), "
          f"{platform.processor() or platform.machine()}; python {platform.python_version()}, torch "
          f"{torch.__version__}; {time.strftime('%Y-%m-%d')}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.episodes:
            episodes = args.episodes
        else:
            start = time.perf_counter()
            episodes = record_sim_episodes(tmp, args.count, args.episode_seconds)
            print(f"recorded {len(episodes)} sim episodes of {args.episode_seconds:g} s in "
                  f"{time.perf_counter() - start:.1f} s")
        base = DataConfig().with_workspace(args.workspace)
        cache = tmp / "cache"
        start = time.perf_counter()
        dataset = PolicyDataset(episodes, cache, base)
        cold = time.perf_counter() - start
        frames = sum(dataset._file(i).meta["frames"] for i in range(len(dataset.episodes)))
        voxels = np.mean([dataset._file(i).meta["voxels_per_frame_mean"] for i in range(len(dataset.episodes))])
        start = time.perf_counter()
        PolicyDataset(episodes, cache, base)
        warm = time.perf_counter() - start
        size_mb = sum(f.stat().st_size for f in cache.glob("*.npc")) / 1e6
        print(f"\ncache: {len(dataset.episodes)} episodes, {frames} frames at {base.rate_hz:g} Hz, "
              f"{len(dataset)} samples, {voxels:.0f} voxels/frame, {size_mb:.1f} MB")
        print(f"{'metric':40s} {'value':>12s}")
        print(f"{'cold build (s)':40s} {cold:12.2f}")
        print(f"{'cold build per frame (ms)':40s} {1e3 * cold / frames:12.1f}")
        print(f"{'warm open, cache reused (s)':40s} {warm:12.3f}")

        print(f"\nloader from cache: batch {args.batch_size}, goal >= {GOAL_SAMPLES_PER_S} samples/s with "
              f"{args.workers} workers")
        print(f"{'setting':34s} {'workers':>7s} {'samples/s':>10s} {'ms/sample':>10s} {'CPU ms/sample':>14s} {'goal':>6s}")
        settings = [
            ("xyz, no augmentation (AdapTac)", base),
            ("xyz + SE(3) augmentation", dataclasses.replace(base, augmentation=AugmentationConfig(enabled=True))),
            ("xyz+rgb + SE(3) + colour jitter", dataclasses.replace(
                base, use_color=True, augmentation=AugmentationConfig(enabled=True, color_jitter_probability=0.2))),
        ]
        for name, config in settings:
            ds = PolicyDataset(episodes, cache, config)
            for workers in sorted({0, args.workers}):
                rate, cpu_ms = loader_rate(ds, workers, args.batch_size, args.seconds)
                verdict = ("ok" if rate >= GOAL_SAMPLES_PER_S else "MISS") if workers == args.workers else ""
                cpu = "n/a" if cpu_ms is None else f"{cpu_ms:.2f}"
                print(f"{name:34s} {workers:7d} {rate:10.0f} {1e3 / rate:10.2f} {cpu:>14s} {verdict:>6s}")
        if args.profile:
            profile_samples(PolicyDataset(episodes, cache, settings[-1][1]), args.profile, settings[-1][0])


def profile_samples(dataset, n: int, name: str, rows: int = 10) -> None:
    """Per-function CPU time (not wall time: the figure holds on a loaded machine) of ``n`` samples."""
    import cProfile
    import io
    import pstats

    for i in range(3):
        dataset[i]
    profiler = cProfile.Profile(time.process_time)
    started = time.process_time()
    profiler.enable()
    for i in range(n):
        dataset[i % len(dataset)]
    profiler.disable()
    total_ms = 1e3 * (time.process_time() - started) / n
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(rows)
    print(f"\nwhere an augmented sample's CPU time goes ({name}; {total_ms:.2f} ms per sample with the profiler):")
    print("\n".join(line for line in out.getvalue().splitlines() if line.strip())[-(rows + 2) * 120:])


if __name__ == "__main__":
    main()
