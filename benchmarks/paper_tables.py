"""The AdapTac paper's tables reproduced on the simulated rig: demonstrations by the sim tasks' scripted experts,
every row's policy trained on them, evaluated closed loop on placements no demonstration used.

    python benchmarks/paper_tables.py                                  # CPU-sized, every table, training seed 0
    python benchmarks/paper_tables.py --tables main ffpg --seeds 0 1 2 # rows averaged over three training seeds
    python benchmarks/paper_tables.py --mode gpu --nproc 8             # full-size configs, training under torchrun
    python benchmarks/paper_tables.py --dry-run                        # the plan: what would run, what is done
    python benchmarks/paper_tables.py --mode gpu --device cpu --nproc 2 --tables main --tasks flip --demos 2 \
        --trials 1 --train-steps 2 --max-steps 10 --work /tmp/gpu_smoke # the GPU command's whole path, on CPUs
    python benchmarks/paper_tables.py --threads 1 & python benchmarks/paper_tables.py --threads 1 --reverse
                                                                       # one run per core on the same --work

Tables (paper section EXPERIMENTS): main (RISE, 3DTacDex-P, FoAR, Ours on Open Box, Reorientation, Flip), fusion
(Ours w/o FFPG & FGAF, Ours w/o FFPG, Ours), ffpg (the four force-prediction/guidance variants on Flip, with AEL),
generalization (Ours on 5 unseen objects x 4 poses per task, configs/paper/unseen_objects.yaml).

Everything goes through the CLI, as a user would run it: `record --rig sim --task T --episodes N` + `index` (the
experts' task check labels the demonstrations), `adaptac-train` (or `torchrun -m policy.train`) per (variant, task,
seed), `adaptac-collect eval` per row. Each step's product is kept under --work (demonstrations, checkpoints, one
result JSON per row and seed): an interrupted run continues where it stopped. Several runs may share one --work
(one per core, the second with --reverse): a row another run holds is put off to the end (then waited for, and
found done), and one task's demonstrations are recorded by one run while the others wait. The tables go to
--work/paper_tables.md (our success rate with its 95 % Wilson interval, the paper's beside it) and
--work/paper_tables.png.

--mode cpu: configs/paper/cpu_train.yaml (the tiny recipe) and cpu_sim.yaml (160 x 120 camera at 10 Hz), sized for
a 2-core machine; --mode gpu: configs/<variant>.yaml (the paper's full-size recipe, sim workspace crop) and
gpu_sim.yaml (640 x 480 at 30 Hz), training on --nproc GPUs.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TASKS = ("open_box", "reorient", "flip")
TASK_TITLES = {"open_box": "Open Box", "reorient": "Reorientation", "flip": "Flip"}
ROW_TITLES = {
    "rise": "RISE", "3dtacdex_p": "3DTacDex-P", "foar": "FoAR", "ours": "Ours",
    "ours_wo_ffpg_fgaf": "Ours w/o FFPG & FGAF", "ours_wo_ffpg": "Ours w/o FFPG",
    "ours_wo_ffp_ffg_w_ofp_ofg": "Ours w/o FFP & FFG, w OFP & OFG", "ours_wo_ffg_w_ofg": "Ours w/o FFG, w OFG",
}
FFPG_TITLES = {"ours_wo_ffpg": "Ours w/o FFP & FFG"}  # Table III's name for the observed-force-guided row
# The paper's figures (success %, and AEL for the FFP/FFG table), to print beside ours.
PAPER = {
    "main": {"rise": (90, 90, 40), "3dtacdex_p": (30, 60, 30), "foar": (20, 90, 40), "ours": (100, 90, 90)},
    "fusion": {"ours_wo_ffpg_fgaf": (30, 60, 30), "ours_wo_ffpg": (80, 70, 50), "ours": (100, 90, 90)},
    "ffpg": {"ours_wo_ffpg": (50, 221), "ours_wo_ffp_ffg_w_ofp_ofg": (70, 182), "ours_wo_ffg_w_ofg": (90, 166),
             "ours": (90, 113)},
    "generalization": {"ours": (85, 75, 65)},
}
TABLES = tuple(PAPER)
UNSEEN_OBJECTS = REPO / "configs" / "paper" / "unseen_objects.yaml"
POSES_PER_OBJECT = 4
EVAL_SEED = 100_000  # trial k of a row: EVAL_SEED + k (demonstrations use 0..demos-1)
UNSEEN_SEED = 300_000  # unseen object j, pose k: UNSEEN_SEED + 100 j + k


@dataclasses.dataclass(frozen=True)
class ModeConfig:
    train_config: str  # "{variant}" is replaced by the row's variant
    sim_config: Path
    demos: int
    trials: int
    train_overrides: tuple[str, ...]
    device: str


MODES = {
    "cpu": ModeConfig(str(REPO / "configs" / "paper" / "cpu_train.yaml"), REPO / "configs" / "paper" / "cpu_sim.yaml",
                      demos=20, trials=10, train_overrides=(), device="cpu"),
    "gpu": ModeConfig(str(REPO / "configs" / "{variant}.yaml"), REPO / "configs" / "paper" / "gpu_sim.yaml",
                      demos=30, trials=10, train_overrides=("data.workspace=sim", "device=cuda"), device="cuda"),
}


@dataclasses.dataclass(frozen=True)
class Row:
    """One (table, variant, task, seed) cell: a checkpoint trained on the task's demonstrations, evaluated."""

    table: str
    variant: str
    task: str
    seed: int
    unseen: int | None = None  # generalisation: the unseen object's index

    @property
    def key(self) -> str:
        unseen = f"__unseen{self.unseen}" if self.unseen is not None else ""
        return f"{self.variant}__{self.task}__seed{self.seed}{unseen}"


