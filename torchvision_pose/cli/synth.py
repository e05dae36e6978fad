"""``tvpose synth``: render a synthetic BOP-format training set.

Thin wrapper over :func:`torchvision_pose.render.synth.generate_bop_dataset`.
"""

from __future__ import annotations

import argparse
import sys

from torchvision_pose.cli._args import positive_int, report_error

_EXAMPLE = """\
examples:
  # 1000 tabletop images of the built-in demo objects, 640x480, two worker processes
  tvpose synth data/demo_bop --demo-objects --num-images 1000 --workers 2

  # your own meshes (BOP models are in millimetres), random rotations, a fixed camera
  tvpose synth data/my_bop --meshes path/to/models --unit mm --sampler full \\
      --num-images 5000 --width 640 --height 480 --fx 572.4 --fy 573.6 --cx 325.3 --cy 242.0

Re-running the same command resumes an interrupted run (finished images are skipped).
"""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tvpose synth``."""
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic dataset in the BOP format",
        description=(
            "Render synthetic images of 3D objects (tabletop scenes or random rotations) and write a "
            "complete BOP-format dataset: models, camera.json, rgb/depth/mask/mask_visib images and "
            "scene_camera/scene_gt/scene_gt_info JSON files."
        ),
        epilog=_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="the dataset folder to create (or resume)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--meshes", metavar="DIR", help="folder of mesh files (.ply, .obj, .stl, .off, .glb, .gltf)")
    src.add_argument("--demo-objects", action="store_true", help="use the built-in demo objects")
    p.add_argument("--unit", choices=["mm", "cm", "m"], help="length unit of --meshes (required with --meshes)")
    p.add_argument("--num-images", type=positive_int, required=True, metavar="N", help="images in the split")
    p.add_argument("--split", default="train_pbr", help="split folder name (default: train_pbr)")
    p.add_argument("--sampler", choices=["tabletop", "full"], default="tabletop",
                   help="tabletop: objects resting on a table; full: uniformly random rotations (default: tabletop)")
    p.add_argument("--width", type=positive_int, default=640, help="image width in pixels (default: 640)")
    p.add_argument("--height", type=positive_int, default=480, help="image height in pixels (default: 480)")
    p.add_argument("--fx", type=float, default=None, help="focal length in pixels (default: 0.9375 * width)")
    p.add_argument("--fy", type=float, default=None, help="focal length in pixels (default: fx)")
    p.add_argument("--cx", type=float, default=None, help="principal point in pixels (default: (width - 1) / 2)")
    p.add_argument("--cy", type=float, default=None, help="principal point in pixels (default: (height - 1) / 2)")
    p.add_argument("--objects-per-image", type=int, nargs=2, default=[1, 4], metavar=("MIN", "MAX"),
                   help="inclusive range of object instances per image (default: 1 4)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default: 0)")
    p.add_argument("--workers", type=positive_int, default=1, help="rendering processes (default: 1)")
    p.add_argument("--backend", choices=["auto", "gl", "raycast"], default="auto",
                   help="renderer: OpenGL on headless EGL, Embree ray casting, or auto (GL, else raycast)")
    p.add_argument("--background-dir", metavar="DIR", default=None,
                   help="folder of images for backgrounds and table textures (default: procedural textures)")
    p.add_argument("--image-format", choices=["png", "jpg"], default="png",
                   help="rgb/ image format: png (lossless, default) or jpg (quality 95, as BOP PBR, faster)")
    p.add_argument("--no-resume", action="store_true", help="regenerate every image instead of resuming")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``tvpose synth`` with parsed arguments; returns the exit status."""
    from torchvision_pose.render.demo_objects import demo_meshes
    from torchvision_pose.render.synth import generate_bop_dataset

    if args.meshes is not None and args.unit is None:
        return report_error("synth", ValueError("--unit is required with --meshes (mm for BOP models, or cm, m)"))
    if args.demo_objects and args.unit is not None:
        return report_error("synth", ValueError("--unit applies to --meshes only (the demo objects are in metres)"))
    fx = args.fx if args.fx is not None else 0.9375 * args.width
    fy = args.fy if args.fy is not None else fx
    cx = args.cx if args.cx is not None else (args.width - 1) / 2
    cy = args.cy if args.cy is not None else (args.height - 1) / 2
    objects = demo_meshes() if args.demo_objects else args.meshes
    unit = "m" if args.demo_objects else args.unit
    try:
        result = generate_bop_dataset(
            args.out_dir,
            objects,
            unit=unit,
            num_images=args.num_images,
            K=[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
            width=args.width,
            height=args.height,
            split=args.split,
            sampler=args.sampler,
            objects_per_image=tuple(args.objects_per_image),
            seed=args.seed,
            backend=args.backend,
            workers=args.workers,
            resume=not args.no_resume,
            progress=not args.no_progress,
            background_dir=args.background_dir,
            image_format=args.image_format,
        )
    except (ValueError, TypeError, OSError, RuntimeError) as e:  # bad input or no usable renderer
        return report_error("synth", e)
    print(
        f"{result.split_dir}: {result.num_images} images ({result.num_rendered} rendered, "
        f"{result.num_skipped} already there) with the {result.backend} backend"
    )
    return 0


if __name__ == "__main__":  # python -m torchvision_pose.cli.synth, the same as tvpose synth
    from torchvision_pose.cli import main

    sys.exit(main(["synth", *sys.argv[1:]]))
