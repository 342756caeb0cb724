"""Inference and the closed loop: temporal ensembling, clamps, the policy on live (lockstep) sim devices through the
PolicyController; and, on real sim-rig episodes (slow): live features == dataset features, a tiny AdapTac trained
from the CLI reproduces a training episode, run-policy records /policy/attention, tactile pretraining, torchrun."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from episode_factory import record_sim_episodes
import torch
from test_policy_train import InMemorySamples, tiny_config

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.devices.base import ArmState, CameraIntrinsics, HandState, RGBDFrame, TactileFrame
from adaptac_collect.contract.reader import Episode
from adaptac_collect.session.policy_controller import (
    LatestSamples,
    Observation,
    PolicyController,
    PolicyControllerConfig,
    tap_devices,
)
from adaptac_collect.session.recorder import RigDevices
from adaptac_collect.sim.task_check import LiftCheckConfig
from policy.inference import InferenceConfig, Policy, TemporalEnsembler
from policy.training import Trainer

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny_cpu.yaml"
EPISODE_SECONDS = 6
# Reproduction bound (normalised action space, MSE over every frame of a training episode and its whole chunk): a
# policy that ignored its observations could at best output the dataset's mean chunk; its MSE is the reference.
# Requiring at most half of it means the policy explains at least half of the action variance it can only get
# from what it sees (measured 0.09 and 0.21 of it on two recordings after the tiny config's 1000 steps, EMA weights).
MAX_MSE_FRACTION_OF_CONSTANT_PREDICTOR = 0.5
MAX_MSE = 0.01  # and at most an RMS error of 0.1 (5 % of the [-1, 1] range) per dimension
# The module's fixtures train a tiny policy (1000 steps): minutes on a slow, loaded 2-core machine. A per-test
# budget, not a speed claim: how fast training runs is benchmarks/policy_train.py's business.
pytestmark = pytest.mark.timeout(1500)


def run(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    # One intra-op thread: on a 2-core machine with anything else busy, torch's two spinning OpenMP threads wait on
    # each other at every op (a tiny training step went from 44 ms to ~1 s with one busy core); one thread keeps the
    # fixtures' cost proportional to the machine's speed.
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


# ---- fast: ensembling, clamps, the controller on lockstep devices --------------------------------------------------
def test_temporal_ensemble_weights_overlapping_chunks_oldest_first():
    first, second = np.arange(8.0)[:, None] * np.ones((8, 2)), 100 + np.arange(8.0)[:, None] * np.ones((8, 2))
    act = TemporalEnsembler("act", k=0.5)
    act.add(0, first)
    act.add(4, second)
    w = np.exp(-0.5 * np.arange(2))  # ACT: oldest prediction first, weight exp(-k i)
    assert np.allclose(act.action(5), (w[0] * first[5] + w[1] * second[1]) / w.sum())
    assert np.allclose(act.action(2), first[2])  # only the first chunk covers step 2
    assert np.allclose(act.action(9), second[5])
    new, avg = TemporalEnsembler("new"), TemporalEnsembler("avg")
    for e in (new, avg):
        e.add(0, first)
        e.add(4, second)
    assert np.allclose(new.action(5), second[1]) and np.allclose(avg.action(5), (first[5] + second[1]) / 2)
    act.prune(8)
    with pytest.raises(ValueError, match="no action chunk covers step 12"):
        act.action(12)


@pytest.fixture(scope="module")
def quick_checkpoint(tmp_path_factory) -> Path:
    """A tiny checkpoint (2 steps on in-memory samples): enough to exercise inference, not to behave well."""
    out = tmp_path_factory.mktemp("quick")
    Trainer(tiny_config(out, steps=2), dataset=InMemorySamples(), quiet=True).run()
    return out / "checkpoints" / "last.pt"


def drain(devices: RigDevices) -> None:
    """What the recorder's device loops do: read every pending sample (the taps keep the newest)."""
    reads = [(c, c.read) for c in devices.cameras.values()]
    reads += [(devices.tactile, devices.tactile.read), (devices.hand, devices.hand.read_state),
              (devices.arm, devices.arm.read_state)]
    for device, read in reads:
        while device.pending():
            read(0.0)


