"""Evaluation of a model on a dataset with :class:`~torchvision_pose.metrics.PoseEvaluator`.

Each rank predicts on its own shard of the dataset (:class:`~torchvision_pose.engine.data.ShardSampler`,
every image exactly once); the per-image predictions and ground truth are gathered on rank 0,
which computes the metrics and writes ``metrics.json``, ``metrics.md`` and the accuracy-curve
PNGs; every rank gets the same summary back.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from torchvision_pose._checks import is_real_number
from torchvision_pose.engine.data import batch_to_device, build_eval_loader
from torchvision_pose.engine.distributed import DistInfo, broadcast_object, gather_objects, unwrap
from torchvision_pose.engine.trainer import autocast
from torchvision_pose.objects import BOP_CONTINUOUS_STEPS, ObjectSet

__all__ = ["predict_batch", "evaluate_model", "scalar_metrics", "PREDICTION_KEYS", "dataset_objects_differences",
           "dataset_models", "with_dataset_symmetries", "evaluation_objects", "open_eval_dataset",
           "evaluate_checkpoint"]

#: The per-detection outputs of a PoseRCNN kept for evaluation and prediction files.
PREDICTION_KEYS = ("boxes", "labels", "scores", "rotations", "quaternions", "translations")
# Ground-truth fields the evaluator reads (depth, masks and the like are not shipped across ranks).
_TARGET_KEYS = ("boxes", "labels", "rotations", "translations", "intrinsics", "scene_id", "image_id", "image_size")


def predict_batch(model: nn.Module, images: Sequence[torch.Tensor], intrinsics: Sequence[torch.Tensor], *,
                  amp_dtype: torch.dtype | None = None) -> list[dict[str, torch.Tensor]]:
    """Run ``model`` (eval mode, no gradients) on a batch already on its device; returns the
    per-image prediction dicts on the CPU in float32.

    Example:
        >>> from torchvision_pose.engine.builders import build_model
        >>> objs = ObjectSet.from_points([torch.rand(100, 3) * 0.1], names=["a"], num_points=16)
        >>> m = build_model("posercnn_resnet18_fpn", objs, {"fpn_out_channels": 16, "min_size": 48,
        ...                 "max_size": 64}).eval()
        >>> K = torch.tensor([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
        >>> sorted(predict_batch(m, [torch.rand(3, 48, 64)], [K])[0])
        ['boxes', 'labels', 'quaternions', 'rotations', 'scores', 'translations']
    """
    model = unwrap(model)
    was_training = model.training
    model.eval()
    device = images[0].device if images else torch.device("cpu")
    try:
        with torch.inference_mode(), autocast(device, amp_dtype):
            outputs = model(list(images), intrinsics=list(intrinsics))
    finally:
        model.train(was_training)
    result = []
    for out in outputs:
        result.append({k: (v.detach().cpu().float() if v.is_floating_point() else v.detach().cpu())
                       for k, v in out.items() if k in PREDICTION_KEYS})
    return result


def _target_for_evaluator(image: torch.Tensor, target: Mapping[str, Any]) -> dict[str, Any]:
    t = {k: (v.detach().cpu() if isinstance(v, torch.Tensor) else v) for k, v in target.items() if k in _TARGET_KEYS}
    if t.get("image_size") is None:
        t["image_size"] = (int(image.shape[-2]), int(image.shape[-1]))
    return t


def evaluate_model(
    model: nn.Module,
    dataset: Dataset,
    objects: ObjectSet,
    *,
    device: torch.device = torch.device("cpu"),
    dist: DistInfo = DistInfo(),
    batch_size: int = 1,
    workers: int = 0,
    max_images: int | None = None,
    out_dir: str | os.PathLike | None = None,
    amp_dtype: torch.dtype | None = None,
    seed: int = 0,
    **evaluator_kwargs: Any,
) -> dict[str, Any]:
    """Predict on ``dataset`` (its first ``max_images`` images) and compute every pose metric.

    Args:
        model: a PoseRCNN (or a DDP wrapper of one); its mode is restored afterwards.
        dataset: ``(image, target)`` items with ``intrinsics`` and the ground truth.
        objects: the ObjectSet the labels refer to (the model's).
        device, dist: where to predict; the process group to shard over.
        batch_size, workers: of the evaluation loader.
        max_images: evaluate on a prefix of the dataset.
        out_dir: rank 0 writes the evaluator's JSON, Markdown and curve PNGs there.
        amp_dtype: autocast dtype of the forward pass (``None``: full precision).
        **evaluator_kwargs: passed to :class:`~torchvision_pose.metrics.PoseEvaluator`.

    Returns:
        :meth:`PoseEvaluator.compute`'s dict (on every rank), with ``"files"`` naming what was
        written when ``out_dir`` is given.
    """
    from torchvision_pose.metrics import PoseEvaluator

    if max_images is not None and max_images < len(dataset):  # type: ignore[arg-type]
        dataset = torch.utils.data.Subset(dataset, range(max_images))
    loader = build_eval_loader(dataset, batch_size=batch_size, workers=workers, rank=dist.rank,
                               world_size=dist.world_size, seed=seed)
    records: list[tuple[dict[str, torch.Tensor], dict[str, Any]]] = []
    for images, targets in loader:
        Ks = [t["intrinsics"] for t in targets]
        dev_images, _ = batch_to_device(images, [], device)
        preds = predict_batch(model, dev_images, [K.to(device) for K in Ks], amp_dtype=amp_dtype)
        records.extend(zip(preds, (_target_for_evaluator(im, t) for im, t in zip(images, targets))))
    gathered = gather_objects(records, dist)
    result: dict[str, Any] | None = None
    if dist.is_main:
        evaluator = PoseEvaluator(objects, **evaluator_kwargs)
        for rank_records in gathered:
            for pred, target in rank_records:
                evaluator.update(pred, target)
        result = evaluator.compute()
        if out_dir is not None:
            result = {**result, "files": evaluator.write(Path(out_dir))}
    return broadcast_object(result, dist)


def scalar_metrics(result: Mapping[str, Any]) -> dict[str, float]:
    """The finite overall numbers of an evaluation (for TensorBoard, the CSV, checkpoints)."""
    out = {}
    for k, v in result.get("overall", {}).items():
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[k] = float(v)
    return out


def dataset_objects_differences(model_objects: ObjectSet, dataset_objects: ObjectSet, rtol: float = 0.02) -> list[str]:
    """How a model's objects differ from a dataset's models, matched by dataset object id:
    ids the model does not know, and objects whose diameter differs by more than ``rtol``
    (another mesh, or another unit)."""
    have = {int(i): k for k, i in enumerate(model_objects.obj_ids.tolist())}
    diffs = []
    unknown = [int(i) for i in dataset_objects.obj_ids.tolist() if int(i) not in have]
    if unknown:
        diffs.append(f"the dataset has object ids {unknown} that the model does not know (the model's: {sorted(have)})")
    for k, oid in enumerate(dataset_objects.obj_ids.tolist()):
        if int(oid) in have:
            d_model = float(model_objects.diameters[have[int(oid)]])
            d_data = float(dataset_objects.diameters[k])
            if abs(d_model - d_data) > rtol * max(d_model, d_data):
                diffs.append(f"object {int(oid)} ({model_objects.names[have[int(oid)]]}) has a diameter of "
                             f"{d_model:.4g} m in the model and {d_data:.4g} m in the dataset")
    return diffs


def dataset_models(kind: str, root: str | os.PathLike) -> ObjectSet | None:
    """A dataset folder's own object models (``None`` when it has none): 64 points each, enough
    for :func:`dataset_objects_differences`, and for a BOP ``models_info.json`` its symmetries,
    continuous ones sampled at the BOP toolkit's :data:`~torchvision_pose.objects.BOP_CONTINUOUS_STEPS`."""
    root = Path(root)
    if kind in ("bop", "synthetic") and (root / "models" / "models_info.json").exists():
        return ObjectSet.from_bop_models(root / "models", num_points=64, continuous_steps=BOP_CONTINUOUS_STEPS)
    if kind == "ycbv" and (root / "models").is_dir():
        from torchvision_pose.datasets import ycbv_objects

        return ycbv_objects(root / "models", 64)
    return None


def with_dataset_symmetries(objects: ObjectSet, dataset_objects: ObjectSet) -> ObjectSet:
    """``objects`` with the symmetry transforms of the same objects (by dataset object id) in
    ``dataset_objects``: to evaluate with the symmetries a BOP dataset's ``models_info.json``
    defines, sampled as the BOP toolkit samples them (:func:`dataset_models`), where the model may
    carry a coarser sampling for its training loss. Objects the dataset does not have keep theirs;
    the ``symmetric`` (ADD-S) flags are the model's."""
    by_id = {int(i): k for k, i in enumerate(dataset_objects.obj_ids.tolist())}
    symmetries = []
    for k, obj_id in enumerate(objects.obj_ids.tolist()):
        src, j = (dataset_objects, by_id[int(obj_id)]) if int(obj_id) in by_id else (objects, k)
        symmetries.append(src.symmetries[j, : int(src.num_symmetries[j])])
    return objects.with_symmetries(symmetries)


def evaluation_objects(objects: ObjectSet, kind: str, root: str | os.PathLike,
                       dataset_objects: ObjectSet | None = None) -> ObjectSet:
    """The objects as an evaluation on the dataset at ``root`` uses them: for a BOP or synthetic
    dataset with a ``models_info.json``, with its own symmetries as the BOP toolkit samples them
    (:func:`with_dataset_symmetries`; ``dataset_objects`` when already read by
    :func:`dataset_models`); YCB-Video's own format has none to give (only ADD-S flags), and a
    folder without models leaves ``objects`` as they are."""
    if kind == "ycbv":
        return objects
    own = dataset_objects if dataset_objects is not None else dataset_models(kind, root)
    return with_dataset_symmetries(objects, own) if own is not None else objects


def open_eval_dataset(kind: str, root: str | os.PathLike, split: str, objects: ObjectSet, *,
                      dataset_objects: ObjectSet | None = None) -> Dataset:
    """Open a dataset split labelled with a model's objects, after checking that the dataset's
    own models (``dataset_objects``, read by :func:`dataset_models` when not given) are those
    objects (:func:`dataset_objects_differences`)."""
    from torchvision_pose.engine.data import open_dataset
    from torchvision_pose.engine.errors import IncompatibleCheckpointError

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    own = dataset_objects if dataset_objects is not None else dataset_models(kind, root)
    if own is not None:
        diffs = dataset_objects_differences(objects, own)
        if diffs:
            raise IncompatibleCheckpointError(f"the model's objects do not match the dataset {root}: "
                                              + "; ".join(diffs))
    return open_dataset(kind, root, split, objects=objects)


def evaluate_checkpoint(
    checkpoint: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    dataset: str | None = None,
    data: str | os.PathLike | None = None,
    split: str | None = None,
    device: str = "auto",
    batch_size: int = 1,
    workers: int = 0,
    max_images: int | None = None,
    matching: str = "score",
    score_threshold: float | None = None,
) -> dict[str, Any]:
    """Evaluate a checkpoint on a dataset split and write the evaluator's files to ``out_dir``.

    ``dataset``, ``data`` and ``split`` default to the checkpoint's training run (its dataset
    kind, its data folder and its ``val_split``). ``score_threshold`` lowers the model's detection
    score threshold (``box_score_thresh``) to it; by default the checkpoint's is kept.

    Returns:
        :meth:`PoseEvaluator.compute`'s dict, with ``"files"``.
    """
    from torchvision_pose.engine.builders import load_trained_model
    from torchvision_pose.engine.distributed import resolve_device

    dev = resolve_device(device)
    if score_threshold is not None and not (is_real_number(score_threshold) and 0 <= score_threshold <= 1):
        raise ValueError(f"score_threshold must be a number in [0, 1], instead got {score_threshold!r}")
    model, objects, ckpt = load_trained_model(checkpoint, device=dev, score_threshold=score_threshold)
    cfg = ckpt.get("config") or {}
    kind = dataset or cfg.get("dataset") or "bop"
    if kind not in ("bop", "synthetic", "ycbv"):
        raise ValueError(f"dataset must be 'bop', 'synthetic' or 'ycbv', instead got {kind!r}")
    root = data or cfg.get("data") or (str(Path(cfg["output"]) / "data") if cfg.get("dataset") == "synthetic"
                                       and cfg.get("output") else None)
    if root is None:
        raise ValueError("give the dataset folder (--data DIR): the checkpoint does not name one")
    split = split or cfg.get("val_split") or "test"
    own = dataset_models(kind, root)  # None for a missing folder, which open_eval_dataset reports
    ds = open_eval_dataset(kind, root, split, objects, dataset_objects=own)
    eval_objects = evaluation_objects(objects, kind, root, own)
    result = evaluate_model(model, ds, eval_objects, device=dev, batch_size=batch_size, workers=workers,
                            max_images=max_images, out_dir=out_dir, matching=matching)
    Path(out_dir, "eval_info.json").write_text(json.dumps({
        "checkpoint": str(checkpoint), "dataset": kind, "data": str(root), "split": split,
        "score_threshold": float(model.roi_heads.score_thresh),
        "num_images": result.get("num_images"), "step": ckpt.get("step")}, indent=2) + "\n")
    return result
