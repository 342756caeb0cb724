"""The simulated rig, with real MuJoCo physics and EGL rendering."""

import threading
import time

import mujoco
import numpy as np
import pytest

from adaptac_collect.clock import now_ns
from adaptac_collect.devices.base import Arm, Camera, DeviceDisconnected, DeviceTimeout, Hand, TactileSensor
from adaptac_collect.sim import PALM_DOWN_QUAT, ScriptedOperator, SimRig, SimRigConfig
from adaptac_collect.sim.scene import HAND_PREFIX
from retarget.tactile_layout import FINGERS, PAD_NAMES
from retarget.hand_model import FINGERTIP_LINKS, JOINT_NAMES

NO_CAMERA = SimRigConfig(camera_enabled=False)


def drain(read, timeout_s=0.0):
    out = []
    while True:
        try:
            out.append(read(timeout_s))
        except DeviceTimeout:
            return out


def pad_sum_world(rig, taxels, pad):
    """A pad's taxel sum as a world-frame force on the pad (undo the fz >= 0 sign convention)."""
    R, _ = rig.pad_frames_world()
    k = PAD_NAMES.index(pad)
    fx, fy, fz = taxels[k].sum(axis=0)
    return R[k] @ np.array([fx, fy, -fz])


@pytest.mark.parametrize("side", ["right", "left"])
def test_tip_sites_match_hand_model_fk(side):
    rig = SimRig(SimRigConfig(hand_side=side, camera_enabled=False))
    m, d = rig.model, rig.data
    q = np.random.default_rng(5).uniform(rig.hand_model.lower, rig.hand_model.upper, size=(40, 16))
    fk = rig.hand_model.forward_kinematics(q)
    for k in range(len(q)):
        d.qpos[rig.index.hand_qpos] = q[k]
        mujoco.mj_kinematics(m, d)
        base = rig.hand_base_pose_matrix()
        for finger in FINGERS:
            tip_world = base @ fk[FINGERTIP_LINKS[finger]][k]
            assert np.abs(d.site_xpos[rig.index.tip_sites[finger]] - tip_world[:3, 3]).max() < 1e-3
    assert rig.hand.joint_names == JOINT_NAMES


@pytest.mark.parametrize("side", ["right", "left"])
def test_rig_fingertips_match_the_published_urdf(shared_dir, side):
    """The rig's tip sites against FK of ../shared/data/leap_hand/leap_hand_<side>.urdf directly (not via our model)."""
    pk = pytest.importorskip("pytorch_kinematics")
    import torch

    urdf = (shared_dir / "data" / "leap_hand" / f"leap_hand_{side}.urdf").read_bytes()
    chain = pk.build_chain_from_urdf(urdf).to(dtype=torch.float64)
    order = [JOINT_NAMES.index(name) for name in chain.get_joint_parameter_names()]
    rig = SimRig(SimRigConfig(hand_side=side, camera_enabled=False))
    m, d = rig.model, rig.data
    q = np.random.default_rng(11).uniform(rig.hand_model.lower, rig.hand_model.upper, size=(64, 16))
    frames = chain.forward_kinematics(torch.as_tensor(q[:, order]))
    for k in range(len(q)):
        d.qpos[rig.index.hand_qpos] = q[k]
        mujoco.mj_kinematics(m, d)
        base = rig.hand_base_pose_matrix()
        for finger in FINGERS:
            tip_in_base = frames[FINGERTIP_LINKS[finger]].get_matrix()[k].numpy()
            expected = (base @ tip_in_base)[:3, 3]
            assert np.abs(d.site_xpos[rig.index.tip_sites[finger]] - expected).max() < 1e-3, (side, finger, k)


