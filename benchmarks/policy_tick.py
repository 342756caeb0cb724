"""The 5 Hz control tick of ``run-policy --rig sim`` with asynchronous planning, full-size model, on CPU.

One command:
1. writes a full-size "Ours" checkpoint with random weights (configs/ours.yaml, the sim camera's workspace crop, no
   training step: the Trainer's initial weights saved as they are) into ``--work`` (cached: reused when present);
2. runs ``python -m adaptac_collect.cli run-policy --rig sim --pacing realtime`` on it as a subprocess (the real CLI,
   the real session runner, the real sim rig and recorder), then the same with ``--pacing lockstep`` as the anchor
   (sim time waits for every plan: the row shows plan time only, there is no wall-clock tick to measure);
3. prints a table: plan time median / p90, plans, late plans, starved ticks, tick period p1 / p50 / p99 and
   |p99 - 200 ms|, with PASS/FAIL for "tick p99 within 10 ms of 200 ms" and for "the plan took longer than one
   tick" (median plan time > 200 ms, so the tick really runs while a plan is in flight).

    python benchmarks/policy_tick.py                      # full size, 25 s rollouts
    python benchmarks/policy_tick.py --threads 1          # one torch thread (slower plans)
    python benchmarks/policy_tick.py --diffusion-steps 40 # DDIM steps of both heads instead of the config's 20
    python benchmarks/policy_tick.py --size tiny --duration 2 --json out.json   # smoke run (tests)

``--diffusion-steps`` is there to make planning slower in an honest way should a plan take less than one tick on a
fast machine: it changes the checkpoint's DDIM inference step count (the same network, more denoising steps); the
table says when it was used. No wall-clock figure is asserted by the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TICK_MS = 200.0  # 5 Hz
P99_TOLERANCE_MS = 10.0
CONFIGS = {"full": REPO / "configs" / "ours.yaml", "tiny": REPO / "configs" / "tiny_cpu.yaml"}


class _NoSamples:
    """What the Trainer needs of a dataset to write a checkpoint: a length, a normalizer, stats and a hand side.
    No sample is ever read (no training step is taken)."""

    def __init__(self, n: int, normalizer, hand_side: str = "right"):
        self.n, self.normalizer, self.hand_side = n, normalizer, hand_side
        self.stats = {"samples": n, "episodes": 0}

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        raise RuntimeError("the random-weight checkpoint takes no training step")


def checkpoint_overrides(size: str, diffusion_steps: int | None, out: Path) -> list[str]:
    values = ["data.dataset_root=null", "data.episodes=[unused.mcap]", "data.num_workers=0", "data.workspace=sim",
              "device=cpu", "batch_size=1", "steps=1", "epochs=null", "ema_enabled=true", f"output_dir={out}",
              "model.tactile_pretrained=null", "optimizer.tactile_lr=1e-3"]  # random weights: nothing to pretrain
    if diffusion_steps:
        values += [f"model.overrides.action_head.diffusion.inference_steps={diffusion_steps}",
                   f"model.overrides.force_head.diffusion.inference_steps={diffusion_steps}"]
    return values


def write_checkpoint(work: Path, size: str, diffusion_steps: int | None, log=print) -> Path:
    """-> the random-weight checkpoint of this size / step count (written once, then reused)."""
    tag = f"{size}" + (f"_ddim{diffusion_steps}" if diffusion_steps else "")
    out = work / f"checkpoint_{tag}"
    last = out / "checkpoints" / "last.pt"
    if last.is_file():
        log(f"checkpoint: {last} (cached)")
        return last
    from policy.data.normalize import ActionNormalizer
    from policy.data_config import NormalizationConfig
    from policy.training import Trainer, build_policy_config, load_train_config
    from policy.training.config import build_data_config
    from retarget.hand_model import LeapHandModel

    started = time.perf_counter()
    config = load_train_config(CONFIGS[size], checkpoint_overrides(size, diffusion_steps, out))
    data_config = build_data_config(config, build_policy_config(config, with_pretrained=False))
    hand = LeapHandModel("right")
    workspace_bounds = dataclasses.replace(data_config, normalization=NormalizationConfig("workspace"))
    normalizer = ActionNormalizer.from_config(workspace_bounds, hand.lower, hand.upper)
    trainer = Trainer(config, dataset=_NoSamples(config.batch_size, normalizer), quiet=True)
    try:
        trainer.save()
        params = sum(p.numel() for p in trainer.policy.parameters())
    finally:
        trainer.close()
    log(f"checkpoint: {last} written ({params / 1e6:.1f} M parameters, random weights, "
        f"{time.perf_counter() - started:.1f} s)")
    return last


def _stats(text: str | None) -> dict:
    """'median 1.0, p90 2.0, max 3.0' -> {'median': 1.0, ...}"""
    return {k: float(v) for k, v in re.findall(r"(\w+) (-?[\d.]+)", text or "")}


def run_policy(checkpoint: Path, work: Path, pacing: str, duration: float, threads: int, timeout: float) -> dict:
    from adaptac_collect.contract.reader import Episode

    episode, results = work / f"rollout_{pacing}.mcap", work / f"rollout_{pacing}.json"
    for stale in (episode, results):
        stale.unlink(missing_ok=True)
    command = [sys.executable, "-m", "adaptac_collect.cli", "run-policy", "--rig", "sim", "--pacing", pacing,
               "--checkpoint", str(checkpoint), "--duration", f"{duration:g}", "--output", str(episode),
               "--results", str(results), "--lift-check-cm", "0", "--quiet"]
    if threads:
        command += ["--threads", str(threads)]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    started = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise RuntimeError(f"run-policy --pacing {pacing} failed (exit {proc.returncode}):\n{' '.join(command)}\n"
                           f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    rollout = json.loads(results.read_text())["rollouts"][0]
    end = Episode(episode).end_record
    plan = _stats(end.get("policy_plan_ms"))
    row = {
        "pacing": rollout["pacing"],
        "plans": rollout["plans"],
        "late_plans": rollout["late_plans"],
        "starved_ticks": rollout["starved_ticks"],
        "actions_sent": rollout["actions_sent"],
        "plan_ms_median": rollout.get("plan_ms_median"),
        "plan_ms_p90": plan.get("p90"),
        "plan_ms_max": plan.get("max"),
        "real_time_factor": rollout.get("real_time_factor"),
        "wall_s": wall,
        "end_record": {k: v for k, v in end.items() if k.startswith(("policy_", "control_tick"))},
        "command": command,
        "stdout": proc.stdout.strip().splitlines()[-3:],
    }
    periods = rollout.get("tick_period_ms_p1_p50_p99")
    if periods:
        row["tick_period_ms_p1_p50_p99"] = periods
        row["tick_p99_error_ms"] = abs(periods[2] - TICK_MS)
        row["tick_p99_within_10ms"] = row["tick_p99_error_ms"] <= P99_TOLERANCE_MS
    if row["plan_ms_median"] is not None:
        row["plan_longer_than_tick"] = row["plan_ms_median"] > TICK_MS
    return row


def _f(value, digits=1) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def table(rows: list[dict], slowdown: str) -> str:
    lines = ["| pacing | plan ms median / p90 | plans | late plans | starved ticks | tick period ms p1 / p50 / p99 "
             "| abs(p99 - 200) ms | p99 within 10 ms of 200 | plan > one tick (200 ms) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        periods = r.get("tick_period_ms_p1_p50_p99")
        tick = " / ".join(_f(p) for p in periods) if periods else "— (sim time)"
        within = ("PASS" if r["tick_p99_within_10ms"] else "FAIL") if periods else "—"
        longer = {True: "yes", False: "NO", None: "—"}[r.get("plan_longer_than_tick")]
        lines.append(f"| {r['pacing']} | {_f(r['plan_ms_median'])} / {_f(r['plan_ms_p90'])} | {r['plans']} | "
                     f"{r['late_plans']} | {r['starved_ticks']} | {tick} | {_f(r.get('tick_p99_error_ms'))} | "
                     f"{within} | {longer} |")
    lines.append(f"\nplanning slowed by: {slowdown}")
    return "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        cpu = next((l.split(":", 1)[1].strip() for l in out.splitlines() if l.startswith("Model name")), cpu)
    except OSError:
        pass
    return f"{os.cpu_count()} CPUs ({cpu}), no GPU"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default=str(REPO / "runs" / "bench_policy_tick"),
                   help="work folder (the checkpoint is cached here; the rollouts' episodes go here)")
    p.add_argument("--size", choices=("full", "tiny"), default="full", help="full: configs/ours.yaml; tiny: "
                   "configs/tiny_cpu.yaml (smoke run)")
    p.add_argument("--duration", type=float, default=25.0, help="seconds per rollout")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads of run-policy (0: torch's default)")
    p.add_argument("--diffusion-steps", dest="diffusion_steps", type=int, default=None,
                   help="DDIM inference steps of both diffusion heads instead of the config's (makes plans slower)")
    p.add_argument("--no-lockstep", dest="lockstep", action="store_false", help="skip the lockstep anchor row")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run-policy subprocess")
    p.add_argument("--json", help="also write the figures to this JSON file")
    args = p.parse_args(argv)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = write_checkpoint(work, args.size, args.diffusion_steps)
    load = os.getloadavg()[0]
    rows = [run_policy(checkpoint, work, "realtime", args.duration, args.threads, args.timeout)]
    if args.lockstep:
        rows.append(run_policy(checkpoint, work, "lockstep", args.duration, args.threads, args.timeout))
    slowdown = ", ".join(filter(None, [f"--threads {args.threads}" if args.threads else "",
                                       f"DDIM {args.diffusion_steps} steps per head (config: 20)"
                                       if args.diffusion_steps else ""])) or "nothing (config as is)"
    print(f"\n{args.size} config, random weights, {args.duration:g} s rollouts, {machine()}, "
          f"load {load:.2f} -> {os.getloadavg()[0]:.2f}\n")
    print(table(rows, slowdown))
    real = rows[0]
    if "tick_p99_within_10ms" in real:
        print(f"tick p99 within {P99_TOLERANCE_MS:g} ms of {TICK_MS:g} ms: "
              f"{'PASS' if real['tick_p99_within_10ms'] else 'FAIL'}; plan longer than one tick: "
              f"{'PASS' if real.get('plan_longer_than_tick') else 'FAIL'}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"size": args.size, "duration_s": args.duration,
                                               "threads": args.threads, "diffusion_steps": args.diffusion_steps,
                                               "slowdown": slowdown, "machine": machine(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
