"""Frames from a video file or a camera, RGB, with timestamps."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

_NS_PER_S = 1_000_000_000


@dataclass
class VideoFrame:
    index: int
    timestamp_ns: int  # files: index / fps (from 0); cameras: the source's `clock_ns` at capture
    rgb: np.ndarray  # (H, W, 3) uint8


class VideoSource:
    """Open a video file (path) or a camera (integer id); iterate `VideoFrame`s.

    The first frame is decoded at open time, so a file OpenCV cannot decode fails here with its name in the error.
    `clock_ns` stamps camera frames (default `time.time_ns`; recording passes the process clock
    `adaptac_collect.clock.now_ns`); file frames are stamped on the file's own timeline.
    """

    def __init__(self, source: str | int | Path, fps: float | None = None,
                 clock_ns: Callable[[], int] | None = None):
        self.source = source
        self.clock_ns = clock_ns or time.time_ns
        self.is_camera = isinstance(source, int)
        if not self.is_camera:
            path = Path(source)
            if not path.is_file():
                raise FileNotFoundError(f"video file {path} does not exist")
            self._cap = cv2.VideoCapture(str(path))
            what = f"video file {path}"
        else:
            self._cap = cv2.VideoCapture(source)
            what = f"camera {source}"
        if not self._cap.isOpened():
            raise ValueError(f"cannot open {what}: OpenCV has no backend that decodes it (is it a video?)")
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            self._cap.release()
            raise ValueError(f"cannot decode {what}: no frame could be read (corrupt, empty or unsupported codec)")
        self._pending = bgr
        reported = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps or (reported if reported and reported > 0 else 30.0))
        self.width = int(bgr.shape[1])
        self.height = int(bgr.shape[0])
        count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.frame_count = count if (count > 0 and not self.is_camera) else None
        self._index = 0

    def read(self) -> VideoFrame | None:
        """The next frame, or None at the end of a file."""
        if self._cap is None:
            raise RuntimeError(f"VideoSource {self.source} is closed")
        if self._pending is not None:
            bgr, self._pending = self._pending, None
        else:
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                return None
        stamp = int(self.clock_ns()) if self.is_camera else int(round(self._index * _NS_PER_S / self.fps))
        frame = VideoFrame(self._index, stamp, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        self._index += 1
        return frame

    def __iter__(self):
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PrefetchedVideo:
    """A `VideoSource` decoded ahead on its own thread (up to `frames` waiting), so decoding overlaps tracking:
    the tracker's thread then spends its time in the tracker only. Same interface as `VideoSource`; a decoding error
    is raised from `read()`."""

    def __init__(self, video: VideoSource, frames: int = 2):
        import queue
        import threading

        if frames < 1:
            raise ValueError(f"prefetch needs at least 1 frame of room, got {frames}")
        self.video = video
        self.source, self.is_camera, self.fps = video.source, video.is_camera, video.fps
        self.width, self.height, self.frame_count = video.width, video.height, video.frame_count
        self._queue: queue.Queue = queue.Queue(maxsize=frames)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._ended = False
        self._thread = threading.Thread(target=self._decode, name="video-prefetch", daemon=True)
        self._thread.start()

    def _decode(self) -> None:
        import queue

        try:
            while not self._stop.is_set():
                frame = self.video.read()
                while not self._stop.is_set():
                    try:
                        self._queue.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if frame is None:
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the reader
            self._error = exc
            self._queue.put(None)

    def read(self) -> VideoFrame | None:
        if self._ended:
            return None
        frame = self._queue.get()
        if frame is None:
            self._ended = True
            if self._error is not None:
                raise self._error
        return frame

    def frame_waiting(self) -> bool:
        """`read()` would return at once (a decoded frame, the end or an error is waiting)."""
        return self._ended or not self._queue.empty()

    def __iter__(self):
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.video.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