def test_pressing_one_fingertip_on_the_table():
    rig = SimRig(NO_CAMERA)
    # index reaching down with its distal segment about level; the other fingers bent back out of the way
    q = np.zeros(16)
    q[[1, 2, 3]] = 0.30, -0.15, -0.10
    q[[5, 9]] = -0.3
    rig.hand.command(q)
    pose = np.array([0.20, -0.40, 0.15, *PALM_DOWN_QUAT])  # over bare table, away from the objects
    rig.arm.command_tcp(pose)
    rig.advance(1.0)
    while np.linalg.norm(rig.contact_force_on_pad("index_tip")) < 0.3:  # descend at 5 cm/s until touching
        pose[2] -= 0.0005
        assert pose[2] > 0.0, "the index tip never reached the table"
        rig.arm.command_tcp(pose)
        rig.advance(0.01)
    pose[2] -= 0.008  # then press a few millimetres deeper and let it settle
    rig.arm.command_tcp(pose)
    rig.advance(0.5)
    drain(rig.tactile.read)
    rig.advance(0.01)
    frame = drain(rig.tactile.read)[-1]  # the sample published at this very step
    taxels = frame.forces
    assert np.allclose(taxels, rig.measure_taxels())
    contact = rig.contact_force_on_pad("index_tip")
    assert contact[2] > 1.0  # the table pushes the pad up
    summed = pad_sum_world(rig, taxels, "index_tip")
    assert np.linalg.norm(summed - contact) < 0.1 * np.linalg.norm(contact)
    k = PAD_NAMES.index("index_tip")
    normal = taxels[k, :, 2].sum()
    touch = rig.pad_touch_force()  # MuJoCo's own touch sensor on the pad volume: an independent normal force
    assert normal == pytest.approx(touch[k], rel=0.1)
    assert (taxels[..., 2] >= 0).all()
    assert np.count_nonzero(taxels[k, :, 2] > 1e-3) >= 2  # spread over neighbouring taxels
    for other in PAD_NAMES:
        if other != "index_tip":
            assert np.linalg.norm(rig.contact_force_on_pad(other)) < 0.05
            assert np.abs(taxels[PAD_NAMES.index(other)]).sum() < 0.05
    # the arm feels the reaction too: the reported wrench is the contact force on the whole hand, checked against
    # MuJoCo's own per-body external forces (cfrc_ext, computed independently of the rig's contact loop)
    assert drain(rig.arm.read_state)[-1].external_wrench[2] > 0.5 * contact[2]
    import mujoco

    with rig._lock:
        mujoco.mj_rnePostConstraint(rig.model, rig.data)
        on_hand = rig.data.cfrc_ext[np.asarray(rig.index.hand_bodies)][:, 3:].sum(axis=0)
        wrench = rig.external_wrench()
    assert np.allclose(wrench[:3], on_hand, rtol=0.02, atol=0.01), (wrench[:3], on_hand)


def test_camera_frames_and_depth_geometry():
    cfg = SimRigConfig(image_width=320, image_height=240)
    rig = SimRig(cfg)
    rig.advance(0.1)
    frames = drain(rig.camera.read)
    assert len(frames) == 3
    frame = frames[-1]
    assert frame.color.shape == (240, 320, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.uint16
    assert frame.color.std() > 10  # an actual picture, not a blank buffer
    K, T = rig.camera.intrinsics, rig.camera.extrinsics_base_from_camera
    assert (K.width, K.height) == (320, 240)
    assert K.fy == pytest.approx(120 / np.tan(np.radians(cfg.camera_fovy_deg) / 2))
    # cast rays through pixels with MuJoCo's ray caster and compare with the rendered depth
    geom = np.zeros(1, dtype=np.int32)
    checked = 0
    for v in range(20, 240, 37):
        for u in range(15, 320, 41):
            ray_cam = np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0])
            direction = T[:3, :3] @ ray_cam
            dist = mujoco.mj_ray(rig.model, rig.data, T[:3, 3], direction / np.linalg.norm(direction), None, 1, -1,
                                 geom)
            if geom[0] < 0:
                continue
            z_mm = dist / np.linalg.norm(ray_cam) * 1000.0
            if z_mm > cfg.depth_far_m * 1000:
                continue
            # skip pixels on an object silhouette, where a one-pixel offset changes the surface
            patch = frame.depth[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].astype(float)
            if patch.max() - patch.min() > 20:
                continue
            assert frame.depth[v, u] == pytest.approx(z_mm, abs=3.0 + 0.002 * z_mm), (u, v)
            checked += 1
    assert checked > 30
    # pixels that see the table back-project onto the table plane (z = 0) through intrinsics and extrinsics
    table_id = rig.model.geom("table").id
    table_depths = []
    for v in range(120, 240, 12):
        for u in range(0, 320, 16):
            ray_cam = np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0])
            direction = T[:3, :3] @ ray_cam
            mujoco.mj_ray(rig.model, rig.data, T[:3, 3], direction / np.linalg.norm(direction), None, 1, -1, geom)
            if geom[0] != table_id:
                continue
            z = frame.depth[v, u] / 1000.0
            assert abs((T[:3, 3] + direction * z)[2]) < 0.004, (u, v)
            table_depths.append(frame.depth[v, u])
    assert len(table_depths) > 50
    assert 300 < min(table_depths) and max(table_depths) < 2000  # a plausible mm range for a table ~1 m away


