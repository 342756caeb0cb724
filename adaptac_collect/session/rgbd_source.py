"""The operator's RGB-D camera (an Intel RealSense, live or a recorded .bag/.db3) as the frame source of the
tracked operator source: colour with depth aligned to it, the device's own intrinsics, hardware stamps mapped onto
the process clock (`adaptac_collect.devices.realsense`, the recorder's RealSense driver)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptac_collect.devices.base import DeviceDisconnected, DeviceTimeout
from adaptac_collect.devices.real_config import RealSenseConfig
from adaptac_collect.errors import UsageError

REALSENSE_SOURCE_PREFIX = "realsense"
RECORDING_SUFFIXES = (".bag", ".db3")
READ_POLL_S = 0.2  # read() looks whether the source was closed this often while the camera is silent


@dataclass
class RGBDVideoFrame:
    index: int  # the camera's frame number
    timestamp_ns: int  # the hardware stamp on the process clock
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None  # (H, W) uint16 aligned to `rgb`, in the device's depth units (intrinsics.depth_scale_m)
    host_time_ns: int  # when the frame set arrived


def is_rgbd_source(text: str) -> bool:
    """`realsense`, `realsense:SERIAL`, or a RealSense recording (.bag / .db3)."""
    return (text == REALSENSE_SOURCE_PREFIX or text.startswith(REALSENSE_SOURCE_PREFIX + ":")
            or Path(text).suffix.lower() in RECORDING_SUFFIXES)


def realsense_config_for(text: str, base: RealSenseConfig | None = None) -> RealSenseConfig:
    """The camera config `--source TEXT` names (resolution and rate of a live camera from `base`)."""
    import dataclasses

    base = base or RealSenseConfig(name="operator")
    if Path(text).suffix.lower() in RECORDING_SUFFIXES:
        if not Path(text).is_file():
            raise UsageError(f"--source {text}: the RealSense recording does not exist")
        return dataclasses.replace(base, playback_file=str(text), serial="")
    serial = text.partition(":")[2]
    return dataclasses.replace(base, serial=serial, playback_file="")


class RealSenseOperatorVideo:
    """A RealSense camera behind the `VideoSource` interface, with depth: `read()` returns `RGBDVideoFrame`s and None
    once the camera ended (end of the recording, unplugged past its reconnect budget, closed)."""

    provides_depth = True
    is_camera = True  # stamps are on the process clock already (a recording plays back in real time)

    def __init__(self, config: RealSenseConfig):
        from adaptac_collect.devices.realsense import RealSenseCamera

        if not config.enable_depth:
            raise UsageError("the operator's RealSense needs depth (enable_depth) for the wrist position")
        self.config = config
        self.camera = RealSenseCamera(config, playback_any_mode=bool(config.playback_file))
        self.camera.start()  # DeviceError naming the camera (and the connected serials) when it cannot start
        self.intrinsics = self.camera.intrinsics
        self.width, self.height = self.intrinsics.width, self.intrinsics.height
        self.fps = self.camera.fps
        self.frame_count = None
        self.source = config.playback_file or f"{REALSENSE_SOURCE_PREFIX}:{config.serial or 'any'}"
        self._closed = threading.Event()
        self.end_reason = ""
        # A recording waits for the first read (the tracker's start), as a person would press play.
        self._waiting_to_play = bool(config.playback_file)
        if self._waiting_to_play:
            self.camera.pause_playback()

    def read(self) -> RGBDVideoFrame | None:
        if self._waiting_to_play:
            self._waiting_to_play = False
            self.camera.resume_playback()
        while not self._closed.is_set():
            try:
                frame = self.camera.read(READ_POLL_S)
            except DeviceTimeout:
                continue  # a stalled camera reconnects on its own; its read() says when it gives up
            except DeviceDisconnected as exc:
                self.end_reason = str(exc)
                return None
            return RGBDVideoFrame(frame.frame_index, frame.device_time_ns, frame.color, frame.depth,
                                  frame.host_time_ns)
        return None

    @property
    def dropped(self) -> int:
        """Frames the camera skipped or its queue dropped (the tracker fell behind)."""
        return self.camera.dropped_samples()

    def close(self) -> None:
        self._closed.set()
        self.camera.close()
