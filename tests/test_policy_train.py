"""Training loop: LR schedule, exact resume, DDP (two gloo processes) == one process on the same global batch, the
NaN guard, configs, micro-batching and checkpoints. The tiny AdapTac model on an in-memory dataset whose samples
have the dataset's layout (the episode-backed path is covered by test_policy_e2e)."""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from adaptac_collect.config_io import ConfigError
from policy.config import VARIANTS
from policy.data import collate
from policy.data.normalize import ActionNormalizer
from policy.data_config import DataConfig, NormalizationConfig
from policy.training import Trainer, TrainingDiverged, build_policy_config, load_train_config
from policy.training.batches import model_batch, split_batch
from policy.training.checkpoint import LAST_NAME, load_checkpoint
from policy.training.schedule import WarmupCosine
from retarget.hand_model import LeapHandModel

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


class InMemorySamples(Dataset):
    """Samples with policy.data's layout (tiny-model horizons): a voxel blob per sample, tactile features, forces
    and normalised actions, drawn from the sample's index. With ``augment``, a jitter drawn from torch's RNG (the
    way PolicyDataset draws its augmentation) is added, so keyed augmentation is exercised. ``nan_samples``
    carry NaN forces."""

    def __init__(self, n: int = 24, action_horizon: int = 8, force_horizon: int = 4, augment: bool = True,
                 nan_samples=(), voxels: int = 60):
        self.n, self.h_a, self.h_f, self.augment, self.voxels = n, action_horizon, force_horizon, augment, voxels
        self.nan_samples = set(nan_samples)
        model = LeapHandModel("right")
        fixed_bounds = DataConfig(normalization=NormalizationConfig("workspace")).with_workspace("sim")
        self.normalizer = ActionNormalizer.from_config(fixed_bounds, model.lower, model.upper)
        self.stats = {"samples": n, "episodes": 0, "net_force_max_newton": 8.0}
        self.hand_side = "right"

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        rng = np.random.default_rng(1000 + i)
        coords = np.unique(rng.integers(-6, 6, size=(self.voxels, 3)), axis=0).astype(np.int32)
        feats = (coords * 0.02 + rng.normal(0, 0.002, coords.shape)).astype(np.float32)
        if self.augment:
            feats = feats + float(torch.randn(())) * 0.01
        obs_force = rng.normal(0, 2, 3).astype(np.float32)
        if i in self.nan_samples:
            obs_force[:] = np.nan
        return {
            "cloud_coords": coords,
            "cloud_feats": feats,
            "tactile": rng.normal(0, 0.3, (120, 12)).astype(np.float32),
            "obs_net_force": obs_force,
            "future_net_force": rng.normal(0, 2, (self.h_f, 3)).astype(np.float32),
            "future_net_force_is_pad": np.zeros(self.h_f, bool),
            "action": np.clip(rng.normal(0, 0.4, (self.h_a, 25)), -1, 1).astype(np.float32),
            "action_is_pad": np.zeros(self.h_a, bool),
            "pad_valid": np.ones(8, bool),
            "episode_index": np.int64(0),
            "frame_index": np.int64(i),
        }


def tiny_config(tmp: Path, **overrides):
    values = {
        "data.episodes": "[unused.mcap]", "data.num_workers": 0, "model.size": "tiny", "steps": 6,
        "batch_size": 4, "schedule.warmup_steps": 2, "checkpoint_every": 3, "log_every": 1, "plot_every": 3,
        "output_dir": str(tmp), "device": "cpu", "seed": 7,
        "model.tactile_pretrained": "null",  # no episodes to pretrain on: the in-memory samples are all there is
    }
    values.update({k: v for k, v in overrides.items()})
    return load_train_config(CONFIGS / "tiny_cpu.yaml", [f"{k}={v}" for k, v in values.items()] +
                             ["data.dataset_root=null"])


def rows(directory: Path) -> list[dict]:
    return [json.loads(line) for line in (directory / "metrics.jsonl").read_text().splitlines()]


