"""RoI heads with a pose branch: :class:`PoseRoIHeads`, :func:`posercnn_loss`, :func:`posercnn_inference`.

:class:`PoseRoIHeads` is torchvision's :class:`~torchvision.models.detection.roi_heads.RoIHeads`
with a third branch beside the mask and keypoint ones, a triple ``pose_roi_pool`` /
``pose_head`` / ``pose_predictor`` (:meth:`PoseRoIHeads.has_pose`). Like the mask branch it trains
on the positive proposals only, matched to the ground truth by the box branch's
``matched_idxs``, and at inference it runs on the final detections.

Per-image camera intrinsics travel in the targets: ``targets[i]["intrinsics"]`` ``(3, 3)`` (pixels,
in the frame of the resized image the heads see), in training *and* at inference (where a target
may hold nothing else). Pose codes follow ``docs/conventions.md``; the decoder is
:class:`~torchvision_pose.ops.PoseCoder`, the same differentiable code path for the losses and
for inference. Poses are ``R_m2c`` ``(N, 3, 3)`` and ``t_m2c`` ``(N, 3)`` in metres.
"""

import contextlib
import copy
from typing import Any, Optional

import torch
from torch import Tensor, nn
from torchvision.models.detection.roi_heads import (
    RoIHeads,
    fastrcnn_loss,
    keypointrcnn_inference,
    keypointrcnn_loss,
    maskrcnn_inference,
    maskrcnn_loss,
)
from torchvision.ops import boxes as box_ops

from torchvision_pose._checks import (
    check_boxes,
    check_device,
    check_finite,
    check_floating,
    check_intrinsics,
    check_rotations,
    check_shape,
)
from torchvision_pose.objects import ObjectSet
from torchvision_pose.ops import (
    PoseCoder,
    corner_reprojection_loss,
    matrix_to_quaternion,
    point_matching_loss,
    symmetric_point_matching_loss,
)

__all__ = [
    "PoseRoIHeads",
    "posercnn_loss",
    "posercnn_inference",
    "jitter_boxes",
    "check_pose_targets",
    "POSE_LOSSES",
]

#: The choices of ``loss`` in :func:`posercnn_loss` (and ``pose_loss`` of :class:`PoseRoIHeads`).
POSE_LOSSES = ("points", "symmetric", "corners", "points+corners", "symmetric+corners")

_TRAIN_KEYS = ("boxes", "labels", "rotations", "translations", "intrinsics")


def _check_pose_loss(loss: object) -> tuple[str, bool]:
    """``loss`` -> (point term ``"points"`` | ``"symmetric"`` | ``""``, corner term on/off)."""
    if loss not in POSE_LOSSES:
        raise ValueError(f"pose loss must be one of {POSE_LOSSES}, instead got {loss!r}")
    parts = str(loss).split("+")
    point = parts[0] if parts[0] in ("points", "symmetric") else ""
    return point, "corners" in parts


def _check_non_negative(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"{name} must be a non-negative number, instead got {value!r}")
    return float(value)


def _box_predictor_classes(box_predictor: nn.Module) -> Optional[int]:
    """The number of classes a torchvision-style box predictor scores (its ``cls_score``), if known."""
    cls_score = getattr(box_predictor, "cls_score", None)
    return cls_score.out_features if isinstance(cls_score, nn.Linear) else None


