"""Sub-commands of `adaptac-collect` for reviewing and curating: view, index, label, trim, ls, review, report.

Imports stay inside the commands: `adaptac-collect record` loads this module too and must not pay for Rerun.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
from pathlib import Path

EXIT_FAILED = 1


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_FAILED


# ---- view ---------------------------------------------------------------------------------------------------------
def cmd_view(args) -> int:
    from adaptac_collect.contract.reader import EpisodeError
    from viewer.config import ViewConfig
    from viewer.index import CurationError
    from viewer.startup import pyarrow_without_pandas
    from viewer.view import ViewError, show

    pyarrow_without_pandas()
    config = _load_config(ViewConfig, args)
    config = dataclasses.replace(config, web_port=args.port, grpc_port=args.grpc_port)
    if args.full_depth:
        config = dataclasses.replace(config, depth_image_every=1, depth_image_stride=1)
    mode = "save" if args.save else "web" if args.web else "spawn"
    stop = threading.Event()
    if mode == "web":
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        shown = show(args.episodes, mode, args.save, config, untrimmed=args.untrimmed,
                     open_browser=not args.no_browser, wait=stop)
    except (EpisodeError, ViewError, CurationError, OSError) as exc:
        return _fail(str(exc))
    for item in shown:
        for note in item.result.notes:
            print(f"note: {item.path.name}: {note}")
    return 0


# ---- index / ls / report ------------------------------------------------------------------------------------------
def _config_arguments(parser, what: str, example: str) -> None:
    from adaptac_collect.cli.common import add_set_argument

    parser.add_argument("--config", help=f"YAML/TOML file with {what} fields")
    add_set_argument(parser, example)


def _load_config(cls, args):
    """The command's config dataclass from --config (YAML/TOML) and --set overrides, as every command takes them."""
    from adaptac_collect import config_io

    return config_io.load(cls, args.config, args.set)


def cmd_index(args) -> int:
    from viewer.config import IndexConfig
    from viewer.index import CurationError, CurationIndex

    def progress(rel: str, status: str) -> None:
        if not args.quiet:
            print(f"  {'indexed' if status == 'ok' else status.upper():9s} {rel}", flush=True)

    try:
        with CurationIndex(args.dataset, _load_config(IndexConfig, args)) as index:
            report = index.scan(rebuild=args.rebuild, jobs=args.jobs, progress=progress)
            total = len(index.records())
    except CurationError as exc:
        return _fail(str(exc))
    print(f"{index.path}: {total} episodes; {len(report.new)} new, {len(report.changed)} changed, "
          f"{report.unchanged} unchanged, {report.touched} touched (same content), {len(report.removed)} removed "
          f"({report.seconds:.1f} s)")
    for rel, status, reason in report.damaged:
        print(f"  {status}: {rel}: {reason}")
    return 0


def _trim_text(trim) -> str:
    if not trim:
        return ""
    start, end = trim
    return f"{'' if start is None else f'{start:g}'}..{'' if end is None else f'{end:g}'}"


def format_table(records) -> str:
    header = ("EPISODE", "STATUS", "TASK", "OPERATOR", "DUR s", "DROPS", "LABEL", "TAGS", "TRIM", "FLAGS")
    rows = [header]
    for r in records:
        rows.append((r.path, r.status, r.task or "", r.operator or "",
                     f"{r.duration_s:.1f}" if r.duration_s is not None else "",
                     "" if r.total_dropped is None else str(r.total_dropped), r.label or "-", ",".join(r.tags),
                     _trim_text(r.trim), ",".join(dict.fromkeys(f for f, _ in r.flags))))
    widths = [max(len(row[k]) for row in rows) for k in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows)


def cmd_ls(args) -> int:
    from viewer.index import CurationError, CurationIndex

    try:
        with CurationIndex(args.dataset, readonly=True) as index:
            records = index.records(task=args.task, label=args.label, flag=args.flag)
    except CurationError as exc:
        return _fail(str(exc))
    print(format_table(records))
    print(f"{len(records)} episode(s)")
    return 0


