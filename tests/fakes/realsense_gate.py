"""pyrealsense2 with a gate on reconnects, to make "a read lands while the camera reconnects" deterministic.

`GatedRealSense(rs)` behaves as the real pyrealsense2 module (every attribute is the module's own), except that
`pipeline()` returns a pipeline whose `start()` calls after the first one - the driver's reconnect attempts - stop at
the gate: the attempt is counted in `held`, then waits until the test calls `release(succeed=...)`. A released
attempt either starts the real pipeline (the camera came back) or raises the RuntimeError librealsense raises when
no device is connected. The first `start()` (the driver's `start()`) passes straight through.

Use: `gate = GatedRealSense(pyrealsense2)`, then
`monkeypatch.setattr(adaptac_collect.devices.realsense, "import_pyrealsense2", lambda: gate)`.
"""

from __future__ import annotations

import threading

NO_DEVICE_MESSAGE = "No device connected"
DEADLOCK_GUARD_S = 20.0  # a held attempt gives up (and fails) if a broken test never releases it


class GatedRealSense:
    def __init__(self, rs):
        self._rs = rs
        self._cond = threading.Condition()
        self.starts = 0  # pipeline.start() calls, the first (start()) included
        self.held = 0  # reconnect attempts that reached the gate
        self._released: list[bool] = []  # one decision per attempt, in order: True = the camera is back

    def __getattr__(self, name):
        return getattr(self._rs, name)

    def pipeline(self):
        return GatedPipeline(self._rs.pipeline(), self)

    def wait_until_held(self, attempts: int, timeout_s: float = DEADLOCK_GUARD_S) -> bool:
        """Block until `attempts` reconnect attempts in total have reached the gate."""
        with self._cond:
            return self._cond.wait_for(lambda: self.held >= attempts, timeout=timeout_s)

    def release(self, succeed: bool) -> None:
        """Let the oldest held (or the next) reconnect attempt go on: reopen the camera, or fail."""
        with self._cond:
            self._released.append(succeed)
            self._cond.notify_all()

    def _pass(self) -> bool:
        """Called by GatedPipeline.start(); returns whether the real start should run."""
        with self._cond:
            self.starts += 1
            if self.starts == 1:
                return True
            self.held += 1
            attempt = self.held
            self._cond.notify_all()
            released = self._cond.wait_for(lambda: len(self._released) >= attempt, timeout=DEADLOCK_GUARD_S)
            return released and self._released[attempt - 1]


class GatedPipeline:
    def __init__(self, pipeline, gate: GatedRealSense):
        self._pipeline = pipeline
        self._gate = gate

    def __getattr__(self, name):
        return getattr(self._pipeline, name)

    def start(self, *args):
        if not self._gate._pass():
            raise RuntimeError(NO_DEVICE_MESSAGE)
        return self._pipeline.start(*args)
