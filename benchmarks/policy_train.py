"""AdapTac training throughput: one optimizer step (forward, backward, clipping, AdamW, EMA) per model size and voxel
size, and the training loader (keyed sampler + cache) in samples/s, on real sim-rig episodes.

    python benchmarks/policy_train.py                          # records 2 sim episodes of 6 s, then measures
    python benchmarks/policy_train.py --episodes a.mcap b.mcap --sizes tiny --steps 20
    python benchmarks/policy_train.py --device cuda --sizes full --batch-size 16

Each row times ``Trainer.train_step`` (exactly what ``adaptac-train`` runs) on batches from the trainer's own
loader, after ``--warmup`` untimed steps: median and p90 ms per step, samples/s. The loader rows time the trainer's
DataLoader (``ResumableDistributedSampler`` over ``KeyedDataset``, collate included) alone. The process is pinned to
``--cores`` CPUs. The machine may be shared: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch

from policy.training import Trainer, load_train_config

CONFIG = REPO / "configs" / "tiny_cpu.yaml"
# (size, voxel size m): tiny at the tiny config's 2 cm; full at the paper's 5 mm and at 1 cm.
DEFAULT_CASES = (("tiny", 0.02), ("tiny", 0.005), ("full", 0.01), ("full", 0.005))


def record_sim_episodes(out: Path, count: int, seconds: float) -> list[Path]:
    paths = [out / f"bench_{k}.mcap" for k in range(count)]
    procs = [subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                               str(seconds), "--output", str(p), "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL,
                              env={**os.environ, "MUJOCO_GL": "egl"}) for p in paths]
    for proc in procs:
        if proc.wait() != 0:
            raise SystemExit("recording a sim episode failed; run `adaptac-collect record --rig sim` to see why")
    return paths


def trainer_for(episodes, cache: Path, out: Path, size: str, voxel: float, batch: int, device: str,
                workers: int, augment: bool = False) -> Trainer:
    overrides = [
        "data.dataset_root=null", f"data.episodes=[{', '.join(map(str, episodes))}]", f"data.cache_dir={cache}",
        f"output_dir={out}", f"model.size={size}", f"data.config.voxel_size_m={voxel}", f"batch_size={batch}",
        f"device={device}", f"data.num_workers={workers}", "steps=1000000", f"data.config.augmentation.enabled={str(augment).lower()}",
        "model.tactile_pretrained=null",  # the step time is measured, not what the encoder starts from
    ]
    if size == "full":  # the paper rows' head (epsilon prediction) and recipe
        overrides += ["model.overrides={}", "optimizer.betas=[0.95, 0.999]"]
    return Trainer(load_train_config(CONFIG, overrides), quiet=True)


def time_steps(trainer: Trainer, warmup: int, steps: int) -> list[float]:
    times = []
    trainer.sampler.set_position(0, 0)
    while len(times) < warmup + steps:
        for batch in trainer.loader:
            started = time.perf_counter()
            trainer.train_step(batch)
            trainer.step += 1
            times.append(time.perf_counter() - started)
            if len(times) >= warmup + steps:
                break
        trainer.sampler.set_position(trainer.sampler.epoch + 1, 0)
    return times[warmup:]


def loader_rate(trainer: Trainer, seconds: float) -> float:
    n, epoch, start = 0, 0, None
    while True:
        trainer.sampler.set_position(epoch, 0)
        for batch in trainer.loader:
            if start is None:  # first batch: worker start-up and page cache are not the steady state
                start = time.perf_counter()
                continue
            n += batch["batch_size"]
            if time.perf_counter() - start >= seconds:
                return n / (time.perf_counter() - start)
        epoch += 1


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", nargs="*", type=Path, help="existing episodes (default: record sim ones)")
    parser.add_argument("--count", type=int, default=2)
    parser.add_argument("--episode-seconds", type=float, default=6.0)
    parser.add_argument("--sizes", nargs="*", default=None, help="restrict to these model sizes (tiny, full)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per case")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=5.0, help="per loader measurement")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--cores", type=int, default=2, help="pin the process to this many CPUs")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity") and args.device == "cpu":
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: args.cores])
        torch.set_num_threads(args.cores)
    print(f"machine: {os.cpu_count()} cores ({len(os.sched_getaffinity(0))} used), "
          f"{platform.processor() or platform.machine()}; python {platform.python_version()}, torch "
          f"{torch.__version__}; device {args.device}; load average {os.getloadavg()[0]:.2f}; "
          f"{time.strftime('%Y-%m-%d')}")
    report = {"steps": [], "loader": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episodes = args.episodes or record_sim_episodes(tmp, args.count, args.episode_seconds)
        cases = [c for c in DEFAULT_CASES if args.sizes is None or c[0] in args.sizes]
        print(f"\ntraining step (variant ours, batch {args.batch_size}, {args.steps} timed steps after "
              f"{args.warmup} warm-up)")
        print("| size | voxel | params (M) | voxels/sample | median ms/step | p90 ms | samples/s |")
        print("|---|---|---|---|---|---|---|")
        for size, voxel in cases:
            trainer = trainer_for(episodes, tmp / "cache", tmp / f"run_{size}_{voxel}", size, voxel,
                                  args.batch_size, args.device, workers=0)
            voxels = np.mean([len(trainer.dataset[i]["cloud_coords"]) for i in range(0, len(trainer.dataset), 5)])
            params = sum(p.numel() for p in trainer.params) / 1e6
            times = np.array(time_steps(trainer, args.warmup, args.steps)) * 1e3
            median, p90 = float(np.median(times)), float(np.percentile(times, 90))
            report["steps"].append({"size": size, "voxel_m": voxel, "params_M": params, "voxels": float(voxels),
                                    "median_ms": median, "p90_ms": p90})
            print(f"| {size} | {voxel * 1e3:g} mm | {params:.2f} | {voxels:.0f} | {median:.0f} | {p90:.0f} | "
                  f"{args.batch_size / median * 1e3:.1f} |", flush=True)
            trainer.close()
        print(f"\ntraining loader from the cache (batch 16, keyed sampler, collate; {args.seconds:g} s each)")
        print("| voxel | augmentation | workers | samples/s |")
        print("|---|---|---|---|")
        for voxel in sorted({v for _, v in cases}, reverse=True):
            for augment in (False, True):
                for workers in (0, 2):
                    trainer = trainer_for(episodes, tmp / "cache", tmp / "loader", "tiny", voxel, 16, "cpu",
                                          workers, augment)
                    rate = loader_rate(trainer, args.seconds)
                    report["loader"].append({"voxel_m": voxel, "augment": augment, "workers": workers,
                                             "samples_per_s": rate})
                    print(f"| {voxel * 1e3:g} mm | {'SE(3)' if augment else 'off'} | {workers} | {rate:.0f} |",
                          flush=True)
                    del trainer
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS {peak:.0f} MiB; load average now {os.getloadavg()[0]:.2f}")
    return report


if __name__ == "__main__":
    main()
