"""The contract's read-only view of the curation index (`adaptac_collect.contract.curation`) against an index the
viewer's own indexing built from real recorded episodes: the same episodes and trims as `viewer.index`, no writes,
clear errors for a missing index or another schema, and the policy's dataset builder going through it (not the
viewer)."""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
import textwrap

import pytest
from test_viewer_support import record

from adaptac_collect.contract import curation
from adaptac_collect.contract.curation import (
    CuratedEpisode,
    CurationIndexMissing,
    CurationReadError,
    CurationSchemaError,
    curated_episode_paths,
    curated_episodes,
)

# a: success + trim, b: success, c: discard (with a trim), d: failure, e: unlabelled, cut: truncated + success
NAMES = ("task/a.mcap", "task/b.mcap", "task/c.mcap", "task/d.mcap", "other/e.mcap")


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    root = tmp_path_factory.mktemp("curation_template")
    first = record(root / NAMES[0], "synthetic", 1.2)
    for rel in NAMES[1:]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(first, root / rel)
    data = first.read_bytes()
    (root / "task/cut.mcap").write_bytes(data[: len(data) // 2])
    return root


@pytest.fixture
def dataset(template, tmp_path):
    from viewer.index import CurationIndex

    root = tmp_path / "dataset"
    shutil.copytree(template, root)
    with CurationIndex(root) as index:  # the viewer's own indexing writes the file
        report = index.scan()
        assert "task/cut.mcap" in [path for path, _, _ in report.damaged]
        a, b, c, d, _ = (root / rel for rel in NAMES)
        index.label(a, "success")
        index.label(b, "success")
        index.label(c, "discard")
        index.label(d, "failure")
        index.label(root / "task/cut.mcap", "success")
        index.trim(a, 0.25, 0.75)
        index.trim(c, 0.1, None)
        index.trim(d, None, 0.5)
    return root


def test_the_contract_reads_what_the_viewer_hands_out(dataset):
    from viewer.index import curated_episodes as viewer_curated

    a, b, _, d, e = (dataset / rel for rel in NAMES)
    assert curated_episodes(dataset) == [(a, (0.25, 0.75)), (b, None)]
    assert curated_episodes(dataset, label="failure") == [(d, (None, 0.5))]
    # None: every label but discard, unlabelled included; never the truncated (unreadable) one
    assert curated_episodes(dataset, label=None) == [(e, None), (a, (0.25, 0.75)), (b, None), (d, (None, 0.5))]
    for label in ("success", "failure", None):
        mine = curated_episodes(dataset, label=label)
        assert mine == viewer_curated(dataset, label=label), label
        assert all(isinstance(entry, CuratedEpisode) and entry.path.is_file() for entry in mine)
    assert curated_episode_paths(dataset) == [a, b]
    path, trim = curated_episodes(dataset)[0]  # unpacks like the viewer's pairs
    assert (path, trim) == (a, (0.25, 0.75))


def test_bad_labels_are_refused(dataset):
    with pytest.raises(CurationReadError, match="never handed out"):
        curated_episodes(dataset, label="discard")
    with pytest.raises(CurationReadError, match="label must be one of"):
        curated_episodes(dataset, label="unlabelled")


def test_reading_never_writes_and_does_not_wait_for_a_writer(dataset):
    index_file = dataset / curation.INDEX_FILENAME
    writer = sqlite3.connect(index_file, isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")
    writer.execute("UPDATE curation SET label = 'failure'")  # uncommitted: readers still see the old labels
    try:
        assert len(curated_episodes(dataset)) == 2
    finally:
        writer.execute("ROLLBACK")
        writer.close()
    before = index_file.read_bytes()  # the database itself (SQLite's -wal/-shm are its readers' shared state)
    curated_episodes(dataset, label=None)
    assert index_file.read_bytes() == before


def test_a_missing_index_names_the_command_that_builds_it(tmp_path):
    with pytest.raises(CurationIndexMissing, match="adaptac-collect index"):
        curated_episodes(tmp_path)
    assert not (tmp_path / curation.INDEX_FILENAME).exists()  # read-only: nothing was created
    with pytest.raises(CurationReadError, match="not a folder"):
        curated_episodes(tmp_path / "nowhere")


def test_another_schema_version_or_a_foreign_file_is_refused(dataset):
    index_file = dataset / curation.INDEX_FILENAME
    db = sqlite3.connect(index_file, isolation_level=None)
    db.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    db.close()
    with pytest.raises(CurationSchemaError, match="schema v2; this adaptac reads v1"):
        curated_episodes(dataset)
    db = sqlite3.connect(index_file, isolation_level=None)
    db.execute("DROP TABLE curation")
    db.close()
    with pytest.raises(CurationSchemaError, match="no curation table"):
        curated_episodes(dataset)
    index_file.unlink()
    for suffix in ("-wal", "-shm"):
        (dataset / (curation.INDEX_FILENAME + suffix)).unlink(missing_ok=True)
    index_file.write_bytes(b"not a database at all" * 100)
    with pytest.raises(CurationSchemaError, match="not a curation index"):
        curated_episodes(dataset)


def test_constants_agree_with_the_viewer():
    from viewer.config import IndexConfig
    from viewer.index import INDEX_SCHEMA_VERSION, LABELS, STATUS_OK

    assert curation.INDEX_FILENAME == IndexConfig().filename
    assert curation.INDEX_SCHEMA_VERSION == INDEX_SCHEMA_VERSION
    assert curation.LABELS == LABELS and curation.STATUS_OK == STATUS_OK


def test_the_policy_dataset_builder_resolves_a_dataset_root_without_the_viewer(dataset):
    code = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from policy.data.dataset import resolve_episodes
        root = Path({str(dataset)!r})
        got = resolve_episodes(root)
        assert got == [(root / "task/a.mcap", (0.25, 0.75)), (root / "task/b.mcap", None)], got
        assert resolve_episodes(root, label="failure") == [(root / "task/d.mcap", (None, 0.5))]
        assert not [m for m in sys.modules if m == "viewer" or m.startswith("viewer.")], "policy imported the viewer"
        print("ok")
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stdout + result.stderr


def test_a_dataset_folder_with_uri_characters_in_its_name(dataset, tmp_path):
    odd = tmp_path / "runs #1? 100%"
    dataset.rename(odd)
    assert curated_episodes(odd) == [(odd / "task/a.mcap", (0.25, 0.75)), (odd / "task/b.mcap", None)]
