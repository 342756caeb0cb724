"""The policy's sub-commands of ``adaptac-collect``: ``train``, ``pretrain-tactile`` and ``run-policy``.

``adaptac_collect.cli`` calls ``register(subparsers)``; every command returns an exit code (0 ok, 1 failed).
"""

from __future__ import annotations

from pathlib import Path

from adaptac_collect.cli.common import SessionExtras, add_session_arguments, add_set_argument, fail as _fail


# ---- train ---------------------------------------------------------------------------------------------------------
def cmd_train(args) -> int:
    from policy import train

    return train.run(args)


# ---- pretrain-tactile ----------------------------------------------------------------------------------------------
def cmd_pretrain_tactile(args) -> int:
    from adaptac_collect import config_io
    from policy.data import DatasetError, EpisodeDataError
    from policy.pretrain_tactile import PretrainConfig, pretrain
    from policy.training.config import coerce_scientific

    try:
        data = config_io.load_file(args.config) if args.config else {}
        data = coerce_scientific(config_io.apply_overrides(data, args.set or []))
        if args.episodes:
            data["episodes"] = list(args.episodes)
        if args.dataset:
            data["dataset_root"] = args.dataset
        for key in ("cache_dir", "out", "workspace", "model_size", "steps", "batch_size", "device", "seed"):
            value = getattr(args, key)
            if value is not None:
                data[key] = value
        config = config_io.from_dict(PretrainConfig, data)
    except (config_io.ConfigError, ValueError) as exc:
        return _fail(str(exc))
    try:
        pretrain(config, log=(lambda *_: None) if args.quiet else print)
    except (DatasetError, EpisodeDataError, ValueError) as exc:
        return _fail(str(exc))
    return 0


# ---- run-policy ----------------------------------------------------------------------------------------------------
def _rig_config(args, hand_side: str):
    """-> RecordConfig of the sim rig (the policy's hand side) from --config / --set."""
    from adaptac_collect.session.record_config import load_record_config

    return load_record_config(args.config, args.set).with_hand(hand_side)