def cmd_report(args) -> int:
    from viewer.index import CurationError, CurationIndex
    from viewer.report import AttentionPlotError, write_attention_plot, write_report

    if Path(args.dataset).suffix == ".mcap":  # one rollout: its attention over the task's stages
        try:
            path = write_attention_plot(args.dataset, args.out)
        except (AttentionPlotError, OSError) as exc:
            return _fail(str(exc))
        print(f"wrote {path}")
        return 0
    try:
        with CurationIndex(args.dataset, readonly=True) as index:
            path = write_report(index, args.out)
    except (CurationError, OSError) as exc:
        return _fail(str(exc))
    print(f"wrote {path}")
    return 0


# ---- label / trim -------------------------------------------------------------------------------------------------
def cmd_label(args) -> int:
    from viewer.index import CurationError, CurationIndex

    label = "success" if args.success else "failure" if args.failure else "discard" if args.discard else None
    if label is None and not (args.tag or args.untag or args.note is not None or args.clear):
        return _fail("nothing to do: give --success, --failure or --discard, and/or --tag/--untag/--note/--clear")
    status = 0
    for episode in args.episodes:
        try:
            with CurationIndex.for_episode(episode) as index:
                if args.clear:
                    index.clear_label(episode)
                record = index.label(episode, label, tags=args.tag or (), note=args.note,
                                     remove_tags=args.untag or ())
            print(f"{record.path}: {record.label or 'unlabelled'}" + (f"  tags {','.join(record.tags)}"
                                                                      if record.tags else ""))
        except CurationError as exc:
            status = _fail(str(exc))
    return status


def cmd_trim(args) -> int:
    from viewer.index import CurationError, CurationIndex

    if not args.clear and args.start is None and args.end is None:
        return _fail("give --start and/or --end (seconds from the episode start), or --clear")
    try:
        with CurationIndex.for_episode(args.episode) as index:
            record = index.trim(args.episode, None if args.clear else args.start, None if args.clear else args.end)
    except CurationError as exc:
        return _fail(str(exc))
    print(f"{record.path}: trim {_trim_text(record.trim) or 'none (whole episode)'}")
    return 0


# ---- review -------------------------------------------------------------------------------------------------------
def cmd_review(args) -> int:
    from viewer.config import ViewConfig
    from viewer.index import CurationError, CurationIndex
    from viewer.review import review
    from viewer.view import Presenter, ViewError

    try:
        with CurationIndex(args.dataset, create=False) as index:
            show = None
            if not args.no_viewer:
                presenter = Presenter("web" if args.web else "spawn", ViewConfig(web_port=args.port),
                                      open_browser=not args.no_browser)

                def show(path: str) -> None:
                    presenter.present(path)

            summary = review(index, show)
    except (CurationError, ViewError) as exc:
        return _fail(str(exc))
    print(f"labelled {len(summary.labelled)}, skipped {len(summary.skipped)}"
          + (" (stopped early)" if summary.quit_early else ""))
    return 0


