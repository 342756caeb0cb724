"""Checkpoints: everything a run needs to continue exactly, and everything inference needs, in one file.

Saved with ``torch.save`` as plain containers and tensors only, so ``torch.load(weights_only=True)`` reads them (no
arbitrary code runs when a checkpoint is opened). Writes go to a temporary file renamed into place: a crash never
leaves a half-written checkpoint under the final name.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch

CHECKPOINT_FORMAT = 1
LAST_NAME = "last.pt"
STEP_PATTERN = re.compile(r"step_(\d+)\.pt$")

# Keys every checkpoint holds (inference reads the first group; resuming all of them).
INFERENCE_KEYS = ("model", "ema_model", "policy_config", "data_config", "normalizer", "hand_side")
TRAINING_KEYS = ("optimizer", "scheduler", "ema", "step", "epoch", "batch_in_epoch", "rng", "train_config")


class CheckpointError(ValueError):
    pass


def step_path(directory: Path, step: int) -> Path:
    return Path(directory) / f"step_{step:08d}.pt"


def save_checkpoint(state: dict, directory: str | Path, step: int, keep: int) -> Path:
    """Write step_<step>.pt and point last.pt at it; prune to the ``keep`` newest step files."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    target = step_path(directory, step)
    tmp = target.with_suffix(".pt.tmp")
    torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
    os.replace(tmp, target)
    last = directory / LAST_NAME
    last_tmp = directory / (LAST_NAME + ".tmp")
    if last_tmp.exists():
        last_tmp.unlink()
    try:
        os.link(target, last_tmp)  # a hard link: no second copy on disk
    except OSError:
        import shutil

        shutil.copyfile(target, last_tmp)
    os.replace(last_tmp, last)
    steps = sorted((int(m.group(1)), p) for p in directory.iterdir() if (m := STEP_PATTERN.search(p.name)))
    for _, old in steps[:-keep]:
        old.unlink()
    return target


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / LAST_NAME
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass a .pt written by adaptac-train")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable adaptac checkpoint ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} is not an adaptac checkpoint of format {CHECKPOINT_FORMAT} (got "
            f"{state.get('format') if isinstance(state, dict) else type(state).__name__}); retrain or convert it"
        )
    missing = [k for k in INFERENCE_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}; it was not written by adaptac-train")
    state["path"] = str(path)
    return state


def ema_weights(ema_state: dict) -> dict:
    """The averaged model's own state dict from an ``EMA.state_dict()`` (AveragedModel keys 'module.*')."""
    return {k[len("module.") :]: v for k, v in ema_state.items() if k.startswith("module.")}
