"""A writer of LeRobot datasets, format v3.0, with pyarrow and PyAV (no lerobot install needed to write one).

The layout is LeRobot's (``lerobot/datasets/utils.py`` and ``lerobot_dataset.py`` of lerobot 0.4.x, codebase v3.0)::

    meta/info.json                        codebase_version, fps, features, totals, path templates, chunk/file sizes
    meta/stats.json                       per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                    index = task string, column task_index (pandas metadata, as LeRobot reads it)
    meta/episodes/chunk-000/file-000.parquet
                                          one row per episode: episode_index, tasks, length, data/chunk_index,
                                          data/file_index, dataset_from_index, dataset_to_index,
                                          videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp},
                                          meta/episodes/{chunk_index,file_index}, stats/<feature>/<stat>, extras
    data/chunk-CCC/file-FFF.parquet       one row per frame: the features + timestamp, frame_index, episode_index,
                                          index, task_index; episodes follow each other, a new file past
                                          data_files_size_in_mb
    videos/<key>/chunk-CCC/file-FFF.mp4   episodes concatenated in one stream (an episode's frames are
                                          from_timestamp + timestamp), a new file past video_files_size_in_mb

Features are LeRobot's dicts (dtype, shape, names[, info]). dtype "video": (H, W, 3) uint8 RGB frames encoded to MP4
(LeRobot's defaults: libsvtav1, yuv420p, GOP 2, CRF 30); "image": (H, W) uint16 or (H, W, 3) uint8 arrays stored as
PNG bytes in the data parquet (lossless: the way to carry 16-bit depth, which LeRobot's video decoders return as
8-bit RGB); anything else: numeric arrays of that shape (fixed-size lists in parquet). Timestamps are frame_index/fps:
LeRobot finds a frame in a video at from_timestamp + timestamp, within a tolerance of 1e-4 s.

Image statistics follow LeRobot: per channel, shape (C, 1, 1), over n ** 0.75 evenly spaced frames of an episode
(at least 100) strided to ~150 pixels a side; uint8 images in [0, 1] (what its loader returns), 16-bit images in
their own units (its loader returns them unscaled). Dataset statistics aggregate the episodes'
the way LeRobot's ``aggregate_stats`` does (count-weighted means, pooled variance, count-weighted quantiles).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptac_collect.errors import AdaptacError

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
# Every frame row carries these (LeRobot's DEFAULT_FEATURES).
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
IMAGE_NAMES = ["height", "width", "channels"]
VIDEO_CODECS = ("libsvtav1", "h264", "hevc")  # what LeRobot's encoder accepts (software)
UINT8_SCALE = 255.0  # LeRobot's loader returns uint8 images / 255
MEGABYTE = 1024 * 1024
SVT_LOG_ERRORS_ONLY = "1"


class LeRobotWriteError(AdaptacError):
    """The dataset cannot be written as asked; the message says why and what to do."""


@dataclass(frozen=True)
class LeRobotWriterConfig:
    """File sizes as LeRobot's defaults (utils.py); video settings as its encoder's defaults (video_utils.py)."""

    chunks_size: int = 1000  # files per chunk folder
    data_files_size_in_mb: float = 100  # a new file once the current one has reached this (at an episode's start)
    video_files_size_in_mb: float = 200
    video_codec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    gop: int = 2  # a key frame every 2 frames: random access for training
    crf: int = 30
    svtav1_preset: int = 12  # LeRobot's default preset for libsvtav1 (fastest)
    encoder_threads: int | None = None  # None: the codec decides
    png_compress_level: int = 1  # image features (depth): fast, still lossless
    row_group_frames: int = 256  # frames per parquet row group (bounds memory on long episodes)
    stats_image_size: int = 150  # images are strided to at most about this many pixels a side for their statistics
    # Image statistics use n ** 0.75 evenly spaced frames of an episode (at least 100, at most 10000), as LeRobot's
    stats_min_frames: int = 100
    stats_max_frames: int = 10_000
    stats_frames_power: float = 0.75

    def __post_init__(self):
        if self.video_codec not in VIDEO_CODECS:
            raise LeRobotWriteError(f"video codec {self.video_codec!r} is not one LeRobot writes; use one of "
                                    f"{', '.join(VIDEO_CODECS)}")
        for name in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "row_group_frames",
                     "stats_image_size"):
            if getattr(self, name) <= 0:
                raise LeRobotWriteError(f"{name} must be positive, got {getattr(self, name)}")


def _import_format_libraries():
    try:
        import av
        import pyarrow
        import pyarrow.parquet
        import pandas
    except ImportError as exc:
        raise LeRobotWriteError(f"writing LeRobot datasets needs {exc.name}; install the extra: "
                                "pip install -e '.[lerobot-export]'") from None
    return av, pyarrow, pyarrow.parquet, pandas


# ---- statistics -----------------------------------------------------------------------------------------------------
def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics over the first axis (frames): min, max, mean, std, count, quantiles; each of the feature's shape."""
    values = np.asarray(values, dtype=np.float64)
    stats = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
             "count": np.array([len(values)])}
    for q, level in zip(np.quantile(values, QUANTILES, axis=0), QUANTILES):
        stats[f"q{round(level * 100):02d}"] = q
    return stats


