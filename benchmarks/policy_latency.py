"""Latency and memory of the AdapTac policy networks on CPU (batch 1, inference).

Measures, on a synthetic tabletop cloud of exactly ``--voxels`` 5 mm voxels (table plane + box surfaces, the
structure of a cropped RGB-D cloud):
- the sparse encoder (ResNet14, kernel maps included: a fresh coordinate manager per call, as at run time),
- the visual readout (encoder + tokens + transformer),
- one full ``predict_action`` call (vision, tactile GAT, 20-step DDIM future-force head, fusion, 20-step DDIM
  action head) = the per-step latency of the 5 Hz control loop,
- each part of it, the same step with the oneDNN fast paths off (PyTorch's stock CPU kernels; the anchor, as a
  ratio), and the process's peak resident memory.

    python benchmarks/policy_latency.py            # full-size AdapTac ("ours"), 20k voxels
    python benchmarks/policy_latency.py --quick    # tiny config, a few repeats (smoke run)

Timings on a shared machine vary with load; the script prints the load average before and after and reports the
median and the minimum over repeats.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policy import VARIANTS, policy_config  # noqa: E402
from policy.models import AdapTacPolicy, collate  # noqa: E402
from policy.models.batch import cloud_of  # noqa: E402
from policy.sparse import SPARSE_BACKENDS, fast_ops, voxelize  # noqa: E402

VOXEL_SIZE_M = 0.005  # AdapTac's voxel size
WORKSPACE_M = (0.65, 0.5, 0.5)  # AdapTac's camera-frame crop extent
TABLE_HEIGHT_M = 0.45
BOXES = 6
SURFACE_POINTS_PER_VOXEL = 6  # oversampling so every surface voxel is hit
STEP_GOAL_MS = 150.0  # issue 5: one control step on CPU (the 5 Hz loop has 200 ms)
STOCK_ROW = "predict_action, fast paths off (stock kernels)"


@dataclass
class Timing:
    median_ms: float
    min_ms: float
    p90_ms: float

    def row(self, name: str) -> str:
        return f"| {name} | {self.median_ms:.1f} | {self.min_ms:.1f} | {self.p90_ms:.1f} |"


def synthetic_cloud(voxels: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Exactly ``voxels`` unique 5 mm voxels of a table plane with boxes on it; features = voxel-mean xyz."""
    g = torch.Generator().manual_seed(seed)
    extent = torch.tensor(WORKSPACE_M)
    plane_cells = WORKSPACE_M[0] * WORKSPACE_M[1] / VOXEL_SIZE_M**2
    n_plane = int(plane_cells * SURFACE_POINTS_PER_VOXEL)
    parts = [torch.cat([torch.rand(n_plane, 2, generator=g) * extent[:2], torch.full((n_plane, 1), TABLE_HEIGHT_M)], 1)]
    while True:
        for _ in range(BOXES):
            size = torch.rand(3, generator=g) * 0.12 + 0.04
            corner = torch.rand(3, generator=g) * (extent - size)
            corner[2] = TABLE_HEIGHT_M - size[2]
            area = 2 * float(size[0] * size[1] + size[1] * size[2] + size[0] * size[2])
            n = int(area / VOXEL_SIZE_M**2 * SURFACE_POINTS_PER_VOXEL)
            p = torch.rand(n, 3, generator=g) * size
            face = torch.randint(0, 3, (n,), generator=g)
            side = torch.randint(0, 2, (n,), generator=g).float()
            p[torch.arange(n), face] = side * size[face]
            parts.append(p + corner)
        v = voxelize(torch.cat(parts), None, VOXEL_SIZE_M)
        if len(v.coords) >= voxels:
            keep = torch.randperm(len(v.coords), generator=g)[:voxels].sort().values
            return v.coords[keep], v.feats[keep]


