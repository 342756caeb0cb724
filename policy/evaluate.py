"""``adaptac-collect eval``: a trained policy's closed-loop evaluation on a sim task, as the paper's tables count it.

    adaptac-collect eval --task flip --checkpoint runs/ours/checkpoints/last.pt --trials 10 --seed 100000 --out eval/

Each trial is one rollout on the sim rig (lockstep, the policy at 5 Hz) on the task's scene placed from seed
``--seed + trial``: choose seeds no demonstration used (``record`` places episode k from ``sim.seed + k``, 0 by
default; the default here, 100000, is far from those). The task check (which the policy never sees) ends a trial on
success or at the task's step limit (300 steps). Every rollout is recorded as an episode (with ``/policy/attention``
for the force-guided fusion variants) under ``--out``/episodes, its result goes to ``--out``/trials/trial_NNN.json,
and ``--out``/eval.json holds the success rate with its 95 % Wilson interval and the AEL (average episode length in
policy steps, a failed trial counting the step limit), the paper's metrics.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from adaptac_collect.cli.common import add_set_argument

DEFAULT_EVAL_SEED = 100_000  # far from the demonstrations' seeds (record: sim.seed + episode index, from 0)
WILSON_Z = 1.959963984540054  # two-sided 95 %
# lockstep trials end on the task check; the session's duration only has to exceed the step limit
DURATION_MARGIN_S = 1.0


def wilson_interval(successes: int, trials: int, z: float = WILSON_Z) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if trials <= 0:
        raise ValueError("the Wilson interval needs at least one trial")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in 0..{trials}, got {successes}")
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def average_episode_length(trials: list[dict], max_steps: int) -> float:
    """AEL: mean steps over all trials, a failed trial counting `max_steps`."""
    return sum(t["steps"] if t["success"] else max_steps for t in trials) / len(trials)


def summarize_trials(task: str, checkpoint: str, variant: str, trials: list[dict], max_steps: int) -> dict:
    successes = sum(t["success"] for t in trials)
    low, high = wilson_interval(successes, len(trials))
    return {"task": task, "checkpoint": checkpoint, "variant": variant, "trials": len(trials),
            "successes": successes, "success_rate": successes / len(trials), "wilson95": [low, high],
            "ael": average_episode_length(trials, max_steps), "max_steps": max_steps,
            "seeds": [t["seed"] for t in trials]}


def _trial_setup(args, policy, record_config, trial: int, outcomes: list):
    """One trial's rig (the task scene of seed args.seed + trial), tapped devices and checked policy controller."""
    from adaptac_collect.session.policy_controller import (
        LatestSamples,
        PolicyController,
        PolicyControllerConfig,
        tap_devices,
    )
    from adaptac_collect.session.record_config import TaskCheckedController, build_task_rig
    from adaptac_collect.session.runner import EpisodeSetup

    seed = args.seed + trial
    config = dataclasses.replace(record_config, sim=dataclasses.replace(record_config.sim, seed=seed))
    rig, task = build_task_rig(args.task, config)
    try:
        camera_name = policy.camera_on(rig)
    except BaseException:
        rig.close()
        raise
    latest = LatestSamples()
    devices = tap_devices(rig.devices, latest)
    arm = rig.handle.config.arm
    controller = PolicyController(
        policy, latest, devices.cameras[camera_name], camera_name,
        PolicyControllerConfig(rate_hz=task.config.step_hz, replan_every=args.replan_every, ensemble=args.ensemble,
                               asynchronous=False, workspace_lower_m=arm.workspace_min,
                               workspace_upper_m=arm.workspace_max))
    checked = TaskCheckedController(controller, task, rig.handle)
    outcomes.append({"trial": trial, "seed": seed, "controller": checked})
    return EpisodeSetup(rig, checked, devices=devices,
                        robot={"policy_checkpoint": str(Path(args.checkpoint).resolve()),
                               "policy_variant": policy.name},
                        on_end=controller.close)


