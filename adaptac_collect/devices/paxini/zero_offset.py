"""Rest offsets of the tactile pads (both generations): measure them at rest, save/load the .npz, subtract them.

`measure_zero_offset` averages N valid readings per pad with the hand at rest and nothing touching;
`save_zero_offset` writes them to an .npz that the drivers subtract when `zero_offset_file` is set (the normal
force is kept >= 0 afterwards). `adaptac-collect tactile-zero` (adaptac_collect/cli/devices.py) runs both.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import DeviceError, DeviceTimeout, TactileSensor
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, PAD_NAMES, TAXELS_PER_PAD

ZERO_OFFSET_SHAPE = (NUM_PADS, TAXELS_PER_PAD, FORCE_AXES)


def save_zero_offset(path: str | Path, offset: np.ndarray, frames: int) -> Path:
    path = Path(path)
    offset = np.asarray(offset, dtype=np.float32)
    if offset.shape != ZERO_OFFSET_SHAPE:
        raise ValueError(f"zero offset must have shape {ZERO_OFFSET_SHAPE}, got {offset.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # an open file keeps numpy from appending ".npz" to other suffixes
        np.savez(f, offset=offset, frames=np.int64(frames), pad_names=np.array(PAD_NAMES), created_ns=clock.now_ns())
    return path


def load_zero_offset(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"tactile zero-offset file {path} does not exist; create it with adaptac-collect tactile-zero"
        )
    with np.load(path) as data:
        if "offset" not in data:
            raise ValueError(f"{path} is not a tactile zero-offset file (no 'offset' array)")
        offset = data["offset"].astype(np.float32)
        pads = tuple(str(p) for p in data["pad_names"]) if "pad_names" in data else PAD_NAMES
    if offset.shape != ZERO_OFFSET_SHAPE or pads != PAD_NAMES:
        raise ValueError(f"{path}: zero offset has shape {offset.shape} for pads {pads}; re-run tactile-zero")
    return offset


def apply_zero_offset(forces: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
    """Subtract the rest offset; the normal force stays >= 0 as tactile_layout requires."""
    if offset is None:
        return forces
    corrected = forces - offset
    corrected[..., 2] = np.maximum(corrected[..., 2], 0.0)
    return corrected.astype(np.float32)


def measure_zero_offset(
    sensor: TactileSensor, frames: int, pads: Sequence[int] | None = None, max_wait_s: float | None = None
) -> np.ndarray:
    """Mean reading of each pad over `frames` frames in which it is valid (hand at rest, nothing touching)."""
    if frames < 1:
        raise ValueError(f"zero-offset calibration needs at least one frame, got {frames}")
    pads = list(range(NUM_PADS)) if pads is None else list(pads)
    max_wait_s = frames * 0.1 + 5.0 if max_wait_s is None else max_wait_s
    deadline = clock.now_ns() + int(max_wait_s * 1e9)
    sums = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float64)
    counts = np.zeros(NUM_PADS, dtype=np.int64)
    while clock.now_ns() < deadline and np.any(counts[pads] < frames):
        try:
            frame = sensor.read(timeout_s=0.5)
        except DeviceTimeout:
            continue
        take = frame.valid & (counts < frames)
        sums[take] += frame.forces[take]
        counts[take] += 1
    missing = [PAD_NAMES[p] for p in pads if counts[p] < frames]
    if missing:
        raise DeviceError(
            f"tactile zero: pads {missing} delivered fewer than {frames} valid readings in {max_wait_s:.0f} s; "
            "check their cables and the port/finger mapping in the rig config"
        )
    offset = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float32)
    offset[pads] = (sums[pads] / counts[pads, None, None]).astype(np.float32)
    return offset