@pytest.mark.parametrize("rates", [(500.0, 30.0, 100.0, 100.0), (1000.0, 15.0, 200.0, 250.0)])
def test_lockstep_rates_follow_config(rates):
    physics, camera, tactile, state = rates
    cfg = SimRigConfig(physics_hz=physics, camera_hz=camera, tactile_hz=tactile, state_hz=state, image_width=96,
                       image_height=72, camera_buffer_frames=64, sensor_buffer_samples=512)
    rig = SimRig(cfg)
    rig.advance(1.0)
    frames = drain(rig.camera.read)
    tactile_frames = drain(rig.tactile.read)
    hand_states = drain(rig.hand.read_state)
    arm_states = drain(rig.arm.read_state)
    assert (len(frames), len(tactile_frames), len(hand_states), len(arm_states)) == (camera, tactile, state, state)
    assert [f.frame_index for f in frames] == list(range(len(frames)))
    for samples, rate in ((frames, camera), (tactile_frames, tactile), (hand_states, state), (arm_states, state)):
        stamps = np.array([s.device_time_ns for s in samples])
        assert np.allclose(np.diff(stamps), 1e9 / rate, atol=1e9 / physics)  # on the sim clock, one step of jitter
        assert all(s.host_time_ns == s.device_time_ns for s in samples)  # lockstep: the sim clock is the clock
        assert stamps[-1] == rig.start_ns + rig.sim_time_ns
    assert rig.stats()["mode"] == "lockstep" and rig.stats()["renders_shed"] == 0
    assert rig.camera.dropped == 0


def test_buffers_drop_oldest_and_count():
    rig = SimRig(SimRigConfig(camera_enabled=False, sensor_buffer_samples=10))
    rig.advance(0.5)  # 50 samples into 10 places
    states = drain(rig.hand.read_state)
    assert len(states) == 10 and rig.hand.dropped == 40
    assert states[-1].device_time_ns == rig.start_ns + rig.sim_time_ns  # kept the newest


def test_arm_tracks_commands_within_limits():
    rig = SimRig(NO_CAMERA)
    rig.advance(0.2)
    start = rig.tcp_pose()
    angle = np.radians(20.0)
    turn = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])  # 20 degrees about world z
    target_quat = np.empty(4)
    mujoco.mju_mulQuat(target_quat, turn, np.array(PALM_DOWN_QUAT))
    target = np.concatenate([start[:3] + [0.10, -0.05, -0.05], target_quat])
    rig.arm.command_tcp(target)
    rig.advance(0.1)
    assert np.linalg.norm(rig.tcp_pose()[:3] - start[:3]) < 0.5 * 0.1 + 0.005  # speed limit 0.5 m/s
    rig.advance(1.4)
    state = drain(rig.arm.read_state)[-1]
    assert np.linalg.norm(state.tcp_pose[:3] - target[:3]) < 0.002
    assert abs(state.tcp_pose[3:] @ target_quat) > np.cos(np.radians(1.0) / 2)
    assert state.joint_positions.shape == (7,) and state.external_wrench.shape == (6,)
    assert np.abs(state.external_wrench).max() < 1e-6  # touching nothing
    rig.arm.command_tcp([5.0, 0.0, 0.3, *PALM_DOWN_QUAT])  # far outside the workspace: clamped to its box
    rig.advance(2.5)
    assert rig.tcp_pose()[0] == pytest.approx(rig.config.arm.workspace_max[0], abs=0.003)
    with pytest.raises(ValueError, match="7"):
        rig.arm.command_tcp(np.zeros(6))
    with pytest.raises(ValueError, match="quaternion"):
        rig.arm.command_tcp(np.zeros(7))


def test_hand_holds_pose_against_gravity():
    rig = SimRig(NO_CAMERA)
    q = np.zeros(16)
    q[[1, 5, 9]] = 0.8
    q[[13, 14]] = 0.5
    rig.hand.command(q)
    rig.advance(1.0)
    state = drain(rig.hand.read_state)[-1]
    assert np.abs(state.position - q).max() < 0.05
    assert np.abs(state.velocity).max() < 0.05
    assert np.abs(state.effort).max() <= rig.config.hand.max_torque_nm + 1e-9
    rig.hand.command(np.full(16, 100.0))  # clamped to the joint limits
    rig.advance(0.5)
    assert (rig.data.qpos[rig.index.hand_qpos] <= rig.hand_model.upper + 0.02).all()
    with pytest.raises(ValueError, match="16"):
        rig.hand.command(np.zeros(3))


def test_devices_implement_the_interfaces_and_time_out():
    rig = SimRig(NO_CAMERA)
    assert isinstance(rig.camera, Camera) and isinstance(rig.tactile, TactileSensor)
    assert isinstance(rig.hand, Hand) and isinstance(rig.arm, Arm)
    assert rig.camera.name == "main"
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        rig.tactile.read(0.05)  # lockstep and not advanced: nothing arrives
    assert time.monotonic() - t0 >= 0.04
    rig.close()
    with pytest.raises(DeviceDisconnected):
        rig.hand.read_state(0.0)
    with pytest.raises(DeviceDisconnected):
        rig.advance(0.1)


