"""Cost of the pose branch: PoseRCNN against the same torchvision Faster R-CNN, and the PoseCoder.

Measures, for each backbone (torchvision's ``fasterrcnn_resnet50_fpn``,
``fasterrcnn_mobilenet_v3_large_fpn`` and a ResNet-18-FPN ``FasterRCNN``, the detector of
``posercnn_resnet18_fpn``), three models that share one detector:

* ``fasterrcnn``: the torchvision model, built with ``weights=None, weights_backbone=None``;
* ``posercnn``: ``add_pose_head(fasterrcnn, objects)``, the default pose branch (non-local block);
* ``posercnn_no_nl``: ``add_pose_head(fasterrcnn, objects, non_local=False)``, the ablation.

``add_pose_head`` deep-copies the detector, so the three run the same weights and settings and
return the same detections (checked). ``box_score_thresh=0.0``: an untrained detector then keeps
``box_detections_per_img`` detections per image, and the pose branch runs on every one of them;
the counts are reported. Timed:

* inference latency per image, 640x480 input (the transform is set to ``min_size=480,
  max_size=640``, so the network sees the native resolution), batch 1 and batch 4, at
  torchvision's default 100 detections per image, and at batch 1 with 10 detections per image
  (a pose-dataset scene: YCB-Video has 3-9 objects per frame);
* one training step (zero_grad, forward, backward, SGD step) at batch 2 with 4 objects per image;
  the torchvision model gets the same boxes and labels;
* ``PoseCoder`` encode + decode of 10,000 RoIs (float64) against a per-RoI numpy/OpenCV loop of
  the same maths (``docs/conventions.md``, ``cv2.Rodrigues`` for ``R_roi``), checked equal to
  1e-6 before timing;
* peak memory of every configuration in a fresh process (``resource.getrusage`` max RSS on the
  CPU, ``torch.cuda.max_memory_allocated`` on a GPU);
* where the pose branch's time goes: ``torch.profiler`` over one inference and one training step
  of ``posercnn``, with a labelled range per layer (backward ops are attributed to the layer whose
  forward op created them, through the autograd sequence numbers).

Baseline and candidates are measured interleaved (one of each per round, the order rotated every
round) so that the load of a shared machine hits all of them alike; the numbers are medians over
the rounds after the warm-up rounds, and each ratio is the median of the per-round ratios. The
load average is recorded with the numbers. On the CPU the default is one torch thread: with two
threads on an oversubscribed 2-core machine every OpenMP barrier waits for a descheduled thread and
each operator ran 7-10x slower.

Targets (issue 7): pose-branch overhead <= 1.05x at inference and <= 1.15x per training step;
PoseCoder >= 50x faster than the per-RoI loop.

Usage::

    python benchmarks/speed.py                          # all three backbones (20-30 min on 2 busy cores)
    python benchmarks/speed.py --backbones resnet18 --repeats 3
    python benchmarks/speed.py --quick --output /tmp/x  # tiny sizes, 1 repeat (the smoke test)
    python benchmarks/speed.py --pose-roi-output-size 7 --output benchmarks/results/speed_roi7x7  # the 7x7 branch

Prints a table (ratios first) and writes ``speed.json`` and ``speed.md`` to ``--output``
(default ``benchmarks/results``). After each backbone and each later section it writes what it has
to ``speed.partial.json`` there (atomically); ``--resume`` continues an interrupted run from it, at
the same commit and settings, keeping the finished backbones: each ratio still comes from one
invocation's interleaved rounds.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import multiprocessing as mp
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
import torch
import torchvision
from torch import Tensor, nn
from torch.profiler import ProfilerActivity, profile, record_function
from torchvision.models.detection import FasterRCNN, fasterrcnn_mobilenet_v3_large_fpn, fasterrcnn_resnet50_fpn
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PARTIAL = "speed.partial.json"  # an interrupted run's measurements so far (--resume)
sys.path.insert(0, str(ROOT))

from torchvision_pose._files import atomic_write_text  # noqa: E402
from torchvision_pose.models import (  # noqa: E402
    PoseHead,
    add_pose_head,
    posercnn_mobilenet_v3_large_fpn,
    posercnn_resnet18_fpn,
    posercnn_resnet50_fpn,
)
from torchvision_pose.objects import ObjectSet  # noqa: E402
from torchvision_pose.ops import PoseCoder  # noqa: E402
from torchvision_pose.ops.non_local import _floor_affinities  # noqa: E402

BACKBONES = ("resnet50", "mobilenet", "resnet18")
VARIANTS = ("fasterrcnn", "posercnn", "posercnn_no_nl")
POSE_VARIANTS = VARIANTS[1:]
TARGETS = {"inference_ratio_max": 1.05, "training_ratio_max": 1.15, "pose_coder_speedup_min": 50.0}
# YCB-Video's camera (pixels), for a 640x480 image.
K_YCBV = ((1066.778, 0.0, 312.9869), (0.0, 1067.487, 241.3109), (0.0, 0.0, 1.0))
DEFAULT_REPEATS = {"resnet50": 3, "mobilenet": 5, "resnet18": 5}
# Layers labelled in the profiles: (label, path of the module from the model).
DETECTOR_PARTS = (
    ("transform", "transform"),
    ("backbone", "backbone"),
    ("rpn", "rpn"),
    ("box_roi_pool", "roi_heads.box_roi_pool"),
    ("box_head", "roi_heads.box_head"),
    ("box_predictor", "roi_heads.box_predictor"),
)
POSE_PARTS = (
    ("pose_roi_pool", "roi_heads.pose_roi_pool"),
    ("pose_head.non_local", "roi_heads.pose_head.non_local"),
    ("pose_head.convs", "roi_heads.pose_head.convs"),
    ("pose_head.fc", "roi_heads.pose_head.fc"),
    ("pose_predictor", "roi_heads.pose_predictor"),
)
# Methods wrapped (on a private copy of the model) to label them too: (label, owner path, method).
DETECTOR_METHODS = (
    ("box_postprocess_nms", "roi_heads", "postprocess_detections"),
    ("box_sampling", "roi_heads", "select_training_samples"),
    ("transform_postprocess", "transform", "postprocess"),
)
POSE_METHODS = (
    ("pose_sampling", "roi_heads", "select_pose_samples"),
    ("pose_decode", "roi_heads", "_pose_inference"),
    ("pose_loss", "roi_heads", "_pose_loss"),
)
POSE_LABELS = tuple(label for label, _ in POSE_PARTS) + tuple(label for label, _, _ in POSE_METHODS)


# ------------------------------------------------------------------------------------------------
# settings, inputs, models
# ------------------------------------------------------------------------------------------------


def make_settings(args: argparse.Namespace) -> dict[str, Any]:
    quick = args.quick
    backbones = args.backbones or ("resnet18" if quick else ",".join(BACKBONES))
    names = [b.strip() for b in backbones.split(",") if b.strip()]
    for name in names:
        if name not in BACKBONES:
            raise ValueError(f"--backbones must be a comma-separated subset of {BACKBONES}, instead got {name!r}")
    if args.repeats is not None and args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, instead got {args.repeats}")
    if args.warmup is not None and args.warmup < 0:
        raise ValueError(f"--warmup must be >= 0, instead got {args.warmup}")
    if args.pose_roi_output_size < 1:
        raise ValueError(f"--pose-roi-output-size must be >= 1, instead got {args.pose_roi_output_size}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda needs a CUDA device, instead torch.cuda.is_available() is False")
    width, height = (128, 96) if quick else (640, 480)
    repeats = {b: (1 if quick else args.repeats or DEFAULT_REPEATS[b]) for b in names}
    return {
        "backbones": names,
        "device": args.device,
        "threads": args.threads,
        "width": width,
        "height": height,
        "inference_batches": [1, 2] if quick else [1, 4],
        "detections_per_img": 20 if quick else args.detections,
        "few_detections_per_img": 5 if quick else args.few_detections,
        "train_batch": 1 if quick else args.train_batch,
        "objects_per_image": args.objects_per_image,
        "num_objects": args.num_objects,
        "num_points": 64 if quick else 500,
        "coder_rois": 200 if quick else args.coder_rois,
        "pose_roi_output_size": args.pose_roi_output_size,
        "coder_calls_per_round": 3 if quick else 10,
        "repeats": repeats,
        "warmup": args.warmup if args.warmup is not None else (0 if quick else 1),
        "profile": not args.skip_profile,
        "flush_denormal": bool(args.flush_denormal),
        "memory": not args.skip_memory,
        "quick": quick,
        "lr": 1e-4,
        "detector": {
            "weights": None,
            "weights_backbone": None,
            "box_score_thresh": 0.0,
            "min_size": height,
            "max_size": width,
            # --quick: fewer proposals, so the box head's 1,000 RoIs a call do not make most of the smoke run
            "kwargs": {"rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 100, "rpn_pre_nms_top_n_train": 200,
                       "rpn_post_nms_top_n_train": 100, "box_batch_size_per_image": 64} if quick else {},
            "other": "torchvision defaults (rpn, box sampler, nms 0.5), except kwargs (--quick only); 5 trainable "
                     "backbone stages, BatchNorm2d",
        },
    }


def make_objects(settings: dict[str, Any]) -> ObjectSet:
    # Box-shaped point clouds of YCB-Video-like sizes (4-20 cm).
    rng = np.random.default_rng(0)
    points = []
    for _ in range(settings["num_objects"]):
        half = rng.uniform(0.02, 0.1, size=3)
        points.append(rng.uniform(-1.0, 1.0, size=(2000, 3)) * half)
    return ObjectSet.from_points(points, num_points=settings["num_points"])


def intrinsics(settings: dict[str, Any], device: str) -> Tensor:
    K = torch.tensor(K_YCBV, dtype=torch.float32)
    scale = settings["width"] / 640.0
    K[:2] *= scale
    return K.to(device)


def make_images(n: int, settings: dict[str, Any], device: str, seed: int) -> list[Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(3, settings["height"], settings["width"], generator=g).to(device) for _ in range(n)]


def make_targets(
    n: int, objects: ObjectSet, settings: dict[str, Any], device: str, seed: int
) -> tuple[list[dict[str, Tensor]], list[dict[str, Tensor]]]:
    """Pose targets (and their boxes/labels-only copies for torchvision) of ``n`` images.

    Objects 0.6-1.5 m away in front of the camera, boxes = the projection of the object's points.
    """
    rng = np.random.default_rng(seed)
    K = intrinsics(settings, "cpu").double()
    W, H = settings["width"], settings["height"]
    pose_targets, tv_targets = [], []
    for _ in range(n):
        m = settings["objects_per_image"]
        labels = torch.from_numpy(rng.choice(len(objects), size=m, replace=m > len(objects)) + 1)
        Rs, ts, boxes = [], [], []
        for label in labels.tolist():
            R = torch.from_numpy(cv2.Rodrigues(rng.normal(size=3))[0])
            z = rng.uniform(0.6, 1.5)
            u, v = rng.uniform(0.2 * W, 0.8 * W), rng.uniform(0.2 * H, 0.8 * H)
            t = z * torch.linalg.solve(K, torch.tensor([u, v, 1.0], dtype=torch.float64))
            cam = objects.points[label - 1].double() @ R.T + t
            uv = (cam @ K.T)[:, :2] / cam[:, 2:]
            box = torch.cat([uv.min(0).values.clamp(min=0), uv.max(0).values]).clamp(max=max(W, H))
            box[2], box[3] = box[2].clamp(max=W - 1), box[3].clamp(max=H - 1)
            Rs.append(R)
            ts.append(t)
            boxes.append(box)
        boxes_t = torch.stack(boxes).float().to(device)
        labels = labels.to(device)
        tv_targets.append({"boxes": boxes_t, "labels": labels})
        pose_targets.append(
            {
                "boxes": boxes_t,
                "labels": labels,
                "rotations": torch.stack(Rs).float().to(device),
                "translations": torch.stack(ts).float().to(device),
                "intrinsics": intrinsics(settings, device),
            }
        )
    return pose_targets, tv_targets


def build_detector(backbone: str, objects: ObjectSet, settings: dict[str, Any]) -> FasterRCNN:
    """The torchvision Faster R-CNN (untrained) the pose models are built from."""
    kwargs = {
        "num_classes": objects.num_classes,
        "box_score_thresh": 0.0,
        "box_detections_per_img": settings["detections_per_img"],
        "min_size": settings["detector"]["min_size"],
        "max_size": settings["detector"]["max_size"],
        **settings["detector"]["kwargs"],
    }
    if backbone == "resnet50":
        return fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None, **kwargs)
    if backbone == "mobilenet":
        return fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, **kwargs)
    # torchvision has no ResNet-18 Faster R-CNN builder: its FPN backbone helper with the norm layer
    # posercnn_resnet18_fpn uses without weights (trainable BatchNorm2d, all 5 stages trainable).
    body = resnet_fpn_backbone(backbone_name="resnet18", weights=None, norm_layer=nn.BatchNorm2d, trainable_layers=5)
    return FasterRCNN(body, **kwargs)


def build_models(
    backbone: str,
    objects: ObjectSet,
    settings: dict[str, Any],
    variants: tuple[str, ...] = VARIANTS,
    **pose_kwargs: Any,
) -> dict[str, nn.Module]:
    torch.manual_seed(0)
    detector = build_detector(backbone, objects, settings)
    pose_kwargs = {"pose_roi_output_size": settings.get("pose_roi_output_size", 14), **pose_kwargs}
    models: dict[str, nn.Module] = {}
    if "fasterrcnn" in variants:
        models["fasterrcnn"] = detector
    # A single pose variant (the memory child) takes the detector over instead of copying it.
    inplace = "fasterrcnn" not in variants and len(variants) == 1
    if "posercnn" in variants:
        models["posercnn"] = add_pose_head(detector, objects, inplace=inplace, **pose_kwargs)
    if "posercnn_no_nl" in variants:
        models["posercnn_no_nl"] = add_pose_head(detector, objects, non_local=False, inplace=inplace, **pose_kwargs)
    device = settings["device"]
    return {k: m.to(device).eval() for k, m in models.items()}


def builder_check(backbone: str, objects: ObjectSet, settings: dict[str, Any], model: nn.Module) -> dict[str, Any]:
    """Does the library's ``posercnn_*`` builder give the same architecture as add_pose_head?"""
    builder = {
        "resnet50": posercnn_resnet50_fpn,
        "mobilenet": posercnn_mobilenet_v3_large_fpn,
        "resnet18": posercnn_resnet18_fpn,
    }[backbone]
    kwargs: dict[str, Any] = {
        "objects": objects,
        "weights_backbone": None,
        "box_score_thresh": 0.0,
        "box_detections_per_img": settings["detections_per_img"],
        "min_size": settings["detector"]["min_size"],
        "max_size": settings["detector"]["max_size"],
        "pose_roi_output_size": settings.get("pose_roi_output_size", 14),
        **settings["detector"]["kwargs"],
    }
    if backbone != "resnet18":
        kwargs["weights"] = None
    built = builder(**kwargs)
    shapes = lambda m: [(n, tuple(p.shape)) for n, p in m.state_dict().items() if isinstance(p, Tensor)]  # noqa: E731
    return {"builder": builder.__name__, "same_state_dict_shapes": shapes(built) == shapes(model)}