def measure(fn, repeats: int, warmup: int) -> Timing:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    samples.sort()
    return Timing(statistics.median(samples), samples[0], samples[min(len(samples) - 1, int(0.9 * len(samples)))])


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny model config and few repeats (smoke run)")
    parser.add_argument("--variant", default="ours", choices=sorted(VARIANTS), help="policy variant (default: ours)")
    parser.add_argument("--voxels", type=int, default=20_000, help="voxels in the cloud (default: 20000)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (default: 15, quick: 3)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--sparse-backend", default="plain", choices=SPARSE_BACKENDS, help="sparse convolution backend (default: plain)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = args.repeats or (3 if args.quick else 15)
    warmup = 1 if args.quick else 3
    cfg = policy_config(args.variant, size="tiny" if args.quick else "full")
    vision = cfg.vision
    cfg = dataclasses.replace(
        cfg,
        vision=dataclasses.replace(vision, encoder=dataclasses.replace(vision.encoder, backend=args.sparse_backend)),
    )
    torch.manual_seed(0)
    rss_before_model = peak_rss_mib()
    model = AdapTacPolicy(cfg).eval()
    coords, feats = synthetic_cloud(args.voxels)
    g = torch.Generator().manual_seed(1)
    obs = collate(
        [
            dict(
                cloud_coords=coords,
                cloud_feats=feats,
                tactile=torch.randn(120, 12, generator=g),
                obs_net_force=torch.randn(3, generator=g),
            )
        ]
    )
    load_before = os.getloadavg()[0]
    results: dict[str, Timing] = {}
    with torch.inference_mode():
        results["sparse encoder (ResNet14)"] = measure(lambda: model.vision.backbone(cloud_of(obs)), repeats, warmup)
        results["visual readout (encoder + transformer)"] = measure(
            lambda: model.vision(cloud_of(obs)), repeats, warmup
        )
        visual, tactile = model.encode(obs)
        if model.tactile is not None:
            results["tactile GAT + reducer"] = measure(lambda: model.tactile(obs["tactile"]), repeats, warmup)
        if model.force_head is not None:
            force_cond = torch.cat([visual, tactile], -1)[:, None]
            results["future-force head, 20 DDIM steps"] = measure(
                lambda: model.force_head.sample(force_cond), repeats, warmup
            )
        condition = torch.randn(1, cfg.condition_dim)
        results["action U-Net head, 20 DDIM steps"] = measure(
            lambda: model.action_head.sample(condition), repeats, warmup
        )
        results["predict_action (full step)"] = measure(lambda: model.predict_action(obs), repeats, warmup)
        with fast_ops.disabled():  # the anchor: the same model on PyTorch's stock CPU kernels
            results[STOCK_ROW] = measure(lambda: model.predict_action(obs), repeats, warmup)
        encoded = model.vision.backbone(cloud_of(obs))
    load_after = os.getloadavg()[0]
    params = sum(p.numel() for p in model.parameters())
    report = {
        "variant": args.variant,
        "sparse_backend": args.sparse_backend,
        "size": "tiny" if args.quick else "full",
        "voxels": len(coords),
        "stride32_tokens": len(encoded),
        "parameters_M": params / 1e6,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average_before_after": [load_before, load_after],
        "peak_rss_MiB": peak_rss_mib(),
        "peak_rss_before_model_MiB": rss_before_model,
        "timings_ms": {k: vars(v) for k, v in results.items()},
    }
    print(
        f"AdapTac policy latency: variant={args.variant} size={report['size']} voxels={report['voxels']} "
        f"tokens={report['stride32_tokens']} backend={args.sparse_backend} params={params / 1e6:.1f}M torch={torch.__version__} "
        f"threads={report['threads']} cpus={report['cpus']} load={load_before:.2f}->{load_after:.2f}"
    )
    print("| part | median ms | min ms | p90 ms |\n|---|---|---|---|")
    for name, timing in results.items():
        print(timing.row(name))
    step, stock = results["predict_action (full step)"].median_ms, results[STOCK_ROW].median_ms
    report["step_vs_stock_kernels"] = step / stock
    print(
        f"one control step {step:.1f} ms = {step / stock:.2f}x the stock kernels' {stock:.1f} ms; "
        + (
            f"goal <= {STEP_GOAL_MS:.0f} ms: {'met' if step <= STEP_GOAL_MS else 'missed'}"
            if report["size"] == "full"
            else f"(the {STEP_GOAL_MS:.0f} ms goal is for the full size)"
        )
    )
    print(f"peak RSS {report['peak_rss_MiB']:.0f} MiB (before building the model: {rss_before_model:.0f} MiB)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
