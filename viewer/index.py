"""The curation index: one SQLite database at the dataset root.

Two kinds of data live in it and never mix:
- what a scan derives from the files (table `episodes`, `flags`): task, operator, duration, per-stream rates, drops,
  skews, quality flags, suggested trims. A scan is incremental (size + mtime, then the SHA-256 when those changed) and
  rebuilding it from scratch gives the same rows.
- what people decide (table `curation`): label, tags, note, trim. Scans never touch it; it is keyed by the episode's
  path relative to the dataset root, so it survives re-scans and rebuilds.

Concurrency: WAL journal, every write in its own `BEGIN IMMEDIATE` transaction (read-modify-write of tags included)
and a busy timeout, so two processes labelling at once both land. A damaged episode is recorded with its reason
and what is lost (status `corrupt` + per-topic `lost_messages` flags and counts; `truncated` / `foreign` /
`unreadable` when it cannot be opened) and never stops the scan.

Every reader honours trims through `trim_for` / `open_curated`; the dataset builder takes `curated_episodes`.
"""

from __future__ import annotations

import getpass
import hashlib
import json
import os
import sqlite3
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from adaptac_collect.contract.integrity import DamageLog
from adaptac_collect.contract.reader import (
    CorruptEpisodeError,
    Episode,
    EpisodeError,
    ForeignFileError,
    TruncatedEpisodeError,
)
from viewer.config import IndexConfig, QualityConfig
from viewer.quality import ANALYZER_VERSION, analyze

