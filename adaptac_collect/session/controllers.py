"""What drives the robot during a recording: a controller turns time (and whatever it observes) into commands.

The recorder's control loop calls `step(now_ns)` at the control rate and sends the returned command to the hand and
the arm. The scripted operator (sim, no person), teleoperation (retarget) and the policy all plug in here.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Command:
    tcp_target: np.ndarray | None  # (7,) x, y, z, qw, qx, qy, qz in the base frame
    hand_q: np.ndarray | None  # (16,) joint targets, joint-name order
    source: str = "scripted"  # written into /action
    # (topic, protobuf message[, log_ns, publish_ns]) logged with the command; without stamps, at the control tick
    extra_messages: list = field(default_factory=list)


class Controller(abc.ABC):
    def reset(self) -> None:  # noqa: B027 - optional hook
        """Called once when a recording starts (per-episode state: filters, warm starts, clutch)."""

    @abc.abstractmethod
    def step(self, now_ns: int) -> Command | None:
        """The command for this control tick, or None to send nothing."""


class ScriptedController(Controller):
    """Plays the sim rig's scripted operator: reach, close the fingers on an object, open, return."""

    def __init__(self, operator):
        self._operator = operator
        self._start_ns: int | None = None

    def reset(self) -> None:
        self._start_ns = None

    def step(self, now_ns: int) -> Command:
        if self._start_ns is None:
            self._start_ns = now_ns
        tcp, hand_q = self._operator.target((now_ns - self._start_ns) / 1e9)
        return Command(tcp_target=np.asarray(tcp, float), hand_q=np.asarray(hand_q, float), source="scripted")
