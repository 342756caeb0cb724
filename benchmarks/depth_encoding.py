"""Lossless depth encodings on disk: MB per minute and CPU per frame, on sim depth and on synthetic 720p depth.

    python benchmarks/depth_encoding.py                   # records a 10 s sim episode for its depth first
    python benchmarks/depth_encoding.py --episode EP.mcap # take the depth frames of an episode instead

Each encoding writes the same frames through the real EpisodeWriter (MCAP zstd chunks, as the recorder does) and reads
them back through the reader and codec.decode_depth. Sizes are of the whole file, so they include what the chunk's
zstd does on top of each encoding (raw 16UC1 depth relies on it alone). CPU is thread time: the encoder thread's
encode, the writer thread's serialisation + chunk compression, and the reader's decompression + decode. The recorder's
own goals (0 drops, <= 1 core, skew <= 5 ms) are checked by `benchmarks/recorder.py --depth-encoding png`.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "benchmarks"))  # after the packages: benchmarks/retarget.py must not shadow retarget

from adaptac_collect.contract import codec, schema  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402
from adaptac_collect.contract.writer import EpisodeWriter  # noqa: E402
from recorder import ReplayConfig, cpu_model, render_frames  # noqa: E402

CAMERA_HZ = 30.0
FRAME_ID = schema.camera_frame("main")
TOPIC = schema.camera_depth_topic("main")
# (row name, RecorderConfig.depth_encoding, PNG parameters or None for the codec's own)
VARIANTS = (
    ("raw 16UC1 (zstd chunks)", codec.DEPTH_RAW, None),
    ("png, codec settings", codec.DEPTH_PNG, None),
    ("png, zlib default level 6", codec.DEPTH_PNG, (cv2.IMWRITE_PNG_COMPRESSION, 6)),
)


def sim_depth(episode: Path | None, frames: int, tmp: Path) -> list[np.ndarray]:
    if episode is None:
        episode = tmp / "sim.mcap"
        print(f"recording a {frames / CAMERA_HZ:g} s sim episode for its depth ...", flush=True)
        subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                        str(frames / CAMERA_HZ), "--output", str(episode), "--quiet"], check=True,
                       capture_output=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    with Episode(episode) as opened:
        return [codec.decode_depth(s.message).copy() for _, s in zip(range(frames), opened.messages(TOPIC))]


def measure(frames: list[np.ndarray], encoding: str, png_params, path: Path) -> dict:
    saved = codec.PNG_DEPTH_PARAMS
    if png_params is not None:
        codec.PNG_DEPTH_PARAMS = png_params
    try:
        encode = write = 0.0
        writer = EpisodeWriter(path, _info())
        for k, depth in enumerate(frames):
            stamp = int(k * 1e9 / CAMERA_HZ)
            t = time.thread_time()
            message = codec.encode_depth(depth, stamp, FRAME_ID, encoding)
            encode += time.thread_time() - t
            t = time.thread_time()
            writer.write(TOPIC, message, stamp)
            write += time.thread_time() - t
        t = time.thread_time()
        writer.close()
        write += time.thread_time() - t
    finally:
        codec.PNG_DEPTH_PARAMS = saved
    t = time.thread_time()
    with Episode(path) as episode:
        for depth, sample in zip(frames, episode.messages(TOPIC)):
            if not np.array_equal(codec.decode_depth(sample.message), depth):
                raise AssertionError(f"{encoding} depth did not come back exactly")
    read = time.thread_time() - t
    n = len(frames)
    size = path.stat().st_size
    return {"kb_per_frame": size / n / 1e3, "mb_per_min": size / n * CAMERA_HZ * 60 / 1e6,
            "encode_ms": encode / n * 1e3, "write_ms": write / n * 1e3, "read_ms": read / n * 1e3,
            "cores_at_30hz": (encode + write) / n * CAMERA_HZ}


def _info():
    from adaptac_collect.contract.schema import EpisodeInfo

    return EpisodeInfo("depth-bench", "bench", "bench", "bench", "right", 0, "bench")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episode", type=Path, help="take sim (or real) depth frames from this episode")
    parser.add_argument("--frames", type=int, default=300, help="frames per content (default 300: 10 s at 30 Hz)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)  # one encoder thread per camera in the recorder
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}; {time.strftime('%Y-%m-%d %H:%M')}; load average "
          f"{load:.2f} at start", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _, ring, _ = render_frames(ReplayConfig(ring_frames=8))
        contents = {"sim 640x480": sim_depth(args.episode, args.frames, tmp),
                    "synthetic 1280x720": [ring[k % len(ring)] for k in range(args.frames // 2)]}
        print(f"\n{'depth':20s} {'encoding':26s} {'KB/frame':>9s} {'MB/min':>8s} {'encode ms':>10s} "
              f"{'write ms':>9s} {'cores@30Hz':>11s} {'read ms':>8s}")
        for content, frames in contents.items():
            for k, (name, encoding, params) in enumerate(VARIANTS):
                r = measure(frames, encoding, params, tmp / f"{content.split()[0]}_{k}.mcap")
                print(f"{content:20s} {name:26s} {r['kb_per_frame']:9.1f} {r['mb_per_min']:8.0f} "
                      f"{r['encode_ms']:10.2f} {r['write_ms']:9.2f} {r['cores_at_30hz']:11.3f} {r['read_ms']:8.2f}",
                      flush=True)
    print(f"\n(load average {os.getloadavg()[0]:.2f} at the end; CPU is thread time, so other load inflates it less "
          f"than wall time)")


if __name__ == "__main__":
    main()