# ---- parser -------------------------------------------------------------------------------------------------------
def register(sub) -> None:
    from viewer.config import ViewConfig

    defaults = ViewConfig()
    view = sub.add_parser("view", help="show episodes in Rerun (native viewer, --web, or --save out.rrd)",
                          description="Log episodes to Rerun with the adaptac layout: images, point cloud, hand model, "
                                      "tactile, plots. Curated trims are honoured (see `trim`).")
    view.add_argument("episodes", nargs="+", metavar="EPISODE")
    mode = view.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true", help="serve the web viewer on localhost instead of spawning one")
    mode.add_argument("--save", metavar="OUT", help="write an .rrd instead (headless); a folder for several episodes")
    view.add_argument("--untrimmed", action="store_true", help="show the whole episode, ignoring its curated trim")
    view.add_argument("--full-depth", action="store_true", help="log every depth frame at full resolution (default: "
                      f"every {defaults.depth_image_every}. frame, every {defaults.depth_image_stride}. pixel)")
    view.add_argument("--port", type=int, default=defaults.web_port, help="web viewer port (default %(default)s)")
    view.add_argument("--grpc-port", type=int, default=defaults.grpc_port, help="Rerun gRPC port (default %(default)s)")
    view.add_argument("--no-browser", action="store_true", help="with --web: do not open a browser")
    view.set_defaults(func=cmd_view)

    _config_arguments(view, "ViewConfig in viewer/config.py", "depth_image_every=2")
    index = sub.add_parser("index", help="scan a dataset into its curation index (incremental)",
                           description="Scan every .mcap under DATASET into DATASET/adaptac_index.sqlite: task, "
                                       "operator, duration, rates, drops, skews, quality flags. Unchanged files are "
                                       "skipped (size, mtime, SHA-256); damaged files are recorded with the reason.")
    index.add_argument("dataset", metavar="DATASET")
    index.add_argument("--rebuild", action="store_true", help="re-analyse every episode (labels and trims are kept)")
    index.add_argument("--jobs", type=int, default=1, help="analyse in this many processes (default 1)")
    index.add_argument("--quiet", action="store_true", help="no line per analysed episode")
    _config_arguments(index, "IndexConfig in viewer/config.py", "quality.max_stamp_skew_ms=10")
    index.set_defaults(func=cmd_index)

    label = sub.add_parser("label", help="label episodes success/failure/discard, tag them, note them")
    label.add_argument("episodes", nargs="+", metavar="EPISODE")
    which = label.add_mutually_exclusive_group()
    which.add_argument("--success", action="store_true")
    which.add_argument("--failure", action="store_true")
    which.add_argument("--discard", action="store_true", help="never used for training")
    label.add_argument("--clear", action="store_true", help="remove the label")
    label.add_argument("--tag", action="append", metavar="T", help="add a tag (repeatable)")
    label.add_argument("--untag", action="append", metavar="T", help="remove a tag (repeatable)")
    label.add_argument("--note", metavar="N", help="set the note")
    label.set_defaults(func=cmd_label)

    trim = sub.add_parser("trim", help="trim an episode non-destructively (stored in the index, honoured by readers)")
    trim.add_argument("episode", metavar="EPISODE")
    trim.add_argument("--start", type=float, metavar="S", help="keep from S seconds after the episode start")
    trim.add_argument("--end", type=float, metavar="S", help="keep until S seconds after the episode start")
    trim.add_argument("--clear", action="store_true", help="remove the trim")
    trim.set_defaults(func=cmd_trim)

    ls = sub.add_parser("ls", help="list a dataset's indexed episodes as a table")
    ls.add_argument("dataset", metavar="DATASET")
    ls.add_argument("--task", metavar="T")
    ls.add_argument("--label", metavar="L", choices=("success", "failure", "discard", "unlabelled"))
    ls.add_argument("--flag", metavar="F", help="only episodes with this quality flag, e.g. dropped_frames")
    ls.set_defaults(func=cmd_ls)

    rev = sub.add_parser("review", help="walk the unlabelled episodes: show each in Rerun, ask for the label")
    rev.add_argument("dataset", metavar="DATASET")
    shown = rev.add_mutually_exclusive_group()
    shown.add_argument("--web", action="store_true", help="show episodes in the web viewer")
    shown.add_argument("--no-viewer", action="store_true", help="terminal only (summary and flags)")
    rev.add_argument("--port", type=int, default=defaults.web_port, help="web viewer port (default %(default)s)")
    rev.add_argument("--no-browser", action="store_true", help="with --web: do not open a browser")
    rev.set_defaults(func=cmd_review)

    report = sub.add_parser("report", help="write an HTML report of a dataset (durations, labels, forces, drops), or "
                                           "the attention plot (PNG) of one policy rollout")
    report.add_argument("dataset", metavar="DATASET | EPISODE.mcap",
                        help="a dataset folder, or a rollout recorded by eval/run-policy (its visual vs tactile "
                             "attention over the task's stages, as plot-attention)")
    report.add_argument("--output", dest="out", metavar="FILE",
                        help="output file (default DATASET/curation_report.html, or EPISODE.attention.png)")
    report.set_defaults(func=cmd_report)
