"""Training metrics: one row per logged step, appended to metrics.jsonl and metrics.csv, drawn into loss.png."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

# Columns of the CSV, in order; a row's other keys go to the JSONL only.
CSV_COLUMNS = (
    "step", "epoch", "lr", "loss", "action_loss", "force_loss", "contact_loss", "attention_tactile",
    "force_loss_scale", "grad_norm", "skipped_steps", "step_time_s", "samples_per_s",
)
LOSS_KEYS = ("loss", "action_loss", "force_loss", "contact_loss")


class MetricsLog:
    def __init__(self, directory: str | Path, resume_step: int | None = None):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.jsonl = self.directory / "metrics.jsonl"
        self.csv = self.directory / "metrics.csv"
        self.png = self.directory / "loss.png"
        if resume_step is None:
            for path in (self.jsonl, self.csv):
                path.unlink(missing_ok=True)
        else:
            self._truncate(resume_step)

    def _truncate(self, step: int) -> None:
        """Drop rows logged after the checkpoint being resumed (a crash after it re-runs those steps)."""
        rows = [r for r in self.rows() if r["step"] <= step]
        self.jsonl.write_text("".join(json.dumps(r) + "\n" for r in rows))
        with self.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, CSV_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    def rows(self) -> list[dict]:
        if not self.jsonl.exists():
            return []
        return [json.loads(line) for line in self.jsonl.read_text().splitlines() if line.strip()]

    def append(self, row: dict) -> None:
        with self.jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
        new = not self.csv.exists() or self.csv.stat().st_size == 0
        with self.csv.open("a", newline="") as f:
            writer = csv.DictWriter(f, CSV_COLUMNS, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def plot(self, title: str = "") -> Path | None:
        rows = self.rows()
        if not rows:
            return None
        return plot_rows(rows, self.png, title)


def plot_rows(rows: list[dict], path: Path, title: str = "") -> Path:
    """Losses (log scale) and learning rate over steps; matplotlib (Agg) when installed, else drawn with cv2."""
    steps = [r["step"] for r in rows]
    series = {
        k: [r.get(k, math.nan) for r in rows]
        for k in LOSS_KEYS
        if any(isinstance(r.get(k), (int, float)) and math.isfinite(r[k]) and r[k] > 0 for r in rows)
    }
    lr = [r.get("lr", math.nan) for r in rows]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_cv2(steps, series, path)
    fig, (ax, ax_lr) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": (3, 1)})
    for name, values in series.items():
        ax.plot(steps, values, label=name, linewidth=1)
    ax.set_yscale("log")
    ax.set_ylabel("loss")
    ax.legend(loc="upper right")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title)
    ax_lr.plot(steps, lr, color="black", linewidth=1)
    ax_lr.set_ylabel("lr")
    ax_lr.set_xlabel("step")
    ax_lr.grid(True, alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path


def _plot_cv2(steps, series, path: Path) -> Path:
    import cv2
    import numpy as np

    width, height, margin = 800, 500, 50
    image = np.full((height, width, 3), 255, np.uint8)
    values = [v for vs in series.values() for v in vs if isinstance(v, float) and v > 0 and math.isfinite(v)]
    if values and len(steps) > 1:
        lo, hi = math.log10(min(values)), math.log10(max(values))
        hi = hi if hi > lo else lo + 1
        s0, s1 = min(steps), max(steps)
        colours = [(200, 80, 30), (30, 140, 30), (30, 30, 200), (150, 30, 150)]
        for (name, vs), colour in zip(series.items(), colours):
            pts = [
                (margin + (s - s0) / max(1, s1 - s0) * (width - 2 * margin),
                 height - margin - (math.log10(v) - lo) / (hi - lo) * (height - 2 * margin))
                for s, v in zip(steps, vs) if isinstance(v, float) and v > 0 and math.isfinite(v)
            ]
            if len(pts) > 1:
                cv2.polylines(image, [np.array(pts, np.int32)], False, colour, 1, cv2.LINE_AA)
            cv2.putText(image, name, (width - 200, 30 + 20 * list(series).index(name)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, colour, 1, cv2.LINE_AA)
        cv2.putText(image, f"log10 loss {lo:.2f}..{hi:.2f}, steps {s0}..{s1}", (margin, 30),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), image)
    return path
