"""The anchor of benchmarks/export_lerobot.py: LeRobot's own writer on the same frames (run in the LeRobot venv).

    .venv-lerobot/bin/python benchmarks/lerobot_writer_anchor.py FRAMES.npz OUT_DIR

FRAMES.npz holds the decoded frames of one episode (colour, depth, state, action, tactile, tactile_valid, fps, task),
written by benchmarks/export_lerobot.py. The dataset is written the way LeRobot records: LeRobotDataset.create, one
add_frame per frame (images go to PNG files), save_episode (AV1 encoding, parquet), finalize. Depth goes in as a
16-bit PIL image: LeRobot's numpy image path keeps 3 channels of uint8 only. Prints one JSON line of timings.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from PIL import Image

IMPORT_STARTED = time.monotonic()
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

IMPORT_S = time.monotonic() - IMPORT_STARTED


def main(frames_path: str, out: str) -> None:
    data = np.load(frames_path)
    color, depth = data["color"], data["depth"]
    n, height, width, _ = color.shape
    features = {
        "observation.images.main": {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width",
                                                                                            "channels"]},
        "observation.depth.main": {"dtype": "image", "shape": (height, width, 1), "names": ["height", "width",
                                                                                           "channels"]},
        "observation.state": {"dtype": "float32", "shape": (25,), "names": None},
        "observation.tactile": {"dtype": "float32", "shape": (8, 15, 3), "names": None},
        "observation.tactile_valid": {"dtype": "bool", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (25,), "names": None},
    }
    started_wall, started_cpu = time.monotonic(), time.process_time()
    dataset = LeRobotDataset.create("bench/anchor", fps=int(data["fps"]), features=features, root=out,
                                    use_videos=True)
    task = str(data["task"])
    for i in range(n):
        dataset.add_frame({"observation.images.main": color[i],
                           "observation.depth.main": Image.fromarray(depth[i]),
                           "observation.state": data["state"][i], "observation.tactile": data["tactile"][i],
                           "observation.tactile_valid": data["tactile_valid"][i], "action": data["action"][i],
                           "task": task})
    dataset.save_episode()
    dataset.finalize()
    print(json.dumps({"frames": n, "write_wall_s": time.monotonic() - started_wall,
                      "write_cpu_s": time.process_time() - started_cpu, "import_s": IMPORT_S}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