def run(args) -> dict:
    from adaptac_collect.errors import UsageError
    from adaptac_collect.session.record_config import load_record_config
    from adaptac_collect.session.runner import SessionConfig, SessionRunner
    from adaptac_collect.sim.tasks import make_task
    from policy.inference import InferenceConfig, Policy

    if args.trials < 1:
        raise UsageError(f"--trials must be >= 1, got {args.trials}")
    task_check = make_task(args.task)  # a bad task name fails before the checkpoint loads
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    record_config = load_record_config(args.config, args.set)
    task_config = dataclasses.replace(record_config.task, name=task_check.name)
    record_config = dataclasses.replace(record_config, task=task_config)
    arm = make_task(task_config).rig_config(record_config.sim, args.seed).arm
    policy = Policy.load(args.checkpoint, device=args.device,
                         config=InferenceConfig(replan_every=args.replan_every, ensemble=args.ensemble,
                                                seed=args.policy_seed, tcp_workspace_min_m=arm.workspace_min,
                                                tcp_workspace_max_m=arm.workspace_max))
    record_config = record_config.with_hand(policy.hand_side)
    out = Path(args.out)
    outcomes: list[dict] = []
    runner = SessionRunner(
        lambda trial: _trial_setup(args, policy, record_config, trial, outcomes),
        task=task_check.name, operator="policy", recorder_config=record_config.recorder,
        config=SessionConfig(episodes=args.trials, duration_s=task_config.duration_s + DURATION_MARGIN_S,
                             pacing="lockstep"),
        out_dir=out / "episodes", quiet=args.quiet,
        describe=lambda setup, path: f"eval {policy.name} on {task_check.name}, recording {path}")
    episodes = runner.run()
    trials_dir = out / "trials"
    trials_dir.mkdir(parents=True, exist_ok=True)
    trials = []
    for episode, outcome in zip(episodes, outcomes):
        monitor = outcome["controller"].monitor
        result = monitor.outcome()
        trial = {"trial": outcome["trial"], "seed": outcome["seed"], "task": result.task, "success": result.success,
                 "steps": result.steps, "detail": result.detail, "episode": str(episode.path),
                 "stages": [[name, ns] for name, ns in monitor.stages]}
        (trials_dir / f"trial_{outcome['trial']:03d}.json").write_text(json.dumps(trial, indent=2))
        trials.append(trial)
        if not args.quiet:
            print(f"trial {outcome['trial']} (seed {outcome['seed']}): {result.detail}, {result.steps} steps")
    if len(trials) < args.trials:
        raise UsageError(f"evaluation stopped after {len(trials)} of {args.trials} trials; the results so far are in "
                         f"{trials_dir}")
    summary = summarize_trials(task_check.name, str(Path(args.checkpoint).resolve()), policy.name, trials,
                               task_config.max_steps)
    (out / "eval.json").write_text(json.dumps(summary, indent=2))
    low, high = summary["wilson95"]
    print(f"{task_check.name}: success {summary['successes']}/{summary['trials']} = "
          f"{100 * summary['success_rate']:.0f} % (95 % Wilson {100 * low:.0f}-{100 * high:.0f} %), "
          f"AEL {summary['ael']:.0f} steps; {out / 'eval.json'}")
    return summary


def cmd_eval(args) -> int:
    run(args)
    return 0


def register(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate a policy on a sim task: success rate (95 %% Wilson), AEL, per trial",
                        description=__doc__.split("\n\n")[1] if __doc__ else None)
    ev.add_argument("--task", required=True, help="sim task: open_box, reorient, flip, pick_cube")
    ev.add_argument("--checkpoint", required=True, help="checkpoint from adaptac-train (.pt or its folder)")
    ev.add_argument("--trials", type=int, default=10, help="rollouts (paper: 10 per method per task)")
    ev.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED,
                    help=f"placement seed of trial 0; trial k uses seed + k (default {DEFAULT_EVAL_SEED}: placements "
                         "no demonstration recorded with the default seeds used)")
    ev.add_argument("--config", help="YAML/TOML with sections sim, recorder, task (as record)")
    add_set_argument(ev, "task.max_steps=100")
    ev.add_argument("--out", default="eval", metavar="DIR", help="folder for episodes/, trials/ and eval.json")
    ev.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda)")
    ev.add_argument("--replan-every", dest="replan_every", type=int, default=4, help="steps per model call")
    ev.add_argument("--ensemble", choices=("act", "new", "avg"), default="act", help="temporal ensembling")
    ev.add_argument("--policy-seed", dest="policy_seed", type=int, default=0, help="diffusion sampling seed")
    ev.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=cmd_eval)
