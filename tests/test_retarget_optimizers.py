"""Retargeting core: kinematics, DexPilot cost and gradient, online and batch solvers, keypoint files."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from retarget.config import DexPilotConfig, RetargetConfig, WristToArmConfig, from_dict, load_yaml
from retarget.hand_model import LeapHandModel
from retarget.keypoints_io import load_keypoints, save_keypoints
from retarget.optimizers import (
    STATUS_HELD_IMPLAUSIBLE,
    STATUS_HELD_NAN,
    STATUS_HELD_UNTRACKED,
    KinematicChain,
    RetargetProblem,
    SeqRetargeter,
    dexpilot_layout,
    retarget_batch,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KEYPOINTS_PKL = SHARED / "data" / "human_hand" / "human_joint_right.pkl"
TIP_LINKS = ("thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head")


def shared_keypoints() -> np.ndarray:
    if not KEYPOINTS_PKL.is_file():
        pytest.skip(f"shared keypoint sequence {KEYPOINTS_PKL} is absent (needs ../shared next to the repo)")
    return load_keypoints(KEYPOINTS_PKL)


@pytest.fixture(scope="module")
def hand():
    return LeapHandModel("right")


@pytest.fixture(scope="module")
def problem(hand):
    return RetargetProblem.build(RetargetConfig(), hand)


@pytest.fixture(scope="module")
def online_run(hand):
    """The whole shared sequence through the online retargeter: outputs, raw solutions, diagnostics."""
    keypoints = shared_keypoints()
    retargeter = SeqRetargeter(RetargetConfig(), hand)
    out, raw, diags = [], [], []
    for frame in keypoints:
        out.append(retargeter.retarget(frame))
        raw.append(retargeter.last_raw_qpos)
        diags.append(retargeter.diagnostics)
    return keypoints, np.array(out), np.array(raw), diags


def synthetic_hand(rng: np.random.Generator) -> np.ndarray:
    """Random but hand-sized keypoints: wrist at 0, points within ~20 cm in front of it."""
    kp = rng.uniform([-0.06, -0.08, 0.02], [0.08, 0.10, 0.20], size=(21, 3))
    kp[0] = 0.0
    return kp


# ---------------------------------------------------------------- kinematics


def test_chain_matches_hand_model_forward_kinematics(hand):
    chain = KinematicChain(hand.urdf_xml(), hand.base_link, TIP_LINKS, hand.joint_names)
    rng = np.random.default_rng(0)
    q = rng.uniform(hand.lower, hand.upper, size=(8, 16))
    np.testing.assert_allclose(chain.positions(q), hand.fingertip_positions(q), atol=1e-6)
    for qi in q[:3]:  # unbatched path too
        np.testing.assert_allclose(chain.positions(qi), hand.fingertip_positions(qi), atol=1e-6)


def test_chain_jacobian_matches_finite_differences(hand):
    links = TIP_LINKS + ("dip", "thumb_dip", hand.base_link)
    chain = KinematicChain(hand.urdf_xml(), hand.base_link, links, hand.joint_names)
    rng = np.random.default_rng(1)
    for q in rng.uniform(hand.lower, hand.upper, size=(4, 16)):
        _, jac = chain.positions_and_jacobians(q)
        numeric = np.zeros_like(jac)
        for j in range(16):
            dq = np.zeros(16)
            dq[j] = 1e-6
            numeric[..., j] = (chain.positions(q + dq) - chain.positions(q - dq)) / 2e-6
        np.testing.assert_allclose(jac, numeric, atol=1e-8)
    # batched Jacobians equal the per-frame ones (the batch path uses another cross-product branch)
    qb = rng.uniform(hand.lower, hand.upper, size=(64, 16))
    _, jb = chain.positions_and_jacobians(qb)
    np.testing.assert_allclose(jb[5], chain.positions_and_jacobians(qb[5])[1], atol=1e-12)


def test_chain_rejects_unknown_link(hand):
    with pytest.raises(ValueError, match="no_such_link"):
        KinematicChain(hand.urdf_xml(), hand.base_link, ("no_such_link",), hand.joint_names)


# ---------------------------------------------------------------- DexPilot cost


def test_dexpilot_layout_is_the_leap_one():
    layout, num_pairs = dexpilot_layout(RetargetConfig().dexpilot)
    assert num_pairs == 6 and layout.num_vectors == 10
    assert layout.human_origin.tolist() == [8, 12, 16, 12, 16, 16, 0, 0, 0, 0]
    assert layout.human_task.tolist() == [4, 4, 4, 8, 8, 12, 4, 8, 12, 16]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), pinch=st.booleans(), batched=st.booleans())
def test_dexpilot_gradient_matches_finite_differences(problem, seed, pinch, batched):
    rng = np.random.default_rng(seed)
    kp = synthetic_hand(rng)
    if pinch:  # thumb tip onto the index tip: S1 projection (weight 200, eta1 reference) is active
        kp[4] = kp[8] + rng.normal(scale=0.003, size=3)
    problem.references.reset()
    refs, weights, mask = problem.references.step(kp)
    if pinch:  # a pinch always projects the thumb-index pair
        assert mask[0]
    q = rng.uniform(problem.lower, problem.upper)
    anchor = rng.uniform(problem.lower, problem.upper)
    objective = problem.objective
    if batched:
        cost, grad = objective.cost_and_gradient(q[None], refs[None], weights[None], anchor[None])
        cost, grad = cost[0], grad[0]
    else:
        cost, grad = objective.cost_and_gradient(q, refs, weights, anchor)
    assert cost == pytest.approx(float(objective.cost(q, refs, weights, anchor)), rel=1e-12)
    numeric = np.zeros(16)
    for j in range(16):
        dq = np.zeros(16)
        dq[j] = 1e-6
        plus = objective.cost(q + dq, refs, weights, anchor)
        numeric[j] = (plus - objective.cost(q - dq, refs, weights, anchor)) / 2e-6
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-7)
    # Gauss-Newton terms share the value and gradient
    c_gn, g_gn, h_gn = objective.gauss_newton_terms(q[None], refs[None], weights[None], anchor[None])
    assert c_gn[0] == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(g_gn[0], grad, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(h_gn[0]) > 0)


def test_regulariser_is_part_of_the_objective_value(problem):
    rng = np.random.default_rng(3)
    refs, weights, _ = problem.references.step(synthetic_hand(rng))
    q = rng.uniform(problem.lower, problem.upper)
    anchor = rng.uniform(problem.lower, problem.upper)
    extra = problem.objective.cost(q, refs, weights, anchor) - problem.objective.cost(q, refs, weights, q)
    assert extra == pytest.approx(problem.config.dexpilot.norm_delta * np.sum((q - anchor) ** 2), rel=1e-9)


def test_projection_hysteresis(problem):
    projection = problem.references.projection
    projection.reset()
    far = np.full(6, 0.08)
    assert not projection.update(far).any()
    d = far.copy()
    d[0] = 0.02  # thumb-index below project_dist: S1 on
    assert projection.update(d)[0]
    d[0] = 0.04  # between project and escape distance: stays on
    assert projection.update(d)[0]
    d[0] = 0.06  # above escape: off
    assert not projection.update(d)[0]
    d[0] = 0.04  # between the two from "off": stays off
    assert not projection.update(d)[0]
    both = np.array([0.01, 0.01, 0.08, 0.02, 0.08, 0.08])  # thumb pinches index and middle, 2 cm apart: S2 on
    assert projection.update(both)[3]
    projection.reset()
    assert not projection.projected.any()


# ---------------------------------------------------------------- online


def test_online_shared_sequence_within_limits_and_smooth(online_run, hand):
    keypoints, out, raw, diags = online_run
    assert out.shape == (len(keypoints), 16)
    assert np.all(out >= hand.lower) and np.all(out <= hand.upper)
    assert np.all(raw >= hand.lower) and np.all(raw <= hand.upper)
    steps = np.abs(np.diff(out, axis=0))
    # alpha 0.2 low-pass: a frame moves at most 0.2 x a joint's range (<= 0.62 rad). Measured on this fast-moving
    # sequence: largest joint step per frame median 0.05, p95 0.29, max 0.41 rad.
    per_frame = steps.max(axis=1)
    assert per_frame.max() < 0.5
    assert np.percentile(per_frame, 95) < 0.35
    assert np.median(per_frame) < 0.1
    assert all(d.status in ("ok", "max_evaluations") for d in diags)
    assert np.mean([d.status == "ok" for d in diags]) > 0.95
    assert all(np.isfinite(d.cost) and d.iterations > 0 for d in diags)


def test_online_tracks_the_human_fingertip_vectors(online_run, problem):
    """Robot wrist->tip vectors follow 1.6x the human ones (the data is a real hand, not a toy)."""
    keypoints, out, _, _ = online_run
    layout = problem.references.layout
    robot = problem.objective.robot_vectors(out)[:, 6:]  # the 4 wrist -> tip vectors
    human = layout.human_vectors(keypoints)[:, 6:] * problem.config.dexpilot.scaling
    error = np.linalg.norm(robot - human, axis=-1)
    # Measured median 4.8 cm (the LEAP thumb cannot reach 1.6x a human thumb: 6.3 cm) vs 17 cm at the start pose.
    assert np.median(error) < 0.06
    start = problem.objective.robot_vectors(np.tile(problem.initial_q, (len(out), 1)))[:, 6:]
    assert np.median(error) < 0.4 * np.median(np.linalg.norm(start - human, axis=-1))


@pytest.mark.parametrize("side", ["right", "left"])
def test_pinch_becomes_robot_pinch(side):
    hand = LeapHandModel(side)
    keypoints = shared_keypoints()
    if side == "left":  # a mirrored right hand is a left hand in the left MANO convention
        keypoints = keypoints * np.array([1.0, -1.0, 1.0])
    frame = keypoints[0].copy()
    frame[4] = frame[8] + np.array([0.004, 0.0, 0.0])  # thumb tip 4 mm from the index tip
    retargeter = SeqRetargeter(RetargetConfig(side=side), hand)
    for _ in range(40):  # let the low-pass filter settle
        q = retargeter.retarget(frame)
    assert retargeter.diagnostics.projected[0]
    tips = hand.fingertip_positions(q)
    assert np.linalg.norm(tips[0] - tips[1]) < 0.02
    # without the pinch the same hand keeps thumb and index apart
    retargeter.reset()
    for _ in range(40):
        q_open = retargeter.retarget(keypoints[0])
    tips_open = hand.fingertip_positions(q_open)
    assert np.linalg.norm(tips_open[0] - tips_open[1]) > 0.04


def test_reset_clears_warm_start_filter_and_projection(hand):
    keypoints = shared_keypoints()
    pinch = keypoints[0].copy()
    pinch[4] = pinch[8]
    retargeter = SeqRetargeter(RetargetConfig(), hand)
    for frame in keypoints[:30]:
        retargeter.retarget(frame)
    for _ in range(5):
        retargeter.retarget(pinch)
    assert retargeter.problem.references.projection.projected.any()
    retargeter.reset()
    assert not retargeter.problem.references.projection.projected.any()
    assert retargeter.diagnostics is None
    np.testing.assert_array_equal(retargeter.last_raw_qpos, retargeter.problem.initial_q)
    fresh = SeqRetargeter(RetargetConfig(), hand)
    for frame in keypoints[40:45]:
        np.testing.assert_allclose(retargeter.retarget(frame), fresh.retarget(frame), atol=1e-12)


def test_bad_frames_hold_the_last_safe_solution(hand):
    keypoints = shared_keypoints()
    retargeter = SeqRetargeter(RetargetConfig(), hand)
    for frame in keypoints[:10]:
        last = retargeter.retarget(frame)
    nan_frame = keypoints[10].copy()
    nan_frame[7, 1] = np.nan
    np.testing.assert_array_equal(retargeter.retarget(nan_frame), last)
    assert retargeter.diagnostics.status == STATUS_HELD_NAN and retargeter.diagnostics.held
    np.testing.assert_array_equal(retargeter.retarget(keypoints[10], tracked=False), last)
    assert retargeter.diagnostics.status == STATUS_HELD_UNTRACKED
    np.testing.assert_array_equal(retargeter.retarget(keypoints[10] * 1000.0), last)  # millimetres by mistake
    assert retargeter.diagnostics.status == STATUS_HELD_IMPLAUSIBLE
    moved = retargeter.retarget(keypoints[10])
    assert retargeter.diagnostics.status in ("ok", "max_evaluations")
    assert not np.array_equal(moved, last)


def test_before_any_valid_frame_the_initial_pose_is_held(hand):
    retargeter = SeqRetargeter(RetargetConfig(initial_pose="open"), hand)
    out = retargeter.retarget(np.full((21, 3), np.nan))
    np.testing.assert_array_equal(out, np.clip(np.zeros(16), hand.lower, hand.upper))


def test_wrong_shape_is_a_clear_error(hand):
    retargeter = SeqRetargeter(RetargetConfig(), hand)
    with pytest.raises(ValueError, match=r"\(21, 3\)"):
        retargeter.retarget(np.zeros((20, 3)))
    with pytest.raises(ValueError, match=r"\(T, 21, 3\)"):
        retarget_batch(np.zeros((5, 21, 2)), hand_model=hand)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["dexpilot", "vector", "position"]))
def test_any_input_gives_in_limit_output(hand, seed, mode):
    rng = np.random.default_rng(seed)
    retargeter = SeqRetargeter(RetargetConfig(mode=mode, low_pass_alpha=1.0), hand)
    for _ in range(3):
        q = retargeter.retarget(synthetic_hand(rng) * rng.uniform(0.5, 2.0))
        assert np.all(q >= hand.lower) and np.all(q <= hand.upper)


@pytest.mark.parametrize("mode", ["vector", "position"])
def test_vector_and_position_modes_converge_to_the_optimum(hand, mode):
    """Each frame's solution is the (local) optimum of that frame's objective, to within a small multiple of the
    solver's ftol_abs (3e-6): an independent, tightly converged L-BFGS-B from the same warm start and from the solution
    finds at most 1e-4 lower (measured: <= 5.8e-5; 20 SLSQP evaluations leave up to 8e-4, 5 leave 2e-2)."""
    from scipy.optimize import minimize

    keypoints = shared_keypoints()
    retargeter = SeqRetargeter(RetargetConfig(mode=mode), hand)
    problem = retargeter.problem
    bounds = list(zip(problem.lower, problem.upper))
    decreases = []
    for frame in keypoints[:20]:
        anchor = retargeter.last_raw_qpos  # warm start and regulariser anchor of this frame
        q = retargeter.retarget(frame)
        solution = retargeter.last_raw_qpos
        refs, weights, _ = problem.references.step(frame)

        def cost(x):
            return float(problem.objective.cost(x, refs, weights, anchor))

        def gradient(x):
            return problem.objective.cost_and_gradient(x, refs, weights, anchor)[1]

        assert retargeter.diagnostics.cost == pytest.approx(cost(solution), abs=1e-12)
        optimum = min(minimize(cost, x0, jac=gradient, method="L-BFGS-B", bounds=bounds,
                               options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000}).fun
                      for x0 in (anchor, solution))
        assert retargeter.diagnostics.cost - optimum <= 1e-4
        decreases.append(cost(anchor) - optimum)
    assert decreases[0] > 100 * 1e-4  # the first frame, from the initial pose, is far from its optimum
    assert np.all(q >= hand.lower) and np.all(q <= hand.upper)


# ---------------------------------------------------------------- batch


@pytest.fixture(scope="module")
def batch_run(problem):
    keypoints = shared_keypoints()
    return retarget_batch(keypoints, problem=problem, return_diagnostics=True)


def test_batch_same_cost_as_online(batch_run, online_run, problem, hand):
    keypoints, out, raw, diags = online_run
    qpos, diag = batch_run
    assert qpos.shape == out.shape
    assert np.all(qpos >= hand.lower) and np.all(qpos <= hand.upper)
    refs, weights, _ = problem.references.sequence(keypoints - keypoints[:, :1], np.ones(len(keypoints), bool))
    anchor_online = np.vstack([problem.initial_q[None], raw[:-1]])
    online_cost = problem.objective.cost(raw, refs, weights, anchor_online)
    np.testing.assert_allclose(online_cost, [d.cost for d in diags], rtol=1e-9)
    np.testing.assert_array_equal(diag.projected, np.array([d.projected for d in diags]))  # same pinch sets
    assert diag.projected.any()  # the sequence has pinches
    # Same objective, solved as well as online (measured: mean 0.1318 batch vs 0.1331 online)
    assert np.mean(diag.cost) <= 1.01 * np.mean(online_cost)
    assert np.mean(diag.cost > online_cost + 1e-2) < 0.02
    # Same solution apart from each finger's redundant direction (4 joints, 3-D tip): median within 0.05 rad
    assert np.median(np.abs(diag.raw_qpos - raw).max(axis=1)) < 0.05
    assert np.abs(np.diff(qpos, axis=0)).max() < 0.5


def test_batch_holds_untracked_and_nan_frames(problem):
    keypoints = shared_keypoints()[:80].copy()
    keypoints[20:25] = np.nan
    tracked = np.ones(80, dtype=bool)
    tracked[50] = False
    qpos, diag = retarget_batch(keypoints, problem=problem, tracked=tracked, return_diagnostics=True)
    for t in range(20, 25):
        np.testing.assert_array_equal(qpos[t], qpos[19])
    np.testing.assert_array_equal(qpos[50], qpos[49])
    assert list(diag.status[20:25]) == [STATUS_HELD_NAN] * 5
    assert diag.status[50] == STATUS_HELD_UNTRACKED
    assert diag.held.sum() == 6
    assert np.all(np.isnan(diag.cost[diag.held]))


def test_batch_all_invalid_returns_initial_pose(problem):
    qpos = retarget_batch(np.full((4, 21, 3), np.nan), problem=problem)
    np.testing.assert_array_equal(qpos, np.tile(problem.initial_q, (4, 1)))


# ---------------------------------------------------------------- keypoint files


def test_load_shared_pickle():
    keypoints = shared_keypoints()
    assert keypoints.shape == (621, 21, 3) and keypoints.dtype == np.float64
    np.testing.assert_allclose(keypoints[:, 0], 0.0)  # wrist-centred


def test_keypoint_files_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    seq = rng.normal(size=(7, 21, 3))
    path = save_keypoints(tmp_path / "seq", seq)
    assert path.suffix == ".npy"
    np.testing.assert_array_equal(load_keypoints(path), seq)
    np.savez(tmp_path / "seq.npz", keypoints=seq)
    np.testing.assert_array_equal(load_keypoints(tmp_path / "seq.npz"), seq)
    frames = [seq[0], None, seq[2]]
    (tmp_path / "list.pkl").write_bytes(pickle.dumps(frames))
    loaded = load_keypoints(tmp_path / "list.pkl")
    assert np.isnan(loaded[1]).all() and np.array_equal(loaded[2], seq[2])
    np.save(tmp_path / "bad.npy", rng.normal(size=(7, 20, 3)))
    with pytest.raises(ValueError, match=r"\(T, 21, 3\)"):
        load_keypoints(tmp_path / "bad.npy")
    (tmp_path / "badframe.pkl").write_bytes(pickle.dumps([seq[0], np.zeros((5, 3))]))
    with pytest.raises(ValueError, match="frame 1"):
        load_keypoints(tmp_path / "badframe.pkl")
    with pytest.raises(FileNotFoundError):
        load_keypoints(tmp_path / "missing.npy")
    (tmp_path / "x.txt").write_text("1")
    with pytest.raises(ValueError, match="unsupported"):
        load_keypoints(tmp_path / "x.txt")


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_pickle_with_code_is_refused(tmp_path):
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps([_Evil()]))
    with pytest.raises(ValueError, match="only contain numpy arrays"):
        load_keypoints(tmp_path / "evil.pkl")


# ---------------------------------------------------------------- config


def test_config_from_plain_data_and_yaml(tmp_path):
    cfg = from_dict(RetargetConfig, {"mode": "vector", "low_pass_alpha": 0.5, "dexpilot": {"scaling": 1.2}})
    assert cfg.mode == "vector" and cfg.low_pass_alpha == 0.5
    assert isinstance(cfg.dexpilot, DexPilotConfig) and cfg.dexpilot.scaling == 1.2
    assert cfg.dexpilot.weight_s2 == 400.0  # untouched defaults stay
    with pytest.raises(ValueError, match="scalling"):
        from_dict(RetargetConfig, {"dexpilot": {"scalling": 1.2}})
    with pytest.raises(ValueError, match="mode"):
        RetargetConfig(mode="magic")
    with pytest.raises(ValueError, match="low_pass_alpha"):
        RetargetConfig(low_pass_alpha=0.0)
    path = tmp_path / "arm.yaml"
    path.write_text("workspace_min: [0.3, -0.2, 0.1]\nworkspace_max: [0.6, 0.2, 0.5]\nmax_linear_velocity: 0.1\n")
    arm = load_yaml(WristToArmConfig, path)
    assert arm.workspace_min == (0.3, -0.2, 0.1) and arm.max_linear_velocity == 0.1
    with pytest.raises(FileNotFoundError):
        load_yaml(WristToArmConfig, tmp_path / "missing.yaml")
