"""`adaptac-collect report DATASET`: one self-contained HTML page (inline SVG plots, no scripts, no network) with
episode durations, labels per task, force profiles, drops and flags, and a table of every episode."""

from __future__ import annotations

import datetime as dt
import html
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from adaptac_collect.errors import AdaptacError
from viewer.index import LABELS, UNLABELLED, CurationIndex, EpisodeRecord

REPORT_FILENAME = "curation_report.html"
LABEL_COLORS = {"success": "#2e9d4f", "failure": "#d1495b", "discard": "#8d8d8d", UNLABELLED: "#5b8bd9"}
DAMAGED_COLOR = "#e08a1e"
DROPS_COLOR = "#d1495b"
BAR_COLOR = "#5b8bd9"
FLAG_COLOR = "#e08a1e"
MAX_FORCE_PROFILES = 60  # lines beyond this make the plot unreadable


@dataclass(frozen=True)
class PlotStyle:
    width: int = 640
    height: int = 260
    margin_left: int = 56
    margin_right: int = 16
    margin_top: int = 44
    margin_bottom: int = 44
    font: str = "12px sans-serif"
    ticks: int = 5


STYLE = PlotStyle()


def _nice_ticks(lo: float, hi: float, count: int) -> list[float]:
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(count, 1)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = min((m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw), default=raw)
    first = math.floor(lo / step) * step
    ticks, value = [round(first, 10)], first
    while value < hi - step * 1e-9:  # the last tick is at or above hi, so nothing is drawn off the top
        value += step
        ticks.append(round(value, 10))
    return ticks


class _Plot:
    """A minimal SVG plot: axes with ticks, then bars or polylines in data coordinates."""

    def __init__(self, title: str, x_range, y_range, x_label: str, y_label: str, style: PlotStyle = STYLE):
        self.s = style
        self.parts: list[str] = []
        self.x0, self.x1 = x_range
        y_ticks = _nice_ticks(y_range[0], y_range[1], style.ticks)
        self.y0, self.y1 = y_ticks[0], y_ticks[-1]
        if self.x1 <= self.x0:
            self.x1 = self.x0 + 1.0
        s = style
        self.parts.append(f'<text x="{s.width / 2}" y="16" text-anchor="middle" font-weight="bold">'
                          f'{html.escape(title)}</text>')
        for tick in y_ticks:
            y = self.py(tick)
            self.parts.append(f'<line x1="{s.margin_left}" x2="{s.width - s.margin_right}" y1="{y:.1f}" y2="{y:.1f}" '
                              f'stroke="#e4e4e4"/><text x="{s.margin_left - 6}" y="{y + 4:.1f}" text-anchor="end">'
                              f'{tick:g}</text>')
        self.parts.append(f'<text x="14" y="{s.height / 2}" transform="rotate(-90 14 {s.height / 2})" '
                          f'text-anchor="middle">{html.escape(y_label)}</text>')
        self.parts.append(f'<text x="{(s.margin_left + s.width - s.margin_right) / 2}" y="{s.height - 6}" '
                          f'text-anchor="middle">{html.escape(x_label)}</text>')
        self.parts.append(f'<line x1="{s.margin_left}" x2="{s.width - s.margin_right}" y1="{self.py(self.y0):.1f}" '
                          f'y2="{self.py(self.y0):.1f}" stroke="#333"/>')

    def px(self, x: float) -> float:
        s = self.s
        return s.margin_left + (x - self.x0) / (self.x1 - self.x0) * (s.width - s.margin_left - s.margin_right)

    def py(self, y: float) -> float:
        s = self.s
        return s.height - s.margin_bottom - (y - self.y0) / (self.y1 - self.y0) * (
            s.height - s.margin_top - s.margin_bottom)

    def x_ticks(self, ticks) -> None:
        for value, label in ticks:
            x = self.px(value)
            self.parts.append(f'<text x="{x:.1f}" y="{self.s.height - self.s.margin_bottom + 14}" '
                              f'text-anchor="middle">{html.escape(str(label))}</text>')

    def bar(self, x_lo: float, x_hi: float, y_lo: float, y_hi: float, color: str, tooltip: str) -> None:
        x, w = self.px(x_lo), self.px(x_hi) - self.px(x_lo)
        y, h = self.py(y_hi), self.py(y_lo) - self.py(y_hi)
        self.parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{max(w, 0.5):.1f}" height="{max(h, 0):.1f}" '
                          f'fill="{color}"><title>{html.escape(tooltip)}</title></rect>')

    def line(self, xs, ys, color: str, tooltip: str) -> None:
        points = " ".join(f"{self.px(x):.1f},{self.py(y):.1f}" for x, y in zip(xs, ys))
        self.parts.append(f'<polyline points="{points}" fill="none" stroke="{color}" stroke-width="1.2" '
                          f'stroke-opacity="0.8"><title>{html.escape(tooltip)}</title></polyline>')

    def legend(self, entries: list[tuple[str, str]]) -> None:
        x = self.s.width - self.s.margin_right - 110 * len(entries)
        for k, (name, color) in enumerate(entries):
            self.parts.append(f'<rect x="{x + 110 * k}" y="24" width="10" height="10" fill="{color}"/>'
                              f'<text x="{x + 110 * k + 14}" y="33">{html.escape(name)}</text>')

    def svg(self) -> str:
        s = self.s
        return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{s.width}" height="{s.height}" '
                f'style="font:{s.font}">' + "".join(self.parts) + "</svg>")


