"""The project's one forward kinematics (retarget.optimizers.kinematics.KinematicChain) against pytorch-kinematics,
on the published LEAP URDF, on our own hand model and on a small tree with a prismatic and an unlisted joint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from retarget.hand_model import JOINT_NAMES, LeapHandModel
from retarget.optimizers.kinematics import KinematicChain
from viewer.urdf_model import parse_urdf

pk = pytest.importorskip("pytorch_kinematics")
torch = pytest.importorskip("torch")

PK_ATOL = 1e-6  # pytorch-kinematics parses the URDF origins into float32 before any .to(float64)
SHARED_URDF = Path(__file__).resolve().parents[2] / "shared" / "data" / "leap_hand" / "leap_hand_right.urdf"

# base -> slide (prismatic along x) -> arm (revolute about z) -> tip; base -> wheel (continuous, not in the joint list)
SMALL_TREE = """<robot name="small">
  <link name="base"/><link name="carriage"/><link name="arm"/><link name="tip"/><link name="wheel"/>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0.1 0 0" rpy="0 0 0.3"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0.2 0" rpy="0.4 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tool" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.3 0 0.05" rpy="0 0.5 0"/></joint>
  <joint name="spin" type="continuous"><parent link="base"/><child link="wheel"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 1 0"/></joint>
</robot>"""


def reference_poses(urdf: str, joint_names, q: np.ndarray) -> dict[str, np.ndarray]:
    """pytorch-kinematics link poses (float64), joint values given in `joint_names` order (others at 0)."""
    chain = pk.build_chain_from_urdf(urdf.encode()).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    values = np.zeros((len(q), len(names)))
    for i, name in enumerate(names):
        if name in joint_names:
            values[:, i] = q[:, list(joint_names).index(name)]
    frames = chain.forward_kinematics(torch.as_tensor(values))
    return {link: frames[link].get_matrix().numpy() for link in frames}


def test_chain_matches_pytorch_kinematics_on_the_published_leap_urdf():
    if not SHARED_URDF.is_file():
        pytest.skip(f"the published LEAP URDF is not at {SHARED_URDF} (the shared data folder is absent)")
    urdf = SHARED_URDF.read_text()
    reference = reference_poses(urdf, JOINT_NAMES, np.zeros((1, 16)))
    links = [link for link in reference if link != "base"]
    chain = KinematicChain(urdf, "base", links, JOINT_NAMES)
    model = LeapHandModel("right")
    q = np.random.default_rng(0).uniform(model.lower, model.upper, (32, 16))
    expected = reference_poses(urdf, JOINT_NAMES, q)
    got = chain.poses(q)
    for i, link in enumerate(links):
        np.testing.assert_allclose(got[:, i], expected[link], atol=PK_ATOL, err_msg=link)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_model_and_viewer_fk_match_pytorch_kinematics(side):
    model = LeapHandModel(side)
    q = np.random.default_rng(1).uniform(model.lower, model.upper, (16, 16))
    expected = reference_poses(model.urdf_xml(), JOINT_NAMES, q)
    ours, viewer = model.forward_kinematics(q), parse_urdf(model.urdf_xml()).forward_kinematics(JOINT_NAMES, q)
    assert set(ours) == set(expected) == set(viewer)
    for link in expected:
        np.testing.assert_allclose(ours[link], expected[link], atol=PK_ATOL, err_msg=link)
        np.testing.assert_allclose(viewer[link], ours[link], atol=1e-12, err_msg=link)
    # unbatched and multi-dimensional batches give the same poses
    np.testing.assert_allclose(model.forward_kinematics(q[3])["thumb_tip_head"], ours["thumb_tip_head"][3], atol=1e-12)
    stacked = model.forward_kinematics(q.reshape(4, 4, 16))["index_tip_head"]
    np.testing.assert_allclose(stacked.reshape(16, 4, 4), ours["index_tip_head"], atol=1e-12)


def test_prismatic_and_unlisted_joints_and_their_jacobians():
    joint_names = ("slide", "elbow")  # "spin" is not listed: held at 0
    q = np.random.default_rng(2).uniform(-1.0, 1.0, (8, 2))
    expected = reference_poses(SMALL_TREE, joint_names, q)
    viewer = parse_urdf(SMALL_TREE).forward_kinematics(joint_names, q)
    for link in ("carriage", "arm", "tip", "wheel"):
        np.testing.assert_allclose(viewer[link], expected[link], atol=PK_ATOL, err_msg=link)
    with pytest.raises(ValueError, match="spin"):
        KinematicChain(SMALL_TREE, "base", ("wheel",), joint_names)
    chain = KinematicChain(SMALL_TREE, "base", ("tip", "carriage", "base", "wheel"), joint_names, lenient=True)
    positions, jac = chain.positions_and_jacobians(q)
    np.testing.assert_allclose(positions[:, 0], expected["tip"][:, :3, 3], atol=PK_ATOL)
    step = 1e-6
    for j in range(2):
        dq = np.zeros(2)
        dq[j] = step
        numeric = (chain.positions(q + dq) - chain.positions(q - dq)) / (2 * step)
        np.testing.assert_allclose(jac[..., j], numeric, atol=1e-8)
    assert np.all(jac[:, 1, :, 1] == 0.0)  # the carriage does not move with the elbow after it
    assert np.all(jac[:, 2:] == 0.0)  # the base and the wheel do not move at all
