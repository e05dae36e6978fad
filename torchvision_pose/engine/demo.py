"""``tvpose demo``: data, training, evaluation and a report, from nothing, on a CPU.

The pipeline (:func:`run_demo`):

1. render a small BOP-format dataset of the built-in demo objects in tabletop scenes
   (``OUTPUT/data``, splits ``train`` and ``test``);
2. train in stages (:attr:`DemoRecipe.stages`), each a :func:`~torchvision_pose.engine.run.train`
   run in ``OUTPUT/runs/<stage>`` initialised from the previous stage: by default the detector
   first, then only the pose head (``trainable="pose"``) on many jittered ground-truth RoIs;
3. evaluate the last stage on the test split (``metrics.json``, ``metrics.md``, accuracy curves);
4. draw predicted (magenta) against ground-truth (green) poses on test images (``overlays/``);
5. copy the final checkpoint to ``OUTPUT/checkpoint.pt`` and write ``OUTPUT/report.md``.

:data:`QUICK` (``--quick``) is a smoke-sized recipe (a minute or two on a laptop CPU); :data:`DEFAULT`
trains for longer on more images within a bounded budget. Both are plain data: a recipe is a
list of per-stage option overrides of :class:`~torchvision_pose.engine.config.TrainConfig`.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchvision_pose.engine.baselines import (
    box_only_copy,
    constant_code_copy,
    fit_constant_pose_codes,
    pose_errors_on_gt_boxes,
)
from torchvision_pose.engine.config import TrainConfig
from torchvision_pose.engine.errors import IncompatibleCheckpointError

__all__ = ["DemoRecipe", "DemoStage", "QUICK", "DEFAULT", "DemoReport", "run_demo"]


@dataclass(frozen=True)
class DemoStage:
    """One training stage: a name (its run folder) and its :class:`TrainConfig` overrides."""

    name: str
    options: dict[str, Any]


@dataclass(frozen=True)
class DemoRecipe:
    """Everything :func:`run_demo` trains with.

    Attributes:
        train_images, test_images: synthetic images per split.
        image_size: ``(width, height)`` of the synthetic images.
        base: options shared by every stage (model, sizes, optimisation).
        stages: the training stages, in order; each starts from the previous one's weights.
        num_overlays: test images drawn with predicted and ground-truth poses.
        overlay_score_threshold: detections drawn in overlays score at least this.
    """

    train_images: int
    test_images: int
    image_size: tuple[int, int]
    base: dict[str, Any]
    stages: tuple[DemoStage, ...]
    num_overlays: int = 6
    overlay_score_threshold: float = 0.3


_TINY_MODEL = {
    "fpn_out_channels": 32, "non_local_channels": 16, "pose_head_channels": 32, "pose_representation_size": 64,
    "rpn_batch_size_per_image": 64, "box_batch_size_per_image": 64, "rpn_pre_nms_top_n_train": 200,
    "rpn_post_nms_top_n_train": 100, "rpn_pre_nms_top_n_test": 100, "rpn_post_nms_top_n_test": 50,
    "box_detections_per_img": 10,
}

QUICK = DemoRecipe(
    train_images=8, test_images=4, image_size=(96, 72),
    base={"model": "posercnn_resnet18_fpn", "min_size": 72, "max_size": 96, "model_kwargs": _TINY_MODEL,
          "batch_size": 2, "lr": 0.01, "warmup_iters": 0, "lr_schedule": "constant", "checkpoint_every": 1000,
          "log_every": 1},
    stages=(
        DemoStage("detector", {"trainable": "all", "iterations": 6, "pose_rois_per_image": 16}),
        DemoStage("pose", {"trainable": "pose", "iterations": 4, "pose_gt_jitter": 8, "pose_rois_per_image": 32}),
    ),
    num_overlays=2, overlay_score_threshold=0.0,
)

# The default demo: 256x192 tabletop scenes (objects 40-100 px tall), a ResNet-18-FPN with a thin
# FPN. Stage 1 trains detector and pose head jointly (a few jittered GT boxes per object, so the
# backbone also learns features that carry rotation); stage 2 freezes the detector and trains the
# pose head alone on many jittered GT RoIs per image, the cheapest way to show it many RoIs on a
# CPU. Budget: about 13 minutes on 2 free CPU cores (measured: README, "What the demo does").
_DEMO_MODEL = {
    "fpn_out_channels": 64, "non_local_channels": 64, "pose_head_channels": 128, "pose_representation_size": 512,
    "rpn_batch_size_per_image": 128, "box_batch_size_per_image": 128, "rpn_pre_nms_top_n_train": 600,
    "rpn_post_nms_top_n_train": 300, "rpn_pre_nms_top_n_test": 300, "rpn_post_nms_top_n_test": 100,
    "box_detections_per_img": 20,
}

DEFAULT = DemoRecipe(
    train_images=480, test_images=40, image_size=(256, 192),
    base={"model": "posercnn_resnet18_fpn", "min_size": 192, "max_size": 256, "model_kwargs": _DEMO_MODEL,
          "batch_size": 4, "lr": 0.02, "warmup_iters": 50, "lr_schedule": "cosine", "clip_grad_norm": 10.0,
          "checkpoint_every": 100, "log_every": 10},
    stages=(
        DemoStage("detector", {"trainable": "all", "iterations": 250, "pose_rois_per_image": 32, "pose_gt_jitter": 4}),
        DemoStage("pose", {"trainable": "pose", "iterations": 400, "optimizer": "adamw", "lr": 1e-3,
                           "warmup_iters": 10, "pose_gt_jitter": 32, "pose_rois_per_image": 128}),
    ),
)


@dataclass
class DemoReport:
    """Where the demo put things, and the headline numbers."""

    output: Path
    report: Path
    checkpoint: Path
    metrics: dict[str, Any] = field(default_factory=dict)
    overlays: list[Path] = field(default_factory=list)
    seconds: float = 0.0
    baseline_metrics: dict[str, Any] = field(default_factory=dict)
    fitted_constant_metrics: dict[str, Any] = field(default_factory=dict)
    gt_box_errors: dict[str, dict[str, float]] = field(default_factory=dict)


def _stage_config(recipe: DemoRecipe, stage: DemoStage, output: Path, *, init: Path | None, seed: int,
                  device: str, workers: int, progress: bool) -> TrainConfig:
    # Stages do not evaluate: the test split is evaluated once, after the last stage.
    w, h = recipe.image_size
    options = {
        "dataset": "synthetic", "data": str(output / "data"), "split": "train", "val_split": None,
        "synthetic_images": recipe.train_images, "synthetic_test_images": recipe.test_images,
        "synthetic_size": [w, h], "output": str(output / "runs" / stage.name), "seed": seed,
        "device": device, "workers": workers, "progress": progress, "init": str(init) if init else None,
        **recipe.base, **stage.options,
    }
    return TrainConfig.from_dict(options)


def _draw_overlays(model: torch.nn.Module, dataset: Any, objects: Any, out: Path, n: int, threshold: float,
                   device: torch.device, min_height: int = 480) -> list[Path]:
    import cv2

    from torchvision_pose.datasets.transforms import affine_intrinsics
    from torchvision_pose.engine.evaluate import predict_batch
    from torchvision_pose.visualization import draw_poses

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(min(n, len(dataset))):
        image, target = dataset[i]
        K = target["intrinsics"]
        pred = predict_batch(model, [image.to(device)], [K.to(device)])[0]
        # At most as many detections as there are objects (the best-scoring), so the drawing stays legible.
        keep = torch.argsort(pred["scores"], descending=True)[: len(target["labels"])]
        pred = {k: v[keep] for k, v in pred.items()}
        gt = {k: target[k] for k in ("labels", "rotations", "translations")}
        # Small images are drawn upscaled; the camera is scaled with them (u' = s (u + 0.5) - 0.5).
        s = max(1, -(-min_height // image.shape[-2]))
        rgb = (image.permute(1, 2, 0).numpy() * 255).round().clip(0, 255).astype(np.uint8)
        if s > 1:
            rgb = cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
            K = affine_intrinsics(K, s, 0.5 * s - 0.5, s, 0.5 * s - 0.5)
        drawn = draw_poses(rgb, pred, objects, K, target=gt, score_threshold=threshold)
        path = out / f"test_{i:03d}.png"
        cv2.imwrite(str(path), np.ascontiguousarray(drawn[:, :, ::-1]))
        paths.append(path)
    return paths


_BASELINE_KEYS = ("auc_add", "auc_adds", "add_or_adds_0.1d", "5cm5deg", "median_rotation_error_deg",
                  "median_rotation_error_sym_deg", "median_translation_error_m")


def _comparison_lines(result: dict[str, Any], baselines: dict[str, dict[str, Any]],
                      gt: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["## Learned pose against the box-only baselines", "",
             "The baselines are the same model with its pose predictor replaced by a constant code, so the "
             "detections are the same: *box-only* is the identity-and-zero code (rotation = the RoI frame, "
             "centre on the RoI ray, depth from the box size), *fitted constant* the code per class that fits the "
             "training set best (median translation code, chordal-mean rotation). What the detector alone gives.",
             "", "| metric | learned pose head | box-only | fitted constant |", "| --- | ---: | ---: | ---: |"]
    for k in _BASELINE_KEYS:
        if k in result["overall"]:
            lines.append(f"| {k} | {_fmt(result['overall'][k])} | {_fmt(baselines['box_only']['overall'][k])} | "
                         f"{_fmt(baselines['fitted_constant']['overall'][k])} |")
    lines += ["", f"On the {gt['learned']['num_instances']} ground-truth boxes of the test split (pose head alone, "
              "no detection):", "", "| metric | learned pose head | box-only | fitted constant |",
              "| --- | ---: | ---: | ---: |"]
    for k in ("median_rotation_error_deg", "median_rotation_error_sym_deg", "median_translation_error_m",
              "rotation_error_below_30deg"):
        lines.append(f"| {k} | {_fmt(gt['learned'][k])} | {_fmt(gt['box_only'][k])} | "
                     f"{_fmt(gt['fitted_constant'][k])} |")
    return lines + [""]


def _fmt(v: Any) -> str:
    if not isinstance(v, float):
        return str(v)
    return f"{v:.3f}" if 0 < abs(v) < 1 else f"{v:.1f}"


def _report_text(recipe: DemoRecipe, result: dict[str, Any], overlays: list[Path], output: Path,
                 stage_summaries: list[dict[str, Any]], seconds: float, comparison: list[str]) -> str:
    lines = [
        "# tvpose demo report", "",
        f"Synthetic tabletop scenes of the built-in demo objects: {recipe.train_images} training and "
        f"{recipe.test_images} test images of {recipe.image_size[0]}x{recipe.image_size[1]} pixels "
        f"(`data/`, BOP format).", "",
        "## Training", "",
        "| stage | trainable | iterations | final losses | s/iteration |",
        "| --- | --- | ---: | --- | ---: |",
    ]
    for s in stage_summaries:
        losses = ", ".join(f"{k.removeprefix('loss_')} {v:.3f}" for k, v in s["losses"].items())
        step_time = f"{s['mean_step_time_s']:.2f}" if s["mean_step_time_s"] == s["mean_step_time_s"] else "-"
        lines.append(f"| {s['name']} | {s['trainable']} | {s['step']} | {losses} | {step_time} |")
    lines += ["", f"Total time: {seconds:.0f} s. Checkpoint: `checkpoint.pt` "
              f"(`tvpose predict --checkpoint {output / 'checkpoint.pt'} ...`).", "",
              "## Test metrics", "",
              f"{result['num_images']} images, {result['num_instances']} object instances, "
              f"{result['num_matched']} detected. Percentages; AUCs of the ADD / ADD-S accuracy curves up to "
              f"10 cm (`metrics.json` has every number, `docs/metrics.md` defines them).", "",
              Path(output / "metrics.md").read_text().rstrip(), "",
              "![ADD accuracy curves](add_curves.png)", "", "![ADD-S accuracy curves](adds_curves.png)", "",
              *comparison,
              "## Test images", "",
              "Ground truth in green, predictions in magenta (3D box, axes and contour).", ""]
    lines += [f"![{p.stem}](overlays/{p.name})" for p in overlays]
    return "\n".join(lines) + "\n"


def run_demo(output: str | Path, *, quick: bool = False, recipe: DemoRecipe | None = None, seed: int = 0,
             device: str = "auto", workers: int = 0, progress: bool = True) -> DemoReport:
    """Run the whole demo into ``output`` (see the module docstring) and return where the report is.

    Args:
        output: the report folder (created; a previous demo there is continued where possible:
            the dataset is reused when its settings match).
        quick: use :data:`QUICK` (unless ``recipe`` is given).
        recipe: the recipe (default :data:`DEFAULT`).
        seed: seed of the data and the training.
        device: ``auto``, ``cpu``, ``cuda``.
        workers: data-loading workers.
        progress: show progress bars.
    """
    from torchvision_pose.engine.builders import load_trained_model
    from torchvision_pose.engine.distributed import resolve_device
    from torchvision_pose.engine.evaluate import evaluate_model, evaluation_objects
    from torchvision_pose.engine.run import build_datasets, train

    t0 = time.perf_counter()
    recipe = recipe or (QUICK if quick else DEFAULT)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    init: Path | None = None
    summaries = []
    cfg = None
    for i, stage in enumerate(recipe.stages):
        cfg = _stage_config(recipe, stage, output, init=init, seed=seed, device=device, workers=workers,
                            progress=progress)
        if Path(cfg.output, "checkpoint.pt").exists():
            # A previous demo in this folder: continue (or reuse) its stage if the settings match.
            cfg = cfg.replace(resume="last")
        print(f"tvpose demo: stage {i + 1}/{len(recipe.stages)} '{stage.name}' "
              f"(trainable={cfg.trainable}, {cfg.iterations} iterations)", file=sys.stderr, flush=True)
        try:
            res = train(cfg)
        except IncompatibleCheckpointError as e:
            raise IncompatibleCheckpointError(
                f"{output} holds a demo run with other settings ({e}); give another --output") from None
        summaries.append({"name": stage.name, "trainable": cfg.trainable, "step": res.step, "losses": res.losses,
                          "mean_step_time_s": res.mean_step_time_s})
        init = res.checkpoint
    assert cfg is not None and init is not None
    dev = resolve_device(device)
    model, objects, _ = load_trained_model(init, device=dev, score_threshold=recipe.overlay_score_threshold)
    # One call: the test split to evaluate, and the training split (unaugmented) to fit the constant codes on.
    data = build_datasets(cfg.replace(val_split="test", augment=False), objects=objects)
    # The dataset's symmetries as the BOP toolkit samples them, as training's evaluations and
    # `tvpose eval` use them (the model's are sampled coarser, for the loss).
    eval_objects = evaluation_objects(objects, cfg.dataset, data.root)
    result = evaluate_model(model, data.val, eval_objects, device=dev, out_dir=output)
    baselines, gt = {}, {"learned": pose_errors_on_gt_boxes(model, data.val, dev)}
    rot_codes, trans_codes = fit_constant_pose_codes(data.train, objects, model.pose_coder)
    for name, baseline_model in (("box_only", box_only_copy(model)),
                                 ("fitted_constant", constant_code_copy(model, rot_codes, trans_codes))):
        baselines[name] = evaluate_model(baseline_model, data.val, eval_objects, device=dev, out_dir=output / name)
        gt[name] = pose_errors_on_gt_boxes(baseline_model, data.val, dev)
    comparison = _comparison_lines(result, baselines, gt)
    overlays = _draw_overlays(model, data.val, objects, output / "overlays", recipe.num_overlays,
                              recipe.overlay_score_threshold, dev)
    shutil.copyfile(init, output / "checkpoint.pt")
    seconds = time.perf_counter() - t0
    report = output / "report.md"
    report.write_text(_report_text(recipe, result, overlays, output, summaries, seconds, comparison))
    (output / "summary.json").write_text(json.dumps({
        "stages": summaries, "seconds": seconds,
        "overall": {k: (v if v == v else None) for k, v in result["overall"].items()},
        **{f"{name}_overall": {k: (v if v == v else None) for k, v in b["overall"].items()}
           for name, b in baselines.items()},
        "gt_boxes": gt,
    }, indent=2, default=str) + "\n")
    return DemoReport(output=output, report=report, checkpoint=output / "checkpoint.pt", metrics=result["overall"],
                      overlays=overlays, seconds=seconds, baseline_metrics=baselines["box_only"]["overall"],
                      fitted_constant_metrics=baselines["fitted_constant"]["overall"], gt_box_errors=gt)
