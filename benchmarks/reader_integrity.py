"""What the reader's integrity checks cost next to decompression, on a sim episode.

    python benchmarks/reader_integrity.py                    # records a 20 s sim episode first (~30 s)
    python benchmarks/reader_integrity.py --episode EP.mcap  # reuse an episode
    python benchmarks/reader_integrity.py --repeats 9

Every full read CRC-checks each chunk's uncompressed bytes (issue 14: "it should be small next to decompression").
The anchor is zstd decompression of every chunk, measured in the same run; the table shows medians over the
repeats, each row timed in turn so that background load hits them alike.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zstandard  # noqa: E402

from adaptac_collect.contract import integrity  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402


def record_episode(path: Path, seconds: float) -> Path:
    subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration", str(seconds),
                    "--output", str(path), "--quiet"], cwd=ROOT, check=True, capture_output=True)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episode", type=Path, help="an episode to read (default: record a sim episode)")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of the recorded sim episode")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        path = args.episode or record_episode(Path(folder) / "bench.mcap", args.seconds)
        run(path, args.repeats)


def run(path: Path, repeats: int) -> None:
    with Episode(path) as episode:
        indexes = sorted(episode._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        chunks = [integrity.parse_chunk(episode._read_extent(c.chunk_start_offset, c.chunk_length)) for c in indexes]
        messages = episode._summary.statistics.message_count
        duration = episode.duration_s
    uncompressed = [integrity.decompress_chunk(c) for c in chunks]

    def decompress():
        for chunk in chunks:
            zstandard.ZstdDecompressor().decompress(chunk.records, max_output_size=chunk.uncompressed_size)

    def crc_isal():
        for data in uncompressed:
            integrity.fast_crc32(data)

    def crc_zlib():
        for data in uncompressed:
            zlib.crc32(data)

    def open_checked():
        Episode(path).close()

    def full_read():
        with Episode(path) as episode:
            for _ in episode.messages(decode=False):
                pass

    def verify():
        with Episode(path) as episode:
            episode.verify()

    rows = {"zstd decompression of every chunk (anchor)": decompress,
            "CRC-32 of every chunk, ISA-L (what reads run)": crc_isal,
            "CRC-32 of every chunk, zlib (for reference)": crc_zlib,
            "open: footer, summary CRC, statistics, layout": open_checked,
            "full read, every check (decode=False)": full_read,
            "verify(): + message indexes, data CRC": verify}
    times: dict[str, list[float]] = {name: [] for name in rows}
    for _ in range(repeats):
        for name, fn in rows.items():
            started = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - started)
    medians = {name: statistics.median(t) for name, t in times.items()}
    anchor = medians["zstd decompression of every chunk (anchor)"]
    size_mb = path.stat().st_size / 1e6
    raw_mb = sum(len(d) for d in uncompressed) / 1e6
    print(f"episode {path.name}: {duration:.1f} s, {len(chunks)} chunks, {messages} messages, {size_mb:.1f} MB on "
          f"disk, {raw_mb:.1f} MB uncompressed; {platform.processor() or platform.machine()}, medians of {repeats}")
    print(f"{'':50s} {'ms':>8s} {'x decompression':>16s}")
    for name, value in medians.items():
        print(f"{name:50s} {value * 1e3:8.1f} {value / anchor:16.2f}")


if __name__ == "__main__":
    main()
