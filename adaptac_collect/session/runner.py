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

import collections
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
from adaptac_collect.session.keys import END_SESSION, FAILURE, RERECORD, START_STOP, SUCCESS
from adaptac_collect.session.recorder import Recorder, RecorderConfig, RigDevices
from adaptac_collect.session.rigs import Rig, episode_path_for, new_episode_info

PACINGS = ("auto", "lockstep", "realtime")
NS_PER_S = 1_000_000_000
DRAIN_POLL_S = 0.0005  # lockstep: how often the runner looks whether the recorder has caught up
DRAIN_STALL_S = 30.0  # lockstep: a recorder that takes nothing for this long has failed
FRAME_QUEUE_MARGIN = 2  # lockstep: raw frames one step may add to a camera's encoder queue
KEY_WAIT_S = 0.1  # how often a waiting session looks at the keys and the stop flag
LABEL_OF = {SUCCESS: "success", FAILURE: "failure"}


@dataclass(frozen=True)
class SessionConfig:
    episodes: int = 1
    duration_s: float = 10.0  # per episode; <= 0 or inf: until stopped (Ctrl-C, a key) or the devices end
    pacing: str = "auto"  # auto: lockstep on the sim rig unless a person is in the loop
    progress_interval_s: float = 1.0
    # Between episodes the rig is rebuilt at home and waits this long (the operator resets the scene); with operator
    # keys the start key ends the wait early, and inf waits for it.
    reset_s: float = 0.0

    def __post_init__(self):
        if self.episodes < 1:
            raise UsageError(f"--episodes must be at least 1, got {self.episodes}")
        if math.isnan(self.reset_s) or self.reset_s < 0:
            raise UsageError(f"--reset-s must be >= 0 seconds (inf: wait for the start key), got {self.reset_s}")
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
    label: str = ""  # "success" | "failure" once the operator marked it
    discarded_to: Path | None = None  # where a re-recorded (botched) take was moved


DISCARDED_FOLDER = ".discarded"  # under the dataset root; the curation index skips dot folders


