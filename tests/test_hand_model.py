"""The LEAP hand model against the published URDFs, pytorch_kinematics, MuJoCo and Rerun."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest
import torch

pk = pytest.importorskip("pytorch_kinematics")

from retarget.tactile_layout import FINGERS, PAD_NAMES  # noqa: E402
from retarget.hand_model import (  # noqa: E402
    FINGER_JOINTS,
    FINGERTIP_LINKS,
    JOINT_NAMES,
    LeapHandModel,
)

SIDES = ("right", "left")
N_RANDOM = 256
TOL_M = 1e-3


def random_q(model: LeapHandModel, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(model.lower, model.upper, size=(n, 16))


def chain_fk(chain, q: np.ndarray) -> dict:
    """pytorch_kinematics FK with our joint-name order mapped onto the chain's own order."""
    order = [int(name) for name in chain.get_joint_parameter_names()]
    return chain.forward_kinematics(torch.tensor(q[:, order], dtype=torch.float64))


def reference_urdf(shared_dir, side):
    return shared_dir / "data" / "leap_hand" / f"leap_hand_{side}.urdf"


def test_bad_side_raises():
    with pytest.raises(ValueError, match="right.*left"):
        LeapHandModel("middle")


def test_names_and_finger_groups():
    assert JOINT_NAMES == tuple(str(k) for k in range(16))
    assert sum(FINGER_JOINTS.values(), ()) == JOINT_NAMES  # index, middle, ring, thumb
    assert FINGER_JOINTS["thumb"] == ("12", "13", "14", "15")
    model = LeapHandModel()
    assert model.base_link == "base" and model.joint_names == JOINT_NAMES
    assert all(FINGERTIP_LINKS[f] in model.link_names for f in FINGERS)


@pytest.mark.parametrize("side", SIDES)
def test_limits_match_reference_urdf(shared_dir, side):
    root = ET.parse(reference_urdf(shared_dir, side)).getroot()
    limits = {j.get("name"): j.find("limit") for j in root.findall("joint") if j.get("type") == "revolute"}
    model = LeapHandModel(side)
    for k, name in enumerate(JOINT_NAMES):
        assert model.lower[k] == pytest.approx(float(limits[name].get("lower")))
        assert model.upper[k] == pytest.approx(float(limits[name].get("upper")))


@pytest.mark.parametrize("side", SIDES)
def test_fingertips_match_reference_urdf_fk(shared_dir, side):
    model = LeapHandModel(side)
    reference = pk.build_chain_from_urdf(reference_urdf(shared_dir, side).read_bytes()).to(dtype=torch.float64)
    q = random_q(model, N_RANDOM, seed=1)
    ref = chain_fk(reference, q)
    ref_tips = np.stack([ref[FINGERTIP_LINKS[f]].get_matrix()[:, :3, 3].numpy() for f in FINGERS], axis=1)
    ours = model.fingertip_positions(q)
    assert ours.shape == (N_RANDOM, 4, 3)
    assert np.abs(ours - ref_tips).max() < TOL_M
    # every link frame of the published model, orientation included
    fk = model.forward_kinematics(q)
    for link in model.link_names:
        assert np.abs(fk[link] - ref[link].get_matrix().numpy()).max() < TOL_M, link


@pytest.mark.parametrize("side", SIDES)
def test_our_urdf_loads_in_pytorch_kinematics_and_agrees(side):
    model = LeapHandModel(side)
    xml = model.urdf_xml()
    assert "<mesh" not in xml  # primitive geometry only
    chain = pk.build_chain_from_urdf(xml).to(dtype=torch.float64)
    assert sorted(chain.get_joint_parameter_names(), key=int) == list(JOINT_NAMES)
    q = random_q(model, 64, seed=2)
    theirs = chain_fk(chain, q)
    ours = model.forward_kinematics(q)
    for link in model.link_names:
        assert np.abs(ours[link] - theirs[link].get_matrix().numpy()).max() < 1e-6, link


