"""`adaptac-collect teleop | retarget | retarget-keypoints`: the retarget package driving and filling episodes.

Only parsing and printing here; the work is in `adaptac_collect.session.teleop`. Heavy imports (MuJoCo, MediaPipe) happen
inside the commands, so `adaptac-collect --help` stays fast.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from adaptac_collect.cli.common import SessionExtras, add_session_arguments, add_set_argument, fail

RETARGET_METHODS = ("dexpilot", "vector", "position")
HAND_SIDES = ("right", "left")
CONFIG_SECTIONS_TELEOP = ("sim", "recorder", "teleop", "operator_camera")
CONFIG_SECTIONS_OFFLINE = ("teleop",)
DEFAULT_OFFLINE_TASK = "retarget"


def _parse_source(text: str):
    """A camera id (an integer that is not an existing file) or a video path."""
    if text.isdigit() and not Path(text).exists():
        return int(text)
    return text


def _load_sections(path: str | None, overrides: list[str] | None, allowed: tuple[str, ...]) -> dict:
    from adaptac_collect import config_io

    data = config_io.load_file(path) if path else {}
    data = config_io.apply_overrides(data, overrides or [])
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise config_io.ConfigError(f"unknown config section(s) {unknown}; valid sections are {list(allowed)}")
    return data


def _teleop_config(data: dict, side: str | None, method: str | None, model_path: str | None,
                   max_frames: int | None):
    """TeleopConfig from the file's `teleop` section; command-line options override it."""
    import dataclasses

    from adaptac_collect import config_io
    from adaptac_collect.session.teleop_config import TeleopConfig

    config = config_io.from_dict(TeleopConfig, data.get("teleop") or {}, "teleop")
    if side:  # tracker and retargeter together
        config = config.with_side(side)
    if method:
        config = config.with_method(method)
    if model_path:
        mediapipe = dataclasses.replace(config.tracker.mediapipe, model_path=model_path)
        config = dataclasses.replace(config, tracker=dataclasses.replace(config.tracker, mediapipe=mediapipe))
    if max_frames is not None:
        config = dataclasses.replace(config, source=dataclasses.replace(config.source, max_frames=max_frames))
    return config


def _open_video(source):
    from adaptac_collect.clock import now_ns
    from retarget.trackers import VideoSource

    return VideoSource(source, clock_ns=now_ns)  # camera frames stamped on the process clock


def _make_tracker(config):
    from adaptac_collect.clock import now_ns
    from retarget.trackers import make_tracker

    return make_tracker(config.tracker, clock_ns=now_ns)


