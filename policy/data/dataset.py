"""The AdapTac training dataset: curated episodes -> cached per-frame arrays -> samples at 5 Hz.

    from policy.data import PolicyDataset, collate
    dataset = PolicyDataset(["a.mcap", ("b.mcap", (1.0, 9.5))], cache_dir="cache/", config=DataConfig())
    loader = DataLoader(dataset, batch_size=16, shuffle=True, num_workers=2, collate_fn=collate)

Episodes are paths, (path, trim) pairs (trim = (start_s, end_s) from the episode start, either may be None), or a
dataset root, which is resolved through the curation index (``adaptac_collect.contract.curation``: success-labelled,
not discarded, with trims). Each episode is extracted once into the disk cache (``policy.data.cache``); samples are
then a few array slices, so training is never bound by depth-to-cloud work.

A sample at frame t (all geometry in the CAMERA frame; see ``policy.models.batch`` for the model's contract):

======================== =============== =====================================================================
key                      shape, dtype    content
======================== =============== =====================================================================
cloud_coords             (N, 3) int32    voxel indices floor(xyz / voxel_size), unique, (x, y, z)-sorted
cloud_feats              (N, C) float32  C=3: voxel mean xyz (m); C=6 (use_color): + ImageNet-normalised rgb
tactile                  (120, 12) f32   canonical taxel features (``tactile_features`` docstring)
obs_net_force            (3,) float32    net force on the hand at t, newtons (the model divides by 5)
future_net_force         (n, 3) float32  net forces at t+1 .. t+n (n = future_force_horizon)
future_net_force_is_pad  (n,) bool       beyond the episode (or trim) end: repeats the last frame
action                   (k, 25) float32 normalised actions at t+1 .. t+k (k = action_horizon)
action_is_pad            (k,) bool       beyond the episode (or trim) end: repeats the last action
pad_valid                (8,) bool       pads whose reading was valid (invalid pads carry zero force)
classifier_image         (3, S, S) uint8 FoAR only (``DataConfig.classifier_image_size`` = S, from the model): the
                                         colour frame resized to S x S as FoAR does (``extract.classifier_image``);
                                         never moved by the SE(3) augmentation (FoAR's is not either); colour
                                         jitter (``AugmentationConfig``'s factors, the cloud's draws when use_color
                                         is on) as FoAR's aug_jitter, on the stored S x S image, hue not jittered
episode_index            () int64        index into ``dataset.episodes``
frame_index              () int64        frame t in that episode's cache
======================== =============== =====================================================================

``collate`` concatenates clouds with a leading batch column -> cloud_coords (sum N, 4) int32 = (b, x, y, z), and
cloud_feats (sum N, C); every other key is stacked. Actions denormalise with ``dataset.normalizer.denormalize``
and go back to the base frame with ``policy.data.poses.actions_to_base(actions, base_from_camera)``.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from adaptac_collect.contract.reader import Episode, EpisodeError
from policy.data import augment as aug
from policy.data.allocator import retain_freed_memory_in_worker
from policy.data.cache import ArrayFile, CacheFileError, cache_path, episode_key, write_arrays
from policy.data.collate import CLOUD_COORDS, CLOUD_FEATS
from policy.data.cloud import cloud_features, voxelize
from policy.data.extract import (
    CLASSIFIER_IMAGE_ARRAY,
    EpisodeDataError,
    decode_cloud_xyz,
    extract_episode,
    hand_model,
    required_arrays,
)
from policy.data.forces import contact_threshold_from_data
from policy.data.normalize import ActionNormalizer
from policy.data.poses import transform_actions
from policy.data.tactile_features import tactile_features
from policy.data_config import DataConfig



class DatasetError(ValueError):
    """The dataset as a whole cannot be built (no usable episode, no samples, mixed hands)."""


@dataclass
class EpisodeEntry:
    path: Path
    trim_s: tuple[float | None, float | None] | None
    window_ns: tuple[int, int]
    cache_file: Path
    built: bool = False  # extracted in this call (False: reused from the cache)


@dataclass
class BuildReport:
    built: list[Path] = field(default_factory=list)
    reused: list[Path] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    seconds: float = 0.0


def resolve_episodes(source, label: str | None = "success") -> list[tuple[Path, tuple | None]]:
    """Paths, (path, trim) pairs, or a dataset root (through the curation index) -> [(path, trim or None)]. ``label``
    picks a dataset's episodes: "success" (training), "failure", or None (all but discarded: tactile pretraining)."""
    if isinstance(source, (str, os.PathLike)) and Path(source).is_dir():
        from adaptac_collect.contract.curation import curated_episodes

        episodes = curated_episodes(Path(source), label=label)
        if not episodes:
            raise DatasetError(
                f"the curation index of {source} lists no {label or 'usable'!r} episodes that are not discarded; "
                "label episodes in the viewer first"
            )
        return [(Path(p), tuple(t) if t is not None else None) for p, t in episodes]
    if isinstance(source, (str, os.PathLike)):
        source = [source]
    out = []
    for item in source:
        if isinstance(item, (tuple, list)):
            if len(item) != 2:
                raise DatasetError(f"episode entry {item!r}: use a path or (path, (start_s, end_s))")
            path, trim = item
            if trim is not None:
                if (not isinstance(trim, (tuple, list)) or len(trim) != 2
                        or not all(v is None or isinstance(v, (int, float)) for v in trim)):
                    raise DatasetError(f"episode {path}: trim {trim!r} must be (start_s, end_s), seconds from the "
                                       "episode start (either may be None)")
                trim = tuple(trim)
            out.append((Path(path), trim))
        else:
            out.append((Path(item), None))
    if not out:
        raise DatasetError("no episodes given; pass episode paths, (path, trim) pairs or a curated dataset folder")
    return out


