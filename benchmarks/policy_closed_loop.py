"""Closed-loop task success on the simulated rig: scripted demonstrations -> a tiny AdapTac trained on them ->
rollouts on unseen object placements, judged by the sim rig's lift check (``adaptac_collect.sim.task_check``).

Everything runs through the CLI, as a user would: ``record --rig sim`` for each demonstration (sim seed k, object xy
jitter ``--jitter-cm``), ``adaptac-train --config configs/tiny_cpu.yaml`` for ``--steps`` steps, then ``run-policy
--rig sim --rollouts N`` on seeds the demonstrations never saw. The anchor, on the same unseen seeds and the same
rollout length: the scripted demonstrator itself (in-process, lockstep), as a ratio.

    python benchmarks/policy_closed_loop.py                         # 8 demos, 3000 steps, 10 rollouts, 2 cm jitter
    python benchmarks/policy_closed_loop.py --jitter-cm 0           # the demonstrations' own placement
    python benchmarks/policy_closed_loop.py --demos 4 --steps 1000 --rollouts 3   # quicker
    python benchmarks/policy_closed_loop.py --tactile-pretrained auto               # one arm only

The policy is trained twice on the same demonstrations, with the tactile pretraining step of the recipe
(``model.tactile_pretrained: auto``, configs/tiny_cpu.yaml's default) and without it (a random tactile encoder), and
both are evaluated on the same unseen seeds.

The demonstrations end when the lift does (``--demo-seconds`` 5.2 = reach, descend, close, lift of the scripted
operator's 8 s cycle): AdapTac conditions on the current frame only, and a full cycle starts and ends at the same
home pose with opposite motions, which a memoryless policy cannot tell apart.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from adaptac_collect.sim import ScriptedOperator, SimRig, SimRigConfig  # noqa: E402
from adaptac_collect.sim.task_check import LiftCheckConfig, LiftMonitor  # noqa: E402

CONFIG = REPO / "configs" / "tiny_cpu.yaml"
EVAL_SEED_OFFSET = 1000  # evaluation seeds start here: placements no demonstration saw
DEMONSTRATOR_STEP_S = 0.02


def cli(*args: str, timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"`{' '.join(args[:3])} ...` failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return proc


def sim_overrides(seed: int, jitter_m: float) -> list[str]:
    return ["--set", f"sim.seed={seed}", "--set", f"sim.object_position_jitter_m={jitter_m}"]


def demonstrator(seeds: range, jitter_m: float, seconds: float, check: LiftCheckConfig) -> list[dict]:
    """The scripted operator's own lift-check results on ``seeds`` (lockstep, no camera)."""
    results = []
    for seed in seeds:
        config = SimRigConfig(camera_enabled=False, seed=seed, object_position_jitter_m=jitter_m)
        with SimRig(config) as rig:
            operator, monitor = ScriptedOperator(config), LiftMonitor(rig, check)
            monitor.start(thread=False)
            t = 0.0
            while t < seconds:
                pose, q = operator.target(t)
                rig.arm.command_tcp(pose)
                rig.hand.command(q)
                rig.advance(DEMONSTRATOR_STEP_S)
                monitor.sample()
                t += DEMONSTRATOR_STEP_S
            lift = monitor.stop()
        results.append({"success": lift.success, "max_lift_m": lift.max_lift_m})
    return results


