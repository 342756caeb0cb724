"""The AdapTac dataset: clouds, tactile features, forces, normalisation, augmentation, cache and samples, on real
sim-rig episodes (recorded once per module with `adaptac-collect record --rig sim`)."""

from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path

import numpy as np
import pytest
from episode_factory import record_sim_episodes
import torch

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.writer import EpisodeWriter
from retarget.tactile_layout import NUM_PADS, PAD_NAMES, TAXELS_PER_PAD
from policy.data import DatasetError, EpisodeDataError, PolicyDataset, collate, extract, resolve_episodes
from policy.data import augment as aug
from policy.data.cache import ArrayFile, write_arrays
from policy.data.cloud import PinholeCamera, cloud_from_rgbd, depth_to_points, voxelize
from policy.data.forces import clean_tactile, net_force, pad_forces, scale_net_force
from policy.data.normalize import ActionNormalizer
from policy.data.poses import action_poses, actions_to_base, rotation_from_6d
from policy.data.tactile_features import (
    canonical_taxel_positions,
    pad_poses_in_camera,
    tactile_features,
    taxel_edge_index,
)
from policy.data_config import AugmentationConfig, DataConfig, NormalizationConfig
from retarget.hand_model import LeapHandModel

SIM = DataConfig().with_workspace("sim")
EPISODE_SECONDS = 4


def rot(axis: str, degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> list[Path]:
    """Two real sim-rig episodes (scripted grasp), recorded in parallel."""
    return record_sim_episodes(tmp_path_factory.mktemp("episodes"), [f"sim_{k}" for k in range(2)], EPISODE_SECONDS)


def copy_episode(src: Path, dst: Path, drop=(), edit=None) -> Path:
    """A copy of an episode without some topics and/or with messages edited (a new episode id)."""
    with Episode(src) as ep:
        info = dataclasses.replace(ep.info, episode_id=str(uuid.uuid4()))
        writer = EpisodeWriter(dst, info, ep.calibration, ep.metadata.get(schema.METADATA_ROBOT), ep.hand_model_urdf)
        for sample in ep.messages():
            if sample.topic in drop:
                continue
            message = edit(sample.topic, sample.message) if edit else sample.message
            writer.write(sample.topic, message, sample.log_time_ns, sample.publish_time_ns)
        writer.close()
    return dst


# ---- net force -----------------------------------------------------------------------------------------------------
def test_net_force_against_hand_computed_cases():
    forces = np.zeros((NUM_PADS, TAXELS_PER_PAD, 3), np.float32)
    rotations = np.tile(np.eye(3), (NUM_PADS, 1, 1))
    index_tip, middle_pulp = PAD_NAMES.index("index_tip"), PAD_NAMES.index("middle_pulp")
    forces[index_tip, 0] = (1.0, 2.0, 3.0)  # shear (1, 2), 3 N pressing in
    forces[index_tip, 4] = (0.5, 0.0, 1.0)
    rotations[index_tip] = rot("z", 90)  # pad x -> camera y, pad y -> camera -x
    forces[middle_pulp, 7] = (0.0, 0.0, 2.0)
    rotations[middle_pulp] = rot("x", 180)  # pad normal points along camera -z
    # index tip: local (1.5, 2, -4) (pressing in = along -z) -> Rz90 -> (-2, 1.5, -4); middle pulp: (0, 0, -2) ->
    # Rx180 -> (0, 0, 2). Sum (-2, 1.5, -2).
    expected = np.array([-2.0, 1.5, -2.0])
    assert np.allclose(net_force(rotations, forces), expected)
    per_taxel = sum(rotations[p] @ (forces[p, k] * np.array([1, 1, -1])) for p in range(8) for k in range(15))
    assert np.allclose(per_taxel, expected)
    assert np.allclose(pad_forces(rotations, forces)[index_tip], (-2.0, 1.5, -4.0))
    assert np.allclose(scale_net_force(net_force(rotations, forces), 5.0), expected / 5)
    # batched over frames, and invalid pads contribute nothing
    valid = np.ones(NUM_PADS, bool)
    valid[index_tip] = False
    nan_forces = forces.copy()
    nan_forces[middle_pulp, 3, 1] = np.nan  # a NaN the driver did not flag
    cleaned, flags = clean_tactile(nan_forces, valid)
    assert not flags[index_tip] and not flags[middle_pulp] and flags.sum() == 6
    assert np.isfinite(cleaned).all() and not cleaned[[index_tip, middle_pulp]].any()
    both = net_force(np.stack([rotations, rotations]), np.stack([forces, cleaned]))
    assert np.allclose(both, [expected, [0, 0, 0]])


def test_pad_poses_and_net_force_match_the_simulator():
    """FK of the recorded joint state + TCP pose puts each pad where MuJoCo has it, and the net force from the taxel
    readings equals the simulator's total contact force on the pads."""
    from adaptac_collect.sim import ScriptedOperator, SimRig, SimRigConfig

    cfg = SimRigConfig(camera_enabled=False)
    rig = SimRig(cfg)
    operator = ScriptedOperator(cfg)
    t, dt = 0.0, 0.02
    while operator.phase(t)[0] != "lift":
        pose, q = operator.target(t)
        rig.arm.command_tcp(pose)
        rig.hand.command(q)
        rig.advance(dt)
        t += dt
    rig.advance(0.3)
    hand_q = rig.data.qpos[rig.index.hand_qpos].copy()
    base_from_camera = rig.camera.extrinsics_base_from_camera
    pads = pad_poses_in_camera(LeapHandModel(cfg.hand_side), hand_q[None], rig.hand_base_pose_matrix()[None],
                               np.linalg.inv(base_from_camera))[0]
    world = base_from_camera @ pads  # the sim's world frame is the base frame
    R_sim, p_sim = rig.pad_frames_world()
    assert np.abs(world[:, :3, 3] - p_sim).max() < 1e-4
    assert np.abs(world[:, :3, :3] - R_sim).max() < 1e-4
    taxels = rig.measure_taxels()
    total = sum(rig.contact_force_on_pad(name) for name in PAD_NAMES)
    assert np.linalg.norm(total) > 0.3 and sum(np.linalg.norm(rig.contact_force_on_pad(n)) for n in PAD_NAMES) > 2
    ours_camera = net_force(pads[:, :3, :3], taxels)
    assert np.allclose(base_from_camera[:3, :3] @ ours_camera, total, atol=2e-3)


# ---- point cloud ---------------------------------------------------------------------------------------------------
def test_back_projection_of_a_flat_depth_plane():
    camera = PinholeCamera(width=64, height=48, fx=50.0, fy=55.0, cx=31.5, cy=23.5, depth_scale_m=0.001)
    depth = np.full((48, 64), 1000, np.uint16)  # a wall 1 m in front of the camera
    depth[0, 0] = 0  # no return
    points, index = depth_to_points(depth, camera)
    assert len(points) == 64 * 48 - 1 and np.allclose(points[:, 2], 1.0)
    v, u = np.divmod(index, 64)
    assert np.allclose(points[:, 0], (u - 31.5) / 50.0) and np.allclose(points[:, 1], (v - 23.5) / 55.0)
    assert np.allclose(points[index == 64 * 24 + 32], [[0.5 / 50, 0.5 / 55, 1.0]])
    # cropping keeps exactly the pixels whose back-projection is inside the box
    lo, hi = (-0.1, -0.05, 0.9), (0.2, 0.3, 1.1)
    cropped, _ = depth_to_points(depth, camera, lo, hi)
    inside = (points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0]) & (points[:, 1] >= lo[1]) & (points[:, 1] <= hi[1])
    assert len(cropped) == inside.sum() > 0
    assert len(depth_to_points(depth, camera, (-1, -1, 1.2), (1, 1, 2))[0]) == 0  # the wall is nearer than the box
    with pytest.raises(ValueError, match="calibration says 64x48"):
        depth_to_points(np.zeros((10, 10), np.uint16), camera)


