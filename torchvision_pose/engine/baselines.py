"""Pose baselines without learned pose: what the detector and the codes alone give.

* :func:`box_only_copy`: every RoI gets the box-only code (identity rotation code, zero
  translation code; with the RoI camera: rotation = the RoI frame, centre on the RoI ray at the
  prior depth);
* :func:`fit_constant_pose_codes` + :func:`constant_code_copy`: every RoI gets the constant code of
  its class that fits a training set best (the benchmark's *box-only* floor);
* :func:`pose_errors_on_gt_boxes`: rotation and translation errors of the pose branch on the
  ground-truth boxes, pose quality apart from detection.

The copies share nothing with the model they come from (deep copies), so the same detector is
evaluated with and without its learned pose head.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["box_only_copy", "constant_code_copy", "fit_constant_pose_codes", "pose_errors_on_gt_boxes"]


def _with_predictor(model: torch.nn.Module, predictor: torch.nn.Module) -> torch.nn.Module:
    baseline = copy.deepcopy(model)
    baseline.roi_heads.pose_predictor = predictor.to(next(model.parameters()).device)
    return baseline


def box_only_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of a PoseRCNN whose pose predictor is the box-only baseline (same detector, same
    detections; every pose is the code prior: with the RoI camera, ``R_m2c = R_roi`` and the centre
    on the RoI ray at the prior depth)."""
    from torchvision_pose.models import BoxOnlyPosePredictor

    predictor = model.roi_heads.pose_predictor
    rotation_dim = getattr(predictor, "rotation_dim", model.pose_coder.rotation_dim)
    return _with_predictor(model, BoxOnlyPosePredictor(rotation_dim))


def constant_code_copy(model: torch.nn.Module, rot_codes: Tensor, trans_codes: Tensor) -> torch.nn.Module:
    """A copy of a PoseRCNN whose pose predictor returns fixed per-class codes
    (:class:`~torchvision_pose.models.ConstantPosePredictor`), e.g. from
    :func:`fit_constant_pose_codes`. ``rot_codes`` ``(K, D)`` and ``trans_codes`` ``(K, 3)``, row
    ``k`` for label ``k``, ``D`` the model's rotation code length."""
    from torchvision_pose.models import ConstantPosePredictor

    dim = model.pose_coder.rotation_dim
    if rot_codes.dim() != 2 or rot_codes.shape[1] != dim:
        raise ValueError(f"rot_codes must have shape (K, {dim}) for this model's {model.pose_coder}, instead got "
                         f"{tuple(rot_codes.shape)}")
    classes = model.objects.num_classes
    if rot_codes.shape[0] != classes:
        raise ValueError(f"rot_codes must have one row per label, len(objects) + 1 = {classes}, instead got "
                         f"{rot_codes.shape[0]}")
    return _with_predictor(model, ConstantPosePredictor(rot_codes.float(), trans_codes.float()))


def _chordal_mean(R: Tensor) -> Tensor:
    """The rotation nearest (Frobenius) to the mean of rotations ``(N, 3, 3)``: the chordal L2 mean."""
    U, _, Vh = torch.linalg.svd(R.mean(dim=0))
    d = torch.sign(torch.linalg.det(U @ Vh))
    D = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    return U @ D @ Vh


def fit_constant_pose_codes(dataset: Any, objects: Any, coder: Any) -> tuple[Tensor, Tensor]:
    """The constant code per class that fits a dataset's ground truth.

    Every instance is encoded with ``coder`` against its ground-truth box; per class the
    translation code is the median of each component (the code the L1-like losses favour) and the
    rotation code that of the chordal mean of the code rotations (with the RoI camera, ``R_m2roi``;
    with the direct codes, ``R_m2c``). Classes without instances keep the box-only code.

    Args:
        dataset: ``(image, target)`` items with ``boxes``, ``labels``, ``rotations``,
            ``translations`` and ``intrinsics``.
        objects: the :class:`~torchvision_pose.ObjectSet` the labels refer to.
        coder: the model's :class:`~torchvision_pose.ops.PoseCoder`.

    Returns:
        ``(rot_codes (K, D), trans_codes (K, 3))`` in float64, row ``k`` for label ``k`` (row 0, the
        background, the box-only code), for :func:`constant_code_copy`.
    """
    from torchvision_pose.ops import (
        matrix_to_quaternion,
        matrix_to_rotation_6d,
        quaternion_to_matrix,
        rotation_6d_to_matrix,
    )

    num_classes = objects.num_classes
    rots: list[list[Tensor]] = [[] for _ in range(num_classes)]
    trans: list[list[Tensor]] = [[] for _ in range(num_classes)]
    for i in range(len(dataset)):
        _, target = dataset[i]
        labels = target["labels"]
        if labels.numel() == 0:
            continue
        ref = objects.ref_sizes[labels - 1].double()
        r, t = coder.encode(target["rotations"].double(), target["translations"].double(),
                            target["boxes"].double(), target["intrinsics"].double(), ref)
        for k in labels.unique().tolist():
            sel = labels == k
            rots[k].append(r[sel])
            trans[k].append(t[sel])
    rot_codes, trans_codes = coder.box_only_code(num_classes, dtype=torch.float64)
    to_matrix = quaternion_to_matrix if coder.rotation_dim == 4 else rotation_6d_to_matrix
    to_code = matrix_to_quaternion if coder.rotation_dim == 4 else matrix_to_rotation_6d
    for k in range(1, num_classes):
        if rots[k]:
            rot_codes[k] = to_code(_chordal_mean(to_matrix(torch.cat(rots[k])))[None])[0]
            trans_codes[k] = torch.cat(trans[k]).median(dim=0).values
    return rot_codes, trans_codes


