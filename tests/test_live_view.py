"""The live view (`--view`): a recorder tap that shows the session in Rerun while it records. Checked on a saved
stream read back with Rerun's own reader: the entities and the layout of `view` for the same episode, the robot hand
animated, the tactile heatmaps, the forces, the operator keypoints; and a view that cannot keep up drops its own
copies, never the recording's messages."""

from __future__ import annotations

import collections
import os
import sys
import time

import pytest

pytest.importorskip("rerun", reason="the live view needs rerun-sdk (pip install 'adaptac[viewer]')")

from test_viewer_support import TeleopLikeController, blueprint_origins, rrd_rows, sim_controller  # noqa: E402

from adaptac_collect.contract import schema  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402
from adaptac_collect.session.recorder import RecorderConfig  # noqa: E402
from adaptac_collect.session.rigs import build_sim_rig  # noqa: E402
from adaptac_collect.session.runner import EpisodeSetup, SessionConfig, SessionRunner  # noqa: E402
from retarget.tactile_layout import PAD_NAMES  # noqa: E402
from viewer import entities as E  # noqa: E402
from viewer.live import LiveView, LiveViewConfig  # noqa: E402
from viewer.view import save_rrd  # noqa: E402

SECONDS = 2.0
# Live, depth is left out (its point cloud is the costliest part of a view): those are the only differences.
DEPTH_ONLY = (E.depth_entity("main"), E.pointcloud_entity("main"))


def record_with_view(tmp_path, view: LiveView):
    rig = build_sim_rig()
    controller = TeleopLikeController(sim_controller())
    runner = SessionRunner(lambda _index: EpisodeSetup(rig, controller), task="live", operator="tester",
                           recorder_config=RecorderConfig(), config=SessionConfig(duration_s=SECONDS),
                           output=tmp_path / "live.mcap", quiet=True, taps=[view])
    try:
        return runner.run()[0].path
    finally:
        view.close()


@pytest.mark.slow
def test_the_live_view_shows_what_view_shows(tmp_path):
    saved = tmp_path / "live_rrd"
    view = LiveView(f"save:{saved}", announce=lambda _line: None)
    path = record_with_view(tmp_path, view)
    assert view.error is None and view.dropped == 0
    live_rrd = saved / "live.rrd"
    temporal, static, data = rrd_rows(live_rrd)
    with Episode(path) as episode:
        counts = {t: i.count for t, i in episode.topics().items()}
    offline_rrd = tmp_path / "offline.rrd"
    save_rrd(path, offline_rrd)
    offline_temporal, _, _ = rrd_rows(offline_rrd)

    def entities(rows, keep=lambda e: True):
        return {entity for (entity, _column) in rows if keep(entity)}

    not_depth = lambda e: e.strip("/") not in DEPTH_ONLY  # noqa: E731
    assert entities(temporal) == entities(offline_temporal, not_depth)  # the same entities as `view`
    live_layout, offline_layout = blueprint_origins(live_rrd), blueprint_origins(offline_rrd)
    assert live_layout == {o for o in offline_layout if not_depth(o)}  # and the same layout
    # The 100 Hz streams at the view's rate, camera colour at its own (the recording keeps every sample): each
    # sample shown animates every hand link, reaches every heatmap and the force plot.
    config = LiveViewConfig()

    def thinned(rows: int, topic: str, rate_hz: float) -> bool:
        most = SECONDS * rate_hz + 1
        return 0.6 * most <= rows <= most < counts[topic]

    rows = collections.Counter({entity: n for (entity, column), n in temporal.items()})
    hand_links = [e for e in rows if e.startswith(E.HAND + "/") and e.count("/") == E.HAND.count("/") + 1]
    hand_rows = rows[hand_links[0]]
    assert thinned(hand_rows, schema.TOPIC_HAND_STATE, config.stream_rate_hz)
    assert all(rows[e] == hand_rows for e in hand_links)
    tactile_rows = temporal[(E.plot_entity("tactile", "net_force"), "Scalars:scalars")]
    assert thinned(tactile_rows, schema.TOPIC_TACTILE, config.stream_rate_hz)
    for pad in PAD_NAMES:
        assert temporal[(E.heatmap_entity(pad), "Image:buffer")] == tactile_rows
    assert thinned(temporal[(E.TCP, "Transform3D:translation")], schema.TOPIC_ARM_STATE, config.stream_rate_hz)
    assert temporal[(E.OPERATOR_SKELETON, "Points3D:positions")] == counts[schema.TOPIC_OPERATOR_HAND]  # 30 Hz: all
    assert thinned(temporal[(E.color_entity("main"), "EncodedImage:blob")], "/camera/main/color",
                   config.camera_rate_hz)


class StalledView(LiveView):
    """A view whose feeder is stuck (a viewer that does not take data): its queue fills up."""

    def _run(self) -> None:
        while not self._closing:
            time.sleep(0.01)

    def close(self) -> None:
        self._closing = True
        self._thread.join()
        self.process.kill()


def test_a_view_that_cannot_keep_up_drops_its_own_copies_only(tmp_path):
    view = StalledView.__new__(StalledView)
    view._closing = False
    LiveView.__init__(view, f"save:{tmp_path / 'never'}", LiveViewConfig(queue_messages=50),
                      announce=lambda _line: None)
    path = record_with_view(tmp_path, view)
    with Episode(path) as episode:
        assert episode.end_record["total_dropped"] == "0"
        tactile = episode.topics()[schema.TOPIC_TACTILE].count
    assert tactile == SECONDS * 100  # lockstep: every tactile frame recorded
    assert view.dropped > 0 and view.shown == 0


# Threads Rerun names and starts for a recording stream and its sink (the batcher, the stream's own, the file sink).
RERUN_THREADS = ("ChunkBatcher::c", "RecordingStream", "file_writer")


def rerun_threads() -> int:
    """How many of Rerun's recording threads this (the test's, the recorder's) process runs now."""
    tasks = os.listdir("/proc/self/task")
    return sum(open(f"/proc/self/task/{tid}/comm").read().strip() in RERUN_THREADS for tid in tasks
               if os.path.exists(f"/proc/self/task/{tid}/comm"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process's threads from /proc")
def test_the_recorders_process_runs_none_of_the_views_rerun_work(tmp_path):
    """Every Python thread of the recorder's process shares its GIL with the device loops, which stamp samples only
    once they hold it. The view in that process held the GIL for most of each flush, Rerun's threads took it too, and
    whenever a holder lost its core the device loops waited: stalls of 11-34 ms (BENCHMARKS.md). The view's Rerun
    recording runs in its own process: none of Rerun's recording threads start in this one."""
    before = rerun_threads()
    view = LiveView(f"save:{tmp_path / 'rrd'}", announce=lambda _line: None)
    assert view.process.pid != os.getpid()
    path = record_with_view(tmp_path, view)  # closes the view
    assert view.error is None and view.shown > 0
    assert (tmp_path / "rrd" / f"{path.stem}.rrd").stat().st_size > 0  # the view's process did record the episode
    assert rerun_threads() == before
