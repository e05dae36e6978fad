"""Accuracy of the pose branch: the paper's ablation (its Table 1) on seeded synthetic suites.

Suites (images rendered by ``torchvision_pose.render`` from the built-in demo objects, BOP format):

* ``tabletop`` (the CPU suite): objects resting on a plane, free rotation about its normal,
  moderate tilt, cameras looking down at 20-70 deg, clutter and occlusion;
* ``full`` (the GPU suite): uniformly random rotations;
* ``ycbv`` (extra, when ``../shared/data/ycbv_sample/models`` is present): the tabletop sampler
  on the 21 YCB-Video models (``textured_simple.obj``, metres).

Variants, trained with the same data, seed and budget, evaluated with ``PoseEvaluator``:

1. ``box-only``: no learned pose; the constant code per class that fits the training set best
   (median translation code, chordal-mean rotation), on the full model's detections (in a report
   without ``roi_nl`` runs, on those of its stand-in, ``FULL_MODEL_STAND_INS``, which the targets
   are then checked on); the identity-and-zero code is reported beside it (``box_only_zero``);
2. ``direct``: egocentric quaternion, image-plane offset and log depth, no RoI camera
   (``pose_parameterization="direct"``), no non-local block;
3. ``roi``: the paper's RoI-normalized rotation and translation/depth codes, no non-local block;
4. ``roi_nl``: the paper's full model (+ non-local self-attention);
5. ``roi_nl_sym`` (the symmetric loss on symmetric objects) and ``roi_nl_6d`` (6D rotation output);
6. ``roi_nl_scaled``, not in the paper: the full model with its non-local affinities divided by
   ``sqrt(d)`` (``non_local_scale=True``), run with every seed like 2-4;
7. ``roi_nl_wide``, not in the paper: the full model with the library's default pose head
   (256-channel convolutions, 1024 features) instead of a budget's narrower one, a capacity probe;
8. ``roi_nl_7x7``, not in the paper: the full model on 7x7 pooled RoIs (``pose_roi_output_size=7``)
   instead of 14x14, the cheaper head whose cost ``speed.py --pose-roi-output-size 7`` measures;
   run with every seed like 2-4, so that its accuracy cost can be told from the seed spread.
9. ``roi_nl_7x7_all``, not in the paper: ``roi_nl_7x7`` with every RoI pooled from all FPN
   levels and fused by the per-position max (``pose_roi_all_levels=True``, a parameter-free form
   of PANet's adaptive feature pooling) instead of the one level its size picks (the finest, for
   every object of the CPU budgets' 256x192 images): whether the coarser levels' features carry
   the rotation the finest one lacks; run with every seed, paired with ``roi_nl_7x7``.
10. ``roi_7x7`` and ``roi_nl_7x7_6d``, not in the paper: ``roi`` and ``roi_nl_6d`` on 7x7 RoIs,
    the non-local block's and the 6D output's effect on the cheaper head, at the budgets only it
    reaches here (``roi_7x7`` with every seed, paired with ``roi_nl_7x7``).
11. ``roi_nl_7x7_roi_prior``, not the library's default: ``roi_nl_7x7`` with the ``"roi"`` depth
    prior (``pose_depth_prior="roi"``, ``docs/conventions.md``), which removes the image prior's
    off-axis bias of the depth code.

The schedule of a budget (``BUDGETS``) is staged as the demo's: detector and pose head jointly,
then the pose head alone on many jittered ground-truth RoIs (``docs/training.md``). Each run lives
in ``WORK/<suite>/<budget>/seed<S>/<variant>``; a run's stages resume from their checkpoints and a
finished run keeps its ``result.json``, so the script can be stopped and started again (in the
background, across sessions) and only continues. After every run the results files are rewritten
from all finished runs, marked partial until the plan is complete. Besides the test metrics each
learned run reports its median rotation error on ground-truth boxes of training images (as many as
the test split has), to tell under- from overfitting, and its errors on the test split's
ground-truth boxes by thirds of box size; a finished run without these gets them on resume.
A ``continues_runs`` budget trains each variant's finished run of another budget further (from its
last checkpoint, on its data): ``cpu-long-det3x-finetune`` with the whole model trainable, so the
pose loss reaches the backbone, ``cpu-long-det3x-more``, its control, on the frozen features, and
``cpu-long-det3x-long``, 12,000 iterations on the frozen features at the pose stage's peak rate.
``cpu-long-data4x`` gives det3x-long's iterations (1,800 detector, 14,700 pose) four times the
training images, with its own detector: whether more data closes the train/test gap;
``cpu-long-data4x-long`` continues each of its runs for 14,700 iterations more, as det3x-long did.
``cpu-long-data4x-longer`` continues those for 14,700 more (44,100 pose iterations in all).
``--runs-from`` takes the finished runs of an earlier results file (its ``runs``) into the work
folder, so that a report can add seeds or variants to a committed one without training its runs
again (on another machine, or after the work folder is gone): each imported run is checked against
the budget's settings as a resumed one is.

Usage::

    python benchmarks/accuracy.py                      # tabletop suite, CPU budget, seeds 0 and 1
    python benchmarks/accuracy.py --suite full --budget gpu --device cuda
    python benchmarks/accuracy.py --budget smoke --variants direct roi_nl --seeds 0   # a minute
    nohup python benchmarks/accuracy.py --stop-after-minutes 600 > accuracy.log 2>&1 &
    python benchmarks/accuracy.py --budget cpu-long --seeds 0 1 --variants roi_nl \
        --runs-from benchmarks/results/accuracy_cpu_long.json   # trains only the runs it lacks

Writes ``OUTPUT/accuracy.json``, ``accuracy.md`` and ``accuracy_curves.png`` (default
``benchmarks/results``) for the tabletop suite's default budget; ``accuracy_<budget>.*`` for its
other budgets and ``accuracy_<suite>[_<budget>].*`` for the other suites (``_stem``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
YCBV_MODELS = ROOT.parent / "shared" / "data" / "ycbv_sample" / "models"

from speed import _cpu_line, _git, machine_info  # noqa: E402

from torchvision_pose._files import atomic_write_text  # noqa: E402
from torchvision_pose.engine.demo import DEFAULT as DEMO_RECIPE  # noqa: E402
from torchvision_pose.engine.demo import QUICK as QUICK_RECIPE  # noqa: E402

#: The suites: scene sampler and objects.
SUITES: dict[str, dict[str, Any]] = {
    "tabletop": {"sampler": "tabletop", "objects": "demo"},
    "full": {"sampler": "full", "objects": "demo"},
    "ycbv": {"sampler": "tabletop", "objects": "ycbv"},
}

#: The trained variants: TrainConfig overrides on top of the budget's stages.
VARIANTS: dict[str, dict[str, Any]] = {
    "direct": {"pose_parameterization": "direct", "non_local": False},
    "roi": {"non_local": False},
    "roi_nl": {"non_local": True},
    "roi_nl_sym": {"non_local": True, "pose_loss": "symmetric"},
    "roi_nl_6d": {"non_local": True, "rotation": "6d"},
    # Not in the paper: its affinities divided by sqrt(d), as Transformer attention does, to test
    # whether the unscaled block's nearly one-hot attention is why it adds nothing here.
    "roi_nl_scaled": {"non_local": True, "model_kwargs": {"non_local_scale": True}},
    # Not in the paper: the full model with the library's default pose head width (256-channel
    # convolutions, a 1024-long representation) where the CPU budgets use 128 and 512, to test
    # whether the head's capacity is why rotation underfits the training images. Only the pose
    # branch changes, so it starts from the same detector weights as every other variant.
    "roi_nl_wide": {"non_local": True, "model_kwargs": {"pose_head_channels": 256, "pose_representation_size": 1024}},
    # Not in the paper: the full model on 7x7 pooled RoIs instead of 14x14, about 3.5x cheaper per
    # detection (speed.py --pose-roi-output-size 7), to test what the cheaper head costs in accuracy.
    "roi_nl_7x7": {"non_local": True, "model_kwargs": {"pose_roi_output_size": 7}},
    # Not in the paper: roi_nl_7x7 pooling each RoI from all FPN levels, fused by the max
    # (AllLevelsRoIAlign), where the size rule puts every object of the CPU budgets' 256x192
    # images on the finest level: whether coarser features are what rotation lacks. Pose branch
    # only, so it starts from the same detector weights as every other variant.
    "roi_nl_7x7_all": {"non_local": True, "model_kwargs": {"pose_roi_output_size": 7, "pose_roi_all_levels": True}},
    # Not in the paper: roi and roi_nl_6d on 7x7 RoIs, to measure the non-local block and the 6D
    # output at the budgets only the cheaper head reaches here (its pose step is 4x cheaper).
    "roi_7x7": {"non_local": False, "model_kwargs": {"pose_roi_output_size": 7}},
    "roi_nl_7x7_6d": {"non_local": True, "rotation": "6d", "model_kwargs": {"pose_roi_output_size": 7}},
    # Not in the library's default: roi_nl_7x7 with the depth prior read in the RoI camera
    # (pose_depth_prior="roi"), free of the image prior's off-axis bias (-1.5 log cos theta, up to
    # about 0.2 at the CPU suites' image edges), which the pooled features cannot see: is that bias
    # part of the translation error? Pose branch only: the same detector as every other variant.
    "roi_nl_7x7_roi_prior": {"non_local": True, "pose_depth_prior": "roi", "model_kwargs": {"pose_roi_output_size": 7}},
}
#: Variants run with every seed (the comparison the targets ask a spread for); the others run
#: with the first seed only.
SEEDED_VARIANTS = ("direct", "roi", "roi_nl", "roi_nl_scaled", "roi_nl_7x7", "roi_nl_7x7_all", "roi_7x7")
#: Run order within a seed: the comparison first.
ORDER = ("roi_nl", "roi", "direct", "roi_nl_sym", "roi_nl_6d", "roi_nl_scaled", "roi_nl_wide", "roi_nl_7x7",
         "roi_nl_7x7_all", "roi_7x7", "roi_nl_7x7_6d", "roi_nl_7x7_roi_prior")
#: The paper's full model (its detector stage is the shared one of a ``shared_detector`` budget).
FULL_MODEL = "roi_nl"
#: What stands in for the full model in a report without its runs (its box-only floor, its targets),
#: in this order: the full model with one change to its head.
FULL_MODEL_STAND_INS = ("roi_nl_7x7", "roi_nl_wide", "roi_nl_6d", "roi_nl_sym", "roi_nl_scaled")
DETECTOR_WEIGHTS = "detector_weights.pt"


def full_model_of(variants: Iterable[str]) -> str | None:
    """The variant a report takes as the full model: ``roi_nl``, else the first stand-in it has."""
    have = set(variants)
    return next((v for v in (FULL_MODEL, *FULL_MODEL_STAND_INS) if v in have), None)


def _recipe_budget(recipe: Any, note: str) -> dict[str, Any]:
    return {"train_images": recipe.train_images, "test_images": recipe.test_images,
            "image_size": list(recipe.image_size), "base": dict(recipe.base),
            "stages": [{"name": s.name, **s.options} for s in recipe.stages], "note": note}


_GPU_MODEL = {
    "fpn_out_channels": 128, "non_local_channels": 64, "pose_head_channels": 256, "pose_representation_size": 1024,
    "rpn_batch_size_per_image": 256, "box_batch_size_per_image": 256, "box_detections_per_img": 50,
}

def _gpu(note: str, *, train_images: int, test_images: int, iterations: int, warmup_iters: int,
         pose_warmup_iters: int, checkpoint_every: int) -> dict[str, Any]:
    """A GPU budget: 320x240 images, a ResNet-18-FPN at batch 8, a joint stage then a pose stage of
    ``iterations`` each (the pose stage on full forward passes, without a feature cache)."""
    return {
        "train_images": train_images, "test_images": test_images, "image_size": [320, 240],
        "base": {"model": "posercnn_resnet18_fpn", "min_size": 240, "max_size": 320, "model_kwargs": _GPU_MODEL,
                 "batch_size": 8, "lr": 0.02, "warmup_iters": warmup_iters, "lr_schedule": "cosine",
                 "clip_grad_norm": 10.0, "checkpoint_every": checkpoint_every, "log_every": 50, "workers": 4},
        "stages": [{"name": "detector", "trainable": "all", "iterations": iterations, "pose_rois_per_image": 64,
                    "pose_gt_jitter": 4},
                   {"name": "pose", "trainable": "pose", "iterations": iterations, "optimizer": "adamw", "lr": 1e-3,
                    "warmup_iters": pose_warmup_iters, "pose_gt_jitter": 32, "pose_rois_per_image": 256}],
        "note": note,
    }


def _cpu_long(note: str, *, pose_iterations: int, eval_every: int, detector_iterations: int = 600,
              **extra: Any) -> dict[str, Any]:
    """A ``shared_detector`` budget on the demo's model: 1,200 images, 600 detector iterations, a
    pose stage on cached features."""
    return {
        **_recipe_budget(DEMO_RECIPE, note), "train_images": 1200, "shared_detector": True, **extra,
        "stages": [{"name": "detector", "trainable": "all", "iterations": detector_iterations,
                    "pose_rois_per_image": 32, "pose_gt_jitter": 4},
                   {"name": "pose", "trainable": "pose", "feature_cache": 1, "iterations": pose_iterations,
                    "optimizer": "adamw", "lr": 1e-3, "warmup_iters": 20, "pose_gt_jitter": 32,
                    "pose_rois_per_image": 128, "val_split": "test", "eval_every": eval_every}],
    }


#: Training budgets. ``cpu`` is the demo's recipe (``tvpose demo``), so the demo's numbers are this
#: benchmark's ``roi_nl`` at seed 0; ``cpu-long`` is for runs of hours in the background.
BUDGETS: dict[str, dict[str, Any]] = {
    "smoke": _recipe_budget(QUICK_RECIPE, "smoke test only: a few iterations, numbers mean nothing"),
    "smoke-long": {
        **_recipe_budget(QUICK_RECIPE, "smoke test of cpu-long's schedule only: numbers mean nothing"),
        "shared_detector": True,
        "stages": [{"name": "detector", "trainable": "all", "iterations": 6, "pose_rois_per_image": 16},
                   {"name": "pose", "trainable": "pose", "feature_cache": 2, "iterations": 4, "pose_gt_jitter": 8,
                    "pose_rois_per_image": 32, "val_split": "test", "eval_every": 2}],
    },
    "smoke-long-continued": {
        **_recipe_budget(QUICK_RECIPE, "smoke test of detector_continues only: numbers mean nothing"),
        "shared_detector": True, "detector_continues": "smoke-long",
        "stages": [{"name": "detector", "trainable": "all", "iterations": 2, "pose_rois_per_image": 16},
                   {"name": "pose", "trainable": "pose", "feature_cache": 2, "iterations": 2, "pose_gt_jitter": 8,
                    "pose_rois_per_image": 32}],
    },
    "cpu": _recipe_budget(DEMO_RECIPE, "the tvpose demo's recipe: about 15 minutes per run on 2 CPU cores"),
    "cpu-long": _cpu_long("on 2 CPU cores about 45 minutes for a seed's first variant and 15 for each further one: "
                          "one detector per seed (2.4x the demo's), shared by the variants, and 2.25x the demo's "
                          "pose stage on cached features, 2.5x its data", pose_iterations=900, eval_every=300),
    # cpu-long's data and detector (trained once, found finished), a pose stage three times longer:
    # how far more pose iterations alone go.
    "cpu-long-pose3x": _cpu_long("cpu-long's data and shared detector, its pose stage 3x longer (2,700 iterations)",
                                 pose_iterations=2700, eval_every=450, data_and_detector_from="cpu-long"),
    # cpu-long's data; its detector (found trained) trained 1,200 iterations more (a restarted
    # cosine schedule, 1,800 in all), then pose3x's pose stage: whether better features are what
    # the pose head lacks (it fits its training images no better than the test images).
    "cpu-long-det3x": _cpu_long("cpu-long's data, its shared detector continued for 1,200 more iterations "
                                "(1,800 in all), pose3x's pose stage", pose_iterations=2700, eval_every=450,
                                detector_iterations=1200, detector_continues="cpu-long"),
    "gpu": _gpu("one GPU, a few hours per run (not yet run)", train_images=4000, test_images=200, iterations=6000,
                warmup_iters=200, pose_warmup_iters=100, checkpoint_every=500),
    # What fits one short GPU lease (benchmarks/gpu_check.sh): the gpu budget's model and batch,
    # a tenth of its iterations and a quarter of its data (rendered on one CPU process first).
    # A first look at the full suite, not its result.
    "gpu-short": _gpu("one GPU, a few minutes per run: sized for a 15-minute device lease (not yet run)",
                      train_images=1000, test_images=100, iterations=600, warmup_iters=100, pose_warmup_iters=50,
                      checkpoint_every=250),
}


#: What a ``continues_runs`` budget shares with the budget whose runs it continues: data and model.
CONTINUED_RUN_KEYS = ("train_images", "test_images", "image_size", "base")


def _continued(runs_of: str, note: str, stage: dict[str, Any]) -> dict[str, Any]:
    """A budget whose one ``stage`` continues each variant's finished run of budget ``runs_of``
    (its data, seed and model; the stage's init is that run's last checkpoint)."""
    prior = BUDGETS[runs_of]
    return {**{k: prior[k] for k in CONTINUED_RUN_KEYS}, "note": note, "continues_runs": runs_of, "stages": [stage]}


def _continuing_stage(name: str, trainable: str, iterations: int = 900, eval_every: int = 300,
                      **extra: Any) -> dict[str, Any]:
    """A continuing stage: ``iterations`` at AdamW's 2e-4 (a fifth of the pose stage's peak) unless
    ``extra`` says otherwise, the pose stage's RoIs."""
    return {"name": name, "trainable": trainable, "iterations": iterations, "optimizer": "adamw", "lr": 2e-4,
            "warmup_iters": 20, "pose_gt_jitter": 32, "pose_rois_per_image": 128, "val_split": "test",
            "eval_every": eval_every, **extra}