def test_threaded_mode_delivers_samples_and_close_disconnects():
    cfg = SimRigConfig(image_width=160, image_height=120)
    rig = SimRig(cfg)
    with rig.camera, rig.tactile, rig.hand, rig.arm:  # device start() starts the physics thread
        assert rig.mode == "threaded"
        frame = rig.camera.read(2.0)
        assert frame.color.shape == (120, 160, 3) and frame.depth.shape == (120, 160)
        tactile = rig.tactile.read(1.0)
        state = rig.hand.read_state(1.0)
        assert rig.arm.read_state(1.0).tcp_pose.shape == (7,)
        assert abs(state.host_time_ns - now_ns()) < 0.5e9 and abs(tactile.device_time_ns - now_ns()) < 0.5e9
        rig.hand.command(np.full(16, 0.3))
        time.sleep(0.5)
        drain(rig.hand.read_state)  # reads are first-in first-out: skip to the newest
        assert rig.hand.read_state(1.0).position[1] > 0.1  # the command reached the physics thread
        with pytest.raises(RuntimeError, match="lockstep"):
            rig.advance(0.1)
        assert rig.real_time_factor() <= 1.05  # paced: never ahead of the wall clock (slower is shed, not drift)
        assert rig.thread_error is None
    assert rig.closed  # closing all four devices closed the rig
    for read in (rig.camera.read, rig.tactile.read, rig.hand.read_state, rig.arm.read_state):
        with pytest.raises(DeviceDisconnected):
            read(0.5)


def test_threaded_close_wakes_a_blocked_reader():
    rig = SimRig(NO_CAMERA)
    rig.start()
    drain(rig.hand.read_state)
    outcome = []

    def blocked_read():
        # the running rig keeps publishing hand states until close(): read them until a read blocks and close() ends
        # it (a single read could return a sample published between drain() and close() on a loaded machine)
        try:
            while True:
                rig.hand.read_state(120.0)  # far longer than the test waits: only close() can end it in time
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            outcome.append(exc)

    reader = threading.Thread(target=blocked_read, daemon=True)
    reader.start()
    rig.close()
    reader.join(60.0)
    assert not reader.is_alive() and len(outcome) == 1 and isinstance(outcome[0], DeviceDisconnected)


@pytest.mark.parametrize("side", ["right", "left"])
def test_scripted_operator_grasps_the_object(side):
    cfg = SimRigConfig(hand_side=side, camera_enabled=False)
    rig = SimRig(cfg)
    operator = ScriptedOperator(cfg)
    name = operator.object_name
    z0 = rig.object_pose(name)[2]
    dt, t = 0.02, 0.0
    grasp_force, lifted = 0.0, 0.0
    phases = set()
    while t < operator.config.period_s:
        pose, q = operator.target(t)
        assert pose.shape == (7,) and q.shape == (16,)
        rig.arm.command_tcp(pose)
        rig.hand.command(q)
        rig.advance(dt)
        t += dt
        phase, _ = operator.phase(t)
        phases.add(phase)
        if phase in ("close", "lift"):
            frame = drain(rig.tactile.read)[-1]
            grasp_force = max(grasp_force, float(frame.forces[..., 2].sum()))
        if phase == "lift":
            lifted = max(lifted, rig.object_pose(name)[2] - z0)
    assert phases == {"reach", "descend", "close", "lift", "open", "return"}
    assert grasp_force > 2.0  # the fingers closed on the object
    assert lifted > 0.02  # ... and lifted it
    assert np.linalg.norm(rig.tcp_pose()[:3] - np.array(cfg.arm.home_tcp_pose[:3])) < 0.02  # back home


def test_config_validation_and_from_dict():
    with pytest.raises(ValueError, match="hand_side"):
        SimRigConfig(hand_side="both")
    with pytest.raises(ValueError, match="physics_hz"):
        SimRigConfig(physics_hz=200)
    with pytest.raises(ValueError, match="camera_hz"):
        SimRigConfig(camera_hz=1000)
    cfg = SimRigConfig.from_dict({"image_width": 320, "camera_position": [1.0, 0.0, 0.5],
                                  "objects": [{"name": "box", "shape": "box", "size": [0.02, 0.02, 0.02],
                                               "position": [0.5, 0.0, 0.02]}],
                                  "arm": {"max_linear_speed_mps": 0.2}})
    assert cfg.image_width == 320 and cfg.camera_position == (1.0, 0.0, 0.5)
    assert cfg.objects[0].size == (0.02, 0.02, 0.02) and cfg.arm.max_linear_speed_mps == 0.2
    with pytest.raises(ValueError, match="unknown"):
        SimRigConfig.from_dict({"fps": 30})
    rig = SimRig(cfg)
    assert rig.model.body("box").id > 0
    assert rig.model.geom(f"{HAND_PREFIX}index_tip_pad").id > 0
