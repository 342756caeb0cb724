"""Recorder throughput on this machine: synthetic 1280x720 RGB-D at 30 Hz, tactile/hand/arm at 100 Hz.

    python benchmarks/recorder.py                 # 60 s, the figures in BENCHMARKS.md
    python benchmarks/recorder.py --seconds 10    # quicker
    python benchmarks/recorder.py --no-sim        # skip the sim rig's real-time factor

Goals (issue 2): 0 drops, <= 1 core of CPU, worst inter-stream skew <= 5 ms; MB per minute reported. Also the simulated
rig's real-time factor (physics + 30 Hz camera) and its physics-only rate.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from adaptac_collect.contract import schema  # noqa: E402
from adaptac_collect.devices.synthetic import SyntheticRigConfig  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402
from adaptac_collect.session.recorder import Recorder  # noqa: E402
from adaptac_collect.session.rigs import build_synthetic_rig, new_episode_info  # noqa: E402

SENSOR_TOPICS = ("/camera/main/color", "/camera/main/depth", schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE,
                 schema.TOPIC_ARM_STATE)


def bench_recorder(seconds: float, out_dir: Path) -> dict:
    rig = build_synthetic_rig(SyntheticRigConfig())
    info = new_episode_info("benchmark", "benchmark", rig)
    recorder = Recorder(out_dir / "bench.mcap", info, rig.devices, None, calibration=rig.calibration,
                        robot=rig.robot, static_transforms=rig.static_transforms)
    cpu0, wall0 = time.process_time(), time.monotonic()
    path = recorder.run(seconds)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    size_mb = path.stat().st_size / 1e6
    with Episode(path) as episode:
        topics = episode.topics()
        stats = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message
        drops = sum(s.dropped + s.device_dropped for s in stats.streams)
        realtime = (episode.end_record or {}).get("realtime_device_loops", "unknown")
        latency = {t: [] for t in SENSOR_TOPICS}
        for sample in episode.messages(list(SENSOR_TOPICS), decode=False):
            latency[sample.topic].append(sample.log_time_ns - sample.publish_time_ns)
    worst = {t: max(v) / 1e6 for t, v in latency.items()}
    p99 = {t: float(np.percentile(v, 99)) / 1e6 for t, v in latency.items()}
    return {
        "seconds": wall, "cpu_cores": cpu / wall, "drops": drops, "mb_per_min": size_mb / wall * 60,
        "size_mb": size_mb, "realtime": realtime, "counts": {t: topics[t].count for t in SENSOR_TOPICS},
        "rates": {t: topics[t].rate_hz for t in SENSOR_TOPICS},
        "worst_skew_ms": max(worst.values()), "worst_by_topic": worst, "p99_by_topic": p99,
    }


def bench_sim(seconds: float) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from adaptac_collect.sim import SimRig, SimRigConfig

    results = {}
    config = SimRigConfig()
    rig = SimRig(config)
    start = time.monotonic()
    rig.advance(seconds)  # lockstep: physics + camera + sensors as fast as the CPU allows
    results["lockstep_rtf"] = seconds / (time.monotonic() - start)
    rig.close()
    physics = SimRig(config)
    steps = int(seconds / physics.model.opt.timestep)
    import mujoco

    start = time.monotonic()
    for _ in range(steps):
        mujoco.mj_step(physics.model, physics.data)
    results["physics_only_rtf"] = seconds / (time.monotonic() - start)
    results["physics_hz"] = 1.0 / physics.model.opt.timestep
    physics.close()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--no-sim", action="store_true")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores, {platform.processor() or platform.machine()}, no GPU used; "
          f"python {platform.python_version()}; {time.strftime('%Y-%m-%d')}")
    with tempfile.TemporaryDirectory() as tmp:
        r = bench_recorder(args.seconds, Path(tmp))
    print(f"\nrecorder, synthetic 1280x720 RGB-D 30 Hz + tactile/hand/arm 100 Hz, {r['seconds']:.1f} s")
    print(f"{'metric':34s} {'value':>12s} {'goal':>10s}")
    print(f"{'drops':34s} {r['drops']:12d} {'0':>10s}")
    print(f"{'CPU (cores)':34s} {r['cpu_cores']:12.2f} {'<= 1.0':>10s}")
    print(f"{'worst inter-stream skew (ms)':34s} {r['worst_skew_ms']:12.2f} {'<= 5':>10s}")
    print(f"{'MB per minute':34s} {r['mb_per_min']:12.0f} {'report':>10s}")
    print(f"device loops with SCHED_FIFO priority: {r['realtime']} (denied = no CAP_SYS_NICE: skew then grows)")
    print(f"\n{'topic':24s} {'count':>7s} {'rate Hz':>8s} {'p99 skew ms':>12s} {'max skew ms':>12s}")
    for topic in SENSOR_TOPICS:
        print(f"{topic:24s} {r['counts'][topic]:7d} {r['rates'][topic]:8.2f} {r['p99_by_topic'][topic]:12.2f} "
              f"{r['worst_by_topic'][topic]:12.2f}")
    if not args.no_sim:
        s = bench_sim(min(args.seconds, 10.0))
        print(f"\nsim rig (physics {s['physics_hz']:.0f} Hz, camera 30 Hz 640x480, sensors 100 Hz)")
        print(f"{'lockstep real-time factor':34s} {s['lockstep_rtf']:12.2f} {'>= 1':>10s}")
        print(f"{'physics-only real-time factor':34s} {s['physics_only_rtf']:12.2f}")


if __name__ == "__main__":
    main()
