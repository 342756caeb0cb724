"""The policy controller's timing: asynchronous plans aligned to the tick of their observation, late plans counted,
the tick never blocked by a plan after the first (no MuJoCo, no model: a planner the test releases by hand)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from adaptac_collect.devices.base import ArmState, CameraIntrinsics, HandState, RGBDFrame, TactileFrame
from adaptac_collect.session.action_chunks import TemporalEnsembler, action_targets
from adaptac_collect.session.policy_controller import (
    LatestSamples,
    PolicyController,
    PolicyControllerConfig,
    PolicyDecision,
)

HORIZON = 8
IDENTITY_6D = np.array([1.0, 0, 0, 0, 1.0, 0])


class _Camera:
    intrinsics = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    extrinsics_base_from_camera = np.eye(4)


def _fill(latest: LatestSamples, now_ns: int) -> None:
    latest.put("camera/main", RGBDFrame(np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.uint16), now_ns,
                                        now_ns, 0))
    latest.put("tactile", TactileFrame(np.zeros((8, 15, 3), np.float32), np.ones(8, bool), now_ns, now_ns))
    latest.put("hand", HandState(np.zeros(16), np.zeros(16), np.zeros(16), now_ns, now_ns))
    latest.put("arm", ArmState(np.array([0.4, 0, 0.3, 1, 0, 0, 0]), np.zeros(6), np.zeros(6), now_ns, now_ns))


class GatedPolicy:
    """plan() blocks until the test releases it; action i of the plan made on tick t has x = 1000 t + i, so the
    action a tick executes says which plan and which index it came from."""

    def __init__(self):
        self.release = threading.Semaphore(0)
        self.started = threading.Semaphore(0)
        self.planned_at: list[int] = []

    def reset(self) -> None:
        pass

    def plan(self, observation) -> PolicyDecision:
        tick = observation.time_ns // 200_000_000
        self.started.release()
        assert self.release.acquire(timeout=30), "the test never released the plan"
        self.planned_at.append(tick)
        actions = np.zeros((HORIZON, 25))
        actions[:, 0] = 1000 * tick + np.arange(HORIZON)
        actions[:, 3:9] = IDENTITY_6D
        return PolicyDecision(actions=actions, tcp_targets=np.zeros((HORIZON, 7)),
                              hand_targets=np.zeros((HORIZON, 16)), attention=np.array([0.5, 0.5]))


def _wait_for(condition, attempts: int = 30000) -> None:
    """Until the planner thread has done what the test released it to do (no time bound is asserted)."""
    for _ in range(attempts):
        if condition():
            return
        threading.Event().wait(0.001)
    raise AssertionError("the planner thread never finished")


def test_asynchronous_plans_are_used_from_the_tick_they_are_ready_aligned_to_their_observation():
    latest, policy = LatestSamples(), GatedPolicy()
    config = PolicyControllerConfig(replan_every=4, ensemble="new", asynchronous=True)
    controller = PolicyController(policy, latest, _Camera(), "main", config, clock=lambda: 0)
    controller.reset()
    executed: dict[int, float] = {}
    try:
        for tick in range(14):
            now = tick * 200_000_000
            _fill(latest, now)
            if tick == 0:
                policy.release.release()  # the first plan finishes during tick 0 -> used from tick 1
            command = controller.step(now)
            if tick == 0:
                assert command is None  # nothing to execute yet, and the tick does not wait for the plan
                _wait_for(lambda: controller._planner._result is not None)
            if tick in (4, 8):
                assert policy.started.acquire(timeout=30)  # the re-plan started on the planner thread
            if tick == 5:
                policy.release.release()  # plan of tick 4 finishes during tick 5 -> used from tick 6
            if tick == 11:
                policy.release.release()  # plan of tick 8 is 4 ticks late -> used from tick 12
            if command is not None and command.tcp_target is not None:
                executed[tick] = command.tcp_target[0]
            # let the planner thread finish before the next tick polls (a deterministic interleaving)
            if tick in (5, 11):
                _wait_for(lambda: controller._planner._result is not None)
    finally:
        policy.release.release()  # the plan of tick 12 is still waiting: let it end before the planner closes
        controller.close()
    assert policy.planned_at[:3] == [0, 4, 8]
    # ticks 1-5 from plan 0 (index = tick), 6-11 from plan 4 at index tick - 4, 12-13 from plan 8 at tick - 8
    expected = {t: (0 if t < 6 else 4000 if t < 12 else 8000) + t - (0 if t < 6 else 4 if t < 12 else 8)
                for t in range(1, 14)}
    assert executed == pytest.approx(expected)
    s = controller.stats
    assert s.decisions == 3 and s.late_plans == 0 and s.starved_ticks == 0  # plan 8 ready at tick 12: exactly 4
    assert s.plan_delay_ticks == [1, 2, 4] and s.waiting_ticks == 1


def test_a_plan_later_than_its_chunk_starves_ticks_and_is_counted_late():
    latest, policy = LatestSamples(), GatedPolicy()
    config = PolicyControllerConfig(replan_every=4, ensemble="new", asynchronous=True)
    controller = PolicyController(policy, latest, _Camera(), "main", config, clock=lambda: 0)
    controller.reset()
    sent = []
    try:
        policy.release.release()
        for tick in range(12):
            _fill(latest, tick * 200_000_000)
            command = controller.step(tick * 200_000_000)
            sent.append(command is not None and command.tcp_target is not None)
            if tick == 0:
                _wait_for(lambda: controller._planner._result is not None)
            if tick == 4:
                assert policy.started.acquire(timeout=30)
    finally:
        policy.release.release()
        controller.close()
    # plan 0 covers ticks 0-7 (horizon 8; used from tick 1); the plan of tick 4 never finished: ticks 8-11 starve
    assert sent == [False] + [True] * 7 + [False] * 4
    assert controller.stats.starved_ticks == 4


def test_ensembler_blends_overlapping_chunks_and_targets_come_from_the_6d_rotation():
    first, second = np.zeros((8, 25)), np.zeros((8, 25))
    first[:, 0], second[:, 0] = np.arange(8.0), 100 + np.arange(8.0)
    first[:, 3:9] = second[:, 3:9] = IDENTITY_6D
    act = TemporalEnsembler("act", k=0.5)
    act.add(0, first)
    act.add(4, second)
    w = np.exp(-0.5 * np.arange(2))
    assert act.action(5)[0] == pytest.approx((w[0] * 5 + w[1] * 101) / w.sum())
    tcp, hand = action_targets(act.action(5))
    assert np.allclose(tcp[3:], [1, 0, 0, 0]) and hand.shape == (16,)
    quarter_turn = np.zeros(25)
    quarter_turn[3:9] = [0, 1.0, 0, -1.0, 0, 0]  # x axis -> +y, y axis -> -x: 90 degrees about z
    tcp, _ = action_targets(quarter_turn)
    assert np.allclose(tcp[3:], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    with pytest.raises(ValueError, match="25 values"):
        action_targets(np.zeros(24))


class BufferedPolicy:
    """FoAR-style decisions: plan k names buffer "free" (k even) or "contact" (k odd); action i of plan k has
    x = 100 k + i."""

    def __init__(self):
        self.plans = 0

    def reset(self) -> None:
        self.plans = 0

    def plan(self, observation) -> PolicyDecision:
        k = self.plans
        self.plans += 1
        actions = np.zeros((HORIZON, 25))
        actions[:, 0] = 100 * k + np.arange(HORIZON)
        actions[:, 3:9] = IDENTITY_6D
        return PolicyDecision(actions=actions, tcp_targets=np.zeros((HORIZON, 7)),
                              hand_targets=np.zeros((HORIZON, 16)),
                              info={"ensemble_buffer": "free" if k % 2 == 0 else "contact"})


def test_chunks_blend_only_within_the_buffer_their_decision_names():
    latest = LatestSamples()
    config = PolicyControllerConfig(replan_every=2, asynchronous=False, ensemble="act", ensemble_k=0.01)
    controller = PolicyController(BufferedPolicy(), latest, _Camera(), "main", config, clock=lambda: 0)
    controller.reset()
    xs = []
    for tick in range(6):
        _fill(latest, tick)
        command = controller.step(tick)
        xs.append(command.tcp_target[0])
    w = np.exp(-0.01 * np.arange(2))
    free_blend = (w[0] * 4 + w[1] * 200) / w.sum()  # tick 4: plan 0 (free) and plan 2 (free), oldest first
    assert xs[:4] == pytest.approx([0, 1, 100, 101])  # plan 1 (contact) is not blended with plan 0 (free)
    assert xs[4] == pytest.approx(free_blend) and xs[5] == pytest.approx((w[0] * 5 + w[1] * 201) / w.sum())
