"""MediaPipe in a process of its own (`MediaPipeConfig.process`), behind the same `HandTracker` interface.

Why: in the teleop process MediaPipe's call returns to Python only once it gets the GIL back, and the controller's
retargeting (a Python objective) and the video reader hold it in turns, so MediaPipe took longer per frame inside the
pipeline than alone. In its own process only MediaPipe's caller runs Python there.

Frames go through a `FrameRing` (shared memory, no copy through a pipe); the hands found come back (~2 kB a frame).
This process keeps the rest: the handedness choice, the MANO frame, the wrist pose, depth. With `frames_in_flight`
frames handed over ahead (`submit` / `collect`), MediaPipe starts the next frame as soon as it finishes one.
A process that dies or hangs is a `TrackerProcessError` naming it (never a wait without end); start-up errors (model
file, `graph_cpu`) are raised here as the in-process tracker raises them.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from retarget.camera import CameraIntrinsics
from retarget.config import TrackerConfig, TrackerProcessConfig
from retarget.trackers import tracker_worker as worker
from retarget.trackers.base import DEFAULT_CLOCK_NS, DeferredHandFrame, check_image
from retarget.trackers.frame_ring import FrameRing, memfd_supported
from retarget.trackers.mediapipe_tracker import HandDetection, LandmarkHandTracker, resolve_hand_landmarker_model
from retarget.trackers.types import ClockNs

# The errors a start-up or a frame can fail with in the worker, raised here as the same type (others: RuntimeError).
_RAISED_AS = {cls.__name__: cls for cls in (FileNotFoundError, ValueError, RuntimeError)}
_EXIT_WAIT_S = 1.0  # for a process whose connection closed to be reaped, so its exit status can be named


class TrackerProcessError(RuntimeError):
    """The MediaPipe tracker process died, hung, or could not be started."""


def tracker_process_enabled(config: TrackerProcessConfig) -> bool:
    """`enabled`, or where it is None the default: a process of its own wherever frames can be shared (Linux)."""
    if config.enabled is None:
        return memfd_supported()
    if config.enabled and not memfd_supported():
        raise ValueError("mediapipe.process.enabled: true needs os.memfd_create (Linux) to share frames with the "
                         "tracker process; set it to false (or leave it unset) on this platform")
    return bool(config.enabled)


class MediaPipeProcessTracker(LandmarkHandTracker):
    """`MediaPipeHandTracker`'s results, from a worker process; `clock_ns` stamps `host_time_ns` here when the
    hands of a frame arrive."""

    def __init__(self, config: TrackerConfig | None = None, clock_ns: ClockNs | None = None):
        self.config = config or TrackerConfig()
        self.side = self.config.side
        self.clock_ns = clock_ns or DEFAULT_CLOCK_NS
        mp_cfg = self.config.mediapipe
        self.process_config = mp_cfg.process
        self.frames_in_flight = self.process_config.frames_in_flight
        # Resolved here: the same FileNotFoundError as in-process, and the worker needs no environment to find it.
        self.model_path = resolve_hand_landmarker_model(mp_cfg.model_path)
        worker_config = dataclasses.replace(
            self.config, mediapipe=dataclasses.replace(mp_cfg, model_path=str(self.model_path)))
        self.fallback_frames = 0  # frames tracked by the worker's two-hand fallback
        self._fallback_active = False
        self._in_flight: collections.deque = collections.deque()  # (slot, image, stamp, depth, intrinsics)
        self._answered: collections.deque = collections.deque()  # frames answered before `collect` asked
        self._next_slot = 0
        self._failure: TrackerProcessError | None = None
        self._process: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._ring = FrameRing.create(self.frames_in_flight)
        try:
            self._start(worker_config)
        except BaseException:
            self.close()
            raise

    # ---- the process ----------------------------------------------------------------------------------------------
    def _start(self, worker_config: TrackerConfig) -> None:
        ours, theirs = socket.socketpair()
        package_root = str(Path(__file__).resolve().parents[2])  # the worker imports retarget from the same tree
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")])))
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", worker.__name__, str(theirs.fileno()), str(self._ring.fd),
                 str(self.frames_in_flight)],
                pass_fds=(theirs.fileno(), self._ring.fd), stdin=subprocess.DEVNULL, env=env, close_fds=True)
        except OSError as exc:
            ours.close()
            raise TrackerProcessError(f"could not start the MediaPipe tracker process ({sys.executable}): {exc}; "
                                      "set mediapipe.process.enabled: false to track in this process") from exc
        finally:
            theirs.close()  # the worker's end: only the worker may hold it, so its exit closes the connection
        self._conn = Connection(ours.detach())
        self._send((worker.CONFIG, worker_config), "starting")
        reply = self._receive(self.process_config.start_timeout_s, "while loading the model",
                              "mediapipe.process.start_timeout_s")
        if reply[0] == worker.ERROR:
            _, type_name, message = reply
            raise _RAISED_AS.get(type_name, TrackerProcessError)(message)
        self.pid = reply[1]

    @property
    def process(self) -> subprocess.Popen | None:
        """The worker process (None once closed)."""
        return self._process

    @property
    def fallback_active(self) -> bool:
        """The worker's two-hand landmarker is tracking (as of the last frame answered)."""
        return self._fallback_active

    def _fail(self, what: str, status: str = "") -> TrackerProcessError:
        """The error for a worker that is gone (or stopped here), kept: every later call raises it too. `status`:
        how it ended, else read from its exit status."""
        process = self._process
        if process is not None and not status:
            try:
                code = process.wait(_EXIT_WAIT_S)
            except subprocess.TimeoutExpired:
                code = None
            if code is None:
                status = "stopped responding"
            elif code < 0:
                status = f"was killed by {signal.Signals(-code).name}"
            else:
                status = f"exited with status {code}"
        pid = process.pid if process is not None else "?"
        self._failure = TrackerProcessError(
            f"the MediaPipe tracker process (pid {pid}) {status} {what}; its own messages, if any, are on stderr "
            "above. Tracking cannot go on: start again (mediapipe.process.enabled: false tracks in this process)")
        return self._failure

    def _check_usable(self) -> None:
        if self._failure is not None:
            raise self._failure
        if self._conn is None:
            raise RuntimeError("MediaPipeProcessTracker is closed")

    def _send(self, message: tuple, what: str) -> None:
        self._check_usable()
        try:
            self._conn.send(message)
        except OSError as exc:
            raise self._fail(f"while {what}") from exc

    def _receive(self, timeout_s: float, what: str, setting: str) -> tuple:
        self._check_usable()
        try:
            ready = self._conn.poll(timeout_s)
        except (EOFError, OSError):
            ready = True  # closed: `recv` says so
        if not ready:
            self._process.kill()
            self._process.wait()
            raise self._fail(what, f"gave no answer within {timeout_s:g} s ({setting}) and was stopped,")
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._fail(what) from exc

    # ---- frames ---------------------------------------------------------------------------------------------------
    def _hand_over(self, image_rgb: np.ndarray, timestamp_ns: int) -> int:
        """Write the frame into a free slot and tell the worker; -> the slot."""
        self._check_usable()
        if image_rgb.nbytes != self._ring.slot_bytes:
            while self._in_flight:  # the worker must be done with every slot before they change size
                self._answered.append((self._in_flight.popleft(), self._receive_hands()))
            self._ring.resize(image_rgb.nbytes)
            self._send((worker.RING, image_rgb.nbytes), "resizing the frame slots")
        slot = self._next_slot
        self._next_slot = (slot + 1) % self.frames_in_flight
        self._ring.write(slot, image_rgb)
        self._send((worker.FRAME, slot, image_rgb.shape, int(timestamp_ns)), "taking a frame")
        return slot

    def _receive_hands(self) -> list[HandDetection]:
        reply = self._receive(self.process_config.frame_timeout_s, "while tracking a frame",
                              "mediapipe.process.frame_timeout_s")
        if reply[0] == worker.FAILED:
            _, type_name, message = reply
            raise _RAISED_AS.get(type_name, RuntimeError)(message)
        _, hands, self.fallback_frames, self._fallback_active = reply
        return hands

    def detect(self, image_rgb: np.ndarray, timestamp_ns: int) -> list[HandDetection]:
        """The hands MediaPipe finds in the frame (as `MediaPipeHandTracker.detect`), waiting for them."""
        if self._in_flight or self._answered:
            raise RuntimeError("MediaPipeProcessTracker.detect: submitted frames wait; collect them first")
        image_rgb = check_image(image_rgb)
        self._hand_over(image_rgb, timestamp_ns)
        return self._receive_hands()

    def submit(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> None:
        """Hand the frame to the worker and return at once (at most `frames_in_flight` frames uncollected)."""
        waiting = len(self._in_flight) + len(self._answered)
        if waiting >= self.frames_in_flight:
            raise RuntimeError(f"MediaPipeProcessTracker.submit: {waiting} frames already wait (frames_in_flight="
                               f"{self.frames_in_flight}); collect one first")
        image_rgb = check_image(image_rgb)
        slot = self._hand_over(image_rgb, timestamp_ns)
        self._in_flight.append((slot, image_rgb, timestamp_ns, depth, intrinsics))

    def collect(self) -> DeferredHandFrame:
        """The oldest submitted frame, once the worker has answered it."""
        if self._answered:
            entry, hands = self._answered.popleft()
        elif self._in_flight:
            entry = self._in_flight.popleft()
            hands = self._receive_hands()
        else:
            raise RuntimeError("MediaPipeProcessTracker.collect: no frame was submitted")
        _, image_rgb, timestamp_ns, depth, intrinsics = entry
        return self.deferred_frame(hands, image_rgb, timestamp_ns, depth, intrinsics)

    def close(self) -> None:
        """Ask the worker to exit (killed after `close_timeout_s`), then free the connection and the shared memory."""
        process, self._process = self._process, None
        conn, self._conn = self._conn, None
        if process is not None:
            if process.poll() is None and self._failure is None and conn is not None:
                try:
                    conn.send((worker.CLOSE,))
                except OSError:
                    pass
            try:
                process.wait(self.process_config.close_timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if conn is not None:
            conn.close()
        ring = getattr(self, "_ring", None)
        if ring is not None:
            ring.close()
        self._in_flight.clear()
        self._answered.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110 - at interpreter shutdown modules may already be gone
            pass
