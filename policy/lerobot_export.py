"""`adaptac-collect export-lerobot DATASET --out DIR`: curated episodes -> a LeRobot dataset (format v3.0).

The episodes are the curation index's (``adaptac_collect.contract.curation``: one label, never discarded ones, trims
honoured), read through the episode reader. Frames are a regular grid at ``fps`` over each (trimmed) episode, aligned
as the policy aligns its samples (``Episode.aligned(mode="previous")``: at each frame time, the newest message of
every topic at or before it), starting at the first grid time where every topic has a message.

Features of every frame (all geometry in the CAMERA frame, as the policy's dataset; ``policy.data.extract``):

=============================== ================= ==================================================================
key                             dtype, shape      content
=============================== ================= ==================================================================
observation.images.<camera>     video (H, W, 3)   colour, MP4 (LeRobot's AV1 defaults)
observation.depth.<camera>      image (H, W, 1)   depth, millimetres, 16-bit PNG (lossless; LeRobot's loader returns
                                                  it as an int16 tensor (1, H, W): ``.numpy().astype(np.uint16)``)
observation.state               float32 (25,)     measured TCP (xyz, 6-D rotation) + 16 hand joint positions (rad):
                                                  the layout of the action
observation.tactile             float32 (8,15,3)  taxel forces, newtons, pads in ``PAD_NAMES`` order; invalid pads 0
observation.tactile_valid       bool (8,)         the pad's reading was valid and finite
action                          float32 (25,)     the commanded TCP + 16 joint targets, as the policy defines it
                                                  (``policy.data.extract``), not normalised
=============================== ================= ==================================================================

``timestamp`` is frame_index / fps, as LeRobot needs it to find video frames; the episode's own timeline is kept in
meta/episodes: frame time = ``adaptac/start_offset_s`` (seconds from the episode's first message; trims included)
+ timestamp, and ``adaptac/source`` names the episode file. The task string is the episode's recorded task, or its
text from ``--task-text NAME=TEXT``.

The dataset is written into DIR.partial-<pid> and renamed to DIR when complete: a failed export leaves no dataset.
``--push-to-hub`` uploads the finished folder with huggingface_hub (``HfApi().upload_folder``) and tags it v3.0,
which ``LeRobotDataset(repo_id)`` resolves; it needs a token (``hf auth login``) and is not tested here.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptac_collect.contract import codec, schema
from adaptac_collect.contract.curation import CuratedEpisode, CurationReadError, curated_episodes
from adaptac_collect.contract.reader import Episode, EpisodeError
from adaptac_collect.errors import AdaptacError
from policy.lerobot_format import (CODEBASE_VERSION, IMAGE_NAMES, LeRobotWriteError, LeRobotWriter,
                                   LeRobotWriterConfig)
from retarget.hand_model import JOINT_NAMES
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, PAD_NAMES, TAXELS_PER_PAD

# policy.data (and torch with it) is imported inside the functions that use it: the CLI imports this module on every
# start to register the command, and that must stay fast.

STATE_KEY = "observation.state"
TACTILE_KEY = "observation.tactile"
TACTILE_VALID_KEY = "observation.tactile_valid"
ACTION_KEY = "action"
COLOR_KEY = "observation.images.{camera}"
DEPTH_KEY = "observation.depth.{camera}"
# The 25-D layout (schema.ACTION_LAYOUT) named per dimension.
VECTOR_NAMES = (["tcp_x", "tcp_y", "tcp_z"] + [f"tcp_rot6d_{k}" for k in range(6)]
                + [f"hand_joint_{name}" for name in JOINT_NAMES])
TACTILE_NAMES = ["pad", "taxel", "axis"]
EXTRA_SOURCE = "adaptac/source"
EXTRA_EPISODE_ID = "adaptac/episode_id"
EXTRA_START_OFFSET = "adaptac/start_offset_s"
EXTRA_SKIPPED = "adaptac/frames_before_all_topics"


class ExportError(AdaptacError):
    """The export cannot be done; the message names the problem and the fix."""


@dataclass(frozen=True)
class ExportConfig:
    label: str | None = "success"  # curation label to export; None: every label but discard (unlabelled included)
    fps: int | None = None  # frames per second; None: the first episode's colour rate, rounded
    repo_id: str | None = None  # recorded in the README line; the hub repository for --push-to-hub
    camera: str | None = None  # None: the only camera of the episodes
    action_source: str = "auto"  # as DataConfig.action_source: /action, else arm + hand commands
    # recorded task name -> the task string of the LeRobot dataset (language-conditioned policies read it); a task
    # not listed keeps its recorded name
    task_text: dict[str, str] = field(default_factory=dict)
    # Frames are aligned this many seconds at a time, so memory holds one block's camera messages, not an episode's
    # (a minute of 720p depth is ~3 GB decoded). Whole seconds: block starts then fall exactly on the fps grid.
    block_s: int = 10
    # A later block reads this far back for the newest message before its first frame (a longer gap: re-read from
    # the window's start, as one pass over the episode would)
    lookback_s: float = 1.0
    writer: LeRobotWriterConfig = field(default_factory=LeRobotWriterConfig)


@dataclass
class EpisodeExport:
    source: Path
    frames: int
    skipped_leading: int
    start_offset_s: float


@dataclass
class ExportReport:
    root: Path
    fps: int
    episodes: list[EpisodeExport]
    seconds: float

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)


def _episode_topics(episode: Episode, config: ExportConfig) -> tuple[str, dict, list[str]]:
    """-> camera name, its calibration record, the action topics; raises ExportError when a topic is absent."""
    from policy.data.extract import EpisodeDataError, _action_topics, select_camera

    try:
        camera, record = select_camera(episode, config.camera)
        counts = {t: info.count for t, info in episode.topics().items()}
        action_topics = _action_topics(episode.path, counts, config.action_source)
    except EpisodeDataError as exc:
        raise ExportError(str(exc)) from None
    for topic in (schema.camera_color_topic(camera), schema.camera_depth_topic(camera), schema.TOPIC_TACTILE,
                  schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE):
        if counts.get(topic, 0) == 0:
            raise ExportError(f"{episode.path}: no messages on {topic}; a LeRobot frame needs colour, depth, tactile, "
                              "hand and arm state (export only episodes recorded with every device)")
    return camera, record, action_topics


def _features(camera: str, width: int, height: int) -> dict[str, dict]:
    return {
        COLOR_KEY.format(camera=camera): {"dtype": "video", "shape": [height, width, 3], "names": IMAGE_NAMES},
        DEPTH_KEY.format(camera=camera): {"dtype": "image", "shape": [height, width, 1], "names": IMAGE_NAMES},
        STATE_KEY: {"dtype": "float32", "shape": [len(VECTOR_NAMES)], "names": VECTOR_NAMES},
        TACTILE_KEY: {"dtype": "float32", "shape": [NUM_PADS, TAXELS_PER_PAD, FORCE_AXES], "names": TACTILE_NAMES},
        TACTILE_VALID_KEY: {"dtype": "bool", "shape": [NUM_PADS], "names": list(PAD_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": [schema.ACTION_DIM], "names": VECTOR_NAMES},
    }


def _default_fps(episode: Episode, camera: str) -> int:
    """The colour stream's mean rate, rounded (a median period would be biased: a sim camera at 30 Hz on a 500 Hz
    physics clock alternates 32 and 34 ms periods)."""
    times = episode.topic_times(schema.camera_color_topic(camera))
    if len(times) < 2 or times[-1] <= times[0]:
        raise ExportError(f"{episode.path}: too few colour frames to tell the camera's rate; pass --fps")
    return max(1, int(round((len(times) - 1) * 1e9 / float(times[-1] - times[0]))))


def episode_frames(episode: Episode, fps: int, config: ExportConfig):
    """Yield (frame dict, frame time ns) of one episode on its fps grid, from the first time every topic has spoken.

    The state and action follow the policy's definitions: ``policy.data.extract`` (commanded action from /action or
    the arm + hand commands, measured TCP + joints) in the camera frame (``policy.data.poses``)."""
    from policy.data.extract import EpisodeDataError, _action_base, _base_from_camera
    from policy.data.forces import clean_tactile
    from policy.data.poses import actions_to_camera, with_poses

    camera, record, action_topics = _episode_topics(episode, config)
    try:
        base_from_camera = _base_from_camera(episode.path, record)
    except EpisodeDataError as exc:
        raise ExportError(str(exc)) from None
    camera_from_base = np.linalg.inv(base_from_camera)
    color_topic, depth_topic = schema.camera_color_topic(camera), schema.camera_depth_topic(camera)
    topics = [color_topic, depth_topic, schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE,
              *action_topics]
    color_key, depth_key = COLOR_KEY.format(camera=camera), DEPTH_KEY.format(camera=camera)
    started = False
    for sample in aligned_in_blocks(episode, fps, topics, config.block_s, config.lookback_s):
        m = sample.messages
        seconds = (sample.time_ns - episode.start_ns) / 1e9
        if not all(t in m for t in topics):
            if started:  # cannot happen with "previous" alignment; a gap would shift every later timestamp
                raise ExportError(f"{episode.path}: topics {sorted(set(topics) - set(m))} vanish at {seconds:.3f} s")
            continue
        started = True
        try:
            action_base = _action_base(m, action_topics, JOINT_NAMES)
            hand_q = codec.joints_from_message(m[schema.TOPIC_HAND_STATE].message, JOINT_NAMES)
            base_from_tcp = codec.pose7_to_matrix(np.asarray(m[schema.TOPIC_ARM_STATE].message.tcp_pose, float))
            forces, valid = clean_tactile(*codec.tactile_from_message(m[schema.TOPIC_TACTILE].message))
            color = codec.decode_color(m[color_topic].message)
            depth = codec.decode_depth(m[depth_topic].message)
        except (codec.DecodeError, ValueError) as exc:
            raise ExportError(f"{episode.path}: the frame at {seconds:.3f} s does not decode ({exc}); repair the "
                              "episode or trim it in the viewer") from None
        # the action's layout (TCP xyz + 6-D rotation + joints) with the measured values, in the camera frame
        state = with_poses(np.concatenate([np.zeros(9), hand_q]), camera_from_base @ base_from_tcp)
        action = actions_to_camera(action_base, base_from_camera)
        for name, value in (("state", state), ("action", action)):
            if not np.isfinite(value).all():
                raise ExportError(f"{episode.path}: the {name} at {seconds:.3f} s is not finite; trim the episode "
                                  "in the viewer to leave that part out")
        frame = {color_key: color, depth_key: depth, STATE_KEY: state, ACTION_KEY: action, TACTILE_KEY: forces,
                 TACTILE_VALID_KEY: valid}
        yield frame, sample.time_ns


def aligned_in_blocks(episode: Episode, fps: int, topics: list[str], block_s: int, lookback_s: float):
    """Yield exactly ``episode.aligned(fps, topics, mode="previous")``'s samples, aligned one block at a time.

    Block b covers the grid times in [start + b * block_s, start + (b + 1) * block_s): with whole seconds per block
    and whole frames per second those are the one-pass grid's times to the nanosecond. Block 0 reads from the window's
    start, as the one pass does; a later block opens the episode from `lookback_s` before its first frame, and where
    a topic has no message in that look-back it is aligned again from the window's start."""
    if int(block_s) != block_s or block_s <= 0:
        raise ExportError(f"block_s must be a whole number of seconds, got {block_s}")
    start, end = episode.window_ns
    block_ns, lookback_ns = int(block_s) * 1_000_000_000, int(lookback_s * 1e9)
    for block_start in range(start, end + 1, block_ns):
        block_end = min(block_start + block_ns - 1, end)
        samples = None
        if block_start > start:
            read_from = max(start, block_start - lookback_ns)
            trim = ((read_from - episode.start_ns) / 1e9, (block_end - episode.start_ns) / 1e9 + 1e-3)
            with Episode(episode.path, trim_s=trim) as part:
                samples = part.aligned(fps, topics, mode="previous", start_ns=block_start, end_ns=block_end)
            if any(len(sample.messages) < len(topics) for sample in samples):
                samples = None  # a gap longer than the look-back
        if samples is None:
            samples = episode.aligned(fps, topics, mode="previous", start_ns=block_start, end_ns=block_end)
        yield from samples