LABELS = ("success", "failure", "discard")
UNLABELLED = "unlabelled"
STATUS_OK = "ok"
STATUS_CORRUPT = "corrupt"
# What a row was derived with: the quality checks' version and the integrity checks' (bumped when damage that used to
# pass is now found), so a re-scan re-derives rows that an older adaptac called ok.
INTEGRITY_CHECKS_VERSION = 2
ROW_VERSION = ANALYZER_VERSION * 1000 + INTEGRITY_CHECKS_VERSION
FLAG_LOST_MESSAGES = "lost_messages"  # one per topic of a damaged episode: how many of its messages are lost
INDEX_SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS episodes (
    path TEXT PRIMARY KEY,             -- relative to the dataset root, '/'-separated
    size INTEGER NOT NULL,
    mtime_ns INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    status TEXT NOT NULL,              -- ok | truncated | corrupt | foreign | unreadable | error
    error TEXT,
    episode_id TEXT, task TEXT, operator TEXT, rig TEXT, hand_side TEXT, start_time_ns INTEGER,
    duration_s REAL, complete INTEGER, total_dropped INTEGER,
    worst_stamp_skew_ms REAL, worst_align_skew_ms REAL, tracking_loss_ratio REAL,
    suggested_trim_start REAL, suggested_trim_end REAL,
    streams_json TEXT,                 -- topic -> {count, rate_hz, dropped, stamp_skew_ms, align_skew_ms}
    force_profile_json TEXT,           -- [[s, total normal force N], ...]
    analyzer_version INTEGER NOT NULL,
    indexed_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS flags (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL,
    flag TEXT NOT NULL,
    detail TEXT NOT NULL,
    value REAL
);
CREATE INDEX IF NOT EXISTS flags_by_path ON flags(path);
CREATE TABLE IF NOT EXISTS curation (
    path TEXT PRIMARY KEY,
    label TEXT CHECK (label IS NULL OR label IN ('success', 'failure', 'discard')),
    tags_json TEXT NOT NULL DEFAULT '[]',
    note TEXT,
    trim_start REAL,
    trim_end REAL,
    updated_at REAL,
    updated_by TEXT
);
"""

# The derived columns a scan writes (everything but path, which is the key).
_DERIVED = ("size", "mtime_ns", "sha256", "status", "error", "episode_id", "task", "operator", "rig", "hand_side",
            "start_time_ns", "duration_s", "complete", "total_dropped", "worst_stamp_skew_ms", "worst_align_skew_ms",
            "tracking_loss_ratio", "suggested_trim_start", "suggested_trim_end", "streams_json",
            "force_profile_json", "analyzer_version", "indexed_at")


# ---- labels from the sim rig's task check ------------------------------------------------------------------------
TASK_OUTCOME_KEY = "task_outcome"  # end-record key: JSON {"task", "success", "detail", "steps"}
TASK_CHECK_LABELLER = "task-check"


def _label_from_task_check(db, rel: str, outcome_json: str | None) -> None:
    """An episode whose end record carries a task check's outcome gets that label (success/failure) while its
    curation label is unset; a person's label, once given, always wins."""
    if not outcome_json:
        return
    try:
        outcome = json.loads(outcome_json)
        success = outcome["success"]
    except (ValueError, TypeError, KeyError):
        return  # an outcome this index cannot read labels nothing
    if not isinstance(success, bool):
        return
    note = f"task check: {outcome.get('detail', '')}".strip()
    db.execute("INSERT INTO curation (path, label, note, updated_at, updated_by) VALUES (?, ?, ?, ?, ?) "
               "ON CONFLICT(path) DO UPDATE SET label = excluded.label, note = COALESCE(curation.note, excluded.note), "
               "updated_at = excluded.updated_at, updated_by = excluded.updated_by WHERE curation.label IS NULL",
               (rel, "success" if success else "failure", note, time.time(), TASK_CHECK_LABELLER))


class CurationError(Exception):
    """A curation request cannot be carried out; the message says why and what to do."""


class IndexNotFoundError(CurationError):
    pass


@dataclass
class EpisodeRecord:
    """One episode as the index knows it: derived columns, flags and curation."""

    path: str  # relative to the dataset root
    status: str = ""
    error: str | None = None
    task: str | None = None
    operator: str | None = None
    duration_s: float | None = None
    total_dropped: int | None = None
    worst_stamp_skew_ms: float | None = None
    worst_align_skew_ms: float | None = None
    tracking_loss_ratio: float | None = None
    suggested_trim: tuple[float | None, float | None] | None = None
    streams: dict = field(default_factory=dict)
    force_profile: list = field(default_factory=list)
    flags: list[tuple[str, str]] = field(default_factory=list)  # (flag, detail)
    label: str | None = None
    tags: list[str] = field(default_factory=list)
    note: str | None = None
    trim: tuple[float | None, float | None] | None = None
    indexed: bool = True  # False: curated but the file is not (or no longer) in the scanned index


@dataclass
class ScanReport:
    new: list[str] = field(default_factory=list)
    changed: list[str] = field(default_factory=list)
    unchanged: int = 0
    touched: int = 0  # size/mtime changed but the content hash did not
    removed: list[str] = field(default_factory=list)
    damaged: list[tuple[str, str, str]] = field(default_factory=list)  # (path, status, reason)
    seconds: float = 0.0


def _status_for(exc: EpisodeError) -> str:
    if isinstance(exc, TruncatedEpisodeError):
        return "truncated"
    if isinstance(exc, CorruptEpisodeError):
        return STATUS_CORRUPT
    if isinstance(exc, ForeignFileError):
        return "foreign"
    return "unreadable"


def file_sha256(path: Path, block_bytes: int = IndexConfig.hash_block_bytes) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(block_bytes):
            digest.update(block)
    return digest.hexdigest()


def analyze_file(path: str, quality: QualityConfig = QualityConfig()) -> tuple[dict, list[tuple[str, str, float]]]:
    """-> (derived columns except size/mtime/hash/indexed_at, flags) for one file. Never raises: a damaged or
    unexpected file comes back with its status and reason (runs in worker processes, too)."""
    row: dict = {"status": STATUS_OK, "error": None, "analyzer_version": ROW_VERSION}
    flags: list[tuple[str, str, float]] = []
    episode = None
    try:
        episode = Episode(path)
        row.update(_episode_columns(episode))
        row[TASK_OUTCOME_KEY] = (episode.end_record or {}).get(TASK_OUTCOME_KEY)
        # Everything checked once, up front (chunks, message indexes, data CRC, counts against the statistics):
        # the analysis below reads only what this pass has shown intact.
        damage = episode.damage_report()
        if damage.damaged:
            episode.close()
            episode = None
            return _damaged_row(path, row, damage)
        analysis = analyze(episode, quality)
        summary = analysis.summary
        row.update(
            total_dropped=summary.total_dropped,
            worst_stamp_skew_ms=summary.inter_stream_skew_ms,
            worst_align_skew_ms=summary.worst_align_skew_ms,
            tracking_loss_ratio=analysis.tracking_loss_ratio,
            suggested_trim_start=analysis.suggested_trim[0] if analysis.suggested_trim else None,
            suggested_trim_end=analysis.suggested_trim[1] if analysis.suggested_trim else None,
            streams_json=json.dumps({t: {"count": s.count, "rate_hz": round(s.rate_hz, 3), "dropped": s.dropped,
                                         "stamp_skew_ms": round(s.stamp_skew_max_ms, 3),
                                         "align_skew_ms": round(s.align_skew_max_ms, 3)}
                                     for t, s in sorted(summary.topics.items())}, sort_keys=True),
            force_profile_json=json.dumps(analysis.force_profile),
        )
        flags = [(f.name, f.detail, f.value) for f in analysis.flags]
    except EpisodeError as exc:
        row.update(status=_status_for(exc), error=exc.problem + (f" — {exc.fix}" if exc.fix else ""))
        flags = [(row["status"], row["error"], None)]
        damage = _damage_read_leniently(path, episode, row) if isinstance(exc, CorruptEpisodeError) else None
        if damage is not None and damage.damaged:
            return _damaged_row(path, row, damage)
    except Exception as exc:  # noqa: BLE001 - a scan must survive any bad file; the reason is stored
        row.update(status="error", error=f"{type(exc).__name__}: {exc}")
        flags = [("error", row["error"], None)]
    finally:
        if episode is not None:
            episode.close()
    return row, flags


def _episode_columns(episode: Episode) -> dict:
    info = episode.info
    return dict(episode_id=info.episode_id, task=info.task, operator=info.operator, rig=info.rig,
                hand_side=info.hand_side, start_time_ns=info.start_time_ns, duration_s=episode.duration_s,
                complete=int(episode.end_record is not None))


def _damage_read_leniently(path: str, episode: Episode | None, row: dict) -> DamageLog | None:
    """What is lost, from a read in the explicit lenient mode when the strict open already failed (None when even
    that cannot open the file: no summary, or a damaged episode record)."""
    if episode is not None:
        return episode.damage_report()
    try:
        with Episode(path, on_damage="skip") as lenient:
            row.update(_episode_columns(lenient))
            return lenient.damage_report()
    except EpisodeError:
        return None


def _damaged_row(path: str, row: dict, damage: DamageLog) -> tuple[dict, list[tuple[str, str, float | None]]]:
    """A damaged episode: status `corrupt`, what is lost (per topic, in `streams_json` and one `lost_messages`
    flag per topic) and what could still be read; never the quality analysis (it would judge a partial file)."""
    fix = f"run `adaptac-collect repair {path}` to keep every intact chunk"
    row.update(status=STATUS_CORRUPT, error=f"{damage.describe()} — {fix}")
    read = damage.read_in_full or {}
    row["streams_json"] = json.dumps({t: {"count": read.get(t, 0), "lost": n - read.get(t, 0), "expected": n}
                                      for t, n in sorted(damage.expected.items())}, sort_keys=True)
    flags = [(STATUS_CORRUPT, row["error"], float(damage.total_lost))]
    flags += [(FLAG_LOST_MESSAGES, f"{topic}: {n} of {damage.expected.get(topic, n)} messages lost in damaged "
                                   f"chunks", float(n)) for topic, n in damage.lost.items()]
    return row, flags


def _analyze_job(args) -> tuple[str, dict, list]:
    rel, absolute, quality = args
    row, flags = analyze_file(absolute, quality)
    return rel, row, flags


def find_index(path: os.PathLike | str, config: IndexConfig = IndexConfig()) -> Path | None:
    """The index file of the dataset holding `path` (a file or a folder): the nearest one above it."""
    path = Path(path).resolve()
    for folder in ([path] if path.is_dir() else []) + list(path.parents):
        candidate = folder / config.filename
        if candidate.is_file():
            return candidate
    return None


class CurationIndex:
    """The index of one dataset. `CurationIndex(root)` creates it when absent; `for_episode(path)` finds it."""

    def __init__(self, dataset_root: os.PathLike | str, config: IndexConfig = IndexConfig(), create: bool = True,
                 readonly: bool = False):
        """`readonly`: never write (readers such as the dataset builder; works on a read-only dataset mount)."""
        self.root = Path(dataset_root).resolve()
        self.config = config
        self.readonly = readonly
        if not self.root.is_dir():
            raise CurationError(f"{self.root} is not a folder; pass the dataset root (the folder holding the episodes)")
        self.path = self.root / config.filename
        if (readonly or not create) and not self.path.exists():
            raise IndexNotFoundError(f"no curation index at {self.path}; run `adaptac-collect index {self.root}`")
        self.db = self._connect()
        has_meta = self.db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone()
        if not has_meta or not readonly:
            if readonly:
                raise CurationError(f"{self.path} is not a curation index (no meta table); run "
                                    f"`adaptac-collect index {self.root}`")
            with self.transaction():  # CREATE IF NOT EXISTS: a no-op on an existing index, safe against a racer
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        self.db.execute(statement)
                self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)",
                                (str(INDEX_SCHEMA_VERSION),))
        version = int(self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])
        if version != INDEX_SCHEMA_VERSION:
            raise CurationError(f"{self.path} has index schema v{version}; this adaptac reads v{INDEX_SCHEMA_VERSION} "
                                f"(move it aside and run `adaptac-collect index {self.root}`; labels are in its "
                                f"`curation` table)")

    def _connect(self) -> sqlite3.Connection:
        timeout = self.config.busy_timeout_s
        if self.readonly:
            try:
                db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=timeout, isolation_level=None)
                db.execute("SELECT 1 FROM sqlite_master").fetchone()
            except sqlite3.OperationalError:
                # A WAL database on a read-only mount cannot create its -shm file: read it as immutable.
                db = sqlite3.connect(f"file:{self.path}?immutable=1", uri=True, isolation_level=None)
        else:
            db = sqlite3.connect(self.path, timeout=timeout, isolation_level=None)
            db.execute("PRAGMA journal_mode = WAL")  # readers never block the writer, nor it them
            db.execute("PRAGMA synchronous = NORMAL")
        db.row_factory = sqlite3.Row
        db.execute(f"PRAGMA busy_timeout = {int(timeout * 1000)}")
        return db

    @classmethod
    def for_episode(cls, episode_path: os.PathLike | str, config: IndexConfig = IndexConfig()) -> CurationIndex:
        found = find_index(episode_path, config)
        if found is None:
            raise IndexNotFoundError(f"no curation index ({config.filename}) in any folder above {episode_path}; run "
                                     f"`adaptac-collect index DATASET` on the dataset root first")
        return cls(found.parent, config, create=False)

    # ---- plumbing -----------------------------------------------------------------------------------------------
    def transaction(self):
        if self.readonly:
            raise CurationError(f"{self.path} is open read-only; open it without readonly=True to change it")
        index = self

        class _Transaction:
            def __enter__(self):
                index.db.execute("BEGIN IMMEDIATE")  # take the write lock now: no lost read-modify-write
                return index.db

            def __exit__(self, exc_type, *_):
                index.db.execute("ROLLBACK" if exc_type else "COMMIT")

        return _Transaction()

    def close(self) -> None:
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def relative(self, episode_path: os.PathLike | str) -> str:
        path = Path(episode_path)
        absolute = (path if path.is_absolute() else Path.cwd() / path).resolve()
        try:
            return absolute.relative_to(self.root).as_posix()
        except ValueError:
            raise CurationError(f"{episode_path} is not inside the dataset {self.root}") from None

    def absolute(self, relative: str) -> Path:
        return self.root / relative

    # ---- scanning -----------------------------------------------------------------------------------------------
    def episode_files(self) -> list[str]:
        out = []
        for path in self.root.rglob(self.config.episode_glob):
            rel = path.relative_to(self.root)
            if path.is_file() and not any(part.startswith(".") for part in rel.parts):
                out.append(rel.as_posix())
        return sorted(out)

    def scan(self, rebuild: bool = False, jobs: int = 1,
             progress: Callable[[str, str], None] | None = None) -> ScanReport:
        """Bring the derived tables up to date with the files. `rebuild`: forget every derived row first (labels,
        tags, notes and trims stay). `jobs` > 1 analyses episodes in that many processes."""
        started = time.perf_counter()
        report = ScanReport()
        if rebuild:
            with self.transaction() as db:
                db.execute("DELETE FROM flags")
                db.execute("DELETE FROM episodes")
        known = {r["path"]: r for r in self.db.execute(
            "SELECT path, size, mtime_ns, sha256, analyzer_version FROM episodes")}
        files = self.episode_files()
        pending: list[tuple[str, os.stat_result, str]] = []
        for rel in files:
            try:
                stat = self.absolute(rel).stat()
            except FileNotFoundError:
                continue  # removed while scanning
            row = known.get(rel)
            current = row is not None and row["analyzer_version"] == ROW_VERSION
            if current and row["size"] == stat.st_size and row["mtime_ns"] == stat.st_mtime_ns:
                report.unchanged += 1
                continue
            digest = file_sha256(self.absolute(rel), self.config.hash_block_bytes)
            if current and row["sha256"] == digest:
                with self.transaction() as db:
                    db.execute("UPDATE episodes SET size = ?, mtime_ns = ? WHERE path = ?",
                               (stat.st_size, stat.st_mtime_ns, rel))
                report.touched += 1
                continue
            (report.changed if row is not None else report.new).append(rel)
            pending.append((rel, stat, digest))
        for rel in sorted(set(known) - set(files)):
            with self.transaction() as db:
                db.execute("DELETE FROM flags WHERE path = ?", (rel,))
                db.execute("DELETE FROM episodes WHERE path = ?", (rel,))
            report.removed.append(rel)
        stats = {rel: (stat, digest) for rel, stat, digest in pending}
        jobs_args = [(rel, str(self.absolute(rel)), self.config.quality) for rel, _, _ in pending]
        if jobs > 1 and len(jobs_args) > 1:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                results: Iterable = pool.map(_analyze_job, jobs_args)
                for rel, row, flags in results:
                    self._store(rel, stats[rel], row, flags, report, progress)
        else:
            for args in jobs_args:
                rel, row, flags = _analyze_job(args)
                self._store(rel, stats[rel], row, flags, report, progress)
        report.seconds = time.perf_counter() - started
        return report

    def _store(self, rel, stat_digest, row, flags, report: ScanReport, progress) -> None:
        stat, digest = stat_digest
        row = dict(row, size=stat.st_size, mtime_ns=stat.st_mtime_ns, sha256=digest, indexed_at=time.time())
        values = [row.get(column) for column in _DERIVED]
        with self.transaction() as db:
            db.execute(f"INSERT OR REPLACE INTO episodes (path, {', '.join(_DERIVED)}) "
                       f"VALUES (?, {', '.join('?' * len(_DERIVED))})", [rel, *values])
            db.execute("DELETE FROM flags WHERE path = ?", (rel,))
            db.executemany("INSERT INTO flags (path, flag, detail, value) VALUES (?, ?, ?, ?)",
                           [(rel, name, detail, value) for name, detail, value in flags])
            _label_from_task_check(db, rel, row.get(TASK_OUTCOME_KEY))
        if row["status"] != STATUS_OK:
            report.damaged.append((rel, row["status"], row["error"]))
        if progress is not None:
            progress(rel, row["status"])

    # ---- curation -----------------------------------------------------------------------------------------------
    def _check_episode(self, episode_path) -> str:
        rel = self.relative(episode_path)
        if not self.absolute(rel).is_file():
            raise CurationError(f"{episode_path}: no such episode file")
        return rel

    def label(self, episode_path, label: str | None = None, tags: Iterable[str] = (), note: str | None = None,
              remove_tags: Iterable[str] = (), by: str | None = None) -> EpisodeRecord:
        """Set the label (success | failure | discard) and/or add tags and a note. Tags accumulate."""
        if label is not None and label not in LABELS:
            raise CurationError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
        rel = self._check_episode(episode_path)
        tags, remove_tags = [t.strip() for t in tags if t.strip()], set(remove_tags)
        with self.transaction() as db:
            current = db.execute("SELECT label, tags_json, note FROM curation WHERE path = ?", (rel,)).fetchone()
            old_tags = json.loads(current["tags_json"]) if current else []
            merged = [t for t in old_tags if t not in remove_tags] + [t for t in tags if t not in old_tags]
            db.execute(
                "INSERT INTO curation (path, label, tags_json, note, updated_at, updated_by) VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(path) DO UPDATE SET label = COALESCE(excluded.label, curation.label), "
                "tags_json = excluded.tags_json, note = COALESCE(excluded.note, curation.note), "
                "updated_at = excluded.updated_at, updated_by = excluded.updated_by",
                (rel, label, json.dumps(merged), note, time.time(), by or _user()))
        return self._get(rel)

    def clear_label(self, episode_path) -> None:
        rel = self.relative(episode_path)
        with self.transaction() as db:
            db.execute("UPDATE curation SET label = NULL, updated_at = ? WHERE path = ?", (time.time(), rel))

    def trim(self, episode_path, start_s: float | None, end_s: float | None, by: str | None = None) -> EpisodeRecord:
        """Store a non-destructive trim (seconds from the episode start); None clears that end."""
        rel = self._check_episode(episode_path)
        for name, value in (("start", start_s), ("end", end_s)):
            if value is not None and value < 0:
                raise CurationError(f"trim {name} must be >= 0 s, got {value}")
        if start_s is not None and end_s is not None and end_s <= start_s:
            raise CurationError(f"trim end ({end_s} s) must come after its start ({start_s} s)")
        duration = self.db.execute("SELECT duration_s FROM episodes WHERE path = ? AND status = ?",
                                   (rel, STATUS_OK)).fetchone()
        if duration is None:
            try:
                with Episode(self.absolute(rel)) as episode:
                    duration_s = episode.duration_s
            except EpisodeError as exc:
                raise CurationError(f"cannot trim a damaged episode: {exc}") from exc
        else:
            duration_s = duration[0]
        if start_s is not None and start_s >= duration_s:
            raise CurationError(f"trim start {start_s} s is at or past the end of this {duration_s:.2f} s episode")
        with self.transaction() as db:
            db.execute(
                "INSERT INTO curation (path, trim_start, trim_end, updated_at, updated_by) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT(path) DO UPDATE SET trim_start = excluded.trim_start, trim_end = excluded.trim_end, "
                "updated_at = excluded.updated_at, updated_by = excluded.updated_by",
                (rel, start_s, end_s, time.time(), by or _user()))
        return self._get(rel)

    # ---- queries ------------------------------------------------------------------------------------------------
    def _records(self, where: str = "", params: tuple = ()) -> list[EpisodeRecord]:
        rows = self.db.execute(
            "SELECT e.*, c.label, c.tags_json, c.note, c.trim_start, c.trim_end FROM episodes e "
            f"LEFT JOIN curation c ON c.path = e.path {where} ORDER BY e.path", params).fetchall()
        flags: dict[str, list] = {}
        for f in self.db.execute("SELECT path, flag, detail FROM flags ORDER BY id"):
            flags.setdefault(f["path"], []).append((f["flag"], f["detail"]))
        return [_record(r, flags.get(r["path"], [])) for r in rows]

    def get(self, episode_path) -> EpisodeRecord:
        """The record of an episode file (absolute, or relative to the working directory)."""
        return self._get(self.relative(episode_path))

    def _get(self, rel: str) -> EpisodeRecord:
        found = self._records("WHERE e.path = ?", (rel,))
        if found:
            return found[0]
        row = self.db.execute("SELECT * FROM curation WHERE path = ?", (rel,)).fetchone()
        record = EpisodeRecord(rel, indexed=False)
        if row is not None:
            record.label, record.tags, record.note = row["label"], json.loads(row["tags_json"]), row["note"]
            record.trim = _trim(row["trim_start"], row["trim_end"])
        return record

    def records(self, task: str | None = None, label: str | None = None, flag: str | None = None,
                status: str | None = None) -> list[EpisodeRecord]:
        """Indexed episodes, filtered: `label` is one of LABELS or 'unlabelled'."""
        if label is not None and label not in (*LABELS, UNLABELLED):
            raise CurationError(f"label filter must be one of {', '.join((*LABELS, UNLABELLED))}, got {label!r}")
        clauses, params = [], []
        if task is not None:
            clauses.append("e.task = ?")
            params.append(task)
        if label == UNLABELLED:
            clauses.append("c.label IS NULL")
        elif label is not None:
            clauses.append("c.label = ?")
            params.append(label)
        if status is not None:
            clauses.append("e.status = ?")
            params.append(status)
        if flag is not None:
            clauses.append("EXISTS (SELECT 1 FROM flags f WHERE f.path = e.path AND f.flag = ?)")
            params.append(flag)
        return self._records(("WHERE " + " AND ".join(clauses)) if clauses else "", tuple(params))

    def unlabelled(self) -> list[EpisodeRecord]:
        return self.records(label=UNLABELLED, status=STATUS_OK)


