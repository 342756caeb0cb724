"""Load and save hand keypoint sequences: (T, 21, 3) metres in the MANO wrist frame, MediaPipe landmark order.

Accepted files:
- `.npy`: a (T, 21, 3) array (or a single (21, 3) frame);
- `.npz`: the array under key `keypoints` (or the only array in the file);
- `.pkl` / `.pickle`: a list of (21, 3) arrays (dex-retargeting's `human_joint_right.pkl` format; `None` entries are
  untracked frames and become NaN) or one (T, 21, 3) array. Pickles are loaded with an unpickler that only accepts
  numpy arrays and plain containers, so a keypoint file cannot run code.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from retarget.config import NUM_KEYPOINTS

_SAFE_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("builtins", "list"),
    ("builtins", "tuple"),
}


class _ArrayUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) not in _SAFE_GLOBALS:
            raise pickle.UnpicklingError(
                f"keypoint pickles may only contain numpy arrays and lists; found {module}.{name}"
            )
        if module.startswith("numpy.core"):  # written by numpy 1.x, read by numpy 2
            module = module.replace("numpy.core", "numpy._core", 1)
        return super().find_class(module, name)


def _to_sequence(data, path: Path) -> np.ndarray:
    if isinstance(data, np.ndarray) and data.dtype != object:
        arr = data.astype(np.float64)
    elif isinstance(data, list | tuple | np.ndarray):
        frames = []
        for t, frame in enumerate(data):
            if frame is None:
                frames.append(np.full((NUM_KEYPOINTS, 3), np.nan))
                continue
            frame = np.asarray(frame, dtype=np.float64)
            if frame.shape != (NUM_KEYPOINTS, 3):
                raise ValueError(
                    f"{path}: frame {t} has shape {frame.shape}; every frame must be (21, 3) keypoints "
                    "(MediaPipe order, metres)"
                )
            frames.append(frame)
        if not frames:
            raise ValueError(f"{path}: the keypoint sequence is empty")
        arr = np.stack(frames)
    else:
        raise ValueError(f"{path}: expected a (T, 21, 3) array or a list of (21, 3) arrays, got {type(data).__name__}")
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(
            f"{path}: keypoints have shape {arr.shape}; expected (T, 21, 3) (MediaPipe order, metres). "
            "If the file holds (T, 63), reshape it to (T, 21, 3) first."
        )
    if arr.shape[0] == 0:
        raise ValueError(f"{path}: the keypoint sequence is empty")
    return arr


def load_keypoints(path: str | Path) -> np.ndarray:
    """(T, 21, 3) float64 keypoints from a .npy / .npz / .pkl file (NaN rows mark untracked frames)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"keypoint file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        data = np.load(path, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as npz:
            if "keypoints" in npz.files:
                data = npz["keypoints"]
            elif len(npz.files) == 1:
                data = npz[npz.files[0]]
            else:
                raise ValueError(f"{path}: .npz holds {npz.files}; store the sequence under the key 'keypoints'")
    elif suffix in (".pkl", ".pickle"):
        try:
            data = _ArrayUnpickler(io.BytesIO(path.read_bytes())).load()
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
            raise ValueError(f"{path}: not a readable keypoint pickle ({exc})") from exc
    else:
        raise ValueError(f"{path}: unsupported keypoint file type {suffix!r}; use .npy, .npz or .pkl")
    return _to_sequence(data, path)


def save_keypoints(path: str | Path, keypoints) -> Path:
    """Write a (T, 21, 3) sequence as .npy (the suffix is added when missing)."""
    arr = _to_sequence(np.asarray(keypoints, dtype=np.float64), Path(path))
    path = Path(path)
    if path.suffix.lower() != ".npy":
        path = path.with_suffix(path.suffix + ".npy") if path.suffix else path.with_suffix(".npy")
    np.save(path, arr)
    return path
