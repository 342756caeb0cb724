"""Load an exported dataset with LeRobot's own `LeRobotDataset` and dump every frame (run in the LeRobot venv).

    .venv-lerobot/bin/python tests/lerobot_load.py DATASET_DIR OUT.npz [pyav|torchcodec]

Without a backend, LeRobot's default decoder (torchcodec; it needs FFmpeg's shared libraries on the system).

This file imports nothing of adaptac: it runs in the separate environment that has lerobot (examples/
requirements-lerobot.txt). tests/test_export_lerobot.py compares what it dumps with the episodes.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

VECTOR_KEYS = ("observation.state", "action", "observation.tactile", "observation.tactile_valid", "timestamp",
               "frame_index", "episode_index", "index", "task_index")


def main(root: str, out: str, backend: str | None) -> None:
    dataset = LeRobotDataset("adaptac/export-check", root=root, video_backend=backend)
    columns: dict[str, list] = {key: [] for key in VECTOR_KEYS}
    images: dict[str, list] = {key: [] for key in dataset.meta.camera_keys}
    tasks = []
    for i in range(len(dataset)):  # every frame, through __getitem__ (video frames decoded at their timestamps)
        item = dataset[i]
        for key in VECTOR_KEYS:
            columns[key].append(item[key].numpy())
        for key in images:
            value = item[key].numpy()
            if value.dtype == np.float32:  # uint8 video frames come back as float in [0, 1], channels first
                value = np.round(value * 255).astype(np.uint8)
            else:  # 16-bit PNG depth comes back as int16: the same bits as the uint16 millimetres
                value = value.astype(np.uint16)
            images[key].append(np.moveaxis(value, 0, -1))
        tasks.append(item["task"])
    arrays = {key: np.stack(v) for key, v in columns.items()}
    arrays.update({f"image:{key}": np.stack(v) for key, v in images.items()})
    meta = {"num_episodes": dataset.num_episodes, "num_frames": dataset.num_frames, "fps": dataset.fps,
            "lengths": [int(n) for n in dataset.meta.episodes["length"]], "tasks": tasks,
            "camera_keys": list(images), "stats_keys": sorted(dataset.meta.stats),
            "video_backend": dataset.video_backend}
    np.savez(out, meta=json.dumps(meta), **arrays)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
