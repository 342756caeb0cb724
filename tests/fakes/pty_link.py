"""A pseudo-terminal pair standing in for a USB serial device: the driver opens `path`, the fake uses `master`."""

from __future__ import annotations

import fcntl
import os
import select
import struct
import termios
import time
import tty


class PtyLink:
    def __init__(self):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing before the driver configures the port
        self.path = os.ttyname(self._slave)
        self.closed = False
        os.set_blocking(self.master, False)

    def write(self, data: bytes, timeout_s: float = 1.0) -> None:
        """Write everything; raises TimeoutError when the driver stops reading (the kernel buffer is full)."""
        view = memoryview(data)
        deadline = time.monotonic() + timeout_s
        while view:
            try:
                written = os.write(self.master, view)
            except BlockingIOError:
                written = 0
            view = view[written:]
            if view:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{self.path}: the driver stopped reading")
                select.select([], [self.master], [], min(remaining, 0.01))

    def read(self, timeout_s: float, max_bytes: int = 4096) -> bytes:
        """Bytes the driver wrote, or b'' after `timeout_s`."""
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return os.read(self.master, max_bytes)
        except OSError:  # the driver closed its side
            return b""

    def unread_by_driver(self) -> int:
        """Bytes written by the fake that the driver has not read yet."""
        raw = fcntl.ioctl(self._slave, termios.FIONREAD, struct.pack("i", 0))
        return struct.unpack("i", raw)[0]

    def wait_drained(self, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.unread_by_driver() == 0:
                return True
            time.sleep(0.002)
        return False

    def close(self) -> None:
        """Unplug: the driver's next read fails with EIO."""
        if self.closed:
            return
        self.closed = True
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
