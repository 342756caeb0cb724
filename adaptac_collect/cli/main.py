"""`adaptac-collect`: the one entry point. Each sub-command's work lives in its own module; this file only parses."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from pathlib import Path

from adaptac_collect.cli.common import EXIT_FAILED, EXIT_USAGE, fail, progress_printer


# ---- record -------------------------------------------------------------------------------------------------------
def _record_config(args):
    from adaptac_collect import config_io
    from adaptac_collect.session.record_config import RecordConfig

    if args.rig == "real":  # for the real rig, --config is the RIG.yaml itself
        return RecordConfig(real=args.config)
    data = config_io.load_file(args.config) if args.config else {}
    data = config_io.apply_overrides(data, args.set or [])
    config = config_io.from_dict(RecordConfig, data)
    if args.hand:
        config = config.with_hand(args.hand)
    return config


def cmd_record(args) -> int:
    from adaptac_collect.config_io import ConfigError
    from adaptac_collect.contract.reader import Episode
    from adaptac_collect.contract.summary import format_summary, summarize
    from adaptac_collect.contract.writer import EpisodeExistsError
    from adaptac_collect.session.recorder import Recorder
    from adaptac_collect.session.record_config import build_recording_rig

    from adaptac_collect.devices.base import DeviceError
    from adaptac_collect.contract.reader import EpisodeError

    try:
        config = _record_config(args)
        rig, controller = build_recording_rig(args.rig, config, replay_source=args.source)
    except (ConfigError, FileNotFoundError, ValueError, DeviceError, EpisodeError) as exc:
        return fail(str(exc))
    from adaptac_collect.session.rigs import episode_path_for, new_episode_info

    info = new_episode_info(args.task, args.operator, rig)
    path = Path(args.output) if args.output else episode_path_for(args.out, args.task, info)
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()
        signal.signal(signum, signal.SIG_DFL)  # a second signal stops at once; repair recovers the file

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        recorder = Recorder(path, info, rig.devices, controller, config.recorder, calibration=rig.calibration,
                            robot=rig.robot, hand_model_urdf=rig.hand_model_urdf,
                            static_transforms=rig.static_transforms)
    except EpisodeExistsError as exc:
        rig.close()
        return fail(str(exc))
    duration = math.inf if args.duration <= 0 else args.duration
    if not args.quiet:
        print(f"recording {path} on the {rig.name} rig" + (f" for {args.duration:g} s" if math.isfinite(duration)
                                                            else " until Ctrl-C"))
    try:
        episode_path = recorder.run(duration, progress=progress_printer(args.quiet), stop_event=stop)
    except (RuntimeError, DeviceError) as exc:
        return fail(str(exc))
    finally:
        rig.close()
    if not args.quiet and sys.stdout.isatty():
        print()
    with Episode(episode_path) as episode:
        print(format_summary(summarize(episode)))
    return 0


# ---- info / repair ------------------------------------------------------------------------------------------------
def cmd_info(args) -> int:
    from adaptac_collect.contract.reader import Episode, EpisodeError
    from adaptac_collect.contract.summary import format_summary, summarize

    status = 0
    for path in args.episodes:
        try:
            with Episode(path) as episode:
                print(format_summary(summarize(episode)))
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
          f"{report.chunks_dropped} damaged chunks dropped; {report.bytes_unreadable} trailing bytes unreadable")
    for topic, count in sorted(report.per_topic.items()):
        print(f"  {topic:32s} {count}")
    for problem in report.problems:
        print(f"  note: {problem}")
    if not args.delete_original:
        print(f"  the original is kept at {report.source}")
    return 0


# ---- parser -------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="adaptac-collect",
        description="Record, inspect, repair, retarget, review and replay AdapTac episodes (real or simulated rig).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    record = sub.add_parser("record", help="record an episode", description="Record one episode to an MCAP file.")
    record.add_argument("--rig", choices=("sim", "synthetic", "replay", "real"), default="sim",
                        help="sim: MuJoCo rig with a scripted operator (default); synthetic: test patterns; "
                             "replay: re-record an episode (--source); real: hardware (--config RIG.yaml)")
    record.add_argument("--task", default="demo", help="task name (also the sub-folder of --out)")
    record.add_argument("--operator", default="unknown", help="who demonstrates")
    record.add_argument("--duration", type=float, default=10.0, help="seconds to record; 0 = until Ctrl-C")
    record.add_argument("--out", default="episodes", help="dataset root directory (default: ./episodes)")
    record.add_argument("--output", help="exact episode path (overrides --out naming)")
    record.add_argument("--hand", choices=("right", "left"), help="hand side (default from config: right)")
    record.add_argument("--config", help="YAML/TOML file with sections sim, synthetic, replay, recorder; "
                        "with --rig real, the RIG.yaml (see examples/RIG.yaml)")
    record.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. "
                        "--set sim.camera_hz=15 (repeatable)")
    record.add_argument("--source", help="episode to replay (with --rig replay)")
    record.add_argument("--quiet", action="store_true", help="no progress line")
    record.set_defaults(func=cmd_record)

    info = sub.add_parser("info", help="topics, rates, counts, drops, duration, worst skew of episodes")
    info.add_argument("episodes", nargs="+", metavar="EPISODE")
    info.set_defaults(func=cmd_info)

    rep = sub.add_parser("repair", help="recover an interrupted/damaged recording into a valid episode")
    rep.add_argument("episode", metavar="EPISODE", help="a .mcap.recording left by a killed recorder, or a damaged .mcap")
    rep.add_argument("--out", help="output path (default: drop .recording, or add .repaired)")
    rep.add_argument("--delete-original", action="store_true", help="delete the damaged file after a verified repair")
    rep.set_defaults(func=cmd_repair)

    for register in _extension_commands():
        register(sub)
    return parser


def _extension_commands():
    """Sub-commands that live with their packages (retarget, viewer, policy, drivers)."""
    registrars = []
    for module_name in ("adaptac_collect.cli.devices", "adaptac_collect.cli.retarget", "viewer.cli", "policy.cli"):
        try:
            module = __import__(module_name, fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name == module_name or (exc.name and module_name.startswith(exc.name)):
                continue  # that part of the toolkit is not built yet
            raise
        registrars.append(module.register)
    return registrars


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
