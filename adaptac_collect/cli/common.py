"""Helpers every `adaptac-collect` sub-command shares: error exit and the recording progress line."""

from __future__ import annotations

import sys

EXIT_FAILED = 1
EXIT_USAGE = 2


def fail(message: str) -> int:
    """Print `error: message` on stderr; return the failure exit code."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_FAILED


def progress_printer(quiet: bool):
    """A `Recorder.run(progress=...)` callback: per-stream written counts (and drops) about once a second."""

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
