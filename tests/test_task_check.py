"""The sim rig's pick-task check, on real MuJoCo: the scripted demonstration succeeds, a grasp that never closes
fails, and bad settings are named."""

from __future__ import annotations

import numpy as np
import pytest

from adaptac_collect.sim import ScriptedOperator, SimRig, SimRigConfig
from adaptac_collect.sim.scripted_operator import OPEN_HAND_Q
from adaptac_collect.sim.task_check import LiftCheckConfig, LiftMonitor

STEP_S = 0.02


def rollout(close_hand: bool) -> tuple:
    config = SimRigConfig(camera_enabled=False)
    rig = SimRig(config)
    operator = ScriptedOperator(config)
    monitor = LiftMonitor(rig, LiftCheckConfig())
    monitor.start(thread=False)
    t = 0.0
    while t < operator.config.period_s:
        pose, q = operator.target(t)
        rig.arm.command_tcp(pose)
        rig.hand.command(q if close_hand else np.asarray(OPEN_HAND_Q))
        rig.advance(STEP_S)
        monitor.sample()
        t += STEP_S
    result = monitor.stop()
    rig.close()
    return result, monitor


def test_the_scripted_pick_succeeds_and_an_open_hand_fails():
    result, monitor = rollout(close_hand=True)
    assert monitor.object_name == SimRigConfig().objects[0].name
    assert result.success and result.samples == pytest.approx(8.0 / STEP_S, abs=2)
    assert 0.04 < result.max_lift_m < 0.06  # the operator lifts by 5 cm
    assert result.longest_hold_s >= LiftCheckConfig().hold_s
    assert "success" in result.describe(monitor.config)
    missed, _ = rollout(close_hand=False)
    assert not missed.success and missed.max_lift_m < 0.01 and missed.longest_hold_s == 0.0


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="lift_threshold_m > 0"):
        LiftCheckConfig(lift_threshold_m=0.0)
    rig = SimRig(SimRigConfig(camera_enabled=False))
    try:
        with pytest.raises(ValueError, match="no object 'mug' on the sim rig; objects: "):
            LiftMonitor(rig, LiftCheckConfig(object_name="mug"))
        with pytest.raises(RuntimeError, match="before start"):
            LiftMonitor(rig).stop()
    finally:
        rig.close()