def test_policy_controller_drives_lockstep_sim_devices_at_5_hz(quick_checkpoint):
    from adaptac_collect.sim import SimRig, SimRigConfig

    policy = Policy.load(quick_checkpoint, config=InferenceConfig(replan_every=4))
    rig = SimRig(SimRigConfig())
    try:
        latest = LatestSamples()
        devices = tap_devices(RigDevices(cameras={"main": rig.camera}, tactile=rig.tactile, hand=rig.hand,
                                         arm=rig.arm), latest)
        sim_now = lambda: rig.start_ns + rig.sim_time_ns
        controller = PolicyController(policy, latest, devices.cameras["main"], "main",
                                      PolicyControllerConfig(replan_every=4, asynchronous=False), clock=sim_now)
        controller.reset()
        sent = []
        for _ in range(13):  # 2.6 s of 5 Hz ticks, each one control period of sim time apart
            rig.advance(1 / controller.rate_hz)
            drain(devices)
            command = controller.step(sim_now())
            assert command is not None and command.hand_q is not None  # planned in the tick: never without one
            devices.hand.command(command.hand_q)
            devices.arm.command_tcp(command.tcp_target)
            sent.append((sim_now(), command))
    finally:
        rig.close()
    plans = [i for i, (_, c) in enumerate(sent) if c.extra_messages]
    assert plans == [0, 4, 8, 12] and controller.stats.decisions == 4  # a re-plan every 4 ticks
    assert controller.stats.late_plans == 0 and controller.stats.starved_ticks == 0
    for _, command in sent:
        assert command.source == "policy" and command.tcp_target.shape == (7,) and command.hand_q.shape == (16,)
        assert np.all(command.tcp_target[:3] >= policy.config.tcp_workspace_min_m)


def test_actions_are_clamped_to_joint_limits_and_the_workspace(quick_checkpoint):
    policy = Policy.load(quick_checkpoint)
    camera = np.eye(4)
    camera[:3, 3] = (0.9, -0.4, 0.7)
    wild = np.full((3, 25), 40.0)
    wild[1] = -40.0
    wild[:, 3:9] = (1, 0, 0, 0, 1, 0)  # rot6d is not normalised: keep it a rotation
    base = policy.to_base_actions(wild, camera)
    assert np.all(base[:, :3] >= np.asarray(policy.config.tcp_workspace_min_m) - 1e-12)
    assert np.all(base[:, :3] <= np.asarray(policy.config.tcp_workspace_max_m) + 1e-12)
    assert np.allclose(base[0, 9:], policy.joint_upper) and np.allclose(base[1, 9:], policy.joint_lower)
    with pytest.raises(ValueError, match="replan_every"):
        Policy.load(quick_checkpoint, config=InferenceConfig(replan_every=9))  # tiny horizon is 8


def test_foar_switches_buffers_and_pushes_towards_contact_at_evaluation():
    """FoAR's eval.py: p < 0.9 -> free-motion buffer; p >= 0.9 -> contact buffer, and while the measured force is
    still below the task's threshold the chunk moves 6 mm along its planned direction."""
    from types import SimpleNamespace

    from policy.config import ContactGatingConfig, policy_config
    from policy.data.normalize import ActionNormalizer
    from policy.data_config import DataConfig, NormalizationConfig
    from policy.models import AdapTacPolicy
    from retarget.hand_model import LeapHandModel

    gating = ContactGatingConfig(force_threshold_newton=8.0)
    model = AdapTacPolicy(policy_config("foar", size="tiny", contact_gating=gating))
    hand = LeapHandModel("right")
    data = DataConfig(normalization=NormalizationConfig("workspace")).with_workspace("sim")
    policy = Policy(model, data, ActionNormalizer.from_config(data, hand.lower, hand.upper), "right")
    tcp = np.array([0.40, 0.0, 0.30, 1.0, 0.0, 0.0, 0.0])
    obs = SimpleNamespace(arm=SimpleNamespace(tcp_pose=tcp))
    actions = np.zeros((8, 25))
    actions[:, 0:3] = tcp[:3] + np.array([0.03, 0.04, 0.0]) * np.arange(1, 9)[:, None] / 8  # moving along (3, 4, 0)
    light, firm = {"obs_net_force": np.array([0.0, 0.0, 1.0])}, {"obs_net_force": np.array([0.0, 9.0, 0.0])}
    out, buffer = policy._contact_gated(actions, light, {"contact_probability": np.array([0.5])}, obs)
    assert buffer == "free" and np.array_equal(out, actions)
    out, buffer = policy._contact_gated(actions, light, {"contact_probability": np.array([0.95])}, obs)
    assert buffer == "contact"
    np.testing.assert_allclose(out[:, 0:3] - actions[:, 0:3], np.tile([0.0036, 0.0048, 0.0], (8, 1)), atol=1e-12)
    out, buffer = policy._contact_gated(actions, firm, {"contact_probability": np.array([0.95])}, obs)
    assert buffer == "contact" and np.array_equal(out, actions)  # already in contact: no push
    out, buffer = policy._contact_gated(actions, light, {}, obs)
    assert buffer == "default" and np.array_equal(out, actions)  # not FoAR


