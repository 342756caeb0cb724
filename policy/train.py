"""``adaptac-train --config FILE [key=value ...] [--resume [CKPT]]``: train an AdapTac policy (or a baseline).

    adaptac-train --config configs/ours.yaml data.dataset_root=episodes/open_box
    adaptac-train --config configs/tiny_cpu.yaml steps=200 --resume            # continue runs/<...>/last.pt
    torchrun --nproc_per_node 8 -m policy.train --config configs/ours.yaml   # DDP, unchanged

Writes ``<output_dir>/checkpoints/{step_N,last}.pt``, ``metrics.jsonl``/``metrics.csv``, ``loss.png`` and
``summary.json``. The checkpoint holds the EMA weights and normalisation used by ``policy.inference.Policy.load``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_FAILED = 1


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(
        prog="adaptac-train",
        description="Train the AdapTac policy (or a paper baseline) on recorded episodes; runs under torchrun.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Examples:\n  adaptac-train --config configs/tiny_cpu.yaml data.episodes='[a.mcap, b.mcap]'\n"
               "  torchrun --nproc_per_node 2 -m policy.train --config configs/ours.yaml",
    )
    parser.add_argument("--config", required=True, help="training YAML/TOML (see configs/)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides, e.g. batch_size=32 model.variant=rise data.cache_dir=/fast/cache")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=None, dest="set_overrides",
                        help="a config override, as every adaptac-collect command takes it (repeatable; same as a "
                             "positional KEY=VALUE)")
    parser.add_argument("--resume", nargs="?", const="last", metavar="CKPT",
                        help="continue from a checkpoint (no value: <output_dir>/checkpoints/last.pt)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def run(args) -> int:
    from adaptac_collect.config_io import ConfigError
    from policy.data import DatasetError, EpisodeDataError
    from policy.training import TrainingDiverged, load_train_config, train
    from policy.training.checkpoint import LAST_NAME, CheckpointError
    from policy.training.trainer import CHECKPOINT_DIR

    try:
        config = load_train_config(args.config, [*args.overrides, *(getattr(args, "set_overrides", None) or [])])
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    resume = args.resume
    if resume == "last":
        resume = Path(config.output_dir) / CHECKPOINT_DIR / LAST_NAME
    try:
        train(config, resume=resume, quiet=args.quiet)
    except (CheckpointError, DatasetError, EpisodeDataError, TrainingDiverged, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