def with_device(mode: ModeConfig, device: str | None) -> ModeConfig:
    """`mode` with training (its `device=` override) and evaluation on `device` (None: as the mode says)."""
    if device is None:
        return mode
    overrides = tuple(o for o in mode.train_overrides if not o.startswith("device=")) + (f"device={device}",)
    return dataclasses.replace(mode, device=device, train_overrides=overrides)


def plan(tables, seeds, tasks) -> list[Row]:
    """The rows to evaluate; a (variant, task, seed) cell two tables share (Ours, Ours w/o FFPG) runs once."""
    rows = []
    for table in tables:
        for variant in PAPER[table]:
            for task in ("flip",) if table == "ffpg" else tasks:
                for seed in seeds:
                    if table == "generalization":
                        rows += [Row(table, variant, task, seed, j) for j in range(len(unseen_objects()[task]))]
                    else:
                        rows.append(Row(table, variant, task, seed))
    unique: dict[str, Row] = {}
    for row in rows:
        unique.setdefault(row.key, row)
    return list(unique.values())


def unseen_objects() -> dict:
    from adaptac_collect import config_io

    return config_io.load_file(UNSEEN_OBJECTS)


class Runner:
    def __init__(self, args, mode: ModeConfig):
        self.args, self.mode = args, mode
        self.work = Path(args.work).resolve()
        self.demos = args.demos or mode.demos
        self.trials = args.trials or mode.trials
        self.log_lines: list[str] = []

    def log(self, text: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {text}"
        print(line, flush=True)
        self.log_lines.append(line)

    def cli(self, *args: str, torchrun: bool = False) -> None:
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        if self.mode.device == "cpu":
            env.setdefault("OMP_NUM_THREADS", str(self.args.threads))
        if torchrun:
            command = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={self.args.nproc}",
                       "-m", "policy.train", *args]
        else:
            command = [sys.executable, "-m", *args]
        self.log("$ " + " ".join(command[2:] if not torchrun else command[2:]))
        if self.args.dry_run:
            return
        proc = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise SystemExit(f"failed: {' '.join(command)}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")

    @contextlib.contextmanager
    def lock(self, name: str, wait: bool = True):
        """An exclusive lock shared by the runs on this --work (released when the process dies): yields False when
        `wait` is off and another run holds it."""
        if self.args.dry_run:
            yield True
            return
        folder = self.work / "locks"
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / f"{name}.lock", "w") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def run_rows(self, rows: list[Row]) -> None:
        """Every row, in order; a row another run on this --work holds is put off to the end, then waited for."""
        deferred = []
        for row in rows:
            with self.lock(row.key, wait=False) as mine:
                if mine:
                    self.evaluate(row)
                else:
                    self.log(f"{row.key}: another run has it; back to it at the end")
                    deferred.append(row)
        for row in deferred:
            with self.lock(row.key):
                self.evaluate(row)

    # ---- the steps, each skipped when its product exists ----------------------------------------------------
    def demonstrations(self, task: str) -> Path:
        with self.lock(f"demos__{task}"):  # one run records a task's demonstrations; the others wait and count
            return self._demonstrations(task)

    def _demonstrations(self, task: str) -> Path:
        root = self.work / "demos"
        folder = root / task
        have = len(list(folder.glob("*.mcap"))) if folder.is_dir() else 0
        if have < self.demos:
            self.log(f"demonstrations {task}: {have} of {self.demos}; recording {self.demos - have}")
            self.cli("adaptac_collect.cli", "record", "--rig", "sim", "--task", task, "--episodes",
                     str(self.demos - have), "--out", str(root), "--config", str(self.mode.sim_config),
                     "--set", f"sim.seed={have}", "--quiet")
            self.cli("adaptac_collect.cli", "index", str(folder), "--quiet")
        return folder

    def checkpoint(self, row: Row) -> Path:
        out = self.work / "runs" / row.variant / row.task / f"seed{row.seed}"
        last = out / "checkpoints" / "last.pt"
        if (out / "summary.json").is_file() and last.is_file():
            return last
        dataset = self.demonstrations(row.task)
        overrides = [f"model.variant={row.variant}", f"data.dataset_root={dataset}",
                     f"data.cache_dir={self.work / 'cache' / row.task}", f"seed={row.seed}", f"output_dir={out}",
                     *self.mode.train_overrides]
        if self.args.train_steps:  # a smoke run: the tactile pretraining (model.tactile_pretrained: auto) too
            overrides += [f"steps={self.args.train_steps}", "epochs=null",
                          f"tactile_pretraining.steps={self.args.train_steps}",
                          f"tactile_pretraining.eval_every={self.args.train_steps}"]
        if self.args.image_encoder_weights and row.variant == "foar":
            overrides.append(f"model.image_encoder_weights={Path(self.args.image_encoder_weights).resolve()}")
        config = self.mode.train_config.format(variant=row.variant)
        resume = ["--resume"] if last.is_file() else []
        self.log(f"train {row.variant} on {row.task} (seed {row.seed})")
        if self.args.nproc > 1:
            self.cli("--config", config, *overrides, *resume, "--quiet", torchrun=True)
        else:
            self.cli("policy.train", "--config", config, *overrides, *resume, "--quiet")
        return last

    def evaluate(self, row: Row) -> dict | None:
        result = self.work / "results" / f"{row.key}.json"
        if result.is_file():
            return json.loads(result.read_text())
        checkpoint = self.checkpoint(row)
        out = self.work / "eval" / row.key
        config, trials, seed = self.mode.sim_config, self.trials, EVAL_SEED
        if row.unseen is not None:
            config = self._unseen_config(row)
            trials, seed = POSES_PER_OBJECT, UNSEEN_SEED + 100 * row.unseen
        unseen = "" if row.unseen is None else f", unseen object {row.unseen}"
        self.log(f"eval {row.variant} on {row.task} (seed {row.seed}{unseen})")
        self.cli("adaptac_collect.cli", "eval", "--task", row.task, "--checkpoint", str(checkpoint), "--trials",
                 str(trials), "--seed", str(seed), "--config", str(config), "--out", str(out), "--device",
                 self.mode.device, "--threads", str(self.args.threads), "--quiet",
                 *(("--set", f"task.max_steps={self.args.max_steps}") if self.args.max_steps else ()))
        if self.args.dry_run:
            return None
        summary = json.loads((out / "eval.json").read_text())
        result.parent.mkdir(parents=True, exist_ok=True)
        result.write_text(json.dumps({**summary, "row": dataclasses.asdict(row)}, indent=2))
        return summary

    def _unseen_config(self, row: Row) -> Path:
        from adaptac_collect import config_io

        data = config_io.load_file(self.mode.sim_config)
        data["task"] = unseen_objects()[row.task][row.unseen]
        path = self.work / "configs" / f"{row.task}_unseen{row.unseen}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2))
        return path


