"""`adaptac-collect`: the one entry point. Each sub-command's work lives in its own module; this file only parses."""

from __future__ import annotations

import argparse
import gc
import sys

from adaptac_collect.cli.common import (
    EXIT_FAILED,
    EXIT_USAGE,
    SessionExtras,
    add_session_arguments,
    add_set_argument,
    fail,
    progress_printer,
    run_command,
)


# ---- record -------------------------------------------------------------------------------------------------------
def cmd_record(args) -> int:
    from adaptac_collect.session.record_config import build_recording_rig, default_duration_s, load_record_config
    from adaptac_collect.session.runner import EpisodeSetup, SessionConfig, SessionRunner

    # With --rig real, --config is the RIG.yaml itself and --set overrides its keys.
    real = args.rig == "real"
    config = load_record_config(None if real else args.config, None if real else args.set)
    if args.hand:
        config = config.with_hand(args.hand)

    def build(index: int) -> EpisodeSetup:
        rig, controller = build_recording_rig(args.rig, config.for_episode(index), replay_source=args.source,
                                              real_rig_file=args.config if real else None,
                                              real_overrides=args.set if real else None, task=args.task)
        return EpisodeSetup(rig, controller)

    if args.duration is None:  # a sim task runs until its expert is done (at most its step limit)
        args.duration = default_duration_s(args.rig, args.task)

    extras = SessionExtras(args)  # operator keys, live view
    try:
        runner = SessionRunner(build, task=args.task, operator=args.operator, recorder_config=config.recorder,
                               config=SessionConfig(episodes=args.episodes, duration_s=args.duration,
                                                    pacing=args.pacing, reset_s=args.reset_s),
                               out_dir=args.out, output=args.output, quiet=args.quiet,
                               progress=progress_printer(args.quiet), keys=extras.keys, taps=extras.taps)
        runner.run()
    finally:
        extras.close()
    return 0


# ---- info / repair ------------------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    from adaptac_collect.contract.reader import Episode, EpisodeError
    from adaptac_collect.contract.summary import format_summary, summarize

    status = 0
    for path in args.episodes:
        try:
            with Episode(path, on_damage="skip" if args.skip_damaged else "raise") as episode:
                # everything checked first (message indexes and the data CRC too, which a read does not need)
                damage = episode.damage_report()
                if damage.damaged and not args.skip_damaged:
                    episode.verify()  # raises, naming the damage
                summary = summarize(episode)
                if damage.damaged:
                    summary.damage = damage
                print(format_summary(summary))
                if summary.damage is not None:
                    status = EXIT_FAILED  # readable in part: still a failure for scripts
        except EpisodeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = EXIT_FAILED
    return status


def cmd_repair(args) -> int:
    from adaptac_collect.contract.reader import EpisodeError
    from adaptac_collect.contract.writer import EpisodeExistsError
    from adaptac_collect.contract.repair import repair

    try:
        report = repair(args.episode, args.out, delete_source=args.delete_original)
    except (EpisodeError, EpisodeExistsError) as exc:
        return fail(str(exc))
    span = (report.last_ns - report.first_ns) / 1e9 if report.messages else 0.0
    print(f"repaired {report.source} -> {report.output}")
    print(f"  {report.messages} messages over {span:.2f} s kept from {report.chunks_kept} chunks; "
          f"{report.chunks_dropped} damaged chunks dropped; {report.bytes_unreadable} bytes unreadable")
    lost = report.lost
    for topic, count in sorted(report.per_topic.items()):
        print(f"  {topic:32s} {count}" + (f"   ({lost[topic]} lost)" if lost and topic in lost else ""))
    if report.messages_unattributed:
        print(f"  {report.messages_unattributed} messages dropped: the damaged chunk that defined their channels took "
              f"the definitions with it")
    if lost is None:
        print("  (the original's summary is cut off or damaged: how many messages it held is unknown)")
    for problem in report.problems:
        print(f"  note: {problem}")
    if not args.delete_original:
        print(f"  the original is kept at {report.source}")
    return 0


