"""``tvpose eval``: evaluate a checkpoint on a dataset split."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from torchvision_pose.cli._args import non_negative_int, positive_int, report_error, unit_interval

EXAMPLES = """\
examples:
  # the split the run was validated on (its dataset and val_split are stored in the checkpoint)
  tvpose eval --checkpoint runs/synth/checkpoint.pt --output runs/synth/test_eval

  # a BOP test split, restricted to the first 100 images
  tvpose eval --checkpoint runs/ycbv/checkpoint.pt --dataset bop --data /data/bop/ycbv --split test \\
      --max-images 100 --output eval_ycbv

Writes OUTPUT/metrics.json, OUTPUT/metrics.md (per-class table), OUTPUT/add_curves.png and
OUTPUT/adds_curves.png (accuracy-threshold curves); see docs/evaluation.md.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``tvpose eval``."""
    p = subparsers.add_parser(
        "eval", help="evaluate a checkpoint on a dataset",
        description="Evaluate a trained checkpoint on a dataset split: ADD(-S) AUCs, LINEMOD accuracies, "
        "BOP average recalls, per class and overall, with accuracy-curve plots.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint file (or run folder)")
    p.add_argument("--output", required=True, metavar="DIR", help="folder for the metrics files and plots")
    p.add_argument("--dataset", choices=("bop", "synthetic", "ycbv"),
                   help="dataset kind (default: the checkpoint's training dataset)")
    p.add_argument("--data", metavar="DIR", help="dataset folder (default: the checkpoint's)")
    p.add_argument("--split", help="split to evaluate (default: the checkpoint's val_split, else test)")
    p.add_argument("--max-images", type=positive_int, metavar="N", help="evaluate the first N images only")
    p.add_argument("--matching", choices=("score", "bop"), default="score",
                   help="detection-to-ground-truth matching (default: score)")
    p.add_argument("--score-threshold", type=unit_interval, default=None, metavar="S",
                   help="lower the checkpoint's detection score threshold (box_score_thresh) to S; an S above "
                        "it changes nothing (default: keep it)")
    p.add_argument("--batch-size", type=positive_int, default=1, metavar="N", help="images per forward pass (default: 1)")
    p.add_argument("--workers", type=non_negative_int, default=0, metavar="N", help="data-loading workers (default: 0)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose eval`` with parsed arguments; returns the exit status."""
    from torchvision_pose.engine.errors import USER_ERRORS
    from torchvision_pose.engine.evaluate import evaluate_checkpoint

    try:
        result = evaluate_checkpoint(args.checkpoint, args.output, dataset=args.dataset, data=args.data,
                                     split=args.split, device=args.device, batch_size=args.batch_size,
                                     workers=args.workers, max_images=args.max_images, matching=args.matching,
                                     score_threshold=args.score_threshold)
    except USER_ERRORS as e:
        return report_error("eval", e)
    overall = result["overall"]
    print(f"evaluated {result['num_images']} images, {result['num_instances']} instances "
          f"({result['num_matched']} detected)")
    for key in ("auc_add", "auc_adds", "add_or_adds_0.1d", "bop_ar_mssd"):
        if key in overall:
            print(f"  {key}: {overall[key]:.2f}")
    print(f"results: {args.output}/metrics.md")
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.eval, the same as tvpose eval
    from torchvision_pose.cli import main

    sys.exit(main(["eval", *sys.argv[1:]]))