def test_voxelisation_counts_means_and_order():
    vs = 0.005
    points = np.array([[0.001, 0.001, 0.001], [0.004, 0.002, 0.003], [0.0049, 0.0001, 0.0001],  # one voxel
                       [-0.001, 0.001, 0.001],  # floor: its own voxel at x = -1 (RISE's trunc would merge it)
                       [0.012, -0.007, 1.0]], np.float32)
    colors = np.array([[0, 0, 0], [30, 60, 90], [60, 120, 180], [255, 255, 255], [10, 20, 30]], np.float32)
    coords, xyz, rgb, counts = voxelize(points, colors, vs)
    assert coords.tolist() == [[-1, 0, 0], [0, 0, 0], [2, -2, 200]]  # sorted (x, y, z)
    assert counts.tolist() == [1, 3, 1]
    assert np.allclose(xyz[1], points[:3].mean(0)) and np.allclose(rgb[1], [30, 60, 90])
    assert (np.floor(xyz / vs).astype(int) == coords).all()  # a voxel's mean point lies in the voxel
    # a dense random cloud: as many voxels as distinct floor cells, counts summing to the points
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.1, 0.1, size=(20000, 3)).astype(np.float32)
    coords, xyz, _, counts = voxelize(cloud, None, vs)
    cells = {tuple(c) for c in np.floor(cloud / vs).astype(int)}
    assert len(coords) == len(cells) and counts.sum() == len(cloud)
    assert len(np.unique(coords, axis=0)) == len(coords)
    keys = [tuple(c) for c in coords]
    assert keys == sorted(keys)
    # more points than the packed sort can index (a 720p frame): the argsort path gives the same voxels
    big = rng.uniform(-0.2, 0.2, size=(300_000, 3)).astype(np.float32)
    coords, xyz, _, counts = voxelize(big, None, vs)
    cells, inverse, cell_counts = np.unique(np.floor(big / vs).astype(int), axis=0, return_inverse=True,
                                            return_counts=True)
    assert np.array_equal(coords, cells) and np.array_equal(counts, cell_counts)
    assert np.allclose(xyz[:, 0], np.bincount(inverse.ravel(), weights=big[:, 0]) / cell_counts, atol=1e-6)
    with pytest.raises(ValueError, match="non-finite"):
        voxelize(np.array([[np.nan, 0, 0]], np.float32), None, vs)


def test_rgbd_frame_to_voxels_on_a_plane():
    camera = PinholeCamera(width=80, height=60, fx=40.0, fy=40.0, cx=39.5, cy=29.5, depth_scale_m=0.001)
    depth = np.full((60, 80), 1002, np.uint16)  # z = 1.002 m: every voxel has z index 200
    color = np.zeros((60, 80, 3), np.uint8)
    color[:, :40] = (255, 0, 0)
    cloud = cloud_from_rgbd(depth, color, camera, (-2, -2, 0.5), (2, 2, 1.5), 0.005)
    assert (cloud.coords[:, 2] == 200).all()
    # x spans (u - 39.5) / 40 * 1.002 for u in 0..79: count the distinct cells per axis independently
    xs = np.unique(np.floor((np.arange(80) - 39.5) / 40 * 1.002 / 0.005))
    ys = np.unique(np.floor((np.arange(60) - 29.5) / 40 * 1.002 / 0.005))
    assert len(cloud) == len(xs) * len(ys)
    left = cloud.xyz[:, 0] < -0.01
    assert (cloud.rgb[left] == (255, 0, 0)).all() and (cloud.rgb[cloud.xyz[:, 0] > 0.01] == 0).all()