def _curated(dataset_root: Path, label: str | None) -> list[CuratedEpisode]:
    try:
        episodes = curated_episodes(dataset_root, label)
    except CurationReadError as exc:
        raise ExportError(str(exc)) from None
    if not episodes:
        which = f"labelled {label!r}" if label else "that are not discarded"
        raise ExportError(f"the curation index of {dataset_root} lists no readable episodes {which}; label episodes "
                          f"(`adaptac-collect label --success EP` or the viewer's review) or choose another --label")
    return episodes


def export_lerobot(dataset_root: os.PathLike | str, out: os.PathLike | str, config: ExportConfig = ExportConfig(),
                   progress=None) -> ExportReport:
    """Write the curated episodes of `dataset_root` as a LeRobot v3.0 dataset in the new folder `out`."""
    started = time.monotonic()
    root = Path(dataset_root).resolve()
    out = Path(out).resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out} already exists and is not an empty folder; choose a new --out (a LeRobot dataset "
                          "is written whole)")
    episodes = _curated(root, config.label)
    partial = out.with_name(f"{out.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    writer = None
    exported: list[EpisodeExport] = []
    fps = config.fps
    try:
        for number, (path, trim) in enumerate(episodes):
            try:
                episode = Episode(path, trim_s=trim)
            except EpisodeError as exc:
                raise ExportError(f"{exc} (or label it discard to leave it out)") from None
            with episode:
                camera, record, _ = _episode_topics(episode, config)
                if fps is None:
                    fps = _default_fps(episode, camera)
                shape = (episode.info.hand_side, camera, record["width"], record["height"])
                if writer is None:
                    hand = episode.metadata.get(schema.METADATA_ROBOT, {}).get("hand") or episode.info.hand_side
                    writer = LeRobotWriter(partial, fps, _features(camera, record["width"], record["height"]),
                                           robot_type=hand, config=config.writer)
                    first_shape = shape
                elif shape != first_shape:
                    raise ExportError(
                        f"{path} is a {shape[0]} hand episode seen by camera {shape[1]!r} at {shape[2]}x{shape[3]}, "
                        f"the first was {first_shape[0]}, {first_shape[1]!r} at {first_shape[2]}x{first_shape[3]}; "
                        "a LeRobot dataset has one hand, camera and image size (export them apart: --label, "
                        "--camera, or label the odd ones discard)")
                writer.start_episode(config.task_text.get(episode.info.task, episode.info.task))
                first_ns = None
                try:
                    for frame, time_ns in episode_frames(episode, fps, config):
                        first_ns = time_ns if first_ns is None else first_ns
                        writer.add_frame(frame)
                except LeRobotWriteError as exc:
                    raise ExportError(f"{path}: {exc}") from None
                if first_ns is None:
                    raise ExportError(f"{path}: no frame has every topic (the trim {trim} may leave too little); "
                                      "widen the trim or record with every device")
                start_offset = (first_ns - episode.start_ns) / 1e9
                skipped = round((first_ns - episode.window_ns[0]) * fps / 1e9)
                frames = writer.end_episode({EXTRA_SOURCE: _relative(path, root), EXTRA_EPISODE_ID:
                                             episode.info.episode_id, EXTRA_START_OFFSET: start_offset,
                                             EXTRA_SKIPPED: skipped})
            exported.append(EpisodeExport(Path(path), frames, skipped, start_offset))
            if progress:
                progress(f"[{number + 1}/{len(episodes)}] {_relative(path, root)}: {frames} frames")
        writer.finish()
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()  # empty (checked above)
    partial.rename(out)
    return ExportReport(out, fps, exported, time.monotonic() - started)


def _relative(path, root: Path) -> str:
    try:
        return Path(path).resolve().relative_to(root).as_posix()
    except ValueError:
        return str(path)


def write_dataset_card(root: Path, repo_id: str) -> Path:
    """The hub's README.md for the dataset, with the metadata LeRobot's cards carry (the LeRobot tag that its dataset
    visualiser lists, task category robotics, the parquet files as the default config) and meta/info.json."""
    import yaml

    info = json.loads((root / "meta/info.json").read_text())
    front = {"tags": ["LeRobot", "adaptac"], "task_categories": ["robotics"],
             "configs": [{"config_name": "default", "data_files": "data/*/*.parquet"}]}
    body = (f"# {repo_id}\n\nA [LeRobot](https://github.com/huggingface/lerobot) dataset (format "
            f"{info['codebase_version']}) exported by adaptac's `adaptac-collect export-lerobot` from curated "
            f"visuo-tactile episodes: {info['total_episodes']} episodes, {info['total_frames']} frames at "
            f"{info['fps']} fps.\n\n## Dataset Structure\n\n[meta/info.json](meta/info.json):\n```json\n"
            f"{json.dumps(info, indent=4)}\n```\n")
    path = root / "README.md"
    path.write_text(f"---\n{yaml.safe_dump(front, sort_keys=False)}---\n\n{body}")
    return path


def push_to_hub(root: Path, repo_id: str, private: bool = False) -> str:
    """Upload an exported dataset (with a dataset card) to the Hugging Face hub and tag it with the codebase version,
    as LeRobot's ``push_to_hub`` does. Returns the repository's URL."""
    try:
        from huggingface_hub import HfApi
    except ImportError:
        raise ExportError("pushing to the hub needs huggingface_hub (pip install huggingface_hub)") from None
    write_dataset_card(root, repo_id)
    api = HfApi()
    try:
        api.create_repo(repo_id=repo_id, repo_type="dataset", private=private, exist_ok=True)
        api.upload_folder(repo_id=repo_id, folder_path=str(root), repo_type="dataset")
        api.create_tag(repo_id, tag=CODEBASE_VERSION, repo_type="dataset", exist_ok=True)
    except Exception as exc:  # network, auth, permissions: all reported, the local dataset stays
        raise ExportError(f"pushing {root} to {repo_id} failed ({type(exc).__name__}: {exc}); the dataset is "
                          f"complete at {root}; log in with `hf auth login` and retry") from None
    return f"https://huggingface.co/datasets/{repo_id}"


# ---- CLI ------------------------------------------------------------------------------------------------------------
def cmd_export_lerobot(args) -> int:
    from adaptac_collect.contract.curation import LABELS

    label = None if args.label == "any" else args.label
    if label is not None and (label not in LABELS or label == "discard"):
        raise ExportError(f"--label must be success, failure or any (every label but discard), got {args.label!r}")
    if args.push_to_hub and not args.repo_id:
        raise ExportError("--push-to-hub needs --repo-id USER/NAME")
    task_text = {}
    for item in args.task_text or []:
        name, sep, text = item.partition("=")
        if not sep or not name or not text.strip():
            raise ExportError(f"--task-text takes NAME=TEXT (the recorded task name, then its description), got "
                              f"{item!r}")
        task_text[name] = text.strip()
    writer = LeRobotWriterConfig(video_codec=args.video_codec)
    config = ExportConfig(label=label, fps=args.fps, repo_id=args.repo_id, camera=args.camera, task_text=task_text,
                          writer=writer)
    report = export_lerobot(args.dataset, args.out, config, progress=None if args.quiet else print)
    repo_id = args.repo_id or report.root.name
    print(f"exported {len(report.episodes)} episodes, {report.frames} frames at {report.fps} fps to {report.root} "
          f"in {report.seconds:.1f} s")
    print(f"  load it: LeRobotDataset({repo_id!r}, root={str(report.root)!r})  (add video_backend='pyav' where "
          "FFmpeg's shared libraries are not installed)")
    if args.push_to_hub:
        print(f"  pushed to {push_to_hub(report.root, args.repo_id, private=args.private)}")
    return 0


def register(sub) -> None:
    parser = sub.add_parser(
        "export-lerobot", help="export curated episodes as a LeRobot dataset (v3.0: parquet + MP4)",
        description="Write the curated episodes of a dataset (labels and trims from its curation index) as a LeRobot "
                    "v3.0 dataset: colour video, 16-bit depth images, state, tactile, the policy's 25-D action, "
                    "the task string, statistics.")
    parser.add_argument("dataset", metavar="DATASET", help="the dataset root (holding adaptac_index.sqlite)")
    parser.add_argument("--out", required=True, metavar="DIR", help="the new LeRobot dataset folder")
    parser.add_argument("--label", default="success", choices=("success", "failure", "any"),
                        help="which curated episodes (default success; any: every label but discard)")
    parser.add_argument("--fps", type=int, help="frames per second (default: the colour camera's rate)")
    parser.add_argument("--repo-id", help="hub repository USER/NAME (printed in the load line; used by --push-to-hub)")
    parser.add_argument("--camera", help="the camera to export (default: the episodes' only camera)")
    parser.add_argument("--task-text", action="append", metavar="NAME=TEXT",
                        help="the dataset's task string for a recorded task, e.g. --task-text 'pick_cube=pick up the "
                             "red cube' (repeatable; default: the recorded task name)")
    parser.add_argument("--video-codec", default=LeRobotWriterConfig.video_codec,
                        choices=("libsvtav1", "h264", "hevc"), help="colour video codec (default libsvtav1, LeRobot's)")
    parser.add_argument("--push-to-hub", action="store_true", help="upload to the hub repository --repo-id")
    parser.add_argument("--private", action="store_true", help="with --push-to-hub: a private repository")
    parser.add_argument("--quiet", action="store_true", help="no per-episode line")
    parser.set_defaults(func=cmd_export_lerobot)


__all__ = ["ExportConfig", "ExportError", "ExportReport", "aligned_in_blocks", "episode_frames", "export_lerobot",
           "push_to_hub", "register", "write_dataset_card"]
