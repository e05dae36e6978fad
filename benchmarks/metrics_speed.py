"""Speed of the pose metrics on the CPU: ADD-S (the hot spot) and a full PoseEvaluator run.

ADD-S needs, for every ground-truth-posed model point, its nearest estimated-posed point: about
2,600 x 2,600 distances per instance. This script times, on the same synthetic-but-realistic poses:

* ``adds(method="kdtree")``: the library's CPU path, one KD-tree of the untransformed model points
  queried with all instances' points at once (the ground-truth points moved into each estimate's
  model frame) on all cores, then the distances recomputed in the camera frame;
* ``adds(method="cdist")``: chunked ``torch.cdist`` + ``argmin`` (the GPU path), on a subset and
  extrapolated, to show why it is not the CPU default;
* the baseline: a plain per-instance numpy/SciPy loop, as the BOP toolkit's ``adi`` and the
  YCB-Video toolbox compute it (transform both point sets, build a ``cKDTree`` of the estimated
  points, query it with the ground-truth points);
* ``PoseEvaluator``: ``update`` (8 images per call) and ``compute`` (ADD, ADD-S, rotation, translation,
  projection, MSSD, MSPD, matching and every aggregate) over the same instances, 3 per image.

Model points are the YCB-Video ``points.xyz`` of ``../shared/data/ycbv_sample`` when present
(first 2,620 of each file), otherwise seeded synthetic surface points. Results are printed and
written to ``benchmarks/results/metrics_speed.json`` and ``.md``.

Usage::

    python benchmarks/metrics_speed.py                    # 15,000 instances (a few minutes)
    python benchmarks/metrics_speed.py --instances 1000   # quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from torchvision_pose.metrics import PoseEvaluator, adds  # noqa: E402
from torchvision_pose.objects import ObjectSet  # noqa: E402

from speed import _git  # noqa: E402

YCBV_MODELS = ROOT.parent / "shared" / "data" / "ycbv_sample" / "models"


def load_points(num_points: int, num_classes: int) -> tuple[list[str], np.ndarray, str]:
    if YCBV_MODELS.is_dir():
        names = sorted(p.name for p in YCBV_MODELS.iterdir() if p.is_dir())[:num_classes]
        pts = np.stack([np.loadtxt(YCBV_MODELS / n / "points.xyz")[:num_points] for n in names])
        if pts.shape[1] == num_points:
            return names, pts, f"YCB-Video points.xyz ({YCBV_MODELS})"
    rng = np.random.default_rng(0)
    names = [f"obj_{i + 1:06d}" for i in range(num_classes)]
    dirs = rng.normal(size=(num_classes, num_points, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    scale = rng.uniform(0.03, 0.1, size=(num_classes, 1, 3))
    return names, dirs * scale, "synthetic ellipsoid surfaces"


def make_poses(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    # Ground truth 0.6-1.5 m away; 80% of estimates near it (a few degrees, ~1 cm), 20% gross errors.
    rng = np.random.default_rng(seed)
    R_gt = Rotation.random(n, random_state=seed).as_matrix()
    t_gt = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.6, 1.5, n)], -1)
    gross = rng.uniform(size=n) < 0.2
    noise = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(5.0)).as_matrix()
    R_est = np.where(gross[:, None, None], Rotation.random(n, random_state=seed + 1).as_matrix(), noise @ R_gt)
    t_est = t_gt + rng.normal(size=(n, 3)) * np.where(gross, 0.05, 0.01)[:, None]
    return {"R_est": R_est, "t_est": t_est, "R_gt": R_gt, "t_gt": t_gt}


def baseline_adi(R_est, t_est, R_gt, t_gt, pts) -> np.ndarray:
    out = np.empty(len(R_est))
    for i in range(len(R_est)):
        est = pts @ R_est[i].T + t_est[i]
        gt = pts @ R_gt[i].T + t_gt[i]
        d, _ = cKDTree(est).query(gt, k=1)
        out[i] = d.mean()
    return out


def timed(fn):
    # Wall time is what the budget is about; the process CPU time (all threads) is kept beside it
    # because this machine's cores are shared and wall time swings with the other jobs' load.
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t0
    timed.last_cpu = time.process_time() - c0
    return out, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--instances", type=int, default=15000)
    parser.add_argument("--points", type=int, default=2620)
    parser.add_argument("--block", type=int, default=1500, help="instances per alternating ADD-S/baseline block")
    parser.add_argument("--cdist-instances", type=int, default=50)
    parser.add_argument("--skip-evaluator", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    n, P = args.instances, args.points
    n_cdist = min(n, args.cdist_instances)

    names, all_pts, source = load_points(P, 21)
    pts = all_pts[0]
    poses = make_poses(n)
    T = {k: torch.from_numpy(v) for k, v in poses.items()}
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(
        f"{n} instances x {P} points ({source}); {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, "
        f"load average {load}"
    )

    # ADD-S and the baseline run block by block, alternating, so that both see the same load when
    # the machine is shared; each of our blocks is one batched adds() call.
    ours_parts, base_parts = [], []
    t_ours = cpu_ours = t_base = cpu_base = 0.0
    pts_t = torch.from_numpy(pts)
    for lo in range(0, n, args.block):
        sl = slice(lo, min(n, lo + args.block))
        out, wall = timed(
            lambda: adds(T["R_est"][sl], T["t_est"][sl], T["R_gt"][sl], T["t_gt"][sl], pts_t, method="kdtree")
        )
        ours_parts.append(out)
        t_ours, cpu_ours = t_ours + wall, cpu_ours + timed.last_cpu
        out, wall = timed(
            lambda: baseline_adi(poses["R_est"][sl], poses["t_est"][sl], poses["R_gt"][sl], poses["t_gt"][sl], pts)
        )
        base_parts.append(out)
        t_base, cpu_base = t_base + wall, cpu_base + timed.last_cpu
    ours = torch.cat(ours_parts)
    base = np.concatenate(base_parts)
    print(
        f"adds kdtree (batched):           {t_ours:8.2f} s   ({1e3 * t_ours / n:.3f} ms/instance; "
        f"CPU time {cpu_ours:.2f} s)"
    )
    print(
        f"baseline numpy/cKDTree loop:     {t_base:8.2f} s   ({1e3 * t_base / n:.3f} ms/instance; "
        f"CPU time {cpu_base:.2f} s)"
    )
    sl = slice(0, n_cdist)
    cd, t_cd = timed(lambda: adds(T["R_est"][sl], T["t_est"][sl], T["R_gt"][sl], T["t_gt"][sl], pts_t, method="cdist"))
    print(
        f"adds cdist on {n_cdist:5d}:             {t_cd:8.2f} s   ({1e3 * t_cd / n_cdist:.3f} ms/instance, "
        f"{t_cd / n_cdist * n:.1f} s extrapolated to {n})"
    )
    max_diff = float(np.abs(ours.numpy() - base).max())
    max_diff_cdist = float(np.abs(cd.numpy() - ours.numpy()[:n_cdist]).max())
    speedup, speedup_cpu = t_base / t_ours, cpu_base / cpu_ours
    print(
        f"speed-up over the baseline: {speedup:.2f}x wall, {speedup_cpu:.2f}x CPU time; "
        f"max |ours - baseline| = {max_diff:.2e} m, max |cdist - kdtree| = {max_diff_cdist:.2e} m"
    )

    evaluator = None
    if not args.skip_evaluator:
        C = all_pts.shape[0]
        objects = ObjectSet(names, torch.from_numpy(all_pts).float())
        K = torch.tensor([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]], dtype=torch.float64)
        labels = torch.from_numpy(np.random.default_rng(1).integers(1, C + 1, size=n))
        ev = PoseEvaluator(objects)

        def feed() -> None:
            # Images of 3 instances, handed over 8 images per update() call, as evaluate(batch_size=8) does.
            images = []
            for lo in range(0, n, 3):
                hi = min(n, lo + 3)
                lab = labels[lo:hi]
                images.append(
                    (
                        {
                            "labels": lab,
                            "scores": torch.ones(hi - lo, dtype=torch.float64),
                            "rotations": T["R_est"][lo:hi],
                            "translations": T["t_est"][lo:hi],
                        },
                        {
                            "labels": lab,
                            "rotations": T["R_gt"][lo:hi],
                            "translations": T["t_gt"][lo:hi],
                            "intrinsics": K,
                        },
                    )
                )
            for b in range(0, len(images), 8):
                batch = images[b : b + 8]
                ev.update([p for p, _ in batch], [t for _, t in batch])

        _, t_update = timed(feed)
        res, t_compute = timed(ev.compute)
        cpu_compute = timed.last_cpu
        evaluator = {
            "images": len(ev),
            "classes": C,
            "update_s": t_update,
            "compute_s": t_compute,
            "compute_cpu_s": cpu_compute,
            "total_s": t_update + t_compute,
            "auc_adds": res["overall"]["auc_adds"],
        }
        print(
            f"PoseEvaluator, {len(ev)} images, {C} classes: update {t_update:.2f} s + compute {t_compute:.2f} s "
            f"= {t_update + t_compute:.2f} s (AUC ADD-S {res['overall']['auc_adds']:.2f})"
        )

    result = {
        "command": "python benchmarks/metrics_speed.py " + " ".join(sys.argv[1:]),
        "instances": n,
        "points": P,
        "points_source": source,
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "processor": platform.processor(),
            "load_average_at_start": load,
        },
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "scipy": __import__("scipy").__version__},
        "adds_kdtree_s": t_ours,
        "adds_kdtree_cpu_s": cpu_ours,
        "adds_cdist_s_measured": t_cd,
        "adds_cdist_instances": n_cdist,
        "adds_cdist_s_extrapolated": t_cd / n_cdist * n,
        "baseline_s": t_base,
        "baseline_cpu_s": cpu_base,
        "speedup_vs_baseline_wall": speedup,
        "speedup_vs_baseline_cpu": speedup_cpu,
        "max_abs_diff_vs_baseline_m": max_diff,
        "max_abs_diff_cdist_vs_kdtree_m": max_diff_cdist,
        "evaluator": evaluator,
        "budget_s_for_15000": 60.0,
        "adds_kdtree_s_scaled_to_15000": t_ours / n * 15000,
        "adds_kdtree_cpu_s_scaled_to_15000": cpu_ours / n * 15000,
        "within_budget": bool(t_ours / n * 15000 < 60.0),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    load_end = os.getloadavg() if hasattr(os, "getloadavg") else None
    result["machine"]["load_average_at_end"] = load_end
    result["git"] = _git(exclude=[":(exclude)benchmarks/results"])
    with open(args.out / "metrics_speed.json", "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    lines = [
        "# Metrics speed",
        "",
        f"Commit `{result['git']['commit']}`" + (" (with uncommitted changes)" if result["git"]["dirty"] else "")
        + ".",
        "",
        f"`{result['command']}`: {n} instances x {P} points ({source}); {os.cpu_count()} CPUs, "
        f"torch threads {torch.get_num_threads()}; torch {torch.__version__}, scipy {result['versions']['scipy']}. "
        f"1-minute load average {load[0] if load else '?':.3g} at the start and "
        f"{load_end[0] if load_end else '?':.3g} at the end: wall times count only the share of the cores this "
        "process got; CPU time (all of its threads) is the load-independent figure.",
        "",
        "| what | wall s | CPU s | wall ms / instance |",
        "| --- | ---: | ---: | ---: |",
        f'| ADD-S, `adds(method="kdtree")` (default on CPU) | {t_ours:.2f} | {cpu_ours:.2f} | {1e3 * t_ours / n:.3f} |',
        f"| ADD-S baseline, per-instance numpy/cKDTree loop (alternating blocks of {args.block} with the above) | "
        f"{t_base:.2f} | {cpu_base:.2f} | {1e3 * t_base / n:.3f} |",
        f'| ADD-S, `adds(method="cdist")`, {n_cdist} instances extrapolated | {t_cd / n_cdist * n:.1f} | - | '
        f"{1e3 * t_cd / n_cdist:.3f} |",
    ]
    if evaluator:
        lines += [
            f"| `PoseEvaluator.update`, {evaluator['images']} images, 8 per call | {evaluator['update_s']:.2f} | - | "
            f"{1e3 * evaluator['update_s'] / n:.3f} |",
            f"| `PoseEvaluator.compute`, every metric | {evaluator['compute_s']:.2f} | "
            f"{evaluator['compute_cpu_s']:.2f} | "
            f"{1e3 * evaluator['compute_s'] / n:.3f} |",
        ]
    lines += [
        "",
        f"Speed-up of ADD-S over the baseline: **{speedup_cpu:.2f}x** CPU time (like for like: the KD-tree "
        f"query may use every core, the baseline loop one), {speedup:.2f}x wall; largest "
        f"difference from the baseline {max_diff:.1e} m. ADD-S scaled to 15,000 instances: "
        f"{t_ours / n * 15000:.1f} s wall, {cpu_ours / n * 15000:.1f} s CPU; the 60 s wall budget is "
        f"{'met' if result['within_budget'] else 'not met'} in this run.",
        "",
    ]
    (args.out / "metrics_speed.md").write_text("\n".join(lines))
    print(f"wrote {args.out / 'metrics_speed.json'} and {args.out / 'metrics_speed.md'}")


if __name__ == "__main__":
    main()