@pytest.mark.parametrize("side", SIDES)
def test_mjcf_body_fk_matches_numpy(side):
    model = LeapHandModel(side)
    mj = mujoco.MjModel.from_xml_string(model.mjcf_model("h_"))
    data = mujoco.MjData(mj)
    qadr = [mj.jnt_qposadr[mj.joint("h_" + n).id] for n in JOINT_NAMES]
    mounts = model.pad_mounts()
    q = random_q(model, 64, seed=3)
    fk = model.forward_kinematics(q)
    for k in range(len(q)):
        data.qpos[qadr] = q[k]
        mujoco.mj_kinematics(mj, data)
        for finger in FINGERS:
            tip = data.site("h_" + FINGERTIP_LINKS[finger]).xpos
            assert np.abs(tip - fk[FINGERTIP_LINKS[finger]][k, :3, 3]).max() < TOL_M
        for pad in PAD_NAMES:
            link, T = mounts[pad]
            expected = fk[link][k] @ T
            site = data.site("h_" + pad)
            assert np.abs(site.xpos - expected[:3, 3]).max() < TOL_M
            assert np.abs(site.xmat.reshape(3, 3) - expected[:3, :3]).max() < 1e-6
    # the hand's mass is the published link masses
    assert mj.body_subtreemass[mj.body("h_base").id] == pytest.approx(0.746 if side == "right" else 0.744, abs=1e-3)


@pytest.mark.parametrize("side", SIDES)
def test_urdf_loads_in_rerun(tmp_path, side):
    rerun_urdf = pytest.importorskip("rerun.urdf")
    model = LeapHandModel(side)
    path = tmp_path / f"leap_{side}.urdf"
    path.write_text(model.urdf_xml())
    tree = rerun_urdf.UrdfTree.from_file_path(path)
    joints = {j.name: j for j in tree.joints()}
    assert set(JOINT_NAMES) <= set(joints)
    for k, name in enumerate(JOINT_NAMES):
        assert joints[name].limit_lower == pytest.approx(model.lower[k])
        assert joints[name].limit_upper == pytest.approx(model.upper[k])
    assert tree.root_link().name == "base"
    assert len(tree.get_visual_geometry_paths("fingertip")) == len(model.link("fingertip").boxes) + 1  # + pad


def test_motor_mapping_round_trip():
    model = LeapHandModel()
    q = random_q(model, 10, seed=4)
    motors = model.motor_from_joint(q)
    assert np.allclose(motors, q + np.pi)  # "3.14 rad = flat"
    assert np.allclose(model.joint_from_motor(motors), q)
    with pytest.raises(ValueError, match="16"):
        model.motor_from_joint(np.zeros(15))


def test_clamp_and_batched_fk_shapes():
    model = LeapHandModel()
    q = np.full((2, 3, 16), 10.0)
    assert np.allclose(model.clamp(q), np.broadcast_to(model.upper, q.shape))
    fk = model.forward_kinematics(model.clamp(q))
    assert fk["thumb_tip_head"].shape == (2, 3, 4, 4)
    assert model.fingertip_positions(np.zeros(16)).shape == (4, 3)


def test_model_hash_is_stable_and_side_specific():
    right, left = LeapHandModel("right"), LeapHandModel("left")
    assert right.model_hash() == LeapHandModel("right").model_hash()
    assert right.model_hash() != left.model_hash()
    assert len(right.model_hash()) == 64


@pytest.mark.parametrize("side", SIDES)
def test_pad_frames_face_the_palm(side):
    model = LeapHandModel(side)
    mounts = model.pad_mounts()
    assert tuple(mounts) == PAD_NAMES
    fk = model.forward_kinematics(np.zeros(16))
    palm_normal = np.array([1.0, 0.0, 0.0])  # fingers flex towards +x of the base frame
    for pad, (link, T) in mounts.items():
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        pose = fk[link] @ T
        finger = pad.split("_")[0]
        tip = fk[FINGERTIP_LINKS[finger]][:3, 3]
        # y points towards the fingertip
        assert (tip - pose[:3, 3]) @ pose[:3, 1] > 0, pad
        if finger != "thumb":  # flat hand: finger pads face the palm side
            assert pose[:3, 2] @ palm_normal == pytest.approx(1.0), pad