# ------------------------------------------------------------------------------------------------
# timing
# ------------------------------------------------------------------------------------------------


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def timed(fn: Callable[[], Any], device: str) -> tuple[float, float, Any]:
    """(wall seconds, process CPU seconds, result) of one call."""
    _sync(device)
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    _sync(device)
    return time.perf_counter() - t0, time.process_time() - c0, out


def _rotated(seq: tuple[str, ...], k: int) -> list[str]:
    k %= len(seq)
    return list(seq[k:]) + list(seq[:k])


def _summary(samples: list[float]) -> dict[str, Any]:
    return {
        "median": statistics.median(samples),
        "min": min(samples),
        "max": max(samples),
        "all": [round(s, 6) for s in samples],
    }


def _ratios(rounds: list[dict[str, float]], variant: str) -> dict[str, Any]:
    per_round = [r[variant] / r["fasterrcnn"] for r in rounds]
    medians = statistics.median(r[variant] for r in rounds) / statistics.median(r["fasterrcnn"] for r in rounds)
    return {"median_of_round_ratios": statistics.median(per_round), "ratio_of_medians": medians,
            "per_round": [round(x, 4) for x in per_round]}


def infer_call(model: nn.Module, variant: str, images: list[Tensor], K: Tensor) -> Callable[[], Any]:
    if variant == "fasterrcnn":
        return lambda: model(images)
    return lambda: model(images, intrinsics=K)


def train_call(
    model: nn.Module, optimizer: torch.optim.Optimizer, images: list[Tensor], targets: list[dict[str, Tensor]]
) -> Callable[[], float]:
    def step() -> float:
        optimizer.zero_grad(set_to_none=True)
        losses = model(images, targets)
        loss = sum(losses.values())
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    return step


def _count_pose_rois(model: nn.Module) -> tuple[list[int], Any]:
    seen: list[int] = []
    handle = model.roi_heads.pose_head.register_forward_pre_hook(lambda _m, args: seen.append(int(args[0].shape[0])))
    return seen, handle


class _PoseTimer:
    """Wall seconds of the pose branch inside each call of a model, from entering the pose RoI
    pooling to leaving the pose decoding (a forward pre-hook and a method wrapper on the model).

    The branch's share of a call is measured in the same machine state as the rest of that call,
    so the overhead it implies, ``total / (total - pose)``, is free of the round-to-round drift
    that an A/B ratio of two calls carries. It leaves out the pose work outside those two points
    (checking intrinsics, scaling translations back to the input size), a few ms at most. CPU
    only: on a GPU it would have to synchronise, which would stall the call it times.
    """

    def __init__(self, model: nn.Module) -> None:
        self.samples: list[float] = []
        self._heads = model.roi_heads
        self._start = 0.0
        self._handle = self._heads.pose_roi_pool.register_forward_pre_hook(self._enter)
        original = self._heads._pose_inference

        def timed_inference(*args: Any, **kwargs: Any) -> Any:
            out = original(*args, **kwargs)
            self.samples.append(time.perf_counter() - self._start)
            return out

        self._heads._pose_inference = timed_inference  # the instance attribute hides the method

    def _enter(self, _module: nn.Module, _args: Any) -> None:
        self._start = time.perf_counter()

    def close(self) -> None:
        self._handle.remove()
        del self._heads._pose_inference


def bench_inference(
    backbone: str, models: dict[str, nn.Module], objects: ObjectSet, settings: dict[str, Any], loads: list
) -> list[dict[str, Any]]:
    device = settings["device"]
    K = intrinsics(settings, device)
    configs = [(b, settings["detections_per_img"]) for b in settings["inference_batches"]]
    if settings["few_detections_per_img"]:
        configs.append((1, settings["few_detections_per_img"]))
    images = {b: make_images(b, settings, device, seed=b) for b in settings["inference_batches"]}
    wall: dict[tuple, list[dict[str, float]]] = defaultdict(list)
    cpu: dict[tuple, list[dict[str, float]]] = defaultdict(list)
    in_call: dict[tuple, list[dict[str, float]]] = defaultdict(list)
    info: dict[tuple, dict[str, Any]] = {}
    timers: dict[str, _PoseTimer] = {}
    warmup, repeats = settings["warmup"], settings["repeats"][backbone]
    try:
        if device == "cpu":  # see _PoseTimer
            timers.update({v: _PoseTimer(models[v]) for v in POSE_VARIANTS})
        for rnd in range(warmup + repeats):
            loads.append(os.getloadavg())
            for batch, dets in configs:
                for m in models.values():
                    m.roi_heads.detections_per_img = dets
                w_round, c_round, pose_round, outs = {}, {}, {}, {}
                for variant in _rotated(VARIANTS, rnd):
                    before = len(timers[variant].samples) if variant in timers else 0
                    with torch.inference_mode():
                        w, c, out = timed(infer_call(models[variant], variant, images[batch], K), device)
                    w_round[variant], c_round[variant], outs[variant] = w, c, out
                    if variant in timers:
                        pose_round[variant] = sum(timers[variant].samples[before:])
                if rnd >= warmup:
                    wall[(batch, dets)].append(w_round)
                    cpu[(batch, dets)].append(c_round)
                    if timers:
                        in_call[(batch, dets)].append({v: (pose_round[v], w_round[v]) for v in POSE_VARIANTS})
                if (batch, dets) not in info:
                    ref = outs["fasterrcnn"]
                    counts = [int(o["boxes"].shape[0]) for o in ref]
                    same = all(
                        len(outs[v][i]["boxes"]) == counts[i] and torch.equal(outs[v][i]["boxes"], ref[i]["boxes"])
                        and torch.equal(outs[v][i]["labels"], ref[i]["labels"])
                        for v in POSE_VARIANTS
                        for i in range(len(ref))
                    )
                    info[(batch, dets)] = {"detections_per_image": counts, "detections_identical": bool(same)}
            print(f"  {backbone} inference round {rnd + 1}/{warmup + repeats} done (load {os.getloadavg()[0]:.1f})",
                  flush=True)
    finally:
        for timer in timers.values():
            timer.close()
    rows = []
    for batch, dets in configs:
        key = (batch, dets)
        rows.append(
            {
                "backbone": backbone,
                "batch": batch,
                "detections_per_img_setting": dets,
                **info[key],
                "wall_s": {v: _summary([r[v] for r in wall[key]]) for v in VARIANTS},
                "cpu_s": {v: _summary([r[v] for r in cpu[key]]) for v in VARIANTS},
                "wall_ms_per_image": {v: 1e3 * statistics.median(r[v] for r in wall[key]) / batch for v in VARIANTS},
                "ratio": {v: _ratios(wall[key], v) for v in POSE_VARIANTS},
                "ratio_cpu": {v: _ratios(cpu[key], v) for v in POSE_VARIANTS},
                "in_call": ({v: _in_call_summary([r[v] for r in in_call[key]], batch) for v in POSE_VARIANTS}
                            if in_call[key] else {}),
            }
        )
    for m in models.values():
        m.roi_heads.detections_per_img = settings["detections_per_img"]
    return rows


def _in_call_summary(rounds: list[tuple[float, float]], batch: int) -> dict[str, Any]:
    """From (pose branch seconds, call seconds) per round: the branch's share of its own call and
    the overhead that implies against the same call without it, ``1 / (1 - share)``."""
    shares = [pose / total for pose, total in rounds]
    overheads = [1.0 / (1.0 - x) for x in shares]
    return {"pose_ms_per_image": 1e3 * statistics.median(pose for pose, _ in rounds) / batch,
            "share": statistics.median(shares), "overhead": statistics.median(overheads),
            "per_round": [round(x, 4) for x in overheads]}


def _cap_jitter(settings: dict[str, Any]) -> int:
    """``pose_gt_jitter`` that fills every image's pose RoIs up to the ``pose_rois_per_image=64`` cap."""
    return math.ceil(64 / settings["objects_per_image"])