def final_state(directory: Path) -> dict:
    return load_checkpoint(directory / "checkpoints" / LAST_NAME)


# ---- schedule ------------------------------------------------------------------------------------------------------
def test_lr_schedule_warms_up_linearly_then_follows_half_a_cosine():
    s = WarmupCosine(warmup_steps=10, total_steps=110)
    assert s(0) == 0.0 and s(5) == pytest.approx(0.5) and s(10) == pytest.approx(1.0)
    assert s(60) == pytest.approx(0.5)  # half way through the cosine
    assert s(110) == pytest.approx(0.0, abs=1e-12) and s(200) == pytest.approx(0.0, abs=1e-12)
    after = [s(k) for k in range(10, 111)]
    assert all(a >= b for a, b in itertools.pairwise(after))
    floor = WarmupCosine(0, 100, min_lr_ratio=0.1)
    assert floor(0) == pytest.approx(1.0) and floor(100) == pytest.approx(0.1)
    assert floor(50) == pytest.approx(0.1 + 0.9 * 0.5)


@pytest.mark.filterwarnings("ignore:the tactile encoder is random")  # its low tactile lr is the point here
def test_the_optimizer_follows_the_schedule_in_every_param_group(tmp_path):
    config = tiny_config(tmp_path, steps=8, **{"schedule.warmup_steps": 3, "schedule.min_lr_ratio": 0.0, "optimizer.lr": 1e-3,
                                               "optimizer.tactile_lr": 2e-5})
    trainer = Trainer(config, dataset=InMemorySamples(augment=False), quiet=True)
    seen = []
    original = trainer.train_step

    def spy(batch):
        seen.append([g["lr"] for g in trainer.optimizer.param_groups])
        return original(batch)

    trainer.train_step = spy
    trainer.run()
    schedule = WarmupCosine(3, 8)
    assert len(seen) == 8
    for step, lrs in enumerate(seen):
        assert lrs == pytest.approx([1e-3 * schedule(step), 2e-5 * schedule(step)])
    assert [r["lr"] for r in rows(tmp_path)] == pytest.approx([1e-3 * schedule(k) for k in range(8)])


# ---- resume ----------------------------------------------------------------------------------------------------------
def test_resume_continues_bit_identically(tmp_path):
    """2N steps in one go == N steps, a fresh process state, and --resume for N more: the same losses and weights
    to the bit (augmentation, diffusion noise, dropout, optimizer, schedule and EMA included)."""
    n = 4
    straight, split = tmp_path / "straight", tmp_path / "split"
    Trainer(tiny_config(straight, steps=2 * n, checkpoint_every=n), dataset=InMemorySamples(), quiet=True).run()

    first = Trainer(tiny_config(split, steps=2 * n, checkpoint_every=n), dataset=InMemorySamples(), quiet=True)
    first.run(until_step=n)
    del first
    random.seed(99)  # a different process state: nothing may leak from it
    np.random.seed(99)
    torch.manual_seed(99)
    resumed = Trainer(tiny_config(split, steps=2 * n, checkpoint_every=n), dataset=InMemorySamples(), quiet=True,
                      resume=split / "checkpoints" / f"step_{n:08d}.pt")
    assert resumed.step == n
    resumed.run()

    a, b = rows(straight), rows(split)
    assert [r["step"] for r in b] == list(range(1, 2 * n + 1))
    for key in ("loss", "action_loss", "force_loss", "grad_norm", "lr"):
        assert [r[key] for r in a] == [r[key] for r in b], key
    sa, sb = final_state(straight), final_state(split)
    for part in ("model", "ema_model"):
        assert sa[part].keys() == sb[part].keys()
        for k in sa[part]:
            assert torch.equal(sa[part][k], sb[part][k]), (part, k)
    for ga, gb in zip(sa["optimizer"]["state"].values(), sb["optimizer"]["state"].values()):
        assert torch.equal(ga["exp_avg"], gb["exp_avg"]) and torch.equal(ga["exp_avg_sq"], gb["exp_avg_sq"])


