"""Operator keys on the terminal: single key presses, no Enter, no window (so they work over SSH, and a USB foot
pedal that types a key works too).

`TerminalKeys` puts the terminal in cbreak mode (keys arrive one by one, not echoed; Ctrl-C still interrupts) and a
thread turns each press into an action (START_STOP, RERECORD, ...); the terminal's settings are restored on `close()`. `KeyBindings` names
which key does what, once; `KeyBindings.help()` is the line listed on screen.
"""

from __future__ import annotations

import os
import queue
import select
import threading
from dataclasses import dataclass

# What a key asks the session to do.
START_STOP = "start_stop"  # start the episode now / stop recording it (kept)
RERECORD = "rerecord"  # discard the episode being recorded, or the one just recorded, and record it again
SUCCESS = "success"  # label the episode (being recorded, or just recorded) a success
FAILURE = "failure"
END_SESSION = "end_session"  # stop (keeping the episode in progress) and end the session
ACTIONS = (START_STOP, RERECORD, SUCCESS, FAILURE, END_SESSION)
KEY_POLL_S = 0.1  # the reader thread checks for close() this often


@dataclass(frozen=True)
class KeyBindings:
    start_stop: str = " "
    rerecord: str = "r"
    success: str = "s"
    failure: str = "f"
    end_session: str = "q"

    def __post_init__(self):
        keys = [self.start_stop, self.rerecord, self.success, self.failure, self.end_session]
        if any(len(k) != 1 for k in keys) or len(set(k.lower() for k in keys)) != len(keys):
            raise ValueError(f"key bindings must be distinct single characters, got {keys}")

    def action(self, char: str) -> str | None:
        table = {self.start_stop: START_STOP, self.rerecord: RERECORD, self.success: SUCCESS,
                 self.failure: FAILURE, self.end_session: END_SESSION}
        if char in ("\r", "\n"):  # Enter starts/stops too: what a pedal set to "Enter" types
            return START_STOP
        return table.get(char, table.get(char.lower()))

    def help(self) -> str:
        def name(k: str) -> str:
            return "SPACE" if k == " " else k

        return (f"keys: [{name(self.start_stop)}] start/stop episode  [{name(self.rerecord)}] re-record  "
                f"[{name(self.success)}] success  [{name(self.failure)}] failure  [{name(self.end_session)}] end "
                "session  (Ctrl-C: stop now)")


class TerminalKeys:
    """Key presses from a terminal file descriptor (default: stdin) as actions; `get(timeout)` returns the next
    action or None. Raises `OSError` when `fd` is not a terminal (`is_terminal` tells beforehand)."""

    def __init__(self, fd: int | None = None, bindings: KeyBindings | None = None):
        import termios
        import tty

        self.fd = 0 if fd is None else fd
        self.bindings = bindings or KeyBindings()
        if not os.isatty(self.fd):
            raise OSError(f"file descriptor {self.fd} is not a terminal: operator keys need one (run in a terminal "
                          "or over ssh -t)")
        self._termios = termios
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd, termios.TCSANOW)  # one key at a time, no echo; Ctrl-C still sends SIGINT
        self._actions: queue.Queue[str] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="operator-keys", daemon=True)
        self._thread.start()

    @staticmethod
    def is_terminal(fd: int = 0) -> bool:
        try:
            return os.isatty(fd)
        except OSError:
            return False

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], KEY_POLL_S)
                if not ready:
                    continue
                data = os.read(self.fd, 64)
            except OSError:  # the terminal went away (ssh dropped): no more keys
                return
            if not data:
                return
            for char in data.decode("utf-8", errors="ignore"):
                action = self.bindings.action(char)
                if action is not None:
                    self._actions.put(action)

    def get(self, timeout_s: float) -> str | None:
        try:
            return self._actions.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * KEY_POLL_S + 1.0)
        try:
            self._termios.tcsetattr(self.fd, self._termios.TCSADRAIN, self._saved)
        except (OSError, self._termios.error):  # the terminal is gone: nothing to restore
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