# Each det3x run continued for 900 iterations at a fifth of its pose stage's peak learning rate:
# with the whole model trainable, so that the pose loss shapes the backbone's features too
# (finetune), and, the control, with the detector frozen on cached features as before (more: what
# 900 more pose-only iterations give). Whether the frozen features are what limits rotation.
BUDGETS.update({
    "cpu-long-det3x-finetune": _continued("cpu-long-det3x", "each det3x run continued for 900 iterations with the "
                                          "whole model trainable (the pose loss reaches the backbone)",
                                          _continuing_stage("finetune", "all")),
    "cpu-long-det3x-more": _continued("cpu-long-det3x", "each det3x run continued for 900 iterations on its frozen "
                                      "detector's cached features (the control of cpu-long-det3x-finetune)",
                                      _continuing_stage("more", "pose", feature_cache=1)),
    # How far pose iterations alone go: 12,000 more (14,700 in all on these features, 16x cpu-long's
    # pose stage; the prototype extrapolated 15-60x for 10 deg) at the pose stage's own peak rate.
    "cpu-long-det3x-long": _continued("cpu-long-det3x", "each det3x run continued for 12,000 iterations on its "
                                      "frozen detector's cached features at the pose stage's peak learning rate "
                                      "(AdamW 1e-3, a fresh warm-up and cosine; 14,700 pose iterations in all)",
                                      _continuing_stage("long", "pose", iterations=12000, eval_every=2000, lr=1e-3,
                                                        feature_cache=1, checkpoint_every=1000)),
    "smoke-long-finetune": _continued("smoke-long", "smoke test of continues_runs only: numbers mean nothing",
                                      _continuing_stage("finetune", "all", iterations=2, eval_every=0,
                                                        pose_rois_per_image=16, pose_gt_jitter=4)),
})


