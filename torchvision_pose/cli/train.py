"""``tvpose train``: train a pose model (one process, or many under ``torchrun``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from torchvision_pose.cli._args import report_error
from torchvision_pose.engine.config import TrainConfig, add_config_arguments

EXAMPLES = """\
examples:
  # a small synthetic dataset of the built-in objects, rendered first, then 300 iterations
  tvpose train --dataset synthetic --synthetic-images 64 --iterations 300 --output runs/synth

  # a BOP dataset, 12 epochs, mixed precision, evaluated on the test split every 2000 iterations
  tvpose train --dataset bop --data /data/bop/ycbv --split train_pbr --val-split test \\
      --model posercnn_resnet50_fpn --weights-backbone ResNet50_Weights.IMAGENET1K_V1 \\
      --epochs 12 --batch-size 4 --amp --eval-every 2000 --output runs/ycbv

  # options from a YAML file whose keys are the flag names; flags typed here win
  tvpose train --config run.yaml --lr 0.02

  # continue an interrupted run from OUTPUT/checkpoint.pt, with the same results
  tvpose train --output runs/synth --resume

  # train only the pose head of a trained detector, on many jittered ground-truth RoIs
  tvpose train --init runs/det/checkpoint.pt --trainable pose --pose-gt-jitter 16 --output runs/pose

  # 4 processes (DDP; NCCL on GPUs, Gloo on CPUs); batch size is per process
  torchrun --nproc_per_node 4 -m torchvision_pose train --config run.yaml

Options are described in docs/training.md; the resolved configuration is printed and saved as
OUTPUT/config.yaml, which `--config` reads back.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``tvpose train``."""
    parser = subparsers.add_parser(
        "train", help="train a pose model", description="Train a PoseRCNN model on a BOP, YCB-Video or "
        "synthetic dataset; writes a run folder with the configuration, checkpoints, a CSV of losses and "
        "metrics, TensorBoard events and evaluation results.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", metavar="YAML", help="a YAML file of options (keys are the flag names, "
                        "e.g. batch_size or batch-size); flags given on the command line win")
    add_config_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def read_yaml_options(path: str) -> dict[str, Any]:
    """The mapping of a YAML options file (``--config``)."""
    import yaml

    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"--config: file {path} does not exist") from None
    except yaml.YAMLError as e:
        raise ValueError(f"--config: {path} is not valid YAML ({e})") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"--config: {path} must hold a mapping of option: value, instead got {type(data).__name__}")
    return data


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults < the resumed checkpoint's configuration < the YAML file < typed flags."""
    from torchvision_pose.engine.checkpoint import read_checkpoint_config
    from torchvision_pose.engine.config import config_from_sources
    from torchvision_pose.engine.run import resolve_resume_path

    names = {f for f in TrainConfig().to_dict()}
    flags = {k: v for k, v in vars(args).items() if k in names}
    options = read_yaml_options(args.config) if args.config else {}
    cfg = config_from_sources(options, flags)
    if cfg.resume is not None:
        stored = read_checkpoint_config(resolve_resume_path(cfg)) or {}
        output = cfg.output
        if cfg.resume != "last" and "output" not in flags and "output" not in options:
            # `--resume FILE` alone continues the run in FILE's folder, not in the default one.
            output = str(Path(cfg.resume).parent)
            if os.environ.get("RANK", "0") == "0":
                print(f"tvpose train: continuing in {output}, the folder of {cfg.resume} (give --output for "
                      f"another)", file=sys.stderr)
        stored = _moved_synthetic_data(stored, given="data" in flags or "data" in options)
        cfg = config_from_sources(stored, options, flags, {"output": output, "resume": cfg.resume})
    return cfg


def _moved_synthetic_data(stored: dict, *, given: bool) -> dict:
    """A synthetic run records the folder it rendered into, its ``OUTPUT/data`` when no ``--data``
    was given; if that folder is gone (the run folder moved), the resume renders into, or finds
    the data in, its new ``OUTPUT/data`` rather than recreating the old one."""
    data, output = stored.get("data"), stored.get("output")
    if (given or stored.get("dataset") != "synthetic" or not data or not output
            or Path(data) != Path(output) / "data" or Path(data).exists()):
        return stored
    return {**stored, "data": None}


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose train`` with parsed arguments; returns the exit status."""
    from torchvision_pose.engine.errors import USER_ERRORS
    from torchvision_pose.engine.run import train

    try:
        result = train(config_from_args(args))
    except USER_ERRORS as e:
        return report_error("train", e)
    if not result.is_main:
        return 0
    print(f"trained {result.step} of {result.total_steps} iterations; checkpoint: {result.checkpoint}")
    if result.metrics:
        shown = {k: round(v, 2) for k, v in result.metrics.items() if k in ("auc_add", "auc_adds", "add_or_adds_0.1d")}
        print(f"evaluation ({result.output / 'eval' / 'metrics.md'}): {shown}")
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.train, the same as tvpose train
    from torchvision_pose.cli import main

    sys.exit(main(["train", *sys.argv[1:]]))