def image_stats(images: np.ndarray, scale: float) -> dict[str, np.ndarray]:
    """(N, H, W, C) -> per-channel statistics of shape (C, 1, 1) of images / scale; count = N images."""
    n, _, _, channels = images.shape
    stats = feature_stats(images.reshape(-1, channels) / scale)
    stats = {k: v if k == "count" else v.reshape(channels, 1, 1) for k, v in stats.items()}
    stats["count"] = np.array([n])
    return stats


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from episode statistics, as LeRobot aggregates them."""
    out = {}
    for key in per_episode[0]:
        parts = [s[key] for s in per_episode]
        counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
        total = counts.sum()
        weights = counts.reshape((-1,) + (1,) * np.ndim(parts[0]["mean"]))
        means = np.stack([p["mean"] for p in parts])
        mean = (means * weights).sum(0) / total
        variance = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * weights).sum(0) / total
        merged = {"min": np.min([p["min"] for p in parts], 0), "max": np.max([p["max"] for p in parts], 0),
                  "mean": mean, "std": np.sqrt(variance), "count": np.array([int(total)])}
        for name in parts[0]:
            if name.startswith("q"):
                merged[name] = (np.stack([p[name] for p in parts]) * weights).sum(0) / total
        out[key] = merged
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {key: {name: np.asarray(v).tolist() for name, v in s.items()} for key, s in stats.items()}


# ---- video ----------------------------------------------------------------------------------------------------------
class _VideoFile:
    """One MP4 of one video key: episodes' frames appended to a single stream at 1/fps steps."""

    def __init__(self, av, path: Path, fps: int, width: int, height: int, config: LeRobotWriterConfig):
        from fractions import Fraction

        path.parent.mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("SVT_LOG", SVT_LOG_ERRORS_ONLY)  # SVT-AV1 prints its banner to stderr otherwise
        self.path = path
        self.frames = 0
        self._av = av
        self._container = av.open(str(path), "w")
        options = {"g": str(config.gop), "crf": str(config.crf)}
        if config.video_codec == "libsvtav1":
            options["preset"] = str(config.svtav1_preset)
            if config.encoder_threads is not None:
                options["svtav1-params"] = f"lp={config.encoder_threads}"
        elif config.encoder_threads is not None:
            options["threads"] = str(config.encoder_threads)
        self._stream = self._container.add_stream(config.video_codec, rate=fps, options=options)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = config.pix_fmt
        self._stream.time_base = Fraction(1, fps)
        self.codec_name = self._stream.codec_context.codec.canonical_name

    def add(self, rgb: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def bytes_written(self) -> int:
        """The file's size so far (the muxer creates it with its first packet; the encoder holds a few frames)."""
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


# ---- the writer -----------------------------------------------------------------------------------------------------
class LeRobotWriter:
    """Writes one LeRobot v3.0 dataset into `root` (a new or empty folder).

        writer = LeRobotWriter(root, fps=15, features={...}, robot_type="leap_hand_right")
        writer.start_episode("pick up the cube")
        for frame in frames:
            writer.add_frame({"observation.state": ..., "observation.images.main": rgb, ...})
        writer.end_episode({"adaptac/source": "pick/ep0.mcap"})   # extra columns of meta/episodes
        writer.finish()   # meta/info.json, stats.json, tasks.parquet, episodes parquet

    Nothing is readable before `finish()`; `abort()` closes open files (the caller removes the folder).
    """

    def __init__(self, root: os.PathLike | str, fps: int, features: dict[str, dict], robot_type: str | None = None,
                 config: LeRobotWriterConfig = LeRobotWriterConfig()):
        self._av, self._pa, self._pq, self._pd = _import_format_libraries()
        if int(fps) != fps or fps <= 0:
            raise LeRobotWriteError(f"LeRobot datasets have a whole number of frames per second, got {fps}")
        clash = sorted(set(features) & set(DEFAULT_FEATURES))
        if clash or any("/" in key for key in features):
            raise LeRobotWriteError(f"feature names must not contain '/' nor be one of {sorted(DEFAULT_FEATURES)} "
                                    f"(got {clash or [k for k in features if '/' in k]})")
        self.root = Path(root)
        self.fps = int(fps)
        self.config = config
        self.robot_type = robot_type
        self.features = {key: {**spec, "shape": list(spec["shape"])} for key, spec in features.items()}
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.image_keys = [k for k, f in self.features.items() if f["dtype"] == "image"]
        self.value_keys = [k for k, f in self.features.items() if f["dtype"] not in ("video", "image")]
        for key in self.video_keys:
            height, width, channels = self.features[key]["shape"]
            if channels != 3 or height % 2 or width % 2:
                raise LeRobotWriteError(f"video {key} must be (H, W, 3) with even H and W for {config.pix_fmt}, got "
                                        f"{self.features[key]['shape']}")
        self._schema = self._arrow_schema()
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.episode_stats: list[dict] = []
        self.total_frames = 0
        self._data_file = (0, 0)
        self._data_writer = None
        self._videos: dict[str, _VideoFile] = {}
        self._video_file = dict.fromkeys(self.video_keys, (0, 0))
        self._episode = None

    # ---- schema -------------------------------------------------------------------------------------------------
    def _value_type(self, spec):
        pa = self._pa
        item = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
                "bool": pa.bool_()}.get(spec["dtype"])
        if item is None:
            raise LeRobotWriteError(f"feature dtype {spec['dtype']!r} is not supported (float32, float64, int32, "
                                    "int64, bool, image, video)")
        shape = spec["shape"]
        if shape == [1]:
            return item
        for size in reversed(shape):
            item = pa.list_(item, size)
        return item

    def _arrow_schema(self):
        pa = self._pa
        image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets.Image()'s storage
        fields = [pa.field(k, image if f["dtype"] == "image" else self._value_type(f))  # in the features' order
                  for k, f in self.features.items() if f["dtype"] != "video"]
        fields += [pa.field(k, self._value_type(spec)) for k, spec in DEFAULT_FEATURES.items()]
        return pa.schema(fields)

    # ---- episodes -----------------------------------------------------------------------------------------------
    def start_episode(self, task: str) -> None:
        if self._episode is not None:
            raise LeRobotWriteError("start_episode called twice without end_episode")
        if not task:
            raise LeRobotWriteError("every episode needs a task string")
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        self._roll_data_file()
        video_from = {}
        for key in self.video_keys:
            self._roll_video_file(key)
            video_from[key] = self._videos[key].frames
        self._episode = {"task": task, "frames": 0, "rows": [], "values": {k: [] for k in self.value_keys},
                         "images": {k: [] for k in self.image_keys + self.video_keys}, "video_from": video_from,
                         "data_file": self._data_file, "from_index": self.total_frames}

    def add_frame(self, frame: dict[str, np.ndarray]) -> None:
        episode = self._episode
        if episode is None:
            raise LeRobotWriteError("add_frame before start_episode")
        missing = sorted(set(self.features) - set(frame))
        extra = sorted(set(frame) - set(self.features))
        if missing or extra:
            raise LeRobotWriteError(f"frame {episode['frames']}: missing features {missing}, unknown {extra}")
        row = {}
        for key in self.value_keys:
            spec = self.features[key]
            value = np.asarray(frame[key], dtype=np.dtype(spec["dtype"]))
            shape = tuple(spec["shape"])
            if value.shape != shape and not (shape == (1,) and value.shape == ()):
                raise LeRobotWriteError(f"{key} has shape {value.shape}, the feature is {shape}")
            episode["values"][key].append(value.reshape(shape))
        for key in self.image_keys:
            image = self._check_image(key, frame[key])
            row[key] = {"bytes": self._png(image), "path": None}
            episode["images"][key].append(self._stats_thumbnail(image))
        for key in self.video_keys:
            image = self._check_image(key, frame[key])
            self._videos[key].add(image)
            episode["images"][key].append(self._stats_thumbnail(image))
        episode["rows"].append(row)
        episode["frames"] += 1
        if len(episode["rows"]) >= self.config.row_group_frames:
            self._flush_rows()

    def end_episode(self, extra: dict | None = None) -> int:
        """Close the episode; `extra`: more columns for its meta/episodes row. Returns its frame count."""
        episode = self._episode
        if episode is None:
            raise LeRobotWriteError("end_episode before start_episode")
        if episode["frames"] == 0:
            raise LeRobotWriteError("an episode needs at least one frame")
        self._flush_rows()
        index = len(self.episodes)
        n = episode["frames"]
        stats = {key: feature_stats(np.stack(episode["values"][key])) for key in self.value_keys}
        sampled = self._stats_frame_indices(n)
        for key in self.image_keys + self.video_keys:
            images = np.stack([episode["images"][key][i] for i in sampled])
            stats[key] = image_stats(images, UINT8_SCALE if images.dtype == np.uint8 else 1.0)
        frame_index = np.arange(n)
        for key, values in (("timestamp", frame_index / self.fps), ("frame_index", frame_index),
                            ("episode_index", np.full(n, index)), ("index", episode["from_index"] + frame_index),
                            ("task_index", np.full(n, self.tasks[episode["task"]]))):
            stats[key] = feature_stats(values.reshape(n, 1))  # LeRobot keeps these columns' statistics too
        record = {"episode_index": index, "tasks": [episode["task"]], "length": n,
                  "data/chunk_index": episode["data_file"][0], "data/file_index": episode["data_file"][1],
                  "dataset_from_index": episode["from_index"], "dataset_to_index": episode["from_index"] + n}
        for key in self.video_keys:
            chunk, file = self._video_file[key]
            start = episode["video_from"][key] / self.fps
            record.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                           f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": start + n / self.fps})
        record.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for key, feature in stats.items():
            record.update({f"stats/{key}/{name}": np.asarray(v).tolist() for name, v in feature.items()})
        record.update(extra or {})
        self.episodes.append(record)
        self.episode_stats.append(stats)
        self.total_frames += n
        self._episode = None
        return n

    def _flush_rows(self) -> None:
        episode = self._episode
        rows = episode["rows"]
        if not rows:
            return
        pa = self._pa
        first = episode["frames"] - len(rows)  # frame index of rows[0]
        frame_index = np.arange(first, episode["frames"], dtype=np.int64)
        columns = {}
        for key in self.value_keys:
            values = np.stack(episode["values"][key][first:])
            columns[key] = self._arrow_column(values, self._schema.field(key).type)
        for key in self.image_keys:
            columns[key] = pa.array([r[key] for r in rows], type=self._schema.field(key).type)
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(len(rows), len(self.episodes), dtype=np.int64))
        columns["index"] = pa.array(episode["from_index"] + frame_index)
        columns["task_index"] = pa.array(np.full(len(rows), self.tasks[episode["task"]], dtype=np.int64))
        table = pa.Table.from_pydict(columns, schema=self._schema)
        if self._data_writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self._data_file[0], file_index=self._data_file[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = self._pq.ParquetWriter(path, self._schema, compression="snappy")
        self._data_writer.write_table(table)
        episode["rows"] = []

    def _arrow_column(self, values: np.ndarray, arrow_type):
        pa = self._pa
        array = pa.array(values.reshape(-1))
        for size in reversed(values.shape[1:]):
            array = pa.FixedSizeListArray.from_arrays(array, size)
        return array.cast(arrow_type)

    def _check_image(self, key: str, image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        shape = tuple(self.features[key]["shape"])
        if image.ndim == 2:
            image = image[..., None]
        if image.shape != shape:
            raise LeRobotWriteError(f"{key} is {image.shape}, the feature is {shape} (every frame of a dataset has "
                                    "the same size)")
        if self.features[key]["dtype"] == "video" and image.dtype != np.uint8:
            raise LeRobotWriteError(f"{key}: video frames are uint8 RGB, got {image.dtype}")
        if image.dtype not in (np.uint8, np.uint16):
            raise LeRobotWriteError(f"{key}: images are uint8 or uint16, got {image.dtype}")
        return image

    def _png(self, image: np.ndarray) -> bytes:
        import cv2

        if image.shape[-1] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        ok, buffer = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, self.config.png_compress_level])
        if not ok:
            raise LeRobotWriteError(f"PNG encoding failed for an image of shape {image.shape}")
        return buffer.tobytes()

    def _stats_frame_indices(self, n: int) -> np.ndarray:
        c = self.config
        count = max(min(c.stats_min_frames, n), min(int(n ** c.stats_frames_power), c.stats_max_frames))
        return np.unique(np.round(np.linspace(0, n - 1, count)).astype(int))

    def _stats_thumbnail(self, image: np.ndarray) -> np.ndarray:
        stride = max(1, max(image.shape[:2]) // self.config.stats_image_size)
        return image[::stride, ::stride]

    # ---- files --------------------------------------------------------------------------------------------------
    def _roll_data_file(self) -> None:
        if self._data_writer is None:
            return
        path = self.root / DATA_PATH.format(chunk_index=self._data_file[0], file_index=self._data_file[1])
        if path.stat().st_size >= self.config.data_files_size_in_mb * MEGABYTE:
            self._data_writer.close()
            self._data_writer = None
            self._data_file = self._next_file(self._data_file)

    def _roll_video_file(self, key: str) -> None:
        video = self._videos.get(key)
        if video is not None and video.bytes_written() < self.config.video_files_size_in_mb * MEGABYTE:
            return
        if video is not None:
            video.close()
            self._video_file[key] = self._next_file(self._video_file[key])
        chunk, file = self._video_file[key]
        height, width, _ = self.features[key]["shape"]
        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
        self._videos[key] = _VideoFile(self._av, path, self.fps, width, height, self.config)

    def _next_file(self, current: tuple[int, int]) -> tuple[int, int]:
        chunk, file = current
        return (chunk + 1, 0) if file == self.config.chunks_size - 1 else (chunk, file + 1)

    def finish(self) -> None:
        if self._episode is not None:
            raise LeRobotWriteError("finish called inside an episode; call end_episode first")
        if not self.episodes:
            raise LeRobotWriteError("no episode was written")
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        codecs = {}
        for key, video in self._videos.items():
            video.close()
            codecs[key] = video.codec_name
        self._videos = {}
        pa, pq = self._pa, self._pq
        features = dict(self.features)
        for key in self.video_keys:
            height, width, channels = features[key]["shape"]
            features[key] = {**features[key], "info": {
                "video.height": height, "video.width": width, "video.codec": codecs[key],
                "video.pix_fmt": self.config.pix_fmt, "video.is_depth_map": False, "video.fps": self.fps,
                "video.channels": channels, "has_audio": False}}
        features.update(DEFAULT_FEATURES)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
                "total_episodes": len(self.episodes), "total_frames": self.total_frames,
                "total_tasks": len(self.tasks), "chunks_size": self.config.chunks_size,
                "data_files_size_in_mb": self.config.data_files_size_in_mb,
                "video_files_size_in_mb": self.config.video_files_size_in_mb, "fps": self.fps,
                "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.video_keys else None, "features": features}
        self._write_json(INFO_PATH, info)
        self._write_json(STATS_PATH, _jsonable(aggregate_stats(self.episode_stats)))
        tasks = self._pd.DataFrame({"task_index": list(self.tasks.values())}, index=list(self.tasks))
        tasks.to_parquet(self.root / TASKS_PATH)
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        columns = {key: [e.get(key) for e in self.episodes] for key in self.episodes[0]}
        pq.write_table(pa.Table.from_pydict(columns), path, compression="snappy")

    def _write_json(self, relative: str, data: dict) -> None:
        path = self.root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=4, ensure_ascii=False))

    def abort(self) -> None:
        """Close every open file without finishing (after an error)."""
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for video in self._videos.values():
            try:
                video.close()
            except Exception:  # a half-written stream may refuse to flush; the folder is discarded anyway
                pass
        self._videos = {}


__all__ = ["CODEBASE_VERSION", "LeRobotWriteError", "LeRobotWriter", "LeRobotWriterConfig", "aggregate_stats",
           "feature_stats", "image_stats"]