# ---- slow: real episodes -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> list[Path]:
    """Two scripted sim-rig grasp episodes, recorded in parallel (real recorder, real MuJoCo)."""
    return record_sim_episodes(tmp_path_factory.mktemp("episodes"), [f"pick_{k}" for k in range(2)], EPISODE_SECONDS)


def episode_overrides(episodes, cache: Path, out: Path) -> list[str]:
    return ["data.dataset_root=null", f"data.episodes=[{', '.join(str(p) for p in episodes)}]",
            f"data.cache_dir={cache}", f"output_dir={out}"]


@pytest.fixture(scope="module")
def trained(episodes, tmp_path_factory) -> Path:
    """configs/tiny_cpu.yaml trained from the CLI on the two episodes."""
    root = tmp_path_factory.mktemp("tiny_run")
    run(["-m", "policy.train", "--config", str(TINY), *episode_overrides(episodes, root / "cache", root / "run"),
         "--quiet"], timeout=1200)  # a budget on a loaded 2-core machine, not a speed claim
    return root


def observation_from_messages(sample, record: dict) -> Observation:
    """A device-sample Observation rebuilt from an episode's recorded messages (what the devices had sent)."""
    from retarget.hand_model import JOINT_NAMES

    m = sample.messages
    depth = codec.decode_depth(m[schema.camera_depth_topic("main")].message)
    forces, valid = codec.tactile_from_message(m[schema.TOPIC_TACTILE].message)
    t = sample.time_ns
    intrinsics = CameraIntrinsics(record["width"], record["height"], record["fx"], record["fy"], record["cx"],
                                  record["cy"], record["distortion_model"], tuple(record["distortion"]),
                                  record["depth_scale_m"])
    return Observation(
        rgbd=RGBDFrame(np.zeros(depth.shape + (3,), np.uint8), depth, t, t, 0),
        intrinsics=intrinsics,
        base_from_camera=np.asarray(record["base_from_camera"]),
        tactile=TactileFrame(np.asarray(forces, np.float32), np.asarray(valid, bool), t, t),
        hand=HandState(codec.joints_from_message(m[schema.TOPIC_HAND_STATE].message, JOINT_NAMES), np.zeros(16),
                       np.zeros(16), t, t),
        arm=ArmState(np.asarray(m[schema.TOPIC_ARM_STATE].message.tcp_pose, float), np.zeros(7), np.zeros(6), t, t),
    )


@pytest.mark.slow
def test_live_observations_give_exactly_the_dataset_features(trained, episodes):
    """The inference path (device samples -> features) equals the cache path (episode -> dataset sample)."""
    from policy.data import PolicyDataset

    policy = Policy.load(trained / "run" / "checkpoints" / "last.pt")
    dataset = PolicyDataset([episodes[0]], trained / "cache", policy.data_config, train=False,
                            normalizer=policy.normalizer)
    by_time = {dataset.sample_time_ns(i): i for i in range(len(dataset))}
    topics = [schema.camera_depth_topic("main"), schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE]
    compared = 0
    with Episode(episodes[0]) as episode:
        record = episode.calibration["camera/main"]
        for sample in episode.aligned(policy.data_config.rate_hz, topics, mode="previous"):
            if sample.time_ns not in by_time or compared >= 6:
                continue
            expected = dataset[by_time[sample.time_ns]]
            live = policy.model_inputs(observation_from_messages(sample, record))
            for key in ("cloud_coords", "cloud_feats", "tactile", "obs_net_force"):
                assert live[key].dtype == expected[key].dtype, key
                assert np.array_equal(live[key], expected[key]), key
            compared += 1
    assert compared == 6


