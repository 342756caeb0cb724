"""Retargeting benchmark: ours vs dex-retargeting 0.5.0 (DexPilot, LEAP right), batch path, tracker end to end.

    python benchmarks/retarget.py            # uses ../shared data next to the repo

Both online retargeters get the same keypoints frame by frame (in alternating blocks of 25 frames) and
the dex-retargeting `leap_hand_right_dexpilot.yml` settings: wrist `base`, the four `*_tip_head` links, scaling 1.6,
low-pass alpha 0.2. Errors are measured on what each would command (filtered outputs), with one kinematic model:
- tip-vector error: mean over frames and the 10 DexPilot vectors of || robot vector - 1.6 x human vector ||;
- DexPilot cost: the DexPilot objective without its regulariser (pinch projections included), mean over frames.
Goals: online median <= 0.2 x dex-retargeting's with error no worse; batch >= 2000 frames/s; end to end >= 0.9 x
MediaPipe alone on the same frames in the same run (the anchor, printed), with as many frames tracked, and >= 28 fps
(printed with MediaPipe in its own process, the default, and in the teleop process).
Then the arm target from the video: TCP jitter over a still stretch and time on a workspace limit, without / with the
wrist filter.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from retarget.config import MediaPipeConfig, RetargetConfig, TrackerConfig  # noqa: E402
from retarget.keypoints_io import load_keypoints  # noqa: E402
from retarget.optimizers import RetargetProblem, SeqRetargeter, retarget_batch  # noqa: E402

SHARED = REPO.parent / "shared"
BLOCK_FRAMES = 25
DEFAULTS = {
    "keypoints": SHARED / "data" / "human_hand" / "human_joint_right.pkl",
    "urdf": SHARED / "data" / "leap_hand" / "leap_hand_right.urdf",
    "video": SHARED / "data" / "human_hand" / "human_hand_video.mp4",
    "model": SHARED / "models" / "hand_landmarker.task",
}


def build_dex_retargeting(urdf: Path):
    """dex-retargeting's SeqRetargeting for LEAP right DexPilot, or (None, reason)."""
    try:
        from dex_retargeting.retargeting_config import RetargetingConfig
    except ImportError as exc:
        return None, f"dex-retargeting is not installed ({exc}); pip install dex-retargeting==0.5.0 torch six"
    try:
        cfg = RetargetingConfig(
            type="DexPilot",
            urdf_path=str(urdf),
            wrist_link_name="base",
            finger_tip_link_names=["thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head"],
            scaling_factor=1.6,
            low_pass_alpha=0.2,
        )
        return cfg.build(), None
    except Exception as exc:  # noqa: BLE001 - any failure of the reference just drops it from the table
        return None, f"dex-retargeting could not be set up with {urdf} ({exc})"


def errors(problem: RetargetProblem, keypoints: np.ndarray, qpos: np.ndarray) -> tuple[float, float]:
    """(mean tip-vector error in mm, mean DexPilot cost without the regulariser)."""
    layout = problem.references.layout
    robot = problem.objective.robot_vectors(qpos)
    human = layout.human_vectors(keypoints) * problem.config.dexpilot.scaling
    tip_error = float(np.mean(np.linalg.norm(robot - human, axis=-1))) * 1000.0
    refs, weights, _ = problem.references.sequence(keypoints - keypoints[:, :1], np.ones(len(keypoints), bool))
    cost = problem.objective.cost(qpos, refs, weights, qpos)  # anchor = q: regulariser term is 0
    return tip_error, float(np.mean(cost))


def bench_online(keypoints, urdf: Path):
    ours = SeqRetargeter(RetargetConfig())
    dex, reason = build_dex_retargeting(urdf)
    out_ours, out_dex, t_ours, t_dex, evals = [], [], [], [], []
    if dex is not None:
        indices = dex.optimizer.target_link_human_indices
        order = [list(dex.joint_names).index(name) for name in ours.joint_names]  # dex order -> ours, by name
    # Alternate blocks of frames between the two: machine load hits both alike, yet each runs with warm caches as
    # it would alone in a teleop loop (frame-by-frame interleaving slows whichever runs second by ~20%).
    for start in range(0, len(keypoints), BLOCK_FRAMES):
        block = keypoints[start : start + BLOCK_FRAMES]
        if dex is not None:
            for frame in block:
                ref = frame[indices[1]] - frame[indices[0]]
                tic = time.perf_counter()
                q = dex.retarget(ref)
                t_dex.append(time.perf_counter() - tic)
                out_dex.append(np.asarray(q)[order])
        for frame in block:
            tic = time.perf_counter()
            out_ours.append(ours.retarget(frame))
            t_ours.append(time.perf_counter() - tic)
            evals.append(ours.diagnostics.iterations)
    result = {"ours": (np.array(out_ours), np.array(t_ours), float(np.mean(evals)))}
    if dex is not None:
        result["dex"] = (np.array(out_dex), np.array(t_dex), None)
    return result, reason