# ---- teleop -------------------------------------------------------------------------------------------------------
def cmd_teleop(args) -> int:
    import dataclasses

    from adaptac_collect.contract import schema
    from adaptac_collect.cli.common import progress_printer
    from adaptac_collect.config_io import ConfigError
    from adaptac_collect.session.teleop_config import OPERATOR_CAMERA_NAME

    if args.max_frames is not None and args.max_frames < 1:
        return fail(f"--max-frames must be at least 1, got {args.max_frames}")
    try:
        data = _load_sections(args.config, args.set, CONFIG_SECTIONS_TELEOP)
        config = _teleop_config(data, args.hand, args.method, args.model, args.max_frames)
        from adaptac_collect import config_io
        from adaptac_collect.session.recorder import RecorderConfig
        from adaptac_collect.sim import SimRigConfig

        sim_config = config_io.from_dict(SimRigConfig, {**(data.get("sim") or {}), "hand_side": config.side}, "sim")
        recorder_config = config_io.from_dict(RecorderConfig, data.get("recorder") or {}, "recorder")
        from adaptac_collect.devices.real_config import RealSenseConfig

        camera_config = config_io.from_dict(RealSenseConfig, {"name": "operator", **(data.get("operator_camera") or {})},
                                            "operator_camera")
    except (ConfigError, ValueError, TypeError) as exc:
        return fail(str(exc))
    from adaptac_collect.session.rgbd_source import RealSenseOperatorVideo, is_rgbd_source, realsense_config_for

    source_arg = _parse_source(args.source)
    try:
        if isinstance(source_arg, str) and is_rgbd_source(source_arg):
            from adaptac_collect.devices.base import DeviceError

            try:
                video = RealSenseOperatorVideo(realsense_config_for(source_arg, camera_config))
            except (DeviceError, ImportError) as exc:
                return fail(f"--source {source_arg}: {exc}")
        else:
            video = _open_video(source_arg)
    except (FileNotFoundError, ValueError) as exc:
        if isinstance(source_arg, int):
            return fail(f"cannot open camera {source_arg}: no camera with that id, or it is in use (Linux: "
                         "`ls /dev/video*` lists them); --source takes a camera id or a video file")
        return fail(str(exc))
    try:
        tracker = _make_tracker(config)
    except (FileNotFoundError, RuntimeError, ImportError) as exc:
        video.close()
        return fail(str(exc))

    from adaptac_collect.session.rigs import build_sim_rig, camera_calibration
    from adaptac_collect.session.runner import EpisodeSetup, SessionConfig, SessionRunner
    from adaptac_collect.session.operator_source import TrackedOperatorSource
    from adaptac_collect.session.teleop import TeleopController, TeleopStats

    import threading

    stop = threading.Event()  # the end of the video ends the session
    source = TrackedOperatorSource(video, tracker, config.source, base_from_camera=config.wrist_to_arm.base_from_camera,
                                   on_end=stop.set)
    rgbd = getattr(video, "provides_depth", False)
    if rgbd:
        what = f"RGB-D camera {video.source} ({video.width}x{video.height} at {video.fps:g} fps, depth aligned)"
    elif isinstance(source_arg, int):
        what = f"camera {source_arg}"
    else:
        what = f"video {source_arg} ({video.fps:g} fps)"
    controllers: list[TeleopController] = []

    def build(index: int) -> EpisodeSetup:
        """Each episode: a fresh sim rig at home, the operator source's camera for this episode, a new clutch."""
        rig = first_rig.pop() if first_rig else build_sim_rig(dataclasses.replace(sim_config,
                                                                                   seed=sim_config.seed + index))
        camera = source.open_camera() if controllers else source.camera  # the first was opened with the source
        rig.devices.cameras[OPERATOR_CAMERA_NAME] = camera
        rig.devices.operator_camera = OPERATOR_CAMERA_NAME
        rig.calibration[f"camera/{OPERATOR_CAMERA_NAME}"] = camera_calibration(OPERATOR_CAMERA_NAME, camera)
        rig.static_transforms.append((schema.FRAME_BASE, schema.camera_frame(OPERATOR_CAMERA_NAME),
                                      camera.extrinsics_base_from_camera))
        controller = TeleopController(source, rig.handle.tcp_pose, config)
        controllers.append(controller)
        return EpisodeSetup(rig, controller, person_in_loop=True,
                            robot={"teleop_source": str(source_arg), "retarget_method": config.retarget.mode,
                                   "tracker": config.tracker.backend})

    try:
        first_rig = [build_sim_rig(sim_config)]  # fail early and clearly (e.g. no EGL), before the operator is asked
    except Exception as exc:  # noqa: BLE001 - say so and release the video and the tracker
        source.close()
        return fail(f"cannot build the sim rig: {exc}")
    try:
        extras = SessionExtras(args)
    except Exception:
        source.close()
        raise
    try:
        runner = SessionRunner(
            build, task=args.task, operator=args.operator, recorder_config=recorder_config,
            config=SessionConfig(episodes=args.episodes, duration_s=args.duration, pacing=args.pacing,
                                 reset_s=args.reset_s),
            out_dir=args.out, output=args.output, quiet=args.quiet, progress=progress_printer(args.quiet), stop=stop,
            keys=extras.keys, taps=extras.taps,
            describe=lambda _setup, path: (f"teleoperating the sim rig from {what} ({config.side} hand, "
                                           f"{config.retarget.mode}); recording {path}"
                                           + ("" if isinstance(source_arg, int) or rgbd and not
                                              video.config.playback_file else " (or to the end of the video)")))
        runner.run()
    finally:
        extras.close()
        source.close()
        for rig in first_rig:
            rig.close()
    stats = TeleopStats()
    for controller in controllers:
        for name in ("frames", "followed_frames", "held_frames", "commands"):
            setattr(stats, name, getattr(stats, name) + getattr(controller.stats, name))
        for reason, count in controller.stats.held_reasons.items():
            stats.held_reasons[reason] = stats.held_reasons.get(reason, 0) + count
        for source_name, count in controller.stats.wrist_sources.items():
            stats.wrist_sources[source_name] = stats.wrist_sources.get(source_name, 0) + count
        stats.wrist_outliers += controller.stats.wrist_outliers
    print(f"operator: {stats.frames} frames from {what}, {source.late_frames} skipped late; "
          f"{stats.followed_frames + stats.held_frames} retargeted (the newest each control tick): "
          f"{stats.followed_frames} followed, {stats.held_frames} held {dict(sorted(stats.held_reasons.items()))}; "
          f"{stats.commands} commands" + (f"; {source.end_reason}" if source.ended.is_set() and source.end_reason
                                           and source.end_reason != "closed" else ""))
    if rgbd:
        from_depth = stats.wrist_sources.get("depth", 0)
        print(f"wrist position: {from_depth} frames from depth, {stats.depth_fallbacks} without a valid depth at the "
              f"wrist (fell back to the monocular fit); {stats.wrist_outliers} jumps rejected by the wrist filter")
        if stats.depth_fallbacks:
            print(f"warning: no valid depth at the wrist on {stats.depth_fallbacks} frames (holes, glare, out of "
                  "range): their wrist position is the monocular fit; check the camera's view of the hand",
                  file=sys.stderr)
    if source.error is not None:
        print(f"warning: the tracker stopped early: {source.error!r}", file=sys.stderr)
    if stats.frames and not stats.followed_frames:
        print(f"warning: no operator frame could be followed: is a {config.side} hand visible (use --hand to pick the "
              "side)?", file=sys.stderr)
    return 0


