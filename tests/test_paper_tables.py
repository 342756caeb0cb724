"""benchmarks/paper_tables.py without training: its plan (every table's rows, shared cells once), the tables it
renders from row results (pooled over seeds, Wilson intervals, the paper's figures beside), and the unseen objects of
the generalisation table (each a valid scene of its task)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import paper_tables  # noqa: E402

sys.path.remove(str(REPO / "benchmarks"))


def test_the_plan_covers_every_table_and_runs_shared_cells_once():
    rows = paper_tables.plan(paper_tables.TABLES, seeds=[0, 1], tasks=paper_tables.TASKS)
    keys = [r.key for r in rows]
    assert len(keys) == len(set(keys))
    # main 4 x 3, fusion adds 2 x 3, ffpg adds 2 on flip, generalisation 5 objects x 3 tasks; per seed
    assert len(rows) == 2 * (12 + 6 + 2 + 15)
    assert {r.task for r in rows if r.variant == "ours_wo_ffg_w_ofg"} == {"flip"}
    assert sum(r.unseen is not None for r in rows) == 2 * 15


def test_the_gpu_command_runs_on_cpus_with_device_cpu(tmp_path, capsys):
    """`--mode gpu --device cpu`: the full-size path (torchrun) with training and evaluation on the CPU, so it can be
    smoke-run on a machine without a GPU; without --device the GPU mode trains and evaluates on cuda."""
    assert "device=cuda" in paper_tables.MODES["gpu"].train_overrides and paper_tables.MODES["gpu"].device == "cuda"
    on_cpu = paper_tables.with_device(paper_tables.MODES["gpu"], "cpu")
    assert on_cpu.device == "cpu" and "device=cpu" in on_cpu.train_overrides
    assert not any(o == "device=cuda" for o in on_cpu.train_overrides)
    assert paper_tables.with_device(paper_tables.MODES["cpu"], None) == paper_tables.MODES["cpu"]
    paper_tables.main(["--mode", "gpu", "--device", "cpu", "--nproc", "2", "--tables", "main", "--tasks", "flip",
                       "--train-steps", "2", "--work", str(tmp_path), "--dry-run"])
    printed = capsys.readouterr().out
    train = [line for line in printed.splitlines() if "-m policy.train" in line]
    assert len(train) == 4 and all("--nproc_per_node=2" in line and "device=cpu" in line for line in train)
    assert all("tactile_pretraining.steps=2" in line for line in train)  # a smoke run does not pretrain for long
    evals = [line for line in printed.splitlines() if " eval --task flip" in line]
    assert len(evals) == 4 and all("--device cpu" in line for line in evals)


def _result(variant, task, seed, successes, trials=10, ael=200.0, unseen=None):
    return {"row": {"table": "x", "variant": variant, "task": task, "seed": seed, "unseen": unseen},
            "successes": successes, "trials": trials, "ael": ael}


def test_tables_pool_seeds_and_show_the_paper_beside_ours(tmp_path):
    results = [_result("ours", "flip", 0, 9, ael=100.0), _result("ours", "flip", 1, 7, ael=140.0),
               _result("rise", "flip", 0, 4), _result("ours", "flip", 0, 3, trials=4, unseen=0)]
    markdown = paper_tables.render_markdown(results)
    main_ours = next(line for line in markdown.splitlines() if line.startswith("| Ours |"))
    assert "80 % [58-92] (16/20) / 90 %" in main_ours  # two seeds pooled: 16 of 20, Wilson 58-92 %
    assert "not run / 100 %" in main_ours  # open box never ran
    ffpg_ours = [line for line in markdown.splitlines() if line.startswith("| Ours |")][2]
    assert "| 120 | 90 % | 113 |" in ffpg_ours  # the AEL of the pooled trials, the paper's 113 beside
    generalization = markdown.split("Unseen objects")[1]
    assert "75 % [30-95] (3/4) / 65 %" in generalization  # only the unseen-object row counts here
    png = paper_tables.render_png(results, tmp_path / "t.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("task", paper_tables.TASKS)
def test_every_unseen_object_is_a_valid_scene_of_its_task(task):
    from adaptac_collect import config_io
    from adaptac_collect.session.record_config import load_record_config
    from adaptac_collect.sim import SimRig, SimRigConfig
    from adaptac_collect.sim.tasks import make_task

    objects = paper_tables.unseen_objects()[task]
    assert len(objects) == 5
    names = set()
    for k, spec in enumerate(objects):
        config = config_io.from_dict(type(load_record_config(None, [])), {"task": {"name": task, **spec}})
        task_object = make_task(config.task)
        sim = task_object.rig_config(SimRigConfig(camera_enabled=False), 300_000 + k)
        assert task_object.in_workspace((sim.objects or sim.hinged_boxes)[0].position)
        if k == 0:  # one scene per task compiled and judged (MuJoCo compiles each in ~0.5 s)
            with SimRig(sim) as rig:
                assert task_object.goal(rig, task_object.object_state(rig))[0] is False  # the start is no success
        names.add(str(spec))
    assert len(names) == 5


def test_runs_sharing_a_work_folder_put_off_a_row_another_run_holds(tmp_path):
    """One run per core on the same --work: a row held by another run (its lock file taken) is done last."""
    import argparse
    import fcntl

    args = argparse.Namespace(work=str(tmp_path), demos=None, trials=None, dry_run=False)
    runner = paper_tables.Runner(args, paper_tables.MODES["cpu"])
    rows = paper_tables.plan(["main"], seeds=[0], tasks=["open_box"])
    done: list[str] = []
    runner.evaluate = lambda row: done.append(row.key)
    held = rows[0].key
    (tmp_path / "locks").mkdir()
    with open(tmp_path / "locks" / f"{held}.lock", "w") as other_run:
        fcntl.flock(other_run, fcntl.LOCK_EX)
        import threading

        worker = threading.Thread(target=runner.run_rows, args=(rows,))
        worker.start()
        for _ in range(3000):  # the other rows go on while the held one waits (no wall-clock goal: a guard)
            if len(done) == len(rows) - 1:
                break
            worker.join(0.01)
        assert len(done) == len(rows) - 1, f"rows stopped behind the held one: {done}"
        assert held not in done  # the other run still has it: waited for at the end, not run twice at once
        fcntl.flock(other_run, fcntl.LOCK_UN)
    worker.join(10)
    assert done == [r.key for r in rows[1:]] + [held]
