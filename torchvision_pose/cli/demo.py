"""``tvpose demo``: synthetic data, training, evaluation and a report, on a CPU."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from torchvision_pose.cli._args import non_negative_int, report_error

EXAMPLES = """\
examples:
  # the full demo (a bounded CPU budget); the report is OUTPUT/report.md
  tvpose demo --output demo_output

  # a smoke-sized run (a minute or two), as the tests run it
  tvpose demo --quick --output /tmp/demo

The report folder holds report.md, metrics.json, metrics.md, add_curves.png, adds_curves.png,
overlays/ (test images, ground truth green, predictions magenta), checkpoint.pt, the dataset
(data/) and the training runs (runs/); see docs/training.md.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``tvpose demo``."""
    p = subparsers.add_parser(
        "demo", help="generate data, train, evaluate and write a report",
        description="Render a small synthetic dataset of the built-in demo objects in tabletop scenes, train "
        "a CPU-friendly PoseRCNN in stages (detector, then the pose head on many jittered ground-truth RoIs), "
        "evaluate it on the test scenes and write a report folder.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--output", default="demo_output", metavar="DIR", help="report folder (default: demo_output)")
    p.add_argument("--quick", action="store_true", help="a smoke-sized run: tiny images, a few iterations")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the training (default: 0)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--workers", type=non_negative_int, default=0, metavar="N", help="data-loading workers (default: 0)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose demo`` with parsed arguments; returns the exit status."""
    from torchvision_pose.engine.demo import run_demo
    from torchvision_pose.engine.errors import USER_ERRORS

    try:
        report = run_demo(args.output, quick=args.quick, seed=args.seed, device=args.device, workers=args.workers,
                          progress=args.progress)
    except USER_ERRORS as e:
        return report_error("demo", e)
    m = report.metrics
    print(f"demo finished in {report.seconds:.0f} s: ADD-S AUC {m.get('auc_adds', float('nan')):.1f}, "
          f"ADD(-S) < 0.1d {m.get('add_or_adds_0.1d', float('nan')):.1f}%")
    gt = report.gt_box_errors
    if gt:
        print(f"median rotation error on ground-truth boxes: {gt['learned']['median_rotation_error_deg']:.1f} deg "
              f"(box-only baseline {gt['box_only']['median_rotation_error_deg']:.1f} deg, fitted constant code "
              f"{gt['fitted_constant']['median_rotation_error_deg']:.1f} deg)")
    print(f"report: {report.report}")
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.demo, the same as tvpose demo
    from torchvision_pose.cli import main

    sys.exit(main(["demo", *sys.argv[1:]]))