def test_resume_refuses_a_different_model_or_global_batch(tmp_path):
    Trainer(tiny_config(tmp_path, steps=3), dataset=InMemorySamples(), quiet=True).run()
    last = tmp_path / "checkpoints" / LAST_NAME
    from policy.training.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="different model"):
        Trainer(tiny_config(tmp_path, steps=3, **{"model.variant": "rise"}), dataset=InMemorySamples(), resume=last,
                quiet=True)
    with pytest.raises(CheckpointError, match="global batch"):
        Trainer(tiny_config(tmp_path, steps=3, batch_size=2), dataset=InMemorySamples(), resume=last, quiet=True)


# ---- DDP -------------------------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    trainer = Trainer(tiny_config(Path(out), steps=3, batch_size=2, **{"schedule.warmup_steps": 0}),
                      dataset=InMemorySamples(n=12), quiet=True)
    trainer.run()
    torch.save({k: v.detach().clone() for k, v in trainer.policy.named_parameters()}, Path(out) / f"rank{rank}.pt")
    trainer.close()


def test_ddp_on_two_cpu_processes_equals_one_process_on_the_same_global_batch(tmp_path):
    """Two gloo ranks x batch 2 vs one process x batch 4 split into 2 micro-batches: the same samples per shard,
    the same keyed noise, so the same parameter updates (to float rounding of the gradient average)."""
    import torch.multiprocessing as mp

    ddp_dir, single_dir = tmp_path / "ddp", tmp_path / "single"
    ddp_dir.mkdir()
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(ddp_dir)), nprocs=2, join=True)
    torch.set_num_threads(1)
    single = Trainer(tiny_config(single_dir, steps=3, batch_size=4, grad_accum_steps=2,
                                 **{"schedule.warmup_steps": 0}), dataset=InMemorySamples(n=12), quiet=True)
    initial = {k: v.detach().clone() for k, v in single.policy.named_parameters()}
    single.run()
    torch.set_num_threads(max(1, os.cpu_count() or 1))

    rank0, rank1 = torch.load(ddp_dir / "rank0.pt"), torch.load(ddp_dir / "rank1.pt")
    moved = 0
    for name, value in single.policy.named_parameters():
        assert torch.equal(rank0[name], rank1[name]), f"ranks diverged on {name}"
        assert torch.allclose(rank0[name], value.detach(), atol=1e-6, rtol=0), name
        moved += int(not torch.equal(initial[name], value.detach()))
    assert moved > 0.9 * len(initial)  # the comparison is about real updates
    a, b = rows(ddp_dir), rows(single_dir)
    assert [r["loss"] for r in a] == pytest.approx([r["loss"] for r in b], abs=1e-6)
    state = final_state(ddp_dir)
    assert state["world_size"] == 2 and state["global_batch"] == 4


def test_micro_batches_are_the_strided_shards_of_the_global_batch():
    ds = InMemorySamples(augment=False)
    batch = model_batch(collate([ds[i] for i in range(6)]))
    micro = split_batch(batch, 2)
    for m, part in enumerate(micro):
        expected = model_batch(collate([ds[i] for i in range(m, 6, 2)]))
        assert expected.keys() == part.keys()
        for key, value in expected.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, part[key]), key
            else:
                assert value == part[key]
    with pytest.raises(ValueError, match="equal micro-batches"):
        split_batch(batch, 4)


