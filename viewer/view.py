"""Showing episodes: a spawned native viewer, the web viewer served on localhost, or a saved .rrd (headless).

Each episode is its own Rerun recording (recording id = episode id, name = file name), laid out by our blueprint.
Curated trims are honoured unless asked otherwise.
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import rerun as rr

from adaptac_collect.contract.reader import Episode
from viewer.blueprint import build_blueprint
from viewer.config import ViewConfig
from viewer.episode_log import LogResult, log_episode, prepare

MODES = ("spawn", "web", "save")
WAIT_POLL_S = 0.25


class ViewError(Exception):
    """The viewer cannot be started or written; the message says what to do."""


@dataclass
class Shown:
    path: Path
    result: LogResult
    output: Path | None = None  # the .rrd written (save mode)


def open_for_viewing(path, untrimmed: bool = False) -> Episode:
    from viewer.index import trim_for

    return Episode(path, trim_s=None if untrimmed else trim_for(path))


def _recording(episode: Episode, config: ViewConfig) -> rr.RecordingStream:
    recording = rr.RecordingStream(config.application_id, recording_id=episode.info.episode_id)
    recording.send_recording_name(episode.path.name)
    return recording


def save_rrd(episode_path, output, config: ViewConfig = ViewConfig(), untrimmed: bool = False) -> Shown:
    """Log one episode into an .rrd file (headless)."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    with open_for_viewing(episode_path, untrimmed) as episode:
        prepared = prepare(episode)
        recording = _recording(episode, config)
        recording.save(output, default_blueprint=build_blueprint(prepared.plan, config, prepared.eye))
        result = log_episode(episode, recording, config, prepared)
        recording.flush()
        recording.disconnect()
    return Shown(Path(episode_path), result, output)


def _save_targets(paths: list[Path], save: Path) -> list[Path]:
    if len(paths) == 1 and save.suffix == ".rrd":
        return [save]
    if save.suffix == ".rrd":
        raise ViewError(f"{len(paths)} episodes cannot go into one file {save}: pass a folder to --save (one "
                        f"<episode>.rrd each)")
    return [save / (p.stem + ".rrd") for p in paths]


def has_display() -> bool:
    """Whether a native window can open (Linux needs X11 or Wayland; macOS and Windows always have one)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("WAYLAND_SOCKET"))


def rerun_executable() -> str | None:
    """The `rerun` viewer next to this Python (a venv's bin is often not on PATH), else the one on PATH."""
    local = Path(sys.executable).with_name("rerun")
    return str(local) if local.exists() else shutil.which("rerun")


class Presenter:
    """Logs episodes one after another to a live viewer: a spawned native one, or the web viewer (one gRPC server
    for all of them, so the page lists every episode shown)."""

    def __init__(self, mode: str = "spawn", config: ViewConfig = ViewConfig(), untrimmed: bool = False,
                 announce=print, open_browser: bool = True):
        if mode not in ("spawn", "web"):
            raise ViewError(f"a live viewer is 'spawn' or 'web', got {mode!r}")
        self.mode, self.config, self.untrimmed, self.announce = mode, config, untrimmed, announce
        self.open_browser = open_browser
        self.server_url: str | None = None
        self.web_started = False
        # Rerun shuts a recording's gRPC server down when the recording is garbage-collected: keep them all.
        self.recordings: list[rr.RecordingStream] = []

    def present(self, path) -> Shown:
        path = Path(path)
        with open_for_viewing(path, self.untrimmed) as episode:
            prepared = prepare(episode)
            blueprint = build_blueprint(prepared.plan, self.config, prepared.eye)
            recording = _recording(episode, self.config)
            self.recordings.append(recording)
            if self.mode == "spawn":
                executable = rerun_executable()
                if executable is None:
                    raise ViewError("the Rerun viewer (`rerun`) is not installed; pip install rerun-sdk, or use "
                                    "--web or --save out.rrd")
                if not has_display():
                    raise ViewError("no display to open the Rerun viewer on (DISPLAY / WAYLAND_DISPLAY unset): use "
                                    "--web (then open the printed address, e.g. through an SSH tunnel) or --save "
                                    "out.rrd")
                rr.spawn(port=self.config.grpc_port, default_blueprint=blueprint, executable_path=executable,
                         recording=recording)
            elif self.server_url is None:
                self.server_url = recording.serve_grpc(grpc_port=self.config.grpc_port, default_blueprint=blueprint,
                                                       server_memory_limit=self.config.server_memory_limit)
            else:
                recording.connect_grpc(self.server_url, default_blueprint=blueprint)
            result = log_episode(episode, recording, self.config, prepared)
            recording.flush(timeout_sec=self.config.live_flush_timeout_s)
        self.announce(f"{path}: logged in {result.seconds:.2f} s")
        if self.mode == "web" and not self.web_started:
            self.start_web()
        return Shown(path, result)

    def start_web(self) -> str:
        rr.serve_web_viewer(web_port=self.config.web_port, open_browser=self.open_browser,
                            connect_to=self.server_url)
        self.web_started = True
        page = f"http://localhost:{self.config.web_port}/?url={urllib.parse.quote(self.server_url, safe='')}"
        self.announce(f"web viewer: {page}")
        return page


def show(paths, mode: str = "spawn", save: os.PathLike | str | None = None, config: ViewConfig = ViewConfig(),
         untrimmed: bool = False, open_browser: bool = True, wait: threading.Event | None = None,
         announce=print) -> list[Shown]:
    """Show episodes in `mode` (spawn | web | save). Web mode serves until `wait` is set (Ctrl-C from the CLI)."""
    if mode not in MODES:
        raise ViewError(f"mode must be one of {MODES}, got {mode!r}")
    paths = [Path(p) for p in paths]
    if mode == "save":
        if save is None:
            raise ViewError("save mode needs an output path (--save out.rrd)")
        shown = []
        for path, target in zip(paths, _save_targets(paths, Path(save))):
            shown.append(save_rrd(path, target, config, untrimmed))
            announce(f"wrote {target} ({shown[-1].result.seconds:.2f} s)")
        return shown
    presenter = Presenter(mode, config, untrimmed, announce, open_browser)
    shown = [presenter.present(path) for path in paths]
    if mode == "web":
        announce("serving the web viewer (Ctrl-C to stop)")
        wait = wait or threading.Event()
        while not wait.wait(WAIT_POLL_S):  # a short poll keeps signal handlers responsive
            pass
    return shown
