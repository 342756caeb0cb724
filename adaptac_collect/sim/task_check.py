"""Did a rollout on the simulated rig do the pick task? The object's height above where it rested when the rollout
began, watched from outside the control loop (the policy never sees it).

The scripted demonstrations (``ScriptedOperator``) lift the object by ``lift_m`` = 5 cm and put it down again, so a
rollout succeeds when the object was held at least ``lift_threshold_m`` above its resting height for ``hold_s`` of
simulated time without a break.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from adaptac_collect.sim.rig import NS_PER_S


@dataclass(frozen=True)
class LiftCheckConfig:
    object_name: str | None = None  # None: the rig config's first object (the one the scripted operator picks)
    lift_threshold_m: float = 0.03  # the demonstrations lift by 5 cm
    hold_s: float = 0.4  # continuously above the threshold this long (simulated time)
    sample_hz: float = 20.0

    def __post_init__(self):
        if self.lift_threshold_m <= 0 or self.hold_s < 0 or self.sample_hz <= 0:
            raise ValueError(
                f"lift check needs lift_threshold_m > 0, hold_s >= 0 and sample_hz > 0; got {self.lift_threshold_m}, "
                f"{self.hold_s}, {self.sample_hz}"
            )


@dataclass(frozen=True)
class LiftResult:
    object_name: str
    success: bool
    max_lift_m: float  # highest centre height above the resting height
    longest_hold_s: float  # longest unbroken stretch above the threshold
    samples: int

    def describe(self, config: LiftCheckConfig) -> str:
        verdict = "success" if self.success else "failure"
        return (
            f"task: {verdict} (lift {self.object_name!r} >= {100 * config.lift_threshold_m:.1f} cm for "
            f">= {config.hold_s:g} s): highest {100 * self.max_lift_m:.1f} cm, held {self.longest_hold_s:.2f} s"
        )


class LiftMonitor:
    """Samples one object's height on the sim rig at ``sample_hz`` between ``start()`` and ``stop()`` (a threaded
    rig), or at each ``sample()`` call (a lockstep rig: ``start(thread=False)``)."""

    def __init__(self, sim, config: LiftCheckConfig = LiftCheckConfig()):
        objects = [o.name for o in sim.config.objects]
        name = config.object_name or (objects[0] if objects else None)
        if name not in objects:
            raise ValueError(f"lift check: no object {name!r} on the sim rig; objects: {objects}")
        self.sim, self.config, self.object_name = sim, config, name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False
        self._rest_z = 0.0
        self._max_lift = 0.0
        self._samples = 0
        self._above_since_ns: int | None = None
        self._longest_hold_ns = 0

    def sample(self) -> None:
        lift = float(self.sim.object_pose(self.object_name)[2]) - self._rest_z
        t_ns = self.sim.sim_time_ns
        self._samples += 1
        self._max_lift = max(self._max_lift, lift)
        if lift >= self.config.lift_threshold_m:
            if self._above_since_ns is None:
                self._above_since_ns = t_ns
            self._longest_hold_ns = max(self._longest_hold_ns, t_ns - self._above_since_ns)
        else:
            self._above_since_ns = None

    def _run(self) -> None:
        period = 1.0 / self.config.sample_hz
        while not self._stop.wait(period):
            self.sample()

    def start(self, thread: bool = True) -> None:
        self._rest_z = float(self.sim.object_pose(self.object_name)[2])
        self._started = True
        if thread:
            self._thread = threading.Thread(target=self._run, name="lift-check", daemon=True)
            self._thread.start()

    def stop(self) -> LiftResult:
        if not self._started:
            raise RuntimeError("LiftMonitor.stop() before start()")
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        hold_s = self._longest_hold_ns / NS_PER_S
        return LiftResult(
            object_name=self.object_name,
            success=self._samples > 0 and hold_s >= self.config.hold_s,
            max_lift_m=self._max_lift,
            longest_hold_s=hold_s,
            samples=self._samples,
        )