def _cpu_long_more_data(note: str, *, train_images: int, detector_iterations: int, pose_iterations: int,
                        eval_every: int, checkpoint_every: int) -> dict[str, Any]:
    """``_cpu_long`` on ``train_images`` (the same test scenes: a split's scenes depend on its seed
    alone), its pose stage checkpointed every ``checkpoint_every`` iterations."""
    budget = _cpu_long(note, pose_iterations=pose_iterations, eval_every=eval_every,
                       detector_iterations=detector_iterations, train_images=train_images)
    budget["stages"][1]["checkpoint_every"] = checkpoint_every
    return budget


# det3x-long's iterations (1,800 detector, 14,700 pose) on four times the training images, with
# its own detector: det3x-long fits its 1,200 training images to 9 deg and the test images to 18,
# so whether more data, at the same iterations, is what closes that gap. One cosine schedule per
# stage where det3x-long restarted one in each.
BUDGETS["cpu-long-data4x"] = _cpu_long_more_data(
    "cpu-long-det3x-long's iterations on 4x the training images (4,800): its own shared detector, 1,800 "
    "iterations, then one pose stage of 14,700 on cached features", train_images=4800, detector_iterations=1800,
    pose_iterations=14700, eval_every=2100, checkpoint_every=1000)
# data4x's head fits its training images to 13 deg and the test images to 16 (GT boxes): again
# short of iterations rather than of data, so each data4x run continued as det3x-long continued
# det3x's, for as many iterations again as its pose stage had (29,400 in all), on the same data.
BUDGETS["cpu-long-data4x-long"] = _continued(
    "cpu-long-data4x", "each data4x run continued for 14,700 iterations on its frozen detector's cached features at "
    "the pose stage's peak learning rate (AdamW 1e-3, a fresh warm-up and cosine; 29,400 pose iterations in all)",
    _continuing_stage("long", "pose", iterations=14700, eval_every=2100, lr=1e-3, feature_cache=1,
                      checkpoint_every=1000))
# data4x-long took the test images' GT-box rotation from 15.0 to 13.4 deg (seed 1; train images
# 11.7 -> 11.1): whether a third stage of the same length still lowers it, or the head has
# reached what these features give (the rotation target is 10).
BUDGETS["cpu-long-data4x-longer"] = _continued(
    "cpu-long-data4x-long", "each data4x-long run continued for 14,700 more iterations on the same cached features "
    "and schedule (AdamW 1e-3, a fresh warm-up and cosine; 44,100 pose iterations in all)",
    _continuing_stage("longer", "pose", iterations=14700, eval_every=2100, lr=1e-3, feature_cache=1,
                      checkpoint_every=1000))


#: Headline metrics, in table order: (key, label, digits).
METRICS = (
    ("auc_add", "ADD AUC", 1), ("auc_adds", "ADD-S AUC", 1), ("add_or_adds_0.1d", "ADD(-S) 0.1d", 1),
    ("5cm5deg", "5cm5deg", 1), ("median_rotation_error_deg", "median rot. (deg)", 1),
    ("median_rotation_error_sym_deg", "median rot., symmetry-aware (deg)", 1),
    ("median_translation_error_m", "median trans. (cm)", 1), ("gt_median_rotation_error_deg", "GT-box rot. (deg)", 1),
    ("gt_median_rotation_error_sym_deg", "GT-box rot., symmetry-aware (deg)", 1),
    ("train_gt_median_rotation_error_deg", "GT-box rot., train images (deg)", 1),
    ("det_precision", "det. precision", 1), ("det_recall", "det. recall", 1), ("train_minutes", "train (min)", 1),
)
CURVE_THRESHOLDS = np.linspace(0.0, 0.1, 101)
#: The learned variants' fit diagnostic (``_train_fit``), added to older results on resume.
TRAIN_FIT = "train_gt_median_rotation_error_deg"
#: The ground-truth-box errors on the test split (``_gt_errors``), also added to older results on resume.
GT_SYM, GT_PER_OBJECT = "gt_median_rotation_error_sym_deg", "gt_per_object"
#: The symmetry-aware median on detections (``PoseEvaluator``), added to older results on resume.
DET_SYM = "median_rotation_error_sym_deg"
#: The GT-box errors by box size (``pose_errors_on_gt_boxes``'s thirds), added on resume to a run
#: whose checkpoints are there; an imported run (``--runs-from``) from before it goes without.
GT_BY_SIZE = "gt_by_box_size"
#: Marks a run taken from an earlier results file (``--runs-from``): the file's path.
IMPORTED = "imported_from"


# ----------------------------------------------------------------------------------------- plan


def planned_runs(seeds: list[int], variants: list[str]) -> list[tuple[int, str]]:
    """``(seed, variant)`` in run order: for each seed the compared variants, the extras with the first seed."""
    runs = []
    for i, seed in enumerate(seeds):
        for v in ORDER:
            if v in variants and (v in SEEDED_VARIANTS or i == 0):
                runs.append((seed, v))
    return runs


def _data_root(work: Path, suite: str, budget: str, seed: int) -> Path:
    return work / suite / budget / f"data_seed{seed}"


def _run_dir(work: Path, suite: str, budget: str, seed: int, variant: str) -> Path:
    return work / suite / budget / f"seed{seed}" / variant


def _ycbv_dataset(root: Path, budget: dict[str, Any], seed: int) -> None:
    """Render the ycbv suite's BOP folder (``train`` and ``test``) from the YCB-Video models."""
    import trimesh

    from torchvision_pose.engine.data import synthetic_intrinsics
    from torchvision_pose.render import generate_bop_dataset

    meshes = []
    for d in sorted(p for p in YCBV_MODELS.iterdir() if p.is_dir()):
        mesh = trimesh.load(d / "textured_simple.obj", force="mesh")
        mesh.metadata["name"] = d.name
        meshes.append(mesh)
    w, h = budget["image_size"]
    K = synthetic_intrinsics(w, h)
    for i, (split, n) in enumerate((("train", budget["train_images"]), ("test", budget["test_images"]))):
        generate_bop_dataset(root, meshes, num_images=n, K=K, width=w, height=h, split=split, sampler="tabletop",
                             seed=seed + i, progress=False, unit="m")