def bench_training(
    backbone: str, models: dict[str, nn.Module], objects: ObjectSet, settings: dict[str, Any], loads: list
) -> list[dict[str, Any]]:
    """One SGD step per model and round, in two pose-RoI regimes: the positives an untrained RPN
    happens to give (``pose_gt_jitter=0``, the default) and the ``pose_rois_per_image`` cap a
    trained RPN reaches (``pose_gt_jitter`` copies of each ground-truth box, then subsampled to 64
    per image; the same as ``add_pose_head(..., pose_gt_jitter=16)``)."""
    device = settings["device"]
    n = settings["train_batch"]
    images = make_images(n, settings, device, seed=100)
    pose_targets, tv_targets = make_targets(n, objects, settings, device, seed=100)
    steps: dict[str, Callable[[], float]] = {}
    for variant, model in models.items():
        model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.SGD(params, lr=settings["lr"], momentum=0.9, weight_decay=1e-4)
        steps[variant] = train_call(model, opt, images, tv_targets if variant == "fasterrcnn" else pose_targets)
    rois, handle = _count_pose_rois(models["posercnn"])
    regimes = {"default": 0, "at_cap": _cap_jitter(settings)}
    wall: dict[str, list[dict[str, float]]] = defaultdict(list)
    cpu: dict[str, list[dict[str, float]]] = defaultdict(list)
    losses: list[float] = []
    pose_rois: dict[str, int] = {}
    warmup, repeats = settings["warmup"], settings["repeats"][backbone]
    for rnd in range(warmup + repeats):
        loads.append(os.getloadavg())
        for regime, jitter in regimes.items():
            for variant in POSE_VARIANTS:
                models[variant].roi_heads.pose_gt_jitter = jitter
            w_round, c_round = {}, {}
            for variant in _rotated(VARIANTS, rnd):
                # The same sampler draws (RPN and box sampling) for every model of a round.
                torch.manual_seed(rnd)
                w, c, loss = timed(steps[variant], device)
                w_round[variant], c_round[variant] = w, c
                losses.append(loss)
                if variant == "posercnn":
                    pose_rois[regime] = rois[-1]
            if rnd >= warmup:
                wall[regime].append(w_round)
                cpu[regime].append(c_round)
        print(f"  {backbone} training round {rnd + 1}/{warmup + repeats} done (load {os.getloadavg()[0]:.1f})",
              flush=True)
    handle.remove()
    for variant in POSE_VARIANTS:
        models[variant].roi_heads.pose_gt_jitter = 0
    for model in models.values():
        model.eval()
    return [
        {
            "backbone": backbone,
            "batch": n,
            "regime": regime,
            "pose_gt_jitter": jitter,
            "objects_per_image": settings["objects_per_image"],
            "pose_rois_per_step": pose_rois[regime],
            "pose_rois_per_image": pose_rois[regime] / n,
            "loss_finite": bool(all(math.isfinite(x) for x in losses)),
            "wall_s": {v: _summary([r[v] for r in wall[regime]]) for v in VARIANTS},
            "cpu_s": {v: _summary([r[v] for r in cpu[regime]]) for v in VARIANTS},
            "ratio": {v: _ratios(wall[regime], v) for v in POSE_VARIANTS},
            "ratio_cpu": {v: _ratios(cpu[regime], v) for v in POSE_VARIANTS},
        }
        for regime, jitter in regimes.items()
    ]


# ------------------------------------------------------------------------------------------------
# PoseCoder against a per-RoI numpy / OpenCV loop
# ------------------------------------------------------------------------------------------------


def _roi_rotation_np(K: np.ndarray, box: np.ndarray) -> np.ndarray:
    """``R_roi`` of one RoI: the shortest arc from ``c_k = (0, 0, 1)`` to the ray through the box
    centre, as a Rodrigues vector (axis ``c_k x c_roi``, angle ``atan2(|v|, c_k . c_roi)``)."""
    u, v = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))
    c_roi = ray / np.linalg.norm(ray)
    axis = np.cross(np.array([0.0, 0.0, 1.0]), c_roi)
    s = np.linalg.norm(axis)
    rvec = axis / s * math.atan2(s, c_roi[2]) if s > 0 else np.zeros(3)
    return cv2.Rodrigues(rvec)[0]


def _matrix_to_quaternion_np(R: np.ndarray) -> np.ndarray:
    # Shepperd's method: the largest of w, x, y, z is computed first (no division by ~0).
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return -q if q[0] < 0 else q


