"""``tvpose predict``: detections with 6D poses for images or a video."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from torchvision_pose.cli._args import positive_int, report_error, unit_interval

EXAMPLES = """\
examples:
  # a folder of images, one camera for all (fx,fy,cx,cy or 9 numbers, row-major)
  tvpose predict --checkpoint runs/synth/checkpoint.pt --images photos/ --intrinsics 600,600,320,240 \\
      --output preds

  # a BOP scene: per-image intrinsics from its scene_camera.json, plus a BOP results CSV
  tvpose predict --checkpoint runs/ycbv/checkpoint.pt --images '/data/bop/ycbv/test/000048/rgb/*.png' \\
      --intrinsics /data/bop/ycbv/test/000048/scene_camera.json --bop-csv --output preds_48

  # every 5th frame of a video, with a camera from a JSON file ([[fx,0,cx],[0,fy,cy],[0,0,1]])
  tvpose predict --checkpoint runs/x/checkpoint.pt --images clip.mp4 --stride 5 --intrinsics camera.json --output clip

Writes OUTPUT/predictions/<image>.json (R_m2c, t_m2c in metres, quaternion wxyz, score, label
name), OUTPUT/overlays/<image>.png and, with --bop-csv, OUTPUT/results.csv; see docs/prediction.md.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``tvpose predict``."""
    p = subparsers.add_parser(
        "predict", help="predict poses on images or a video",
        description="Run a trained checkpoint on images (a folder, a glob pattern, an image file) or a video "
        "file, with the camera intrinsics, and write per-image JSON detections with 6D poses, overlay "
        "images and optionally a BOP results CSV.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint file (or run folder)")
    p.add_argument("--images", required=True, metavar="PATH",
                   help="a folder, a glob pattern (quoted), an image file or a video file")
    p.add_argument("--intrinsics", metavar="K",
                   help="camera intrinsics: 'fx,fy,cx,cy', 9 numbers (row-major 3x3), a JSON file with a 3x3 "
                   "matrix, or a BOP scene_camera.json (required: poses need the camera)")
    p.add_argument("--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--score-threshold", type=unit_interval, default=0.5, metavar="S",
                   help="keep detections scoring at least S (default: 0.5)")
    p.add_argument("--bop-csv", action="store_true", help="also write OUTPUT/results.csv in the BOP format")
    p.add_argument("--scene-id", type=int, default=0, metavar="ID",
                   help="BOP scene id for images outside a BOP scene folder (default: 0)")
    p.add_argument("--no-overlays", dest="overlays", action="store_false", help="do not write overlay images")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier prediction in OUTPUT (refused without it)")
    p.add_argument("--stride", type=positive_int, default=1, metavar="N",
                   help="use every N-th image or frame (default: 1)")
    p.add_argument("--max-images", type=positive_int, metavar="N", help="stop after N images or frames")
    p.add_argument("--batch-size", type=positive_int, default=1, metavar="N", help="images per forward pass (default: 1)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose predict`` with parsed arguments; returns the exit status."""
    from torchvision_pose.engine.errors import USER_ERRORS

    try:
        if not args.intrinsics:
            raise ValueError("the images have no intrinsics: give --intrinsics (fx,fy,cx,cy, 9 numbers, a JSON "
                             "file or a BOP scene_camera.json); 6D poses cannot be estimated without the camera")
        from torchvision_pose.engine.builders import load_trained_model
        from torchvision_pose.engine.distributed import resolve_device
        from torchvision_pose.engine.predict import iter_images, parse_intrinsics, predict_to_folder

        intrinsics = parse_intrinsics(args.intrinsics)
        device = resolve_device(args.device)
        model, objects, _ = load_trained_model(args.checkpoint, device=device, score_threshold=args.score_threshold)
        summary = predict_to_folder(
            model, objects, iter_images(args.images, stride=args.stride, max_images=args.max_images), intrinsics,
            args.output, device=device, batch_size=args.batch_size, score_threshold=args.score_threshold,
            overlays=args.overlays, bop_csv=args.bop_csv, scene_id=args.scene_id, overwrite=args.overwrite,
        )
    except USER_ERRORS as e:
        return report_error("predict", e)
    print(f"{summary.num_images} images, {summary.num_detections} detections "
          f"({summary.seconds_per_image * 1000:.0f} ms per image): {summary.out_dir}/predictions/")
    if summary.bop_csv:
        print(f"BOP results: {summary.bop_csv}")
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.predict, the same as tvpose predict
    from torchvision_pose.cli import main

    sys.exit(main(["predict", *sys.argv[1:]]))