def _stage_configs(suite: str, budget_name: str, seed: int, variant: str, work: Path, device: str,
                   check_files: bool = True) -> list[Any]:
    """The run's stages as ``TrainConfig``; ``check_files=False`` builds them without requiring (or
    preparing) the data and the prior runs they start from, for comparing a finished run's settings."""
    from torchvision_pose.engine.config import TrainConfig

    budget = BUDGETS[budget_name]
    w, h = budget["image_size"]
    source = budget.get("data_and_detector_from", budget_name)
    if source != budget_name and BUDGETS[source]["stages"][0] != budget["stages"][0]:
        raise ValueError(f"budget {budget_name!r} reuses {source!r}'s detector, so its first stage must be the same")
    continues = budget.get("detector_continues")
    if continues is not None:
        _require_same(budget_name, continues, ("train_images", "test_images", "image_size"),
                      f"continues {continues!r}'s detector on its data")
    data = _data_root(work, suite, continues or source, seed)
    runs_of, init = budget.get("continues_runs"), None
    if runs_of is not None:
        _require_same(budget_name, runs_of, CONTINUED_RUN_KEYS, f"continues the runs of {runs_of!r}")
        prior = _stage_configs(suite, runs_of, seed, variant, work, device, check_files)[-1]
        data, init = Path(prior.data), Path(prior.output) / "checkpoint.pt"
        prior_run = _run_dir(work, suite, runs_of, seed, variant)
        if check_files and not (prior_run / "result.json").exists():
            raise FileNotFoundError(f"budget {budget_name!r} continues the runs of budget {runs_of!r}, whose run of "
                                    f"seed {seed}, variant {variant!r} has not finished (no result.json in "
                                    f"{prior_run}): run `python benchmarks/accuracy.py --budget {runs_of} --seeds "
                                    f"{seed} --variants {variant}` first")
    common: dict[str, Any] = {"split": "train", "val_split": None, "seed": seed, "device": device, "progress": False,
                              "workers": 0, **budget["base"]}
    if SUITES[suite]["objects"] == "ycbv":
        if check_files and not (data / "models" / "models_info.json").exists():
            _ycbv_dataset(data, budget, seed)
        common.update(dataset="bop", data=str(data))
    else:
        common.update(dataset="synthetic", data=str(data), synthetic_images=budget["train_images"],
                      synthetic_test_images=budget["test_images"], synthetic_size=[w, h],
                      synthetic_sampler=SUITES[suite]["sampler"])
    run_dir = _run_dir(work, suite, budget_name, seed, variant)
    configs = []
    for i, stage in enumerate(budget["stages"]):
        options = {k: v for k, v in stage.items() if k != "name"}
        values = {**common, **VARIANTS[variant], **options, "output": str(run_dir / stage["name"]),
                  "init": str(init) if init else None}
        if "model_kwargs" in VARIANTS[variant]:  # added to the budget's, not instead of them; a stage's win
            values["model_kwargs"] = {**common.get("model_kwargs", {}), **VARIANTS[variant]["model_kwargs"],
                                      **options.get("model_kwargs", {})}
        if i == 0 and budget.get("shared_detector"):
            # One detector per seed, trained with the full model's pose branch; the variants' pose
            # branches start afresh on its weights (detector_weights.pt, written by run_one).
            values = {**common, **VARIANTS[FULL_MODEL], **options,
                      "output": str(_shared_detector_dir(work, suite, source, seed))}
            if continues is not None:
                values["init"] = str(_prior_detector(work, suite, budget_name, seed, check_files))
        cfg = TrainConfig.from_dict(values)
        configs.append(cfg)
        init = Path(cfg.output) / (DETECTOR_WEIGHTS if i == 0 and budget.get("shared_detector") else "checkpoint.pt")
    return configs


def _require_same(budget_name: str, other: str, keys: tuple[str, ...], relation: str) -> None:
    """Raise ``ValueError`` unless budgets ``budget_name`` and ``other`` agree on ``keys``."""
    if any(BUDGETS[other][k] != BUDGETS[budget_name][k] for k in keys):
        raise ValueError(f"budget {budget_name!r} {relation}, so their {', '.join(keys)} must be the same")


def _shared_detector_dir(work: Path, suite: str, budget: str, seed: int) -> Path:
    return work / suite / budget / f"seed{seed}" / "shared_detector"


def _prior_detector(work: Path, suite: str, budget: str, seed: int, check_files: bool = True) -> Path:
    """The detector weights a ``detector_continues`` budget starts from (the other budget's, trained
    first; ``check_files=False``: the path, whether or not they are there)."""
    continues = BUDGETS[budget]["detector_continues"]
    path = _shared_detector_dir(work, suite, continues, seed) / DETECTOR_WEIGHTS
    if check_files and not path.exists():
        raise FileNotFoundError(f"budget {budget!r} continues the detector of budget {continues!r}, which has not been "
                                f"trained for suite {suite!r}, seed {seed} (no {path}): run --budget {continues} "
                                f"--seeds {seed} first")
    return path


def _write_detector_weights(checkpoint: Path) -> Path:
    """The detector part of a checkpoint's weights as a plain state_dict (an ``init`` that any
    variant's architecture accepts); written atomically beside the checkpoint."""
    from torchvision_pose.engine.builders import _POSE_PREFIXES
    from torchvision_pose.engine.checkpoint import load_checkpoint

    path = checkpoint.parent / DETECTOR_WEIGHTS
    if not path.exists():
        state = load_checkpoint(checkpoint)["model"]
        detector = {k: v for k, v in state.items() if isinstance(v, torch.Tensor) and not k.startswith(_POSE_PREFIXES)}
        tmp = path.with_suffix(".pt.tmp")
        torch.save(detector, tmp)
        os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------------------- one run


def _detection_pr(preds: list[dict[str, torch.Tensor]], targets: list[dict[str, Any]], iou: float = 0.5,
                  score: float = 0.5) -> tuple[float, float]:
    """Precision and recall (percent) of the detections scoring at least ``score``, greedily
    matched by score to same-label ground truth at IoU >= ``iou``."""
    from torchvision.ops import box_iou

    tp = fp = n_gt = 0
    for p, t in zip(preds, targets):
        keep = p["scores"] >= score
        boxes, labels = p["boxes"][keep], p["labels"][keep]
        order = torch.argsort(p["scores"][keep], descending=True)
        gt_boxes, gt_labels = t["boxes"], t["labels"]
        n_gt += int(gt_labels.numel())
        used = torch.zeros(gt_labels.numel(), dtype=torch.bool)
        empty = not (boxes.numel() and gt_boxes.numel())
        ious = torch.zeros(len(boxes), len(gt_boxes)) if empty else box_iou(boxes, gt_boxes)
        for d in order.tolist():
            ok = (gt_labels == labels[d]) & ~used & (ious[d] >= iou)
            if bool(ok.any()):
                used[int(torch.argmax(torch.where(ok, ious[d], -1.0)))] = True
                tp += 1
            else:
                fp += 1
    precision = 100.0 * tp / (tp + fp) if tp + fp else float("nan")
    recall = 100.0 * tp / n_gt if n_gt else float("nan")
    return precision, recall


def _evaluate(model: torch.nn.Module, dataset: Any, objects: Any, device: torch.device) -> dict[str, Any]:
    from torchvision_pose.engine.evaluate import _target_for_evaluator, predict_batch
    from torchvision_pose.metrics import PoseEvaluator, accuracy_curve

    evaluator = PoseEvaluator(objects)
    preds, targets = [], []
    for i in range(len(dataset)):
        image, target = dataset[i]
        pred = predict_batch(model, [image.to(device)], [target["intrinsics"].to(device)])[0]
        pred = {k: v.cpu() for k, v in pred.items()}
        evaluator.update(pred, _target_for_evaluator(image, target))
        preds.append(pred)
        targets.append(target)
    res = evaluator.compute()
    inst = evaluator.instance_errors()
    out = {k: _finite(v) for k, v in res["overall"].items() if isinstance(v, (int, float))}
    if "median_translation_error_m" in out and out["median_translation_error_m"] is not None:
        out["median_translation_error_cm"] = 100.0 * out["median_translation_error_m"]
    out["det_precision"], out["det_recall"] = (_finite(x) for x in _detection_pr(preds, targets))
    out["num_instances"], out["num_matched"] = res["num_instances"], res["num_matched"]
    out["curves"] = {e: accuracy_curve(inst[e], CURVE_THRESHOLDS).tolist() for e in ("add", "adds")}
    return out


def _legacy_step_time(stage_dir: Path) -> float | None:
    """A shared stage's mean step time from the ``step_time.json`` that this script wrote before
    checkpoints kept the step time (commit f8a25fc); ``train()`` reports it for newer stages."""
    path = stage_dir / "step_time.json"
    return json.loads(path.read_text())["mean_step_time_s"] if path.exists() else None


def _val_curve(stage_dir: Path) -> list[dict[str, float]]:
    """The stage's periodic evaluations (``eval_every``) from its ``metrics.csv``: step, median
    rotation (deg) and translation (m) errors, ADD and ADD-S AUC on the test split's detections."""
    from torchvision_pose.engine.run_log import read_metrics_csv

    path = stage_dir / "metrics.csv"
    if not path.exists():
        return []
    wanted = {"val/median_rotation_error_deg": "median_rotation_error_deg", "val/auc_add": "auc_add",
              "val/auc_adds": "auc_adds", "val/median_translation_error_m": "median_translation_error_m"}
    points: dict[int, dict[str, float]] = {}
    for row in read_metrics_csv(path):
        if row["tag"] in wanted:
            points.setdefault(int(row["step"]), {"step": int(row["step"])})[wanted[row["tag"]]] = float(row["value"])
    return [points[k] for k in sorted(points)]


def _finite(v: Any) -> Any:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


class SettingsChanged(ValueError):
    """A finished run's recorded settings are not the ones its budget gives now (refused, not reported)."""