# ---- NaN guard ---------------------------------------------------------------------------------------------------
def test_nan_guard_skips_bad_steps_and_aborts_after_too_many(tmp_path):
    # Batch of one: each step is one sample; a third of them carry NaN forces.
    bad = set(range(0, 24, 3))
    trainer = Trainer(tiny_config(tmp_path / "mixed", steps=12, batch_size=1, nan_guard_max_consecutive=12),
                      dataset=InMemorySamples(nan_samples=bad), quiet=True)
    before = {k: v.detach().clone() for k, v in trainer.policy.named_parameters()}
    result = trainer.run()
    logged = rows(tmp_path / "mixed")
    skipped = [r for r in logged if not r["finite"]]
    assert 0 < len(skipped) < 12 and result.skipped_steps == len(skipped) == logged[-1]["skipped_steps"]
    assert all(not math.isfinite(r["loss"]) for r in skipped)
    assert all(math.isfinite(r["loss"]) for r in logged if r["finite"])
    for name, value in trainer.policy.named_parameters():
        assert torch.isfinite(value).all(), name
    assert any(not torch.equal(before[k], v) for k, v in trainer.policy.named_parameters())

    everything_bad = InMemorySamples(nan_samples=range(24))
    diverging = Trainer(tiny_config(tmp_path / "bad", steps=12, batch_size=1, nan_guard_max_consecutive=3),
                        dataset=everything_bad, quiet=True)
    start = {k: v.detach().clone() for k, v in diverging.policy.named_parameters()}
    with pytest.raises(TrainingDiverged, match="3 consecutive steps"):
        diverging.run()
    assert diverging.step == 3
    for name, value in diverging.policy.named_parameters():
        assert torch.equal(start[name], value), name


# ---- configs, checkpoints ----------------------------------------------------------------------------------------
def test_every_paper_row_has_a_config_that_builds_its_model():
    rows_found = {}
    for path in sorted(CONFIGS.glob("*.yaml")):
        config = load_train_config(path)
        rows_found.setdefault(config.model.variant, []).append(path.name)
        cfg = build_policy_config(config)
        assert cfg.name == config.model.variant
        assert cfg.learning_rate == config.optimizer.lr
    assert set(VARIANTS) <= set(rows_found), f"missing configs for {set(VARIANTS) - set(rows_found)}"
    paper = load_train_config(CONFIGS / "ours.yaml")
    assert paper.optimizer.betas == (0.95, 0.999) and paper.optimizer.weight_decay == 1e-6
    assert paper.grad_clip_value == 5.0 and paper.model.size == "full"


def test_the_paper_configs_default_to_the_papers_fusion_pretraining_and_data_derived_force_scale():
    """What each shipped config builds (not the YAML retyped): the fusion variant, the tactile pretraining step,
    the force scale left to the data, and the recipe's EMA choice."""
    for path in sorted(CONFIGS.glob("*.yaml")):
        config = load_train_config(path)
        cfg = build_policy_config(config)
        assert config.model.net_force_scale_newton is None, path.name
        if cfg.uses_tactile:
            assert config.model.tactile_pretrained == "auto", path.name
        if cfg.fusion == "force_attention":
            expected = "released" if path.name == "ours_released_fusion.yaml" else "paper"
            assert cfg.fusion_attention.variant == expected, path.name
        if path.name != "tiny_cpu.yaml":
            assert not config.ema_enabled, path.name  # RISE / AdapTac: no EMA
    released = build_policy_config(load_train_config(CONFIGS / "ours_released_fusion.yaml"))
    assert released.fusion_attention.heads == 8


class ForceStats(InMemorySamples):
    def __init__(self, largest_newton: float, threshold_newton: float = float("nan")):
        super().__init__()
        self.stats = {"samples": self.n, "episodes": 0, "net_force_max_newton": largest_newton,
                      "contact_threshold_newton": threshold_newton}


