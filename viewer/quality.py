"""Automatic quality checks of one episode, stored as flags in the curation index.

Flags: dropped_frames, stream_gap, excessive_skew, tracking_loss, tactile_saturation, tactile_nan, idle_start,
idle_end (both with a suggested trim), no_motion, too_short, incomplete, disconnected. Each flag's detail names the
stream, the measured value and the threshold it crossed (thresholds: `viewer.config.QualityConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.summary import EpisodeSummary, summarize
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, PAD_NAMES, TAXELS_PER_PAD
from viewer.config import QualityConfig

# Bump when the checks change: the index re-analyses episodes analysed by an older version.
ANALYZER_VERSION = 1

FLAG_NAMES = ("dropped_frames", "stream_gap", "excessive_skew", "tracking_loss", "tactile_saturation", "tactile_nan",
              "idle_start", "idle_end", "no_motion", "too_short", "incomplete", "disconnected")
# Streams whose gaps matter (sensors and the commands the robot received); calibration and stats are not streams.
_GAP_EXEMPT_SUFFIXES = ("/calibration",)
_GAP_EXEMPT_TOPICS = (schema.TOPIC_RECORDER_STATS,)
_SMALL_TOPICS = (schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_STATE,
                 schema.TOPIC_ARM_COMMAND, schema.TOPIC_OPERATOR_HAND, schema.TOPIC_RETARGET_DIAGNOSTICS)


@dataclass(frozen=True)
class Flag:
    name: str
    detail: str
    value: float | None = None


@dataclass
class EpisodeAnalysis:
    summary: EpisodeSummary
    flags: list[Flag] = field(default_factory=list)
    suggested_trim: tuple[float | None, float | None] | None = None  # seconds from the episode start
    force_profile: list[tuple[float, float]] = field(default_factory=list)  # (s, total normal force N)
    tracking_loss_ratio: float | None = None


def _stream_gaps(times: dict[str, np.ndarray], start_ns: int, end_ns: int, cfg: QualityConfig) -> list[Flag]:
    flags = []
    for topic, t in sorted(times.items()):
        if topic in _GAP_EXEMPT_TOPICS or topic.endswith(_GAP_EXEMPT_SUFFIXES) or len(t) < 3:
            continue
        diffs = np.diff(t)
        period_s = float(np.median(diffs)) / 1e9
        limit_s = max(cfg.min_gap_s, cfg.gap_periods * period_s)
        worst = int(np.argmax(diffs))
        if diffs[worst] / 1e9 > limit_s:
            flags.append(Flag("stream_gap", f"{topic}: no message for {diffs[worst] / 1e9:.2f} s at "
                                            f"{(t[worst] - start_ns) / 1e9:.2f} s (limit {limit_s:.2f} s)",
                              diffs[worst] / 1e9))
        late, early = (t[0] - start_ns) / 1e9, (end_ns - t[-1]) / 1e9
        if late > limit_s:
            flags.append(Flag("stream_gap", f"{topic}: first message {late:.2f} s after the episode start "
                                            f"(limit {limit_s:.2f} s)", late))
        if early > limit_s:
            flags.append(Flag("stream_gap", f"{topic}: last message {early:.2f} s before the episode end "
                                            f"(limit {limit_s:.2f} s)", early))
    return flags


def _speeds(t_ns: np.ndarray, values: np.ndarray, edges_ns: np.ndarray, kind: str) -> np.ndarray:
    """Per-bin speed of a signal sampled at t_ns: joints -> max |dq/dt| (rad/s), position -> |dx/dt| (m/s)."""
    if len(t_ns) < 2:
        return np.zeros(len(edges_ns) - 1)
    at_edges = np.stack([np.interp(edges_ns, t_ns, values[:, k]) for k in range(values.shape[1])], axis=1)
    step = np.diff(at_edges, axis=0) / (np.diff(edges_ns)[:, None] / 1e9)
    return np.abs(step).max(axis=1) if kind == "joints" else np.linalg.norm(step, axis=1)


def _idle(signals: dict, start_ns: int, end_ns: int, duration_s: float, cfg: QualityConfig):
    """-> (flags, suggested trim) from when commanded (else measured) hand or arm motion starts and stops."""
    bin_ns = int(cfg.activity_bin_s * 1e9)
    if end_ns - start_ns < 2 * bin_ns or not signals:
        return [], None
    edges = np.arange(start_ns, end_ns + 1, bin_ns, dtype=np.int64)
    active = np.zeros(len(edges) - 1, dtype=bool)
    for kind, (t, values, threshold) in signals.items():
        active |= _speeds(t, values, edges, "joints" if kind == "hand" else "position") > threshold
    if not active.any():
        return [Flag("no_motion", f"neither the hand nor the arm moves in {duration_s:.1f} s (thresholds "
                                  f"{cfg.idle_joint_speed_radps} rad/s, {cfg.idle_tcp_speed_mps} m/s)")], None
    first, last = int(np.argmax(active)), len(active) - 1 - int(np.argmax(active[::-1]))
    idle_start_s = (edges[first] - start_ns) / 1e9
    idle_end_s = (end_ns - edges[last + 1]) / 1e9
    flags, trim_start, trim_end = [], None, None
    if idle_start_s >= cfg.min_idle_s:
        trim_start = round(max(0.0, idle_start_s - cfg.trim_margin_s), 3)
        flags.append(Flag("idle_start", f"no motion for the first {idle_start_s:.2f} s (suggested trim start "
                                        f"{trim_start:.2f} s)", idle_start_s))
    if idle_end_s >= cfg.min_idle_s:
        trim_end = round(min(duration_s, duration_s - idle_end_s + cfg.trim_margin_s), 3)
        flags.append(Flag("idle_end", f"no motion for the last {idle_end_s:.2f} s (suggested trim end "
                                      f"{trim_end:.2f} s)", idle_end_s))
    return flags, ((trim_start, trim_end) if flags else None)


def analyze(episode: Episode, config: QualityConfig = QualityConfig()) -> EpisodeAnalysis:
    """Summarise (rates, drops, skews) and check one episode. Raises EpisodeError for a damaged file."""
    cfg = config
    summary = summarize(episode)
    analysis = EpisodeAnalysis(summary)
    flags = analysis.flags
    start_ns, end_ns = episode.window_ns
    # One pass: every message's log time (gaps) and the small topics' payloads (content checks).
    times: dict[str, list[int]] = {}
    payloads: dict[str, list[bytes]] = {t: [] for t in _SMALL_TOPICS}
    for sample in episode.messages(decode=False):
        times.setdefault(sample.topic, []).append(sample.log_time_ns)
        if sample.topic in payloads:
            payloads[sample.topic].append(sample.message)
    arrays = {t: np.asarray(v, dtype=np.int64) for t, v in times.items()}

    if summary.total_dropped:
        per_topic = ", ".join(f"{t} {s.dropped}" for t, s in sorted(summary.topics.items()) if s.dropped)
        flags.append(Flag("dropped_frames", f"{summary.total_dropped} samples dropped ({per_topic})",
                          float(summary.total_dropped)))
    flags += _stream_gaps(arrays, start_ns, end_ns, cfg)
    worst_stamp = max(summary.topics.values(), key=lambda s: s.stamp_skew_max_ms, default=None)
    if worst_stamp is not None and worst_stamp.stamp_skew_max_ms > cfg.max_stamp_skew_ms:
        detail = (f"{worst_stamp.topic}: host receive - device stamp up to {worst_stamp.stamp_skew_max_ms:.1f} ms "
                  f"(limit {cfg.max_stamp_skew_ms} ms)")
        flags.append(Flag("excessive_skew", detail, worst_stamp.stamp_skew_max_ms))
    worst_align = max(summary.topics.values(), key=lambda s: s.align_skew_max_ms, default=None)
    if worst_align is not None and worst_align.align_skew_max_ms > cfg.max_align_skew_ms:
        flags.append(Flag("excessive_skew", f"{worst_align.topic}: nearest sample up to "
                                            f"{worst_align.align_skew_max_ms:.1f} ms away on the policy-rate grid "
                                            f"(limit {cfg.max_align_skew_ms:.0f} ms)", worst_align.align_skew_max_ms))

    decoded = {t: [schema.message_type_for_topic(t).FromString(p) for p in v] for t, v in payloads.items() if v}
    # tracking loss: the tracker's own flag, else the retargeter's
    operator = decoded.get(schema.TOPIC_OPERATOR_HAND)
    retarget = decoded.get(schema.TOPIC_RETARGET_DIAGNOSTICS)
    lost = [not m.tracked for m in operator] if operator else ([m.tracking_lost for m in retarget] if retarget else [])
    if lost:
        ratio = float(np.mean(lost))
        analysis.tracking_loss_ratio = ratio
        if ratio > cfg.max_tracking_loss_ratio:
            source = schema.TOPIC_OPERATOR_HAND if operator else schema.TOPIC_RETARGET_DIAGNOSTICS
            flags.append(Flag("tracking_loss", f"hand not tracked in {ratio:.0%} of {source} frames (limit "
                                               f"{cfg.max_tracking_loss_ratio:.0%})", ratio))
    # tactile: NaN, invalid pads, saturation; and the force profile for the report
    tactile = decoded.get(schema.TOPIC_TACTILE)
    if tactile:
        size = NUM_PADS * TAXELS_PER_PAD * FORCE_AXES
        forces = np.array([np.asarray(m.forces, np.float32) if len(m.forces) == size else np.full(size, np.nan)
                           for m in tactile]).reshape(len(tactile), NUM_PADS, TAXELS_PER_PAD, FORCE_AXES)
        valid = np.array([list(m.valid) if len(m.valid) == NUM_PADS else [True] * NUM_PADS for m in tactile])
        nan_frames = int((~np.isfinite(forces)).any(axis=(1, 2, 3)).sum())
        invalid = (~valid).sum(axis=0)
        if nan_frames or invalid.any():
            pads = ", ".join(f"{PAD_NAMES[p]} {int(n)}" for p, n in enumerate(invalid) if n)
            flags.append(Flag("tactile_nan", f"{nan_frames} of {len(tactile)} tactile frames hold NaN"
                              + (f"; frames with invalid pads: {pads}" if pads else ""), float(nan_frames)))
        finite = np.nan_to_num(forces, nan=0.0)
        saturated = ((finite[..., 2] >= cfg.saturation_normal_n)
                     | (np.abs(finite[..., :2]) >= cfg.saturation_shear_n).any(axis=-1)).any(axis=(1, 2))
        ratio = float(saturated.mean())
        if ratio > cfg.max_saturated_frame_ratio:
            flags.append(Flag("tactile_saturation", f"{ratio:.1%} of tactile frames have a taxel at the sensor's "
                                                    f"range (normal >= {cfg.saturation_normal_n} N or |shear| >= "
                                                    f"{cfg.saturation_shear_n} N; limit "
                                                    f"{cfg.max_saturated_frame_ratio:.0%})", ratio))
        normal = finite[..., 2].sum(axis=(1, 2))
        t_s = (arrays[schema.TOPIC_TACTILE] - episode.start_ns) / 1e9
        bins = np.floor(t_s * cfg.force_profile_rate_hz).astype(np.int64)
        profile = {}
        for b, f in zip(bins, normal):
            profile[b] = max(profile.get(b, 0.0), float(f))
        analysis.force_profile = [(round(b / cfg.force_profile_rate_hz, 3), round(f, 4))
                                  for b, f in sorted(profile.items())]
    # idle start and end, on the command where there is one (a still arm can hold a noisy state)
    signals = {}
    for kind, command, state, threshold in (
            ("hand", schema.TOPIC_HAND_COMMAND, schema.TOPIC_HAND_STATE, cfg.idle_joint_speed_radps),
            ("arm", schema.TOPIC_ARM_COMMAND, schema.TOPIC_ARM_STATE, cfg.idle_tcp_speed_mps)):
        topic = command if decoded.get(command) else state
        messages = decoded.get(topic)
        if not messages:
            continue
        if kind == "hand":
            width = len(messages[0].position)
            values = np.array([m.position if len(m.position) == width else [np.nan] * width for m in messages])
        else:
            field_name = "tcp_target" if topic == command else "tcp_pose"
            values = np.array([list(getattr(m, field_name))[:3] or [np.nan] * 3 for m in messages])
        ok = np.isfinite(values).all(axis=1)
        signals[kind] = (arrays[topic][ok], values[ok], threshold)
    idle_flags, analysis.suggested_trim = _idle(signals, start_ns, end_ns, episode.duration_s, cfg)
    flags += idle_flags
    if summary.duration_s < cfg.min_duration_s:
        flags.append(Flag("too_short", f"{summary.duration_s:.2f} s long (minimum {cfg.min_duration_s} s)",
                          summary.duration_s))
    if not summary.complete:
        flags.append(Flag("incomplete", "no end record of a clean stop (a repaired recording, or the recorder "
                                        "crashed)"))
    for topic in summary.disconnected:
        flags.append(Flag("disconnected", f"{topic} disconnected during the recording"))
    return analysis