def _build_one(job):
    """Worker: extract one episode and write its cache file (module-level so a process pool can pickle it)."""
    path, config, target = job
    arrays, meta = extract_episode(path, config)
    write_arrays(target, arrays, meta)
    return target


def prepare_cache(episodes, cache_dir, config: DataConfig, workers: int = 1) -> tuple[list[EpisodeEntry], BuildReport]:
    """Make sure every episode has a current cache file; extract the missing ones (``workers`` processes)."""
    started = time.monotonic()
    report = BuildReport()
    cache_dir = Path(cache_dir)
    config_hash = config.cache_hash()
    entries, jobs = [], []

    def fail(path, exc):
        if config.on_error == "raise":
            raise exc
        warnings.warn(f"skipping episode: {exc}", stacklevel=3)
        report.skipped.append((Path(path), str(exc)))

    for path, trim in resolve_episodes(episodes):
        try:
            with Episode(path, trim_s=trim) as episode:
                window = episode.window_ns
                key = episode_key(path, episode.info.episode_id, config.episode_identity)
        except EpisodeError as exc:
            fail(path, EpisodeDataError(path, exc.problem, exc.fix))
            continue
        target = cache_path(cache_dir, path, key, config_hash)
        entry = EpisodeEntry(Path(path), trim, window, target)
        if target.exists():
            try:
                if all(name in ArrayFile(target) for name in required_arrays(config)):
                    report.reused.append(entry.path)
                    entries.append(entry)
                    continue
            except CacheFileError:
                pass  # truncated by a crash or a full disk
            target.unlink()  # unreadable or from an older layout: rebuild
        entry.built = True
        entries.append(entry)
        if all(job.cache_file != target for job in jobs):  # the same episode twice (two trims): build once
            jobs.append(entry)

    done: dict[Path, Exception | None] = {}
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            futures = {e.cache_file: pool.submit(_build_one, (e.path, config, e.cache_file)) for e in jobs}
            for target, future in futures.items():
                try:
                    future.result()
                    done[target] = None
                except EpisodeDataError as exc:
                    done[target] = exc
    else:
        for e in jobs:
            try:
                _build_one((e.path, config, e.cache_file))
                done[e.cache_file] = None
            except EpisodeDataError as exc:
                done[e.cache_file] = exc
    kept = []
    for entry in entries:
        error = done.get(entry.cache_file) if entry.built else None
        if error is not None:
            fail(entry.path, error)
            continue
        if entry.built:
            report.built.append(entry.path)
        kept.append(entry)
    report.seconds = time.monotonic() - started
    return kept, report