def _check_per_image(lists: dict[str, list[Tensor]], codes: dict[str, Tensor], num_rois: int) -> None:
    """One entry per image in every list, and one code row per RoI (``num_rois``, summed over images)."""
    lengths = {name: len(value) for name, value in lists.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError("the per-image lists must have one entry per image each, instead got lengths "
                         + ", ".join(f"{name} {n}" for name, n in lengths.items()))
    for name, value in codes.items():
        if value.dim() != 3 or value.shape[0] != num_rois:
            raise ValueError(f"{name} must have shape ({num_rois}, K, D), one row per RoI of all images, instead got "
                             f"{tuple(value.shape)}")


def _select_class(codes: Tensor, labels: Tensor) -> Tensor:
    """``(R, K, D)`` per-class codes -> ``(R, D)`` codes of each RoI's label (``K = 1``: shared)."""
    if codes.shape[1] == 1:
        return codes[:, 0]
    return codes[torch.arange(labels.shape[0], device=labels.device), labels]


def _geometry_dtype(codes: Tensor) -> torch.dtype:
    # Decoding and the losses are geometry (rotations, projections, exp of depth codes): never in
    # half precision, whatever the head ran in (e.g. under autocast).
    return torch.promote_types(codes.dtype, torch.float32)


def _per_roi_intrinsics(intrinsics: list[Tensor], boxes: list[Tensor], dtype: torch.dtype) -> Tensor:
    """One ``(3, 3)`` per image -> ``(R, 3, 3)``, one per RoI, in ``dtype`` (the geometry's,
    :func:`_geometry_dtype`: at least float32, whatever the features' dtype)."""
    return torch.cat([K.to(dtype).expand(b.shape[0], 3, 3) for K, b in zip(intrinsics, boxes)], dim=0)


# ------------------------------------------------------------------------------------------------
# loss and inference
# ------------------------------------------------------------------------------------------------


def posercnn_loss(
    rot_codes: Tensor,
    trans_codes: Tensor,
    proposals: list[Tensor],
    intrinsics: list[Tensor],
    gt_rotations: list[Tensor],
    gt_translations: list[Tensor],
    gt_labels: list[Tensor],
    pose_matched_idxs: list[Tensor],
    objects: ObjectSet,
    pose_coder: PoseCoder,
    loss: str = "points",
    point_weight: float = 1.0,
    corner_weight: float = 1.0,
    point_beta: float = 0.01,
    corner_beta: float = 0.01,
    validate: bool = True,
) -> Tensor:
    """The pose loss of the positive RoIs of a batch, on decoded poses (the paper's Sec. "Loss").

    The predicted codes of each RoI's ground-truth class are decoded with ``pose_coder`` (the
    inference decoder) against the RoI box and its image's intrinsics, and compared with the
    matched ground-truth pose:

    * ``"points"``: :func:`~torchvision_pose.ops.point_matching_loss` on the object's model points
      (metres);
    * ``"symmetric"``: the same, but objects flagged ``objects.symmetric`` use
      :func:`~torchvision_pose.ops.symmetric_point_matching_loss` with their listed symmetries
      (the nearest-point variant if none beyond the identity is listed);
    * ``"corners"``: :func:`~torchvision_pose.ops.corner_reprojection_loss` of the 3D-box corners
      (in units of the RoI size);
    * ``"points+corners"``, ``"symmetric+corners"``: ``point_weight * point term +
      corner_weight * corner term``.

    Each term is a mean over RoIs. With no positive RoI the loss is an exact ``0`` that still
    backpropagates (``codes.sum() * 0``). The geometry runs in at least float32, outside autocast
    (half-precision rotations and projections would put a floor of millimetres on the loss).

    Args:
        rot_codes: ``(R, K, D)`` rotation codes (``K`` classes or 1 if class-agnostic, ``D`` =
            ``pose_coder.rotation_dim``), ``R = sum_i R_i``.
        trans_codes: ``(R, K, 3)`` translation codes.
        proposals: per image, the RoIs ``(R_i, 4)`` (pixels of the resized image).
        intrinsics: per image, ``K`` ``(3, 3)`` in the same pixel frame.
        gt_rotations: per image, ``R_m2c`` of its objects ``(G_i, 3, 3)``.
        gt_translations: per image, ``t_m2c`` ``(G_i, 3)``, metres.
        gt_labels: per image, labels ``(G_i,)`` in ``1..len(objects)``.
        pose_matched_idxs: per image, the ground-truth index of each RoI ``(R_i,)``.
        objects: the object set (points, corners, reference sizes, symmetries).
        pose_coder: the decoder of the codes.
        loss: one of :data:`POSE_LOSSES`.
        point_weight, corner_weight: weights of the point and the corner terms.
        point_beta: smooth-L1 transition of the point terms, metres.
        corner_beta: smooth-L1 transition of the corner term, in RoI sizes.
        validate: check that the per-image lists match, the codes have a row per RoI and the
            matched labels are objects' (``False``, as :class:`PoseRoIHeads` calls it, skips this).

    Returns:
        a scalar tensor.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> K = torch.tensor([[500.0, 0.0, 64.0], [0.0, 500.0, 48.0], [0.0, 0.0, 1.0]])
        >>> rot, trans = torch.tensor([[[1.0, 0.0, 0.0, 0.0]] * 2]), torch.zeros(1, 2, 3)
        >>> loss = posercnn_loss(rot, trans, [torch.tensor([[40.0, 30.0, 80.0, 70.0]])], [K],
        ...                      [torch.eye(3)[None]], [torch.tensor([[0.0, 0.0, 1.0]])],
        ...                      [torch.tensor([1])], [torch.tensor([0])], objects, PoseCoder())
        >>> loss.shape
        torch.Size([])
    """
    point_term, corner_term = _check_pose_loss(loss)
    if validate:
        _check_per_image({"proposals": proposals, "intrinsics": intrinsics, "gt_rotations": gt_rotations,
                          "gt_translations": gt_translations, "gt_labels": gt_labels,
                          "pose_matched_idxs": pose_matched_idxs},
                         {"rot_codes": rot_codes, "trans_codes": trans_codes}, sum(p.shape[0] for p in proposals))
    labels = torch.cat([gl[idx] for gl, idx in zip(gt_labels, pose_matched_idxs)], dim=0)
    if validate:
        objects.check_labels(labels, "gt_labels (of the matched RoIs)")
    if labels.numel() == 0:
        # No positive RoI (e.g. images without objects): an exact zero that stays in the graph.
        return rot_codes.sum() * 0 + trans_codes.sum() * 0
    with torch.autocast(rot_codes.device.type, enabled=False):
        return _posercnn_loss(
            rot_codes, trans_codes, proposals, intrinsics, gt_rotations, gt_translations, labels,
            pose_matched_idxs, objects, pose_coder, point_term, corner_term, point_weight, corner_weight,
            point_beta, corner_beta,
        )


def _posercnn_loss(
    rot_codes: Tensor,
    trans_codes: Tensor,
    proposals: list[Tensor],
    intrinsics: list[Tensor],
    gt_rotations: list[Tensor],
    gt_translations: list[Tensor],
    labels: Tensor,
    pose_matched_idxs: list[Tensor],
    objects: ObjectSet,
    pose_coder: PoseCoder,
    point_term: str,
    corner_term: bool,
    point_weight: float,
    corner_weight: float,
    point_beta: float,
    corner_beta: float,
) -> Tensor:
    dtype = _geometry_dtype(rot_codes)
    rot_codes, trans_codes = rot_codes.to(dtype), trans_codes.to(dtype)
    R_gt = torch.cat([R[idx] for R, idx in zip(gt_rotations, pose_matched_idxs)], dim=0).to(dtype)
    t_gt = torch.cat([t[idx] for t, idx in zip(gt_translations, pose_matched_idxs)], dim=0).to(dtype)
    boxes = torch.cat(proposals, dim=0).to(dtype)
    K = _per_roi_intrinsics(intrinsics, proposals, dtype)
    cls = labels - 1
    R_pred, t_pred = pose_coder.decode(
        _select_class(rot_codes, labels),
        _select_class(trans_codes, labels),
        boxes,
        K,
        objects.ref_sizes[cls].to(dtype),
        validate=False,
    )

    total = rot_codes.new_zeros(())
    if point_term:
        points = objects.points[cls].to(dtype)
        per_roi = point_matching_loss(R_pred, t_pred, R_gt, t_gt, points, beta=point_beta, reduction="none")
        if point_term == "symmetric":
            sym_idx = torch.nonzero(objects.symmetric[cls]).squeeze(1)
            if sym_idx.numel():
                sym_cls = cls[sym_idx]
                counts = objects.num_symmetries[sym_cls]
                # Flagged symmetric with only the identity listed (a continuous symmetry the set
                # does not enumerate): count 0 selects the nearest-point (ADD-S style) loss.
                counts = torch.where(counts <= 1, torch.zeros_like(counts), counts)
                sym_loss = symmetric_point_matching_loss(
                    R_pred[sym_idx],
                    t_pred[sym_idx],
                    R_gt[sym_idx],
                    t_gt[sym_idx],
                    points[sym_idx],
                    symmetries=objects.symmetries[sym_cls].to(dtype),
                    num_symmetries=counts,
                    beta=point_beta,
                    reduction="none",
                )
                per_roi = per_roi.index_put((sym_idx,), sym_loss)
        total = total + point_weight * per_roi.mean()
    if corner_term:
        corners = objects.corners[cls].to(dtype)
        total = total + corner_weight * corner_reprojection_loss(
            R_pred, t_pred, R_gt, t_gt, corners, boxes, K, beta=corner_beta, validate=False
        )
    return total


def posercnn_inference(
    rot_codes: Tensor,
    trans_codes: Tensor,
    boxes: list[Tensor],
    labels: list[Tensor],
    intrinsics: list[Tensor],
    objects: ObjectSet,
    pose_coder: PoseCoder,
    validate: bool = True,
) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
    """Decode the pose codes of the detections into poses, per image.

    The codes of each detection's predicted class are decoded with ``pose_coder`` (the decoder
    the loss uses) against the detection box and its image's intrinsics, in at least float32 and
    outside autocast.

    Args:
        rot_codes: ``(R, K, D)`` rotation codes, ``R = sum_i R_i`` detections.
        trans_codes: ``(R, K, 3)`` translation codes.
        boxes: per image, the detection boxes ``(R_i, 4)`` (pixels, ``intrinsics``' frame).
        labels: per image, the detection labels ``(R_i,)`` in ``1..len(objects)``.
        intrinsics: per image, ``K`` ``(3, 3)``.
        objects: the object set (its ``ref_sizes`` set the depth prior).
        pose_coder: the decoder of the codes.
        validate: check that the per-image lists match, the codes have a row per detection and the
            labels are objects' (``False``, as :class:`PoseRoIHeads` calls it, skips this).

    Returns:
        ``(rotations, quaternions, translations)``, lists over images of ``R_m2c`` ``(R_i, 3, 3)``
        (orthonormal, ``det = +1``), the same rotations as unit ``(w, x, y, z)`` quaternions with
        ``w >= 0`` ``(R_i, 4)``, and ``t_m2c`` ``(R_i, 3)`` in metres.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> K = torch.tensor([[500.0, 0.0, 64.0], [0.0, 500.0, 48.0], [0.0, 0.0, 1.0]])
        >>> rot, trans = torch.tensor([[[1.0, 0.0, 0.0, 0.0]] * 2]), torch.zeros(1, 2, 3)
        >>> R, q, t = posercnn_inference(rot, trans, [torch.tensor([[44.0, 28.0, 84.0, 68.0]])],
        ...                              [torch.tensor([1])], [K], objects, PoseCoder())
        >>> R[0].shape, q[0].shape, t[0].shape
        (torch.Size([1, 3, 3]), torch.Size([1, 4]), torch.Size([1, 3]))
    """
    if validate:
        _check_per_image({"boxes": boxes, "labels": labels, "intrinsics": intrinsics},
                         {"rot_codes": rot_codes, "trans_codes": trans_codes}, sum(b.shape[0] for b in boxes))
    dtype = _geometry_dtype(rot_codes)
    all_labels = torch.cat(labels, dim=0)
    if validate:
        objects.check_labels(all_labels, "labels")
    all_boxes = torch.cat(boxes, dim=0).to(dtype)
    K = _per_roi_intrinsics(intrinsics, boxes, dtype)
    ref = objects.ref_sizes[all_labels - 1].to(dtype)
    with torch.autocast(rot_codes.device.type, enabled=False):
        R, t = pose_coder.decode(
            _select_class(rot_codes, all_labels).to(dtype),
            _select_class(trans_codes, all_labels).to(dtype),
            all_boxes,
            K,
            ref,
            validate=False,
        )
        q = matrix_to_quaternion(R)
    counts = [b.shape[0] for b in boxes]
    return list(R.split(counts, dim=0)), list(q.split(counts, dim=0)), list(t.split(counts, dim=0))


def jitter_boxes(
    boxes: Tensor, num_copies: int, scale: float, shift: float, image_size: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """Randomly scaled and shifted copies of boxes, clipped to the image (torch's RNG).

    Each copy keeps its box's centre up to ``shift * (w, h) * u`` and its size up to the factors
    ``1 + scale * u'``, with ``u, u'`` uniform in ``[-1, 1]`` per coordinate. A copy that clipping
    leaves under one pixel wide or high is replaced by the box itself. Used to add RoIs around the
    ground truth to the pose branch's positives, so that it sees well-matched RoIs from the first
    step even while the RPN is still poor.

    Args:
        boxes: ``(N, 4)`` ``(x1, y1, x2, y2)`` pixels.
        num_copies: copies per box.
        scale: relative size jitter, in ``[0, 1)``.
        shift: centre jitter as a fraction of the box size, ``>= 0``.
        image_size: ``(height, width)`` to clip to.

    Returns:
        ``(jittered (N * num_copies, 4), index (N * num_copies,))``, ``index`` the source box of
        each copy.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> jittered, index = jitter_boxes(torch.tensor([[10.0, 10.0, 50.0, 30.0]]), 3, 0.1, 0.1, (96, 128))
        >>> jittered.shape, index.tolist()
        (torch.Size([3, 4]), [0, 0, 0])
    """
    index = torch.arange(boxes.shape[0], device=boxes.device).repeat(num_copies)
    src = boxes[index]
    w = src[:, 2] - src[:, 0]
    h = src[:, 3] - src[:, 1]
    cx = 0.5 * (src[:, 0] + src[:, 2])
    cy = 0.5 * (src[:, 1] + src[:, 3])
    u = torch.rand((src.shape[0], 4), dtype=src.dtype, device=src.device) * 2 - 1
    cx = cx + shift * w * u[:, 0]
    cy = cy + shift * h * u[:, 1]
    w = w * (1 + scale * u[:, 2])
    h = h * (1 + scale * u[:, 3])
    out = torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=1)
    out = box_ops.clip_boxes_to_image(out, image_size)
    small = ((out[:, 2] - out[:, 0]) < 1) | ((out[:, 3] - out[:, 1]) < 1)
    out = torch.where(small.unsqueeze(1), src, out)
    return out, index


# ------------------------------------------------------------------------------------------------
# input checks
# ------------------------------------------------------------------------------------------------


def check_pose_targets(targets: object, objects: ObjectSet, *, training: bool, num_images: int,
                       device: Optional[torch.device] = None) -> None:
    """Check the targets of a pose model; raise ``ValueError`` / ``TypeError`` naming the field.

    In training every target needs ``boxes`` ``(N, 4)`` float with positive sizes, ``labels``
    ``(N,)`` int64 in ``1..len(objects)``, ``rotations`` ``(N, 3, 3)`` rotation matrices
    (:func:`~torchvision_pose._checks.check_rotations`), ``translations`` ``(N, 3)`` finite metres
    in front of the camera (``z > 0``) and ``intrinsics`` ``(3, 3)`` (finite, last row
    ``[0, 0, 1]``, ``fx, fy > 0``). At inference only ``intrinsics`` is required and checked.

    Args:
        targets: the list of per-image target dicts.
        objects: the model's object set (for the label range).
        training: whether the model is training.
        num_images: the number of images (one target each).
        device: the images' device; if given, every target tensor the model reads must be on it.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> K = torch.tensor([[500.0, 0.0, 64.0], [0.0, 500.0, 48.0], [0.0, 0.0, 1.0]])
        >>> check_pose_targets([{"intrinsics": K}], objects, training=False, num_images=1)
    """
    if not isinstance(targets, (list, tuple)):
        raise TypeError(f"targets must be a list of dicts, instead got {type(targets).__name__}")
    if len(targets) != num_images:
        raise ValueError(f"targets must have one entry per image ({num_images}), instead got {len(targets)}")
    # The tensors the model reads (torchvision's masks and keypoints too); others may be anything.
    keys = (*_TRAIN_KEYS, "masks", "keypoints") if training else ("intrinsics",)
    used = [(f"targets[{i}][{k!r}]", t[k]) for i, t in enumerate(targets) if isinstance(t, dict)
            for k in keys if isinstance(t.get(k), Tensor)]
    if device is not None:
        for name, v in used:
            check_device(v, device, name)
    devices = {v.device.type for _, v in used}
    # Under autocast, R^T R would be computed in half precision and valid rotations rejected.
    with contextlib.ExitStack() as stack:
        for device_type in sorted(devices):
            stack.enter_context(torch.autocast(device_type, enabled=False))
        _check_targets(targets, objects, training)


def _check_targets(targets: list, objects: ObjectSet, training: bool) -> None:
    required = _TRAIN_KEYS if training else ("intrinsics",)
    for i, t in enumerate(targets):
        if not isinstance(t, dict):
            raise TypeError(f"targets[{i}] must be a dict, instead got {type(t).__name__}")
        missing = [k for k in required if k not in t]
        if missing:
            what = "training a pose model needs" if training else "inference needs"
            raise ValueError(
                f"targets[{i}] must have the keys {list(required)} ({what} them), missing {missing}; "
                f"instead got keys {sorted(t)}"
                + ("" if training else "; pass model(images, intrinsics=K) or targets=[{'intrinsics': K}]")
            )
        K = check_intrinsics(t["intrinsics"], f"targets[{i}]['intrinsics']")
        if K.dim() != 2:
            raise ValueError(f"targets[{i}]['intrinsics'] must have shape (3, 3), instead got {tuple(K.shape)}")
        if not training:
            continue
        name = f"targets[{i}]"
        boxes = check_boxes(t["boxes"], f"{name}['boxes']")
        n = boxes.shape[0]
        labels = check_shape(t["labels"], (n,), f"{name}['labels']")
        if labels.dtype != torch.int64:
            raise TypeError(f"{name}['labels'] must be of int64 type, instead got {labels.dtype}")
        objects.check_labels(labels, f"{name}['labels']")
        check_rotations(t["rotations"], f"{name}['rotations']")
        if t["rotations"].shape[0] != n:
            raise ValueError(
                f"{name}['rotations'] must have shape ({n}, 3, 3) (one per box), "
                f"instead got {tuple(t['rotations'].shape)}"
            )
        trans = check_shape(t["translations"], (n, 3), f"{name}['translations']")
        check_floating(trans, f"{name}['translations']")
        check_finite(trans, f"{name}['translations']")
        if n and bool((trans[:, 2] <= 0).any()):
            j = int(torch.nonzero(trans[:, 2] <= 0)[0])
            raise ValueError(
                f"{name}['translations'] must place objects in front of the camera (z > 0, metres), "
                f"instead got {trans[j].tolist()} at index {j}"
            )


# ------------------------------------------------------------------------------------------------
# the RoI heads
# ------------------------------------------------------------------------------------------------


class PoseRoIHeads(RoIHeads):
    """torchvision's ``RoIHeads`` with a pose branch (``pose_roi_pool``, ``pose_head``, ``pose_predictor``).

    The box, mask and keypoint branches behave exactly as in torchvision. The pose branch:

    * **training**: takes the positive proposals of the box branch's sample (``labels > 0``, as
      the mask branch does) with their ``matched_idxs``, adds ``pose_gt_jitter`` jittered copies of
      each ground-truth box (:func:`jitter_boxes`), keeps at most ``pose_rois_per_image`` of them
      per image (a random subset, torch's RNG), and adds ``loss_pose`` (:func:`posercnn_loss`) to
      the losses;
    * **inference**: runs on the final detections and adds ``rotations`` ``(N, 3, 3)``,
      ``quaternions`` ``(N, 4)`` (wxyz) and ``translations`` ``(N, 3)`` (metres) to each result
      (:func:`posercnn_inference`).

    Targets carry ``intrinsics`` ``(3, 3)`` per image in both modes, and in training also
    ``rotations`` ``(G, 3, 3)`` and ``translations`` ``(G, 3)`` beside ``boxes`` and ``labels``.

    Args:
        box_roi_pool ... keypoint_predictor: as torchvision's ``RoIHeads``.
        pose_roi_pool: RoI pooler of the pose branch (a ``MultiScaleRoIAlign``, or any module
            called as one, e.g. :class:`~torchvision_pose.ops.AllLevelsRoIAlign`).
        pose_head: pooled features ``(R, C, S, S)`` -> ``(R, F)`` (a :class:`PoseHead`).
        pose_predictor: ``(R, F)`` -> ``(rot_codes (R, K, D), trans_codes (R, K, 3))``
            (a :class:`PosePredictor` or :class:`BoxOnlyPosePredictor`).
        objects: the object set; label ``k + 1`` is object ``k``. Required with a pose branch.
        pose_coder: decoder of the codes (default ``PoseCoder("quat")``; ``PoseCoder(...,
            parameterization="direct")`` for the ablation's egocentric codes); its ``rotation_dim``
            must match the predictor's.
        pose_rois_per_image: at most this many RoIs per image train the pose branch.
        pose_gt_jitter: jittered copies of each ground-truth box added to the pose RoIs.
        pose_jitter_scale, pose_jitter_shift: size and centre jitter of those copies.
        pose_loss: one of :data:`POSE_LOSSES`.
        pose_point_weight, pose_corner_weight, pose_point_beta, pose_corner_beta: see
            :func:`posercnn_loss`.

    Example:
        >>> from torchvision.ops import MultiScaleRoIAlign
        >>> from torchvision.models.detection.faster_rcnn import TwoMLPHead, FastRCNNPredictor
        >>> from torchvision_pose.models import PoseHead, PosePredictor
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> heads = PoseRoIHeads(
        ...     MultiScaleRoIAlign(["0"], 7, 2), TwoMLPHead(8 * 49, 32), FastRCNNPredictor(32, 2),
        ...     0.5, 0.5, 64, 0.25, None, 0.05, 0.5, 10,
        ...     pose_roi_pool=MultiScaleRoIAlign(["0"], 14, 2),
        ...     pose_head=PoseHead(8, 14, non_local_channels=4, conv_channels=8, representation_size=16),
        ...     pose_predictor=PosePredictor(16, 2), objects=objects)
        >>> heads.has_pose()
        True
    """

    __annotations__ = dict(RoIHeads.__annotations__)
    __jit_unused_properties__ = ["pose_coder"]

    def __init__(
        self,
        box_roi_pool: nn.Module,
        box_head: nn.Module,
        box_predictor: nn.Module,
        fg_iou_thresh: float,
        bg_iou_thresh: float,
        batch_size_per_image: int,
        positive_fraction: float,
        bbox_reg_weights: Optional[tuple[float, float, float, float]],
        score_thresh: float,
        nms_thresh: float,
        detections_per_img: int,
        mask_roi_pool: Optional[nn.Module] = None,
        mask_head: Optional[nn.Module] = None,
        mask_predictor: Optional[nn.Module] = None,
        keypoint_roi_pool: Optional[nn.Module] = None,
        keypoint_head: Optional[nn.Module] = None,
        keypoint_predictor: Optional[nn.Module] = None,
        *,
        pose_roi_pool: Optional[nn.Module] = None,
        pose_head: Optional[nn.Module] = None,
        pose_predictor: Optional[nn.Module] = None,
        objects: Optional[ObjectSet] = None,
        pose_coder: Optional[PoseCoder] = None,
        pose_rois_per_image: int = 64,
        pose_gt_jitter: int = 0,
        pose_jitter_scale: float = 0.1,
        pose_jitter_shift: float = 0.1,
        pose_loss: str = "points",
        pose_point_weight: float = 1.0,
        pose_corner_weight: float = 1.0,
        pose_point_beta: float = 0.01,
        pose_corner_beta: float = 0.01,
    ) -> None:
        super().__init__(
            box_roi_pool,
            box_head,
            box_predictor,
            fg_iou_thresh,
            bg_iou_thresh,
            batch_size_per_image,
            positive_fraction,
            bbox_reg_weights,
            score_thresh,
            nms_thresh,
            detections_per_img,
            mask_roi_pool,
            mask_head,
            mask_predictor,
            keypoint_roi_pool,
            keypoint_head,
            keypoint_predictor,
        )
        parts = (pose_roi_pool, pose_head, pose_predictor)
        if any(p is not None for p in parts) and not all(p is not None for p in parts):
            raise ValueError(
                "pose_roi_pool, pose_head and pose_predictor must be given together, instead got "
                f"{[type(p).__name__ for p in parts]}"
            )
        if pose_predictor is not None and not isinstance(objects, ObjectSet):
            raise TypeError(f"objects must be an ObjectSet with a pose branch, instead got {type(objects).__name__}")
        if pose_coder is None:
            pose_coder = PoseCoder("quat")
        if not isinstance(pose_coder, PoseCoder):
            raise TypeError(f"pose_coder must be a PoseCoder, instead got {type(pose_coder).__name__}")
        predictor_dim = getattr(pose_predictor, "rotation_dim", None)
        if predictor_dim is not None and predictor_dim != pose_coder.rotation_dim:
            raise ValueError(
                f"pose_predictor.rotation_dim must match pose_coder.rotation_dim ({pose_coder.rotation_dim}, "
                f"rotation_repr={pose_coder.rotation_repr!r}), instead got {predictor_dim}"
            )
        given_classes = _box_predictor_classes(box_predictor) if pose_predictor is not None else None
        if given_classes is not None and given_classes != objects.num_classes:
            # A detected label beyond the objects would index past them when its pose is decoded.
            raise ValueError(f"box_predictor must score len(objects) + 1 = {objects.num_classes} classes (label k + 1 "
                             f"is object k), instead got {given_classes}")
        num_outputs = getattr(pose_predictor, "num_outputs", None)
        if num_outputs == 1 and not getattr(pose_predictor, "class_agnostic", True):
            raise ValueError("pose_predictor predicts 1 code per RoI but is not class-agnostic (its row 0 is the "
                             "background's): give it a row per label, len(objects) + 1 = "
                             f"{objects.num_classes}, or make it class-agnostic")
        if num_outputs is not None and num_outputs not in (1, objects.num_classes):
            # A per-class predictor indexed by label needs a row for every label, the background's
            # (0) included: one short would only fail when the highest label is detected.
            raise ValueError(
                f"pose_predictor must predict 1 code per RoI (class-agnostic) or one per label, len(objects) + 1 = "
                f"{objects.num_classes}, instead got {num_outputs}"
            )
        if isinstance(pose_rois_per_image, bool) or not isinstance(pose_rois_per_image, int) or pose_rois_per_image < 1:
            raise ValueError(f"pose_rois_per_image must be a positive int, instead got {pose_rois_per_image!r}")
        if isinstance(pose_gt_jitter, bool) or not isinstance(pose_gt_jitter, int) or pose_gt_jitter < 0:
            raise ValueError(f"pose_gt_jitter must be a non-negative int, instead got {pose_gt_jitter!r}")
        if not 0 <= pose_jitter_scale < 1:
            raise ValueError(f"pose_jitter_scale must be in [0, 1), instead got {pose_jitter_scale!r}")
        _check_non_negative(pose_jitter_shift, "pose_jitter_shift")
        _check_pose_loss(pose_loss)
        self.pose_roi_pool = pose_roi_pool
        self.pose_head = pose_head
        self.pose_predictor = pose_predictor
        # The heads' own copy: a set shared with the caller or another model would follow the other's
        # .to(), .double() and load_state_dict.
        self.objects = copy.deepcopy(objects) if isinstance(objects, ObjectSet) else objects
        # The coder is stateless but for its representation, parameterization and depth prior;
        # keeping only the strings lets a scripted copy (which drops plain Python attributes) rebuild it.
        self.rotation_repr: str = pose_coder.rotation_repr
        self.pose_parameterization: str = pose_coder.parameterization
        self.pose_depth_prior: str = pose_coder.depth_prior
        self.pose_rois_per_image = pose_rois_per_image
        self.pose_gt_jitter = pose_gt_jitter
        self.pose_jitter_scale = float(pose_jitter_scale)
        self.pose_jitter_shift = float(pose_jitter_shift)
        self.pose_loss = pose_loss
        self.pose_point_weight = _check_non_negative(pose_point_weight, "pose_point_weight")
        self.pose_corner_weight = _check_non_negative(pose_corner_weight, "pose_corner_weight")
        self.pose_point_beta = _check_non_negative(pose_point_beta, "pose_point_beta")
        self.pose_corner_beta = _check_non_negative(pose_corner_beta, "pose_corner_beta")

    @classmethod
    def from_roi_heads(cls, roi_heads: RoIHeads, **pose_kwargs: Any) -> "PoseRoIHeads":
        """A :class:`PoseRoIHeads` that shares the box, mask and keypoint modules and the settings of
        an existing ``RoIHeads``, with the pose branch given by ``pose_kwargs`` (keyword arguments
        of :class:`PoseRoIHeads`). Detections are identical to ``roi_heads``' ones."""
        if not isinstance(roi_heads, RoIHeads):
            raise TypeError(f"roi_heads must be a torchvision RoIHeads, instead got {type(roi_heads).__name__}")
        return cls(
            roi_heads.box_roi_pool,
            roi_heads.box_head,
            roi_heads.box_predictor,
            roi_heads.proposal_matcher.high_threshold,
            roi_heads.proposal_matcher.low_threshold,
            roi_heads.fg_bg_sampler.batch_size_per_image,
            roi_heads.fg_bg_sampler.positive_fraction,
            roi_heads.box_coder.weights,
            roi_heads.score_thresh,
            roi_heads.nms_thresh,
            roi_heads.detections_per_img,
            roi_heads.mask_roi_pool,
            roi_heads.mask_head,
            roi_heads.mask_predictor,
            roi_heads.keypoint_roi_pool,
            roi_heads.keypoint_head,
            roi_heads.keypoint_predictor,
            **pose_kwargs,
        )

    @property
    def pose_coder(self) -> PoseCoder:
        """The :class:`~torchvision_pose.ops.PoseCoder` of the pose branch (``rotation_repr``,
        ``pose_parameterization``, ``pose_depth_prior``)."""
        return PoseCoder(self.rotation_repr, self.pose_parameterization, self.pose_depth_prior)

    def has_pose(self) -> bool:
        """Whether the pose branch is present (all three of its modules)."""
        if self.pose_roi_pool is None:
            return False
        if self.pose_head is None:
            return False
        if self.pose_predictor is None:
            return False
        return True

    def check_targets(self, targets: Optional[list[dict[str, Tensor]]]) -> None:
        # torchvision's checks plus the pose keys (presence only: values are checked at the model
        # boundary, see check_pose_targets).
        if targets is None:
            raise ValueError("targets should not be None")
        for t in targets:
            if "boxes" not in t:
                raise ValueError("Every element of targets should have a boxes key")
            if "labels" not in t:
                raise ValueError("Every element of targets should have a labels key")
            if self.has_mask():
                if "masks" not in t:
                    raise ValueError("Every element of targets should have a masks key")
            if self.has_pose():
                for key in ["rotations", "translations", "intrinsics"]:
                    if key not in t:
                        raise ValueError(f"Every element of targets should have a {key} key for the pose branch")

    def select_pose_samples(
        self,
        proposals: list[Tensor],
        labels: list[Tensor],
        matched_idxs: list[Tensor],
        targets: list[dict[str, Tensor]],
        image_shapes: list[tuple[int, int]],
    ) -> tuple[list[Tensor], list[Tensor]]:
        """The pose branch's training RoIs: positives, plus jittered ground truth, subsampled.

        Args:
            proposals, labels, matched_idxs: the box branch's sampled RoIs ``(R_i, 4)``, their
                labels ``(R_i,)`` and matched ground-truth indices ``(R_i,)``, per image.
            targets: per image, the targets (``boxes`` is used for the jittered copies).
            image_shapes: per image, ``(height, width)``.

        Returns:
            per image, the pose RoIs ``(P_i, 4)`` and their ground-truth indices ``(P_i,)``,
            ``P_i <= pose_rois_per_image``.
        """
        pose_proposals: list[Tensor] = []
        pose_matched_idxs: list[Tensor] = []
        for img_id in range(len(proposals)):
            pos = torch.where(labels[img_id] > 0)[0]
            boxes = proposals[img_id][pos]
            idxs = matched_idxs[img_id][pos]
            gt_boxes = targets[img_id]["boxes"].to(boxes.dtype)
            if self.pose_gt_jitter > 0 and gt_boxes.shape[0] > 0:
                jittered, jitter_idxs = jitter_boxes(
                    gt_boxes, self.pose_gt_jitter, self.pose_jitter_scale, self.pose_jitter_shift, image_shapes[img_id]
                )
                boxes = torch.cat([boxes, jittered], dim=0)
                idxs = torch.cat([idxs, jitter_idxs.to(idxs.dtype)], dim=0)
            if boxes.shape[0] > self.pose_rois_per_image:
                keep = torch.randperm(boxes.shape[0], device=boxes.device)[: self.pose_rois_per_image]
                boxes = boxes[keep]
                idxs = idxs[keep]
            pose_proposals.append(boxes)
            pose_matched_idxs.append(idxs)
        return pose_proposals, pose_matched_idxs

    # The decoder and the losses run on Kornia, which TorchScript cannot compile: they stay Python
    # calls in a scripted model (which then runs in Python but cannot be saved).
    @torch.jit.ignore
    def _pose_loss(
        self,
        rot_codes: Tensor,
        trans_codes: Tensor,
        pose_proposals: list[Tensor],
        pose_matched_idxs: list[Tensor],
        targets: list[dict[str, Tensor]],
    ) -> Tensor:
        return posercnn_loss(
            rot_codes,
            trans_codes,
            pose_proposals,
            [t["intrinsics"] for t in targets],
            [t["rotations"] for t in targets],
            [t["translations"] for t in targets],
            [t["labels"] for t in targets],
            pose_matched_idxs,
            self.objects,
            PoseCoder(self.rotation_repr, self.pose_parameterization, self.pose_depth_prior),
            loss=self.pose_loss,
            point_weight=self.pose_point_weight,
            corner_weight=self.pose_corner_weight,
            point_beta=self.pose_point_beta,
            corner_beta=self.pose_corner_beta,
            validate=False,
        )

    @torch.jit.ignore
    def _pose_inference(
        self,
        rot_codes: Tensor,
        trans_codes: Tensor,
        boxes: list[Tensor],
        labels: list[Tensor],
        intrinsics: list[Tensor],
    ) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        return posercnn_inference(
            rot_codes, trans_codes, boxes, labels, intrinsics, self.objects,
            PoseCoder(self.rotation_repr, self.pose_parameterization, self.pose_depth_prior), validate=False,
        )

    def forward(
        self,
        features: dict[str, Tensor],
        proposals: list[Tensor],
        image_shapes: list[tuple[int, int]],
        targets: Optional[list[dict[str, Tensor]]] = None,
    ) -> tuple[list[dict[str, Tensor]], dict[str, Tensor]]:
        """Box, mask, keypoint and pose branches (torchvision's ``RoIHeads.forward`` plus the pose branch).

        Args:
            features: FPN features by level name.
            proposals: per image, RPN proposals ``(R_i, 4)``.
            image_shapes: per image, ``(height, width)`` of the resized image.
            targets: per image, in training the ground truth (``boxes``, ``labels``, ``rotations``,
                ``translations``, ``intrinsics``, plus ``masks`` / ``keypoints`` for those branches);
                at inference, with a pose branch, at least ``intrinsics``.

        Returns:
            ``(result, losses)``: in training an empty list and the loss dict (``loss_pose``
            beside torchvision's), at inference one dict per image with ``boxes``, ``labels``,
            ``scores`` (+ ``masks``, ``keypoints``) and ``rotations``, ``quaternions``,
            ``translations``, and an empty loss dict.
        """
        if targets is not None and len(targets) != len(proposals):
            raise ValueError(f"targets must have one entry per image ({len(proposals)} proposal lists), instead got "
                             f"{len(targets)}")
        if self.training and targets is not None:
            for t in targets:
                floating_point_types = (torch.float, torch.double, torch.half)
                if t["boxes"].dtype not in floating_point_types:
                    raise TypeError(f"target boxes must be of float type, instead got {t['boxes'].dtype}")
                if not t["labels"].dtype == torch.int64:
                    raise TypeError(f"target labels must be of int64 type, instead got {t['labels'].dtype}")
                if self.has_keypoint():
                    if not t["keypoints"].dtype == torch.float32:
                        raise TypeError(f"target keypoints must be of float type, instead got {t['keypoints'].dtype}")

        if self.training:
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
        else:
            labels = None
            regression_targets = None
            matched_idxs = None

        box_features = self.box_roi_pool(features, proposals, image_shapes)
        box_features = self.box_head(box_features)
        class_logits, box_regression = self.box_predictor(box_features)

        result: list[dict[str, Tensor]] = []
        losses: dict[str, Tensor] = {}
        if self.training:
            if labels is None:
                raise ValueError("labels cannot be None")
            if regression_targets is None:
                raise ValueError("regression_targets cannot be None")
            loss_classifier, loss_box_reg = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
            losses = {"loss_classifier": loss_classifier, "loss_box_reg": loss_box_reg}
        else:
            boxes, scores, labels = self.postprocess_detections(class_logits, box_regression, proposals, image_shapes)
            num_images = len(boxes)
            for i in range(num_images):
                result.append({"boxes": boxes[i], "labels": labels[i], "scores": scores[i]})

        if self.mask_roi_pool is not None and self.mask_head is not None and self.mask_predictor is not None:
            mask_proposals = [p["boxes"] for p in result]
            if self.training:
                if matched_idxs is None or labels is None:
                    raise ValueError("if in training, matched_idxs should not be None")
                num_images = len(proposals)
                mask_proposals = []
                pos_matched_idxs: list[Tensor] = []
                for img_id in range(num_images):
                    pos = torch.where(labels[img_id] > 0)[0]
                    mask_proposals.append(proposals[img_id][pos])
                    pos_matched_idxs.append(matched_idxs[img_id][pos])
            else:
                pos_matched_idxs = []

            mask_features = self.mask_roi_pool(features, mask_proposals, image_shapes)
            mask_features = self.mask_head(mask_features)
            mask_logits = self.mask_predictor(mask_features)

            if self.training:
                if targets is None:
                    raise ValueError("targets cannot be None when training")
                gt_masks = [t["masks"] for t in targets]
                gt_labels = [t["labels"] for t in targets]
                losses["loss_mask"] = maskrcnn_loss(mask_logits, mask_proposals, gt_masks, gt_labels, pos_matched_idxs)
            else:
                labels_out = [r["labels"] for r in result]
                masks_probs = maskrcnn_inference(mask_logits, labels_out)
                for mask_prob, r in zip(masks_probs, result):
                    r["masks"] = mask_prob

        if (
            self.keypoint_roi_pool is not None
            and self.keypoint_head is not None
            and self.keypoint_predictor is not None
        ):
            keypoint_proposals = [p["boxes"] for p in result]
            if self.training:
                if matched_idxs is None or labels is None:
                    raise ValueError("if in training, matched_idxs should not be None")
                num_images = len(proposals)
                keypoint_proposals = []
                kp_matched_idxs: list[Tensor] = []
                for img_id in range(num_images):
                    pos = torch.where(labels[img_id] > 0)[0]
                    keypoint_proposals.append(proposals[img_id][pos])
                    kp_matched_idxs.append(matched_idxs[img_id][pos])
            else:
                kp_matched_idxs = []

            keypoint_features = self.keypoint_roi_pool(features, keypoint_proposals, image_shapes)
            keypoint_features = self.keypoint_head(keypoint_features)
            keypoint_logits = self.keypoint_predictor(keypoint_features)

            if self.training:
                if targets is None:
                    raise ValueError("targets cannot be None when training")
                gt_keypoints = [t["keypoints"] for t in targets]
                losses["loss_keypoint"] = keypointrcnn_loss(
                    keypoint_logits, keypoint_proposals, gt_keypoints, kp_matched_idxs
                )
            else:
                keypoints_probs, kp_scores = keypointrcnn_inference(keypoint_logits, keypoint_proposals)
                for keypoint_prob, kps, r in zip(keypoints_probs, kp_scores, result):
                    r["keypoints"] = keypoint_prob
                    r["keypoints_scores"] = kps

        if self.pose_roi_pool is not None and self.pose_head is not None and self.pose_predictor is not None:
            if targets is None:
                raise ValueError(
                    "the pose branch needs targets with 'intrinsics' (3, 3) per image, in training and at "
                    "inference, instead got targets=None"
                )
            for t in targets:
                if "intrinsics" not in t:
                    raise ValueError("Every element of targets should have an intrinsics key for the pose branch")
            if self.training:
                if matched_idxs is None or labels is None:
                    raise ValueError("if in training, matched_idxs should not be None")
                pose_proposals, pose_matched_idxs = self.select_pose_samples(
                    proposals, labels, matched_idxs, targets, image_shapes
                )
            else:
                pose_proposals = [r["boxes"] for r in result]
                pose_matched_idxs = []

            pose_features = self.pose_roi_pool(features, pose_proposals, image_shapes)
            pose_features = self.pose_head(pose_features)
            rot_codes, trans_codes = self.pose_predictor(pose_features)

            if self.training:
                losses["loss_pose"] = self._pose_loss(
                    rot_codes, trans_codes, pose_proposals, pose_matched_idxs, targets
                )
            else:
                rotations, quaternions, translations = self._pose_inference(
                    rot_codes,
                    trans_codes,
                    pose_proposals,
                    [r["labels"] for r in result],
                    [t["intrinsics"] for t in targets],
                )
                for R, q, tr, r in zip(rotations, quaternions, translations, result):
                    r["rotations"] = R
                    r["quaternions"] = q
                    r["translations"] = tr

        return result, losses