def run_one(suite: str, budget: str, seed: int, variant: str, work: Path, device: str,
            code: dict[str, Any]) -> dict[str, Any]:
    """Train (or resume) one variant, evaluate it and its box-only floors; writes and returns ``result.json``.

    ``code``: the code state to record (:func:`_code_state`, taken once when the invocation starts,
    before it writes any report)."""
    from torchvision_pose.engine.baselines import fit_constant_pose_codes
    from torchvision_pose.engine.run import train

    run_dir = _run_dir(work, suite, budget, seed, variant)
    result_path = run_dir / "result.json"
    if result_path.exists():
        result = json.loads(result_path.read_text())
        changed = _changed_settings(result["settings"], suite, budget, seed, variant, work) \
            if "settings" in result else []
        if changed:
            # The budget or a recipe changed since this run was trained: its numbers are not this budget's.
            raise SettingsChanged(f"{result_path}: this run was trained with other settings than budget {budget!r} "
                                  f"gives now ({', '.join(changed)} differ); delete {run_dir} to train it again, or "
                                  "restore them")
        if IMPORTED in result:  # no checkpoints to add a diagnostic from (import_runs refused those without)
            return result
        missing_fit, missing_gt = TRAIN_FIT not in result["metrics"], GT_SYM not in result["metrics"]
        missing_det, missing_size = DET_SYM not in result["metrics"], GT_BY_SIZE not in result["metrics"]
        if missing_fit or missing_gt or missing_size or missing_det:  # a run from before these diagnostics
            configs = _stage_configs(suite, budget, seed, variant, work, device)
            model, objects, data, dev = _trained(configs[-1], device)
            added = [TRAIN_FIT] if missing_fit else []
            if missing_fit:
                result["metrics"][TRAIN_FIT] = _train_fit(model, data, dev)
            if missing_gt or missing_size or missing_det:  # the learned model's and its box-only floors' numbers
                codes = result["constant_codes"]
                rot = torch.tensor(codes["rot"], dtype=torch.float64)
                trans = torch.tensor(codes["trans"], dtype=torch.float64)
                for part, m in (("metrics", model), *_floor_models(model, rot, trans)):
                    if missing_gt or missing_size:  # one pass over the GT boxes: only the missing ones are taken
                        new = {k: v for k, v in _gt_errors(m, data, dev).items() if k not in result[part]}
                        result[part].update(new)
                        added += [k for k in new if part == "metrics"]
                    if missing_det:  # the same detections again: only the new metric is taken
                        result[part][DET_SYM] = _evaluate(m, data.val, objects, dev)[DET_SYM]
            added += [DET_SYM] if missing_det else []
            # The numbers added now come from this code, the rest from the run's: say which.
            result.setdefault("filled_in", []).append({"metrics": added, "code": code})
            _write_json(result_path, result)
        return result
    configs = _stage_configs(suite, budget, seed, variant, work, device)
    settings = _run_settings(suite, budget, configs)
    t0 = time.perf_counter()
    stages = []
    for i, cfg in enumerate(configs):
        if Path(cfg.output, "checkpoint.pt").exists():
            cfg = cfg.replace(resume="last")
        res = train(cfg)
        step_time = _finite(res.mean_step_time_s)
        if i == 0 and BUDGETS[budget].get("shared_detector"):
            _write_detector_weights(Path(cfg.output) / "checkpoint.pt")
            if step_time is None:
                step_time = _legacy_step_time(Path(cfg.output))
        stages.append({"name": Path(cfg.output).name, "trainable": cfg.trainable, "iterations": res.step,
                       "mean_step_time_s": step_time, "final_losses": res.losses,
                       "shared": i == 0 and bool(BUDGETS[budget].get("shared_detector")),
                       "curve": _val_curve(Path(cfg.output))})
    continues = BUDGETS[budget].get("detector_continues")
    if continues is not None:  # the continued detector's own iterations count too
        prior = _stage_configs(suite, continues, seed, variant, work, device)[0]
        res = train(prior.replace(resume="last"))
        stages.insert(0, {"name": f"shared_detector of {continues}", "trainable": prior.trainable,
                          "iterations": res.step, "mean_step_time_s": _finite(res.mean_step_time_s)
                          or _legacy_step_time(Path(prior.output)), "final_losses": res.losses, "shared": True,
                          "curve": []})
    runs_of = BUDGETS[budget].get("continues_runs")
    if runs_of is not None:  # the continued run's stages count too
        prior = json.loads((_run_dir(work, suite, runs_of, seed, variant) / "result.json").read_text())
        stages[:0] = [{**s, "name": s["name"] if " of " in s["name"] else f"{s['name']} of {runs_of}"}
                      for s in prior["stages"]]
    train_seconds = sum((s["mean_step_time_s"] or 0.0) * s["iterations"] for s in stages)
    model, objects, data, dev = _trained(configs[-1], device)
    learned = _evaluate(model, data.val, objects, dev)
    learned["train_minutes"] = train_seconds / 60.0
    learned.update(_gt_errors(model, data, dev))
    learned[TRAIN_FIT] = _train_fit(model, data, dev)
    rot, trans = fit_constant_pose_codes(data.train, objects, model.pose_coder)
    floors = {}
    for name, baseline in _floor_models(model, rot, trans):
        floors[name] = {**_evaluate(baseline, data.val, objects, dev), **_gt_errors(baseline, data, dev)}
    result = {"suite": suite, "budget": budget, "seed": seed, "variant": variant, "code": code,
              "settings": settings,
              "overrides": VARIANTS[variant], "stages": stages,
              "wall_seconds_this_invocation": time.perf_counter() - t0,
              "metrics": learned, **floors,
              "constant_codes": {"rot": rot.tolist(), "trans": trans.tolist()}}
    _write_json(result_path, result)
    return result


def _run_settings(suite: str, budget: str, configs: list[Any]) -> dict[str, Any]:
    """What a run's numbers depend on: the data (the suite's scenes, the budget's image counts and
    size, which a prepared YCB-Video dataset folder does not show in the stage options) and each
    stage's training options, less those a resume may change (folders, device, workers, logging)."""
    from torchvision_pose.engine.config import RESUME_SAFE_FIELDS

    data = {k: BUDGETS[budget].get(k) for k in ("train_images", "test_images", "image_size")}
    return {"data": {**SUITES[suite], **data},
            "stages": [{k: v for k, v in cfg.to_dict().items() if k not in RESUME_SAFE_FIELDS} for cfg in configs]}


def _settings_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The settings that differ between a recorded run and this budget's; an option added to
    ``TrainConfig`` since the run counts as its default."""
    from torchvision_pose.engine.config import TrainConfig

    if len(old["stages"]) != len(new["stages"]):
        return ["the number of stages"]
    defaults = TrainConfig().to_dict()
    changed = {f"data {k}" for k in set(old["data"]) | set(new["data"]) if old["data"].get(k) != new["data"].get(k)}
    for a, b in zip(old["stages"], new["stages"]):
        changed |= {k for k in set(a) | set(b) if a.get(k, defaults.get(k)) != b.get(k, defaults.get(k))}
    return sorted(changed)


def _changed_settings(recorded: dict[str, Any], suite: str, budget: str, seed: int, variant: str,
                      work: Path) -> list[str]:
    """The settings a finished run records (``recorded``) that differ from what ``budget`` gives now
    (:func:`_settings_differences`); needs none of the run's files (``check_files=False``)."""
    configs = _stage_configs(suite, budget, seed, variant, work, "cpu", check_files=False)  # device: resume-safe
    return _settings_differences(recorded, _run_settings(suite, budget, configs))


def _floor_models(model: torch.nn.Module, rot: torch.Tensor, trans: torch.Tensor) -> tuple[tuple[str, Any], ...]:
    """The box-only floors of a trained model, by result key: its copies with the fitted constant
    codes ``rot``, ``trans`` and with the identity-and-zero code."""
    from torchvision_pose.engine.baselines import box_only_copy, constant_code_copy

    return ("box_only", constant_code_copy(model, rot, trans)), ("box_only_zero", box_only_copy(model))


def _trained(last_stage: Any, device: str) -> tuple[torch.nn.Module, Any, Any, torch.device]:
    """A run's trained model (its last stage's checkpoint), objects, unaugmented train / test
    datasets and device."""
    from torchvision_pose.engine.builders import load_trained_model
    from torchvision_pose.engine.distributed import resolve_device
    from torchvision_pose.engine.run import build_datasets

    dev = resolve_device(device)
    model, objects, _ = load_trained_model(last_stage.output + "/checkpoint.pt", device=dev)
    data = build_datasets(last_stage.replace(val_split="test", augment=False), objects=objects)
    return model, objects, data, dev


