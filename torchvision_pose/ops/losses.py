"""Pose losses on decoded poses: point matching, its symmetric variant, corner reprojection.

Every loss takes poses ``(R, t)`` (model -> camera, ``x_cam = R p + t``, metres; see
``docs/conventions.md``) as produced by :func:`~torchvision_pose.ops.decode_pose`, one per RoI, and
returns the mean over RoIs (``reduction="mean"``), the sum (``"sum"``) or the per-RoI losses
``(N,)`` (``"none"``). With no RoIs the mean and sum are an exact ``0`` that still backpropagates.
The argument order follows the BOP toolkit: prediction first, ground truth second, then the
object data.

The checks here are shape, dtype and option checks (no host-device sync, except for the range of
``num_symmetries``), so the losses run in the model's hot path unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import convert_points_from_homogeneous
from torch import Tensor

from torchvision_pose._checks import check_boxes, check_floating, check_intrinsics, check_shape
from torchvision_pose.ops.roi_camera import _box_centre_size, _check_like, _expand_intrinsics

__all__ = ["point_matching_loss", "symmetric_point_matching_loss", "corner_reprojection_loss"]

# Upper bound on the elements of one intermediate tensor of the nearest-point search and of the
# symmetry sweep (about 64 MiB in float32); larger problems are processed in chunks.
_CHUNK_ELEMENTS = 1 << 24

_REDUCTIONS = ("mean", "sum", "none")


# --------------------------------------------------------------------------------------------
# checks and helpers
# --------------------------------------------------------------------------------------------


def _check_pose_pair(R_pred: object, t_pred: object, R_gt: object, t_gt: object) -> int:
    R_pred = check_floating(check_shape(R_pred, ("N", 3, 3), "R_pred"), "R_pred")
    n = R_pred.shape[0]
    for value, shape, name in ((t_pred, (n, 3), "t_pred"), (R_gt, (n, 3, 3), "R_gt"), (t_gt, (n, 3), "t_gt")):
        check_floating(check_shape(value, shape, name), name)
        _check_like(value, R_pred, name, "R_pred")
    return n


def _check_points(points: object, n: int, reference: Tensor, name: str, num_points: int | str = "P") -> Tensor:
    points = check_floating(check_shape(points, (n, num_points, 3), name), name)
    _check_like(points, reference, name, "R_pred")
    if points.shape[1] == 0:
        raise ValueError(f"{name} must hold at least one point per RoI, instead got shape {tuple(points.shape)}")
    return points


def _check_options(beta: object, reduction: object) -> None:
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not beta >= 0:
        raise ValueError(f"beta must be a non-negative number, instead got {beta!r}")
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, instead got {reduction!r}")


def _transform(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """``R p + t`` for points ``(N, P, 3)`` and poses ``(N, 3, 3)``, ``(N, 3)``."""
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def _reduce(per_roi: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return per_roi
    if per_roi.numel() == 0:
        # An image without RoIs: an exact zero that is still part of the graph (torchvision's
        # ``sum() * 0``), so DDP sees every parameter take part in the backward pass.
        return per_roi.sum() * 0
    return per_roi.sum() if reduction == "sum" else per_roi.mean()


def _smooth_l1(a: Tensor, b: Tensor, beta: float) -> Tensor:
    """Element-wise smooth-L1 (Huber with slope 1); ``beta = 0`` is plain L1."""
    return F.smooth_l1_loss(a, b, reduction="none", beta=beta)


# --------------------------------------------------------------------------------------------
# losses
# --------------------------------------------------------------------------------------------


def point_matching_loss(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    beta: float = 0.01,
    reduction: str = "mean",
) -> Tensor:
    r"""Smooth-L1 between model points posed by the prediction and by the ground truth.

    .. math::
        L_n = \frac{1}{3P} \sum_{p, c} \mathrm{smooth\_L1}_\beta\big((R_{pred} p + t_{pred})_c
        - (R_{gt} p + t_{gt})_c\big)

    This is the paper's loss on transformed coordinates: one loss balances rotation and
    translation in metres.

    Args:
        R_pred, t_pred: predicted poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        R_gt, t_gt: ground-truth poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        points: model points per RoI ``(N, P, 3)``, metres, model frame.
        beta: smooth-L1 transition in metres (quadratic below, linear above).
        reduction: ``"mean"`` | ``"sum"`` over RoIs, or ``"none"`` for ``(N,)``.

    Returns:
        a scalar, or ``(N,)`` for ``reduction="none"``.

    Example:
        >>> R, t = torch.eye(3)[None], torch.zeros(1, 3)
        >>> points = torch.rand(1, 100, 3)
        >>> point_matching_loss(R, t + torch.tensor([[0.1, 0.0, 0.0]]), R, t, points)  # (0.1 - 0.005) / 3
        tensor(0.0317)
    """
    n = _check_pose_pair(R_pred, t_pred, R_gt, t_gt)
    points = _check_points(points, n, R_pred, "points")
    _check_options(beta, reduction)
    per_roi = _smooth_l1(_transform(R_pred, t_pred, points), _transform(R_gt, t_gt, points), beta)
    return _reduce(per_roi.mean(dim=(-1, -2)), reduction)


def _symmetric_discrete(
    x_pred: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, symmetries: Tensor, valid: Tensor, beta: float
) -> Tensor:
    """Minimum over symmetries ``k`` of the point-matching loss against ``T_gt S_k``; ``(N,)``."""
    n, num_sym = symmetries.shape[:2]
    if num_sym == 0:
        # Every row takes the nearest-point loss instead; keep the result in the graph.
        return x_pred.sum(dim=(-1, -2)) * 0
    # T_gt S_k = (R_gt S_R, R_gt S_t + t_gt): the symmetry acts in the model frame.
    R_k = R_gt.unsqueeze(1) @ symmetries[..., :3, :3]
    t_k = (R_gt.unsqueeze(1) @ symmetries[..., :3, 3:]).squeeze(-1) + t_gt.unsqueeze(1)
    # The minimum's gradient reaches its symmetry alone, so the sweep over k only chooses it: without
    # gradient and in chunks, it keeps O(N P) memory for backward instead of all N S P 3 posed points.
    with torch.no_grad():
        per_sym = []
        step = max(1, _CHUNK_ELEMENTS // max(1, n * points.shape[1] * 3))
        for start in range(0, num_sym, step):
            R_c, t_c = R_k[:, start : start + step], t_k[:, start : start + step]
            x_gt = points.unsqueeze(1) @ R_c.transpose(-1, -2) + t_c.unsqueeze(-2)  # (N, s, P, 3)
            per_sym.append(_smooth_l1(x_pred.unsqueeze(1).expand_as(x_gt), x_gt, beta).mean(dim=(-1, -2)))
        losses = torch.where(valid, torch.cat(per_sym, dim=1), torch.full_like(valid, float("inf"), dtype=x_pred.dtype))
        best_k = losses.argmin(dim=1)  # the first of tied symmetries
    rows = torch.arange(n, device=x_pred.device)
    x_best = _transform(R_k[rows, best_k], t_k[rows, best_k], points)
    best = _smooth_l1(x_pred, x_best, beta).mean(dim=(-1, -2))
    # Rows without a valid symmetry: the caller replaces them by the nearest-point loss.
    return torch.where(valid.any(dim=1), best, torch.zeros_like(best))


def _nearest_point(x_pred: Tensor, x_gt: Tensor, beta: float) -> Tensor:
    """Smooth-L1 from each gt-posed point to its nearest pred-posed point (ADD-S style); ``(N,)``."""
    n, num_points = x_gt.shape[:2]
    # The correspondence is a discrete choice: search it without gradient (and in chunks, since
    # the distance matrix is (N, P, P)), then differentiate the loss through the gathered points.
    with torch.no_grad():
        # cdist has no half-precision kernels on CPU, and float16 distances tie too easily.
        low = x_gt.dtype in (torch.float16, torch.bfloat16)
        query, target = (x_gt.float(), x_pred.float()) if low else (x_gt, x_pred)
        step = max(1, _CHUNK_ELEMENTS // max(1, n * x_pred.shape[1]))
        index = torch.cat(
            [torch.cdist(query[:, s : s + step], target).argmin(dim=-1) for s in range(0, num_points, step)],
            dim=1,
        )  # (N, P)
    nearest = torch.gather(x_pred, 1, index.unsqueeze(-1).expand(-1, -1, 3))
    return _smooth_l1(nearest, x_gt, beta).mean(dim=(-1, -2))


def symmetric_point_matching_loss(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    symmetries: Tensor | None = None,
    num_symmetries: Tensor | None = None,
    beta: float = 0.01,
    reduction: str = "mean",
) -> Tensor:
    r"""Point-matching loss that does not penalise the object's symmetries.

    * With ``symmetries`` ``S_k`` (model-frame rigid transforms, ``x -> S_R x + S_t``): the minimum
      over ``k`` of :func:`point_matching_loss` against the ground truth ``T_gt S_k``. Rows are
      padded to a common ``S``; ``num_symmetries[n]`` says how many leading entries of row ``n``
      are valid (pad with the identity). A continuous symmetry is listed as the turns it is
      sampled at (``ObjectSet`` does so, ``continuous_steps`` of them), so a spin between two
      samples keeps a small loss. A row with ``num_symmetries[n] = 0`` (no listed transforms) uses
      the nearest-point loss below, which no spin changes.
    * Without ``symmetries``: the nearest-point (ADD-S style) loss for every RoI, the smooth-L1
      from each gt-posed point to its nearest pred-posed point (nearest in Euclidean distance).

    The identity should be among the listed symmetries (as in BOP's lists) so that the exact
    pose gives zero loss.

    Args:
        R_pred, t_pred: predicted poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        R_gt, t_gt: ground-truth poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        points: model points per RoI ``(N, P, 3)``, metres, model frame.
        symmetries: ``(N, S, 4, 4)`` homogeneous model-frame transforms, translations in metres.
        num_symmetries: ``(N,)`` integer counts in ``[0, S]``; ``None`` means all ``S`` are valid.
        beta: smooth-L1 transition in metres.
        reduction: ``"mean"`` | ``"sum"`` over RoIs, or ``"none"`` for ``(N,)``.

    Returns:
        a scalar, or ``(N,)`` for ``reduction="none"``.

    Example:
        >>> c, s = 0.0, 1.0  # a quarter turn about the model z axis is a symmetry of a square
        >>> S = torch.eye(4).repeat(1, 2, 1, 1)
        >>> S[0, 1, :3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        >>> square = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]])
        >>> R_gt, t = torch.eye(3)[None], torch.zeros(1, 3)
        >>> symmetric_point_matching_loss(S[:, 1, :3, :3], t, R_gt, t, 0.1 * square, symmetries=S)
        tensor(0.)
    """
    n = _check_pose_pair(R_pred, t_pred, R_gt, t_gt)
    points = _check_points(points, n, R_pred, "points")
    _check_options(beta, reduction)
    x_pred = _transform(R_pred, t_pred, points)

    if symmetries is None:
        if num_symmetries is not None:
            raise ValueError("num_symmetries must be None when symmetries is None, instead got a tensor")
        return _reduce(_nearest_point(x_pred, _transform(R_gt, t_gt, points), beta), reduction)

    symmetries = check_floating(check_shape(symmetries, (n, "S", 4, 4), "symmetries"), "symmetries")
    _check_like(symmetries, R_pred, "symmetries", "R_pred")
    num_sym = symmetries.shape[1]
    if num_symmetries is None:
        counts = torch.full((n,), num_sym, dtype=torch.long, device=R_pred.device)
    else:
        counts = check_shape(num_symmetries, (n,), "num_symmetries")
        if counts.is_floating_point() or counts.is_complex() or counts.dtype == torch.bool:
            raise TypeError(f"num_symmetries must be of integer type, instead got {counts.dtype}")
        if counts.device != R_pred.device:
            raise TypeError(
                f"num_symmetries must be on the same device as R_pred ({R_pred.device}), instead got {counts.device}"
            )
        if counts.numel() and bool(((counts < 0) | (counts > num_sym)).any()):
            raise ValueError(
                f"num_symmetries must be in [0, S] = [0, {num_sym}], instead got values in "
                f"[{int(counts.min())}, {int(counts.max())}]"
            )
    if num_symmetries is None and num_sym == 0:
        raise ValueError("symmetries must hold at least one transform per RoI (S >= 1), instead got S = 0")
    valid = torch.arange(num_sym, device=R_pred.device) < counts.unsqueeze(1)  # (N, S)
    discrete = _symmetric_discrete(x_pred, R_gt, t_gt, points, symmetries, valid, beta)

    if num_symmetries is None:
        return _reduce(discrete, reduction)
    # Rows without listed symmetries fall back to the nearest-point loss; its (N, P, P) search,
    # the expensive part, runs on those rows only.
    continuous = torch.nonzero(counts == 0).squeeze(1)
    if continuous.numel() == 0:
        return _reduce(discrete, reduction)
    nearest = _nearest_point(
        x_pred[continuous], _transform(R_gt[continuous], t_gt[continuous], points[continuous]), beta
    )
    per_roi = discrete.index_put((continuous,), nearest)
    return _reduce(per_roi, reduction)


def corner_reprojection_loss(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    corners: Tensor,
    boxes: Tensor,
    K: Tensor,
    beta: float = 0.01,
    reduction: str = "mean",
    *,
    min_depth_m: float = 0.01,
    validate: bool = True,
) -> Tensor:
    r"""Smooth-L1 between the projected 3D-box corners of the prediction and of the ground truth.

    The 8 corners are posed, projected with ``K`` (OpenCV pixels) and the pixel differences are
    divided by the RoI width (``u``) and height (``v``), so ``beta`` is a fraction of the RoI size
    (the default ``0.01`` is 1 % of it). The loss is the mean over corners and both coordinates
    (the paper's Fig. 1).

    Args:
        R_pred, t_pred: predicted poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        R_gt, t_gt: ground-truth poses ``(N, 3, 3)``, ``(N, 3)`` metres.
        corners: the 3D bounding-box corners per RoI ``(N, 8, 3)``, metres, model frame.
        boxes: the RoIs ``(N, 4)``, ``(x1, y1, x2, y2)`` pixels, that normalize the differences.
        K: intrinsics ``(3, 3)`` shared by all RoIs, or ``(N, 3, 3)``.
        beta: smooth-L1 transition, in units of the RoI size.
        reduction: ``"mean"`` | ``"sum"`` over RoIs, or ``"none"`` for ``(N,)``.
        min_depth_m: floor on the depth of the posed corners before the perspective divide.
        validate: also check the values of ``boxes`` (positive width and height: they divide the
            differences) and ``K`` (a camera); ``False`` skips these host-device syncs for a hot
            path with known-good inputs (shapes and dtypes are checked either way).

    Returns:
        a scalar, or ``(N,)`` for ``reduction="none"``.

    Example:
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> corners = 0.05 * torch.tensor([[[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)]])
        >>> R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[295.0, 215.0, 345.0, 265.0]])
        >>> corner_reprojection_loss(R, t, R, t, corners, boxes, K)
        tensor(0.)
    """
    n = _check_pose_pair(R_pred, t_pred, R_gt, t_gt)
    corners = _check_points(corners, n, R_pred, "corners", num_points=8)
    boxes = check_floating(check_shape(boxes, (n, 4), "boxes"), "boxes")
    _check_like(boxes, R_pred, "boxes", "R_pred")
    K = check_floating(check_shape(K, ("*", 3, 3), "K"), "K")
    if K.dim() not in (2, 3) or (K.dim() == 3 and K.shape[0] != n):
        raise ValueError(f"K must have shape (3, 3) or ({n}, 3, 3), instead got {tuple(K.shape)}")
    _check_like(K, R_pred, "K", "R_pred")
    if validate:
        check_boxes(boxes, "boxes")
        check_intrinsics(K, "K")
    _check_options(beta, reduction)
    if isinstance(min_depth_m, bool) or not isinstance(min_depth_m, (int, float)) or not min_depth_m > 0:
        raise ValueError(f"min_depth_m must be a positive number, instead got {min_depth_m!r}")
    K = _expand_intrinsics(K, n).unsqueeze(1)  # (N, 1, 3, 3) against (N, 8, 3) points

    def project(R: Tensor, t: Tensor) -> Tensor:
        X = _transform(R, t, corners)
        # A predicted pose (early in training, or far off) can put corners at or behind the
        # camera, where the divide gives inf/NaN or mirrored pixels. Flooring the depth keeps the
        # loss and its gradient finite; the point-matching loss still pulls such poses back.
        X = torch.cat([X[..., :2], X[..., 2:].clamp(min=min_depth_m)], dim=-1)
        # K @ X then Kornia's homogeneous divide; kornia's project_points would ignore the skew.
        return convert_points_from_homogeneous((K @ X.unsqueeze(-1)).squeeze(-1))

    _, _, rw, rh = _box_centre_size(boxes)
    scale = torch.stack([rw, rh], dim=-1).unsqueeze(1)  # (N, 1, 2)
    diff = _smooth_l1(project(R_pred, t_pred) / scale, project(R_gt, t_gt) / scale, beta)
    return _reduce(diff.mean(dim=(-1, -2)), reduction)