# ---- the tables ------------------------------------------------------------------------------------------------
def _pooled(results: list[dict]) -> dict:
    """Trials of several seeds (or unseen objects) of one cell, pooled."""
    from policy.evaluate import wilson_interval

    trials = sum(r["trials"] for r in results)
    wins = sum(r["successes"] for r in results)
    ael = sum(r["ael"] * r["trials"] for r in results) / trials
    return {"successes": wins, "trials": trials, "rate": wins / trials, "wilson95": wilson_interval(wins, trials),
            "ael": ael}


def cells(results: list[dict], table: str) -> dict[tuple[str, str], dict]:
    """(variant, task) -> pooled result (over seeds, and unseen objects) of the rows that belong to `table`."""
    grouped: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        row = r["row"]
        if row["variant"] not in PAPER[table] or (row["unseen"] is not None) != (table == "generalization"):
            continue
        if table == "ffpg" and row["task"] != "flip":
            continue
        grouped.setdefault((row["variant"], row["task"]), []).append(r)
    return {key: _pooled(rs) for key, rs in grouped.items()}


def _cell_text(cell: dict | None) -> str:
    if cell is None:
        return "not run"
    low, high = cell["wilson95"]
    return f"{100 * cell['rate']:.0f} % [{100 * low:.0f}-{100 * high:.0f}] ({cell['successes']}/{cell['trials']})"