def _quaternion_to_matrix_np(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def encode_loop(R_m2c, t_m2c, boxes, K, ref_size) -> tuple[np.ndarray, np.ndarray]:
    """Per-RoI ``docs/conventions.md`` "Pose codes" encoder (quaternion), numpy + cv2.Rodrigues."""
    n = len(boxes)
    rot, trans = np.empty((n, 4)), np.empty((n, 3))
    fx, fy = K[0, 0], K[1, 1]
    for i in range(n):
        R_roi = _roi_rotation_np(K, boxes[i])
        rot[i] = _matrix_to_quaternion_np(R_roi.T @ R_m2c[i])
        x_r, y_r, z_r = R_roi.T @ t_m2c[i]
        rw, rh = boxes[i, 2] - boxes[i, 0], boxes[i, 3] - boxes[i, 1]
        z_prior = ref_size[i] * math.sqrt(fx * fy / (rw * rh))
        trans[i] = (fx / rw * x_r / z_r, fy / rh * y_r / z_r, math.log(z_r / z_prior))
    return rot, trans


def decode_loop(rot, trans, boxes, K, ref_size) -> tuple[np.ndarray, np.ndarray]:
    """The per-RoI inverse of :func:`encode_loop`."""
    n = len(boxes)
    R_out, t_out = np.empty((n, 3, 3)), np.empty((n, 3))
    fx, fy = K[0, 0], K[1, 1]
    for i in range(n):
        R_roi = _roi_rotation_np(K, boxes[i])
        R_out[i] = R_roi @ _quaternion_to_matrix_np(rot[i])
        rw, rh = boxes[i, 2] - boxes[i, 0], boxes[i, 3] - boxes[i, 1]
        z_r = ref_size[i] * math.sqrt(fx * fy / (rw * rh)) * math.exp(trans[i, 2])
        t_roi = np.array([trans[i, 0] * z_r * rw / fx, trans[i, 1] * z_r * rh / fy, z_r])
        t_out[i] = R_roi @ t_roi
    return R_out, t_out


def make_coder_inputs(n: int, seed: int = 0) -> dict[str, Tensor]:
    """``n`` RoIs of a 640x480 image, each with an object 0.5-2 m away seen near the RoI ray."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor(K_YCBV, dtype=torch.float64)
    wh = 20 + 180 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    centre = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([640.0, 480.0], dtype=torch.float64)
    boxes = torch.cat([centre - wh / 2, centre + wh / 2], dim=1)
    rvec = torch.randn(n, 3, generator=g, dtype=torch.float64)
    R = torch.from_numpy(np.stack([cv2.Rodrigues(r.numpy())[0] for r in rvec]))
    depth = 0.5 + 1.5 * torch.rand(n, 1, generator=g, dtype=torch.float64)
    ray = torch.linalg.solve(K, torch.cat([centre, torch.ones(n, 1, dtype=torch.float64)], 1).T).T
    t = ray * depth + 0.02 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    ref = 0.05 + 0.15 * torch.rand(n, generator=g, dtype=torch.float64)
    return {"R": R, "t": t, "boxes": boxes, "K": K, "ref": ref}


def run_vectorised(data: dict[str, Tensor], validate: bool = True):
    coder = PoseCoder("quat")
    rot, trans = coder.encode(data["R"], data["t"], data["boxes"], data["K"], data["ref"], validate=validate)
    R, t = coder.decode(rot, trans, data["boxes"], data["K"], data["ref"], validate=validate)
    return rot, trans, R, t


def run_loop(np_data: dict[str, np.ndarray]):
    rot, trans = encode_loop(np_data["R"], np_data["t"], np_data["boxes"], np_data["K"], np_data["ref"])
    R, t = decode_loop(rot, trans, np_data["boxes"], np_data["K"], np_data["ref"])
    return rot, trans, R, t


def bench_pose_coder(settings: dict[str, Any], loads: list) -> dict[str, Any]:
    n = settings["coder_rois"]
    data = make_coder_inputs(n)
    np_data = {k: v.numpy() for k, v in data.items()}
    vec = [x.numpy() for x in run_vectorised(data)]
    ref = run_loop(np_data)
    names = ("rot_code", "trans_code", "R_m2c", "t_m2c")
    max_diff = {name: float(np.abs(a - b).max()) for name, a, b in zip(names, vec, ref)}
    equal = all(d <= 1e-6 for d in max_diff.values())
    if not equal:
        raise RuntimeError(f"the per-RoI loop and PoseCoder disagree beyond 1e-6: {max_diff}")
    rounds = settings["warmup"] + max(settings["repeats"].values())
    calls = settings["coder_calls_per_round"]
    samples: dict[str, list[float]] = defaultdict(list)
    for rnd in range(rounds):
        loads.append(os.getloadavg())
        jobs = {
            "loop": lambda: run_loop(np_data),
            "posecoder": lambda: [timed(lambda: run_vectorised(data), "cpu")[0] for _ in range(calls)],
            "posecoder_no_validate": lambda: [
                timed(lambda: run_vectorised(data, validate=False), "cpu")[0] for _ in range(calls)
            ],
        }
        for name in _rotated(tuple(jobs), rnd):
            w, _, out = timed(jobs[name], "cpu")
            if rnd >= settings["warmup"]:
                samples[name].append(w if name == "loop" else statistics.median(out))
    loop_s = statistics.median(samples["loop"])
    ours_s = statistics.median(samples["posecoder"])
    ours_nv = statistics.median(samples["posecoder_no_validate"])
    return {
        "rois": n,
        "dtype": "float64",
        "rotation_repr": "quat",
        "max_abs_diff_vs_loop": max_diff,
        "equal_to_1e-6": equal,
        "loop_s": _summary(samples["loop"]),
        "posecoder_s": _summary(samples["posecoder"]),
        "posecoder_no_validate_s": _summary(samples["posecoder_no_validate"]),
        "loop_us_per_roi": 1e6 * loop_s / n,
        "posecoder_us_per_roi": 1e6 * ours_s / n,
        "speedup": loop_s / ours_s,
        "speedup_no_validate": loop_s / ours_nv,
    }


# ------------------------------------------------------------------------------------------------
# PoseHead configurations on the same pooled features (what a cheaper head would save)
# ------------------------------------------------------------------------------------------------

HEAD_VARIANTS = {
    "default (non-local 128 ch, convs 256 ch)": {},
    "non_local=False": {"non_local": False},
    "non_local_sub_sample=True": {"non_local_sub_sample": True},
    "non_local_channels=64": {"non_local_channels": 64},
    "conv_channels=128": {"conv_channels": 128},
    "sub_sample + conv_channels=128": {"non_local_sub_sample": True, "conv_channels": 128},
    # The same default head on 7x7 pooled RoIs (pose_roi_output_size=7): its input is 4x smaller.
    "7x7 RoIs (pose_roi_output_size=7)": {"resolution": 7},
}


def bench_pose_heads(settings: dict[str, Any], loads: list) -> dict[str, Any]:
    """``PoseHead(256, S, ...)`` alone, on ``(R, 256, S, S)`` pooled features (``S`` 14, or a
    variant's ``resolution``): forward at inference (``R = box_detections_per_img``) and forward +
    backward in training (``R = pose_rois_per_image x batch``, PoseRoIHeads' cap)."""
    device = settings["device"]
    torch.manual_seed(0)
    sizes = {name: kw.get("resolution", 14) for name, kw in HEAD_VARIANTS.items()}
    heads = {name: PoseHead(256, sizes[name], **{k: v for k, v in kw.items() if k != "resolution"}).to(device)
             for name, kw in HEAD_VARIANTS.items()}
    r_inf = settings["detections_per_img"]
    r_train = 16 if settings["quick"] else 64 * settings["train_batch"]
    x_inf = {S: torch.randn(r_inf, 256, S, S, device=device) for S in set(sizes.values())}
    x_train = {S: torch.randn(r_train, 256, S, S, device=device) for S in set(sizes.values())}

    def infer(head: nn.Module) -> Callable[[], Any]:
        def run() -> Any:
            head.eval()
            with torch.inference_mode():
                return head(x_inf[head.resolution])

        return run

    def train(head: nn.Module) -> Callable[[], Any]:
        def run() -> Any:
            head.train()
            head.zero_grad(set_to_none=True)
            x = x_train[head.resolution].clone().requires_grad_(True)  # the gradient reaches the FPN
            head(x).sum().backward()

        return run

    names = tuple(HEAD_VARIANTS)
    samples: dict[str, dict[str, list[float]]] = {"inference": defaultdict(list), "training": defaultdict(list)}
    rounds = settings["warmup"] + max(settings["repeats"].values())
    for rnd in range(rounds):
        loads.append(os.getloadavg())
        for mode, make in (("inference", infer), ("training", train)):
            for name in _rotated(names, rnd):
                w, _, _ = timed(make(heads[name]), device)
                if rnd >= settings["warmup"]:
                    samples[mode][name].append(w)
    out: dict[str, Any] = {"inference_rois": r_inf, "training_rois": r_train, "variants": {}}
    base = {mode: statistics.median(samples[mode][names[0]]) for mode in samples}
    for name in names:
        out["variants"][name] = {
            "resolution": sizes[name],
            "parameters": sum(p.numel() for p in heads[name].parameters()),
            **{f"{mode}_ms": 1e3 * statistics.median(samples[mode][name]) for mode in samples},
            **{f"{mode}_vs_default": statistics.median(samples[mode][name]) / base[mode] for mode in samples},
        }
    return out


def _attention_stats(block: nn.Module, x: Tensor) -> dict[str, float] | None:
    """Affinity range and the share of subnormal ("denormal") and of near-subnormal (< 1e-30)
    float32 weights of a non-local block's softmax attention on ``x``, with the formula's plain
    softmax and with the block's floor."""
    if getattr(block, "mode", "dot_product") == "dot_product" or not hasattr(block, "affinity"):
        return None
    with torch.inference_mode():
        affinity = block.affinity(x)
        tiny = torch.finfo(affinity.dtype).tiny
        out: dict[str, float] = {"affinity_min": affinity.min().item(), "affinity_max": affinity.max().item()}
        for name, a in (("plain", torch.softmax(affinity, dim=-1)),
                        ("floored", torch.softmax(_floor_affinities(affinity), dim=-1))):
            nonzero = a != 0
            out[f"{name}_subnormal_share"] = (nonzero & (a < tiny)).float().mean().item()
            out[f"{name}_below_1e-30_share"] = (nonzero & (a < 1e-30)).float().mean().item()
    return out


def _unfloored(head: nn.Module) -> nn.Module:
    """A copy of a pose head whose non-local block runs the formula's plain softmax (no floor)."""
    plain = copy.deepcopy(head)
    if getattr(plain, "has_non_local", False):
        plain.non_local.floor_affinities = False
    return plain


def _pose_features(model: nn.Module, images: list[Tensor], targets: Any, intrinsics_: Tensor | None) -> Tensor:
    """The pose RoI pooler's output in one forward of ``model`` (as it is: eval or train mode)."""
    captured: dict[str, Tensor] = {}
    handle = model.roi_heads.pose_roi_pool.register_forward_hook(
        lambda _m, _a, out: captured.__setitem__("x", out.detach().clone())
    )
    try:
        with torch.no_grad():  # not inference_mode: autograd can save a no_grad tensor in the timed backward
            model(images, targets) if intrinsics_ is None else model(images, intrinsics=intrinsics_)
    finally:
        handle.remove()
    return captured["x"]


def bench_denormals(
    backbone: str, models: dict[str, nn.Module], objects: ObjectSet, settings: dict[str, Any], loads: list
) -> dict[str, Any]:
    """The model's own pose head on the model's own pooled features, at inference (one image, all
    its detections; forward only) and in training (a training forward's pose RoIs at the
    ``pose_rois_per_image`` cap; forward + backward), each with the non-local block as it is and
    with its affinity floor removed (the plain softmax), and each with torch's default
    floating-point mode and with flush-to-zero of subnormal floats (``torch.set_flush_denormal``),
    interleaved."""
    device = settings["device"]
    model = models["posercnn"]
    x_inf = _pose_features(model, make_images(1, settings, device, seed=1), None, intrinsics(settings, device))
    train_model = copy.deepcopy(model).train()
    train_model.roi_heads.pose_gt_jitter = _cap_jitter(settings)
    n = settings["train_batch"]
    targets, _ = make_targets(n, objects, settings, device, seed=100)
    torch.manual_seed(0)
    x_train = _pose_features(train_model, make_images(n, settings, device, seed=100), targets, None)
    del train_model
    heads = {"floored": model.roi_heads.pose_head}
    heads["unfloored"] = _unfloored(heads["floored"])
    train_heads = {k: copy.deepcopy(h).train() for k, h in heads.items()}
    has_nl = bool(getattr(heads["floored"], "has_non_local", False))

    def infer(h: nn.Module) -> Callable[[], None]:
        def run() -> None:
            with torch.inference_mode():
                h(x_inf)
        return run

    def step(h: nn.Module) -> Callable[[], None]:
        def run() -> None:
            h.zero_grad(set_to_none=True)
            h(x_train).square().mean().backward()
        return run

    cases = [(phase, floor, flush, (infer if phase == "inference" else step)(
        (heads if phase == "inference" else train_heads)[floor]))
        for phase in ("inference", "train") for floor in ("floored", "unfloored") for flush in (False, True)]
    supported = torch.set_flush_denormal(True)
    torch.set_flush_denormal(False)
    cpu: dict[tuple[str, str, bool], list[float]] = defaultdict(list)
    rounds = settings["warmup"] + settings["repeats"][backbone]
    try:
        for rnd in range(rounds + 1):
            loads.append(os.getloadavg())
            for phase, floor, flush, fn in cases if rnd % 2 == 0 else cases[::-1]:
                torch.set_flush_denormal(flush)
                _, c, _ = timed(fn, device)
                if rnd >= settings["warmup"] + 1:  # one more warm-up: the first call pays for allocations
                    cpu[(phase, floor, flush)].append(c)
    finally:
        torch.set_flush_denormal(settings["flush_denormal"])
    med = lambda key: 1e3 * statistics.median(cpu[key])  # noqa: E731
    phases = ("inference", "train")
    return {
        "rois": {"inference": int(x_inf.shape[0]), "train": int(x_train.shape[0])},
        "flush_denormal_supported": bool(supported),
        "attention": {"inference": _attention_stats(heads["floored"].non_local, x_inf) if has_nl else None,
                      "train": _attention_stats(heads["floored"].non_local, x_train) if has_nl else None},
        "cpu_ms": {p: {f: {"default": med((p, f, False)), "flush_denormal": med((p, f, True))}
                       for f in ("floored", "unfloored")} for p in phases},
        "slowdown_from_subnormals": {p: med((p, "floored", False)) / med((p, "floored", True)) for p in phases},
        "floor_speedup": {p: med((p, "unfloored", False)) / med((p, "floored", False)) for p in phases},
    }


# ------------------------------------------------------------------------------------------------
# profile: where the time goes
# ------------------------------------------------------------------------------------------------


def _get(model: nn.Module, path: str) -> Any:
    obj: Any = model
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _label(model: nn.Module, device: str) -> list:
    """Label each detector and pose layer with a ``record_function`` range (forward hooks) and each
    listed method (instance wrappers). Only on a private copy of a model."""
    handles = []

    def enter(label: str):
        def hook(_m, _args):
            _sync(device)
            rf = record_function(label)
            rf.__enter__()
            _m._bench_ranges = getattr(_m, "_bench_ranges", []) + [rf]

        return hook

    def leave(_m, _args, _out):
        _sync(device)
        _m._bench_ranges.pop().__exit__(None, None, None)

    for label, path in DETECTOR_PARTS + POSE_PARTS:
        module = _get(model, path)
        handles.append(module.register_forward_pre_hook(enter(label)))
        handles.append(module.register_forward_hook(leave))
    for label, owner, name in DETECTOR_METHODS + POSE_METHODS:
        obj = _get(model, owner)
        method = getattr(obj, name)

        def wrapped(*a, _method=method, _label=label, **kw):
            with record_function(_label):
                out = _method(*a, **kw)
                _sync(device)
                return out

        setattr(obj, name, wrapped)
    return handles


def _attribute(prof, labels: set[str]) -> dict[str, dict[str, Any]]:
    """Forward and backward milliseconds, and milliseconds per operator, of each labelled range.

    A forward op belongs to its innermost labelled range. A backward node
    (``autograd::engine::evaluate_function: ...``) belongs to the range of the forward op that
    created it: the *last* forward op reporting its sequence number (ops that create no node
    report the counter's next value too). Parameter-gradient accumulation is kept apart."""
    events = sorted(prof.events(), key=lambda e: e.time_range.start)

    def owner(e) -> str | None:
        p = e
        while p is not None:
            if p.name in labels:
                return p.name
            p = p.cpu_parent
        return None

    out: dict[str, dict[str, Any]] = defaultdict(
        lambda: {"forward_ms": 0.0, "backward_ms": 0.0, "ops": defaultdict(float)}
    )
    def in_backward(e) -> bool:
        p = e
        while p is not None:
            if p.name.startswith("autograd::engine::evaluate_function:"):
                return True
            p = p.cpu_parent
        return False

    seq_owner: dict[int, str | None] = {}
    for e in events:
        if e.name in labels:
            out[e.name]["forward_ms"] += e.cpu_time_total / 1e3
        elif e.sequence_nr >= 0 and not e.name.startswith("autograd::") and not in_backward(e):
            seq_owner[e.sequence_nr] = owner(e)
    for e in events:
        if e.name in labels:
            continue
        if e.name.startswith("autograd::engine::evaluate_function:"):
            if e.cpu_parent is None:
                if "AccumulateGrad" in e.name:
                    lab = "param_grad_accumulation"
                else:
                    lab = seq_owner.get(e.sequence_nr) or "backward_unattributed"
                out[lab]["backward_ms"] += e.cpu_time_total / 1e3
                out[lab]["ops"]["backward " + e.name.split(": ", 1)[1]] += e.cpu_time_total / 1e3
            continue
        lab = owner(e)
        if lab is not None and not e.name.startswith("autograd::"):
            out[lab]["ops"][e.name] += e.self_cpu_time_total / 1e3
    return {lab: {"forward_ms": d["forward_ms"], "backward_ms": d["backward_ms"], "ops": dict(d["ops"])}
            for lab, d in out.items()}


def _median_parts(rounds: list[dict[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per label, the median over profiled rounds of forward, backward and per-op milliseconds."""
    labels = {lab for r in rounds for lab in r}
    out = {}
    for lab in labels:
        get = lambda key: statistics.median(r.get(lab, {}).get(key, 0.0) for r in rounds)  # noqa: E731
        ops = {op for r in rounds for op in r.get(lab, {}).get("ops", {})}
        op_ms = {op: statistics.median(r.get(lab, {}).get("ops", {}).get(op, 0.0) for r in rounds) for op in ops}
        top = sorted(op_ms.items(), key=lambda kv: -kv[1])[:4]
        out[lab] = {"forward_ms": get("forward_ms"), "backward_ms": get("backward_ms"),
                    "top_ops_ms": {k: round(v, 3) for k, v in top}}
    return out


def bench_profile(
    backbone: str, models: dict[str, nn.Module], objects: ObjectSet, settings: dict[str, Any]
) -> dict[str, Any]:
    """``torch.profiler`` over inference (batch 1) and one training step of ``posercnn``, a few
    rounds each (medians: the profiler's times are wall-clock, and the machine is shared)."""
    device = settings["device"]
    labels = {lab for lab, _ in DETECTOR_PARTS + POSE_PARTS} | {lab for lab, _, _ in DETECTOR_METHODS + POSE_METHODS}
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    rounds = max(1, min(3, settings["repeats"][backbone]))
    result: dict[str, Any] = {}

    model = copy.deepcopy(models["posercnn"]).eval()
    _label(model, device)
    K = intrinsics(settings, device)
    images = make_images(1, settings, device, seed=1)
    parts, totals = [], []
    with torch.inference_mode():
        model(images, intrinsics=K)
        for _ in range(rounds):
            with profile(activities=activities) as prof:
                w, _, out = timed(lambda: model(images, intrinsics=K), device)
            parts.append(_attribute(prof, labels))
            totals.append(1e3 * w)
    result["inference"] = {"batch": 1, "rounds": rounds, "detections": int(out[0]["boxes"].shape[0]),
                           "total_ms": statistics.median(totals), "parts": _median_parts(parts)}
    del model

    model = copy.deepcopy(models["posercnn"]).train()
    _label(model, device)
    # Profile the step where the branch costs most: its RoIs at the pose_rois_per_image cap.
    model.roi_heads.pose_gt_jitter = _cap_jitter(settings)
    n = settings["train_batch"]
    images = make_images(n, settings, device, seed=100)
    targets, _ = make_targets(n, objects, settings, device, seed=100)
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=settings["lr"], momentum=0.9)
    step = train_call(model, opt, images, targets)
    rois, handle = _count_pose_rois(model)
    torch.manual_seed(0)
    step()
    parts, totals = [], []
    for rnd in range(rounds):
        torch.manual_seed(1 + rnd)
        with profile(activities=activities) as prof:
            w, _, _ = timed(step, device)
        parts.append(_attribute(prof, labels))
        totals.append(1e3 * w)
    handle.remove()
    del model
    result["training"] = {"batch": n, "rounds": rounds, "pose_rois": rois[-1], "pose_gt_jitter": _cap_jitter(settings),
                          "total_ms": statistics.median(totals), "parts": _median_parts(parts)}
    for mode in ("inference", "training"):
        r = result[mode]
        pose_ms = sum(p["forward_ms"] + p["backward_ms"] for lab, p in r["parts"].items() if lab in POSE_LABELS)
        r["pose_branch_ms"] = pose_ms
        r["pose_branch_share"] = pose_ms / r["total_ms"]
    print(f"  {backbone} profile done", flush=True)
    return result


# ------------------------------------------------------------------------------------------------
# peak memory, one fresh process per configuration
# ------------------------------------------------------------------------------------------------


def _rss_mb() -> float:
    # ru_maxrss is in KiB on Linux.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _memory_child(config: dict[str, Any], settings: dict[str, Any], conn) -> None:
    try:
        if settings["threads"]:
            torch.set_num_threads(settings["threads"])
        torch.set_flush_denormal(settings["flush_denormal"])
        device = settings["device"]
        kind = config["kind"]
        if kind == "pose_coder":
            data = make_coder_inputs(settings["coder_rois"])
            np_data = {k: v.numpy() for k, v in data.items()}
            before = _rss_mb()
            if config["variant"] == "loop":
                run_loop(np_data)
            else:
                run_vectorised(data)
        else:
            objects = make_objects(settings)
            jitter = {"pose_gt_jitter": config["pose_gt_jitter"]} if config.get("pose_gt_jitter") else {}
            variant = config["variant"]
            model = build_models(config["backbone"], objects, settings, (variant,), **jitter)[variant]
            if kind == "inference":
                images = make_images(config["batch"], settings, device, seed=config["batch"])
                call = infer_call(model, config["variant"], images, intrinsics(settings, device))
                fn = lambda: call()  # noqa: E731
            else:
                model.train()
                images = make_images(config["batch"], settings, device, seed=100)
                pose_t, tv_t = make_targets(config["batch"], objects, settings, device, seed=100)
                params = [p for p in model.parameters() if p.requires_grad]
                opt = torch.optim.SGD(params, lr=settings["lr"], momentum=0.9)
                fn = train_call(model, opt, images, tv_t if config["variant"] == "fasterrcnn" else pose_t)
            if device == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            before = _rss_mb()
            torch.manual_seed(0)
            if kind == "inference":
                with torch.inference_mode():
                    fn()
            else:
                fn()
            if device == "cuda":
                torch.cuda.synchronize()
                conn.send({"peak_mb": torch.cuda.max_memory_allocated() / 2**20,
                           "increase_mb": (torch.cuda.max_memory_allocated() - base) / 2**20,
                           "measure": "torch.cuda.max_memory_allocated"})
                return
        after = _rss_mb()
        conn.send({"peak_mb": after, "increase_mb": after - before, "before_run_mb": before,
                   "measure": "getrusage ru_maxrss"})
    except Exception as exc:  # reported by the parent
        conn.send({"error": f"{type(exc).__name__}: {exc}"})
    finally:
        conn.close()


def bench_memory(settings: dict[str, Any]) -> list[dict[str, Any]]:
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", "torch", "torchvision", "cv2", "torchvision_pose.models"])
    configs = []
    for backbone in settings["backbones"]:
        for variant in VARIANTS:
            for batch in settings["inference_batches"][: 1 if settings["quick"] else None]:
                configs.append({"kind": "inference", "backbone": backbone, "variant": variant, "batch": batch})
            configs.append({"kind": "training", "backbone": backbone, "variant": variant,
                            "batch": settings["train_batch"], "pose_gt_jitter": 0})
            if variant != "fasterrcnn" and not settings["quick"]:
                configs.append({"kind": "training", "backbone": backbone, "variant": variant,
                                "batch": settings["train_batch"], "pose_gt_jitter": _cap_jitter(settings)})
    configs += [{"kind": "pose_coder", "variant": v, "rois": settings["coder_rois"]} for v in ("posecoder", "loop")]
    rows = []
    for i, config in enumerate(configs):
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_memory_child, args=(config, settings, child))
        proc.start()
        child.close()
        try:
            res = parent.recv()
        except EOFError:
            res = {"error": f"the child died (exit code {proc.exitcode})"}
        proc.join()
        if "error" in res:
            raise RuntimeError(f"memory measurement of {config} failed: {res['error']}")
        rows.append({**config, **res})
        print(f"  memory {i + 1}/{len(configs)}: {config} -> peak {res['peak_mb']:.0f} MiB "
              f"(+{res['increase_mb']:.0f} MiB during the run)", flush=True)
    return rows


# ------------------------------------------------------------------------------------------------
# reporting
# ------------------------------------------------------------------------------------------------


def _git(exclude: Sequence[str] = ()) -> dict[str, Any]:
    """HEAD and whether the working tree differs from it (``exclude``: git pathspecs left out)."""

    def run(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    status = run("status", "--porcelain", *(["--", ".", *exclude] if exclude else []))
    return {"commit": run("rev-parse", "HEAD") or None, "dirty": bool(status),
            "changed_files": len(status.splitlines())}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: str) -> dict[str, Any]:
    info = {
        "cpu": _cpu_model(),
        # The instruction set torch's CPU kernels dispatch to (AVX2, AVX512, ...): a VM's CPU name can
        # hide it ("AMD EPYC"), and two such machines' trainings differ in their last bits.
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "device": device,
    }
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name()
    return info


def cpu_pressure() -> str | None:
    """``/proc/pressure/cpu`` "some" line: the share of time runnable tasks waited for a CPU."""
    try:
        return Path("/proc/pressure/cpu").read_text().splitlines()[0]
    except (OSError, IndexError):
        return None


def _memory_of(
    memory: list[dict[str, Any]], kind: str, backbone: str, variant: str, batch: int, jitter: int = 0
) -> str:
    if variant == "fasterrcnn":
        jitter = 0  # the detector has no pose branch: one measurement serves both regimes
    for m in memory:
        key = (m["kind"], m.get("backbone"), m["variant"], m.get("batch"), m.get("pose_gt_jitter", 0))
        if key == (kind, backbone, variant, batch, jitter):
            return f"{m['peak_mb']:.0f} (+{m['increase_mb']:.0f})"
    return "-"


def _training_what(r: dict[str, Any]) -> str:
    what = f"{r['backbone']} training step, batch {r['batch']}"
    if r["regime"] == "at_cap":
        what += f", pose RoIs at the cap (pose_gt_jitter={r['pose_gt_jitter']})"
    return what


def _both(r: dict[str, Any], target: float) -> str:
    """The wall-time ratio, the CPU-time ratio, and whether they agree on the target."""
    wall = r["ratio"]["posercnn"]["median_of_round_ratios"]
    cpu = r["ratio_cpu"]["posercnn"]["median_of_round_ratios"]
    nonl = r["ratio"]["posercnn_no_nl"]["median_of_round_ratios"]
    txt = f"{wall:.3f}x wall time, {cpu:.3f}x CPU time (no non-local {nonl:.3f}x)"
    if wall > target >= cpu:
        txt += "; the CPU-time ratio meets the target, the wall-time one does not"
    elif cpu > target >= wall:
        txt += "; the wall-time ratio meets the target, the CPU-time one does not"
    return txt


def result_rows(result: dict[str, Any]) -> list[list[str]]:
    """The table: one row per measurement, ratios first."""
    rows = []
    memory = result.get("memory") or []
    t_inf, t_train = TARGETS["inference_ratio_max"], TARGETS["training_ratio_max"]
    for r in result["inference"]:
        dets = r["detections_per_image"]
        ratio = r["ratio"]["posercnn"]["median_of_round_ratios"]
        what = f"{r['backbone']} inference, batch {r['batch']}"
        if r["detections_per_img_setting"] != result["settings"]["detections_per_img"]:
            what += f", {r['detections_per_img_setting']} detections/image"
        rows.append([
            what, f"{ratio:.3f}", f"{r['ratio']['posercnn_no_nl']['median_of_round_ratios']:.3f}",
            f"{r['ratio_cpu']['posercnn']['median_of_round_ratios']:.3f}", _in_call_cell(r),
            f"<= {t_inf}", "yes" if ratio <= t_inf else "NO",
            *(f"{r['wall_ms_per_image'][v]:.0f}" for v in VARIANTS),
            f"{min(dets)}-{max(dets)}" if min(dets) != max(dets) else str(dets[0]),
            " / ".join(_memory_of(memory, "inference", r["backbone"], v, r["batch"]) for v in VARIANTS)
            if r["detections_per_img_setting"] == result["settings"]["detections_per_img"] else "-",
        ])
    for r in result["training"]:
        ratio = r["ratio"]["posercnn"]["median_of_round_ratios"]
        rows.append([
            _training_what(r), f"{ratio:.3f}",
            f"{r['ratio']['posercnn_no_nl']['median_of_round_ratios']:.3f}",
            f"{r['ratio_cpu']['posercnn']['median_of_round_ratios']:.3f}", "-",
            f"<= {t_train}", "yes" if ratio <= t_train else "NO",
            *(f"{1e3 * r['wall_s'][v]['median']:.0f}" for v in VARIANTS),
            f"{r['pose_rois_per_step']} pose RoIs",
            " / ".join(_memory_of(memory, "training", r["backbone"], v, r["batch"], r["pose_gt_jitter"])
                       for v in VARIANTS),
        ])
    pc = result["pose_coder"]
    mem = {m["variant"]: f"{m['peak_mb']:.0f} (+{m['increase_mb']:.0f})" for m in memory if m["kind"] == "pose_coder"}
    rows.append([
        f"PoseCoder encode+decode, {pc['rois']} RoIs (speed-up over the loop)", f"{pc['speedup']:.0f}x",
        f"{pc['speedup_no_validate']:.0f}x (validate=False)", "-", "-", f">= {TARGETS['pose_coder_speedup_min']:.0f}x",
        "yes" if pc["speedup"] >= TARGETS["pose_coder_speedup_min"] else "NO",
        f"{1e3 * pc['loop_s']['median']:.0f} (loop)", f"{1e3 * pc['posecoder_s']['median']:.1f}", "-", "-",
        f"{mem.get('loop', '-')} (loop) / {mem.get('posecoder', '-')}",
    ])
    return rows


def _in_call(r: dict[str, Any]) -> dict[str, Any] | None:
    """An inference row's in-call estimate for ``posercnn`` (``None`` where not measured)."""
    return (r.get("in_call") or {}).get("posercnn")


def _in_call_cell(r: dict[str, Any]) -> str:
    d = _in_call(r)
    return f"{d['overhead']:.3f} ({d['pose_ms_per_image']:.0f} ms)" if d else "-"


HEADER = [
    "what", "ratio posercnn / fasterrcnn", "ratio, no non-local", "ratio of CPU times",
    "in-call estimate (pose ms / image)", "target", "met",
    "fasterrcnn ms", "posercnn ms", "no non-local ms", "detections / image", "peak RSS MiB (+run)",
]


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _per_detection_ms(result: dict[str, Any], backbone: str) -> tuple[float, float] | None:
    """(pose branch ms per detection, detector ms per image), from the batch-1 inference row with
    the most detections (``None`` without one).

    One row alone: the difference of two rows' overheads is smaller than this machine's
    round-to-round noise. The branch's time is the in-call one where measured (else the row's
    extra time over the detector); its fixed costs (a few ms) make this a slight over-estimate.
    """
    rows = [r for r in result["inference"] if r["backbone"] == backbone and r["batch"] == 1]
    if not rows:
        return None
    hi = max(rows, key=lambda r: r["detections_per_image"][0])
    in_call = _in_call(hi)
    if in_call:  # the branch's own time: free of the round-to-round drift of a difference of calls
        extra = in_call["pose_ms_per_image"]
    else:
        extra = hi["wall_ms_per_image"]["posercnn"] - hi["wall_ms_per_image"]["fasterrcnn"]
    return extra / hi["detections_per_image"][0], hi["wall_ms_per_image"]["fasterrcnn"]


def _ratio_verdict(head: str, ratio: float, target: float, rounds: Sequence[float] = ()) -> str:
    """One target line for an overhead ratio: met, or by how much it is missed, and the spread of
    the per-round ratios (when the target lies inside it, this run cannot tell the two apart)."""
    if ratio <= target:
        line = f"- {head}: **met** (<= {target}x)."
    else:
        line = (f"- {head}: **NOT met**, {ratio - target:+.3f}x over the {target}x target "
                f"({100 * (ratio - 1):.0f} % overhead instead of {100 * (target - 1):.0f} %).")
    if len(rounds) > 1:
        lo, hi = min(rounds), max(rounds)
        line += f" Rounds {lo:.3f}-{hi:.3f}"
        line += (": the target lies inside this spread, so the verdict is within the noise." if lo <= target < hi
                 else ".")
    return line


def verdicts(result: dict[str, Any]) -> list[str]:
    lines = []
    t_inf, t_train = TARGETS["inference_ratio_max"], TARGETS["training_ratio_max"]
    t_coder = TARGETS["pose_coder_speedup_min"]
    for r in result["inference"]:
        ratio = r["ratio"]["posercnn"]["median_of_round_ratios"]
        head = (f"Inference, {r['backbone']}, batch {r['batch']}, {r['detections_per_image'][0]} detections/image: "
                + _both(r, t_inf))
        line = _ratio_verdict(head, ratio, t_inf, r["ratio"]["posercnn"].get("per_round", ()))
        in_call = _in_call(r)
        if in_call:
            ok = in_call["overhead"] <= t_inf
            line += (" In-call estimate (the pose branch's share of each posercnn call, "
                     f"{in_call['pose_ms_per_image']:.0f} "
                     f"ms per image): {in_call['overhead']:.3f}x, rounds {min(in_call['per_round']):.3f}-"
                     f"{max(in_call['per_round']):.3f}, {'within' if ok else 'over'} the target.")
        lines.append(line)
    for r in result["training"]:
        ratio = r["ratio"]["posercnn"]["median_of_round_ratios"]
        regime = " (at the 64/image cap)" if r["regime"] == "at_cap" else ""
        head = (f"Training step, {r['backbone']}, batch {r['batch']}, {r['pose_rois_per_step']} pose RoIs{regime}: "
                + _both(r, t_train))
        lines.append(_ratio_verdict(head, ratio, t_train, r["ratio"]["posercnn"].get("per_round", ())))
    pc = result["pose_coder"]
    ok = pc["speedup"] >= t_coder
    lines.append(f"- PoseCoder, {pc['rois']} RoIs: {pc['speedup']:.0f}x faster than the per-RoI loop "
                 f"({pc['posecoder_us_per_roi']:.2f} vs {pc['loop_us_per_roi']:.1f} us/RoI; "
                 f"{pc['speedup_no_validate']:.0f}x with validate=False): **{'met' if ok else 'NOT met'}** "
                 f"(>= {t_coder:.0f}x).")
    for backbone in result["settings"]["backbones"]:
        per = _per_detection_ms(result, backbone)
        if per is not None and per[0] > 0:
            ms, det_ms = per
            lines.append(f"- {backbone}: the pose branch costs about {ms:.1f} ms per detection (the "
                         f"most-detections row's pose time per detection) against "
                         f"{det_ms:.0f} ms for the detector, so 5 % allows about "
                         f"{0.05 * det_ms / ms:.0f} detections per image on this machine.")
    return lines


def _profile_lines(prof: dict[str, Any]) -> list[str]:
    lines = []
    for backbone, p in prof.items():
        for mode in ("inference", "training"):
            r = p[mode]
            what = (f"{r['detections']} detections" if mode == "inference"
                    else f"{r['pose_rois']} pose RoIs, at the cap: pose_gt_jitter={r['pose_gt_jitter']}")
            lines += [
                "",
                f"**{backbone}, {mode}** (batch {r['batch']}, {what}): {r['total_ms']:.0f} ms under the profiler; "
                f"pose branch {r['pose_branch_ms']:.0f} ms = {100 * r['pose_branch_share']:.1f} % of the "
                f"pose model (overhead ~ 1 / (1 - share) = {1 / max(1e-9, 1 - r['pose_branch_share']):.3f}x).",
                "",
                "| layer | forward ms | backward ms | % of the step | top operators (ms) |",
                "| --- | ---: | ---: | ---: | --- |",
            ]
            parts = sorted(r["parts"].items(), key=lambda kv: -(kv[1]["forward_ms"] + kv[1]["backward_ms"]))
            for lab, d in parts:
                tot = d["forward_ms"] + d["backward_ms"]
                if tot < 0.005 * r["total_ms"] and lab not in POSE_LABELS:
                    continue
                name = f"**{lab}**" if lab in POSE_LABELS else lab
                ops = ", ".join(f"{k} {v:.1f}" for k, v in list(d["top_ops_ms"].items())[:3])
                lines.append(f"| {name} | {d['forward_ms']:.1f} | {d['backward_ms']:.1f} | "
                             f"{100 * tot / r['total_ms']:.1f} | {ops} |")
    return lines


def _load_reading(result: dict[str, Any]) -> str:
    """Whether other jobs shared the CPU: a 1-minute load above the benchmark's own threads."""
    loads, m = result["load_average"], result["machine"]
    own = m["torch_threads"] or m["cores"]
    if loads["max_1min"] > own + 0.75:
        return (f"other jobs shared the CPU (load up to {loads['max_1min']:.1f} with {own} benchmark thread"
                f"{'s' if own != 1 else ''}), so wall times are inflated and noisy; CPU times are the steadier "
                "measure.")
    return (f"no other job ran beside the benchmark (the load stayed at its {own} thread{'s' if own != 1 else ''}), "
            "so wall and CPU times agree.")


def _cpu_line(m: dict[str, Any]) -> str:
    """The CPU's name with its kernels' instruction set (absent from results written before it)."""
    return m["cpu"] + (f" ({m['cpu_capability']})" if m.get("cpu_capability") else "")


def write_markdown(result: dict[str, Any], path: Path) -> None:
    s, m, g = result["settings"], result["machine"], result["git"]
    loads = result["load_average"]
    pooled = s.get("pose_roi_output_size", 14)  # absent from results written before the option
    lines = [
        "# Speed of the pose branch (`benchmarks/speed.py`)",
        "",
        f"`{result['command']}` at commit `{g['commit']}`{' (dirty working tree)' if g['dirty'] else ''}; "
        f"{_cpu_line(m)}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} thread"
        f"{'s' if m['torch_threads'] != 1 else ''}), torchvision {m['torchvision']}, device {m['device']}"
        f"{' (' + m['gpu'] + ')' if 'gpu' in m else ''}. Load average (1 min) {loads['start'][0]:.1f} at the start, "
        f"{loads['min_1min']:.1f}-{loads['max_1min']:.1f} during, {loads['end'][0]:.1f} at the end "
        f"(`/proc/pressure/cpu` at the end: `{loads['cpu_pressure_end']}`): {_load_reading(result)}"
        + (f" This report was rewritten from `speed.json` at commit `{result['report_git']['commit']}`"
           f"{' (dirty working tree)' if result['report_git']['dirty'] else ''}." if result.get("report_git") else "")
        + (f" The run was interrupted and continued with `--resume` {len(result['resumed'])} time(s), keeping "
           + "; then ".join(", ".join(r["kept"]) or "nothing" for r in result["resumed"])
           + ": every ratio still comes from one invocation's interleaved rounds." if result.get("resumed") else ""),
        "",
        f"Settings: {s['width']}x{s['height']} input, the transform at `min_size={s['detector']['min_size']}, "
        f"max_size={s['detector']['max_size']}` (no resize), {s['num_objects']} objects "
        f"({s['num_objects'] + 1} classes), `weights=None, weights_backbone=None`, `box_score_thresh=0.0`, "
        + "".join(f"`{k}={v}`, " for k, v in s["detector"].get("kwargs", {}).items())  # --quick's; older files lack it
        + f"`box_detections_per_img={s['detections_per_img']}` (and {s['few_detections_per_img']} in the "
        f"few-detection row), training batch {s['train_batch']} with {s['objects_per_image']} objects per image, "
        f"SGD lr {s['lr']}, pose RoIs pooled {pooled}x{pooled} (`pose_roi_output_size`); median of "
        f"{', '.join(f'{b} {n}' for b, n in s['repeats'].items())} interleaved rounds after {s['warmup']} "
        "warm-up round(s). Ratios are medians of per-round ratios of wall times "
        "(each round times the three models back to back, in a rotated order); the CPU-time ratio is the "
        "same for process CPU time, which the other jobs on the machine disturb less. The in-call estimate "
        "times the pose branch inside each `posercnn` call (from its RoI pooling to its decoding) and gives "
        "`call / (call - branch)`: the same ratio measured within one call, free of the drift between calls "
        "that the A/B ratios carry (it leaves out the few ms of pose work outside the branch).",
        "",
        *_markdown_table(HEADER, result_rows(result)),
        "",
        "Peak RSS is `getrusage` max RSS of a fresh process per configuration (it includes the ~1 GiB of an "
        "imported torch); `(+run)` is how much the run raised it above the built model. "
        "`posercnn` is `add_pose_head(fasterrcnn, objects)`, `no non-local` the same with `non_local=False`; "
        "both return exactly the detections of `fasterrcnn` ("
        + ("checked: identical" if all(r["detections_identical"] for r in result["inference"]) else
           "NOT identical in some rows, see speed.json")
        + "). "
        + "; ".join(f"`{b['builder']}` builds the same state-dict shapes: {b['same_state_dict_shapes']}"
                    for b in result["builders"].values())
        + ".",
        "",
        "## Targets",
        "",
        *verdicts(result),
    ]
    if result.get("profile"):
        lines += [
            "",
            "## Where the pose branch's time goes (torch.profiler)",
            "",
            "One call of `posercnn` under `torch.profiler`, each layer in a labelled range; backward "
            "nodes are charged to the layer whose forward op created them (autograd sequence numbers). "
            "Pose-branch layers in bold. " + _branch_shape_text(pooled),
            *_profile_lines(result["profile"]),
        ]
    if result.get("pose_heads"):
        lines += _head_lines(result["pose_heads"])
    if result.get("denormals"):
        lines += _denormal_lines(result["denormals"])
    lines += ["", "## Reading: why a target is missed, and what would fix it", "", *result["analysis"], ""]
    atomic_write_text(path, "\n".join(lines))


def analysis(result: dict[str, Any]) -> list[str]:
    """A plain reading of the numbers (generated, so that it always matches them)."""
    out = []
    t_inf, t_train = TARGETS["inference_ratio_max"], TARGETS["training_ratio_max"]
    missed_inf = [r for r in result["inference"] if r["ratio"]["posercnn"]["median_of_round_ratios"] > t_inf]
    missed_train = [r for r in result["training"] if r["ratio"]["posercnn"]["median_of_round_ratios"] > t_train]
    if not missed_inf and not missed_train:
        out.append("Every pose-overhead target is met in this run.")
    for backbone, p in (result.get("profile") or {}).items():
        for mode in ("inference", "training"):
            r = p[mode]
            pose = {lab: d["forward_ms"] + d["backward_ms"] for lab, d in r["parts"].items() if lab in POSE_LABELS}
            tot = sum(pose.values())
            if tot <= 0:
                continue
            ranked = sorted(pose.items(), key=lambda kv: -kv[1])
            desc = ", ".join(f"`{lab}` {ms:.0f} ms ({100 * ms / tot:.0f} %)" for lab, ms in ranked[:5])
            unit = f"{r['detections']} detections" if mode == "inference" else f"{r['pose_rois']} pose RoIs"
            out.append(f"- {backbone} {mode} ({unit}): the pose branch takes {tot:.0f} of {r['total_ms']:.0f} ms "
                       f"({100 * tot / r['total_ms']:.0f} %): {desc}.")
    if missed_inf:
        default_dets = result["settings"]["detections_per_img"]
        few = [r for r in result["inference"] if r["detections_per_img_setting"] != default_dets]
        few_txt = ", ".join(f"{r['backbone']} {r['ratio']['posercnn']['median_of_round_ratios']:.3f}x" for r in few)
        out += [
            "",
            "Inference: the pose branch runs once per *final detection*. With `box_score_thresh=0.0` an untrained "
            f"detector keeps `box_detections_per_img={result['settings']['detections_per_img']}` per image, and the "
            "branch's per-RoI work ("
            + _per_roi_work_text(result["settings"].get("pose_roi_output_size", 14), default_dets)
            + ", per `PoseHead`'s layers), a large fraction of a detector at 640x480. The overhead is linear in "
            "the detection count"
            + (f": at {few[0]['detections_per_image'][0]} detections per image it is {few_txt}" if few else "")
            + ". Fixes, all in `torchvision_pose/models`:",
            "  1. run the branch only on detections that will be used: a `pose_score_thresh` and/or a "
            "`pose_detections_per_img` cap in `PoseRoIHeads` (pose datasets have < 10 objects per image);",
            "  2. a cheaper per-RoI head (`pose_roi_output_size=7`, `speed.py --pose-roi-output-size 7`, or "
            "`PoseHead` arguments, measured in the PoseHead table above, "
            "inference time relative to the default head at equal RoI count: " + _head_summary(result) + ").",
        ]
    den = [(b, d) for b, d in (result.get("denormals") or {}).items()
           if max(_slowdowns(d).values(), default=1.0) > 1.1]
    if den:
        out += [
            "",
            "Subnormal floats: with torch's default floating-point mode the pose head still runs slower than "
            "with flush-to-zero: " + "; ".join(
                f"{b} " + ", ".join(f"{n} {v:.2f}x" for n, v in _slowdowns(d).items() if v > 1.1) for b, d in den)
            + " (section above); a deployment can call `torch.set_flush_denormal(True)` (`--flush-denormal` runs "
            "the benchmark so).",
        ]
    if missed_train:
        cap = [r for r in result["training"] if r["regime"] == "at_cap"]
        out += [
            "",
            "Training: the branch runs forward and backward on the positive RoIs, up to `pose_rois_per_image=64` "
            "per image. An untrained RPN gives a backbone-dependent handful of positives (the default-regime rows), "
            "a trained one fills the cap, which the at-cap rows reproduce with jittered ground-truth boxes"
            + (": " + ", ".join(f"{r['backbone']} {r['ratio']['posercnn']['median_of_round_ratios']:.3f}x "
                                f"({r['ratio_cpu']['posercnn']['median_of_round_ratios']:.3f}x CPU time)" for r in cap)
               if cap else "")
            + ". Per the profile (run at the cap), the pose branch's backward is most of its cost: RoIAlign's "
            "backward into the FPN maps (`pose_roi_pool`), the non-local block's and the convolutions'. Options "
            "(in `torchvision_pose/models`): a lower `pose_rois_per_image` (e.g. 32, linear saving), "
            "`pose_head_channels=128` "
            "(`conv_channels` in the PoseHead table).",
        ]
    return out


def _slowdowns(d: dict[str, Any]) -> dict[str, float]:
    """The model's own default-mode / flush-to-zero CPU time per phase (older results: inference
    only)."""
    slow = d["slowdown_from_subnormals"]
    if isinstance(slow, (int, float)):
        return {"inference": float(slow)}
    return {k: v for k, v in slow.items() if k in ("inference", "train")}


def _denormal_lines(den: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "## Subnormal floats in the non-local block",
        "",
        "The model's own `pose_head` on the model's own pooled features: at inference one image's detections "
        "(forward), in training the pose RoIs of one training forward at the `pose_rois_per_image` cap "
        "(forward + backward, loss the mean square of the head's output). Each with the non-local block as it "
        "is and with its affinity floor removed (`unfloored`: the formula's plain softmax), each with torch's "
        "default floating-point mode and with `torch.set_flush_denormal(True)` (subnormal floats flushed to "
        "zero), interleaved; CPU milliseconds (one thread). The weight shares are of the block's softmax "
        "attention on the same features:",
        "",
        "| backbone | features | RoIs | affinity range | weights < 1e-30 (subnormal), plain softmax | with the floor "
        "| head ms (flush-to-zero) | unfloored head ms (flush-to-zero) | the floor's speed-up |",
        "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for backbone, d in den.items():
        if "cpu_ms" not in d:  # results written before the floor's columns: inference, default vs flush-to-zero
            ms = d["head_cpu_ms"].get("inference", d["head_cpu_ms"])
            lines.append(f"| {backbone} | inference | {d['rois']} | - | - | - | {ms['default']:.0f} "
                         f"({ms['flush_denormal']:.0f}) | - | - |")
            continue
        for phase, label in (("inference", "inference"), ("train", "training, at the cap")):
            a = d["attention"][phase] or {}
            rng = f"{a['affinity_min']:.0f} .. {a['affinity_max']:.0f}" if a else "-"
            share = lambda k: (f"{100 * a[k + '_below_1e-30_share']:.1f} % ({100 * a[k + '_subnormal_share']:.1f} %)"  # noqa: E731
                               if a else "-")
            ms = d["cpu_ms"][phase]
            cell = lambda f: f"{ms[f]['default']:.0f} ({ms[f]['flush_denormal']:.0f})"  # noqa: E731
            lines.append(f"| {backbone} | {label} | {d['rois'][phase]} | {rng} | {share('plain')} | "
                         f"{share('floored')} | {cell('floored')} | {cell('unfloored')} | "
                         f"{d['floor_speedup'][phase]:.2f}x |")
    lines += [
        "",
        "Without a `1 / sqrt(d)` scale (the paper's block has none) the embedded-Gaussian affinities of large "
        "features span hundreds or thousands, so a plain softmax leaves many weights between 1e-45 and 1e-30, "
        "and its backward multiplies them by gradients into the subnormal range, where x86 CPUs take a "
        "microcode assist per operand. The block raises each affinity row to at least "
        "`max + 2 ln(eps) - ln(N)` before the softmax (a raised weight is at most `eps^2 / N` before and "
        "after), and the last column is what that saves. With untrained weights the scale of the FPN features "
        "is arbitrary (the affinity "
        "ranges above differ by backbone by orders of magnitude), so how sharp a trained model's attention "
        "gets is not measured here.",
    ]
    return lines


def _conv_sides(size: int) -> tuple[int, int]:
    """The map's side after each of PoseHead's two 3x3 stride-2 convolutions (padding 1: ceil(S / 2))."""
    conv1 = (size + 1) // 2
    return conv1, (conv1 + 1) // 2


def _branch_shape_text(size: int) -> str:
    """The default pose branch's layers at pooled size ``size`` (the profile's legend)."""
    conv1, conv2 = _conv_sides(size)
    n = size * size
    return (f"The non-local block is `NonLocalBlock2d(256, 128)` on the {size}x{size} pooled map (three 1x1 "
            f"convolutions to 128 channels, a {n}x{n} affinity and softmax per RoI, a 1x1 convolution back to 256 + "
            f"BatchNorm); `pose_head.convs` are two 3x3 stride-2 256-channel convolutions ({size} -> {conv1} -> "
            f"{conv2}); `pose_head.fc` is {256 * conv2 * conv2} -> 1024.")


def _per_roi_work_text(size: int, detections: int) -> str:
    """Multiply-adds per RoI of the default branch at pooled size ``size`` (closed form of its
    layers), and for ``detections`` RoIs."""
    conv1, conv2 = _conv_sides(size)
    n = size * size
    non_local = (3 * 256 * 128 * n + 2 * n * n * 128 + 128 * 256 * n) / 1e6
    convs = 9 * 256 * 256 * (conv1 * conv1 + conv2 * conv2) / 1e6
    fc = 256 * conv2 * conv2 * 1024 / 1e6
    total = non_local + convs + fc
    return (f"{size}x{size} RoIAlign, non-local block ~{non_local:.0f} MMAC, two strided 3x3 convolutions "
            f"~{convs:.0f} MMAC, FC ~{fc:.0f} MMAC: ~{total:.0f} MMAC per RoI, ~{total * detections / 1e3:.1f} "
            f"GMAC for {detections} detections")


def _head_summary(result: dict[str, Any]) -> str:
    heads = (result.get("pose_heads") or {}).get("variants", {})
    parts = [f"`{name}` {d['inference_vs_default']:.2f}x" for name, d in list(heads.items())[1:]]
    return "; ".join(parts) or "not measured"


def _head_lines(heads: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "## PoseHead configurations on the same pooled features",
        "",
        f"`PoseHead(256, 14, ...)` alone on `({heads['inference_rois']}, 256, 14, 14)` features (inference "
        f"forward) and `({heads['training_rois']}, 256, 14, 14)` (training forward + backward, the "
        "`pose_rois_per_image` cap x batch), interleaved medians; a row with another pooled size S "
        "(`resolution` in speed.json) is `PoseHead(256, S)` on `(R, 256, S, S)`:",
        "",
        "| head | parameters | inference ms | vs default | training ms | vs default |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, d in heads["variants"].items():
        lines.append(f"| {name} | {d['parameters'] / 1e6:.2f} M | {d['inference_ms']:.0f} | "
                     f"{d['inference_vs_default']:.2f} | {d['training_ms']:.0f} | {d['training_vs_default']:.2f} |")
    return lines


def print_table(result: dict[str, Any]) -> None:
    rows = result_rows(result)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(HEADER)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    print(fmt.format(*HEADER))
    for r in rows:
        print(fmt.format(*r))
    print()
    for line in verdicts(result):
        print(line)


# ------------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backbones", default=None, help=f"comma-separated subset of {','.join(BACKBONES)} "
                   "(default: all; resnet18 with --quick)")
    p.add_argument("--repeats", type=int, default=None,
                   help=f"timed rounds per backbone (default {DEFAULT_REPEATS}; 1 with --quick)")
    p.add_argument("--warmup", type=int, default=None, help="untimed rounds first (default 1; 0 with --quick)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1; 0 keeps torch's default)")
    p.add_argument("--quick", action="store_true", help="tiny sizes and 1 repeat, for the smoke test")
    p.add_argument("--output", type=Path, default=None,
                   help="where speed.json/.md go (default benchmarks/results; with --quick a temporary folder, "
                        "so that a smoke run never replaces the committed results)")
    p.add_argument("--detections", type=int, default=100, help="box_detections_per_img (torchvision's default 100)")
    p.add_argument("--few-detections", type=int, default=10, help="second batch-1 inference setting (0: skip)")
    p.add_argument("--train-batch", type=int, default=2)
    p.add_argument("--objects-per-image", type=int, default=4)
    p.add_argument("--num-objects", type=int, default=21)
    p.add_argument("--coder-rois", type=int, default=10000)
    p.add_argument("--pose-roi-output-size", type=int, default=14,
                   help="the pose branch's pooled RoI size, add_pose_head(pose_roi_output_size=...) (default 14; "
                        "7 is the cheaper head)")
    p.add_argument("--flush-denormal", action="store_true",
                   help="torch.set_flush_denormal(True) for the whole run (default off, as for a user)")
    p.add_argument("--skip-profile", action="store_true")
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--rewrite-report", action="store_true",
                   help="measure nothing: write OUTPUT/speed.md again from OUTPUT/speed.json")
    p.add_argument("--resume", action="store_true",
                   help=f"continue an interrupted run from OUTPUT/{PARTIAL} (same commit and settings): the "
                        "backbones and sections it finished are kept, the rest measured")
    return p.parse_args(argv)


def _resume_state(path: Path, settings: dict[str, Any], git: dict[str, Any],
                  machine: dict[str, Any]) -> dict[str, Any]:
    """The state an interrupted run left in ``path``, if this code (a clean checkout of the same commit),
    these settings and this machine and software measured it."""
    if not path.exists():
        raise SystemExit(f"--resume: no {path} (nothing to continue; run without --resume)")
    state = json.loads(path.read_text())
    result = state["result"]
    for name, g in (("that run's", result["git"]), ("this", git)):
        if g["commit"] is None or g["dirty"]:
            raise SystemExit(f"--resume: {name} checkout is {'not a git checkout' if g['commit'] is None else 'dirty'}"
                             ", so whether the code is the same cannot be checked: measure from a clean checkout")
    if result["git"]["commit"] != git["commit"]:
        raise SystemExit(f"--resume: {path} was measured at commit {result['git']['commit']}, this is "
                         f"{git['commit']}: its numbers are not this code's (check that commit out, or delete "
                         "the file)")
    def differences(then: dict[str, Any], now: dict[str, Any]) -> tuple[list[str], str]:
        now = json.loads(json.dumps(now))  # so that tuples and lists compare as the file has them
        keys = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
        return keys, "; ".join(f"{k} {then.get(k)!r} there, {now.get(k)!r} now" for k in keys)

    keys, said = differences(result["settings"], settings)
    if keys:
        raise SystemExit(f"--resume: {path} was measured with other settings ({', '.join(keys)}: {said}); give the "
                         "same options, or delete the file")
    keys, said = differences(result["machine"], machine)
    if keys:
        raise SystemExit(f"--resume: {path} was measured on another machine or software ({said})")
    return state


def rewrite_report(output: Path) -> dict[str, Any]:
    """Write ``speed.md`` again from ``output/speed.json`` (no measuring), naming the commit that
    wrote it beside the one that measured."""
    path = Path(output) / "speed.json"
    if not path.exists():
        raise SystemExit(f"--rewrite-report: no {path} (run the benchmark first)")
    result = json.loads(path.read_text())
    result["report_git"] = _git(exclude=[":(exclude)benchmarks/results"])
    atomic_write_text(path, json.dumps(result, indent=1) + "\n")
    write_markdown(result, Path(output) / "speed.md")
    print(f"rewrote {Path(output) / 'speed.md'} from {path}")
    return result


def output_folder(args: argparse.Namespace) -> Path:
    """``--output``, else the committed results' folder, or with ``--quick`` a new temporary one
    (a smoke run must never replace the committed results)."""
    if args.output is not None:
        return Path(args.output)
    return Path(tempfile.mkdtemp(prefix="speed_quick_")) if args.quick else RESULTS


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.resume and args.quick and args.output is None:
        raise SystemExit("--resume with --quick needs --output: --quick's default folder is a new temporary one")
    args.output = output_folder(args)
    if args.rewrite_report:
        return rewrite_report(args.output)
    settings = make_settings(args)
    if settings["threads"]:
        torch.set_num_threads(settings["threads"])
    settings["threads"] = torch.get_num_threads()
    torch.set_flush_denormal(settings["flush_denormal"])
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / PARTIAL
    command = "python benchmarks/speed.py " + " ".join(sys.argv[1:] if argv is None else argv)
    t_start = time.perf_counter()
    if args.resume:
        state = _resume_state(partial, settings, _git(), machine_info(settings["device"]))
        result, done, loads = state["result"], state["done"], [tuple(x) for x in state["loads"]]
        pressure_start, elapsed_before = state["cpu_pressure_start"], state["elapsed_s"]
        phases: dict[str, float] = defaultdict(float, state["phase_s"])
        result.setdefault("resumed", []).append({"command": command, "kept": list(done)})
        loads.append(os.getloadavg())
        print(f"speed.py: resuming {partial}: {', '.join(done) or 'nothing'} kept", flush=True)
    elif partial.exists():
        raise SystemExit(f"{partial}: an interrupted run's measurements: --resume continues it (same options), or "
                         "delete it to start again")
    else:
        done, loads, elapsed_before = [], [os.getloadavg()], 0.0
        pressure_start = cpu_pressure()
        phases = defaultdict(float)
        result = {
            "command": command,
            "git": _git(),
            "machine": machine_info(settings["device"]),
            "settings": settings,
            "targets": TARGETS,
            "inference": [],
            "training": [],
            "builders": {},
            "denormals": {},
            "profile": {},
        }
    print(f"speed.py: backbones {settings['backbones']}, {settings['width']}x{settings['height']}, device "
          f"{settings['device']}, {settings['threads']} torch thread(s), load average {loads[-1]}", flush=True)
    objects = make_objects(settings)

    def run(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        value = fn()
        phases[name] += time.perf_counter() - t0
        return value

    def finished(step: str) -> None:  # what is measured so far survives an interruption
        done.append(step)
        state = {"result": result, "done": done, "loads": loads, "phase_s": phases,
                 "cpu_pressure_start": pressure_start, "elapsed_s": elapsed_before + time.perf_counter() - t_start}
        atomic_write_text(partial, json.dumps(state, indent=1) + "\n")

    try:
        for backbone in settings["backbones"]:
            if f"backbone {backbone}" in done:
                continue
            models = run("build", lambda: build_models(backbone, objects, settings))
            result["builders"][backbone] = run(
                "build", lambda: builder_check(backbone, objects, settings, models["posercnn"])
            )
            result["inference"] += run("inference", lambda: bench_inference(backbone, models, objects, settings, loads))
            result["denormals"][backbone] = run(
                "denormals", lambda: bench_denormals(backbone, models, objects, settings, loads)
            )
            if settings["profile"]:
                result["profile"][backbone] = run("profile", lambda: bench_profile(backbone, models, objects, settings))
            result["training"] += run("training", lambda: bench_training(backbone, models, objects, settings, loads))
            del models
            finished(f"backbone {backbone}")
        if "pose_coder" not in done:
            print("  PoseCoder ...", flush=True)
            result["pose_coder"] = run("pose_coder", lambda: bench_pose_coder(settings, loads))
            finished("pose_coder")
        if "pose_heads" not in done:
            print("  PoseHead configurations ...", flush=True)
            result["pose_heads"] = run("pose_heads", lambda: bench_pose_heads(settings, loads))
            finished("pose_heads")
        if "memory" not in done:
            result["memory"] = run("memory", lambda: bench_memory(settings)) if settings["memory"] else []
            finished("memory")
    except BaseException:  # Ctrl-C or an error (a SIGKILL says nothing): what finished is in the partial file
        if done:
            print(f"speed.py: stopped; {partial} keeps {', '.join(done)}: --resume continues", file=sys.stderr,
                  flush=True)
        raise
    result["phase_s"] = {k: round(v, 1) for k, v in phases.items()}
    loads.append(os.getloadavg())
    result["load_average"] = {
        "cpu_pressure_start": pressure_start,
        "cpu_pressure_end": cpu_pressure(),
        "start": loads[0],
        "end": loads[-1],
        "min_1min": min(x[0] for x in loads),
        "max_1min": max(x[0] for x in loads),
        "samples_1min": [round(x[0], 2) for x in loads],
    }
    result["elapsed_s"] = elapsed_before + time.perf_counter() - t_start
    result["analysis"] = analysis(result)

    print()
    print_table(result)
    atomic_write_text(out / "speed.json", json.dumps(result, indent=1) + "\n")
    write_markdown(result, out / "speed.md")
    partial.unlink()
    print(f"\nwrote {out / 'speed.json'} and {out / 'speed.md'} ({result['elapsed_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