class SessionRunner:
    """Runs `config.episodes` episodes; `build(index)` makes each one's rig and controller (a fresh sim scene,
    seeded by the index, with the rig at home).

    With `keys` (operator keys on the terminal, `adaptac_collect.session.keys`) the operator starts and stops each
    episode, re-records a botched one (its file is moved to `<dataset>/.discarded/`, never overwritten), labels it
    success or failure on the spot (through `hooks.HOOKS.label_episode`, the curation index) and ends the session.
    `taps` see every message written (the live view)."""

    def __init__(self, build: Callable[[int], EpisodeSetup], *, task: str, operator: str,
                 recorder_config: RecorderConfig, config: SessionConfig, out_dir: str | Path = "episodes",
                 output: str | Path | None = None, quiet: bool = False,
                 progress: Callable[[Recorder], None] | None = None,
                 describe: Callable[[EpisodeSetup, Path], str] | None = None,
                 stop: threading.Event | None = None, keys=None, taps: list | None = None):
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
        self.keys = keys
        if keys is None and math.isinf(config.reset_s) and config.episodes > 1:
            raise UsageError("--reset-s inf waits for the start key, and this session has no operator keys (stdin is "
                             "not a terminal, or --keys off): give the reset a number of seconds")
        self.taps = list(taps or [])
        self.results: list[EpisodeResult] = []  # the kept episodes, in order
        self.discarded: list[EpisodeResult] = []
        self._episode_stop = threading.Event()  # ends the episode in progress (a key, a signal)
        self._wall0 = 0.0
        self._wall_s = 0.0

    @property
    def dataset_root(self) -> Path:
        return self.out_dir if self.output is None else self.output.parent

    # ---- the session ------------------------------------------------------------------------------------------
    def run(self) -> list[EpisodeResult]:
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        in_main = threading.current_thread() is threading.main_thread()

        def on_signal(signum, _frame):
            self.stop.set()
            self._episode_stop.set()
            signal.signal(signum, signal.SIG_DFL)  # a second signal stops at once; repair recovers the file

        if in_main:
            for s in previous:
                signal.signal(s, on_signal)
        self._wall0 = time.perf_counter()
        try:
            self._session()
        finally:
            self._wall_s = time.perf_counter() - self._wall0
            if in_main:
                for s, handler in previous.items():
                    signal.signal(s, handler)
        if (len(self.results) > 1 or self.keys is not None or self.discarded) and not self.quiet:
            print(self.session_summary(), flush=True)
        return self.results

    def _say(self, text: str) -> None:
        print(text, flush=True)

    def _session(self) -> None:
        episodes = self.config.episodes
        if self.keys is not None:
            self._say(self.keys.bindings.help())
        while not self.stop.is_set():
            index = len(self.results)
            if index >= episodes and self.keys is None:
                break
            if index > 0 or self.keys is not None:
                # between episodes: the next rig is built at home; the operator resets the scene, marks the last
                # episode, re-records it, or ends the session
                if self._between_episodes(index) == END_SESSION:
                    break
                index = len(self.results)  # a re-record in the pause took the last one back
                if index >= episodes:
                    break
            result, action = self._episode(index)
            if action == RERECORD:
                self._discard(result)
            else:
                self.results.append(result)
                if result.label:
                    self._label(result, result.label)
            if action == END_SESSION:
                break

    def _between_episodes(self, index: int) -> str:
        """The reset pause before episode `index` (after the last one: the chance to mark or re-record it)."""
        episodes = self.config.episodes
        last_done = index >= episodes
        reset_s = self.config.reset_s if index > 0 else 0.0
        if self.keys is None:
            if reset_s > 0:
                self._say(f"reset: the rig is at home; episode {index + 1}/{episodes} starts in {reset_s:g} s")
                self.stop.wait(reset_s)
            return START_STOP
        if last_done:
            self._say(f"all {episodes} episodes recorded: [s]/[f] label the last, [r] re-record it, SPACE or [q] "
                      "ends the session")
            deadline = math.inf
        else:
            wait = "press SPACE to start" if math.isinf(reset_s) or index == 0 and reset_s == 0 else (
                f"starts in {reset_s:g} s (SPACE: now)")
            self._say(f"episode {index + 1}/{episodes}: the rig is at home; {wait}")
            deadline = time.monotonic() + (reset_s if index > 0 else math.inf)
        while not self.stop.is_set():
            action = self.keys.get(min(KEY_WAIT_S, max(0.0, deadline - time.monotonic())))
            if action is None:
                if time.monotonic() >= deadline:
                    return START_STOP
                continue
            if action == END_SESSION or (action == START_STOP and last_done):
                return END_SESSION
            if action == START_STOP:
                return START_STOP
            if not self.results:
                self._say("no episode recorded yet: nothing to label or re-record")
                continue
            last = self.results[-1]
            if action in (SUCCESS, FAILURE):
                self._label(last, LABEL_OF[action])
            elif action == RERECORD:
                self.results.pop()
                self._discard(last)
                return self._between_episodes(len(self.results))
        return END_SESSION

    def _label(self, result: EpisodeResult, label: str) -> None:
        result.label = label
        from adaptac_collect.session.hooks import HOOKS

        if HOOKS.label_episode is None:
            self._say(f"episode {result.index + 1}: {label} (not stored: the curation index needs the viewer "
                      "package; label it later with `adaptac-collect label`)")
            return
        try:
            HOOKS.label_episode(self.dataset_root, result.path, label)
        except Exception as exc:  # noqa: BLE001 - a label that cannot be stored must not end the session
            self._say(f"episode {result.index + 1}: could not store the label {label!r} ({exc})")
            return
        self._say(f"episode {result.index + 1} marked {label}: {result.path.name}")

    def _discard(self, result: EpisodeResult) -> None:
        """Move a botched take out of the dataset (kept, never overwritten, never indexed)."""
        folder = self.dataset_root / DISCARDED_FOLDER
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / result.path.name
        k = 1
        while target.exists():
            target = folder / f"{result.path.stem}.{k}{result.path.suffix}"
            k += 1
        result.path.replace(target)
        result.discarded_to = target
        self.discarded.append(result)
        self._say(f"episode {result.index + 1} discarded (moved to {target}); it will be recorded again")

    def session_summary(self) -> str:
        drops = sum(r.summary.total_dropped for r in self.results)
        seconds = sum(r.summary.duration_s for r in self.results)
        paces = sorted({r.pacing for r in self.results}) or ["-"]
        labels = collections.Counter(r.label or "unlabelled" for r in self.results)
        label_text = ", ".join(f"{labels[k]} {k}" for k in ("success", "failure", "unlabelled") if labels[k])
        return (f"session: {len(self.results)} episodes kept ({label_text or 'none'}), {len(self.discarded)} "
                f"re-recorded; {seconds:.1f} s recorded in {self._wall_s or time.perf_counter() - self._wall0:.1f} s, "
                f"{drops} drops, pacing {'/'.join(paces)}")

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

    def _episode(self, index: int) -> tuple[EpisodeResult, str]:
        """Record episode `index`; -> (result, how it ended: START_STOP normally, RERECORD or END_SESSION by key)."""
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
                                clock_ns=rig.handle.now_ns if lockstep else _process_clock(), taps=self.taps)
        except BaseException:
            _close(setup)
            raise
        recorder.end_record_extra["pacing"] = pacing
        if not self.quiet:
            what = self.describe(setup, path) if self.describe else f"recording {path} on the {rig.name} rig"
            until = "until SPACE or Ctrl-C" if self.keys is not None else "until Ctrl-C"
            how_long = f"for {self.config.duration_s:g} s" if self.config.bounded else until
            episode = f"episode {index + 1}/{self.config.episodes}: " if self.config.episodes > 1 else ""
            print(f"{episode}{what} {how_long} ({'lockstep, sim time' if lockstep else 'real time'})", flush=True)
        self._episode_stop.clear()
        if self.stop.is_set():
            self._episode_stop.set()
        watcher = _EpisodeKeys(self.keys, self._episode_stop, self._say, index) if self.keys is not None else None
        wall0 = time.perf_counter()
        try:
            if setup.on_start is not None:
                setup.on_start()
            if lockstep:
                episode_path, sim_seconds = self._run_lockstep(recorder, setup)
            else:
                episode_path = recorder.run(self.config.duration_s if self.config.bounded else math.inf,
                                            progress=self.progress, stop_event=(self.stop, self._episode_stop))
                sim_seconds = None
        finally:
            if watcher is not None:
                watcher.close()
            _close(setup)
        wall = time.perf_counter() - wall0
        if not self.quiet and self.progress is not None and sys.stdout.isatty():
            print()
        with Episode(episode_path) as episode:
            summary = summarize(episode)
        rtf = (sim_seconds if sim_seconds is not None else summary.duration_s) / wall if wall > 0 else 0.0
        result = EpisodeResult(index, Path(episode_path), summary, pacing, rtf, setup,
                               label=watcher.label if watcher is not None else "")
        print(format_summary(summary))
        print(self.pacing_line(result))
        action = watcher.action if watcher is not None else START_STOP
        if self.keys is not None and action != RERECORD:
            self._say(f"episode {index + 1}/{self.config.episodes} saved: {result.path}")
        return result, action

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
            while not self.stop.is_set() and not self._episode_stop.is_set() and recorder.error is None:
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


class _EpisodeKeys:
    """While an episode records: the start/stop key ends it (kept), re-record ends it to be discarded, end-session
    ends it and the session, success/failure label it once it is saved."""

    def __init__(self, keys, episode_stop: threading.Event, say: Callable[[str], None], index: int):
        self.keys, self.episode_stop, self.say, self.index = keys, episode_stop, say, index
        self.action = START_STOP
        self.label = ""
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="episode-keys", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while not self._done.is_set():
            action = self.keys.get(KEY_WAIT_S)
            if action is None:
                continue
            if action in LABEL_OF:
                self.label = LABEL_OF[action]
                self.say(f"episode {self.index + 1} will be marked {self.label}")
                continue
            self.action = action
            self.episode_stop.set()
            return

    def close(self) -> None:
        self._done.set()
        self._thread.join()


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
