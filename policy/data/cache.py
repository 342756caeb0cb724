"""The per-episode dataset cache: one memory-mappable file per (episode content, cache config).

File layout: 16-byte magic, little-endian uint64 header length, a JSON header ({"meta": ..., "arrays": {name:
{dtype, shape, offset}}}), then each array's raw bytes at a 64-byte-aligned offset. Readers map the file once and
view arrays in place, so a sample costs a few slices and no decompression. Files are written to a temporary name and
renamed, so a crashed or concurrent build (several DDP ranks) never leaves a half-written file under the real name.

Cache file name: ``<episode stem>-<episode key[:16]>-<config hash>.npc``. The episode key is the sha256 of the
episode id + file size + mtime (``episode_identity="stat"``, instant) or of the file's bytes ("sha256"); the
config hash covers ``DataConfig.cache_fields()``.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from pathlib import Path

import numpy as np

MAGIC = b"ADAPTAC-CACHE\x00v1"
ALIGNMENT = 64
CACHE_SUFFIX = ".npc"
_HEADER_LENGTH = struct.Struct("<Q")


class CacheFileError(ValueError):
    """A cache file is truncated, foreign or from another format version (rebuild it)."""


def _aligned(n: int) -> int:
    return (n + ALIGNMENT - 1) // ALIGNMENT * ALIGNMENT


def write_arrays(path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Atomically write named arrays + JSON-able metadata to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    table, offset = {}, 0
    for name, array in arrays.items():
        table[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        offset = _aligned(offset + array.nbytes)
    header = json.dumps({"meta": meta, "arrays": table}).encode()
    data_start = _aligned(len(MAGIC) + _HEADER_LENGTH.size + len(header))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(MAGIC + _HEADER_LENGTH.pack(len(header)) + header)
            for name, array in arrays.items():
                f.seek(data_start + table[name]["offset"])
                f.write(array.tobytes())
            f.truncate(data_start + offset)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


class ArrayFile:
    """A cache file opened read-only: ``.meta`` (dict) and ``[name]`` -> array view into the mapped file."""

    def __init__(self, path):
        self.path = Path(path)
        try:
            size = self.path.stat().st_size
            with open(self.path, "rb") as f:
                head = f.read(len(MAGIC) + _HEADER_LENGTH.size)
                if len(head) < len(MAGIC) + _HEADER_LENGTH.size or head[: len(MAGIC)] != MAGIC:
                    raise CacheFileError(f"{self.path}: not an adaptac cache file of this version")
                (length,) = _HEADER_LENGTH.unpack(head[len(MAGIC) :])
                header = json.loads(f.read(length))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CacheFileError(f"{self.path}: unreadable cache file ({exc})") from exc
        data_start = _aligned(len(MAGIC) + _HEADER_LENGTH.size + length)
        self.meta = header["meta"]
        self._table = header["arrays"]
        end = max(
            (
                data_start + e["offset"] + int(np.prod(e["shape"])) * np.dtype(e["dtype"]).itemsize
                for e in self._table.values()
            ),
            default=data_start,
        )
        if size < end:
            raise CacheFileError(f"{self.path}: truncated ({size} bytes, needs {end})")
        self._map = np.memmap(self.path, dtype=np.uint8, mode="r") if size > 0 else np.zeros(0, np.uint8)
        self._data_start = data_start
        self._views: dict[str, np.ndarray] = {}

    def keys(self):
        return self._table.keys()

    def __contains__(self, name: str) -> bool:
        return name in self._table

    def __getitem__(self, name: str) -> np.ndarray:
        view = self._views.get(name)
        if view is None:
            entry = self._table[name]
            dtype = np.dtype(entry["dtype"])
            count = int(np.prod(entry["shape"]))
            start = self._data_start + entry["offset"]
            view = np.frombuffer(self._map, dtype=dtype, count=count, offset=start).reshape(entry["shape"])
            self._views[name] = view
        return view


def file_sha256(path, chunk_bytes: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk_bytes), b""):
            digest.update(block)
    return digest.hexdigest()


def episode_key(path, episode_id: str, identity: str = "stat") -> str:
    """Content key of an episode file: sha256 of (episode id, size, mtime_ns), or of the file's bytes."""
    path = Path(path)
    if identity == "sha256":
        return file_sha256(path)
    if identity != "stat":
        raise ValueError(f"episode identity must be 'stat' or 'sha256', got {identity!r}")
    st = path.stat()
    return hashlib.sha256(f"{episode_id}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()


def cache_path(cache_dir, episode_path, key: str, config_hash: str) -> Path:
    return Path(cache_dir) / f"{Path(episode_path).stem}-{key[:16]}-{config_hash}{CACHE_SUFFIX}"
