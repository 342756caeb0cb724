"""What every `adaptac-collect` sub-command shares: the one place errors are printed, the session options, `--set`,
and the recording progress line."""

from __future__ import annotations

import sys

from adaptac_collect.errors import AdaptacError

EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def fail(message: str) -> int:
    """Print `error: message` on stderr; return the failure exit code."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_FAILED


def run_command(func, args) -> int:
    """Run one sub-command. An expected failure (`AdaptacError`, a file that cannot be read or written) is printed
    as one `error:` line naming the problem, never as a traceback; anything else is a bug and keeps its traceback."""
    try:
        return func(args)
    except AdaptacError as exc:
        return fail(str(exc))
    except OSError as exc:  # a full disk, a missing file, no permission
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return fail(f"{exc.strerror or exc}{where}")
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def add_set_argument(parser, example: str) -> None:
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=None,
                        help=f"override a config value, e.g. --set {example} (repeatable)")


def add_session_arguments(parser, duration: float, episodes: bool = True) -> None:
    """--duration, --episodes, --pacing, --out (a folder) and --output (a file): the same for every command that
    records a session."""
    parser.add_argument("--duration", type=float, default=duration,
                        help=f"seconds per episode (default {duration:g}); 0 = until Ctrl-C")
    if episodes:
        parser.add_argument("--episodes", type=int, default=1, help="episodes to record in a row, one file each (the "
                            "sim scene is reset and re-seeded between them)")
    parser.add_argument("--pacing", choices=("auto", "lockstep", "realtime"), default="auto",
                        help="auto (default): lockstep on the sim rig (sim time is the clock: exact rates and stamps, "
                             "as fast as the CPU allows), real time elsewhere; realtime: pace the sim to the wall "
                             "clock")
    parser.add_argument("--out", default="episodes", metavar="DIR",
                        help="dataset folder; episodes go to DIR/<task>/ (default: ./episodes)")
    parser.add_argument("--output", metavar="FILE.mcap",
                        help="exact episode file (with --episodes N: FILE_000.mcap, FILE_001.mcap, ...)")
    if episodes:
        parser.add_argument("--reset-s", type=float, default=0.0, metavar="S",
                            help="between episodes the rig waits at home this long for the scene to be reset "
                                 "(default 0; with keys the start key ends it early, inf waits for the key)")
        parser.add_argument("--keys", choices=("auto", "on", "off"), default="auto",
                            help="operator keys on the terminal (SPACE start/stop, r re-record, s success, "
                                 "f failure, q end session; listed on screen): auto = when stdin is a terminal")
    parser.add_argument("--view", nargs="?", const="native", choices=("native", "web"), default=None,
                        help="show the session live in Rerun (the same layout as `view`): the native viewer, or "
                             "`--view web` for a browser; the view drops its own frames when it cannot keep up, "
                             "never the recording's")


def progress_printer(quiet: bool):
    """A progress callback: per-stream written counts (and drops) about once a second."""

    def show(recorder) -> None:
        if quiet:
            return
        parts = []
        for topic, c in sorted(recorder.snapshot().items()):
            if topic.endswith("/calibration") or c.written == 0 and c.received == 0:
                continue
            short = topic.rsplit("/", 2)[-2] + "/" + topic.rsplit("/", 1)[-1] if topic.count("/") > 1 else topic[1:]
            drops = c.dropped + c.device_dropped()
            parts.append(f"{short} {c.written}" + (f" (-{drops})" if drops else ""))
        line = f"[{recorder.elapsed_s:6.1f} s] " + "  ".join(parts)
        if sys.stdout.isatty():
            print("\r" + line, end="", flush=True)  # one live line on a terminal
        else:
            print(line, flush=True)  # one line per update in logs

    return show


class SessionExtras:
    """The operator keys and the live view a session command asked for (`--keys`, `--view`); close() releases the
    terminal and the viewer."""

    def __init__(self, args):
        from adaptac_collect.errors import UsageError
        from adaptac_collect.session.hooks import HOOKS
        from adaptac_collect.session.keys import TerminalKeys

        self.keys = None
        self.taps: list = []
        wanted = getattr(args, "keys", "off")
        if wanted == "on" or (wanted == "auto" and TerminalKeys.is_terminal(0)):
            try:
                self.keys = TerminalKeys(0)
            except OSError as exc:
                raise UsageError(f"--keys on: {exc}") from exc
        view = getattr(args, "view", None)
        if view:
            if HOOKS.open_live_view is None:
                self.close()
                raise UsageError("--view needs the viewer package (rerun-sdk): pip install 'adaptac[viewer]'")
            try:
                self.taps.append(HOOKS.open_live_view(view))
            except Exception:
                self.close()
                raise

    def close(self) -> None:
        if self.keys is not None:
            self.keys.close()
            self.keys = None
        for tap in self.taps:
            tap.close()
        self.taps = []