def import_runs(paths: list[Path], suite: str, budget: str, plan: list[tuple[int, str]], work: Path) -> list[str]:
    """Write the finished runs of earlier results files into ``work``, marked ``imported_from``.

    Only runs of the plan are taken, and a run the work folder already has is kept (it is the one
    trained here). Refused, before anything is written: a file of another suite or budget, a run in
    two files, a run that records no settings or other settings than the budget's now, one without
    the diagnostics that a resumed run would add from its checkpoints (which an imported run
    lacks), and one whose run folder here holds an unfinished run. Returns what was done, a line
    per run."""
    planned, lines, taken = set(plan), [], []
    for path in paths:  # everything is checked before anything is written
        doc = json.loads(Path(path).read_text())
        for field, want in (("suite", suite), ("budget", budget)):
            if doc.get(field) != want:
                raise ValueError(f"--runs-from {path}: its {field} is {doc.get(field)!r}, expected {want!r} "
                                 f"(this invocation's --{field})")
        for i, run in enumerate(doc.get("runs", [])):
            lacking = [k for k in ("seed", "variant", "metrics") if k not in run]
            if lacking:
                raise ValueError(f"--runs-from {path}: runs[{i}] has no {', '.join(lacking)}: not a results file's run")
            key, name = (run["seed"], run["variant"]), f"seed {run['seed']} {run['variant']}"
            if key not in planned:
                lines.append(f"{name}: not in this plan, not taken")
                continue
            if "settings" not in run:
                raise ValueError(f"--runs-from {path}: {name} records no settings, so it cannot be checked against "
                                 f"budget {budget!r}'s: train it here")
            changed = _changed_settings(run["settings"], suite, budget, *key, work)
            if changed:
                raise ValueError(f"--runs-from {path}: {name} was trained with other settings than budget {budget!r} "
                                 f"gives now ({', '.join(changed)} differ): train it here")
            missing = [k for k in (TRAIN_FIT, GT_SYM, DET_SYM) if k not in run["metrics"]]
            if missing:
                raise ValueError(f"--runs-from {path}: {name} lacks {', '.join(missing)}, which a resumed run gets "
                                 "from its checkpoints; an imported run has none: train it here")
            twice = [p for p, k, _, _ in taken if k == key]
            if twice:
                raise ValueError(f"--runs-from: {name} is in {twice[0]} and in {path}; give one of them")
            run_dir = _run_dir(work, suite, budget, *key)
            if run_dir.is_dir() and not (run_dir / "result.json").exists() and any(run_dir.iterdir()):
                raise ValueError(f"--runs-from {path}: {name} has an unfinished run in {run_dir}: finish it (run "
                                 "without --runs-from) or delete that folder")
            taken.append((path, key, name, run))
    for path, key, name, run in taken:
        dest = _run_dir(work, suite, budget, *key) / "result.json"
        if dest.exists():
            lines.append(f"{name}: the work folder has it already, kept")
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        source = Path(path).resolve()
        _write_json(dest, {**run, IMPORTED: str(source.relative_to(ROOT) if source.is_relative_to(ROOT) else path)})
        lines.append(f"{name}: taken from {path}")
    return lines


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def _gt_errors(model: torch.nn.Module, data: Any, device: torch.device) -> dict[str, Any]:
    """Median rotation errors (degrees) on the test split's ground-truth boxes: all instances, plain
    and symmetry-aware, per object and by box size (``pose_errors_on_gt_boxes``)."""
    from torchvision_pose.engine.baselines import pose_errors_on_gt_boxes

    gt = pose_errors_on_gt_boxes(model, data.val, device)
    return {"gt_median_rotation_error_deg": gt["median_rotation_error_deg"],
            GT_SYM: gt["median_rotation_error_sym_deg"],
            GT_PER_OBJECT: gt["per_class"], GT_BY_SIZE: gt["by_box_size"]}


def _train_fit(model: torch.nn.Module, data: Any, device: torch.device) -> float:
    """Median rotation error (degrees) on the ground-truth boxes of as many training images as the
    test split has: next to the test images' it tells under- from overfitting."""
    from torch.utils.data import Subset

    from torchvision_pose.engine.baselines import pose_errors_on_gt_boxes

    subset = Subset(data.train, range(min(len(data.val), len(data.train))))
    return pose_errors_on_gt_boxes(model, subset, device)["median_rotation_error_deg"]


# ----------------------------------------------------------------------------------------- report


def _stats(values: list[float | None]) -> dict[str, Any]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "std": None, "n": 0, "values": values}
    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
    return {"mean": float(np.mean(vals)), "std": std, "n": len(vals), "values": values}


def _metric(metrics: dict[str, Any], key: str) -> float | None:
    if key == "median_translation_error_m":
        v = metrics.get(key)
        return None if v is None else 100.0 * v  # reported in cm
    return metrics.get(key)


def _table_rows(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The metrics of each table row's runs, in run order: every variant's, and the box-only floors'
    from the full model's runs (or its stand-in's, ``full_model_of``); rows in table order."""
    rows: dict[str, list[dict[str, Any]]] = {}
    full = full_model_of(r["variant"] for r in results)
    for r in results:
        rows.setdefault(r["variant"], []).append(r["metrics"])
        if r["variant"] == full:
            rows.setdefault("box-only", []).append(r["box_only"])
            rows.setdefault("box-only (zero code)", []).append(r["box_only_zero"])
    return {name: rows[name] for name in ("box-only", "box-only (zero code)", *ORDER) if name in rows}


def aggregate(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per variant (and the box-only floor, from the full model's or its stand-in's runs): mean, spread and
    values of each metric."""
    out = {}
    for name, metrics in _table_rows(results).items():
        out[name] = {key: _stats([_metric(m, key) for m in metrics]) for key, _, _ in METRICS}
        out[name]["seeds"] = len(metrics)
    return out