@pytest.mark.slow
def test_tiny_policy_learns_and_reproduces_a_training_episode(trained, episodes):
    import json

    from policy.data import PolicyDataset

    rows = [json.loads(line) for line in (trained / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 1000 and (trained / "run" / "loss.png").stat().st_size > 1000
    first = np.mean([r["action_loss"] for r in rows[:5]])
    last = np.mean([r["action_loss"] for r in rows[-5:]])
    assert last < 0.25 * first, (first, last)

    policy = Policy.load(trained / "run" / "checkpoints" / "last.pt")  # EMA weights, seeded sampling
    dataset = PolicyDataset(episodes, trained / "cache", policy.data_config, train=False,
                            normalizer=policy.normalizer)
    samples = [dataset[i] for i in range(len(dataset))]
    everything = np.stack([s["action"] for s in samples])
    constant = everything.reshape(-1, 25).mean(axis=0)
    episode0 = [s for s in samples if s["episode_index"] == 0]
    truth = np.stack([s["action"] for s in episode0])
    predicted, info = policy.predict([{k: s[k] for k in ("cloud_coords", "cloud_feats", "tactile", "obs_net_force")}
                                      for s in episode0])
    mse = float(((predicted - truth) ** 2).mean())
    reference = float(((constant - truth) ** 2).mean())
    assert len(episode0) >= 25
    assert mse < MAX_MSE_FRACTION_OF_CONSTANT_PREDICTOR * reference and mse < MAX_MSE, (mse, reference)
    assert np.allclose(info["attention"].sum(axis=1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_run_policy_closes_the_loop_on_the_sim_and_records_attention(trained, tmp_path):
    out = tmp_path / "rollout.mcap"
    proc = run(["-m", "adaptac_collect.cli", "run-policy", "--rig", "sim", "--checkpoint",
                str(trained / "run" / "checkpoints" / "last.pt"), "--duration", "3", "--output", str(out),
                "--quiet", "--threads", "1"])
    assert "policy:" in proc.stdout
    with Episode(out) as episode:
        assert episode.info.operator == "policy"
        assert "policy_checkpoint" in episode.metadata[schema.METADATA_ROBOT]
        attention = [s.message for s in episode.messages([schema.TOPIC_POLICY_ATTENTION])]
        actions = [s.message for s in episode.messages([schema.TOPIC_ACTION])]
        commands = list(episode.messages([schema.TOPIC_HAND_COMMAND]))
    assert len(attention) >= 2 and len(actions) >= 4 * len(attention) - 4
    for message in attention:
        assert list(message.labels) == ["visual", "tactile"]
        assert sum(message.weights) == pytest.approx(1.0, abs=1e-5) and all(0 <= w <= 1 for w in message.weights)
        assert len(message.observed_force) == 3 and len(message.predicted_force) == 4 * 3
    assert all(a.source == "policy" for a in actions) and len(commands) == len(actions)
    assert len(actions) <= 5 * 3 + 1  # 5 Hz, not the recorder's 30 Hz control rate


@pytest.mark.slow
def test_run_policy_rollouts_report_the_lift_check_and_a_success_rate(trained, tmp_path):
    import json

    out, results = tmp_path / "eval.mcap", tmp_path / "eval" / "results.json"
    proc = run(["-m", "adaptac_collect.cli", "run-policy", "--rig", "sim", "--checkpoint",
                str(trained / "run" / "checkpoints" / "last.pt"), "--duration", "2", "--output", str(out),
                "--rollouts", "2", "--results", str(results), "--quiet", "--threads", "1",
                "--set", "sim.object_position_jitter_m=0.02"])
    assert proc.stdout.count("task: ") == 2 and "success rate " in proc.stdout
    report = json.loads(results.read_text())
    assert [Path(r["episode"]).name for r in report["rollouts"]] == ["eval_000.mcap", "eval_001.mcap"]
    check = LiftCheckConfig(lift_threshold_m=0.03, hold_s=0.4)  # run-policy's defaults (--lift-check-cm 3)
    for r in report["rollouts"]:
        assert isinstance(r["success"], bool) and r["object"] == "cylinder" and r["plans"] >= 1
        # success is the lift check's verdict on what the rollout did
        assert r["success"] == (r["max_lift_m"] >= check.lift_threshold_m and r["longest_hold_s"] >= check.hold_s)
        with Episode(r["episode"]) as episode:
            assert episode.info.operator == "policy"
    assert report["success_rate"] == sum(r["success"] for r in report["rollouts"]) / 2
    # The sim seed advances per rollout: the jittered object starts elsewhere in the second one.
    firsts = []
    for r in report["rollouts"]:
        with Episode(r["episode"]) as episode:
            firsts.append(next(iter(episode.messages([schema.camera_depth_topic("main")]))).message)
    assert bytes(firsts[0].data) != bytes(firsts[1].data)
    failed = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "run-policy", "--rig", "sim",
                             "--checkpoint", str(trained / "run" / "checkpoints" / "last.pt"), "--rollouts", "0"],
                            cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert failed.returncode == 1 and "--rollouts must be >= 1" in failed.stderr
    real = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "run-policy", "--rig", "real", "--checkpoint",
                           str(trained / "run" / "checkpoints" / "last.pt"), "--rollouts", "3"],
                          cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert real.returncode == 1 and "--rollouts > 1 needs the sim rig" in real.stderr


@pytest.mark.slow
def test_pretrain_tactile_on_the_episodes_gives_an_encoder_the_policy_loads(trained, episodes, tmp_path):
    import json

    from policy.models import AdapTacPolicy
    from policy.training import build_policy_config, load_train_config

    encoder = tmp_path / "encoder.pt"
    run(["-m", "adaptac_collect.cli", "pretrain-tactile", "--episodes", *map(str, episodes), "--cache-dir",
         str(trained / "cache"), "--workspace", "sim", "--size", "tiny", "--steps", "150", "--batch-size", "32",
         "--output", str(encoder), "--set", "eval_every=25", "--set", "data.voxel_size_m=0.02", "--quiet"])
    report = json.loads(Path(str(encoder) + ".json").read_text())
    assert report["frames"]["train"] > 40
    # The kept encoder is the evaluation with the lowest validation net-force error (3DTacDex's rule).
    evaluated = [row for row in report["history"] if row["step"] > 0]
    best = min(evaluated, key=lambda row: (row["val_net_force"], row["val_reconstruction"]))
    assert report["kept_step"] == best["step"] and report["val_net_force"] == best["val_net_force"]
    assert report["val_net_force"] < report["initial_val_net_force"]  # it learned to read the net force
    config = load_train_config(TINY, ["data.dataset_root=null", "data.episodes=[x.mcap]",
                                      f"model.tactile_pretrained={encoder}"])
    model = AdapTacPolicy(build_policy_config(config))
    saved = torch.load(encoder, weights_only=True)
    for key, value in model.tactile.gat.state_dict().items():
        assert torch.equal(value, saved[key]), key


@pytest.mark.slow
def test_training_runs_under_torchrun_with_two_cpu_ranks(trained, episodes, tmp_path):
    """`torchrun -m policy.train` unchanged: gloo, rank 0 reuses/extracts the cache, global batch = 2 x 4."""
    run(["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "policy.train",
         "--config", str(TINY), *episode_overrides(episodes, trained / "cache", tmp_path), "steps=3",
         "batch_size=4", "--quiet"], timeout=300)
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert state["world_size"] == 2 and state["global_batch"] == 8 and state["step"] == 3


@pytest.mark.slow
def test_closed_loop_benchmark_runs_end_to_end(tmp_path, monkeypatch):
    """Smoke run of benchmarks/policy_closed_loop.py (tiny settings; its figures are in BENCHMARKS.md)."""
    import importlib.util

    path = REPO / "benchmarks" / "policy_closed_loop.py"
    spec = importlib.util.spec_from_file_location("policy_closed_loop", path)
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "policy_closed_loop", bench)
    spec.loader.exec_module(bench)
    report = bench.main(["--demos", "2", "--steps", "20", "--rollouts", "1", "--rollout-seconds", "2",
                         "--tactile-pretrained", "auto", "--workdir", str(tmp_path),
                         "--json", str(tmp_path / "closed_loop.json")])
    assert report["demonstrator"][0]["max_lift_m"] < 0.01  # 2 s of the scripted cycle is still reaching
    assert (tmp_path / "closed_loop.json").is_file() and len(list((tmp_path / "demos").glob("*.mcap"))) == 2
    # The policy row comes from real rollouts of the trained checkpoint, through run-policy.
    (rollout,) = report["policy"]["auto"]
    assert rollout["plans"] >= 2 and rollout["actions_sent"] >= 4 * rollout["plans"] - 4
    with Episode(rollout["episode"]) as episode:
        assert episode.info.operator == "policy"
        assert episode.metadata[schema.METADATA_ROBOT]["policy_checkpoint"].endswith("last.pt")
        assert len(list(episode.messages([schema.TOPIC_ACTION]))) == rollout["actions_sent"]
    assert report["policy_success_rate"]["auto"] == float(rollout["success"])
    assert (tmp_path / "run_pretrained_auto" / "tactile" / "encoder.pt").is_file()  # the recipe's pretraining ran