class PolicyDataset(Dataset):
    """Samples of the module docstring from cached episodes.

    ``train=True`` applies the configured augmentation (validation sets pass ``train=False`` and the training set's
    ``normalizer``). Augmentation draws follow torch's per-worker seeds (``torch.manual_seed`` makes a run
    reproducible); ``seed`` mixes in an extra seed. ``build_workers`` > 1 extracts missing episodes in parallel
    processes. Under DDP every rank may build: cache files are written atomically, so ranks never see partial ones
    (building on rank 0 first and then barrier-waiting avoids the duplicate work)."""

    def __init__(
        self,
        episodes,
        cache_dir,
        config: DataConfig | None = None,
        *,
        train: bool = True,
        normalizer: ActionNormalizer | None = None,
        seed: int | None = None,
        build_workers: int = 1,
    ):
        self.config = config or DataConfig()
        self.cache_dir = Path(cache_dir)
        self.augment = train and self.config.augmentation.enabled
        self.seed = seed
        self.episodes, self.report = prepare_cache(episodes, self.cache_dir, self.config, build_workers)
        if not self.episodes:
            raise DatasetError("no usable episode: " + "; ".join(f"{p}: {why}" for p, why in self.report.skipped))
        self._files: dict[int, ArrayFile] = {}
        self._rng = None
        self._rng_seed = None
        metas = [self._file(i).meta for i in range(len(self.episodes))]
        sides = sorted({m["hand_side"] for m in metas})
        if len(sides) != 1:
            raise DatasetError(f"episodes mix hands {sides}; a policy drives one hand, build one dataset per side")
        self.hand_side = sides[0]
        if self.config.use_color:
            no_color = [str(e.path) for e, m in zip(self.episodes, metas) if not m["has_color"]]
            if no_color:
                raise DatasetError(
                    f"use_color is on but these episodes have no colour stream: {no_color}; turn "
                    "use_color off or leave them out"
                )
        self._build_index()
        self.stats = self._stats()
        if normalizer is None:
            model = hand_model(self.hand_side)
            normalizer = ActionNormalizer.from_config(
                self.config, model.lower, model.upper, self.stats["action_min"], self.stats["action_max"]
            )
        self.normalizer = normalizer

    # ---- index -------------------------------------------------------------------------------------------------
    def _build_index(self) -> None:
        index, last = [], []
        for e, entry in enumerate(self.episodes):
            f = self._file(e)
            t = f["time_ns"]
            inside = (t >= entry.window_ns[0]) & (t <= entry.window_ns[1])
            frames = np.flatnonzero(inside)
            if len(frames) < 2:
                last.append(-1)
                continue
            final = int(frames[-1])
            last.append(final)
            candidates = frames[:-1]  # every sample needs at least one future frame
            voxels = np.diff(f["cloud_offsets"])[candidates]
            ok = (
                f["obs_valid"][candidates]
                & f["action_valid"][candidates + 1]
                & (voxels >= self.config.min_cloud_voxels)
            )
            index.extend((e, int(i)) for i in candidates[ok])
        if not index:
            raise DatasetError(
                "the episodes yield no samples (each needs a valid observation and a next action inside "
                "its trim); check trims and that the episodes hold depth, tactile and actions"
            )
        self._index = np.array(index, dtype=np.int64)
        self._last = np.array(last, dtype=np.int64)

    def _stats(self) -> dict:
        """Per-dimension action min/max over the sampled episodes' in-trim frames (camera frame, unaugmented),
        and force magnitudes; stored with the normaliser so checkpoints carry what the data looked like."""
        actions, forces = [], []
        for e, entry in enumerate(self.episodes):
            f = self._file(e)
            t = f["time_ns"]
            inside = (t >= entry.window_ns[0]) & (t <= entry.window_ns[1])
            actions.append(f["action"][inside & f["action_valid"]])
            forces.append(f["net_force"][inside & f["force_valid"]])
        actions = np.concatenate(actions)
        magnitudes = np.linalg.norm(np.concatenate(forces), axis=1)
        return {
            "samples": int(len(self._index)),
            "episodes": len(self.episodes),
            "action_min": actions.min(0).tolist(),
            "action_max": actions.max(0).tolist(),
            "net_force_max_newton": float(magnitudes.max()) if len(magnitudes) else 0.0,
            "net_force_mean_newton": float(magnitudes.mean()) if len(magnitudes) else 0.0,
            # FoAR's per-task contact threshold, from this data (NaN: no force spread, i.e. no contact anywhere).
            "contact_threshold_newton": contact_threshold_from_data(magnitudes),
            "config_hash": self.config.cache_hash(),
        }

    def save_normalization(self, path) -> Path:
        """Normaliser + dataset statistics as JSON (keep it next to the checkpoint)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"normalizer": self.normalizer.state_dict(), "stats": self.stats}, indent=1))
        return path

    # ---- access ------------------------------------------------------------------------------------------------
    def _file(self, e: int) -> ArrayFile:
        f = self._files.get(e)
        if f is None:
            f = self._files[e] = ArrayFile(self.episodes[e].cache_file)
        return f

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_files"] = {}  # memory maps are reopened in each DataLoader worker
        state["_rng"] = None
        return state

    def _generator(self) -> np.random.Generator:
        # torch seeds every DataLoader worker differently each epoch; follow it so augmentations differ too.
        seed = torch.initial_seed()
        if self._rng is None or seed != self._rng_seed:
            self._rng = np.random.default_rng([seed % (1 << 63)] + ([self.seed] if self.seed is not None else []))
            self._rng_seed = seed
        return self._rng

    def __len__(self) -> int:
        return len(self._index)

    def sample_time_ns(self, i: int) -> int:
        e, t = self._index[i]
        return int(self._file(int(e))["time_ns"][t])

    def __getitem__(self, i: int) -> dict:
        e, t = (int(v) for v in self._index[i])
        f = self._file(e)
        cfg = self.config
        last = int(self._last[e])
        action_steps = np.arange(t + 1, t + 1 + cfg.action_horizon)
        force_steps = np.arange(t + 1, t + 1 + cfg.future_force_horizon)
        actions = f["action"][np.minimum(action_steps, last)].astype(np.float64)
        future_frames = np.minimum(force_steps, last)
        future_force = f["net_force"][future_frames].astype(np.float64)
        future_pad = (force_steps > last) | ~f["force_valid"][future_frames]
        obs_force = f["net_force"][t].astype(np.float64)
        start, stop = f["cloud_offsets"][t], f["cloud_offsets"][t + 1]
        coords, rgb = f["cloud_coords"][start:stop], f["cloud_rgb"][start:stop]
        xyz = decode_cloud_xyz(coords, f["cloud_subvoxel"][start:stop], cfg.voxel_size_m)
        image = np.array(f[CLASSIFIER_IMAGE_ARRAY][t]) if cfg.classifier_image_size is not None else None
        if self.augment:
            retain_freed_memory_in_worker()  # a worker page-faulted its freed temporaries back in every sample
            rng = self._generator()
            centroid = None
            if cfg.augmentation.rotation_center == "centroid":
                centroid = xyz.mean(axis=0, dtype=np.float64) if len(xyz) else np.zeros(3)
            transform = aug.sample_transform(rng, cfg.augmentation, centroid)
            # FoAR jitters the colour frame once and builds both the cloud's colours and the classifier image from
            # it: replaying the cloud's draws gives the image the same factors.
            before_cloud_jitter = rng.bit_generator.state if image is not None else None
            colors = aug.jitter_colors(rng, rgb, cfg.augmentation) if cfg.use_color else None
            if image is not None and cfg.augmentation.color_jitter_probability > 0:
                image = self._jittered_image(image, rng, before_cloud_jitter if cfg.use_color else None)
            coords, xyz, colors, _ = voxelize(aug.transform_points(transform, xyz), colors, cfg.voxel_size_m,
                                              reduce="first")
            rgb = colors
            pads = aug.transform_poses(transform, f["pad_poses"][t].astype(np.float64))
            tactile = tactile_features(pads, f["taxel_forces"][t], cfg.taxel_force_scale_newton, cfg.euler_convention)
            obs_force = aug.rotate_vectors(transform, obs_force)
            future_force = aug.rotate_vectors(transform, future_force)
            actions = transform_actions(transform, actions)
        else:
            tactile = np.array(f["tactile"][t])
        return {
            CLOUD_COORDS: np.ascontiguousarray(coords, dtype=np.int32),
            CLOUD_FEATS: cloud_features(xyz, rgb, cfg.use_color, cfg.color_mean, cfg.color_std),
            "tactile": tactile.astype(np.float32, copy=False),
            "obs_net_force": obs_force.astype(np.float32),
            "future_net_force": future_force.astype(np.float32).reshape(cfg.future_force_horizon, 3),
            "future_net_force_is_pad": future_pad,
            "action": self.normalizer.normalize(actions).astype(np.float32),
            "action_is_pad": action_steps > last,
            "pad_valid": np.array(f["pad_valid"][t]),
            "episode_index": np.int64(e),
            "frame_index": np.int64(t),
            **({CLASSIFIER_IMAGE_ARRAY: image} if image is not None else {}),
        }

    def _jittered_image(self, image: np.ndarray, rng: np.random.Generator, replay_state: dict | None) -> np.ndarray:
        """FoAR's colour jitter of the classifier image (its train split with aug_jitter; never a geometric
        transform: FoAR's _augmentation moves clouds, TCPs and forces only), with AugmentationConfig's factors.
        ``replay_state``: the generator state the cloud's jitter started from (same factors), else ``rng`` draws."""
        if replay_state is not None:
            rng = np.random.Generator(type(rng.bit_generator)())
            rng.bit_generator.state = replay_state
        pixels = np.ascontiguousarray(image.transpose(1, 2, 0)).reshape(-1, 3)
        jittered = aug.jitter_colors(rng, pixels, self.config.augmentation)
        size = image.shape[1]
        return np.rint(jittered).astype(np.uint8).reshape(size, size, 3).transpose(2, 0, 1).copy()