# ---- retarget VIDEO -----------------------------------------------------------------------------------------------
def cmd_retarget(args) -> int:
    from adaptac_collect.config_io import ConfigError
    from adaptac_collect.contract.reader import Episode
    from adaptac_collect.contract.summary import format_summary, summarize
    from adaptac_collect.contract.writer import EPISODE_SUFFIX, EpisodeExistsError

    if args.max_frames is not None and args.max_frames < 1:
        return fail(f"--max-frames must be at least 1, got {args.max_frames}")
    try:
        data = _load_sections(args.config, args.set, CONFIG_SECTIONS_OFFLINE)
        config = _teleop_config(data, args.hand, args.method, args.model, None)
    except (ConfigError, ValueError, TypeError) as exc:
        return fail(str(exc))
    try:
        video = _open_video(args.video)
    except (FileNotFoundError, ValueError) as exc:
        return fail(str(exc))
    if (args.out is None) == (args.output is None):
        video.close()
        return fail("give --out DIR (the episode is named after the video) or --output FILE.mcap")
    path = Path(args.output) if args.output else Path(args.out) / f"{Path(args.video).stem}{EPISODE_SUFFIX}"
    try:
        tracker = _make_tracker(config)
    except (FileNotFoundError, RuntimeError, ImportError) as exc:
        video.close()
        return fail(str(exc))

    from tqdm import tqdm

    from adaptac_collect.session.offline_retarget import retarget_video

    total = video.frame_count
    if args.max_frames is not None:
        total = min(total, args.max_frames) if total else args.max_frames
    solver = "online" if args.online else "batch"
    try:
        with tqdm(total=total, unit="frame", desc=f"tracking + {solver} {config.retarget.mode}",
                  disable=args.quiet) as bar:
            result = retarget_video(video, path, config, tracker=tracker, online=args.online,
                                    max_frames=args.max_frames, task=args.task, operator=args.operator,
                                    progress=bar.update)
    except (EpisodeExistsError, ValueError) as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        return fail("interrupted; no episode was written")
    finally:
        tracker.close()
        video.close()
    print(f"retargeted {result.frames} frames of {args.video} ({config.retarget.mode}, {solver}): "
          f"{result.tracked_frames} tracked, {result.held_frames} held; mean cost {result.mean_cost:.4g}; "
          f"tracking {result.track_seconds:.1f} s, retargeting {result.retarget_seconds:.2f} s")
    with Episode(result.path) as episode:
        print(format_summary(summarize(episode)))
    return 0


