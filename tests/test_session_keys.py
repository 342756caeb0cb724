"""Recording sessions driven by operator keys: the real CLI in a pseudo-terminal (as over SSH), the real sim rig,
real episode files and the real SQLite curation index afterwards."""

from __future__ import annotations

import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adaptac_collect.session.keys import END_SESSION, RERECORD, START_STOP, SUCCESS, KeyBindings, TerminalKeys

EXPECT_TIMEOUT_S = 120.0


class Terminal:
    """The CLI running on the slave side of a pty; the test types on the master side and reads what it prints."""

    def __init__(self, *args: str):
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", *args], stdin=slave, stdout=slave,
                                     stderr=slave, close_fds=True)
        os.close(slave)
        self.seen = ""  # everything printed so far
        self.pos = 0  # how far expect() has consumed

    def _pump(self, timeout_s: float) -> None:
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if ready:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # the child closed the terminal
                data = b""
            self.seen += data.decode("utf-8", errors="replace")

    def expect(self, pattern: str) -> re.Match:
        deadline = time.monotonic() + EXPECT_TIMEOUT_S
        while time.monotonic() < deadline:
            match = re.compile(pattern).search(self.seen, self.pos)
            if match:
                self.pos = match.end()
                return match
            if self.proc.poll() is not None:
                self._pump(0.2)
                match = re.compile(pattern).search(self.seen, self.pos)
                if match:
                    self.pos = match.end()
                    return match
                break
            self._pump(0.2)
        raise AssertionError(f"never printed {pattern!r}; output so far:\n{self.seen}")

    def type(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self) -> int:
        try:
            code = self.proc.wait(timeout=EXPECT_TIMEOUT_S)
            while True:  # read the rest, for the assertions on the summary
                before = len(self.seen)
                self._pump(0.1)
                if len(self.seen) == before:
                    break
            return code
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            os.close(self.master)


@pytest.mark.slow
def test_a_three_episode_session_driven_by_keys(tmp_path):
    from viewer.index import CurationIndex

    out = tmp_path / "dataset"
    term = Terminal("record", "--rig", "sim", "--episodes", "3", "--duration", "0.5", "--reset-s", "inf",
                    "--out", str(out))
    try:
        term.expect(re.escape(KeyBindings().help()))  # the keys are listed on screen
        term.expect(r"episode 1/3: the rig is at home; press SPACE to start")
        term.type(" ")
        botched = Path(term.expect(r"episode 1/3 saved: (\S+\.mcap)").group(1))
        term.type("r")  # re-record it: the botched file moves out of the dataset
        term.expect(r"episode 1 discarded")
        term.expect(r"episode 1/3: the rig is at home; press SPACE to start")
        term.type(" ")
        first = Path(term.expect(r"episode 1/3 saved: (\S+\.mcap)").group(1))
        term.expect(r"episode 2/3: the rig is at home")
        term.type("s")  # labels the episode just recorded
        term.expect(r"episode 1 marked success")
        term.type(" ")
        second = Path(term.expect(r"episode 2/3 saved: (\S+\.mcap)").group(1))
        term.expect(r"episode 3/3: the rig is at home")
        term.type("f")
        term.expect(r"episode 2 marked failure")
        term.type(" ")
        term.expect(r"episode 3/3: recording")
        term.type("s")  # while it records (or, on a slow machine, right after): the same label
        third = Path(term.expect(r"episode 3/3 saved: (\S+\.mcap)").group(1))
        term.expect(r"episode 3 marked success")
        term.expect(r"all 3 episodes recorded")
        term.type("q")
        assert term.close() == 0, term.seen
    finally:
        if term.proc.poll() is None:
            term.proc.kill()
    assert re.search(r"session: 3 episodes kept \(2 success, 1 failure\), 1 re-recorded; [\d.]+ s recorded in "
                     r"[\d.]+ s, 0 drops", term.seen), term.seen
    kept = [first, second, third]
    assert all(p.is_file() for p in kept) and not botched.exists() and botched not in kept
    discarded = list((out / ".discarded").iterdir())
    assert [d.name for d in discarded] == [botched.name]  # moved aside, not deleted, not overwritten
    with CurationIndex(out) as index:
        index.scan()
        records = {index.absolute(r.path): r for r in index.records()}
    assert set(records) == {p.resolve() for p in kept}
    assert [records[p.resolve()].label for p in kept] == ["success", "failure", "success"]


def test_terminal_keys_read_single_presses_and_restore_the_terminal():
    import termios

    master, slave = pty.openpty()
    try:
        before = termios.tcgetattr(slave)
        keys = TerminalKeys(slave)
        try:
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # no Enter needed
            os.write(master, b" xrSq\n")  # unknown keys are ignored; bindings are case-insensitive
            got = [keys.get(2.0) for _ in range(5)]
            assert got == [START_STOP, RERECORD, SUCCESS, END_SESSION, START_STOP]
            assert keys.get(0.05) is None
        finally:
            keys.close()
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_terminal_keys_refuse_a_non_terminal(tmp_path):
    with open(tmp_path / "file", "w") as handle:
        with pytest.raises(OSError, match="not a terminal"):
            TerminalKeys(handle.fileno())
    with pytest.raises(ValueError, match="distinct single characters"):
        KeyBindings(success="f")


def test_a_session_without_keys_pauses_for_the_reset_between_episodes(tmp_path):
    out = tmp_path / "dataset"
    args = [sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "synthetic", "--episodes", "2",
            "--duration", "0.3", "--out", str(out), "--keys", "off"]
    result = subprocess.run([*args, "--reset-s", "0.5"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "reset: the rig is at home; episode 2/2 starts in 0.5 s" in result.stdout
    assert re.search(r"session: 2 episodes kept \(2 unlabelled\), 0 re-recorded", result.stdout), result.stdout
    assert len(list(out.rglob("*.mcap"))) == 2
    never = subprocess.run([*args, "--reset-s", "inf"], capture_output=True, text=True, timeout=120)
    assert never.returncode == 1 and "--reset-s inf waits for the start key" in never.stderr
