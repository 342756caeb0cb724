"""The curation index on real episodes: damaged files among good ones, incremental scans, idempotent rebuilds, two
real processes labelling at once, labels, trims, review at the terminal, the HTML report."""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from test_viewer_support import record, run_cli

from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.repair import repair
from mcap_chunks import complete_chunk_messages
from viewer.index import (
    CurationError,
    CurationIndex,
    IndexNotFoundError,
    curated_episodes,
    open_curated,
    trim_for,
)

GOOD = ("pick_cube/a.mcap", "pick_cube/b.mcap", "pour/c.mcap")
DAMAGED = {"pick_cube/cut.mcap": "truncated", "pick_cube/flipped.mcap": "corrupt", "pour/notes.mcap": "foreign",
           "pour/empty.mcap": "foreign"}


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    root = tmp_path_factory.mktemp("template")
    for rel, task, operator in zip(GOOD, ("pick_cube", "pick_cube", "pour"), ("alice", "bob", "alice")):
        record(root / rel, "synthetic", 2.2, task=task, operator=operator)
    data = (root / GOOD[0]).read_bytes()
    (root / "pick_cube/cut.mcap").write_bytes(data[: len(data) * 6 // 10])
    flipped = bytearray(data)
    middle = len(flipped) // 2
    flipped[middle:middle + 64] = bytes(b ^ 0xFF for b in flipped[middle:middle + 64])
    (root / "pick_cube/flipped.mcap").write_bytes(bytes(flipped))
    (root / "pour/notes.mcap").write_text("operator notes, not an episode")
    (root / "pour/empty.mcap").write_bytes(b"")
    return root


@pytest.fixture
def dataset(template, tmp_path):
    root = tmp_path / "dataset"
    shutil.copytree(template, root)
    return root


def _derived_rows(index_path) -> list[tuple]:
    db = sqlite3.connect(index_path)
    columns = [r[1] for r in db.execute("PRAGMA table_info(episodes)") if r[1] != "indexed_at"]
    rows = db.execute(f"SELECT {', '.join(columns)} FROM episodes ORDER BY path").fetchall()
    flags = db.execute("SELECT path, flag, detail, value FROM flags ORDER BY path, flag, detail").fetchall()
    db.close()
    return rows + flags


def test_scan_records_damaged_files_with_the_reason_and_indexes_the_rest(dataset):
    result = run_cli("index", dataset)
    assert "7 episodes; 7 new" in result.stdout
    for rel, status in DAMAGED.items():
        assert f"{status}: {rel}:" in result.stdout
    with CurationIndex(dataset, create=False) as index:
        records = {r.path: r for r in index.records()}
    assert set(records) == set(GOOD) | set(DAMAGED)
    for rel in GOOD:
        r = records[rel]
        assert r.status == "ok" and r.flags == [] and 0 < r.duration_s <= 2.2 + 0.5  # a 2.2 s wall-clock recording
        assert r.total_dropped == 0 and r.force_profile
        with Episode(dataset / rel) as episode:  # the index's counts are the file's, whatever the machine's speed
            tactile = [s.publish_time_ns for s in episode.messages(["/tactile"], decode=False)]
            colour = sum(1 for _ in episode.messages(["/camera/main/color"], decode=False))
        assert r.streams["/tactile"]["count"] == len(tactile) and r.streams["/camera/main/color"]["count"] == colour
        assert set(np.diff(tactile)) == {10_000_000}  # the synthetic source's device stamps: exactly 100 Hz
    assert (records["pick_cube/a.mcap"].task, records["pick_cube/a.mcap"].operator) == ("pick_cube", "alice")
    assert "truncated" in records["pick_cube/cut.mcap"].error and "adaptac-collect repair" in \
        records["pick_cube/cut.mcap"].error
    # the damaged episode is recorded as damaged with exactly what is lost, topic by topic: the original's counts
    # minus what the mcap library's own reader gets from the chunks that still pass their CRC
    flipped = records["pick_cube/flipped.mcap"]
    with Episode(dataset / GOOD[0]) as original:
        counts = {t: i.count for t, i in original.topics().items()}
    readable = complete_chunk_messages(dataset / "pick_cube/flipped.mcap")
    lost = {t: n - readable.get(t, 0) for t, n in counts.items() if n != readable.get(t, 0)}
    assert lost and flipped.status == "corrupt" and "damaged chunk" in flipped.error
    assert f"{sum(lost.values())} of {sum(counts.values())} messages lost" in flipped.error
    assert {t: s["lost"] for t, s in flipped.streams.items() if s["lost"]} == lost
    assert {t: s["count"] for t, s in flipped.streams.items() if s["count"]} == readable
    assert sorted(detail.split(":")[0] for flag, detail in flipped.flags if flag == "lost_messages") == sorted(lost)
    assert flipped.task == "pick_cube"  # what could be read is kept
    assert "not an MCAP file" in records["pour/notes.mcap"].error and "empty file" in records["pour/empty.mcap"].error
    for rel, status in DAMAGED.items():
        assert records[rel].flags[0][0] == status
    listing = run_cli("ls", dataset).stdout
    assert "pick_cube/flipped.mcap  corrupt" in listing and "7 episode(s)" in listing
    # a repaired copy of the truncated file is indexed as readable but incomplete
    repair(dataset / "pick_cube/cut.mcap", dataset / "pick_cube/cut_repaired.mcap")
    run_cli("index", dataset)
    with CurationIndex(dataset, create=False) as index:
        repaired = index.get(dataset / "pick_cube/cut_repaired.mcap")
    assert repaired.status == "ok" and "incomplete" in [f for f, _ in repaired.flags]


def test_incremental_scans_and_rebuilds_are_idempotent(dataset):
    with CurationIndex(dataset) as index:
        first = index.scan()
        assert len(first.new) == 7 and len(first.damaged) == 4
        index.label(dataset / GOOD[0], "success", tags=["keep"])
        again = index.scan()
        assert (again.new, again.changed, again.unchanged, again.removed) == ([], [], 7, [])
        rows = _derived_rows(index.path)
        # a touched file (same bytes) is re-hashed, not re-analysed
        stat = (dataset / GOOD[1]).stat()
        import os

        os.utime(dataset / GOOD[1], ns=(stat.st_atime_ns, stat.st_mtime_ns + 5_000_000_000))
        touched = index.scan()
        assert touched.touched == 1 and not touched.changed
        # new content under the same name is re-analysed; a deleted file leaves the index
        shutil.copy(dataset / GOOD[2], dataset / GOOD[1])
        (dataset / "pour/empty.mcap").unlink()
        changed = index.scan()
        assert changed.changed == [GOOD[1]] and changed.removed == ["pour/empty.mcap"]
        assert index.get(dataset / GOOD[1]).task == "pour"
        after_changes = _derived_rows(index.path)
        assert after_changes != rows
    # rebuilding from scratch (in two processes) gives exactly the incremental result, and keeps curation
    run_cli("index", dataset, "--rebuild", "--jobs", "2")
    assert _derived_rows(dataset / "adaptac_index.sqlite") == after_changes
    run_cli("index", dataset, "--rebuild")
    assert _derived_rows(dataset / "adaptac_index.sqlite") == after_changes
    with CurationIndex(dataset, create=False) as index:
        kept = index.get(dataset / GOOD[0])
    assert kept.label == "success" and kept.tags == ["keep"]


def test_rows_an_older_adaptac_called_ok_are_re_derived(dataset):
    """An index written before the integrity checks listed a damaged episode as ok: a re-scan must not trust it."""
    with CurationIndex(dataset) as index:
        index.scan()
        with index.transaction() as db:  # what the old scan stored: ok, analysed by quality checks v1
            db.execute("UPDATE episodes SET status = 'ok', error = NULL, analyzer_version = 1 WHERE path = ?",
                       ("pick_cube/flipped.mcap",))
        again = index.scan()
        assert again.changed == ["pick_cube/flipped.mcap"]
        assert index.get(dataset / "pick_cube/flipped.mcap").status == "corrupt"


LABELLER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from viewer.index import CurationIndex
    go, who, rounds, episodes = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4:]
    while not go.exists():
        time.sleep(0.001)
    for i in range(rounds):
        for episode in episodes:
            with CurationIndex.for_episode(episode) as index:  # a fresh connection each time, like a CLI call
                index.label(episode, "success" if who == "A" else None, tags=[f"{who}{i}"], note=f"{who} was here")
    print("done", who)
""")


def test_two_processes_labelling_at_once_lose_no_label(dataset, tmp_path):
    run_cli("index", dataset)
    script, go, rounds = tmp_path / "labeller.py", tmp_path / "go", 40
    script.write_text(LABELLER)
    episodes = [str(dataset / rel) for rel in GOOD]
    workers = [subprocess.Popen([sys.executable, str(script), str(go), who, str(rounds), *episodes],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for who in ("A", "B")]
    time.sleep(1.0)  # both interpreters up and polling
    go.touch()
    with CurationIndex(dataset, create=False) as index:
        index.scan(rebuild=True)  # a rebuild running meanwhile must not disturb curation either
    outputs = [w.communicate(timeout=120) for w in workers]
    for worker, (out, err) in zip(workers, outputs):
        assert worker.returncode == 0, err
    with CurationIndex(dataset, create=False) as index:
        for episode in episodes:
            record = index.get(episode)
            assert record.label == "success"
            assert sorted(record.tags) == sorted(f"{who}{i}" for who in "AB" for i in range(rounds))
            assert record.note in ("A was here", "B was here")


def test_label_trim_and_ls_from_the_cli(dataset):
    run_cli("index", dataset)
    a, b, c = (dataset / rel for rel in GOOD)
    out = run_cli("label", a, b, "--success", "--tag", "clean", "--tag", "fast", "--note", "good grasp").stdout
    assert "pick_cube/a.mcap: success  tags clean,fast" in out
    run_cli("label", b, "--failure", "--untag", "fast")
    run_cli("label", c, "--discard")
    assert "trim 0.5..1.8" in run_cli("trim", a, "--start", "0.5", "--end", "1.8").stdout
    listing = run_cli("ls", dataset, "--label", "success").stdout
    assert "pick_cube/a.mcap" in listing and "0.5..1.8" in listing and "1 episode(s)" in listing
    assert "pour/c.mcap" in run_cli("ls", dataset, "--task", "pour", "--label", "discard").stdout
    assert "4 episode(s)" in run_cli("ls", dataset, "--label", "unlabelled").stdout  # the 4 damaged files
    assert "0 episode(s)" in run_cli("ls", dataset, "--flag", "dropped_frames").stdout
    with CurationIndex(dataset, create=False) as index:
        assert index.get(b).tags == ["clean"] and index.get(b).label == "failure"
        assert index.get(b).note == "good grasp"
    for args, message in (((a, "--start", "1.5", "--end", "1.0"), "must come after its start"),
                          ((a, "--start", "9"), "past the end"),
                          ((a, "--start", "-1"), "must be >= 0"),
                          ((a,), "give --start and/or --end")):
        result = run_cli("trim", *args, check=False)
        assert result.returncode == 1 and message in result.stderr, result.stderr
    result = run_cli("label", dataset / "pick_cube/missing.mcap", "--success", check=False)
    assert result.returncode == 1 and "no such episode file" in result.stderr
    result = run_cli("label", a, check=False)
    assert result.returncode == 1 and "nothing to do" in result.stderr
    assert run_cli("trim", a, "--clear").stdout.strip().endswith("none (whole episode)")


def test_readers_honour_trims_and_the_dataset_builder_gets_curated_episodes(dataset, tmp_path):
    a, b, c = (dataset / rel for rel in GOOD)
    assert trim_for(a) is None  # no index yet
    with pytest.raises(IndexNotFoundError, match="adaptac-collect index"):
        curated_episodes(dataset)
    with CurationIndex(dataset) as index:
        index.scan()
        index.label(a, "success")
        index.label(b, "success")
        index.label(c, "discard")
        index.trim(a, 0.5, 1.5)
        index.trim(c, 0.2, None)
    assert trim_for(a) == (0.5, 1.5) and trim_for(b) is None and trim_for(tmp_path / "elsewhere.mcap") is None
    with open_curated(a) as episode, Episode(a) as whole:
        start, end = episode.window_ns
        assert (start - whole.start_ns) / 1e9 == pytest.approx(0.5) and (end - whole.start_ns) / 1e9 == \
            pytest.approx(1.5)
        assert 90 <= sum(1 for _ in episode.messages("/tactile")) <= 110
    assert curated_episodes(dataset) == [(a, (0.5, 1.5)), (b, None)]
    assert curated_episodes(dataset, label=None) == [(a, (0.5, 1.5)), (b, None)]  # never the discarded one
    assert curated_episodes(dataset, label="failure") == []
    with pytest.raises(CurationError, match="never handed out"):
        curated_episodes(dataset, label="discard")
    # readers never wait for a writer (WAL), and a read-only handle refuses to write
    writer = sqlite3.connect(dataset / "adaptac_index.sqlite", isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")
    writer.execute("UPDATE curation SET note = 'in progress'")
    started = time.monotonic()
    assert trim_for(a) == (0.5, 1.5) and len(curated_episodes(dataset)) == 2
    assert time.monotonic() - started < 2.0
    writer.execute("ROLLBACK")
    writer.close()
    with CurationIndex(dataset, readonly=True) as index, pytest.raises(CurationError, match="read-only"):
        index.label(a, "failure")


def test_review_walks_the_unlabelled_episodes_at_the_terminal(dataset):
    run_cli("index", dataset)
    answers = "?\ntag shiny\ns\nt 0.4 -\nnote slipped at the end\nf\nn\n\n"
    result = run_cli("review", dataset, "--no-viewer", input=answers)
    out = result.stdout
    assert "3 unlabelled episode(s)" in out and out.index("pick_cube/a.mcap") < out.index("pick_cube/b.mcap")
    assert "-> success" in out and "-> failure" in out and "labelled 2, skipped 1" in out
    with CurationIndex(dataset, create=False) as index:
        a, b, c = (index.get(dataset / rel) for rel in GOOD)
    assert (a.label, a.tags) == ("success", ["shiny"])
    assert (b.label, b.trim, b.note) == ("failure", (0.4, None), "slipped at the end")
    assert c.label is None
    again = run_cli("review", dataset, "--no-viewer", input="q\n").stdout
    assert "1 unlabelled episode(s)" in again and "(stopped early)" in again


def test_report_is_a_self_contained_html_page(dataset):
    run_cli("index", dataset)
    run_cli("label", dataset / GOOD[0], "--success")
    run_cli("label", dataset / GOOD[2], "--failure")
    out = run_cli("report", dataset).stdout
    page = (dataset / "curation_report.html").read_text()
    assert f"wrote {dataset / 'curation_report.html'}" in out
    assert page.startswith("<!DOCTYPE html>") and page.count("<svg") == 5 and "<script" not in page
    for title in ("Episode durations", "Labels per task", "Force profiles", "Dropped samples per episode",
                  "Episodes per quality flag"):
        assert title in page
    for rel in (*GOOD, *DAMAGED):
        assert rel in page
    assert "7 episodes (4 damaged)" in page and "1 success, 1 failure, 0 discard, 1 unlabelled" in page
    assert page.count("<polyline") == 3  # one force profile per readable episode