def _trim(start, end) -> tuple[float | None, float | None] | None:
    return None if start is None and end is None else (start, end)


def _record(row: sqlite3.Row, flags: list) -> EpisodeRecord:
    return EpisodeRecord(
        path=row["path"], status=row["status"], error=row["error"], task=row["task"], operator=row["operator"],
        duration_s=row["duration_s"], total_dropped=row["total_dropped"],
        worst_stamp_skew_ms=row["worst_stamp_skew_ms"], worst_align_skew_ms=row["worst_align_skew_ms"],
        tracking_loss_ratio=row["tracking_loss_ratio"],
        suggested_trim=_trim(row["suggested_trim_start"], row["suggested_trim_end"]),
        streams=json.loads(row["streams_json"]) if row["streams_json"] else {},
        force_profile=json.loads(row["force_profile_json"]) if row["force_profile_json"] else [],
        flags=flags, label=row["label"], tags=json.loads(row["tags_json"]) if row["tags_json"] else [],
        note=row["note"], trim=_trim(row["trim_start"], row["trim_end"]))


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


# ---- what every reader uses ------------------------------------------------------------------------------------------
def trim_for(episode_path: os.PathLike | str) -> tuple[float | None, float | None] | None:
    """The curated trim of an episode (seconds from its start), or None when it has none or no index exists."""
    found = find_index(episode_path)
    if found is None:
        return None
    with CurationIndex(found.parent, readonly=True) as index:
        try:
            rel = index.relative(episode_path)
        except CurationError:
            return None
        row = index.db.execute("SELECT trim_start, trim_end FROM curation WHERE path = ?", (rel,)).fetchone()
    return _trim(row["trim_start"], row["trim_end"]) if row is not None else None


def open_curated(episode_path: os.PathLike | str) -> Episode:
    """The episode with its curated trim applied (the whole episode when it has none)."""
    return Episode(episode_path, trim_s=trim_for(episode_path))


def curated_episodes(dataset_root: os.PathLike | str, label: str | None = "success"
                     ) -> list[tuple[Path, tuple[float | None, float | None] | None]]:
    """(path, trim) of the readable indexed episodes with this label (None: every label but discard, unlabelled
    included), in path order. Discarded episodes are never returned. Run `adaptac-collect index` first."""
    if label is not None and label not in LABELS:
        raise CurationError(f"label must be one of {', '.join(LABELS)} or None, got {label!r}")
    if label == "discard":
        raise CurationError("discarded episodes are never handed out for training; ask for success or failure")
    with CurationIndex(dataset_root, readonly=True) as index:
        records = index.records(label=label, status=STATUS_OK)
        return [(index.absolute(r.path), r.trim) for r in records if r.label != "discard"]
