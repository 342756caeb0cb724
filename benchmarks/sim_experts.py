"""Success of the sim tasks' scripted experts, and of doing nothing and of an open hand, over N seeds.

    python benchmarks/sim_experts.py                 # 30 seeds per task (the issue's bar: expert >= 90 %)
    python benchmarks/sim_experts.py --seeds 5 --tasks flip

In-process, lockstep, no camera (the check needs no pixels): `adaptac_collect.sim.tasks.rollout.scripted_rollout`.
Prints a markdown table: success with its 95 % Wilson interval, mean steps to success (5 Hz), mean expert attempts
(re-tries after a slip or a fall), wall seconds per episode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from adaptac_collect.sim.tasks import PAPER_TASKS, TaskConfig  # noqa: E402
from adaptac_collect.sim.tasks.rollout import MODES, scripted_rollout  # noqa: E402
from policy.evaluate import wilson_interval  # noqa: E402

PASS_RATE = 0.9  # the bar for each expert


def measure(task: str, mode: str, seeds: range) -> dict:
    wins, steps, attempts, failures = 0, [], [], []
    started = time.perf_counter()
    for seed in seeds:
        outcome, _, tries = scripted_rollout(TaskConfig(name=task), seed, mode)
        wins += outcome.success
        attempts.append(tries)
        if outcome.success:
            steps.append(outcome.steps)
        else:
            failures.append({"seed": seed, "detail": outcome.detail})
    low, high = wilson_interval(wins, len(seeds))
    return {"task": task, "mode": mode, "episodes": len(seeds), "successes": wins, "rate": wins / len(seeds),
            "wilson95": [low, high], "mean_steps": sum(steps) / len(steps) if steps else None,
            "mean_attempts": sum(attempts) / len(attempts), "wall_s_per_episode": (time.perf_counter() - started)
            / len(seeds), "failures": failures}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    rows = [measure(task, mode, seeds) for task in args.tasks for mode in MODES]
    print("| task | controller | success | 95 % Wilson | mean steps to success | mean attempts | s / episode |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        print(f"| {r['task']} | {r['mode']} | {r['successes']}/{r['episodes']} = {100 * r['rate']:.0f} % | "
              f"{100 * r['wilson95'][0]:.0f}-{100 * r['wilson95'][1]:.0f} % | {steps} | {r['mean_attempts']:.2f} | "
              f"{r['wall_s_per_episode']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    ok = all(r["rate"] >= PASS_RATE for r in rows if r["mode"] == "expert") and \
        all(r["successes"] == 0 for r in rows if r["mode"] != "expert")
    print("PASS" if ok else "FAIL", f"(expert >= {100 * PASS_RATE:.0f} %, nothing and open hand 0 %)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
