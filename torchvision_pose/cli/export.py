"""``tvpose export``: a checkpoint to TorchScript or ONNX, checked against eager mode."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from torchvision_pose.cli._args import positive_int, report_error, unit_interval

EXAMPLES = """\
examples:
  # TorchScript, traced on an example image (scripting is tried first; see docs/export.md)
  tvpose export --checkpoint runs/synth/checkpoint.pt --output model.pt

  # ONNX, traced on one of your images at the size you will run it at
  tvpose export --checkpoint runs/synth/checkpoint.pt --format onnx --output model.onnx \\
      --image photo.png --intrinsics 600,600,320,240

  # load the TorchScript file: torch and torchvision (for its nms and roi_align ops), no torchvision_pose
  python -c "import torch, torchvision; m = torch.jit.load('model.pt'); \\
      K = torch.tensor([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]]); print(m(torch.rand(3, 240, 320), K)[0].shape)"

The exported model takes (image (3, H, W) float in [0, 1], K (3, 3)) and returns (boxes, labels,
scores, rotations, quaternions, translations); see docs/export.md.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``tvpose export``."""
    p = subparsers.add_parser(
        "export", help="export a checkpoint to TorchScript or ONNX",
        description="Export a trained checkpoint as a single-image TorchScript or ONNX program and check that "
        "it gives the same detections and poses as eager mode on an example image.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint file (or run folder)")
    p.add_argument("--output", required=True, metavar="FILE", help="the exported file (.pt or .onnx)")
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript",
                   help="export format (default: torchscript)")
    p.add_argument("--method", choices=("auto", "script", "trace"), default="auto",
                   help="TorchScript: script, trace, or script with a fallback to trace (default: auto)")
    p.add_argument("--image", metavar="PATH", help="example image (default: the first image of the "
                   "checkpoint's validation split, else of its training split, when its dataset is on disk; "
                   "else random noise of the run's synthetic image size)")
    p.add_argument("--intrinsics", metavar="K", help="intrinsics of --image: 'fx,fy,cx,cy', 9 numbers or a JSON file")
    p.add_argument("--image-size", type=positive_int, nargs=2, metavar=("W", "H"),
                   help="use a random example image of this size instead of a dataset image")
    p.add_argument("--score-threshold", type=unit_interval, metavar="S",
                   help="box score threshold compiled into the export (default: the model's)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose export`` with parsed arguments; returns the exit status."""
    from torchvision_pose.engine.errors import USER_ERRORS
    from torchvision_pose.engine.export import ExportError

    try:
        from torchvision_pose.engine.builders import load_trained_model
        from torchvision_pose.engine.export import example_input, export_model

        model, objects, ckpt = load_trained_model(args.checkpoint, score_threshold=args.score_threshold)
        if args.score_threshold is not None:
            model.roi_heads.score_thresh = float(args.score_threshold)
        example = example_input(ckpt, objects, image=args.image, intrinsics=args.intrinsics,
                                image_size=args.image_size)
        result = export_model(model, objects, args.output, example, format=args.format, method=args.method)
    except (*USER_ERRORS, ExportError) as e:
        return report_error("export", e)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    check = (f"matches eager mode on the example ({result.num_detections} detections, largest difference "
             f"{max(result.max_abs_diff.values(), default=0.0):.2g})" if result.verified else "not verified")
    print(f"exported {result.format} ({result.method}) to {result.path}: {check}")
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.export, the same as tvpose export
    from torchvision_pose.cli import main

    sys.exit(main(["export", *sys.argv[1:]]))