# ---- parser -------------------------------------------------------------------------------------------------------
def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole parser; given the command line, only the module that owns its command is imported (all without)."""
    parser = argparse.ArgumentParser(
        prog="adaptac-collect",
        description="Record, inspect, repair, retarget, review and replay AdapTac episodes (real or simulated rig).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    record = sub.add_parser("record", help="record an episode", description="Record one episode to an MCAP file.")
    record.add_argument("--rig", choices=("sim", "synthetic", "replay", "real"), default="sim",
                        help="sim: MuJoCo rig with a scripted operator (default); synthetic: test patterns; "
                             "replay: re-record an episode (--source); real: hardware (--config RIG.yaml)")
    record.add_argument("--task", default="demo", help="task name (also the sub-folder of --out); on the sim rig the "
                        "sim task: open_box, reorient, flip, pick_cube (demo: the pick demonstration)")
    record.add_argument("--operator", default="unknown", help="who demonstrates")
    add_session_arguments(record, duration=10.0)
    record.set_defaults(duration=None)  # None: 10 s, or a sim task's own limit (the episode ends with its expert)
    record.add_argument("--hand", choices=("right", "left"), help="hand side (default from config: right)")
    record.add_argument("--config", help="YAML/TOML file with sections sim, synthetic, replay, recorder; "
                        "with --rig real, the RIG.yaml (see examples/RIG.yaml)")
    add_set_argument(record, "sim.camera_hz=15")
    record.add_argument("--source", help="episode to replay (with --rig replay)")
    record.add_argument("--quiet", action="store_true", help="no progress line")
    record.set_defaults(func=cmd_record)

    info = sub.add_parser("info", help="topics, rates, counts, drops, duration, worst skew of episodes")
    info.add_argument("episodes", nargs="+", metavar="EPISODE")
    info.add_argument("--skip-damaged", action="store_true",
                      help="summarise what a damaged episode still holds and what is lost (exit status 1 still)")
    info.set_defaults(func=cmd_info)

    rep = sub.add_parser("repair", help="recover an interrupted/damaged recording into a valid episode")
    rep.add_argument("episode", metavar="EPISODE", help="a .mcap.recording left by a killed recorder, or a damaged .mcap")
    rep.add_argument("--output", dest="out", metavar="FILE.mcap",
                     help="repaired episode file (default: drop .recording, or add .repaired)")
    rep.add_argument("--delete-original", action="store_true", help="delete the damaged file after a verified repair")
    rep.set_defaults(func=cmd_repair)

    for register in _extension_commands(_extension_modules(argv)):
        register(sub)
    return parser


# Which module registers each extension sub-command: running one command imports only its module (and the session
# hooks), so that `view` does not pay for torch, mediapipe or MuJoCo. `--help` and unknown commands load them all.
# tests/test_viewer_startup.py checks this table against what the modules register.
EXTENSION_COMMANDS = {
    "devices": "adaptac_collect.cli.devices", "tactile-zero": "adaptac_collect.cli.devices",
    "teleop": "adaptac_collect.cli.retarget", "retarget": "adaptac_collect.cli.retarget",
    "retarget-keypoints": "adaptac_collect.cli.retarget",
    "view": "viewer.cli", "index": "viewer.cli", "label": "viewer.cli", "trim": "viewer.cli", "ls": "viewer.cli",
    "review": "viewer.cli", "report": "viewer.cli", "plot-attention": "viewer.report",
    "train": "policy.cli", "pretrain-tactile": "policy.cli", "run-policy": "policy.cli",
    "eval": "policy.evaluate", "export-lerobot": "policy.lerobot_export",
}
HOOK_MODULES = ("viewer.live",)  # no sub-command: they plug into recording sessions (labeller, live view)
SESSIONLESS_MODULES = ("viewer.cli", "viewer.report")  # their commands never record: they skip the hook modules
EXTENSION_MODULES = tuple(dict.fromkeys([*EXTENSION_COMMANDS.values(), *HOOK_MODULES]))


def _extension_modules(argv: list[str] | None) -> tuple[str, ...]:
    """The modules to register for this command line: the one that owns its command, else (or without one, or with
    an option before it, such as `-h view`) all of them."""
    argv = list(argv or ())
    position = next((i for i, a in enumerate(argv) if not a.startswith("-")), None)
    command = argv[position] if position is not None else None
    if command in EXTENSION_COMMANDS and position == 0:
        module = EXTENSION_COMMANDS[command]
        return (module,) if module in SESSIONLESS_MODULES else tuple(dict.fromkeys([module, *HOOK_MODULES]))
    return EXTENSION_MODULES


def _extension_commands(module_names=EXTENSION_MODULES):
    """Sub-commands that live with their packages (retarget, viewer, policy, drivers)."""
    registrars = []
    for module_name in module_names:
        try:
            module = __import__(module_name, fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name == module_name or (exc.name and module_name.startswith(exc.name)):
                continue  # that part of the toolkit is not built yet
            raise
        registrars.append(module.register)
    return registrars


def main(argv: list[str] | None = None) -> int:
    entry_point = argv is None  # called with the process's own command line: the process ends when this returns
    parser = build_parser(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    status = run_command(args.func, args)
    if entry_point:
        # the interpreter's teardown then need not walk every object for cycles (0.1 s after `view --save`)
        gc.freeze()
    return status


if __name__ == "__main__":
    sys.exit(main())
