"""Intel RealSense RGB-D cameras through pyrealsense2 (extra `realsense`; on Debian/Ubuntu it also needs the
system package `libusb-1.0-0` to import).

Each camera streams RGB colour and (optionally) depth aligned to the colour image at the configured resolution and
rate, opened by serial number. A capture thread waits for frame sets, aligns them, copies the pixels out of
librealsense's buffers and queues `RGBDFrame`s (the oldest is dropped, and counted, when `read()` falls behind).

Timestamps: `host_time_ns` is the process clock when the frame set arrived; `device_time_ns` is the camera's
hardware timestamp mapped onto the process clock by `DeviceClockMapper` (minimum-offset tracking, so transport
jitter does not leak into the device stamps). `frame_index` is the colour frame number; a jump in it counts the
frames the camera dropped (`stats()['dropped']`). librealsense's syncer may send a colour frame more than once,
paired with different depth frames; the driver keeps the pairing whose depth timestamp is closest (a frame whose
depth stamp is within half a frame period is emitted at once, otherwise when the next colour frame arrives).

Unplug / stall: when no frame arrives for `frame_timeout_s` or librealsense raises, the pipeline is restarted up
to `reconnect_attempts` times, `reconnect_interval_s` apart; frames resume with the mapping reset. A `read()` while
the camera reconnects waits like any other read (a frame, or `DeviceTimeout` after its timeout); only when the
budget is spent does `read()` raise `DeviceDisconnected`, after the frames already queued. The camera's lifecycle
(`state`: not started, streaming, reconnecting, ended) changes only under the lock `read()` waits on, so a read can
never see the half-torn-down pipeline of a reconnect.

Playback: `playback_file` replays a recording (`rs.config.enable_device_from_file`, .db3 from librealsense 2.59's
recorder or a .bag); the end of the file is `DeviceDisconnected`. `open_realsense_cameras` opens several cameras.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import (
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    RGBDFrame,
)
from adaptac_collect.devices.real_config import RealSenseConfig

REALSENSE_EXTRA_HINT = (
    "pip install 'adaptac[realsense]' (pyrealsense2; on Debian/Ubuntu also apt-get install libusb-1.0-0)"
)
MS_TO_NS = 1_000_000
CAPTURE_POLL_S = 0.1  # the capture thread checks for close() at least this often
# lifecycle states (RealSenseCamera.state)
NOT_STARTED = "not started"
STREAMING = "streaming"
RECONNECTING = "reconnecting"
ENDED = "ended"
# librealsense distortion models -> the names foxglove.CameraCalibration uses
DISTORTION_NAMES = {
    "none": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "modified_brown_conrady": "plumb_bob",
    "inverse_brown_conrady": "plumb_bob",
    "kannala_brandt4": "equidistant",
    "ftheta": "equidistant",
}


def import_pyrealsense2():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise ImportError(f"the RealSense driver needs pyrealsense2: {REALSENSE_EXTRA_HINT} ({exc})") from exc
    return rs


def intrinsics_from_profile(rs, video_profile, depth_scale_m: float) -> CameraIntrinsics:
    intr = video_profile.get_intrinsics()
    model = str(intr.model).split(".")[-1]
    return CameraIntrinsics(
        width=intr.width,
        height=intr.height,
        fx=float(intr.fx),
        fy=float(intr.fy),
        cx=float(intr.ppx),
        cy=float(intr.ppy),
        distortion_model=DISTORTION_NAMES.get(model, "plumb_bob"),
        distortion=tuple(float(c) for c in intr.coeffs),
        depth_scale_m=float(depth_scale_m),
    )


class RealSenseCamera(Camera):
    """`playback_any_mode`: play a recording at whatever resolution and rate it holds (the operator's camera file)
    instead of requiring `config`'s."""

    def __init__(self, config: RealSenseConfig, playback_any_mode: bool = False):
        self.config = config
        self.playback_any_mode = playback_any_mode
        self.name = config.name
        self._rs = None
        self._pipeline = None
        self._profile = None
        self._align = None
        self._intrinsics: CameraIntrinsics | None = None
        self._mapper = clock.DeviceClockMapper()
        self._queue: collections.deque[RGBDFrame] = collections.deque()
        self._cond = threading.Condition()
        self._end: DeviceError | None = None
        self._state = NOT_STARTED  # changed only under self._cond
        self._reconnect_attempt = 0  # the attempt in progress while reconnecting (1-based)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_frame_number: int | None = None
        self._pending = None  # (frame number, frame set, host ns, depth-colour skew ms) awaiting a better depth
        # depth and colour stamps closer than half a frame period belong to the same exposure
        self._matched_skew_ms = 500.0 / config.fps
        self.fps = float(config.fps)  # the stream's actual rate once started (a recording's own)
        self.frames = 0
        self.dropped = 0  # frames the camera skipped (gaps in frame numbers)
        self.duplicates = 0
        self.reconnects = 0
        self.queue_dropped = 0
        self.timestamp_domain: str | None = None  # hardware_clock normally; system_time without frame metadata

    # -- properties ---------------------------------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise DeviceError(f"camera {self.name}: intrinsics are known once start() has opened the camera")
        return self._intrinsics

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        return np.asarray(self.config.base_from_camera, dtype=np.float64).reshape(4, 4)

    @property
    def playback(self):
        """The rs.playback device when replaying a file (pause / seek for offline checks), else None."""
        if self._profile is None or not self.config.playback_file:
            return None
        return self._profile.get_device().as_playback()

    def pause_playback(self) -> None:
        """Hold a recording where it is (e.g. opened for its intrinsics long before the first read)."""
        if self.playback is not None:
            self.playback.pause()

    def resume_playback(self) -> None:
        """Go on from where `pause_playback` held it: the frames queued before are dropped (they are old) and the
        clock mapping starts over (the recording's clock stood still while the process clock ran on)."""
        if self.playback is None:
            return
        with self._cond:  # (the last frame number stays: a frame the playback sends again is a duplicate)
            self._queue.clear()
            self._pending = None
            self._mapper = clock.DeviceClockMapper()
        self.playback.resume()

    @property
    def state(self) -> str:
        """NOT_STARTED, STREAMING, RECONNECTING or ENDED."""
        with self._cond:
            return self._state

    def _set_state(self, state: str, attempt: int = 0) -> None:
        with self._cond:
            if self._state != ENDED:  # the end is final
                self._state = state
                self._reconnect_attempt = attempt
            self._cond.notify_all()

    def dropped_samples(self) -> int:
        return self.dropped + self.queue_dropped

    def stats(self) -> dict:
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "duplicates": self.duplicates,
            "reconnects": self.reconnects,
            "queue_dropped": self.queue_dropped,
            "timestamp_domain": self.timestamp_domain,
        }

    # -- lifecycle ----------------------------------------------------------------------------------------------------
    def start(self) -> None:
        with self._cond:
            if self._state != NOT_STARTED:  # idempotent; a closed camera stays ended
                return
        self._rs = import_pyrealsense2()
        self._open()
        self._set_state(STREAMING)
        self._thread = threading.Thread(target=self._capture, name=f"realsense-{self.name}", daemon=True)
        self._thread.start()

    def _describe(self) -> str:
        if self.config.playback_file:
            return f"camera {self.name} (playback {self.config.playback_file})"
        return f"camera {self.name} (serial {self.config.serial or 'any'})"

    def _open(self) -> None:
        rs = self._rs
        cfg = rs.config()
        if self.config.playback_file:
            if not Path(self.config.playback_file).exists():
                raise DeviceError(f"{self._describe()}: the recording does not exist")
            cfg.enable_device_from_file(self.config.playback_file, repeat_playback=False)
        else:
            # pipeline.start() waits ~15 s for a missing device; asking the context first fails fast
            connected = self._connected_serials()
            if (self.config.serial and self.config.serial not in connected) or not connected:
                raise DeviceError(
                    f"{self._describe()} is not connected; connected RealSense serials: {connected or 'none'} "
                    "(check the USB 3 cable, or set the camera's serial from `adaptac-collect devices`)"
                )
            if self.config.serial:
                cfg.enable_device(self.config.serial)
            if self.config.enable_depth:
                self._request_depth_units(self.config.serial or connected[0])
        w, h, fps = self.config.width, self.config.height, self.config.fps
        if self.config.playback_file and self.playback_any_mode:
            w = h = fps = 0  # 0: whatever mode the recording holds
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        if self.config.enable_depth:
            cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise DeviceError(
                f"{self._describe()} did not start at {w}x{h}@{fps} ({exc}); check that the camera supports that "
                "mode (realsense-viewer lists them)"
            ) from exc
        try:
            device = profile.get_device()
            if self.config.playback_file:
                device.as_playback().set_real_time(self.config.playback_real_time)
            depth_scale = self.config.depth_units_m
            if self.config.enable_depth:
                depth_scale = device.first_depth_sensor().get_depth_scale()  # what the camera actually uses
            color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
            self._intrinsics = intrinsics_from_profile(rs, color_profile, depth_scale)
            self.fps = float(color_profile.fps())
            self._matched_skew_ms = 500.0 / self.fps
        except RuntimeError as exc:  # the device vanished right after starting: do not leak a running pipeline
            try:
                pipeline.stop()
            except RuntimeError:
                pass
            raise DeviceError(f"{self._describe()} started but could not be queried ({exc})") from exc
        self._align = rs.align(rs.stream.color) if self.config.enable_depth else None
        self._pipeline = pipeline
        self._profile = profile

    def _request_depth_units(self, serial: str) -> None:
        """Set the depth unit before streaming starts (D400 cameras accept it; others keep their own)."""
        rs = self._rs
        for device in rs.context().query_devices():
            if device.get_info(rs.camera_info.serial_number) != serial:
                continue
            sensor = device.first_depth_sensor()
            if sensor.supports(rs.option.depth_units) and not sensor.is_option_read_only(rs.option.depth_units):
                try:
                    sensor.set_option(rs.option.depth_units, self.config.depth_units_m)
                except RuntimeError:  # out of the camera's range: its own unit is reported in the intrinsics
                    pass

    def _connected_serials(self) -> list[str]:
        rs = self._rs
        return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]

    def _close_pipeline(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:  # already stopped or the device is gone
                pass
        self._pipeline = None
        self._profile = None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_pipeline()
        self._finish(DeviceDisconnected(f"{self._describe()} was closed"))

    # -- capture -------------------------------------------------------------------------------------------------------
    def _finish(self, error: DeviceError) -> None:
        with self._cond:
            if self._end is None:
                self._end = error
            self._state = ENDED
            self._cond.notify_all()

    def _playback_ended(self) -> bool:
        playback = self.playback
        return playback is not None and playback.current_status() == self._rs.playback_status.stopped

    def _capture(self) -> None:
        try:
            self._capture_until_the_end()
        except Exception as exc:  # noqa: BLE001 - a reader must learn that no frame will come, never wait forever
            self._finish(DeviceDisconnected(f"{self._describe()}: the capture thread failed ({exc!r})"))

    def _capture_until_the_end(self) -> None:
        # wait in short slices so close() is prompt; a stall is frame_timeout_s without a frame
        slice_ms = int(min(self.config.frame_timeout_s, CAPTURE_POLL_S) * 1000)
        last_frame_s = time.monotonic()
        while not self._stop.is_set():
            raised = False
            try:
                ok, frames = self._pipeline.try_wait_for_frames(slice_ms)
            except RuntimeError as exc:  # librealsense raises when the device disappears
                ok, frames, failure, raised = False, None, str(exc), True
            else:
                failure = "" if ok else f"no frame for {self.config.frame_timeout_s} s"
            if self._stop.is_set():
                break
            if ok:
                self._handle(frames, clock.now_ns())
                last_frame_s = time.monotonic()
                continue
            self._emit_pending()  # the stream paused: the last frame will get no better match
            if self.config.playback_file and self._playback_ended():
                self._finish(DeviceDisconnected(f"{self._describe()}: end of the recording"))
                return
            if raised or time.monotonic() - last_frame_s >= self.config.frame_timeout_s:
                if not self._reconnect(failure):
                    return
                last_frame_s = time.monotonic()

    def _reconnect(self, failure: str) -> bool:
        self._set_state(RECONNECTING, 1)
        self._close_pipeline()
        for attempt in range(1, self.config.reconnect_attempts + 1):
            self._set_state(RECONNECTING, attempt)
            if self._stop.wait(self.config.reconnect_interval_s):
                return False
            try:
                self._open()
            except (DeviceError, RuntimeError):  # still gone (librealsense raises RuntimeError mid-enumeration)
                self._close_pipeline()
                continue
            self.reconnects += 1
            self._last_frame_number = None
            self._pending = None
            self._mapper = clock.DeviceClockMapper()  # a re-enumerated camera restarts its clock
            self._set_state(STREAMING)
            return True
        self._finish(
            DeviceDisconnected(
                f"{self._describe()} is gone ({failure}); {self.config.reconnect_attempts} reconnect attempts "
                "failed: check the USB cable (a USB 3 port) and restart"
            )
        )
        return False

    def _handle(self, frames, host_ns: int) -> None:
        """Choose, per colour frame, the frame set whose depth is closest in time, then emit it."""
        color = frames.get_color_frame()
        if not color:
            return
        number = int(color.get_frame_number())
        if self.timestamp_domain is None:
            self.timestamp_domain = str(color.get_frame_timestamp_domain()).split(".")[-1]
        skew = 0.0
        if self.config.enable_depth:
            depth = frames.get_depth_frame()
            if not depth:
                return
            skew = abs(depth.get_timestamp() - color.get_timestamp())
        pending = self._pending
        if pending is not None and number == pending[0]:
            self.duplicates += 1
            if skew < pending[3]:  # the syncer re-sent this colour frame with a better matching depth frame
                self._pending = (number, frames, pending[2], skew)
        elif number == self._last_frame_number:
            self.duplicates += 1  # already emitted
            return
        else:
            self._emit_pending()
            last = self._last_frame_number
            if last is not None and number > last + 1:
                self.dropped += number - last - 1
            self._last_frame_number = number
            self._pending = (number, frames, host_ns, skew)
        if self._pending is not None and self._pending[3] <= self._matched_skew_ms:
            self._emit_pending()

    def _emit_pending(self) -> None:
        if self._pending is None:
            return
        number, frames, host_ns, _ = self._pending
        self._pending = None
        if self._align is not None:
            frames = self._align.process(frames)
        color = frames.get_color_frame()
        device_ns = self._mapper.map(int(round(color.get_timestamp() * MS_TO_NS)), host_ns)
        color_image = np.asanyarray(color.get_data()).copy()
        depth_image = None
        if self._align is not None:
            depth_image = np.asanyarray(frames.get_depth_frame().get_data()).copy()
        frame = RGBDFrame(color_image, depth_image, host_ns, device_ns, number)
        with self._cond:
            if len(self._queue) >= self.config.queue_size:
                self._queue.popleft()
                self.queue_dropped += 1
            self._queue.append(frame)
            self.frames += 1
            self._cond.notify_all()

    def read(self, timeout_s: float) -> RGBDFrame:
        """The oldest queued frame. While the camera reconnects this waits like any read: a frame from the reopened
        stream, or DeviceTimeout; DeviceDisconnected only once the camera has ended (budget spent, closed, end of
        the recording) and the queue is empty."""
        with self._cond:
            if self._state == NOT_STARTED:
                raise DeviceError(f"{self._describe()} read before start(); call start() first")
            if not self._cond.wait_for(lambda: self._queue or self._end is not None, timeout=timeout_s):
                doing = ""
                if self._state == RECONNECTING:
                    doing = f" (reconnecting: attempt {self._reconnect_attempt} of {self.config.reconnect_attempts})"
                raise DeviceTimeout(f"{self._describe()}: no frame within {timeout_s:.3f} s{doing}")
            if self._queue:
                return self._queue.popleft()
            raise self._end


def open_realsense_cameras(configs: Sequence[RealSenseConfig]) -> list[RealSenseCamera]:
    """Start one camera per config (distinct serials); if any fails, the ones already started are closed."""
    serials = [c.serial for c in configs if c.serial]
    if len(configs) > 1 and len(serials) != len(configs):
        raise DeviceError(
            "with several RealSense cameras every camera needs its `serial` (see adaptac-collect devices)"
        )
    cameras: list[RealSenseCamera] = []
    try:
        for config in configs:
            camera = RealSenseCamera(config)
            camera.start()
            cameras.append(camera)
    except Exception:
        for camera in cameras:
            camera.close()
        raise
    return cameras