def bench_batch(keypoints, repeats: int):
    problem = RetargetProblem.build(RetargetConfig())
    retarget_batch(keypoints[:32], problem=problem)  # warm up
    best, qpos = np.inf, None
    for _ in range(repeats):
        tic = time.perf_counter()
        qpos = retarget_batch(keypoints, problem=problem)
        best = min(best, time.perf_counter() - tic)
    return qpos, len(keypoints) / best


def bench_mediapipe_alone(video: Path, model: Path, max_frames: int | None, num_hands: int = 1):
    """The anchor: MediaPipe's HandLandmarker (VIDEO mode, the tracker's settings) alone on the video's frames; only
    the call is timed (`mp.Image` of the decoded frame + `detect_for_video`; decoding is outside the timer).
    -> (fps, frames, frames with a hand)."""
    import mediapipe as mp
    from mediapipe.tasks.python import vision
    from mediapipe.tasks.python.core.base_options import BaseOptions

    from retarget.trackers import VideoSource

    cfg = MediaPipeConfig()
    options = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(model)), running_mode=vision.RunningMode.VIDEO,
        num_hands=num_hands, min_hand_detection_confidence=cfg.min_hand_detection_confidence,
        min_hand_presence_confidence=cfg.min_hand_presence_confidence,
        min_tracking_confidence=cfg.min_tracking_confidence)
    elapsed, frames, tracked = 0.0, 0, 0
    with vision.HandLandmarker.create_from_options(options) as landmarker, VideoSource(video) as source:
        for frame in source:
            tic = time.perf_counter()  # from the decoded RGB array: wrapping it is part of calling MediaPipe
            image = mp.Image(image_format=mp.ImageFormat.SRGB, data=frame.rgb)
            result = landmarker.detect_for_video(image, frame.timestamp_ns // 1_000_000)
            elapsed += time.perf_counter() - tic
            frames += 1
            tracked += bool(result.hand_landmarks)
            if max_frames and frames >= max_frames:
                break
    return frames / elapsed, frames, tracked


def bench_end_to_end(video: Path, model: Path, max_frames: int | None, tracker_process: bool):
    """Teleop's own pipeline, as fast as it goes: the operator source (video decoded ahead on its thread, tracked on
    another: MediaPipe, in its own process or in this one, handedness check, wrist pose) feeding the retargeter
    (DexPilot, online, as the controller runs it) frame by frame. The tracker is built before the clock starts
    (a tracker process has started and loaded the model, as the in-process tracker has).
    -> (fps, frames, tracked, image size)."""
    from adaptac_collect.devices.base import DeviceDisconnected
    from adaptac_collect.session.operator_source import TrackedOperatorSource
    from adaptac_collect.session.teleop_config import OperatorSourceConfig
    from retarget.config import TrackerProcessConfig
    from retarget.trackers import VideoSource, make_tracker

    retargeter = SeqRetargeter(RetargetConfig())
    config = TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(model),
                                                     process=TrackerProcessConfig(enabled=tracker_process)))
    source_config = OperatorSourceConfig(buffer_frames=10_000, pace_files=False, max_frames=max_frames)
    video_source = VideoSource(video)
    size = f"{video_source.width}x{video_source.height}"
    source = TrackedOperatorSource(video_source, make_tracker(config), source_config)
    source.camera.close()  # no recording here: the images go nowhere
    frames = tracked = 0
    tic = time.perf_counter()
    source.start()
    try:
        while True:
            try:
                hand = source.read(5.0)
            except DeviceDisconnected:
                break
            retargeter.retarget_frame(hand)
            frames += 1
            tracked += hand.tracked
        elapsed = time.perf_counter() - tic
    finally:
        source.close()
    return frames / elapsed, frames, tracked, size


def bench_before(video: Path, model: Path, max_frames: int | None):
    """The pipeline as it was (the issue's "before"): two hands looked for (palm detection on every frame), decode,
    track and retarget one after the other in one thread. -> (fps, frames, tracked)."""
    from retarget.trackers import MediaPipeHandTracker, VideoSource

    retargeter = SeqRetargeter(RetargetConfig())
    config = TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(model), num_hands=2, two_hand_fallback=False))
    frames = tracked = 0
    with MediaPipeHandTracker(config) as tracker, VideoSource(video) as source:
        tic = time.perf_counter()
        for frame in source:
            hand = tracker.track(frame.rgb, frame.timestamp_ns)
            retargeter.retarget_frame(hand)
            frames += 1
            tracked += hand.tracked
            if max_frames and frames >= max_frames:
                break
        elapsed = time.perf_counter() - tic
    return frames / elapsed, frames, tracked