def per_object(results: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per variant (and the box-only floors) and object: the GT-box median rotation errors on the
    test split over seeds (``rot``; ``sym``, symmetry-aware) and whether the object has symmetries."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, metrics in _table_rows(results).items():
        seeds = [m[GT_PER_OBJECT] for m in metrics if GT_PER_OBJECT in m]
        if not seeds:
            continue
        objects = sorted({o for seed in seeds for o in seed})
        out[name] = {o: {"rot": _stats([s[o]["median_rotation_error_deg"] if o in s else None for s in seeds]),
                         "sym": _stats([s[o]["median_rotation_error_sym_deg"] if o in s else None for s in seeds]),
                         "symmetric": any(s[o]["symmetric"] for s in seeds if o in s)} for o in objects}
    return out


def by_box_size(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Per learned variant: the GT-box median rotation errors on the test split by thirds of box size
    (smallest first), over the runs that have all three (``runs``; a run imported from before the
    breakdown has none, one of fewer than three instances fewer parts), with the thirds' size range
    over those runs."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, metrics in _table_rows(results).items():
        runs = [m[GT_BY_SIZE] for m in metrics if len(m.get(GT_BY_SIZE, ())) == 3] if name in VARIANTS else []
        if runs:
            out[name] = [{"rot": _stats([r[i]["median_rotation_error_deg"] for r in runs]),
                          "sym": _stats([r[i]["median_rotation_error_sym_deg"] for r in runs]),
                          "min_box_px": min(r[i]["min_box_px"] for r in runs),
                          "max_box_px": max(r[i]["max_box_px"] for r in runs), "runs": len(runs)} for i in range(3)]
    return out


def _fmt(stat: dict[str, Any], digits: int) -> str:
    if stat["mean"] is None:
        return "-"
    if stat["std"] is None:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def target_checks(table: dict[str, dict[str, Any]]) -> list[str]:
    """The issue's targets against the table, one line each (met / missed by how much / not run)."""
    lines = []

    def mean(v: str, k: str) -> float | None:
        return table.get(v, {}).get(k, {}).get("mean")

    def within_10_deg(v: float) -> str:
        return "met" if v <= 10 else f"missed by {v - 10:.1f} deg"

    full = full_model_of(v for v in table if v in VARIANTS) or FULL_MODEL
    what = "full model" if full == FULL_MODEL else f"{full} (standing in for the full model, which has no runs here)"
    rot, rot_sym = mean(full, "median_rotation_error_deg"), mean(full, DET_SYM)
    if rot is not None:
        lines.append(f"- {what} median rotation error <= 10 deg: {rot:.1f} deg — {within_10_deg(rot)}"
                     + (f" (symmetry-aware, the symmetric object's turns about its axis not counted: {rot_sym:.1f} "
                        f"deg, {within_10_deg(rot_sym)})" if rot_sym is not None else ""))
    add, floor = mean(full, "auc_add"), mean("box-only", "auc_add")
    if add is not None and floor is not None:
        lines.append(f"- ADD AUC >= box-only + 30: {add:.1f} vs {floor:.1f} + 30 — "
                     + ("met" if add >= floor + 30 else f"missed by {floor + 30 - add:.1f} points"))
    adds = mean(full, "auc_adds")
    if adds is not None:
        verdict = "met" if adds >= 85 else f"missed by {85 - adds:.1f} points"
        lines.append(f"- ADD-S AUC >= 85: {adds:.1f} — {verdict}")
    a_roi, a_dir = table.get("roi", {}).get("auc_add"), table.get("direct", {}).get("auc_add")
    if a_roi and a_dir and a_roi["mean"] is not None and a_dir["mean"] is not None:
        spread = max(s for s in (a_roi["std"], a_dir["std"], 0.0) if s is not None)
        diff = a_roi["mean"] - a_dir["mean"]
        known = a_roi["n"] > 1 and a_dir["n"] > 1
        verdict = ("met" if diff > spread else "missed") if known else "needs two seeds of each"
        lines.append(f"- roi beats direct on ADD AUC by more than the seed spread: {diff:+.1f} points, spread "
                     f"{spread:.1f} — {verdict}")
    a_nl, a_no = table.get("roi_nl", {}).get("auc_add"), table.get("roi", {}).get("auc_add")
    if a_nl and a_no and a_nl["mean"] is not None and a_no["mean"] is not None:
        lines.append(f"- non-local block effect on ADD AUC: {a_nl['mean'] - a_no['mean']:+.1f} points "
                     f"(roi_nl {_fmt(a_nl, 1)}, roi {_fmt(a_no, 1)}; the paper: +3.6)")
    a_nl7, a_no7 = table.get("roi_nl_7x7", {}).get("auc_add"), table.get("roi_7x7", {}).get("auc_add")
    if a_nl7 and a_no7 and a_nl7["mean"] is not None and a_no7["mean"] is not None:
        rot_nl7, rot_no7 = mean("roi_nl_7x7", "median_rotation_error_deg"), mean("roi_7x7", "median_rotation_error_deg")
        lines.append(f"- non-local block effect on the 7x7 head (not in the paper) on ADD AUC: "
                     f"{a_nl7['mean'] - a_no7['mean']:+.1f} points (roi_nl_7x7 {_fmt(a_nl7, 1)}, roi_7x7 "
                     f"{_fmt(a_no7, 1)})" + (f"; median rotation error {rot_nl7:.1f} deg vs {rot_no7:.1f}"
                                             if rot_nl7 is not None and rot_no7 is not None else ""))
    a_sc = table.get("roi_nl_scaled", {}).get("auc_add")
    if a_sc and a_no and a_sc["mean"] is not None and a_no["mean"] is not None:
        rot_sc, rot_no = mean("roi_nl_scaled", "median_rotation_error_deg"), mean("roi", "median_rotation_error_deg")
        lines.append(f"- the scaled non-local block (not in the paper) on ADD AUC: {a_sc['mean'] - a_no['mean']:+.1f} "
                     f"points against roi (roi_nl_scaled {_fmt(a_sc, 1)})"
                     + (f", {a_sc['mean'] - a_nl['mean']:+.1f} against the unscaled roi_nl" if a_nl and a_nl["mean"]
                        is not None else "")
                     + (f"; median rotation error {rot_sc:.1f} deg vs roi's {rot_no:.1f}"
                        if rot_sc is not None and rot_no is not None else ""))
    for extra, what in (("roi_nl_wide", "the wide pose head"), ("roi_nl_7x7", "the 7x7 pooled pose head")):
        row = table.get(extra, {})
        if row.get("median_rotation_error_deg", {}).get("mean") is None or rot is None or full != FULL_MODEL:
            continue
        # An extra runs with the first seeds only, so it is compared with the full model on those.
        n = row["seeds"]

        def pair(k: str) -> tuple[float, float] | None:
            w = row.get(k, {}).get("values", [])[:n]
            f = table[full].get(k, {}).get("values", [])[:n]
            if len(w) < n or len(f) < n or any(v is None for v in (*w, *f)):
                return None
            return float(np.mean(w)), float(np.mean(f))

        parts = []
        for key, label, unit in (("median_rotation_error_deg", "median rotation error", " deg"),
                                 (TRAIN_FIT, "on training images", " deg"), ("auc_add", "ADD AUC", ""),
                                 ("auc_adds", "ADD-S AUC", "")):
            both = pair(key)
            if both is not None:
                parts.append(f"{label} {both[0]:.1f}{unit} vs {both[1]:.1f}{unit}")
        lines.append(f"- {what} (not in the paper) against roi_nl on the same {n} seed(s): " + "; ".join(parts))
    return lines


def _code_state(output: Path, work: Path | None = None) -> dict[str, Any]:
    """HEAD and whether the code differs from it; the results folders (this invocation's output
    and ``benchmarks/results``, where another invocation's reports may wait to be committed) and
    the work folders do not count."""
    folders = (output, ROOT / "benchmarks" / "results", ROOT / "benchmarks" / "work",
               *((work,) if work is not None else ()))
    excluded = [p.resolve().relative_to(ROOT) for p in folders if p.resolve().is_relative_to(ROOT)]
    return _git(exclude=[f":(exclude){p}" for p in excluded])


def _device_type(device: str) -> str:
    from torchvision_pose.engine.distributed import resolve_device

    return resolve_device(device).type


def write_report(out: Path, results: list[dict[str, Any]], plan: list[tuple[int, str]], args: argparse.Namespace,
                 started: float) -> dict[str, Any]:
    table = aggregate(results)
    done = {(r["seed"], r["variant"]) for r in results}
    doc = {
        "command": " ".join(sys.argv), "git": _code_state(out), "machine": machine_info(_device_type(args.device)),
        "load_average": list(os.getloadavg()), "suite": args.suite, "suite_settings": SUITES[args.suite],
        "budget": args.budget, "budget_settings": BUDGETS[args.budget], "variants": VARIANTS,
        "seeds": args.seeds, "planned_runs": [list(p) for p in plan], "finished_runs": sorted(list(d) for d in done),
        "complete": all(p in done for p in plan), "table": table, "targets": target_checks(table),
        "full_model": full_model_of(r["variant"] for r in results),
        "per_object": per_object(results), "by_box_size": by_box_size(results), "runs": results,
        "elapsed_seconds_this_invocation": time.perf_counter() - started,
    }
    out.mkdir(parents=True, exist_ok=True)
    stem = _stem(args.suite, args.budget)
    _write_json(out / f"{stem}.json", doc)
    (out / f"{stem}.md").write_text(_markdown(doc))
    _plot(out / f"{stem}_curves.png", results)
    return doc


def _run_commits(runs: list[dict[str, Any]]) -> str:
    """The commits the runs were trained at, with how many runs each (``result.json`` records its
    code state since the runs were checked against their settings; earlier runs say nothing)."""
    counts: dict[str, int] = {}
    for r in runs:
        code = r.get("code")
        dirty = " (with uncommitted changes)" if code and code.get("dirty") else ""
        key = (f"`{(code.get('commit') or 'unknown')[:7]}`{dirty}" if code
               else "an unrecorded commit (run from before commits were recorded)")
        counts[key] = counts.get(key, 0) + 1
    return ", ".join(f"{k} ({n} run{'s' if n > 1 else ''})" for k, n in counts.items()) or "no run"


def _stem(suite: str, budget: str) -> str:
    """Results file names: ``accuracy`` for the default budget, ``accuracy_smoke`` for the smoke
    budgets, ``accuracy_<budget>`` for the others; a suite other than ``tabletop`` is named after
    ``accuracy`` (``accuracy_ycbv_cpu_long``, ``accuracy_full_gpu_short``), so that no suite's
    results overwrite another's."""
    name = "" if budget == "cpu" else "_smoke" if budget.startswith("smoke") else f"_{budget.replace('-', '_')}"
    return "accuracy" + ("" if suite == "tabletop" else f"_{suite}") + name


def _markdown(doc: dict[str, Any]) -> str:
    git, budget = doc["git"], doc["budget_settings"]
    n_finished, n_planned = len(doc["finished_runs"]), len(doc["planned_runs"])
    status = "complete" if doc["complete"] else f"PARTIAL: {n_finished} of {n_planned} runs"
    planned = sorted({v for _, v in doc["planned_runs"]}, key=ORDER.index)
    status += f" (planned: {', '.join(planned)}; seeds {', '.join(str(s) for s in doc['seeds'])})"
    missing = [v for v in ORDER if v not in planned]
    if missing:
        status += f"; not run: {', '.join(missing)}"
    lines = [
        "# Accuracy: the ablation on a synthetic suite", "",
        f"Suite `{doc['suite']}` ({doc['suite_settings']['sampler']} scenes, "
        f"{doc['suite_settings']['objects']} objects), "
        f"budget `{doc['budget']}` ({budget['note']}). Status: **{status}**.", "",
        f"Commit `{git['commit']}`" + (" (with uncommitted changes)" if git["dirty"] else "")
        + f" (this report); runs trained at {_run_commits(doc['runs'])}; machine: {_cpu_line(doc['machine'])}, "
        f"{doc['machine']['cores']} cores, device {doc['machine']['device']}; "
        f"load average at the end {', '.join(f'{x:.1f}' for x in doc['load_average'])}.", "",
        f"Command: `{doc['command']}`", "",
        "## Results", "",
        "Mean ± sample standard deviation over seeds (no ± with one seed). AUCs up to 10 cm (YCB-Video), "
        "ADD-S for the symmetric object in ADD(-S); detections at score >= 0.5, IoU >= 0.5. "
        "`box-only` is the fitted constant code on the full model's detections"
        + ("" if doc.get("full_model", FULL_MODEL) == FULL_MODEL else
           f" (here `{doc['full_model']}`'s: no `{FULL_MODEL}` run is in this report)")
        + ". Symmetry-aware rotation errors "
        "are the smallest over the object's symmetry transforms (`rotation_error` with `symmetries`): a turn of "
        "the symmetric object about its axis counts as none.", "",
        "| variant | seeds | " + " | ".join(label for _, label, _ in METRICS) + " |",
        "| --- | ---: | " + " | ".join("---:" for _ in METRICS) + " |",
    ]
    for name, row in doc["table"].items():
        lines.append(f"| {name} | {row['seeds']} | " + " | ".join(_fmt(row[k], d) for k, _, d in METRICS) + " |")
    lines += _per_object_lines(doc.get("per_object", {}))
    lines += _by_size_lines(doc.get("by_box_size", {}))
    lines += ["", "## Targets", "", *doc["targets"], "",
              "## Schedule", "",
              f"{budget['train_images']} training and {budget['test_images']} test images of "
              f"{budget['image_size'][0]}x{budget['image_size'][1]} per seed (the data seed is the run's seed). "
              f"Model and optimisation shared by all stages: `{json.dumps(budget['base'])}`.", "",
              "| stage | options |", "| --- | --- |"]
    for stage in budget["stages"]:
        lines.append(f"| {stage['name']} | `{json.dumps({k: v for k, v in stage.items() if k != 'name'})}` |")
    if budget.get("shared_detector"):
        lines += ["", f"The `{budget['stages'][0]['name']}` stage runs once per seed, with the full model's settings "
                  f"(`{FULL_MODEL}`), and every variant's pose branch starts afresh on its detector weights (the "
                  "same detector and features for all variants; the joint stage's pose loss shaped the backbone "
                  "with the full model's pose codes). `feature_cache` stages train the pose branch on the "
                  "frozen detector's cached features and jittered ground-truth boxes (docs/training.md). "
                  "A variant's training time includes the shared stage's; building the feature cache "
                  "(about a minute) is not counted."]
    if budget.get("detector_continues"):
        lines += ["", f"The `{budget['stages'][0]['name']}` stage starts from budget "
                  f"`{budget['detector_continues']}`'s trained detector (same data and seed) and its schedule "
                  "restarts (warm-up, then cosine); the training time includes that detector's iterations."]
    if budget.get("continues_runs"):
        lines += ["", f"Each variant's run continues from its finished run of budget `{budget['continues_runs']}` "
                  "(same data, seed and model; that run's last checkpoint), and the stage's schedule starts afresh "
                  "(warm-up, then cosine); the training time includes the continued run's stages."]
    lines += ["", "Variant overrides: " + "; ".join(f"`{k}`: `{json.dumps(v)}`" for k, v in doc["variants"].items()),
              "", "## Runs", "", "| seed | variant | ADD AUC | ADD-S AUC | median rot. (deg) | train (min) |",
              "| ---: | --- | ---: | ---: | ---: | ---: |"]
    def cell(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    for r in doc["runs"]:
        m = r["metrics"]
        lines.append(f"| {r['seed']} | {r['variant']} | {cell(m.get('auc_add'))} | {cell(m.get('auc_adds'))} | "
                     f"{cell(m.get('median_rotation_error_deg'))} | {cell(m['train_minutes'])} |")
    imported = [f"seed {r['seed']} {r['variant']} (`{r[IMPORTED]}`)" for r in doc["runs"] if IMPORTED in r]
    if imported:
        lines += ["", "Taken from earlier results files (`--runs-from`), not trained by this invocation: "
                  + ", ".join(imported) + "."]
    lines += ["", f"![accuracy curves]({_stem(doc['suite'], doc['budget'])}_curves.png)", ""]
    return "\n".join(lines)


def _per_object_lines(table: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """The per-object GT-box rotation table (empty without per-object results)."""
    objects = sorted({o for row in table.values() for o in row})
    if not objects:
        return []
    symmetric = {o for row in table.values() for o, v in row.items() if v["symmetric"]}
    lines = ["", "Median rotation error (deg) per object on the test split's ground-truth boxes (the pose head apart "
             "from detection), mean over seeds; for an object with symmetries (" + (", ".join(sorted(symmetric))
             or "none here") + ") also symmetry-aware, the smallest error over its symmetry transforms, after the "
             "slash.", "", "| variant | " + " | ".join(objects) + " |", "| --- | " + " | ".join("---:" for _ in objects)
             + " |"]
    for name, row in table.items():
        cells = []
        for o in objects:
            v = row.get(o)
            if v is None or v["rot"]["mean"] is None:
                cells.append("-")
            else:
                cells.append(f"{v['rot']['mean']:.1f}" + (f" / {v['sym']['mean']:.1f}" if o in symmetric else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _by_size_lines(table: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The GT-box rotation errors by thirds of box size (empty without them)."""
    if not table:
        return []
    lines = ["", "Median rotation error (deg) on the test split's ground-truth boxes by box size (the square root of "
             "the box's area in pixels; the instances in thirds, smallest first), mean over the runs that have it, "
             "plain / symmetry-aware, and the third's size range over those runs.", "",
             "| variant | runs | smallest third | middle third | largest third |",
             "| --- | ---: | ---: | ---: | ---: |"]
    for name, row in table.items():
        cells = [f"{p['rot']['mean']:.1f} / {p['sym']['mean']:.1f} ({p['min_box_px']:.0f}-{p['max_box_px']:.0f} px)"
                 for p in row]
        lines.append(f"| {name} | {row[0]['runs']} | " + " | ".join(cells) + " |")
    return lines


def _plot(path: Path, results: list[dict[str, Any]]) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # A third panel when the last stages evaluated periodically: median rotation error by step.
    progress = [(r["seed"], r["variant"], r["stages"][-1].get("curve") or []) for r in results]
    progress = [(seed, v, [p for p in c if "median_rotation_error_deg" in p]) for seed, v, c in progress]
    progress = [p for p in progress if p[2]]
    panels = 3 if progress else 2
    colour = {name: f"C{i}" for i, name in enumerate(("box-only", *ORDER))}  # the same in every panel
    fig = Figure(figsize=(5.5 * panels, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    th = CURVE_THRESHOLDS * 100
    if progress:
        ax = fig.add_subplot(1, panels, 3)
        for seed, variant, curve in progress:
            ax.plot([p["step"] for p in curve], [p["median_rotation_error_deg"] for p in curve], marker="o",
                    color=colour.get(variant), linestyle="-" if seed == progress[0][0] else ":",
                    label=f"{variant}, seed {seed}")
        ax.set_xlabel("pose-stage iteration")
        ax.set_ylabel("median rotation error (deg)")
        ax.set_title("test split, detections, during the last stage")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    full = full_model_of(r["variant"] for r in results)
    for i, error in enumerate(("add", "adds")):
        ax = fig.add_subplot(1, panels, i + 1)
        curves: dict[str, list[list[float]]] = {}
        for r in results:
            curves.setdefault(r["variant"], []).append(r["metrics"]["curves"][error])
            if r["variant"] == full:
                curves.setdefault("box-only", []).append(r["box_only"]["curves"][error])
        for name, cs in curves.items():
            ax.plot(th, np.mean(cs, axis=0), label=f"{name} ({len(cs)} seed{'s' if len(cs) > 1 else ''})",
                    color=colour.get(name), linestyle="--" if name == "box-only" else "-")
        ax.set_xlabel("threshold (cm)")
        ax.set_ylabel("accuracy (%)")
        ax.set_title(f"{error.upper()} accuracy, mean over seeds")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example: python benchmarks/accuracy.py --suite tabletop --budget cpu")
    parser.add_argument("--suite", choices=sorted(SUITES), default="tabletop")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="cpu")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(ORDER))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "work" / "accuracy",
                        help="datasets and runs (resumable; default benchmarks/work/accuracy, git-ignored)")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--stop-after-minutes", type=float, default=None,
                        help="start no new run after this long (a started run finishes, or resumes next time)")
    parser.add_argument("--runs-from", nargs="+", type=Path, default=[], metavar="JSON",
                        help="earlier results files of this suite and budget: their finished runs of the plan are "
                             "reported as if trained here (a run the work folder has is kept)")
    args = parser.parse_args(argv)
    from torchvision_pose.engine.trainer import flush_subnormals_to_zero

    flush_subnormals_to_zero()  # before any parallel work: as tvpose does
    if args.suite == "ycbv" and not YCBV_MODELS.is_dir():
        parser.error(f"--suite ycbv needs the YCB-Video models at {YCBV_MODELS}")
    started = time.perf_counter()
    plan = planned_runs(args.seeds, args.variants)
    try:
        for line in import_runs(args.runs_from, args.suite, args.budget, plan, args.work):
            print(f"accuracy: --runs-from: {line}", flush=True)
    except (OSError, ValueError, KeyError) as exc:
        parser.error(str(exc))

    def finished() -> list[dict[str, Any]]:
        paths = [_run_dir(args.work, args.suite, args.budget, s, v) / "result.json" for s, v in plan]
        return [json.loads(p.read_text()) for p in paths if p.exists()]

    code = _code_state(args.output, args.work)  # before this invocation writes any report
    for seed, variant in plan:
        done = (_run_dir(args.work, args.suite, args.budget, seed, variant) / "result.json").exists()
        elapsed = (time.perf_counter() - started) / 60
        if not done and args.stop_after_minutes is not None and elapsed > args.stop_after_minutes:
            print(f"accuracy: stopping after {elapsed:.0f} min (--stop-after-minutes); run again to continue",
                  flush=True)
            break
        if done:  # run_one adds a diagnostic the run lacks
            try:
                run_one(args.suite, args.budget, seed, variant, args.work, args.device, code)
            except SettingsChanged as exc:
                parser.error(str(exc))
            continue
        print(f"accuracy: {args.suite}/{args.budget} seed {seed} {variant}", flush=True)
        run_one(args.suite, args.budget, seed, variant, args.work, args.device, code)
        write_report(args.output, finished(), plan, args, started)
    doc = write_report(args.output, finished(), plan, args, started)
    print(_markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