def _empty(title: str) -> str:
    return f"<p><b>{html.escape(title)}</b>: no data.</p>"


def durations_plot(records: list[EpisodeRecord]) -> str:
    durations = [r.duration_s for r in records if r.duration_s is not None]
    if not durations:
        return _empty("Episode durations")
    lo, hi = 0.0, max(durations)
    bins = max(1, min(20, int(math.sqrt(len(durations))) + 1))
    width = (hi - lo) / bins if hi > lo else 1.0
    counts = Counter(min(int((d - lo) / width), bins - 1) for d in durations)
    plot = _Plot(f"Episode durations ({len(durations)} episodes)", (lo, lo + bins * width), (0, max(counts.values())),
                 "duration (s)", "episodes")
    for b in range(bins):
        plot.bar(lo + b * width, lo + (b + 0.98) * width, 0, counts.get(b, 0), BAR_COLOR,
                 f"{lo + b * width:.1f}-{lo + (b + 1) * width:.1f} s: {counts.get(b, 0)}")
    plot.x_ticks([(lo + b * width, f"{lo + b * width:.0f}") for b in range(0, bins + 1, max(1, bins // 6))])
    return plot.svg()


def labels_plot(records: list[EpisodeRecord]) -> str:
    tasks = sorted({r.task or "?" for r in records})
    if not tasks:
        return _empty("Labels per task")
    categories = [*LABELS, UNLABELLED]
    counts = {t: Counter((r.label or UNLABELLED) for r in records if (r.task or "?") == t) for t in tasks}
    top = max(sum(c.values()) for c in counts.values())
    plot = _Plot("Labels per task", (0, len(tasks)), (0, top), "task", "episodes")
    for k, task in enumerate(tasks):
        base = 0
        for label in categories:
            n = counts[task].get(label, 0)
            if n:
                plot.bar(k + 0.15, k + 0.85, base, base + n, LABEL_COLORS[label], f"{task}: {n} {label}")
                base += n
    plot.x_ticks([(k + 0.5, task) for k, task in enumerate(tasks)])
    plot.legend([(label, LABEL_COLORS[label]) for label in categories])
    return plot.svg()


def force_plot(records: list[EpisodeRecord]) -> str:
    profiles = [r for r in records if r.force_profile][:MAX_FORCE_PROFILES]
    if not profiles:
        return _empty("Force profiles")
    t_max = max(p[-1][0] for r in profiles for p in [r.force_profile])
    f_max = max(f for r in profiles for _, f in r.force_profile)
    plot = _Plot("Force profiles: total normal force over the pads", (0, t_max), (0, max(f_max, 1e-3)),
                 "time since episode start (s)", "force (N)")
    for r in profiles:
        xs, ys = zip(*r.force_profile)
        plot.line(xs, ys, LABEL_COLORS[r.label or UNLABELLED], f"{r.path} ({r.label or UNLABELLED})")
    plot.x_ticks([(t, f"{t:g}") for t in _nice_ticks(0, t_max, 6) if t <= t_max])
    plot.legend([(label, LABEL_COLORS[label]) for label in (*LABELS, UNLABELLED)])
    return plot.svg()


def drops_plot(records: list[EpisodeRecord]) -> str:
    if not records:
        return _empty("Drops per episode")
    drops = [r.total_dropped or 0 for r in records]
    plot = _Plot(f"Dropped samples per episode (total {sum(drops)})", (0, len(records)), (0, max(max(drops), 1)),
                 "episode (path order)", "samples dropped")
    for k, (r, n) in enumerate(zip(records, drops)):
        color = DAMAGED_COLOR if r.status != "ok" else DROPS_COLOR
        plot.bar(k + 0.1, k + 0.9, 0, n if r.status == "ok" else max(max(drops), 1) * 0.05, color,
                 f"{r.path}: {n} dropped" + ("" if r.status == "ok" else f" ({r.status})"))
    plot.legend([("dropped", DROPS_COLOR), ("damaged file", DAMAGED_COLOR)])
    return plot.svg()


def flags_plot(records: list[EpisodeRecord]) -> str:
    counts = Counter(flag for r in records for flag in {f for f, _ in r.flags})
    if not counts:
        return "<p><b>Quality flags</b>: none raised.</p>"
    names = sorted(counts)
    plot = _Plot("Episodes per quality flag", (0, len(names)), (0, max(counts.values())), "flag", "episodes")
    for k, name in enumerate(names):
        plot.bar(k + 0.15, k + 0.85, 0, counts[name], FLAG_COLOR, f"{name}: {counts[name]}")
    plot.x_ticks([(k + 0.5, name) for k, name in enumerate(names)])
    return plot.svg()


def _table(records: list[EpisodeRecord]) -> str:
    head = "".join(f"<th>{h}</th>" for h in ("episode", "status", "task", "operator", "duration s", "drops", "label",
                                             "tags", "trim", "flags"))
    rows = []
    for r in records:
        trim = "" if not r.trim else f"{r.trim[0] if r.trim[0] is not None else ''}..{r.trim[1] or ''}"
        flags = "<br>".join(f"<b>{html.escape(f)}</b> {html.escape(d)}" for f, d in r.flags)
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in (
            html.escape(r.path), html.escape(r.status), html.escape(r.task or ""), html.escape(r.operator or ""),
            f"{r.duration_s:.2f}" if r.duration_s is not None else "", r.total_dropped if r.total_dropped is not None
            else "", f'<span style="color:{LABEL_COLORS[r.label or UNLABELLED]}">{r.label or UNLABELLED}</span>',
            html.escape(", ".join(r.tags)), trim, flags)) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def build_report(index: CurationIndex) -> str:
    records = index.records()
    ok = [r for r in records if r.status == "ok"]
    labels = Counter(r.label or UNLABELLED for r in ok)
    total_s = sum(r.duration_s or 0 for r in ok)
    summary = (f"{len(records)} episodes ({len(records) - len(ok)} damaged), {total_s / 60:.1f} min of readable data; "
               + ", ".join(f"{labels.get(label, 0)} {label}" for label in (*LABELS, UNLABELLED)))
    plots = "".join(f'<div class="plot">{svg}</div>' for svg in (
        durations_plot(ok), labels_plot(ok), force_plot(ok), drops_plot(records), flags_plot(records)))
    stamp = dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>adaptac curation report: {html.escape(index.root.name)}</title>
<style>
body {{ font: 14px sans-serif; margin: 24px; color: #222; }}
.plot {{ display: inline-block; margin: 8px; border: 1px solid #ddd; }}
table {{ border-collapse: collapse; margin-top: 16px; font-size: 12px; }}
td, th {{ border: 1px solid #ccc; padding: 3px 6px; vertical-align: top; text-align: left; }}
</style></head><body>
<h1>Curation report: {html.escape(str(index.root))}</h1>
<p>{html.escape(summary)}. Generated {html.escape(stamp)} from {html.escape(index.path.name)}.</p>
{plots}
<h2>Episodes</h2>
{_table(records)}
</body></html>
"""


def write_report(index: CurationIndex, output: Path | None = None) -> Path:
    output = Path(output) if output else index.root / REPORT_FILENAME
    output.write_text(build_report(index), encoding="utf-8")
    return output


# ---- attention over the stages of a rollout (`adaptac-collect plot-attention EPISODE`) ---------------------------
ATTENTION_COLORS = {"visual": "#7b4fa0", "tactile": "#2f6fd0"}  # the paper's attention bars: purple, blue
STAGE_SHADES = {"reach": "#f2f2f2", "contact": "#fde9c9", "manipulate": "#dcefdc"}
ATTENTION_PLOT_SIZE_IN = (8.0, 4.5)
ATTENTION_PLOT_DPI = 120
ATTENTION_NARROW_STAGE = 0.12  # of the time axis: a stage shorter than this has its label raised


class AttentionPlotError(AdaptacError, ValueError):
    """An episode has no attention to plot."""


@dataclass(frozen=True)
class AttentionTrace:
    """The fusion weights of one rollout: (N,) seconds from the episode start, (N, K) weights with K labels; the
    task check's stages as (stage, seconds it began) and its outcome (or None)."""

    episode: str
    times_s: list[float]
    weights: list[list[float]]
    labels: list[str]
    stages: list[tuple[str, float]]
    outcome: dict | None

    def stage_means(self) -> dict[str, list[float]]:
        """Mean weight per label over each stage's span (stages with no attention sample are left out)."""
        bounds = [t for _, t in self.stages[1:]] + [math.inf]
        out = {}
        for (stage, start), end in zip(self.stages, bounds):
            rows = [w for t, w in zip(self.times_s, self.weights) if start <= t < end]
            if rows:
                out[stage] = [sum(column) / len(rows) for column in zip(*rows)]
        return out


def read_attention(episode_path) -> AttentionTrace:
    import json

    from adaptac_collect.contract import schema
    from adaptac_collect.contract.reader import Episode

    with Episode(episode_path) as episode:
        start = episode.info.start_time_ns
        times, weights, labels = [], [], None
        for sample in episode.messages(schema.TOPIC_POLICY_ATTENTION):
            times.append((sample.log_time_ns - start) / 1e9)
            weights.append([float(w) for w in sample.message.weights])
            labels = labels or list(sample.message.labels)
        end = episode.end_record or {}
    if not times:
        raise AttentionPlotError(f"{episode_path} has no {schema.TOPIC_POLICY_ATTENTION} messages: record a rollout "
                                 "of a force-guided fusion variant (ours, ours_wo_ffpg, ...) with `eval` or "
                                 "`run-policy`")
    stages = [(name, (ns - start) / 1e9) for name, ns in json.loads(end.get("task_stages", "[]"))]
    outcome = json.loads(end["task_outcome"]) if end.get("task_outcome") else None
    return AttentionTrace(str(episode_path), times, weights, labels or [f"w{k}" for k in range(len(weights[0]))],
                          stages or [("rollout", 0.0)], outcome)


def write_attention_plot(episode_path, output=None) -> Path:
    """A PNG of the visual vs tactile attention of one rollout over time, its stages shaded, with the per-stage
    means written over each stage (as the paper's attention figure gives them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = read_attention(episode_path)
    output = Path(output) if output else Path(episode_path).with_suffix(".attention.png")
    fig, ax = plt.subplots(figsize=ATTENTION_PLOT_SIZE_IN, dpi=ATTENTION_PLOT_DPI)
    try:
        end_s = max(trace.times_s[-1], trace.stages[-1][1]) + 0.2
        bounds = [t for _, t in trace.stages[1:]] + [end_s]
        means = trace.stage_means()
        raised = False
        for (stage, start), stop in zip(trace.stages, bounds):
            ax.axvspan(start, stop, color=STAGE_SHADES.get(stage, "#eeeeee"), zorder=0)
            text = stage
            if stage in means:
                text += "\n" + " / ".join(f"{label[0]} {w:.2f}" for label, w in zip(trace.labels, means[stage]))
            # a stage too short for its label (a brief contact) gets its label raised, clear of its neighbours'
            raised = (stop - start) < ATTENTION_NARROW_STAGE * end_s and not raised
            ax.text((start + stop) / 2, 1.02 + (0.13 if raised else 0.0), text, ha="center", va="bottom", fontsize=8)
        for k, label in enumerate(trace.labels):
            ax.plot(trace.times_s, [w[k] for w in trace.weights], marker=".", label=label,
                    color=ATTENTION_COLORS.get(label))
        ax.set_xlim(0, end_s)
        ax.set_ylim(0, 1)
        ax.set_xlabel("time in the rollout (s)")
        ax.set_ylabel("attention weight")
        verdict = ""
        if trace.outcome:
            verdict = f" - {trace.outcome.get('task')}: {'success' if trace.outcome.get('success') else 'failure'}"
        ax.set_title(f"{Path(trace.episode).name}{verdict}", fontsize=9, pad=44)
        ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        output.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(output)
    finally:
        plt.close(fig)
    return output


def cmd_plot_attention(args) -> int:
    for episode in args.episodes:
        output = Path(args.out) / (Path(episode).stem + ".attention.png") if args.out else None
        print(f"wrote {write_attention_plot(episode, output)}")
    return 0


def register(sub) -> None:
    plot = sub.add_parser("plot-attention", help="PNG of a rollout's visual vs tactile attention over its stages",
                          description="Plot the force-guided fusion weights (/policy/attention) of recorded rollouts "
                                      "over time, the task check's stages (reach, contact, manipulate) shaded.")
    plot.add_argument("episodes", nargs="+", metavar="EPISODE")
    plot.add_argument("--out", metavar="DIR", help="folder for the PNGs (default: beside each episode)")
    plot.set_defaults(func=cmd_plot_attention)
