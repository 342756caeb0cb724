"""The policy's sub-commands of ``adaptac-collect``: ``train``, ``pretrain-tactile`` and ``run-policy``.

``adaptac_collect.cli`` calls ``register(subparsers)``; every command returns an exit code (0 ok, 1 failed).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
from pathlib import Path

EXIT_FAILED = 1


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_FAILED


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
def _build_rig(args, hand_side: str, rollout: int):
    """-> (Rig, RecorderConfig). The sim rig gets the policy's hand side and seed ``sim.seed + rollout`` (the seed
    draws the object jitter, so repeated rollouts see different placements where jitter is configured)."""
    import dataclasses

    from adaptac_collect import config_io
    from adaptac_collect.session import rigs
    from adaptac_collect.session.record_config import RecordConfig
    from adaptac_collect.session.recorder import RecorderConfig

    if args.rig == "real":
        return rigs.build_real_rig(args.config), RecorderConfig()
    data = config_io.load_file(args.config) if args.config else {}
    data = config_io.apply_overrides(data, args.set or [])
    config = config_io.from_dict(RecordConfig, data).with_hand(hand_side)
    sim = dataclasses.replace(config.sim, seed=config.sim.seed + rollout)
    return rigs.build_sim_rig(sim), config.recorder


def _rollout_path(args, rollout: int, info) -> Path:
    from adaptac_collect.session.rigs import episode_path_for

    if not args.output:
        return episode_path_for(args.out, args.task, info)
    path = Path(args.output)
    if args.rollouts == 1:
        return path
    return path.with_name(f"{path.name.removesuffix('.mcap')}_{rollout:03d}.mcap")


def _run_rollout(args, policy, rollout: int, stop: threading.Event) -> dict | int:
    """One closed-loop rollout, recorded as an episode. -> its result dict, or an exit code on failure."""
    from adaptac_collect.config_io import ConfigError
    from adaptac_collect.devices.base import DeviceError
    from adaptac_collect.contract.reader import Episode
    from adaptac_collect.contract.summary import format_summary, summarize
    from adaptac_collect.session.policy_controller import LatestSamples, PolicyController, PolicyControllerConfig, tap_devices
    from adaptac_collect.session.recorder import Recorder
    from adaptac_collect.session.rigs import new_episode_info

    try:
        rig, recorder_config = _build_rig(args, policy.hand_side, rollout)
    except (ConfigError, FileNotFoundError, ValueError, DeviceError) as exc:
        return _fail(str(exc))
    monitor = None
    try:
        if rig.hand_side != policy.hand_side:
            raise ValueError(f"the policy drives a {policy.hand_side} hand but the rig has a {rig.hand_side} hand")
        cameras = rig.devices.cameras
        camera_name = policy.data_config.camera or (next(iter(cameras)) if len(cameras) == 1 else None)
        if camera_name not in cameras:
            raise ValueError(f"the policy was trained on camera {policy.data_config.camera!r}; the rig has "
                             f"{sorted(cameras)}")
        latest = LatestSamples()
        devices = tap_devices(rig.devices, latest)
        if rig.name == "sim" and args.lift_check_cm > 0:
            from adaptac_collect.sim.task_check import LiftCheckConfig, LiftMonitor

            lift_config = LiftCheckConfig(object_name=args.lift_object, lift_threshold_m=args.lift_check_cm / 100,
                                          hold_s=args.lift_hold_s)
            monitor = LiftMonitor(rig.handle, lift_config)
    except ValueError as exc:
        rig.close()
        return _fail(str(exc))
    controller = PolicyController(policy, latest, devices.cameras[camera_name], camera_name,
                                  PolicyControllerConfig(rate_hz=args.rate))
    info = new_episode_info(args.task, args.operator, rig)
    path = _rollout_path(args, rollout, info)
    robot = {**rig.robot, "policy_checkpoint": str(Path(args.checkpoint).resolve()), "policy_variant": policy.name}
    try:
        recorder = Recorder(path, info, devices, controller, recorder_config, calibration=rig.calibration,
                            robot=robot, hand_model_urdf=rig.hand_model_urdf, static_transforms=rig.static_transforms)
    except Exception as exc:  # noqa: BLE001 - an existing episode, an unwritable folder
        rig.close()
        return _fail(str(exc))
    duration = math.inf if args.duration <= 0 else args.duration
    if not args.quiet:
        print(f"running {policy.name} from {args.checkpoint} on the {rig.name} rig at {args.rate:g} Hz, recording "
              f"{path}" + (f" for {args.duration:g} s" if math.isfinite(duration) else " until Ctrl-C"), flush=True)
    if monitor is not None:
        monitor.start()
    try:
        episode_path = recorder.run(duration, stop_event=stop)
    except (RuntimeError, DeviceError, ValueError) as exc:
        return _fail(str(exc))
    finally:
        lift = monitor.stop() if monitor is not None else None
        rig.close()
    with Episode(episode_path) as episode:
        print(format_summary(summarize(episode)))
    s = controller.stats
    line = (f"policy: {s.decisions} plans, {s.actions_sent} actions sent, {s.waiting_ticks} ticks waiting for "
            f"streams, {s.stale_ticks} stale")
    result: dict = {"episode": str(episode_path), "plans": s.decisions, "actions_sent": s.actions_sent}
    if s.decision_seconds:
        mean_ms = 1e3 * sum(s.decision_seconds) / len(s.decision_seconds)
        line += f", plan time mean {mean_ms:.0f} ms"
        result["plan_ms_mean"] = mean_ms
    if s.attention:
        mean = sum(s.attention) / len(s.attention)
        line += f", attention visual {mean[0]:.2f} / tactile {mean[1]:.2f}"
        result["attention_mean"] = [float(mean[0]), float(mean[1])]
    print(line)
    if lift is not None:
        print(lift.describe(monitor.config))
        result.update(success=lift.success, max_lift_m=lift.max_lift_m, longest_hold_s=lift.longest_hold_s,
                      object=lift.object_name)
    if s.decisions == 0:
        return _fail("the policy never acted (no complete observation arrived); check the devices")
    return result


def cmd_run_policy(args) -> int:
    import json

    from policy.inference import InferenceConfig, Policy
    from policy.training.checkpoint import CheckpointError

    if args.rollouts < 1:
        return _fail(f"--rollouts must be >= 1, got {args.rollouts}")
    if args.rollouts > 1 and args.rig != "sim":
        # Nothing resets a real scene between rollouts: the next one would start wherever the last one left it.
        return _fail("--rollouts > 1 needs the sim rig; on the real rig reset the scene and run one rollout at a time")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        inference = InferenceConfig(replan_every=args.replan_every, ensemble=args.ensemble, seed=args.seed,
                                    use_ema=not args.no_ema)
        policy = Policy.load(args.checkpoint, device=args.device, config=inference)
    except (CheckpointError, ValueError, RuntimeError) as exc:
        return _fail(str(exc))
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()
        signal.signal(signum, signal.SIG_DFL)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    results = []
    for rollout in range(args.rollouts):
        if stop.is_set():
            break
        outcome = _run_rollout(args, policy, rollout, stop)
        if isinstance(outcome, int):
            return outcome
        results.append(outcome)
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
    pre.add_argument("--out", help="encoder file to write (default runs/tactile/encoder.pt)")
    pre.add_argument("--workspace", help="workspace preset of the camera crop (sim, adaptac_l515)")
    pre.add_argument("--size", dest="model_size", choices=("full", "tiny"), help="GAT widths of the policy size")
    pre.add_argument("--steps", type=int)
    pre.add_argument("--batch-size", dest="batch_size", type=int)
    pre.add_argument("--device", help="auto, cpu or cuda")
    pre.add_argument("--seed", type=int)
    pre.add_argument("--config", help="YAML/TOML with PretrainConfig fields")
    pre.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (repeatable)")
    pre.add_argument("--quiet", action="store_true")
    pre.set_defaults(func=cmd_pretrain_tactile)

    run = sub.add_parser("run-policy", help="run a trained policy on a rig at 5 Hz and record the rollout",
                         description="Close the loop: the policy drives the rig through the recorder's devices; the "
                                     "rollout is recorded as an episode with /policy/attention.")
    run.add_argument("--rig", choices=("sim", "real"), default="sim")
    run.add_argument("--checkpoint", required=True, help="checkpoint from adaptac-train (.pt or its folder)")
    run.add_argument("--duration", type=float, default=20.0, help="seconds; 0 = until Ctrl-C")
    run.add_argument("--out", default="episodes", help="dataset root for the rollout episode")
    run.add_argument("--output", help="exact episode path")
    run.add_argument("--task", default="policy_rollout")
    run.add_argument("--operator", default="policy")
    run.add_argument("--config", help="sim: YAML with sim/recorder sections (as record); real: the RIG.yaml")
    run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (repeatable)")
    run.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda)")
    run.add_argument("--rate", type=float, default=5.0, help="policy steps per second (paper: 5)")
    run.add_argument("--replan-every", dest="replan_every", type=int, default=4, help="steps per model call")
    run.add_argument("--ensemble", choices=("act", "new", "avg"), default="act", help="temporal ensembling")
    run.add_argument("--seed", type=int, default=0, help="diffusion sampling seed")
    run.add_argument("--no-ema", action="store_true", help="use the raw weights instead of the EMA")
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