def rig_workspace(args, sim_config=None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The TCP box of the rig the policy drives (base frame, m): the real rig's ``arm.workspace_lower_m/upper_m`` from
    its RIG.yaml (+ --set), the sim rig's ``sim.arm.workspace_min/max``; --workspace-min/--workspace-max replace it."""
    from adaptac_collect.errors import UsageError

    if args.rig == "real":
        from adaptac_collect import config_io
        from adaptac_collect.devices.real_config import load_rig_config

        if not args.config:
            raise UsageError("--rig real needs --config RIG.yaml, the rig file (see examples/RIG.yaml)")
        try:
            arm = load_rig_config(args.config, args.set).arm
        except config_io.ConfigError as exc:
            raise UsageError(str(exc)) from exc
        if arm is None:
            raise UsageError(f"{args.config} has no arm section; the policy drives an arm")
        lower, upper = tuple(arm.workspace_lower_m), tuple(arm.workspace_upper_m)
    else:
        lower, upper = tuple(sim_config.arm.workspace_min), tuple(sim_config.arm.workspace_max)
    lower = tuple(args.workspace_min) if args.workspace_min else lower
    upper = tuple(args.workspace_max) if args.workspace_max else upper
    if any(lo >= hi for lo, hi in zip(lower, upper)):
        raise UsageError(f"the TCP workspace box {lower} .. {upper} is empty on some axis")
    return lower, upper


def controller_config(args, lockstep: bool, workspace) -> object:
    """run-policy's PolicyControllerConfig: rate, re-planning, ensembling, the rig's box and the rotation limit."""
    import math

    from adaptac_collect.session.policy_controller import PolicyControllerConfig

    step = math.radians(args.max_rotation_step_deg) if args.max_rotation_step_deg > 0 else None
    return PolicyControllerConfig(rate_hz=args.rate, replan_every=args.replan_every, ensemble=args.ensemble,
                                  asynchronous=not lockstep, workspace_lower_m=workspace[0],
                                  workspace_upper_m=workspace[1], max_rotation_step_rad=step)


def _rollout_setup(args, policy, config, rollout: int, lockstep: bool, results: list):
    """One rollout's rig, taps, controller and lift check (results[rollout] gets the check's outcome)."""
    from adaptac_collect.errors import UsageError
    from adaptac_collect.session import rigs
    from adaptac_collect.session.policy_controller import LatestSamples, PolicyController, tap_devices
    from adaptac_collect.session.runner import EpisodeSetup

    sim_config = config.for_episode(rollout).sim if config is not None else None
    workspace = rig_workspace(args, sim_config)
    policy.set_workspace(*workspace)
    if args.rig == "real":
        rig = rigs.build_real_rig(args.config, args.set)
    else:
        rig = rigs.build_sim_rig(sim_config)
    try:
        camera_name = policy.camera_on(rig)
        latest = LatestSamples()
        devices = tap_devices(rig.devices, latest)
        monitor = None
        if rig.name == "sim" and args.lift_check_cm > 0:
            from adaptac_collect.sim.task_check import LiftCheckConfig, LiftMonitor

            lift_config = LiftCheckConfig(object_name=args.lift_object, lift_threshold_m=args.lift_check_cm / 100,
                                          hold_s=args.lift_hold_s)
            monitor = LiftMonitor(rig.handle, lift_config)
    except (ValueError, KeyError) as exc:
        rig.close()
        raise UsageError(str(exc)) from exc
    controller = PolicyController(policy, latest, devices.cameras[camera_name], camera_name,
                                  controller_config(args, lockstep, workspace))
    result: dict = {"controller": controller}
    results.append(result)

    def on_end():
        controller.close()
        if monitor is not None and monitor._started:
            result["lift"] = monitor.stop()

    return EpisodeSetup(
        rig, controller, devices=devices,
        robot={"policy_checkpoint": str(Path(args.checkpoint).resolve()), "policy_variant": policy.name},
        after_step=monitor.sample if monitor is not None and lockstep else None,
        on_start=(lambda: monitor.start(thread=not lockstep)) if monitor is not None else None,
        on_end=on_end,
    )


def _rollout_report(episode, outcome: dict, monitor_config_cm: float, lift_hold_s: float) -> dict:
    import numpy as np

    s = outcome["controller"].stats
    line = (f"policy: {s.decisions} plans ({s.late_plans} late), {s.actions_sent} actions sent, {s.waiting_ticks} "
            f"ticks waiting for the first plan, {s.starved_ticks} ticks without an action, {s.stale_ticks} stale")
    result: dict = {"episode": str(episode.path), "plans": s.decisions, "late_plans": s.late_plans,
                    "actions_sent": s.actions_sent, "starved_ticks": s.starved_ticks, "pacing": episode.pacing,
                    "real_time_factor": episode.real_time_factor}
    if s.decision_seconds:
        plan_ms = 1e3 * np.asarray(s.decision_seconds)
        line += f", plan time median {np.median(plan_ms):.0f} ms"
        result["plan_ms_mean"] = float(plan_ms.mean())
        result["plan_ms_median"] = float(np.median(plan_ms))
    periods = s.tick_periods_ms()
    if len(periods) and episode.pacing == "realtime":
        result["tick_period_ms_p1_p50_p99"] = [float(np.percentile(periods, q)) for q in (1, 50, 99)]
        line += f", tick period p99 {np.percentile(periods, 99):.1f} ms"
    if s.attention:
        mean = sum(s.attention) / len(s.attention)
        line += f", attention visual {mean[0]:.2f} / tactile {mean[1]:.2f}"
        result["attention_mean"] = [float(mean[0]), float(mean[1])]
    print(line)
    lift = outcome.get("lift")
    if lift is not None:
        from adaptac_collect.sim.task_check import LiftCheckConfig

        print(lift.describe(LiftCheckConfig(lift_threshold_m=monitor_config_cm / 100, hold_s=lift_hold_s)))
        result.update(success=lift.success, max_lift_m=lift.max_lift_m, longest_hold_s=lift.longest_hold_s,
                      object=lift.object_name)
    return result


def cmd_run_policy(args) -> int:
    import json

    from adaptac_collect.errors import UsageError
    from adaptac_collect.session.runner import SessionConfig, SessionRunner
    from policy.inference import InferenceConfig, Policy

    if args.rollouts < 1:
        raise UsageError(f"--rollouts must be >= 1, got {args.rollouts}")
    if args.rollouts > 1 and args.rig != "sim":
        # Nothing resets a real scene between rollouts: the next one would start wherever the last one left it.
        raise UsageError("--rollouts > 1 needs the sim rig; on the real rig reset the scene and run one rollout at "
                         "a time")
    if args.rig == "real" and args.pacing == "lockstep":
        raise UsageError("lockstep pacing needs the sim rig; the real rig runs in real time")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    inference = InferenceConfig(replan_every=args.replan_every, ensemble=args.ensemble, seed=args.seed,
                                use_ema=not args.no_ema)
    policy = Policy.load(args.checkpoint, device=args.device, config=inference)
    lockstep = args.rig == "sim" and args.pacing != "realtime"
    config = _rig_config(args, policy.hand_side) if args.rig == "sim" else None
    outcomes: list[dict] = []
    extras = SessionExtras(args)  # the live view (`--view`); run-policy takes no operator keys
    try:
        runner = SessionRunner(
            lambda rollout: _rollout_setup(args, policy, config, rollout, lockstep, outcomes),
            task=args.task, operator=args.operator,
            recorder_config=config.recorder if config is not None else _real_recorder_config(),
            config=SessionConfig(episodes=args.rollouts, duration_s=args.duration, pacing=args.pacing),
            out_dir=args.out, output=args.output, quiet=args.quiet, taps=extras.taps,
            describe=lambda setup, path: (f"running {policy.name} from {args.checkpoint} on the {setup.rig.name} "
                                          f"rig at {args.rate:g} Hz, recording {path}"))
        episodes = runner.run()
    finally:
        extras.close()
    results = [_rollout_report(e, o, args.lift_check_cm, args.lift_hold_s) for e, o in zip(episodes, outcomes)]
    if any(r["plans"] == 0 for r in results):
        raise UsageError("the policy never acted (no complete observation arrived); check the devices")
    checked = [r for r in results if "success" in r]
    summary = {"checkpoint": str(Path(args.checkpoint).resolve()), "variant": policy.name, "rollouts": results}
    if checked:
        successes = sum(r["success"] for r in checked)
        summary["success_rate"] = successes / len(checked)
        if len(results) > 1:
            print(f"success rate {successes}/{len(checked)} = {100 * successes / len(checked):.0f} %")
    if args.results:
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text(json.dumps(summary, indent=2))
    return 0


def _real_recorder_config():
    from adaptac_collect.session.recorder import RecorderConfig

    return RecorderConfig()


# ---- parser --------------------------------------------------------------------------------------------------------
def register(sub) -> None:
    from policy import train

    tr = sub.add_parser("train", help="train the AdapTac policy (same as adaptac-train)",
                        description="Train the AdapTac policy or a paper baseline; see configs/. Under torchrun use "
                                    "`torchrun ... -m policy.train` with the same arguments.")
    train.build_parser(tr)
    tr.set_defaults(func=cmd_train)

    pre = sub.add_parser("pretrain-tactile", help="pretrain the tactile GAT encoder on episodes (3DTacDex objective)",
                         description="Masked force reconstruction + net-force prediction on the episodes' tactile "
                                     "features; the encoder goes to --out for model.tactile_pretrained.")
    pre.add_argument("--episodes", nargs="+", metavar="EPISODE", help="episode files")
    pre.add_argument("--dataset", help="curated dataset folder (instead of --episodes)")
    pre.add_argument("--cache-dir", dest="cache_dir", help="dataset cache folder (shared with training)")
    pre.add_argument("--output", dest="out", metavar="FILE.pt", help="encoder file to write (default runs/tactile/encoder.pt)")
    pre.add_argument("--workspace", help="workspace preset of the camera crop (sim, adaptac_l515)")
    pre.add_argument("--size", dest="model_size", choices=("full", "tiny"), help="GAT widths of the policy size")
    pre.add_argument("--steps", type=int)
    pre.add_argument("--batch-size", dest="batch_size", type=int)
    pre.add_argument("--device", help="auto, cpu or cuda")
    pre.add_argument("--seed", type=int)
    pre.add_argument("--config", help="YAML/TOML with PretrainConfig fields")
    add_set_argument(pre, "steps=500")
    pre.add_argument("--quiet", action="store_true")
    pre.set_defaults(func=cmd_pretrain_tactile)

    run = sub.add_parser("run-policy", help="run a trained policy on a rig at 5 Hz and record the rollout",
                         description="Close the loop: the policy drives the rig through the recorder's devices; the "
                                     "rollout is recorded as an episode with /policy/attention.")
    run.add_argument("--rig", choices=("sim", "real"), default="sim")
    run.add_argument("--checkpoint", required=True, help="checkpoint from adaptac-train (.pt or its folder)")
    add_session_arguments(run, duration=20.0, episodes=False)  # --rollouts counts the episodes
    run.add_argument("--task", default="policy_rollout")
    run.add_argument("--operator", default="policy")
    run.add_argument("--config", help="sim: YAML with sim/recorder sections (as record); real: the RIG.yaml")
    add_set_argument(run, "sim.object_position_jitter_m=0.02")
    run.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda)")
    run.add_argument("--rate", type=float, default=5.0, help="policy steps per second (paper: 5)")
    run.add_argument("--replan-every", dest="replan_every", type=int, default=4, help="steps per model call")
    run.add_argument("--ensemble", choices=("act", "new", "avg"), default="act", help="temporal ensembling")
    run.add_argument("--seed", type=int, default=0, help="diffusion sampling seed")
    run.add_argument("--no-ema", action="store_true", help="use the raw weights instead of the EMA")
    run.add_argument("--workspace-min", dest="workspace_min", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="TCP box lower corner, base frame (m); default: the rig's (real: arm.workspace_lower_m of "
                          "RIG.yaml, sim: sim.arm.workspace_min)")
    run.add_argument("--workspace-max", dest="workspace_max", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="TCP box upper corner (default: the rig's)")
    run.add_argument("--max-rotation-step-deg", dest="max_rotation_step_deg", type=float, default=180 / 16,
                     help="largest TCP orientation change per policy step (RISE: pi/16 = 11.25 deg; 0: no limit)")
    run.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    run.add_argument("--rollouts", type=int, default=1,
                     help="rollouts in a row, one episode each; the sim rig's seed advances by one per rollout")
    run.add_argument("--lift-check-cm", dest="lift_check_cm", type=float, default=3.0,
                     help="sim: success = the object held this high above its rest for --lift-hold-s (0: no check)")
    run.add_argument("--lift-hold-s", dest="lift_hold_s", type=float, default=0.4)
    run.add_argument("--lift-object", dest="lift_object", help="sim: object of the check (default: the first)")
    run.add_argument("--results", help="write the rollouts' results and success rate to this JSON file")
    run.add_argument("--quiet", action="store_true")
    run.set_defaults(func=cmd_run_policy)
