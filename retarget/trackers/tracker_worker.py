"""The MediaPipe tracker process: `python -m retarget.trackers.tracker_worker CONN_FD RING_FD SLOTS`.

Started by `MediaPipeProcessTracker` (retarget/trackers/process_tracker.py), never by hand. It runs a
`MediaPipeHandTracker` on the frames the parent writes into the shared `FrameRing` and answers each with the hands
found, in order. Its only Python thread is the one calling MediaPipe, so nothing delays MediaPipe's return to Python.

Messages (tuples over the connection), parent -> worker: (CONFIG, TrackerConfig) once, then (RING, slot_bytes) when
the frame size changes, (FRAME, slot, shape, timestamp_ns) per frame, (CLOSE,) at the end. Worker -> parent:
(READY, pid) or (ERROR, exception type name, message) once; per frame (HANDS, [HandDetection], fallback_frames,
fallback_active) or (FAILED, exception type name, message).
"""

from __future__ import annotations

import os
import signal
import sys
from multiprocessing.connection import Connection

CONFIG, RING, FRAME, CLOSE = "config", "ring", "frame", "close"
READY, ERROR, HANDS, FAILED = "ready", "error", "hands", "failed"


def serve(conn: Connection, ring) -> int:
    """Answer the parent's frames until it says CLOSE or goes away; -> the exit status."""
    from retarget.trackers.mediapipe_tracker import MediaPipeHandTracker

    _, config = conn.recv()
    try:
        tracker = MediaPipeHandTracker(config)
    except Exception as exc:  # noqa: BLE001 - the parent raises it as its own start-up error
        conn.send((ERROR, type(exc).__name__, str(exc)))
        return 1
    conn.send((READY, os.getpid()))
    try:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):  # the parent has gone: nobody is left to answer
                return 0
            if message[0] == CLOSE:
                return 0
            if message[0] == RING:
                ring.map(message[1])
                continue
            _, slot, shape, timestamp_ns = message
            try:
                hands = tracker.detect(ring.view(slot, shape), timestamp_ns)
            except Exception as exc:  # noqa: BLE001 - the parent raises it for this frame
                reply = (FAILED, type(exc).__name__, str(exc))
            else:
                reply = (HANDS, hands, tracker.fallback_frames, tracker.fallback_active)
            try:
                conn.send(reply)
            except OSError:
                return 0
    finally:
        tracker.close()


def main(argv: list[str]) -> int:
    from retarget.trackers.frame_ring import FrameRing

    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    conn_fd, ring_fd, slots = (int(a) for a in argv)
    # Ctrl-C reaches the terminal's whole process group; the parent decides when tracking ends and says so.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn, ring = Connection(conn_fd), FrameRing(ring_fd, slots)
    try:
        return serve(conn, ring)
    finally:
        ring.close()
        conn.close()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