def _median(x: Tensor) -> float:
    """The median as :class:`~torchvision_pose.metrics.PoseEvaluator` takes it (``numpy.median``: the
    mean of the two middle values of an even count, where ``Tensor.median`` takes the lower one)."""
    return float(np.median(x.detach().cpu().double().numpy()))


def pose_errors_on_gt_boxes(model: torch.nn.Module, dataset: Any, device: torch.device) -> dict[str, Any]:
    """Median rotation (degrees) and translation (metres) errors of the pose branch on the
    ground-truth boxes of ``dataset``: pose quality apart from detection.

    Besides the plain rotation error, ``median_rotation_error_sym_deg`` takes, for an object with
    symmetries (``model.objects.symmetries``), the smallest error over them
    (:func:`~torchvision_pose.metrics.rotation_error` with ``symmetries``, as
    :class:`~torchvision_pose.metrics.PoseEvaluator`'s ``rotation_sym_deg``). ``per_class`` has,
    per object name, both medians, the instance count and whether the object has symmetries.
    ``by_box_size`` splits the instances into thirds by box size (the square root of the box's area
    in the dataset's pixels; ties split by dataset order), smallest first: per third its size range
    (``min_box_px``, ``max_box_px``), the three medians and the instance count, so that errors that
    grow as the RoIs shrink show (fewer than three instances give fewer parts). Medians are taken as
    the evaluator's (of an even count, the mean of the two middle values). A split without an
    object gives NaN medians and ``num_instances`` 0. The model's mode is left as it was
    (:meth:`~torchvision_pose.models.PoseRCNN.predict_poses` runs in eval mode).
    """
    from torchvision_pose.metrics import rotation_error

    objects = model.objects
    R_pred, R_gt, trans, labels, sizes = [], [], [], [], []
    for i in range(len(dataset)):
        image, target = dataset[i]
        if target["boxes"].shape[0] == 0:
            continue
        out = model.predict_poses([image.to(device)], [target["boxes"].to(device)], [target["labels"].to(device)],
                                  target["intrinsics"].to(device))[0]
        R_pred.append(out["rotations"].cpu().double())
        R_gt.append(target["rotations"].double())
        trans.append((out["translations"].cpu().double() - target["translations"].double()).norm(dim=-1))
        labels.append(target["labels"].cpu())
        wh = (target["boxes"][:, 2:] - target["boxes"][:, :2]).cpu().double().clamp(min=0)
        sizes.append(wh.prod(dim=-1).sqrt())
    if not R_pred:
        nan = float("nan")
        return {"median_rotation_error_deg": nan, "median_rotation_error_sym_deg": nan,
                "median_translation_error_m": nan, "rotation_error_below_30deg": nan, "num_instances": 0,
                "per_class": {}, "by_box_size": []}
    Rp, Rg, t, lab = torch.cat(R_pred), torch.cat(R_gt), torch.cat(trans), torch.cat(labels)
    size = torch.cat(sizes)
    r = rotation_error(Rp, Rg)
    r_sym = r.clone()
    per_class = {}
    for k in lab.unique().tolist():
        sel = lab == k
        num_sym = int(objects.num_symmetries[k - 1])
        if num_sym > 1:
            r_sym[sel] = rotation_error(Rp[sel], Rg[sel], objects.symmetries[k - 1, :num_sym].detach().cpu().double())
        per_class[objects.names[k - 1]] = {"median_rotation_error_deg": _median(r[sel]),
                                           "median_rotation_error_sym_deg": _median(r_sym[sel]),
                                           "num_instances": int(sel.sum()), "symmetric": num_sym > 1}
    by_size = []
    for part in torch.tensor_split(torch.sort(size, stable=True).indices, 3):
        if part.numel():
            by_size.append({"min_box_px": float(size[part].min()), "max_box_px": float(size[part].max()),
                            "median_rotation_error_deg": _median(r[part]),
                            "median_rotation_error_sym_deg": _median(r_sym[part]),
                            "median_translation_error_m": _median(t[part]), "num_instances": int(part.numel())})
    return {"median_rotation_error_deg": _median(r), "median_rotation_error_sym_deg": _median(r_sym),
            "median_translation_error_m": _median(t),
            "rotation_error_below_30deg": float((r < 30).double().mean() * 100), "num_instances": int(r.numel()),
            "per_class": per_class, "by_box_size": by_size}