def test_the_force_scale_and_foars_threshold_come_from_the_data(tmp_path):
    trainer = Trainer(tiny_config(tmp_path / "auto", steps=1), dataset=ForceStats(30.0), quiet=True)
    assert trainer.policy.cfg.net_force_scale_newton == pytest.approx(33.0)  # 30 N x 1.1 inside +-1
    assert trainer.data_config.net_force_scale_newton == pytest.approx(33.0)
    trainer.run()
    saved = load_checkpoint(tmp_path / "auto" / "checkpoints" / LAST_NAME)["policy_config"]
    assert saved["net_force_scale_newton"] == pytest.approx(33.0)
    with pytest.warns(UserWarning, match="saturate"):
        Trainer(tiny_config(tmp_path / "fixed", steps=1, **{"model.net_force_scale_newton": 5.0}),
                dataset=ForceStats(30.0), quiet=True)
    with pytest.warns(UserWarning, match="RANDOM weights"):  # FoAR's RGB trunk without its ImageNet weights
        foar = Trainer(tiny_config(tmp_path / "foar", steps=1, **{"model.variant": "foar"}),
                       dataset=ForceStats(30.0, threshold_newton=6.5), quiet=True)
    assert foar.policy.cfg.contact_gating.force_threshold_newton == 6.5
    with pytest.raises(ValueError, match="no force spread"):
        Trainer(tiny_config(tmp_path / "none", steps=1, **{"model.variant": "foar"}), dataset=ForceStats(0.0),
                quiet=True)


def test_a_random_near_frozen_tactile_encoder_is_a_loud_warning(tmp_path):
    with pytest.warns(UserWarning, match="stays nearly random"):
        Trainer(tiny_config(tmp_path / "a", steps=1, **{"optimizer.tactile_lr": 1e-5}), dataset=InMemorySamples(),
                quiet=True)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same encoder at the policy's rate, or a vision-only row: no warning
        Trainer(tiny_config(tmp_path / "b", steps=1, **{"optimizer.tactile_lr": 1e-3}), dataset=InMemorySamples(),
                quiet=True)
        Trainer(tiny_config(tmp_path / "c", steps=1, **{"optimizer.tactile_lr": 1e-5, "model.variant": "rise"}),
                dataset=InMemorySamples(), quiet=True)


def test_config_errors_name_the_problem():
    with pytest.raises(ConfigError, match="taken from the model"):
        load_train_config(CONFIGS / "tiny_cpu.yaml", ["data.config.action_horizon=20"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_train_config(CONFIGS / "tiny_cpu.yaml", ["batch_sise=3"])
    with pytest.raises(ConfigError, match="exactly one of steps and epochs"):
        load_train_config(CONFIGS / "tiny_cpu.yaml", ["epochs=3"])
    with pytest.raises(ConfigError, match="unknown PolicyConfig field"):
        build_policy_config(load_train_config(CONFIGS / "tiny_cpu.yaml", ["model.overrides={force_hed: {}}"]))
    horizon = build_policy_config(load_train_config(
        CONFIGS / "tiny_cpu.yaml", ["model.overrides={force_head: {future_horizon: 6}}"]))
    assert horizon.force_head.future_horizon == 6


def test_checkpoints_hold_what_resume_and_inference_need(tmp_path):
    trainer = Trainer(tiny_config(tmp_path, steps=4, checkpoint_every=2, keep_checkpoints=1),
                      dataset=InMemorySamples(), quiet=True)
    trainer.run()
    files = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert files == [LAST_NAME, "step_00000004.pt"]  # pruned to one step file + last
    state = torch.load(tmp_path / "checkpoints" / LAST_NAME, weights_only=True)  # plain data only
    for key in ("model", "ema_model", "ema", "optimizer", "scheduler", "rng", "sampler", "normalizer",
                "policy_config", "data_config", "train_config", "step", "epoch", "batch_in_epoch"):
        assert key in state, key
    assert state["step"] == 4 and state["sampler"]["seed"] == 7
    assert state["normalizer"] == trainer.dataset.normalizer.state_dict()
    ema = dict(trainer.ema.module.named_parameters())
    assert all(torch.equal(state["ema_model"][k], v) for k, v in ema.items())
    assert (tmp_path / "loss.png").stat().st_size > 1000
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("step,epoch,lr,loss,action_loss,force_loss")
