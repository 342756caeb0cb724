"""The narrow, read-only view of the curation index that training needs: which episodes, with which trims.

The index (one SQLite file at the dataset root) is written by `viewer.index` (`adaptac-collect index`, labels and
trims set in the viewer). Readers above the contract (the policy's dataset builder) must not import the viewer, so
this module reads the two tables they need — `episodes` (path, status) and `curation` (label, trim) — directly,
opened read-only (`mode=ro`; `immutable=1` on a read-only mount where SQLite cannot create the WAL's -shm file).
It never writes and never creates the file.

The file name, table names, labels and schema version below are the index's; `viewer.index` owns the schema and a
test (tests/test_layers.py) checks that the two agree.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path
from typing import NamedTuple
from urllib.parse import quote

from adaptac_collect.errors import AdaptacError

INDEX_FILENAME = "adaptac_index.sqlite"  # viewer.config.IndexConfig.filename
INDEX_SCHEMA_VERSION = 1  # viewer.index.INDEX_SCHEMA_VERSION
TABLE_META = "meta"
TABLE_EPISODES = "episodes"
TABLE_CURATION = "curation"
LABELS = ("success", "failure", "discard")  # viewer.index.LABELS
LABEL_DISCARD = "discard"
STATUS_OK = "ok"  # an episode the scan could read
BUSY_TIMEOUT_S = 60.0

Trim = tuple[float | None, float | None]


class CurationReadError(AdaptacError, ValueError):
    """The curation index cannot be read for training; the message says why and what to do."""


class CurationIndexMissing(CurationReadError, FileNotFoundError):
    """The dataset root has no curation index."""


class CurationSchemaError(CurationReadError):
    """The file is not a curation index, or one of another schema version."""


class CuratedEpisode(NamedTuple):
    """One episode handed out for training: its absolute path and its curated trim (seconds from the episode start,
    either end may be None; None: the whole episode). Unpacks as `(path, trim)`."""

    path: Path
    trim: Trim | None


def index_path(dataset_root: os.PathLike | str) -> Path:
    """Where the curation index of a dataset root lives (whether or not it exists)."""
    return Path(dataset_root).resolve() / INDEX_FILENAME


def _connect_readonly(path: Path) -> sqlite3.Connection:
    uri = f"file:{quote(str(path))}"  # quoted: a '?', '#' or '%' in a folder name is part of the path
    try:
        db = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        db.execute("SELECT 1 FROM sqlite_master").fetchone()
    except sqlite3.OperationalError:
        # A WAL database on a read-only mount cannot create its -shm file: read it as immutable.
        db = sqlite3.connect(f"{uri}?immutable=1", uri=True, isolation_level=None)
        db.execute("SELECT 1 FROM sqlite_master").fetchone()
    return db


def _check_schema(db: sqlite3.Connection, path: Path, root: Path) -> None:
    rebuild = f"run `adaptac-collect index {root}`"
    try:
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as exc:
        raise CurationSchemaError(f"{path} is not a curation index ({exc}); move it aside and {rebuild}") from None
    missing = sorted({TABLE_META, TABLE_EPISODES, TABLE_CURATION} - tables)
    if missing:
        raise CurationSchemaError(f"{path} is not a curation index (no {', '.join(missing)} table); move it aside "
                                  f"and {rebuild}")
    row = db.execute(f"SELECT value FROM {TABLE_META} WHERE key = 'schema_version'").fetchone()
    version = row[0] if row is not None else None
    if version is None or str(version) != str(INDEX_SCHEMA_VERSION):
        raise CurationSchemaError(
            f"{path} has index schema {'v' + str(version) if version is not None else 'of no version'}; this adaptac "
            f"reads v{INDEX_SCHEMA_VERSION} (move it aside and {rebuild}; labels are in its `curation` table)")


def curated_episodes(dataset_root: os.PathLike | str, label: str | None = "success") -> list[CuratedEpisode]:
    """The readable indexed episodes with this label, with their trims, in path order — what
    `viewer.index.curated_episodes` returns, without the viewer.

    `label`: "success" | "failure", or None for every label but discard (unlabelled included). Discarded episodes
    are never returned, nor episodes the scan could not read. Raises `CurationIndexMissing` when the dataset has no
    index (run `adaptac-collect index DATASET`), `CurationSchemaError` for a file of another schema version.
    """
    if label is not None and label not in LABELS:
        raise CurationReadError(f"label must be one of {', '.join(LABELS)} or None, got {label!r}")
    if label == LABEL_DISCARD:
        raise CurationReadError("discarded episodes are never handed out for training; ask for success or failure")
    root = Path(dataset_root).resolve()
    if not root.is_dir():
        raise CurationReadError(f"{root} is not a folder; pass the dataset root (the folder holding the episodes)")
    path = root / INDEX_FILENAME
    if not path.is_file():
        raise CurationIndexMissing(f"no curation index at {path}; run `adaptac-collect index {root}`")
    try:
        db = _connect_readonly(path)
    except sqlite3.DatabaseError as exc:
        raise CurationSchemaError(f"{path} is not a curation index ({exc}); move it aside and run "
                                  f"`adaptac-collect index {root}`") from None
    try:
        _check_schema(db, path, root)
        where, params = ["e.status = ?", "(c.label IS NULL OR c.label != ?)"], [STATUS_OK, LABEL_DISCARD]
        if label is not None:
            where.append("c.label = ?")
            params.append(label)
        rows = db.execute(
            f"SELECT e.path, c.trim_start, c.trim_end FROM {TABLE_EPISODES} e "
            f"LEFT JOIN {TABLE_CURATION} c ON c.path = e.path WHERE {' AND '.join(where)} ORDER BY e.path",
            params).fetchall()
    except sqlite3.DatabaseError as exc:
        raise CurationSchemaError(f"cannot read the curation index {path} ({exc}); move it aside and run "
                                  f"`adaptac-collect index {root}`") from None
    finally:
        db.close()
    return [CuratedEpisode(root / rel, None if start is None and end is None else (start, end))
            for rel, start, end in rows]


def curated_episode_paths(dataset_root: os.PathLike | str, label: str | None = "success") -> list[Path]:
    """Only the paths of `curated_episodes` (drops the trims: use `curated_episodes` to train on trimmed data)."""
    return [entry.path for entry in curated_episodes(dataset_root, label)]


__all__ = [
    "INDEX_FILENAME",
    "INDEX_SCHEMA_VERSION",
    "CuratedEpisode",
    "CurationIndexMissing",
    "CurationReadError",
    "CurationSchemaError",
    "curated_episode_paths",
    "curated_episodes",
    "index_path",
]