def row(name: str, results: list[dict]) -> tuple[str, float]:
    wins = sum(r["success"] for r in results)
    rate = wins / len(results)
    lift_cm = 100 * sum(r["max_lift_m"] for r in results) / len(results)
    return f"| {name} | {len(results)} | {wins} | {100 * rate:.0f} % | {lift_cm:.1f} |", rate


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=int, default=8, help="scripted demonstrations (sim seeds 0..N-1)")
    parser.add_argument("--demo-seconds", type=float, default=5.2, help="length of each demonstration")
    parser.add_argument("--steps", type=int, default=3000, help="training steps of the tiny config")
    parser.add_argument("--rollouts", type=int, default=10, help="evaluation rollouts (unseen seeds)")
    parser.add_argument("--rollout-seconds", type=float, default=6.0)
    parser.add_argument("--jitter-cm", type=float, default=2.0, help="uniform xy jitter of the object (cm)")
    parser.add_argument("--tactile-pretrained", dest="pretrained", choices=("both", "auto", "null"), default="both",
                        help="train with the tactile pretraining step (auto), without it (null), or both arms")
    parser.add_argument("--workdir", type=Path, default=None, help="keep episodes and the run here (default: temp)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    jitter_m = args.jitter_cm / 100
    check = LiftCheckConfig()
    with tempfile.TemporaryDirectory(prefix="adaptac_closed_loop_") as tmp:
        work = args.workdir or Path(tmp)
        demos = work / "demos"
        started = time.perf_counter()
        paths = []
        for k in range(args.demos):
            path = demos / f"demo_{k:03d}.mcap"
            cli("adaptac_collect.cli", "record", "--rig", "sim", "--duration", str(args.demo_seconds), "--output",
                str(path), "--quiet", *sim_overrides(k, jitter_m), timeout=300)
            paths.append(path)
        record_s = time.perf_counter() - started
        arms = ["auto", "null"] if args.pretrained == "both" else [args.pretrained]
        train_s, rollout_s, policy_results = {}, {}, {}
        for arm in arms:
            started = time.perf_counter()
            run_dir = work / f"run_pretrained_{arm}"
            cli("policy.train", "--config", str(CONFIG), "data.dataset_root=null",
                f"data.episodes=[{', '.join(map(str, paths))}]", f"data.cache_dir={work / 'cache'}",
                f"output_dir={run_dir}", f"steps={args.steps}", f"model.tactile_pretrained={arm}", "--quiet",
                timeout=6 * 3600)
            train_s[arm] = time.perf_counter() - started
            started = time.perf_counter()
            results_file = work / f"rollouts_{arm}.json"
            cli("adaptac_collect.cli", "run-policy", "--rig", "sim", "--checkpoint",
                str(run_dir / "checkpoints" / "last.pt"), "--duration", str(args.rollout_seconds), "--output",
                str(work / f"rollouts_{arm}" / "rollout.mcap"), "--rollouts", str(args.rollouts), "--results",
                str(results_file), "--quiet", *sim_overrides(EVAL_SEED_OFFSET, jitter_m), timeout=3600)
            rollout_s[arm] = time.perf_counter() - started
            policy_results[arm] = json.loads(results_file.read_text())["rollouts"]
    seeds = range(EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + args.rollouts)
    anchor_results = demonstrator(seeds, jitter_m, args.rollout_seconds, check)
    print(
        f"closed loop on the sim rig: {args.demos} demos of {args.demo_seconds:g} s (seeds 0-{args.demos - 1}), tiny "
        f"AdapTac {args.steps} steps, {args.rollouts} rollouts of {args.rollout_seconds:g} s on seeds {seeds.start}-"
        f"{seeds.stop - 1}, object jitter {args.jitter_cm:g} cm; success = lift >= "
        f"{100 * check.lift_threshold_m:g} cm for >= {check.hold_s:g} s"
    )
    print(f"machine: {os.cpu_count()} cores, {platform.machine()}, python {platform.python_version()}, load "
          f"{os.getloadavg()[0]:.1f}; record {record_s:.0f} s, train {sum(train_s.values()):.0f} s, rollouts "
          f"{sum(rollout_s.values()):.0f} s")
    print("| controller | rollouts | successes | success rate | mean highest lift (cm) |\n|---|---|---|---|---|")
    anchor_line, anchor_rate = row("scripted demonstrator (anchor)", anchor_results)
    print(anchor_line)
    rates = {}
    for arm, results in policy_results.items():
        label = "with tactile pretraining" if arm == "auto" else "random tactile encoder"
        line, rates[arm] = row(f"tiny AdapTac, {label}", results)
        print(line)
    ratios = {arm: rate / anchor_rate if anchor_rate else float("nan") for arm, rate in rates.items()}
    for arm, ratio in ratios.items():
        print(f"policy (tactile_pretrained={arm}) / demonstrator success rate = {ratio:.2f}")
    report = {
        "demos": args.demos, "steps": args.steps, "rollouts": args.rollouts, "jitter_cm": args.jitter_cm,
        "policy": policy_results, "demonstrator": anchor_results, "policy_success_rate": rates,
        "demonstrator_success_rate": anchor_rate, "ratio": ratios,
        "seconds": {"record": record_s, "train": train_s, "rollouts": rollout_s},
    }
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
