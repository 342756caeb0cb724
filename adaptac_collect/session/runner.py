"""One recording session: a rig, a controller (scripted operator, teleop, policy or none), the recorder, one or many
episodes. The session runner owns what every command used to do for itself: signals, pacing, progress and the
summary.

Pacing:
- lockstep (the default on the sim rig with no person in the loop): this thread steps the sim, sim time is the clock
  of the whole episode (samples, commands, stats, end record), every stream runs at exactly its configured rate and
  the run goes as fast as the CPU allows, faster or slower than real time. Before each step the runner waits until
  the recorder has taken every sample published so far (so a controller sees exactly the newest samples: the run is
  deterministic) and its queues have room (so nothing is dropped).
- real time (a person in the loop, the real rig, replay, synthetic devices): the devices run on their own clocks and
  the recorder's control loop ticks the controller on the wall clock.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.summary import EpisodeSummary, format_summary, summarize
from adaptac_collect.errors import UsageError
from adaptac_collect.session.controllers import Controller
from adaptac_collect.session.recorder import Recorder, RecorderConfig, RigDevices
from adaptac_collect.session.rigs import Rig, episode_path_for, new_episode_info

PACINGS = ("auto", "lockstep", "realtime")
NS_PER_S = 1_000_000_000
DRAIN_POLL_S = 0.0005  # lockstep: how often the runner looks whether the recorder has caught up
DRAIN_STALL_S = 30.0  # lockstep: a recorder that takes nothing for this long has failed
FRAME_QUEUE_MARGIN = 2  # lockstep: raw frames one step may add to a camera's encoder queue


@dataclass(frozen=True)
class SessionConfig:
    episodes: int = 1
    duration_s: float = 10.0  # per episode; <= 0 or inf: until stopped (Ctrl-C) or the devices end
    pacing: str = "auto"  # auto: lockstep on the sim rig unless a person is in the loop
    progress_interval_s: float = 1.0

    def __post_init__(self):
        if self.episodes < 1:
            raise UsageError(f"--episodes must be at least 1, got {self.episodes}")
        if self.pacing not in PACINGS:
            raise UsageError(f"pacing must be one of {PACINGS}, got {self.pacing!r}")
        if math.isnan(self.duration_s):
            raise UsageError("--duration must be a number of seconds (0: until Ctrl-C)")

    @property
    def bounded(self) -> bool:
        return math.isfinite(self.duration_s) and self.duration_s > 0


@dataclass
class EpisodeSetup:
    """What a command builds for one episode of its session."""

    rig: Rig
    controller: Controller | None = None
    devices: RigDevices | None = None  # default: the rig's own (a policy taps them)
    robot: dict[str, str] = field(default_factory=dict)  # extra robot metadata (checkpoint, tracker, ...)
    after_step: Callable[[], None] | None = None  # lockstep: called after every sim step (task checks)
    on_start: Callable[[], None] | None = None
    on_end: Callable[[], None] | None = None  # always called, also when the episode failed
    person_in_loop: bool = False  # teleop: real-time pacing whatever the rig


@dataclass
class EpisodeResult:
    index: int
    path: Path
    summary: EpisodeSummary
    pacing: str
    real_time_factor: float  # sim (or episode) seconds per wall second
    setup: EpisodeSetup


class SessionRunner:
    """Runs `config.episodes` episodes; `build(index)` makes each one's rig and controller (a fresh sim scene,
    seeded by the index)."""

    def __init__(self, build: Callable[[int], EpisodeSetup], *, task: str, operator: str,
                 recorder_config: RecorderConfig, config: SessionConfig, out_dir: str | Path = "episodes",
                 output: str | Path | None = None, quiet: bool = False,
                 progress: Callable[[Recorder], None] | None = None,
                 describe: Callable[[EpisodeSetup, Path], str] | None = None,
                 stop: threading.Event | None = None):
        if output is not None and Path(output).is_dir():
            raise UsageError(f"--output {output} is a folder; --output names the episode file, --out the folder")
        self.build = build
        self.task, self.operator = task, operator
        self.recorder_config = recorder_config
        self.config = config
        self.out_dir, self.output = Path(out_dir), None if output is None else Path(output)
        self.quiet = quiet
        self.progress = progress
        self.describe = describe
        self.stop = stop or threading.Event()  # set by SIGINT/SIGTERM, or by a source that ended
        self.results: list[EpisodeResult] = []

    # ---- the session ------------------------------------------------------------------------------------------
    def run(self) -> list[EpisodeResult]:
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        in_main = threading.current_thread() is threading.main_thread()

        def on_signal(signum, _frame):
            self.stop.set()
            signal.signal(signum, signal.SIG_DFL)  # a second signal stops at once; repair recovers the file

        if in_main:
            for s in previous:
                signal.signal(s, on_signal)
        try:
            for index in range(self.config.episodes):
                if self.stop.is_set():
                    break
                self.results.append(self._episode(index))
        finally:
            if in_main:
                for s, handler in previous.items():
                    signal.signal(s, handler)
        if len(self.results) > 1 and not self.quiet:
            print(self.session_summary())
        return self.results

    def session_summary(self) -> str:
        drops = sum(r.summary.total_dropped for r in self.results)
        seconds = sum(r.summary.duration_s for r in self.results)
        paces = sorted({r.pacing for r in self.results})
        return (f"session: {len(self.results)} episodes, {seconds:.1f} s recorded, {drops} drops, "
                f"pacing {'/'.join(paces)}")

    def episode_path(self, index: int, info: schema.EpisodeInfo) -> Path:
        if self.output is None:
            return episode_path_for(self.out_dir, self.task, info)
        if self.config.episodes == 1:
            return self.output
        return self.output.with_name(f"{self.output.name.removesuffix('.mcap')}_{index:03d}.mcap")

    def _pacing(self, setup: EpisodeSetup) -> str:
        can_lockstep = hasattr(setup.rig.handle, "use_lockstep")
        wanted = self.config.pacing
        if wanted == "lockstep":
            if not can_lockstep:
                raise UsageError(f"lockstep pacing needs the sim rig; the {setup.rig.name} rig runs in real time")
            if setup.person_in_loop:
                raise UsageError("lockstep pacing is for sessions without a person in the loop; teleop runs in "
                                 "real time")
            return "lockstep"
        if wanted == "realtime" or setup.person_in_loop or not can_lockstep:
            return "realtime"
        return "lockstep"

    def _episode(self, index: int) -> EpisodeResult:
        setup = self.build(index)
        rig = setup.rig
        try:
            pacing = self._pacing(setup)
            info = new_episode_info(self.task, self.operator, rig)
            path = self.episode_path(index, info)
            devices = setup.devices or rig.devices
            lockstep = pacing == "lockstep"
            if lockstep:
                rig.handle.use_lockstep()
                info = dataclasses.replace(info, start_time_ns=rig.handle.now_ns())
            recorder = Recorder(path, info, devices, None if lockstep else setup.controller, self.recorder_config,
                                calibration=rig.calibration, robot={**rig.robot, **setup.robot},
                                hand_model_urdf=rig.hand_model_urdf, static_transforms=rig.static_transforms,
                                clock_ns=rig.handle.now_ns if lockstep else _process_clock())
        except BaseException:
            _close(setup)
            raise
        recorder.end_record_extra["pacing"] = pacing
        if not self.quiet:
            what = self.describe(setup, path) if self.describe else f"recording {path} on the {rig.name} rig"
            how_long = f"for {self.config.duration_s:g} s" if self.config.bounded else "until Ctrl-C"
            episode = f"episode {index + 1}/{self.config.episodes}: " if self.config.episodes > 1 else ""
            print(f"{episode}{what} {how_long} ({'lockstep, sim time' if lockstep else 'real time'})", flush=True)
        wall0 = time.perf_counter()
        try:
            if setup.on_start is not None:
                setup.on_start()
            if lockstep:
                episode_path, sim_seconds = self._run_lockstep(recorder, setup)
            else:
                episode_path = recorder.run(self.config.duration_s if self.config.bounded else math.inf,
                                            progress=self.progress, stop_event=self.stop)
                sim_seconds = None
        finally:
            _close(setup)
        wall = time.perf_counter() - wall0
        if not self.quiet and self.progress is not None and sys.stdout.isatty():
            print()
        with Episode(episode_path) as episode:
            summary = summarize(episode)
        rtf = (sim_seconds if sim_seconds is not None else summary.duration_s) / wall if wall > 0 else 0.0
        result = EpisodeResult(index, Path(episode_path), summary, pacing, rtf, setup)
        print(format_summary(summary))
        print(self.pacing_line(result))
        return result

    @staticmethod
    def pacing_line(result: EpisodeResult) -> str:
        if result.pacing == "lockstep":
            return (f"pacing    lockstep: sim time is the clock, every stream at its configured rate; "
                    f"real-time factor {result.real_time_factor:.2f}x")
        line = f"pacing    real time (wall clock); {result.real_time_factor:.2f}x"
        stats = getattr(result.setup.rig.handle, "stats", None)
        if callable(stats):
            s = stats()
            if s.get("renders_shed") or s.get("clock_slips"):
                line += (f"; the sim could not keep up: {s['renders_shed']} camera renders shed, sim clock slipped "
                         f"{s['clock_slips']} times ({s['slipped_s']:.2f} s)")
        return line

    # ---- lockstep -----------------------------------------------------------------------------------------------
    def _run_lockstep(self, recorder: Recorder, setup: EpisodeSetup) -> tuple[Path, float]:
        sim, controller = setup.rig.handle, setup.controller
        quantum_ns = round(NS_PER_S / recorder.config.control_rate_hz)
        control_ns = round(NS_PER_S / recorder.control_rate_hz(controller))
        duration_ns = round(self.config.duration_s * NS_PER_S) if self.config.bounded else None
        t0 = sim.sim_time_ns
        next_quantum, next_control = quantum_ns, 0
        next_progress = time.monotonic() + self.config.progress_interval_s
        primary_topics = _primary_topics(recorder.devices)
        if controller is not None:
            controller.reset()
        recorder.start()
        wall0 = time.perf_counter()
        try:
            while not self.stop.is_set() and recorder.error is None:
                elapsed = sim.sim_time_ns - t0
                if duration_ns is not None and elapsed >= duration_ns:
                    break
                if getattr(controller, "episode_done", False):
                    break  # the controller's task is over (a sim task: its expert is done or its check decided)
                if controller is not None and elapsed >= next_control:
                    now = sim.now_ns()
                    recorder.apply(controller.step(now), now)
                    next_control += control_ns
                target = min(next_quantum, next_control if controller is not None else next_quantum)
                if duration_ns is not None:
                    target = min(target, duration_ns)
                sim.advance_to(t0 + target)
                if target >= next_quantum:
                    next_quantum += quantum_ns
                if setup.after_step is not None:
                    setup.after_step()
                self._wait_for_recorder(recorder, sim, primary_topics)
                if self.progress is not None and time.monotonic() >= next_progress:
                    self.progress(recorder)
                    next_progress = time.monotonic() + self.config.progress_interval_s
            sim_seconds = (sim.sim_time_ns - t0) / NS_PER_S
        finally:
            self._wait_for_recorder(recorder, sim, primary_topics)
            wall = time.perf_counter() - wall0
            if wall > 0:
                recorder.end_record_extra["real_time_factor"] = f"{(sim.sim_time_ns - t0) / NS_PER_S / wall:.3f}"
            end_record = getattr(controller, "end_record", None)
            if end_record is not None:
                recorder.end_record_extra.update(end_record())
            path = recorder.stop()
        return path, sim_seconds

    def _wait_for_recorder(self, recorder: Recorder, sim, primary_topics: list[str]) -> None:
        """Until every sample the sim published has been taken by the recorder's device loops, and its queues have
        room for the next step's samples."""
        frame_room = max(0, recorder.frame_queue_capacity - FRAME_QUEUE_MARGIN)
        writer_room = recorder.writer_queue_capacity // 2
        last_progress, last_seen = time.monotonic(), -1
        while recorder.error is None:
            received = recorder.received(primary_topics)
            frames, writer = recorder.backlog()
            if sim.pending() == 0 and received >= sim.published_total() and frames <= frame_room \
                    and writer <= writer_room:
                return
            if received != last_seen:
                last_progress, last_seen = time.monotonic(), received
            elif time.monotonic() - last_progress > DRAIN_STALL_S:
                raise RuntimeError(f"the recorder took no sample for {DRAIN_STALL_S:g} s in a lockstep session "
                                   f"({sim.pending()} waiting); its device loops have stopped")
            time.sleep(DRAIN_POLL_S)


def _primary_topics(devices: RigDevices) -> list[str]:
    topics = [schema.camera_color_topic(name) for name in devices.cameras]
    for device, topic in ((devices.tactile, schema.TOPIC_TACTILE), (devices.hand, schema.TOPIC_HAND_STATE),
                          (devices.arm, schema.TOPIC_ARM_STATE)):
        if device is not None:
            topics.append(topic)
    return topics


def _process_clock():
    from adaptac_collect import clock

    return clock.now_ns


def _close(setup: EpisodeSetup) -> None:
    try:
        if setup.on_end is not None:
            setup.on_end()
    finally:
        setup.rig.close()
