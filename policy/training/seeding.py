"""Keyed randomness: every random draw of a training step is a pure function of (seed, what, where).

- a sample's augmentation depends on (seed, epoch, dataset index) only, whatever rank or loader worker serves it;
- a micro-batch's diffusion noise, timesteps and dropout masks on (seed, step, shard), where shard numbers the
  micro-batches of the global batch (``micro * world_size + rank``).

So a resumed run continues exactly, and one optimizer step is the same whether the global batch is split over 2
ranks or over 2 micro-batches of one process (``grad_accum_steps``). The RNG states are still checkpointed.
"""

from __future__ import annotations

import random

import numpy as np
import torch

SAMPLE_STREAM = 1
STEP_STREAM = 2


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (numpy SeedSequence hashing)."""
    state = np.random.SeedSequence([int(k) & 0xFFFFFFFFFFFFFFFF for k in keys]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & 0x7FFFFFFFFFFFFFFF


def sample_seed(seed: int, epoch: int, index: int) -> int:
    return derive_seed(SAMPLE_STREAM, seed, epoch, index)


def step_seed(seed: int, step: int, shard: int) -> int:
    return derive_seed(STEP_STREAM, seed, step, shard)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Python, numpy and torch (CPU + CUDA) generator states as plain data (loadable with weights_only=True)."""
    version, internal, gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    state = {
        "python": [version, list(internal), gauss],
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": np_state["state"]["key"].tolist(),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "state": {"key": np.asarray(n["key"], dtype=np.uint32), "pos": n["pos"]},
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