# ---- retarget-keypoints -------------------------------------------------------------------------------------------
def cmd_retarget_keypoints(args) -> int:
    import numpy as np

    from retarget.config import RetargetConfig
    from retarget.keypoints_io import load_keypoints

    from adaptac_collect.session.offline_retarget import retarget_keypoints

    try:
        keypoints = load_keypoints(args.keypoints)
    except (FileNotFoundError, ValueError) as exc:
        return fail(str(exc))
    out = Path(args.out)
    if out.suffix.lower() != ".npy":
        return fail(f"--output {out}: the joint angles are written as a .npy file; give a path ending in .npy")
    if out.parent and not out.parent.is_dir():
        return fail(f"--output {out}: folder {out.parent} does not exist")
    config = RetargetConfig(side=args.hand, mode=args.method)
    tracked = np.isfinite(keypoints).all(axis=(1, 2))
    result = retarget_keypoints(keypoints, config, online=args.online, tracked=tracked)
    np.save(out, result.qpos)
    solver = "online (warm start, as teleoperation)" if args.online else "batch"
    solved = ~result.held
    mean_cost = float(np.mean(result.cost[solved])) if solved.any() else math.nan
    print(f"retargeted {len(keypoints)} frames of {args.keypoints} ({args.method}, {solver}, {args.hand} hand) in "
          f"{result.seconds:.2f} s: {int(result.held.sum())} held, mean cost {mean_cost:.4g}")
    print(f"wrote {out}: {result.qpos.shape} joint angles (rad), columns in joint order "
          f"{', '.join(repr(n) for n in result.joint_names)}")
    return 0