def bench_arm_target(video: Path, model: Path, still_window_frames: int):
    """The arm target while teleoperating from the video (monocular: no depth), without and with the wrist filter:
    TCP target jitter (std about its mean, mm per base axis) over the stillest stretch of the video (the window where
    the wrist pixel moves least), and the share of ticks the target sits on a workspace limit (within 1 mm)."""
    from adaptac_collect.session.teleop_config import TeleopConfig
    from retarget.config import WristFilterConfig
    from retarget.trackers import MediaPipeHandTracker, VideoSource
    from retarget.trackers.wrist_filter import WristPoseFilter
    from retarget.wrist_to_arm import WristToArm

    config = TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(model)))
    wrists, pixels, stamps, sources = [], [], [], []
    with MediaPipeHandTracker(config) as tracker, VideoSource(video) as source:
        for frame in source:
            hand = tracker.track(frame.rgb, frame.timestamp_ns)
            wrists.append(hand.wrist_pose_camera if hand.tracked else None)
            pixels.append(hand.keypoints_2d[0])
            stamps.append(frame.timestamp_ns)
            sources.append(hand.wrist_source)
    pixels = np.array(pixels)
    motion = [np.ptp(pixels[i:i + still_window_frames], axis=0).max()
              for i in range(len(pixels) - still_window_frames)]
    still = int(np.nanargmin(motion))
    arm_config = TeleopConfig().wrist_to_arm
    lo, hi = np.array(arm_config.workspace_min), np.array(arm_config.workspace_max)
    home = np.array([0.35, 0.0, 0.30, 0.7071067811865476, 0.0, 0.7071067811865476, 0.0])  # the sim rig's home
    rows = {}
    for name, filter_config in (("unfiltered", WristFilterConfig(enabled=False)), ("filtered", WristFilterConfig())):
        wrist_filter, arm = WristPoseFilter(filter_config), WristToArm(home, arm_config)
        arm.engage()
        tcp = []
        for wrist, stamp, how in zip(wrists, stamps, sources, strict=True):
            steady = None if wrist is None else wrist_filter(wrist, stamp, how)
            tcp.append(arm.update_vector(steady, steady is not None, arm_config.control_dt)[:3])
        tcp = np.array(tcp)
        on_limit = np.any((tcp <= lo + 1e-3) | (tcp >= hi - 1e-3), axis=1).mean()
        jitter = tcp[still:still + still_window_frames].std(axis=0) * 1000.0
        rows[name] = (jitter, float(on_limit))
    return rows, still, float(motion[still])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, path in DEFAULTS.items():
        parser.add_argument(f"--{name}", type=Path, default=path, help=f"default: {path}")
    parser.add_argument("--repeats", type=int, default=3, help="batch timing: best of this many runs")
    parser.add_argument("--e2e-frames", type=int, default=None, help="limit the end-to-end run to N frames")
    parser.add_argument("--skip-e2e", action="store_true", help="skip the tracker end-to-end run")
    parser.add_argument("--two-hands-anchor", action="store_true", help="also time MediaPipe with num_hands=2")
    parser.add_argument("--before", action="store_true",
                        help="also time the pipeline as it was (num_hands=2, sequential) against the same anchor")
    parser.add_argument("--skip-arm", action="store_true", help="skip the arm-target jitter / workspace-limit run")
    parser.add_argument("--still-window", type=int, default=30, help="frames of the still stretch (default 30)")
    args = parser.parse_args(argv)
    if not args.keypoints.is_file():
        parser.error(f"keypoint file {args.keypoints} not found (pass --keypoints)")
    keypoints = load_keypoints(args.keypoints)
    problem = RetargetProblem.build(RetargetConfig())

    print(f"machine: {_cpu_model()}, {_cpu_count()} CPU cores, Python {platform.python_version()}; "
          f"{len(keypoints)} frames of {args.keypoints.name}")  # fmt: skip
    online, reason = bench_online(keypoints, args.urdf)
    if reason:
        print(f"NOTE: {reason}; reporting ours only")
    rows = []
    for name, label in (("dex", "dex-retargeting 0.5.0 DexPilot (online)"), ("ours", "adaptac DexPilot (online)")):
        if name not in online:
            continue
        qpos, times, evals = online[name]
        tip, cost = errors(problem, keypoints, qpos)
        rows.append((label, f"{np.median(times) * 1e3:.3f}", f"{np.percentile(times, 95) * 1e3:.3f}",
                     f"{1.0 / np.mean(times):.0f}", f"{tip:.1f}", f"{cost:.4f}",
                     "" if evals is None else f"{evals:.1f}"))  # fmt: skip
    qpos_batch, batch_fps = bench_batch(keypoints, args.repeats)
    tip, cost = errors(problem, keypoints, qpos_batch)
    rows.append(("adaptac DexPilot (batch, offline)", "", "", f"{batch_fps:.0f}", f"{tip:.1f}", f"{cost:.4f}", ""))
    header = ("path", "median ms", "p95 ms", "frames/s", "tip-vec err mm", "DexPilot cost", "evals/frame")
    _table(header, rows)
    if "dex" in online:
        ratio = np.median(online["ours"][1]) / np.median(online["dex"][1])
        print(f"online median ratio ours / dex-retargeting: {ratio:.2f} (goal <= 0.20)")
    print(f"batch: {batch_fps:.0f} frames/s (goal >= 2000)")

    if not args.skip_e2e:
        if not (args.video.is_file() and args.model.is_file()):
            print(f"end to end: skipped ({args.video} or {args.model} missing)")
        else:
            # Teleop records while it tracks, and the recorder sets the interpreter's GIL switch interval for its
            # device loops (RecorderConfig.gil_switch_interval_s, process-wide): both sides run under it here.
            from adaptac_collect.session.recorder import RecorderConfig

            sys.setswitchinterval(RecorderConfig().gil_switch_interval_s)
            # anchor, ours (MediaPipe in its own process, the default; then in this process), anchor again:
            # machine load drifting over the run hits every side alike
            anchor = [bench_mediapipe_alone(args.video, args.model, args.e2e_frames)]
            fps, frames, tracked, size = bench_end_to_end(args.video, args.model, args.e2e_frames, True)
            in_process = bench_end_to_end(args.video, args.model, args.e2e_frames, False)
            anchor.append(bench_mediapipe_alone(args.video, args.model, args.e2e_frames))
            anchor_fps = float(np.mean([a[0] for a in anchor]))
            rows = [("MediaPipe HandLandmarker alone (1 hand, VIDEO mode; the anchor)", f"{anchor_fps:.1f}",
                     str(anchor[0][1]), str(anchor[0][2])),
                    (f"teleop pipeline end to end (decode {size} + track + DexPilot), MediaPipe in its own process",
                     f"{fps:.1f}", str(frames), str(tracked)),
                    ("the same, MediaPipe in the teleop process (mediapipe.process.enabled: false)",
                     f"{in_process[0]:.1f}", str(in_process[1]), str(in_process[2]))]
            if args.two_hands_anchor:
                two = bench_mediapipe_alone(args.video, args.model, args.e2e_frames, num_hands=2)
                rows.append(("MediaPipe alone, num_hands=2 (detects every frame)", f"{two[0]:.1f}", str(two[1]),
                             str(two[2])))
            if args.before:
                before = bench_before(args.video, args.model, args.e2e_frames)
                rows.append(("before: num_hands=2, decode + track + retarget in one thread", f"{before[0]:.1f}",
                             str(before[1]), str(before[2])))
            _table(("path", "frames/s", "frames", "tracked"), rows)
            print(f"end to end / MediaPipe alone: {fps / anchor_fps:.2f} (goal >= 0.90, same frames tracked: "
                  f"{tracked} vs {anchor[0][2]}); {fps:.1f} fps (goal >= 28 fps); MediaPipe in the teleop process: "
                  f"{in_process[0] / anchor_fps:.2f}"
                  + (f"; before: {before[0] / anchor_fps:.2f}" if args.before else ""))
    if not args.skip_arm and args.video.is_file() and args.model.is_file():
        rows, still, motion = bench_arm_target(args.video, args.model, args.still_window)
        print(f"arm target from the video (monocular depth), stillest {args.still_window} frames from frame {still} "
              f"(wrist pixel range {motion:.1f} px):")
        _table(("wrist", "TCP jitter x mm", "y mm", "z mm", "time on a workspace limit"),
               [(name, *(f"{j:.2f}" for j in jitter), f"{100 * on:.1f} %") for name, (jitter, on) in rows.items()])
    return 0


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _table(header, rows) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    print(line)
    print("-+-".join("-" * w for w in widths))
    for row in rows:
        print(" | ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    raise SystemExit(main())