# ---- tactile features and graph ------------------------------------------------------------------------------------
def test_tactile_features_layout():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    poses = np.tile(np.eye(4), (2, NUM_PADS, 1, 1))
    poses[..., :3, :3] = Rotation.random(2 * NUM_PADS, random_state=2).as_matrix().reshape(2, NUM_PADS, 3, 3)
    poses[..., :3, 3] = rng.uniform(-0.5, 1.0, size=(2, NUM_PADS, 3))
    readings = rng.uniform(-5, 20, size=(2, NUM_PADS, TAXELS_PER_PAD, 3)).astype(np.float32)
    features = tactile_features(poses, readings)
    assert features.shape == (2, 120, 12) and features.dtype == np.float32
    by_pad = features.reshape(2, NUM_PADS, TAXELS_PER_PAD, 12)
    assert np.allclose(by_pad[..., 0:3], poses[..., None, :3, 3], atol=1e-6)
    euler = by_pad[..., 0, 3:6].reshape(-1, 3) * np.pi
    assert np.allclose(Rotation.from_euler("xyz", euler).as_matrix(), poses[..., :3, :3].reshape(-1, 3, 3), atol=1e-5)
    assert np.abs(by_pad[..., 3:6]).max() <= 1.0
    canonical = canonical_taxel_positions()
    assert np.allclose(by_pad[..., 6:9], canonical, atol=1e-6)  # the same for every pad and frame
    assert np.isclose(np.linalg.norm(canonical.max(0) - canonical.min(0)), 2.0) and np.allclose(canonical.mean(0), 0)
    assert np.allclose(by_pad[..., 9:12], readings / 50.0)
    with pytest.raises(ValueError, match="expected pad poses"):
        tactile_features(poses[0], readings)


def test_pad_orientations_are_scipys_euler_angles_including_gimbal_lock():
    """The closed form of the pad orientation feature is scipy's as_euler("xyz") / pi, gimbal lock included (the
    pads' frames can sit there), and other conventions still go through scipy."""
    import warnings

    from scipy.spatial.transform import Rotation

    from policy.data.tactile_features import pad_orientation_features

    random = Rotation.random(5000, random_state=3)
    locked = Rotation.from_euler("xyz", [[a, b, c] for a in (-2.5, 0.3, 3.0) for b in (np.pi / 2, -np.pi / 2)
                                         for c in (-1.0, 0.0, 2.2)])
    for rotations in (random, locked):
        matrices = rotations.as_matrix()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Gimbal lock detected")
            expected = rotations.as_euler("xyz") / np.pi if rotations is random else \
                Rotation.from_matrix(matrices).as_euler("xyz") / np.pi
            expected_zyx = Rotation.from_matrix(matrices).as_euler("zyx") / np.pi
        np.testing.assert_allclose(pad_orientation_features(matrices), expected, atol=1e-12)
        np.testing.assert_allclose(pad_orientation_features(matrices, "zyx"), expected_zyx, atol=1e-12)
    assert pad_orientation_features(locked.as_matrix().reshape(3, 6, 3, 3)).shape == (3, 6, 3)


