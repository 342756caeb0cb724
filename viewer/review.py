"""`adaptac-collect review DATASET`: walk the unlabelled episodes, show each, ask for the label at the terminal."""

from __future__ import annotations

import shlex
from collections.abc import Callable
from dataclasses import dataclass, field

from viewer.index import CurationError, CurationIndex, EpisodeRecord

HELP = """  s | success      label success and go on      t START END   trim (seconds; '-' keeps that end open)
  f | failure      label failure and go on      a             accept the suggested trim
  d | discard      label discard and go on      tag NAME      add a tag
  n | next         skip (stays unlabelled)      note TEXT     set the note
  q | quit         stop reviewing               ?             this help"""
LABEL_KEYS = {"s": "success", "success": "success", "f": "failure", "failure": "failure", "d": "discard",
              "discard": "discard"}


@dataclass
class ReviewSummary:
    labelled: dict[str, str] = field(default_factory=dict)  # path -> label
    skipped: list[str] = field(default_factory=list)
    quit_early: bool = False


def describe(record: EpisodeRecord) -> str:
    lines = [f"== {record.path}", (f"   task {record.task}   operator {record.operator}   "
                                   f"duration {record.duration_s:.2f} s   drops {record.total_dropped}")]
    for flag, detail in record.flags:
        lines.append(f"   flag {flag}: {detail}")
    if record.suggested_trim:
        lines.append(f"   suggested trim {_fmt_trim(record.suggested_trim)} (answer 'a' to accept)")
    if record.trim:
        lines.append(f"   trim {_fmt_trim(record.trim)}")
    if record.tags:
        lines.append(f"   tags {', '.join(record.tags)}")
    return "\n".join(lines)


def _fmt_trim(trim) -> str:
    start, end = trim
    return f"{'start' if start is None else f'{start:.2f} s'} .. {'end' if end is None else f'{end:.2f} s'}"


def _seconds(text: str) -> float | None:
    return None if text in ("-", "") else float(text)


def review(index: CurationIndex, show: Callable[[str], None] | None = None, ask: Callable[[str], str] = input,
           say: Callable[[str], None] = print) -> ReviewSummary:
    """Review every unlabelled, readable episode in path order. `show(path)` displays one (None: terminal only)."""
    summary = ReviewSummary()
    pending = index.unlabelled()
    if not pending:
        say(f"nothing to review: every readable episode in {index.root} has a label")
        return summary
    say(f"{len(pending)} unlabelled episode(s) in {index.root}\n{HELP}")
    for record in pending:
        path = str(index.absolute(record.path))
        say(describe(record))
        if show is not None:
            show(path)
        while True:
            try:
                answer = ask("label> ").strip()
            except EOFError:
                summary.quit_early = True
                return summary
            if not answer:
                continue
            words = shlex.split(answer) if not answer.startswith("note ") else ["note", answer[5:]]
            key = words[0].lower()
            try:
                if key in LABEL_KEYS:
                    index.label(path, LABEL_KEYS[key])
                    summary.labelled[record.path] = LABEL_KEYS[key]
                    say(f"   -> {LABEL_KEYS[key]}")
                    break
                if key in ("n", "next"):
                    summary.skipped.append(record.path)
                    break
                if key in ("q", "quit"):
                    summary.quit_early = True
                    return summary
                if key in ("t", "trim") and len(words) == 3:
                    updated = index.trim(path, _seconds(words[1]), _seconds(words[2]))
                    say(f"   trim {_fmt_trim(updated.trim)}")
                elif key in ("a", "accept"):
                    if not record.suggested_trim:
                        say("   no suggested trim for this episode")
                    else:
                        updated = index.trim(path, *record.suggested_trim)
                        say(f"   trim {_fmt_trim(updated.trim)}")
                elif key == "tag" and len(words) >= 2:
                    updated = index.label(path, tags=words[1:])
                    say(f"   tags {', '.join(updated.tags)}")
                elif key == "note" and len(words) == 2:
                    index.label(path, note=words[1])
                    say("   note saved")
                else:
                    say(HELP)
            except (CurationError, ValueError) as exc:
                say(f"   error: {exc}")
    return summary
