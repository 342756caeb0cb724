"""Action normalisation: per-dimension affine map of the 25-D camera-frame action to [-1, 1], and back.

Layout (``ACTION_SLICES``): tcp xyz (3) | tcp rot6d (6, first two columns of R) | 16 LEAP joints. xyz bounds come
from the data (``NormalizationConfig``: min/max + margin) or AdapTac's fixed bounds (the workspace crop + 5 cm, with
a warning where the data leave them), joints from the joint limits, rot6d raw (already in [-1, 1]). The normaliser is plain data:
``state_dict()`` goes into checkpoints, ``save``/``load`` into JSON next to the cache.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ACTION_DIM = 25
XYZ = slice(0, 3)
ROT6D = slice(3, 9)
JOINTS = slice(9, 25)
ACTION_SLICES = {"tcp_xyz": XYZ, "tcp_rot6d": ROT6D, "hand_joints": JOINTS}


@dataclass
class ActionNormalizer:
    low: np.ndarray  # (25,) value mapped to -1
    high: np.ndarray  # (25,) value mapped to +1
    identity: np.ndarray  # (25,) bool: dimensions passed through unchanged (rot6d)
    range_eps: float = 1e-4
    source: str = ""  # how the bounds were obtained (for the record)

    def __post_init__(self):
        self.low = np.asarray(self.low, dtype=np.float64).reshape(ACTION_DIM)
        self.high = np.asarray(self.high, dtype=np.float64).reshape(ACTION_DIM)
        self.identity = np.asarray(self.identity, dtype=bool).reshape(ACTION_DIM)
        if (self.high < self.low).any():
            bad = np.flatnonzero(self.high < self.low).tolist()
            raise ValueError(f"normaliser bounds have high < low in dimensions {bad}")
        span = self.high - self.low
        degenerate = span < self.range_eps
        # Constant dimensions are centred with unit scale rather than divided by ~0 (Diffusion Policy's rule).
        self.scale = np.where(degenerate, 1.0, 2.0 / np.where(degenerate, 1.0, span))
        self.offset = np.where(degenerate, -self.low, -1.0 - self.low * self.scale)
        self.scale[self.identity] = 1.0
        self.offset[self.identity] = 0.0

    # ---- construction ---------------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, config, joint_lower, joint_upper, action_min=None, action_max=None) -> ActionNormalizer:
        """Bounds per ``config.normalization`` (a ``DataConfig``): xyz from the workspace (+ margin) or the dataset
        min/max, joints from the limits or the dataset, rot6d raw."""
        norm = config.normalization
        low, high = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
        needs_stats = norm.translation_bounds == "dataset" or norm.joint_bounds == "dataset"
        if needs_stats and (action_min is None or action_max is None):
            raise ValueError("dataset-statistics normalisation needs action_min/action_max (build the dataset first)")
        if norm.translation_bounds == "workspace":
            low[XYZ], high[XYZ] = config.translation_bounds_m
            if action_min is not None and action_max is not None:
                data_low, data_high = np.asarray(action_min)[XYZ], np.asarray(action_max)[XYZ]
                if (data_low < low[XYZ]).any() or (data_high > high[XYZ]).any():
                    warnings.warn(
                        f"the dataset's TCP positions span {np.round(data_low, 3).tolist()} .. "
                        f"{np.round(data_high, 3).tolist()} m (camera frame), beyond the fixed normalisation bounds "
                        f"{np.round(low[XYZ], 3).tolist()} .. {np.round(high[XYZ], 3).tolist()} m: those targets "
                        "normalise beyond +-1, which the clipped sampler cannot output; use "
                        "normalization.translation_bounds: dataset or widen the workspace",
                        stacklevel=2,
                    )
        else:
            margin = norm.translation_margin_m
            if config.augmentation.enabled:
                aug = config.augmentation
                margin += float(np.abs(np.concatenate([aug.translation_min_m, aug.translation_max_m])).max())
            low[XYZ] = np.asarray(action_min)[XYZ] - margin
            high[XYZ] = np.asarray(action_max)[XYZ] + margin
        if norm.joint_bounds == "limits":
            low[JOINTS], high[JOINTS] = joint_lower, joint_upper
        else:
            low[JOINTS], high[JOINTS] = np.asarray(action_min)[JOINTS], np.asarray(action_max)[JOINTS]
        low[ROT6D], high[ROT6D] = -1.0, 1.0
        identity = np.zeros(ACTION_DIM, bool)
        identity[ROT6D] = True
        return cls(
            low,
            high,
            identity,
            norm.range_eps,
            source=f"xyz:{norm.translation_bounds}, joints:{norm.joint_bounds}, rot6d:raw",
        )

    # ---- mapping --------------------------------------------------------------------------------------------
    def _params(self, like):
        if isinstance(like, torch.Tensor):
            return (torch.as_tensor(self.scale, dtype=like.dtype, device=like.device),
                    torch.as_tensor(self.offset, dtype=like.dtype, device=like.device))
        dtype = like.dtype if isinstance(like, np.ndarray) and like.dtype.kind == "f" else np.float64
        return self.scale.astype(dtype), self.offset.astype(dtype)

    def normalize(self, action):
        """(..., 25) camera-frame action (numpy or torch) -> normalised."""
        if action.shape[-1] != ACTION_DIM:
            raise ValueError(f"actions have {ACTION_DIM} values in the last dimension, got shape {tuple(action.shape)}")
        scale, offset = self._params(action)
        return action * scale + offset

    def denormalize(self, normalized):
        """Inverse of ``normalize`` (numpy or torch)."""
        if normalized.shape[-1] != ACTION_DIM:
            raise ValueError(
                f"actions have {ACTION_DIM} values in the last dimension, got shape {tuple(normalized.shape)}"
            )
        scale, offset = self._params(normalized)
        return (normalized - offset) / scale

    # ---- persistence ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "identity": self.identity.tolist(),
            "range_eps": self.range_eps,
            "source": self.source,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> ActionNormalizer:
        missing = [k for k in ("low", "high", "identity") if k not in state]
        if missing:
            raise ValueError(f"normaliser state lacks {missing}")
        return cls(
            np.asarray(state["low"]),
            np.asarray(state["high"]),
            np.asarray(state["identity"]),
            float(state.get("range_eps", 1e-4)),
            state.get("source", ""),
        )

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.state_dict(), indent=1))
        return path

    @classmethod
    def load(cls, path) -> ActionNormalizer:
        return cls.from_state_dict(json.loads(Path(path).read_text()))