def render_markdown(results: list[dict], tables=TABLES, tasks=TASKS) -> str:
    out = []
    for table in tables:
        table_cells = cells(results, table)
        if table == "ffpg":
            out.append("### FFP/FFG ablation on Flip (paper Table III): success, AEL\n")
            out.append("| method | ours: success [95 % Wilson] | ours: AEL | paper: success | paper: AEL |")
            out.append("|---|---|---|---|---|")
            for variant, (paper_sr, paper_ael) in PAPER[table].items():
                cell = table_cells.get((variant, "flip"))
                name = FFPG_TITLES.get(variant, ROW_TITLES[variant])
                ael = f"{cell['ael']:.0f}" if cell else "not run"
                out.append(f"| {name} | {_cell_text(cell)} | {ael} | {paper_sr} % | {paper_ael} |")
            out.append("")
            continue
        title = {"main": "Main comparison (paper Table I)", "fusion": "Fusion ablation (paper Table II)",
                 "generalization": "Unseen objects, 5 objects x 4 poses (paper Table IV)"}[table]
        out.append(f"### {title}: success [95 % Wilson] (ours) / paper\n")
        out.append("| method | " + " | ".join(TASK_TITLES[t] for t in tasks) + " | Avg |")
        out.append("|---|" + "---|" * (len(tasks) + 1))
        for variant, paper in PAPER[table].items():
            row_cells = [table_cells.get((variant, t)) for t in tasks]
            texts = [f"{_cell_text(c)} / {paper[TASKS.index(t)]} %" for c, t in zip(row_cells, tasks)]
            done = [c for c in row_cells if c is not None]
            avg = f"{100 * sum(c['rate'] for c in done) / len(done):.0f} %" if done else "not run"
            paper_avg = round(sum(paper[TASKS.index(t)] for t in tasks) / len(tasks))
            out.append(f"| {ROW_TITLES[variant]} | " + " | ".join(texts) + f" | {avg} / {paper_avg} % |")
        out.append("")
    return "\n".join(out)


