"""Success of the sim tasks' scripted experts, and of doing nothing and of an open hand, over N seeds.

    python benchmarks/sim_experts.py                 # 30 seeds per task (the issue's bar: expert >= 90 %)
    python benchmarks/sim_experts.py --seeds 5 --tasks flip
    python benchmarks/sim_experts.py --fumble-probability 1 --modes expert   # every first attempt fumbled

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
from adaptac_collect.sim.tasks.rollout import MODES, drive, scripted_rollout  # noqa: E402
from policy.evaluate import wilson_interval  # noqa: E402

PASS_RATE = 0.9  # the bar for each expert
# the alternative camera for Flip, behind and above the robot (position, look-at): it hides less of the sponge
OVER_THE_SHOULDER_CAMERA = ((0.02, -0.22, 0.62), (0.52, 0.0, 0.02))


def measure(task: str, mode: str, seeds: range, fumble_probability: float = 0.0) -> dict:
    wins, steps, attempts, failures = 0, [], [], []
    started = time.perf_counter()
    for seed in seeds:
        config = TaskConfig(name=task, expert_fumble_probability=fumble_probability)
        outcome, _, tries = scripted_rollout(config, seed, mode)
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
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES),
                        help="controllers to run (default all: expert, nothing, open_hand)")
    parser.add_argument("--fumble-probability", type=float, default=0.0,
                        help="task.expert_fumble_probability: the share of first attempts fumbled (the expert then "
                             "recovers); 0 = the demonstrations as recorded for the paper tables")
    parser.add_argument("--occlusion-seeds", type=int, default=5,
                        help="flip episodes rendered to measure how much of the sponge the hand hides (0: skip)")
    args = parser.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    rows = ([measure(task, mode, seeds, args.fumble_probability) for task in args.tasks for mode in args.modes]
            if args.seeds > 0 else [])
    print(f"expert_fumble_probability {args.fumble_probability:g}")
    print("| task | controller | success | 95 % Wilson | mean steps to success | mean attempts | s / episode |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        print(f"| {r['task']} | {r['mode']} | {r['successes']}/{r['episodes']} = {100 * r['rate']:.0f} % | "
              f"{100 * r['wilson95'][0]:.0f}-{100 * r['wilson95'][1]:.0f} % | {steps} | {r['mean_attempts']:.2f} | "
              f"{r['wall_s_per_episode']:.2f} |")
    extra = {}
    if args.occlusion_seeds and "flip" in args.tasks:
        occluded = sponge_visibility(range(args.occlusion_seeds))
        shoulder = sponge_visibility(range(args.occlusion_seeds), camera=OVER_THE_SHOULDER_CAMERA)
        for stage in occluded:
            print(f"flip, {stage} stage, hand on the sponge: {100 * occluded[stage]:.0f} % of the sponge visible from "
                  f"the task's camera, {100 * shoulder[stage]:.0f} % from an over-the-shoulder camera "
                  f"({args.occlusion_seeds} seeds; against the same views without the hand)")
        extra = {"flip_visible_fraction": occluded, "over_the_shoulder_visible_fraction": shoulder}
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, **extra}, indent=2))
    ok = all(r["rate"] >= PASS_RATE for r in rows if r["mode"] == "expert") and \
        all(r["successes"] == 0 for r in rows if r["mode"] != "expert")
    bars = ([f"expert >= {100 * PASS_RATE:.0f} %"] if "expert" in args.modes else []) + \
        ([f"{' and '.join(m.replace('_', ' ') for m in args.modes if m != 'expert')} 0 %"]
         if set(args.modes) - {"expert"} else [])
    print("PASS" if ok else "FAIL", f"({', '.join(bars)})")
    return 0 if ok else 1



def sponge_visibility(seeds: range, camera: tuple | None = None, size=(160, 120)) -> dict[str, float]:
    """Flip: per stage (contact, manipulate while the hand touches the sponge), the fraction of the sponge's pixels
    (its colour) the camera sees, against the same view rendered with the hand made invisible; `camera` = (position, look_at) instead of the task's
    over-the-shoulder camera."""
    import dataclasses as dc

    import mujoco
    import numpy as np

    from adaptac_collect.sim import SimRig, SimRigConfig
    from adaptac_collect.sim.tasks import make_task

    task = make_task("flip")
    fractions: dict[str, list[float]] = {"contact": [], "manipulate": []}
    for seed in seeds:
        config = task.rig_config(SimRigConfig(camera_enabled=False, image_width=size[0], image_height=size[1]),
                                 seed)
        if camera is not None:
            config = dc.replace(config, camera_position=camera[0], camera_look_at=camera[1])
        colour = np.array(config.objects[0].rgba[:3]) * 255
        with SimRig(config) as rig:
            rig.use_lockstep()
            renderer = mujoco.Renderer(rig.model, size[1], size[0])
            hand_geoms = np.flatnonzero(np.isin(rig.model.geom_bodyid, rig.index.hand_bodies))
            rgba = rig.model.geom_rgba[hand_geoms].copy()

            def sponge_pixels(hide_hand: bool) -> int:
                rig.model.geom_rgba[hand_geoms, 3] = 0.0 if hide_hand else rgba[:, 3]
                renderer.update_scene(rig.data, camera=config.camera_name)
                image = renderer.render().astype(float)
                rig.model.geom_rgba[hand_geoms] = rgba
                return int((np.abs(image - colour).max(axis=2) < 40).sum())

            monitor, expert = task.monitor(rig), task.expert(rig, seed)
            seen = {stage: [] for stage in fractions}

            def look():
                if monitor.stage in seen and rig.hand_touches(task.object_name):
                    seen[monitor.stage].append(sponge_pixels(False) / max(sponge_pixels(True), 1))

            drive(rig, expert, monitor, 0.0, lambda: monitor.done, on_tick=look, tick_s=0.1)
            renderer.close()
        for stage, values in seen.items():
            if values:
                fractions[stage].append(float(np.mean(values)))
    return {stage: float(np.mean(v)) if v else float("nan") for stage, v in fractions.items()}


if __name__ == "__main__":
    sys.exit(main())
