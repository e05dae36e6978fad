"""Loading speed of the dataset loaders, single process, one thread.

* ``BOPDataset.__getitem__`` at 640x480 with PNG decoding, on a synthetic BOP folder written to a
  temporary directory (5 objects per image): RGB only, + depth, + depth and masks;
* ``BOPDataset`` construction (the JSON index) for a scene of 1,000 images x 10 instances;
* ``YCBVideoDataset.__getitem__`` on the real sample frames when ``../shared/data`` is present.

Target: >= 100 samples/s for RGB-only BOP items on one core.

Usage::

    python benchmarks/datasets_speed.py [--seconds 3]

Prints a table and writes ``benchmarks/results/datasets_speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import cv2
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from speed import _git  # noqa: E402

from torchvision_pose.datasets import BOPDataset, YCBVideoDataset, ycbv_objects  # noqa: E402
from torchvision_pose.objects import ObjectSet  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
YCBV_SAMPLE = os.path.join(HERE, "..", "..", "shared", "data", "ycbv_sample")
W, H = 640, 480
K = [572.4, 0.0, 325.3, 0.0, 573.6, 242.0, 0.0, 0.0, 1.0]


def _photo_like(rng: np.random.Generator) -> np.ndarray:
    # A smooth colour field plus sensor-like noise and a few flat patches: compresses and decodes
    # like a camera image (pure noise would be slower, flat colour much faster than real data).
    small = rng.integers(0, 256, (6, 8, 3)).astype(np.uint8)
    img = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    img += rng.normal(0, 4, img.shape).astype(np.int16)
    for _ in range(5):
        x, y = rng.integers(0, W - 120), rng.integers(0, H - 120)
        img[y:y + 100, x:x + 100] = rng.integers(0, 256, 3)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_synthetic_bop(root: str, num_images: int = 40, num_instances: int = 5, seed: int = 0) -> None:
    """A BOP scene of 640x480 PNG images (rgb, depth, mask_visib) with random boxes as objects."""
    rng = np.random.default_rng(seed)
    sdir = os.path.join(root, "test", "000001")
    for sub in ("rgb", "depth", "mask_visib"):
        os.makedirs(os.path.join(sdir, sub), exist_ok=True)
    cams, gts, infos = {}, {}, {}
    for im in range(num_images):
        cv2.imwrite(os.path.join(sdir, "rgb", f"{im:06d}.png"), _photo_like(rng))
        # Depth like a sensor's: smooth surfaces (0.1 mm units), mild noise, invalid (0) holes.
        depth = cv2.resize(rng.uniform(5000, 9000, (6, 8)), (W, H), interpolation=cv2.INTER_CUBIC)
        depth += rng.normal(0, 2, depth.shape)
        depth[rng.random((H, W)) < 0.02] = 0
        depth = depth.astype(np.uint16)
        cv2.imwrite(os.path.join(sdir, "depth", f"{im:06d}.png"), depth)
        gts[str(im)], infos[str(im)] = [], []
        for g in range(num_instances):
            x, y = int(rng.integers(0, W - 100)), int(rng.integers(0, H - 100))
            w, h = int(rng.integers(20, 99)), int(rng.integers(20, 99))
            mask = np.zeros((H, W), np.uint8)
            mask[y:y + h + 1, x:x + w + 1] = 255
            cv2.imwrite(os.path.join(sdir, "mask_visib", f"{im:06d}_{g:06d}.png"), mask)
            gts[str(im)].append({"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0.0, 0.0, 600.0],
                                 "obj_id": g + 1})
            px = (w + 1) * (h + 1)  # BOP's w = x_max - x_min
            infos[str(im)].append({"bbox_obj": [x, y, w, h], "bbox_visib": [x, y, w, h], "px_count_all": px,
                                   "px_count_valid": px, "px_count_visib": px, "visib_fract": 1.0})
        cams[str(im)] = {"cam_K": K, "depth_scale": 0.1}
    for name, content in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        with open(os.path.join(sdir, f"{name}.json"), "w") as f:
            json.dump(content, f)


def write_index_only_scene(root: str, num_images: int = 1000, num_instances: int = 10) -> None:
    """JSON files of a large scene, with empty image files (construction reads no image)."""
    sdir = os.path.join(root, "test", "000002")
    os.makedirs(os.path.join(sdir, "rgb"))
    rng = np.random.default_rng(1)
    cams, gts, infos = {}, {}, {}
    for im in range(num_images):
        open(os.path.join(sdir, "rgb", f"{im:06d}.png"), "w").close()
        cams[str(im)] = {"cam_K": K, "depth_scale": 0.1}
        gts[str(im)] = [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": rng.uniform(-100, 600, 3).tolist(),
                         "obj_id": int(rng.integers(1, 6))} for _ in range(num_instances)]
        infos[str(im)] = [{"bbox_obj": [10, 10, 40, 40], "bbox_visib": [10, 10, 40, 40], "px_count_all": 1681,
                           "px_count_valid": 1681, "px_count_visib": 1681, "visib_fract": 1.0}
                          for _ in range(num_instances)]
    for name, content in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        with open(os.path.join(sdir, f"{name}.json"), "w") as f:
            json.dump(content, f)


def samples_per_second(dataset: torch.utils.data.Dataset, seconds: float) -> dict:
    """Items per wall-clock second and per CPU second of this process.

    On a shared machine the wall-clock rate falls with the other processes' load; the rate per
    CPU second is what one dedicated core would give (decoding is single-threaded here).
    """
    for i in range(min(3, len(dataset))):  # warm-up: page cache, lazy imports
        dataset[i]
    n, start, cpu = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        dataset[n % len(dataset)]
        n += 1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"samples_per_s": round(n / wall, 1), "samples_per_cpu_s": round(n / cpu, 1),
            "ms_per_sample_cpu": round(1000 * cpu / n, 2), "items": n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--out", default=RESULTS, help="where datasets_speed.json/.md go (default: benchmarks/results)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    objects = ObjectSet.from_points([np.random.default_rng(i).uniform(-0.05, 0.05, (256, 3)) for i in range(5)],
                                    num_points=64)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        write_synthetic_bop(tmp)
        for name, kw in (("BOP rgb", {}), ("BOP rgb+depth", {"load_depth": True}),
                         ("BOP rgb+depth+masks", {"load_depth": True, "load_masks": True})):
            ds = BOPDataset(tmp, objects=objects, **kw)
            rows.append({"case": name, **samples_per_second(ds, args.seconds), "image": f"{W}x{H} PNG",
                         "instances_per_image": 5})
        write_index_only_scene(tmp)
        start = time.perf_counter()
        ds = BOPDataset(tmp, objects=objects)
        build = time.perf_counter() - start
        rows.append({"case": f"BOP index build ({len(ds)} images, {ds.report.num_instances} instances)",
                     "seconds": round(build, 3)})
    if os.path.isdir(YCBV_SAMPLE):
        yobjs = ycbv_objects(os.path.join(YCBV_SAMPLE, "models"))
        for name, kw in (("YCB-Video rgb+label boxes (real sample)", {}),
                         ("YCB-Video rgb+depth+masks (real sample)", {"load_depth": True, "load_masks": True})):
            ds = YCBVideoDataset(YCBV_SAMPLE, objects=yobjs, **kw)
            rows.append({"case": name, **samples_per_second(ds, args.seconds), "image": "640x480 PNG (real photos)"})
    else:
        rows.append({"case": "YCB-Video (real sample)", "skipped": f"{YCBV_SAMPLE} not found"})

    env = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    os.makedirs(args.out, exist_ok=True)
    git = _git(exclude=[":(exclude)benchmarks/results"])
    with open(os.path.join(args.out, "datasets_speed.json"), "w") as f:
        json.dump({"command": "python benchmarks/datasets_speed.py", "git": git, "environment": env, "results": rows},
                  f, indent=2)
    lines = ["# Dataset loading speed", "",
             f"Commit `{git['commit']}`" + (" (with uncommitted changes)" if git["dirty"] else "") + ".", "",
             "`python benchmarks/datasets_speed.py` — single process, "
             "`torch.set_num_threads(1)`, `cv2.setNumThreads(1)`.", "",
             "Environment: " + ", ".join(f"{k} {v}" for k, v in env.items()), "",
             "| case | samples/s (wall) | samples per CPU-s | CPU ms/sample | notes |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        if "samples_per_s" in r:
            lines.append(f"| {r['case']} | {r['samples_per_s']} | {r['samples_per_cpu_s']} | {r['ms_per_sample_cpu']} "
                         f"| {r['image']}, {r['items']} items |")
        elif "seconds" in r:
            lines.append(f"| {r['case']} | | | | built in {r['seconds']} s (wall) |")
        else:
            lines.append(f"| {r['case']} | | | | skipped: {r['skipped']} |")
    lines += ["", "Target: >= 100 samples/s for `BOP rgb` on one core. The machine may be shared: the "
              "wall-clock rate then drops with the other processes' load (the 1-minute load average at "
              "the end of the run is in the environment line), while samples per CPU-second is the "
              "rate of one dedicated core. PNG decoding (cv2/libpng) is most of the time."]
    with open(os.path.join(args.out, "datasets_speed.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