def render_png(results: list[dict], path: Path, tables=TABLES, tasks=TASKS) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = list(tables)
    fig, axes = plt.subplots(1, len(shown), figsize=(5.5 * len(shown), 4.2), squeeze=False)
    for ax, table in zip(axes[0], shown):
        table_cells = cells(results, table)
        labels, ours, paper, errors = [], [], [], []
        for variant, figures in PAPER[table].items():
            for task in ("flip",) if table == "ffpg" else tasks:
                cell = table_cells.get((variant, task))
                labels.append(f"{ROW_TITLES[variant]}\n{TASK_TITLES[task]}" if table != "ffpg" else
                              FFPG_TITLES.get(variant, ROW_TITLES[variant]))
                paper.append(figures[0] if table == "ffpg" else figures[TASKS.index(task)])
                rate = 100 * cell["rate"] if cell else 0.0
                ours.append(rate)
                low, high = (100 * cell["wilson95"][0], 100 * cell["wilson95"][1]) if cell else (0.0, 0.0)
                errors.append((rate - low, high - rate))
        x = range(len(labels))
        ax.bar([i - 0.2 for i in x], ours, width=0.4, label="ours (sim)", color="#2f6fd0",
               yerr=list(zip(*errors)) if errors else None, capsize=2)
        ax.bar([i + 0.2 for i in x], paper, width=0.4, label="paper (real)", color="#bbbbbb")
        ax.set_xticks(list(x))
        ax.set_xticklabels(labels, rotation=75, fontsize=6)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success %")
        ax.set_title(table)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def load_results(work: Path) -> list[dict]:
    return [json.loads(path.read_text()) for path in sorted((work / "results").glob("*.json"))]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=tuple(MODES), default="cpu")
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES))
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds (a row pools them)")
    parser.add_argument("--work", default="runs/paper_tables", help="where everything is kept (resumable)")
    parser.add_argument("--demos", type=int, help="demonstrations per task (cpu 20, gpu 30: the paper's ~30)")
    parser.add_argument("--trials", type=int, help="evaluation trials per row (default 10, as the paper)")
    parser.add_argument("--train-steps", type=int, help="override the training length (smoke runs)")
    parser.add_argument("--max-steps", type=int, help="override the task's 300-step limit (smoke runs)")
    parser.add_argument("--nproc", type=int, default=1, help="gpu: processes per node under torchrun")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    parser.add_argument("--device", choices=("cpu", "cuda"),
                        help="where training and evaluation run (default: the mode's, cpu / cuda); `--mode gpu "
                             "--device cpu` runs the full-size path (torchrun with gloo) on a machine without a GPU")
    parser.add_argument("--image-encoder-weights", metavar="resnet18-f37072fd.pth",
                        help="FoAR's RGB branch starts from these ImageNet ResNet18 weights (torchvision's "
                             "IMAGENET1K_V1 file); without it FoAR's rows train it from random weights (warned)")
    parser.add_argument("--dry-run", action="store_true", help="print the plan; run nothing")
    parser.add_argument("--reverse", action="store_true",
                        help="take the rows from the end of the plan (a second run on the same --work, one per core)")
    args = parser.parse_args(argv)
    runner = Runner(args, with_device(MODES[args.mode], args.device))
    rows = plan(args.tables, args.seeds, args.tasks)
    started = time.perf_counter()
    runner.log(f"{len(rows)} rows ({args.mode}); work folder {runner.work}")
    runner.run_rows(rows[::-1] if args.reverse else rows)
    if args.dry_run:
        return 0
    results = load_results(runner.work)
    markdown = render_markdown(results, tuple(args.tables), tuple(args.tasks))
    header = (f"Paper tables on the sim rig ({args.mode} mode, training seeds {args.seeds}, {runner.demos} "
              f"demonstrations per task, {runner.trials} trials per row; this invocation took "
              f"{(time.perf_counter() - started) / 60:.1f} min, rows done before it reused)\n\n")
    (runner.work / "paper_tables.md").write_text(header + markdown)
    render_png(results, runner.work / "paper_tables.png", tuple(args.tables), tuple(args.tasks))
    print(header + markdown)
    print(f"wrote {runner.work / 'paper_tables.md'} and {runner.work / 'paper_tables.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