def test_taxel_graph_edges():
    undirected = taxel_edge_index(directed=False, self_loops=False)
    assert undirected.shape == (2, 8 * 22)
    assert len({tuple(sorted(e)) for e in undirected.T}) == 176
    directed = taxel_edge_index()  # the reference's "four" set: both directions + self-loops
    assert directed.shape == (2, 2 * 176 + 120)
    pairs = {tuple(e) for e in directed.T}
    assert all((b, a) in pairs for a, b in pairs) and all((k, k) in pairs for k in range(120))
    assert all(a // 15 == b // 15 for a, b in pairs)  # no edge leaves its pad
    for a, b in undirected.T:  # 4-neighbours on the 3-column grid: one step along a row or a column
        (ra, ca), (rb, cb) = divmod(a % 15, 3), divmod(b % 15, 3)
        assert abs(ra - rb) + abs(ca - cb) == 1
    from policy.models.tactile import tactile_edge_index

    assert {tuple(e) for e in tactile_edge_index().numpy().T} == pairs  # the model's graph is the same


# ---- normalisation -------------------------------------------------------------------------------------------------
def test_normalise_denormalise_round_trip(tmp_path):
    model = LeapHandModel("right")
    config = DataConfig(normalization=NormalizationConfig("workspace")).with_workspace("sim")
    normalizer = ActionNormalizer.from_config(config, model.lower, model.upper)
    lo, hi = config.translation_bounds_m
    assert np.allclose(lo, np.array(config.workspace_min_m) - 0.05)
    corner_low = np.concatenate([lo, [1, 0, 0, 0, 1, 0], model.lower])
    corner_high = np.concatenate([hi, [0.6, 0.8, 0, -0.8, 0.6, 0], model.upper])
    out = normalizer.normalize(np.stack([corner_low, corner_high]))
    assert np.allclose(out[0, :3], -1) and np.allclose(out[1, :3], 1)
    assert np.allclose(out[0, 9:], -1) and np.allclose(out[1, 9:], 1)
    assert np.allclose(out[:, 3:9], [corner_low[3:9], corner_high[3:9]])  # rot6d raw
    rng = np.random.default_rng(3)
    actions = rng.uniform(-2, 2, size=(7, 20, 25))
    assert np.allclose(normalizer.denormalize(normalizer.normalize(actions)), actions)
    as_torch = torch.tensor(actions, dtype=torch.float64)
    assert torch.allclose(normalizer.denormalize(normalizer.normalize(as_torch)), as_torch)
    assert np.allclose(normalizer.normalize(as_torch).numpy(), normalizer.normalize(actions))
    # dataset statistics, including a constant dimension (centred, not divided by zero)
    stats_min, stats_max = actions.reshape(-1, 25).min(0), actions.reshape(-1, 25).max(0)
    stats_max[12] = stats_min[12]
    dataset_cfg = dataclasses.replace(config, normalization=NormalizationConfig("dataset", joint_bounds="dataset"))
    fitted = ActionNormalizer.from_config(dataset_cfg, model.lower, model.upper, stats_min, stats_max)
    clipped = np.clip(actions, stats_min, stats_max)
    mapped = fitted.normalize(clipped)
    scaled = np.r_[0:3, 9:25]  # rot6d stays raw in every mode
    assert mapped[..., scaled].min() >= -1 - 1e-9 and mapped[..., scaled].max() <= 1 + 1e-9
    assert np.allclose(mapped[..., 12], 0) and np.allclose(mapped[..., 3:9], clipped[..., 3:9])
    assert np.allclose(fitted.denormalize(mapped), clipped)
    with pytest.raises(ValueError, match="needs action_min"):
        ActionNormalizer.from_config(dataset_cfg, model.lower, model.upper)
    restored = ActionNormalizer.load(fitted.save(tmp_path / "norm.json"))
    assert np.allclose(restored.normalize(clipped), mapped)
    assert np.allclose(ActionNormalizer.from_state_dict(normalizer.state_dict()).normalize(actions),
                       normalizer.normalize(actions))


def test_xyz_bounds_come_from_the_data_and_fixed_bounds_warn_when_the_data_leave_them():
    model = LeapHandModel("right")
    low, high = np.full(25, -0.3), np.full(25, 0.3)
    low[:3], high[:3] = (-0.5, -0.4, 0.3), (0.6, 0.2, 1.6)  # z reaches beyond the sim crop (+ 5 cm)
    default = DataConfig().with_workspace("sim")  # translation_bounds: dataset (+ 5 cm margin)
    fitted = ActionNormalizer.from_config(default, model.lower, model.upper, low, high)
    np.testing.assert_allclose(fitted.low[:3], low[:3] - 0.05)
    np.testing.assert_allclose(fitted.high[:3], high[:3] + 0.05)
    extremes = np.stack([np.r_[low[:3], np.zeros(22)], np.r_[high[:3], np.zeros(22)]])
    assert np.abs(fitted.normalize(extremes)[:, :3]).max() < 1.0  # every TCP of the data is reachable
    augmented = dataclasses.replace(default, augmentation=AugmentationConfig(enabled=True))
    widened = ActionNormalizer.from_config(augmented, model.lower, model.upper, low, high)
    np.testing.assert_allclose(widened.low[:3], low[:3] - 0.05 - 0.2)  # + the augmentation's translation
    fixed = dataclasses.replace(default, normalization=NormalizationConfig("workspace"))
    with pytest.warns(UserWarning, match="beyond the fixed normalisation bounds"):
        ActionNormalizer.from_config(fixed, model.lower, model.upper, low, high)
    inside_low, inside_high = np.r_[np.asarray(default.workspace_min_m), low[3:]], \
        np.r_[np.asarray(default.workspace_max_m), high[3:]]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ActionNormalizer.from_config(fixed, model.lower, model.upper, inside_low, inside_high)


def test_force_scale_and_contact_threshold_from_the_data():
    from policy.data.forces import contact_threshold_from_data, force_scale_from_data

    assert force_scale_from_data(20.0) == pytest.approx(22.0) and force_scale_from_data(0.0) == 1.0
    assert force_scale_from_data(20.0, clip_range=2.0) == pytest.approx(11.0)
    rng = np.random.default_rng(0)
    free = np.abs(rng.normal(0.0, 0.4, 400))  # free motion: sensor noise near 0 N
    contact = rng.normal(9.0, 1.0, 150)  # grasping
    threshold = contact_threshold_from_data(np.concatenate([free, contact]))
    assert free.max() < threshold < contact.min()
    assert np.isnan(contact_threshold_from_data(np.zeros(50)))  # no contact: nothing to choose from


# ---- cache file ----------------------------------------------------------------------------------------------------
def test_cache_file_round_trip_and_truncation(tmp_path):
    arrays = {"a": np.arange(10, dtype=np.int64), "b": np.ones((3, 4, 5), np.float32), "empty": np.zeros((0, 3))}
    path = write_arrays(tmp_path / "x.npc", arrays, {"k": [1, 2]})
    f = ArrayFile(path)
    assert f.meta == {"k": [1, 2]} and set(f.keys()) == set(arrays)
    for name, array in arrays.items():
        assert f[name].dtype == array.dtype and np.array_equal(f[name], array)
    data = path.read_bytes()
    (tmp_path / "cut.npc").write_bytes(data[:-8])
    from policy.data.cache import CacheFileError

    with pytest.raises(CacheFileError, match="truncated"):
        ArrayFile(tmp_path / "cut.npc")
    (tmp_path / "foreign.npc").write_bytes(b"hello world, not a cache")
    with pytest.raises(CacheFileError, match="not an adaptac cache"):
        ArrayFile(tmp_path / "foreign.npc")


# ---- dataset over real episodes ------------------------------------------------------------------------------------
def test_dataset_over_two_sim_episodes(episodes, tmp_path):
    from policy.config import policy_config
    from policy.models.policy import AdapTacPolicy

    dataset = PolicyDataset(episodes, tmp_path / "cache", SIM)
    assert len(dataset.report.built) == 2
    per_episode = len(dataset) / 2
    assert EPISODE_SECONDS * 5 - 3 <= per_episode <= EPISODE_SECONDS * 5  # 5 Hz, less the first and last frames
    assert {int(e) for e, _ in dataset._index} == {0, 1}
    sample = dataset[len(dataset) // 2]
    n = len(sample["cloud_coords"])
    assert n > 1000 and sample["cloud_coords"].shape == (n, 3) and sample["cloud_coords"].dtype == np.int32
    assert sample["cloud_feats"].shape == (n, 3) and sample["cloud_feats"].dtype == np.float32
    assert (np.floor(sample["cloud_feats"] / SIM.voxel_size_m) == sample["cloud_coords"]).all()
    lo, hi = np.array(SIM.workspace_min_m), np.array(SIM.workspace_max_m)
    tolerance = SIM.voxel_size_m / 256  # the cache stores each voxel's mean point to 1/256 of a voxel
    assert (sample["cloud_feats"] >= lo - tolerance).all() and (sample["cloud_feats"] <= hi + tolerance).all()
    assert sample["tactile"].shape == (120, 12) and sample["pad_valid"].all()
    assert sample["obs_net_force"].shape == (3,) and sample["future_net_force"].shape == (10, 3)
    assert sample["action"].shape == (20, 25) and sample["action_is_pad"].shape == (20,)
    # the TCP (first action) is where the hand is in the cloud: some cloud points lie within 10 cm of it
    tcp = dataset.normalizer.denormalize(sample["action"].astype(np.float64))[0, :3]
    assert np.linalg.norm(sample["cloud_feats"] - tcp, axis=1).min() < 0.1
    # actions: camera frame in the cache, back to the base frame they were commanded in
    f = dataset._file(0)
    with Episode(episodes[0]) as ep:
        base_from_camera = np.array(ep.calibration["camera/main"]["base_from_camera"])
        commanded = ep.aligned(5.0, [schema.TOPIC_ACTION])
    t = 8
    recorded = np.array(commanded[t].messages[schema.TOPIC_ACTION].message.values)
    # the cached cloud of a frame is the one computed straight from its depth image (to 1/256 voxel)
    with Episode(episodes[0]) as ep:
        frame = ep.aligned(5.0, ["/camera/main/depth", "/camera/main/color"])[t]
        direct = cloud_from_rgbd(codec.decode_depth(frame.messages["/camera/main/depth"].message),
                                 codec.decode_color(frame.messages["/camera/main/color"].message),
                                 PinholeCamera.from_calibration(ep.calibration["camera/main"]),
                                 SIM.workspace_min_m, SIM.workspace_max_m, SIM.voxel_size_m)
    (i,) = [k for k in range(len(dataset)) if tuple(dataset._index[k]) == (0, t)]
    cached = dataset[i]
    assert np.array_equal(cached["cloud_coords"], direct.coords)
    assert np.abs(cached["cloud_feats"] - direct.xyz).max() <= SIM.voxel_size_m / 256
    assert np.allclose(actions_to_base(f["action"][t].astype(np.float64), base_from_camera), recorded, atol=1e-5)
    assert np.allclose(rotation_from_6d(f["action"][t, 3:9]), action_poses(f["action"][t])[:3, :3])
    # the grasp shows up as force: the hand lifts the cylinder, so some frames carry a net force
    assert max(np.linalg.norm(dataset[i]["obs_net_force"]) for i in range(len(dataset))) > 0.3
    # batches through a 2-worker DataLoader, and the tiny AdapTac model trains on them
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, shuffle=True, num_workers=2, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["cloud_coords"].shape[1] == 4 and batch["cloud_coords"].dtype == torch.int32
    assert set(batch["cloud_coords"][:, 0].tolist()) == {0, 1, 2, 3}
    assert batch["cloud_feats"].shape == (batch["cloud_coords"].shape[0], 3)
    assert batch["tactile"].shape == (4, 120, 12) and batch["action"].shape == (4, 20, 25)
    tiny = policy_config("ours", size="tiny")
    small = PolicyDataset(episodes, tmp_path / "cache", DataConfig.matching(tiny).with_workspace("sim"))
    assert not small.report.built  # horizons act at load time: same cache
    samples = [small[i] for i in range(3)]
    batch = collate(samples)  # each sample's rows in order, behind its batch column; the rest stacked
    expected = np.concatenate([np.column_stack([np.full(len(x["cloud_coords"]), k), x["cloud_coords"]])
                               for k, x in enumerate(samples)])
    np.testing.assert_array_equal(batch["cloud_coords"].numpy(), expected)
    np.testing.assert_array_equal(batch["cloud_feats"].numpy(), np.concatenate([x["cloud_feats"] for x in samples]))
    np.testing.assert_array_equal(batch["tactile"].numpy(), np.stack([x["tactile"] for x in samples]))
    loss, metrics = AdapTacPolicy(tiny).compute_loss(batch)
    assert torch.isfinite(loss) and "force_loss" in metrics


def test_cache_is_reused_and_invalidated_by_config(episodes, tmp_path):
    cache = tmp_path / "cache"
    before = extract.DEPTH_FRAMES_DECODED
    first = PolicyDataset(episodes[:1], cache, SIM)
    decoded = extract.DEPTH_FRAMES_DECODED - before
    assert decoded >= len(first) and first.report.built == [episodes[0]]
    second = PolicyDataset(episodes[:1], cache, SIM)
    assert extract.DEPTH_FRAMES_DECODED - before == decoded  # no depth decoded the second time
    assert second.report.reused == [episodes[0]] and not second.report.built
    for key in ("cloud_coords", "tactile", "action"):
        assert np.array_equal(first[3][key], second[3][key])
    # load-time settings keep the cache; anything computed into it rebuilds
    PolicyDataset(episodes[:1], cache, dataclasses.replace(SIM, action_horizon=8, future_force_horizon=2))
    assert extract.DEPTH_FRAMES_DECODED - before == decoded
    coarse = PolicyDataset(episodes[:1], cache, dataclasses.replace(SIM, voxel_size_m=0.01))
    assert coarse.report.built == [episodes[0]] and extract.DEPTH_FRAMES_DECODED - before == 2 * decoded
    assert len(coarse[3]["cloud_coords"]) < len(first[3]["cloud_coords"])
    assert len(list(cache.glob("*.npc"))) == 2
    # a damaged cache file is rebuilt, not trusted
    reference = first[3]["tactile"]
    victim = second.episodes[0].cache_file
    damaged = victim.read_bytes()[:1000]
    victim.unlink()  # a new inode: open datasets keep their (intact) mapping, as with every atomic rebuild
    victim.write_bytes(damaged)
    again = PolicyDataset(episodes[:1], cache, SIM)
    assert again.report.built == [episodes[0]] and np.array_equal(again[3]["tactile"], reference)


def test_trims_are_honoured(episodes, tmp_path):
    cache = tmp_path / "cache"
    full = PolicyDataset(episodes[:1], cache, SIM)
    trimmed = PolicyDataset([(episodes[0], (1.0, 2.6))], cache, SIM)
    assert trimmed.report.reused == [episodes[0]]  # a trim never rebuilds the cache
    with Episode(episodes[0], trim_s=(1.0, 2.6)) as ep:
        start, end = ep.window_ns
    times = [trimmed.sample_time_ns(i) for i in range(len(trimmed))]
    assert all(start <= t < end for t in times)
    assert len(trimmed) == 8 < len(full)  # frames at 1.0, 1.2, .. 2.4 s; 2.6 s is the last (no future)
    last = trimmed[len(trimmed) - 1]
    assert not last["action_is_pad"][0] and last["action_is_pad"][1:].all()  # chunks stop at the trim's end
    final = trimmed._file(0)["action"][trimmed._last[0]]
    assert np.allclose(trimmed.normalizer.denormalize(last["action"][1:].astype(np.float64)), final, atol=1e-6)
    assert last["future_net_force_is_pad"][1:].all()
    open_ended = PolicyDataset([(episodes[0], (None, 1.0))], cache, SIM)
    assert all(open_ended.sample_time_ns(i) < start for i in range(len(open_ended)))


# ---- augmentation --------------------------------------------------------------------------------------------------
def test_augmentation_moves_cloud_tcp_pads_and_forces_together(episodes, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    config = dataclasses.replace(SIM, augmentation=AugmentationConfig(enabled=True))
    plain = PolicyDataset(episodes[:1], cache, config, train=False)  # train=False: no augmentation
    augmented = PolicyDataset(episodes[:1], cache, config, normalizer=plain.normalizer, seed=0)
    i = int(np.argmax([np.linalg.norm(plain[k]["obs_net_force"]) for k in range(len(plain))]))  # in contact
    drawn = []
    real = aug.sample_transform
    monkeypatch.setattr(aug, "sample_transform", lambda *a, **k: drawn.append(real(*a, **k)) or drawn[-1])
    s0, s1 = plain[i], augmented[i]
    (A,) = drawn
    R = A[:3, :3]
    assert not np.allclose(A, np.eye(4))
    vs = SIM.voxel_size_m
    # TCP of every action moves with the cloud
    a0 = plain.normalizer.denormalize(s0["action"].astype(np.float64))
    a1 = plain.normalizer.denormalize(s1["action"].astype(np.float64))
    assert np.allclose(a1[:, :3], a0[:, :3] @ R.T + A[:3, 3], atol=1e-4)
    assert np.allclose(action_poses(a1)[:, :3, :3], R @ action_poses(a0)[:, :3, :3], atol=1e-4)
    assert np.allclose(a1[:, 9:], a0[:, 9:], atol=1e-5)  # joints untouched
    # ... so the TCP keeps its place among the cloud's points (to within the re-voxelisation of one voxel)
    cloud0, cloud1 = s0["cloud_feats"], s1["cloud_feats"]
    for tcp0, tcp1 in zip(a0[::5, :3], a1[::5, :3]):
        d0 = np.linalg.norm(cloud0 - tcp0, axis=1)
        d1 = np.linalg.norm(cloud1 - tcp1, axis=1)
        assert abs(d0.min() - d1.min()) < vs * np.sqrt(3)
        near0 = cloud0[np.argsort(d0)[:20]] - tcp0
        near1 = cloud1[np.argsort(d1)[:20]] - tcp1
        assert np.abs(near0.mean(0) @ R.T - near1.mean(0)).max() < vs * np.sqrt(3)
    assert (np.floor(cloud1 / vs) == s1["cloud_coords"]).all()
    assert len(np.unique(s1["cloud_coords"], axis=0)) == len(s1["cloud_coords"])  # merged, no duplicates
    # forces rotate with the scene; pad poses follow; local readings and the canonical layout do not change
    assert np.linalg.norm(s0["obs_net_force"]) > 0.1
    assert np.allclose(s1["obs_net_force"], R @ s0["obs_net_force"], atol=1e-5)
    assert np.allclose(s1["future_net_force"], s0["future_net_force"] @ R.T, atol=1e-5)
    t0, t1 = s0["tactile"].reshape(8, 15, 12), s1["tactile"].reshape(8, 15, 12)
    assert np.allclose(t1[..., 0:3], t0[..., 0:3] @ R.T + A[:3, 3], atol=1e-5)
    from scipy.spatial.transform import Rotation

    r0 = Rotation.from_euler("xyz", t0[:, 0, 3:6] * np.pi).as_matrix()
    r1 = Rotation.from_euler("xyz", t1[:, 0, 3:6] * np.pi).as_matrix()
    assert np.allclose(r1, R @ r0, atol=1e-4)
    assert np.array_equal(t1[..., 6:12], t0[..., 6:12])
    # the net force recomputed from the augmented pad rotations and the readings equals the rotated one
    f = plain._file(0)
    frame = int(s0["frame_index"])
    assert np.allclose(net_force(R @ f["pad_poses"][frame][:, :3, :3], f["taxel_forces"][frame]),
                       s1["obs_net_force"], atol=1e-4)


# ---- episodes and bad input ----------------------------------------------------------------------------------------
def test_missing_topics_name_the_file_and_the_problem(episodes, tmp_path):
    source = episodes[0]
    cases = [("no_depth", ["/camera/main/depth"], "no depth images"),
             ("no_tactile", [schema.TOPIC_TACTILE], "no tactile frames"),
             ("no_action", [schema.TOPIC_ACTION, schema.TOPIC_ARM_COMMAND, schema.TOPIC_HAND_COMMAND],
              "no action messages")]
    for name, drop, message in cases:
        path = copy_episode(source, tmp_path / f"{name}.mcap", drop=drop)
        with pytest.raises(EpisodeDataError, match=message) as info:
            PolicyDataset([path], tmp_path / "cache", SIM)
        assert str(path) in str(info.value)
    # without /action the commands stand in, and give the same actions
    commands = copy_episode(source, tmp_path / "commands.mcap", drop=[schema.TOPIC_ACTION])
    a = PolicyDataset([commands], tmp_path / "cache", SIM)
    b = PolicyDataset([source], tmp_path / "cache", SIM)
    assert a._file(0).meta["action_topics"] == [schema.TOPIC_ARM_COMMAND, schema.TOPIC_HAND_COMMAND]
    assert np.allclose(a._file(0)["action"], b._file(0)["action"], atol=1e-5)


def test_corrupt_episode_raises_or_is_skipped(episodes, tmp_path):
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(episodes[0].read_bytes()[: episodes[0].stat().st_size // 2])
    with pytest.raises(EpisodeDataError, match="truncated") as info:
        PolicyDataset([broken, episodes[1]], tmp_path / "cache", SIM)
    assert str(broken) in str(info.value) and "repair" in str(info.value)
    skip = dataclasses.replace(SIM, on_error="skip")
    with pytest.warns(UserWarning, match="broken.mcap"):
        dataset = PolicyDataset([broken, episodes[1]], tmp_path / "cache", skip)
    assert [e.path for e in dataset.episodes] == [episodes[1]] and dataset.report.skipped[0][0] == broken
    # the same through the parallel build (errors cross the process boundary intact)
    no_tactile = copy_episode(episodes[0], tmp_path / "no_tactile.mcap", drop=[schema.TOPIC_TACTILE])
    with pytest.warns(UserWarning, match="no tactile frames"):
        parallel = PolicyDataset([no_tactile, episodes[0]], tmp_path / "parallel", skip, build_workers=2)
    assert parallel.report.built == [episodes[0]] and parallel.report.skipped[0][0] == no_tactile
    with pytest.warns(UserWarning), pytest.raises(DatasetError, match="no usable episode"):
        PolicyDataset([broken], tmp_path / "cache", skip)


def test_invalid_and_nan_tactile_pads_carry_zero_force(episodes, tmp_path):
    flagged, unflagged = PAD_NAMES.index("thumb_tip"), PAD_NAMES.index("middle_tip")

    def corrupt(topic, message):
        if topic == schema.TOPIC_TACTILE:
            forces = np.array(message.forces, np.float32).reshape(NUM_PADS, TAXELS_PER_PAD, 3)
            forces[flagged] = np.nan
            forces[unflagged, 2, 0] = np.inf  # a bad value the driver did not flag
            del message.forces[:]
            message.forces.extend(forces.ravel().tolist())
            message.valid[flagged] = False
        return message

    path = copy_episode(episodes[0], tmp_path / "nan.mcap", edit=corrupt)
    dataset = PolicyDataset([path], tmp_path / "cache", SIM)
    clean = PolicyDataset(episodes[:1], tmp_path / "cache", SIM)
    f, g = dataset._file(0), clean._file(0)
    for i in range(len(dataset)):
        s = dataset[i]
        assert np.isfinite(s["tactile"]).all() and np.isfinite(s["obs_net_force"]).all()
        assert not s["pad_valid"][flagged] and not s["pad_valid"][unflagged] and s["pad_valid"].sum() == 6
        taxels = s["tactile"].reshape(8, 15, 12)
        assert not taxels[[flagged, unflagged], :, 9:12].any()
        t = int(s["frame_index"])
        keep = np.ones(8, bool)
        keep[[flagged, unflagged]] = False
        rotations = g["pad_poses"][t][:, :3, :3]
        readings = np.where(keep[:, None, None], g["taxel_forces"][t], 0)
        assert np.allclose(s["obs_net_force"], net_force(rotations, readings), atol=1e-4)
    assert f.meta["invalid_pad_frames"] > 0


def test_resolve_episodes_forms(episodes, tmp_path):
    assert resolve_episodes(episodes[0]) == [(episodes[0], None)]
    assert resolve_episodes([(episodes[0], (1, None)), str(episodes[1])]) == [(episodes[0], (1, None)),
                                                                               (episodes[1], None)]
    try:
        import viewer.index  # noqa: F401
    except ImportError:
        with pytest.raises(DatasetError, match="pass an explicit list"):
            resolve_episodes(tmp_path)
    with pytest.raises(DatasetError, match="no episodes"):
        resolve_episodes([])
    with pytest.raises(DatasetError, match="must be \\(start_s, end_s\\)"):
        resolve_episodes([(episodes[0], "1-2")])
    with pytest.raises(EpisodeDataError, match="leaves nothing"):
        PolicyDataset([(episodes[0], (3.0, 1.0))], tmp_path / "cache", SIM)


def test_config_matches_the_policy_contract():
    from policy.config import NUM_TAXELS, TAXEL_FEATURE_CHANNELS, PolicyConfig, policy_config

    policy = PolicyConfig()
    data = DataConfig.matching(policy)
    assert data.net_force_scale_newton == policy.net_force_scale_newton == DataConfig().net_force_scale_newton
    assert (data.action_horizon, data.future_force_horizon) == (policy.action_head.horizon,
                                                                policy.force_head.future_horizon)
    assert (NUM_TAXELS, TAXEL_FEATURE_CHANNELS) == (120, 12)
    assert DataConfig.matching(policy_config("ours", size="tiny")).action_horizon == 8
    assert DataConfig().cache_hash() != dataclasses.replace(DataConfig(), voxel_size_m=0.01).cache_hash()
    assert DataConfig().cache_hash() == dataclasses.replace(DataConfig(), action_horizon=4).cache_hash()
    with pytest.raises(ValueError, match="workspace_min_m"):
        DataConfig(workspace_min_m=(0, 0, 2), workspace_max_m=(1, 1, 1))
    with pytest.raises(ValueError, match="unknown workspace preset"):
        DataConfig().with_workspace("mars")


def test_voxelize_first_keeps_each_voxels_first_point_and_mean_averages():
    rng = np.random.default_rng(4)
    points = rng.uniform(0, 0.1, (400, 3)).astype(np.float32)  # 2 cm voxels: ~125 cells, several points each
    colors = rng.uniform(0, 255, (400, 3)).astype(np.float32)
    coords, xyz, rgb, counts = voxelize(points, colors, 0.02)
    coords_first, xyz_first, rgb_first, counts_first = voxelize(points, colors, 0.02, reduce="first")
    assert np.array_equal(coords, coords_first) and np.array_equal(counts, counts_first) and counts.max() > 1
    cell = np.floor(points / np.float32(0.02)).astype(np.int64)
    for k in range(len(coords)):
        members = np.flatnonzero((cell == coords[k]).all(axis=1))
        np.testing.assert_allclose(xyz[k], points[members].mean(axis=0), rtol=1e-5)
        np.testing.assert_allclose(rgb[k], colors[members].mean(axis=0), rtol=1e-5)
        assert np.array_equal(xyz_first[k], points[members[0]]) and np.array_equal(rgb_first[k], colors[members[0]])
    with pytest.raises(ValueError, match="reduce"):
        voxelize(points, colors, 0.02, reduce="median")


def test_cloud_features_normalise_colour_as_imagenet_does():
    from policy.data.cloud import cloud_features

    rng = np.random.default_rng(5)
    xyz = rng.uniform(-0.5, 0.5, (257, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (257, 3)).astype(np.uint8)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    feats = cloud_features(xyz, rgb, True, mean, std)
    assert feats.shape == (257, 6) and feats.dtype == np.float32 and feats.flags.c_contiguous
    assert np.array_equal(feats[:, :3], xyz)
    np.testing.assert_allclose(feats[:, 3:], (rgb / 255.0 - np.array(mean)) / np.array(std), rtol=1e-5, atol=1e-6)
    # uint8 and float32 colours of the same values give the same features (augmented colours are float32)
    assert np.array_equal(feats, cloud_features(xyz, rgb.astype(np.float32), True, mean, std))
    assert np.array_equal(cloud_features(xyz, None, False, mean, std), xyz)


_PAGE_FAULTS_PER_SAMPLE = """
import resource, sys
import numpy as np
from policy.data.allocator import retain_freed_memory
if sys.argv[1] == "tuned" and not retain_freed_memory():
    print("not-glibc"); raise SystemExit
def sample():  # an augmented sample's pattern: a few sub-MB temporaries alive together, all freed at the end
    temporaries = [np.ones(40_000, np.float64) for _ in range(8)]
    return sum(float(t[::4096].sum()) for t in temporaries)
for _ in range(5):
    sample()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    sample()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50)
"""


class _WorkerProbe(torch.utils.data.Dataset):
    def __len__(self):
        return 1

    def __getitem__(self, i):
        from policy.data.allocator import retain_freed_memory_in_worker

        return retain_freed_memory_in_worker()


def test_dataloader_workers_keep_freed_memory_instead_of_faulting_it_back_in():
    import subprocess
    import sys

    from policy.data.allocator import retain_freed_memory_in_worker

    def faults(mode: str) -> str:
        return subprocess.run([sys.executable, "-c", _PAGE_FAULTS_PER_SAMPLE, mode], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).resolve().parents[1]).stdout.strip()

    tuned = faults("tuned")
    if tuned == "not-glibc":
        pytest.skip("the C library is not glibc: its allocator is left as it is")
    default = float(faults("default"))
    assert default > 100  # glibc hands the freed heap top back and faults it in again every sample
    assert float(tuned) < default / 20
    assert retain_freed_memory_in_worker() is False  # the training process's allocator is not changed
    loader = torch.utils.data.DataLoader(_WorkerProbe(), num_workers=1, batch_size=None)
    assert list(loader) == [True]


def test_colour_jitter_and_point_transform_match_their_plain_formulas_bit_for_bit():
    rng = np.random.default_rng(6)
    rgb = rng.integers(0, 256, (3001, 3)).astype(np.uint8)
    config = AugmentationConfig(enabled=True, color_jitter_probability=1.0, brightness=0.9, contrast=0.9)
    luma = np.array([0.299, 0.587, 0.114], np.float32)
    clipped = set()
    for seed in range(20):  # factors up to 1.9: both ends of the clip are hit
        factors = np.random.default_rng(seed)
        factors.random()
        b, c, s = (factors.uniform(max(0.0, 1 - x), 1 + x) for x in (0.9, 0.9, config.saturation))
        expected = np.clip(rgb.astype(np.float32) * b, 0, 255)  # torchvision's ColorJitter order, pass by pass
        mean_gray = float((expected @ luma).mean())
        expected = np.clip((expected - mean_gray) * c + mean_gray, 0, 255)
        gray = (expected @ luma)[:, None]
        expected = np.clip((expected - gray) * s + gray, 0, 255)
        jittered = aug.jitter_colors(np.random.default_rng(seed), rgb, config)
        assert jittered.dtype == np.float32 and np.array_equal(jittered, expected)
        clipped |= {value for value in (0, 255) if (expected == value).any()}
    assert clipped == {0, 255}
    points = rng.uniform(-1, 1, (3001, 3)).astype(np.float32)
    transform = aug.sample_transform(rng, config)
    expected = points @ transform[:3, :3].astype(np.float32).T + transform[:3, 3].astype(np.float32)
    assert np.array_equal(aug.transform_points(transform, points), expected)