# ---- parser -------------------------------------------------------------------------------------------------------
def register(sub) -> None:
    teleop = sub.add_parser(
        "teleop", help="teleoperate the sim rig from a hand video or a live camera and record an episode",
        description="Track the operator's hand (MediaPipe), retarget it to the LEAP hand (SeqRetargeter) and map the "
                    "wrist to the arm (WristToArm, clutch engages on the first tracked frame), driving the sim rig "
                    "while recording an episode with /operator/hand, /hand/command, /arm/command, /action, "
                    "/retarget/diagnostics, /camera/operator/color and the sim's own streams.")
    teleop.add_argument("--rig", choices=("sim",), default="sim", help="the rig to drive (sim: MuJoCo)")
    teleop.add_argument("--source", required=True, metavar="VIDEO|CAMERA_ID|realsense[:SERIAL]|FILE.bag",
                        help="a video file (played at its own fps; the recording stops at its end), a camera id "
                             "(e.g. 0) for a live camera, or an RGB-D RealSense: `realsense` (the only one), "
                             "`realsense:SERIAL`, or a RealSense recording (.bag/.db3, played in real time); with "
                             "depth the wrist position comes from the depth at the wrist (operator_camera section: "
                             "width, height, fps)")
    teleop.add_argument("--hand", choices=HAND_SIDES, help="operator (and robot) hand side (default from config: right)")
    teleop.add_argument("--method", choices=RETARGET_METHODS, default=None,
                        help="retargeting cost (default from config: dexpilot)")
    add_session_arguments(teleop, duration=0.0)  # 0: until the video ends or Ctrl-C
    teleop.add_argument("--task", default="teleop", help="task name (also the sub-folder of --out)")
    teleop.add_argument("--operator", default="unknown", help="who demonstrates")
    teleop.add_argument("--max-frames", type=int, help="use only the first N frames of the video")
    teleop.add_argument("--model", help="MediaPipe hand_landmarker.task (default: $ADAPTAC_HAND_LANDMARKER, else "
                        "~/.cache/adaptac/hand_landmarker.task)")
    teleop.add_argument("--config", help="YAML/TOML file with sections sim, recorder, teleop "
                        "(teleop: see adaptac_collect/session/teleop_config.py TeleopConfig)")
    add_set_argument(teleop, "teleop.wrist_to_arm.position_scale=1.5")
    teleop.add_argument("--quiet", action="store_true", help="no progress line")
    teleop.set_defaults(func=cmd_teleop)

    retarget = sub.add_parser(
        "retarget", help="track and retarget a hand video offline into an episode",
        description="Track the hand in every frame of VIDEO and retarget it to the LEAP hand; write an episode "
                    "(rig 'offline') with /camera/operator/color, /operator/hand, /hand/command and "
                    "/retarget/diagnostics on the video's timeline, the hand model attached.")
    retarget.add_argument("video", metavar="VIDEO", help="video file (anything OpenCV decodes, e.g. .mp4)")
    retarget.add_argument("--hand", choices=HAND_SIDES, help="hand side to track and retarget (default from config: "
                          "right)")
    retarget.add_argument("--out", metavar="DIR", help="folder for the episode (named after the video)")
    retarget.add_argument("--output", metavar="FILE.mcap", help="exact episode file")
    retarget.add_argument("--method", choices=RETARGET_METHODS, default=None,
                          help="retargeting cost (default from config: dexpilot)")
    retarget.add_argument("--online", action="store_true",
                          help="solve frame by frame with warm start, as teleoperation does (default: batch solver)")
    retarget.add_argument("--max-frames", type=int, help="retarget only the first N frames")
    retarget.add_argument("--task", default=DEFAULT_OFFLINE_TASK, help="task name stored in the episode")
    retarget.add_argument("--operator", default="unknown", help="who is in the video")
    retarget.add_argument("--model", help="MediaPipe hand_landmarker.task (default: $ADAPTAC_HAND_LANDMARKER, else "
                          "~/.cache/adaptac/hand_landmarker.task)")
    retarget.add_argument("--config", help="YAML/TOML file with a teleop section (TeleopConfig)")
    add_set_argument(retarget, "teleop.retarget.low_pass_alpha=0.5")
    retarget.add_argument("--quiet", action="store_true", help="no progress bar")
    retarget.set_defaults(func=cmd_retarget)

    keypoints = sub.add_parser(
        "retarget-keypoints", help="retarget a (T, 21, 3) keypoint file to (T, 16) LEAP joint angles",
        description="Keypoints in the MANO wrist frame (metres, MediaPipe order; .npy, .npz or a pickled list such "
                    "as dex-retargeting's human_joint_right.pkl) -> a (T, 16) .npy of joint angles (rad), columns "
                    "in joint order '0'..'15'. NaN / None frames hold the previous solution.")
    keypoints.add_argument("keypoints", metavar="KEYPOINTS", help="keypoint file (.npy, .npz, .pkl)")
    keypoints.add_argument("--hand", choices=HAND_SIDES, default="right", help="hand side of the keypoints")
    keypoints.add_argument("--method", choices=RETARGET_METHODS, default="dexpilot", help="retargeting cost")
    keypoints.add_argument("--online", action="store_true",
                           help="solve frame by frame with warm start, exactly as teleoperation (default: batch)")
    keypoints.add_argument("--output", dest="out", required=True, metavar="Q.npy", help="output .npy file")
    keypoints.set_defaults(func=cmd_retarget_keypoints)
