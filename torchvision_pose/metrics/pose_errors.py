"""Pose errors of ``N`` estimated poses against ``N`` ground-truth poses, one small function each.

Every function follows the BOP toolkit's argument order (``bop_toolkit_lib/pose_error.py``),
``f(R_est, t_est, R_gt, t_gt, points, ...)``, and is batched: row ``i`` of every input belongs to
instance ``i`` and the result is ``(N,)`` (``(N, T)`` for :func:`vsd`). Conventions are those of
``docs/conventions.md``: ``R`` maps model to camera (``R_m2c``, ``(N, 3, 3)``), ``t`` is the model
origin in the camera frame (``t_m2c``, ``(N, 3)``), a model point ``p`` is seen at ``R p + t``,
intrinsics ``K`` are in pixels with OpenCV's pixel centres.

Units are those of the inputs: lengths come out in the unit of ``t`` and ``points`` (metres in this
package; pass both in millimetres and the errors are in millimetres), angles in degrees, image
errors in pixels. A unit mix-up between ``points`` and ``t_gt`` (points in millimetres, translations
in metres, or the reverse) is detected from the object's size against its distance to the camera
and reported with a ``UserWarning``.

``points`` is ``(P, 3)`` (one object for all rows, the fast path) or ``(N, P, 3)`` (one point set
per row). ``K`` is ``(3, 3)`` or ``(N, 3, 3)``; ``symmetries`` is ``(S, 4, 4)`` or ``(N, S, 4, 4)``
model-frame transforms (identity included; padding with identities, as
:class:`~torchvision_pose.objects.ObjectSet` does, changes nothing).

Errors are computed in float64 and returned in the floating dtype of ``R_est``, on its device.
Empty batches (``N = 0``) give empty results. Inputs are checked at the boundary: rotations must
be rotations, every batched input must have ``N`` rows, everything must be finite.

Example:
    >>> R = torch.eye(3).expand(2, 3, 3)
    >>> t = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    >>> pts = torch.tensor([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    >>> add(R, t + torch.tensor([0.01, 0.0, 0.0]), R, t, pts)
    tensor([0.0100, 0.0100])
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from torchvision_pose._checks import (
    check_finite,
    check_floating,
    check_intrinsics,
    check_rotations,
    check_shape,
    check_symmetry_transforms,
    check_tensor,
    is_real_number,
)

__all__ = [
    "add",
    "adds",
    "add_or_adds",
    "rotation_error",
    "translation_error",
    "projection_error",
    "mssd",
    "mspd",
    "vsd",
]

# Rows are processed in chunks whose largest temporary holds about this many float64 scalars
# (16 MB). Measured on a shared 2-core CPU: 128 MB temporaries run several times slower (fresh large
# allocations page-fault), and much smaller chunks multiply torch's per-op threading overhead,
# which dominates when the cores are busy. 15k instances of 2.6k points never make a 1 GB tensor.
_CHUNK_ELEMENTS = 1 << 21

# An object seen by a camera is almost never larger than ten times its distance to it, nor smaller
# than a thousandth of it; outside that, ``points`` and ``t_gt`` almost surely use different units.
_SIZE_OVER_DEPTH_RANGE = (1e-3, 10.0)

_ADDS_METHODS = ("auto", "kdtree", "cdist")


# --------------------------------------------------------------------------------------- checks


def _check_vectors(t: object, name: str) -> Tensor:
    t = check_shape(t, ("N", 3), name)
    check_floating(t, name)
    return check_finite(t, name)


def _check_rows(value: Tensor, name: str, n: int, ref: str = "R_est") -> None:
    if value.shape[0] != n:
        raise ValueError(f"{name} must have N = {n} rows (as {ref}), instead got {value.shape[0]}")


def _check_device(value: Tensor, name: str, device: torch.device, ref: str = "R_est") -> None:
    if value.device != device:
        raise ValueError(f"{name} must be on the device of {ref} ({device}), instead got {value.device}")


def _check_poses(R_est: object, t_est: object, R_gt: object, t_gt: object) -> int:
    R_est = check_rotations(R_est, "R_est")
    n = R_est.shape[0]
    for name, value in (("t_est", t_est), ("R_gt", R_gt), ("t_gt", t_gt)):
        if name.startswith("R"):
            check_rotations(value, name)
        else:
            _check_vectors(value, name)
        _check_rows(value, name, n)
        _check_device(value, name, R_est.device)
    return n


def _check_points(points: object, n: int, device: torch.device) -> Tensor:
    points = check_tensor(points, "points")
    if points.dim() == 2:
        check_shape(points, ("P", 3), "points")
    elif points.dim() == 3:
        check_shape(points, ("N", "P", 3), "points")
        _check_rows(points, "points", n)
    else:
        raise ValueError(f"points must have shape (P, 3) or (N, P, 3), instead got {tuple(points.shape)}")
    check_floating(points, "points")
    check_finite(points, "points")
    if points.shape[-2] == 0:
        raise ValueError(f"points must hold at least one point, instead got shape {tuple(points.shape)}")
    _check_device(points, "points", device)
    return points


def _check_K(K: object, n: int, device: torch.device, ref: str = "R_est") -> Tensor:
    K = check_intrinsics(K, "K")
    if K.dim() == 3:
        _check_rows(K, "K", n, ref)
    _check_device(K, "K", device, ref)
    return K


def _check_symmetries(symmetries: object | None, n: int, device: torch.device) -> Tensor:
    if symmetries is None:
        return torch.eye(4, dtype=torch.float64, device=device).unsqueeze(0)
    symmetries = check_tensor(symmetries, "symmetries")
    if symmetries.dim() == 3:
        check_shape(symmetries, ("S", 4, 4), "symmetries")
    elif symmetries.dim() == 4:
        check_shape(symmetries, ("N", "S", 4, 4), "symmetries")
        _check_rows(symmetries, "symmetries", n)
    else:
        raise ValueError(f"symmetries must have shape (S, 4, 4) or (N, S, 4, 4), instead got {tuple(symmetries.shape)}")
    check_floating(symmetries, "symmetries")
    check_finite(symmetries, "symmetries")
    _check_device(symmetries, "symmetries", device)
    return check_symmetry_transforms(symmetries, "symmetries")


def _warn_on_unit_mixup(points: Tensor, t_gt: Tensor) -> None:
    # The object's size is bounded by its bounding-box diagonal (between 1 and sqrt(3) times the
    # diameter), which is cheap; its distance to the camera is the median of |t_gt|.
    if t_gt.shape[0] == 0:
        return
    flat = points.reshape(-1, 3)
    size = float((flat.amax(dim=0) - flat.amin(dim=0)).norm())
    depth = float(t_gt.double().norm(dim=-1).median())
    _warn_on_size_over_depth(size, depth, "points")


def _warn_on_size_over_depth(size: float, depth: float, what: str) -> bool:
    """Warn (``UserWarning``) when an object of ``size`` at ``depth`` suggests mixed length units.

    Used by the pose errors and the evaluator; ``size`` is the object's diameter or its bounding-box
    diagonal, ``depth`` the typical distance of its ground-truth poses to the camera, both in the
    units the caller was given. Returns whether it warned.

    Example:
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as w:
        ...     warnings.simplefilter("always")
        ...     _warn_on_size_over_depth(150.0, 0.9, "points")  # a 150 mm can 0.9 m away
        True
    """
    if depth <= 0 or size <= 0 or not math.isfinite(size / depth):
        return False
    ratio = size / depth
    lo, hi = _SIZE_OVER_DEPTH_RANGE
    if ratio > hi:
        hint = f"{what} look like millimetres while the translations look like metres"
    elif ratio < lo:
        hint = f"{what} look like metres while the translations look like millimetres"
    else:
        return False
    warnings.warn(
        f"the object spans {size:.4g} (in the unit of {what}) and its ground-truth poses are "
        f"{depth:.4g} from the camera (in the unit of the translations), a ratio of {ratio:.3g}: {hint}. "
        f"Pass {what} and translations in the same unit (metres in torchvision_pose).",
        UserWarning,
        stacklevel=3,
    )
    return True


# -------------------------------------------------------------------------------------- helpers


def _f64(x: Tensor) -> Tensor:
    return x.to(torch.float64)


def _out(x: Tensor, like: Tensor) -> Tensor:
    return x.to(like.dtype)


def _chunk_rows(n: int, per_row: int) -> int:
    return max(1, min(n, _CHUNK_ELEMENTS // max(per_row, 1)))


def _points_of(points: Tensor, lo: int, hi: int) -> Tensor:
    # (P, 3) broadcasts over the rows of a chunk; (N, P, 3) is sliced.
    return points if points.dim() == 2 else points[lo:hi]


def _transform(R: Tensor, t: Tensor, pts: Tensor) -> Tensor:
    """``R p + t`` for every point, in the column layout ``(..., 3, P)``.

    ``R`` is ``(*B, 3, 3)`` and ``t`` ``(*B, 3)``; ``pts`` is ``(P, 3)`` (shared) or ``(*B', P, 3)``
    broadcasting against ``B``. The shared case is one ``(B*3, 3) @ (3, P)`` product: torch's
    batched float64 products with 3-wide operands are tens of times slower on the CPU.
    """
    if pts.dim() == 2:
        x = (R.reshape(-1, 3) @ pts.T).reshape(*R.shape[:-2], 3, pts.shape[0])
    else:
        x = R @ pts.transpose(-1, -2)
    return x + t.unsqueeze(-1)


def _norm_cols(x: Tensor) -> Tensor:
    # |x| over the coordinate axis of the column layout (..., 3, P) -> (..., P); the row form is
    # much faster than vector_norm over a strided dimension.
    return torch.sqrt(x[..., 0, :] * x[..., 0, :] + x[..., 1, :] * x[..., 1, :] + x[..., 2, :] * x[..., 2, :])


def _project(K: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    # Camera-frame points (c, ..., 3, P) -> pixel coordinates u, v, each (c, ..., P). K is (3, 3)
    # or (c, 3, 3), upper triangular with last row (0, 0, 1) (checked at the boundary).
    if K.dim() == 3:
        K = K.reshape(K.shape[0], *([1] * (x.dim() - 3)), 3, 3)
    fx, s, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]
    fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
    X, Y, Z = x[..., 0, :], x[..., 1, :], x[..., 2, :]
    # A point on or behind the camera plane (z <= 0) has no image: NaN, which
    # _infinite_where_undefined turns into an infinite error. The plain divide (BOP's project_pts)
    # would mirror a point behind the camera back into the image, next to where it belongs.
    inv_z = torch.where(Z > 0, 1.0 / Z, torch.full_like(Z, math.nan))
    return (fx * X + s * Y) * inv_z + cx, (fy * Y) * inv_z + cy


def _infinite_where_undefined(e: Tensor) -> Tensor:
    # A pose with a point on or behind the camera plane: the estimate is as wrong as can be.
    return torch.nan_to_num(e, nan=math.inf)


# ------------------------------------------------------------------------------- point distances


def add(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor) -> Tensor:
    r"""ADD: mean distance between corresponding model points in the two poses.

    ``ADD = mean_p || (R_est p + t_est) - (R_gt p + t_gt) ||`` (Hinterstoisser et al., ACCV 2012;
    BOP's ``add``, YCB-Video toolbox's ``add``).

    Args:
        R_est, t_est: estimated poses, ``(N, 3, 3)`` and ``(N, 3)``.
        R_gt, t_gt: ground-truth poses, ``(N, 3, 3)`` and ``(N, 3)``.
        points: model points ``(P, 3)`` or ``(N, P, 3)``, in the unit of ``t``.

    Returns:
        ``(N,)`` errors in the unit of ``t`` and ``points``.

    Example:
        >>> R = torch.eye(3)[None]
        >>> pts = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
        >>> add(R, torch.tensor([[0.0, 0.0, 1.02]]), R, torch.tensor([[0.0, 0.0, 1.0]]), pts)
        tensor([0.0200])
    """
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    _warn_on_unit_mixup(points, t_gt)
    return _out(_add(_f64(R_est), _f64(t_est), _f64(R_gt), _f64(t_gt), _f64(points)), R_est)


def _add(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor) -> Tensor:
    # (R_e p + t_e) - (R_g p + t_g) = (R_e - R_g) p + (t_e - t_g): one product, and exactly zero
    # for identical poses.
    n = R_est.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    step = _chunk_rows(n, points.shape[-2] * 3)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        diff = _transform(R_est[lo:hi] - R_gt[lo:hi], t_est[lo:hi] - t_gt[lo:hi], _points_of(points, lo, hi))
        out[lo:hi] = _norm_cols(diff).mean(dim=-1)
    return out


def adds(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, *, method: str = "auto") -> Tensor:
    r"""ADD-S (ADI): mean distance from each ground-truth-posed point to the nearest estimated-posed point.

    ``ADD-S = mean_{p in M} min_{q in M} || (R_gt p + t_gt) - (R_est q + t_est) ||``
    (Hinterstoisser et al., ACCV 2012; BOP's ``adi``; the YCB-Video toolbox's ``adi``, which queries
    a KD-tree of the estimated points with the ground-truth points, as here).

    The distance is invariant to a rigid motion of both point sets, so the ground-truth points are
    moved into the estimate's model frame, ``q' = R_est^T (R_gt p + t_gt - t_est)``, and searched
    among the untransformed model points: with a shared ``(P, 3)`` point set, one search structure
    serves all ``N`` rows. The motion is exact for an orthonormal ``R_est``; a matrix with rounding
    drift ``eps`` (``check_rotations`` accepts ``1e-3``) may pick a point whose distance is larger than
    the nearest one's by about ``eps`` times the object's size (the distance itself is then computed
    in the camera frame).

    Args:
        R_est, t_est: estimated poses, ``(N, 3, 3)`` and ``(N, 3)``.
        R_gt, t_gt: ground-truth poses, ``(N, 3, 3)`` and ``(N, 3)``.
        points: model points ``(P, 3)`` or ``(N, P, 3)``, in the unit of ``t``.
        method: nearest-neighbour search: ``"kdtree"`` (SciPy ``cKDTree`` on the CPU, all cores),
            ``"cdist"`` (chunked ``torch.cdist`` + ``min``, on the inputs' device) or ``"auto"``
            (``"kdtree"`` for CPU tensors, ``"cdist"`` otherwise; see ``benchmarks/metrics_speed.py``).
            Both are exact.

    Returns:
        ``(N,)`` errors in the unit of ``t`` and ``points``; ``adds <= add`` always.

    Example:
        >>> R = torch.eye(3)[None]
        >>> flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))[None]  # half turn about z
        >>> ring = torch.tensor([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
        >>> t = torch.tensor([[0.0, 0.0, 1.0]])
        >>> adds(flip, t, R, t, ring), add(flip, t, R, t, ring)
        (tensor([0.]), tensor([0.1000]))
    """
    if method not in _ADDS_METHODS:
        raise ValueError(f"method must be one of {_ADDS_METHODS}, instead got {method!r}")
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    _warn_on_unit_mixup(points, t_gt)
    return _out(_adds(_f64(R_est), _f64(t_est), _f64(R_gt), _f64(t_gt), _f64(points), method), R_est)


def _adds(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, method: str) -> Tensor:
    if method == "auto":
        method = "kdtree" if R_est.device.type == "cpu" else "cdist"
    fn = _adds_kdtree if method == "kdtree" else _adds_cdist
    return fn(R_est, t_est, R_gt, t_gt, points)


def _queries_in_estimate_frame(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, pts: Tensor) -> Tensor:
    # R_est^T (R_gt p + t_gt - t_est) as (c, P, 3) rows, the layout the search structures take.
    R_rel = R_est.transpose(-1, -2) @ R_gt
    t_rel = (R_est.transpose(-1, -2) @ (t_gt - t_est).unsqueeze(-1)).squeeze(-1)
    return _transform(R_rel, t_rel, pts).transpose(-1, -2)


def _query_workers(queries: Tensor) -> int:
    # All cores for large batches; one thread for small ones, where starting threads costs more
    # than it saves.
    return -1 if queries.numel() >= 3 * 200_000 else 1


def _shared_points(points: Tensor) -> Tensor | None:
    # (P, 3), or an (N, P, 3) view made by ``expand`` (stride 0 over rows): one point set.
    if points.dim() == 2:
        return points
    if points.shape[0] == 0:  # no rows: nothing to search (the per-row path returns the empty result)
        return None
    if points.shape[0] == 1 or points.stride(0) == 0:
        return points[0]
    return None


def _camera_frame_distances(
    R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, pts: Tensor, nearest: Tensor
) -> Tensor:
    # The search runs in the estimate's model frame, which is exact only for exactly orthonormal
    # R_est; stored rotations drift by ~1e-5 (the YCB-Video .mat files do). So the distance to the
    # nearest point found there is recomputed in the camera frame, as the toolbox computes it:
    # identical poses give exactly 0, and the result equals a camera-frame search up to near-ties
    # (two points within ~1e-5 relative of each other), where the two agree anyway.
    posed_gt = _transform(R_gt, t_gt, pts)  # (c, 3, P)
    posed_est = _transform(R_est, t_est, pts)
    matched = torch.gather(posed_est, 2, nearest.unsqueeze(1).expand(-1, 3, -1))
    return _norm_cols(posed_gt - matched).mean(dim=-1)


def _adds_kdtree(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor) -> Tensor:
    from scipy.spatial import cKDTree

    n = R_est.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    shared = _shared_points(points)
    if shared is not None:
        tree = cKDTree(shared.cpu().numpy())
        P = shared.shape[0]
        step = _chunk_rows(n, P * 3)
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            Re, te, Rg, tg = R_est[lo:hi], t_est[lo:hi], R_gt[lo:hi], t_gt[lo:hi]
            q = _queries_in_estimate_frame(Re, te, Rg, tg, shared)
            _, idx = tree.query(q.reshape(-1, 3).cpu().numpy(), k=1, workers=_query_workers(q))
            nearest = torch.from_numpy(idx.reshape(hi - lo, P)).to(R_est.device)
            out[lo:hi] = _camera_frame_distances(Re, te, Rg, tg, shared, nearest)
    else:
        for i in range(n):
            Re, te, Rg, tg, pts = (
                R_est[i : i + 1],
                t_est[i : i + 1],
                R_gt[i : i + 1],
                t_gt[i : i + 1],
                points[i : i + 1],
            )
            q = _queries_in_estimate_frame(Re, te, Rg, tg, pts)
            _, idx = cKDTree(pts[0].cpu().numpy()).query(q[0].cpu().numpy(), k=1)
            nearest = torch.from_numpy(np.asarray(idx).reshape(1, -1)).to(R_est.device)
            out[i : i + 1] = _camera_frame_distances(Re, te, Rg, tg, pts, nearest)
    return out


def _adds_cdist(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor) -> Tensor:
    n = R_est.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    P = points.shape[-2]
    step = _chunk_rows(n, P * P)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        Re, te, Rg, tg = R_est[lo:hi], t_est[lo:hi], R_gt[lo:hi], t_gt[lo:hi]
        pts = _points_of(points, lo, hi)
        q = _queries_in_estimate_frame(Re, te, Rg, tg, pts)
        ref = pts.expand(hi - lo, P, 3) if pts.dim() == 2 else pts
        # cdist's fast matrix-product form (sqrt(|q|^2 + |p|^2 - 2 q.p), ~1e-10 off near 0) only
        # picks the nearest point; the distance is recomputed exactly.
        nearest = torch.cdist(q, ref).argmin(dim=-1)
        out[lo:hi] = _camera_frame_distances(Re, te, Rg, tg, pts, nearest)
    return out


def _nearest_by_cdist(q: Tensor, points: Tensor) -> Tensor:
    """Index of the nearest of the ``(P, 3)`` ``points`` for each of the ``(c, P, 3)`` queries, in
    chunks whose ``(rows, P, P)`` distance matrix fits the chunk budget (a chunk sized for ``P * 3``
    values per row would be ``P / 3`` times larger: 15 GB at YCB-Video's 2,620 points)."""
    c, P = q.shape[0], points.shape[0]
    step = _chunk_rows(c, P * P)
    return torch.cat([torch.cdist(q[a : a + step], points.expand(min(step, c - a), P, 3)).argmin(dim=-1)
                      for a in range(0, c, step)])


def add_or_adds(
    R_est: Tensor,
    t_est: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    symmetric: Tensor | bool,
    *,
    method: str = "auto",
) -> Tensor:
    r"""ADD(-S): :func:`adds` for rows whose object is flagged symmetric, :func:`add` for the others.

    This is the "ADD(-S)" of the LINEMOD protocol (Hinterstoisser et al., ACCV 2012) and of most
    YCB-Video tables after PoseCNN; the flag normally comes from ``ObjectSet.symmetric``.

    Args:
        R_est, t_est, R_gt, t_gt, points: as in :func:`add`.
        symmetric: ``(N,)`` bool (one flag per row) or a single ``bool``.
        method: as in :func:`adds`.

    Returns:
        ``(N,)`` errors in the unit of ``t`` and ``points``.

    Example:
        >>> R = torch.eye(3).expand(2, 3, 3)
        >>> flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0])).expand(2, 3, 3)
        >>> ring = torch.tensor([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
        >>> t = torch.tensor([[0.0, 0.0, 1.0]]).expand(2, 3)
        >>> add_or_adds(flip, t, R, t, ring, torch.tensor([True, False]))
        tensor([0.0000, 0.1000])
    """
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    if isinstance(symmetric, bool):
        symmetric = torch.full((n,), symmetric, dtype=torch.bool, device=R_est.device)
    symmetric = check_shape(symmetric, ("N",), "symmetric")
    if symmetric.dtype != torch.bool:
        raise TypeError(f"symmetric must be of type torch.bool, instead got {symmetric.dtype}")
    _check_rows(symmetric, "symmetric", n)
    _warn_on_unit_mixup(points, t_gt)
    if method not in _ADDS_METHODS:
        raise ValueError(f"method must be one of {_ADDS_METHODS}, instead got {method!r}")
    sym = symmetric.to(R_est.device)
    Re, te, Rg, tg, pts = map(_f64, (R_est, t_est, R_gt, t_gt, points))
    out = _add(Re, te, Rg, tg, pts)
    if bool(sym.any()):
        idx = torch.nonzero(sym).squeeze(1)
        out[idx] = _adds(Re[idx], te[idx], Rg[idx], tg[idx], pts if pts.dim() == 2 else pts[idx], method)
    return _out(out, R_est)


# ---------------------------------------------------------------------------- rotation, translation


def rotation_error(R_est: Tensor, R_gt: Tensor, symmetries: Tensor | None = None) -> Tensor:
    r"""Angle of the relative rotation ``R_est R_gt^-1``, in degrees; with ``symmetries``, the
    smallest such angle over the object's symmetries.

    ``e = arccos(clip((tr(R_est R_gt^-1) - 1) / 2, -1, 1)) * 180 / pi`` (BOP's ``re``, the YCB-Video
    toolbox's ``re``). The inverse, not the transpose: the two differ for matrices that are rotations
    only up to rounding (``check_rotations`` accepts a drift of ``1e-3``; YCB-Video's stored poses
    drift by ``1e-5``), and with the inverse a matrix is 0 degrees from itself. The clipping absorbs
    rounding just outside ``[-1, 1]``. Like every ``arccos``
    form it resolves angles near 0 only to about ``1e-6`` degrees in float64 (about 0.03 degrees
    for float32 inputs, which are promoted to float64 first).

    With ``symmetries``, ``e = min_{S in symmetries} re(R_est, R_gt S_R)``: a rotation that the
    object's shape cannot tell from the ground truth counts as none (as :func:`mssd` treats the
    surface). Only the rotation part ``S_R`` of each transform is used. A continuous symmetry
    sampled in ``n`` steps about its axis leaves up to ``180 / n`` degrees about that axis.

    Args:
        R_est: ``(N, 3, 3)`` estimated rotations.
        R_gt: ``(N, 3, 3)`` ground-truth rotations.
        symmetries: ``(S, 4, 4)`` or ``(N, S, 4, 4)`` model-frame symmetry transforms, the identity
            among them; ``None`` (the default) means the identity only, the plain angle.

    Returns:
        ``(N,)`` angles in degrees, in ``[0, 180]``.

    Example:
        >>> c, s = 0.5 ** 0.5, 0.5 ** 0.5
        >>> Rz = torch.tensor([[[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]])  # 45 deg about z
        >>> rotation_error(Rz, torch.eye(3)[None])
        tensor([45.])
        >>> quarter_turns = torch.eye(4).repeat(4, 1, 1)  # the symmetries of a square prism about z
        >>> for k in range(4):
        ...     quarter_turns[k, :2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]]).matrix_power(k)
        >>> rotation_error(Rz @ Rz @ Rz, torch.eye(3)[None], quarter_turns).round(decimals=3)  # 135 - 90
        tensor([45.])
    """
    R_est = check_rotations(R_est, "R_est")
    R_gt = check_rotations(R_gt, "R_gt")
    n = R_est.shape[0]
    _check_rows(R_gt, "R_gt", n)
    _check_device(R_gt, "R_gt", R_est.device)
    if symmetries is None:
        return _out(_rotation_error(_f64(R_est), _f64(R_gt)), R_est)
    symmetries = _f64(_check_symmetries(symmetries, n, R_est.device))
    return _out(_rotation_error_sym(_f64(R_est), _f64(R_gt), symmetries), R_est)


def _cos_of_relative(R_a: Tensor, R_b: Tensor) -> Tensor:
    # cos of the angle of R_a R_b^-1: the inverse, as BOP's and the YCB-Video toolbox's re, not the
    # transpose, so that a matrix stored with rounding drift (|R^T R - I| ~ 1e-5) is 0 degrees from
    # itself (the transpose gives sqrt(6 eps) rad, ~0.3 degrees). In closed form: R_b^-1 is the
    # cofactor matrix C (rows: cross products of R_b's rows) transposed over det R_b, so
    # tr(R_a R_b^-1) = sum(R_a * C) / det R_b.
    r0, r1, r2 = R_b[..., 0, :], R_b[..., 1, :], R_b[..., 2, :]
    C = torch.stack(
        (torch.linalg.cross(r1, r2, dim=-1), torch.linalg.cross(r2, r0, dim=-1), torch.linalg.cross(r0, r1, dim=-1)),
        dim=-2,
    )
    det = (r0 * C[..., 0, :]).sum(dim=-1)
    return 0.5 * ((R_a * C).sum(dim=(-1, -2)) / det - 1.0)


def _degrees_of_cos(cos: Tensor) -> Tensor:
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def _rotation_error(R_est: Tensor, R_gt: Tensor) -> Tensor:
    return _degrees_of_cos(_cos_of_relative(R_est, R_gt))


def _rotation_error_sym(R_est: Tensor, R_gt: Tensor, symmetries: Tensor) -> Tensor:
    # The ground truth composed with every symmetry, per chunk; the nearest one counts. The arccos
    # is monotone, so the largest cosine gives the smallest angle.
    n = R_est.shape[0]
    cos = torch.empty(n, dtype=torch.float64, device=R_est.device)
    step = _chunk_rows(n, symmetries.shape[-3] * 9)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        R_sym = _symmetric_rotations(R_gt, symmetries, lo, hi)
        cos[lo:hi] = _cos_of_relative(R_est[lo:hi].unsqueeze(1), R_sym).amax(dim=1)
    return _degrees_of_cos(cos)


def translation_error(t_est: Tensor, t_gt: Tensor) -> Tensor:
    r"""Euclidean distance between the translations, ``|| t_est - t_gt ||`` (BOP's ``te``).

    Args:
        t_est: ``(N, 3)`` estimated translations.
        t_gt: ``(N, 3)`` ground-truth translations.

    Returns:
        ``(N,)`` distances in the unit of ``t``.

    Example:
        >>> translation_error(torch.tensor([[0.03, 0.04, 1.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
        tensor([0.0500])
    """
    t_est = _check_vectors(t_est, "t_est")
    t_gt = _check_vectors(t_gt, "t_gt")
    _check_rows(t_gt, "t_gt", t_est.shape[0], "t_est")
    _check_device(t_gt, "t_gt", t_est.device, "t_est")
    return _out((_f64(t_est) - _f64(t_gt)).norm(dim=-1), t_est)


# ----------------------------------------------------------------------------------- image errors


def projection_error(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, K: Tensor) -> Tensor:
    r"""Mean 2D distance between the projections of corresponding model points, in pixels.

    ``e = mean_p || pi(K (R_est p + t_est)) - pi(K (R_gt p + t_gt)) ||`` with ``pi(x) = x[:2] / x[2]``
    (Brachmann et al., CVPR 2016; BOP's ``proj``). BOP orders this as ``proj(R_e, t_e, R_g, t_g, K,
    pts)``; here ``points`` keeps the fifth place of every point-based error and ``K`` follows.
    A pose (estimate or ground truth) that puts a model point on or behind the camera plane
    (``z <= 0``) gets an infinite error: such a point has no image (BOP's plain perspective divide
    would mirror it back into the image).

    Args:
        R_est, t_est, R_gt, t_gt: poses as in :func:`add`.
        points: model points ``(P, 3)`` or ``(N, P, 3)``, in the unit of ``t``.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics in pixels.

    Returns:
        ``(N,)`` errors in pixels.

    Example:
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> R, pts = torch.eye(3)[None], torch.zeros(1, 3)
        >>> projection_error(R, torch.tensor([[0.01, 0.0, 1.0]]), R, torch.tensor([[0.0, 0.0, 1.0]]), pts, K)
        tensor([5.])
    """
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    K = _f64(_check_K(K, n, R_est.device))
    _warn_on_unit_mixup(points, t_gt)
    out = _projection_error(*map(_f64, (R_est, t_est, R_gt, t_gt, points)), K)
    return _out(out, R_est)


def _projection_error(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, K: Tensor) -> Tensor:
    n = R_est.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    step = _chunk_rows(n, points.shape[-2] * 3)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        pts = _points_of(points, lo, hi)
        Kc = K if K.dim() == 2 else K[lo:hi]
        u_e, v_e = _project(Kc, _transform(R_est[lo:hi], t_est[lo:hi], pts))
        u_g, v_g = _project(Kc, _transform(R_gt[lo:hi], t_gt[lo:hi], pts))
        out[lo:hi] = torch.hypot(u_e - u_g, v_e - v_g).mean(dim=-1)
    return _infinite_where_undefined(out)


# ------------------------------------------------------------------------ BOP's symmetry-aware errors


def _symmetries_of(symmetries: Tensor, lo: int, hi: int) -> Tensor:
    # Rows lo:hi of per-instance symmetries (N, S, 4, 4); shared ones (S, 4, 4) as they are.
    return symmetries if symmetries.dim() == 3 else symmetries[lo:hi]


def _symmetric_rotations(R_gt: Tensor, symmetries: Tensor, lo: int, hi: int) -> Tensor:
    # Ground-truth rotations composed with each symmetry, R_gt S_R, (c, S, 3, 3).
    return R_gt[lo:hi].unsqueeze(1) @ _symmetries_of(symmetries, lo, hi)[..., :3, :3]


def _symmetric_gt(R_gt: Tensor, t_gt: Tensor, symmetries: Tensor, lo: int, hi: int) -> tuple[Tensor, Tensor]:
    # Ground-truth poses composed with each symmetry: R_gt S_R and R_gt S_t + t_gt, (c, S, ...).
    S = _symmetries_of(symmetries, lo, hi)
    R_sym = _symmetric_rotations(R_gt, symmetries, lo, hi)
    t_sym = (R_gt[lo:hi].unsqueeze(1) @ S[..., :3, 3:]).squeeze(-1) + t_gt[lo:hi].unsqueeze(1)
    return R_sym, t_sym


def _extreme_points(points: Tensor) -> Tensor:
    # The maximum over points of |A p + b| (a convex function of p) is attained at a vertex of their
    # convex hull, so MSSD needs only those: exact, and ~10x fewer points for scanned models.
    if points.dim() != 2 or points.shape[0] <= 64:
        return points
    try:
        from scipy.spatial import ConvexHull

        vertices = ConvexHull(points.detach().cpu().numpy()).vertices
    except Exception:  # flat or degenerate point sets have no 3D hull: use them all
        return points
    return points[torch.as_tensor(np.sort(vertices), device=points.device)]


def mssd(
    R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, symmetries: Tensor | None = None
) -> Tensor:
    r"""MSSD: maximum surface distance, minimised over the object's symmetries (BOP 2019).

    ``MSSD = min_{S in symmetries} max_p || (R_est p + t_est) - (R_gt S)(p) ||`` where ``(R_gt S)``
    is the ground-truth pose composed with the model-frame symmetry ``S``
    (``R_gt S_R``, ``R_gt S_t + t_gt``), as BOP's ``mssd``.

    Args:
        R_est, t_est, R_gt, t_gt: poses as in :func:`add`.
        points: model points ``(P, 3)`` or ``(N, P, 3)``, in the unit of ``t``.
        symmetries: ``(S, 4, 4)`` or ``(N, S, 4, 4)`` model-frame symmetry transforms (translations
            in the unit of ``t``), the identity among them; ``None`` means the identity only.

    Returns:
        ``(N,)`` errors in the unit of ``t``. BOP thresholds them at 0.05..0.5 of the diameter.

    Example:
        >>> R = torch.eye(3)[None]
        >>> pts = torch.tensor([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
        >>> half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))
        >>> syms = torch.stack([torch.eye(4), half_turn])
        >>> t = torch.tensor([[0.0, 0.0, 1.0]])
        >>> mssd(half_turn[None, :3, :3], t, R, t, pts), mssd(half_turn[None, :3, :3], t, R, t, pts, syms)
        (tensor([0.1000]), tensor([0.]))
    """
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    symmetries = _f64(_check_symmetries(symmetries, n, R_est.device))
    _warn_on_unit_mixup(points, t_gt)
    out = _mssd(*map(_f64, (R_est, t_est, R_gt, t_gt, points)), symmetries)
    return _out(out, R_est)


def _mssd(R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, symmetries: Tensor) -> Tensor:
    n = R_est.shape[0]
    points = _extreme_points(points)
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    S, P = symmetries.shape[-3], points.shape[-2]
    step = _chunk_rows(n, S * P * 3)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        R_sym, t_sym = _symmetric_gt(R_gt, t_gt, symmetries, lo, hi)
        # (R_e p + t_e) - (R_s p + t_s) = (R_e - R_s) p + (t_e - t_s), for all symmetries at once.
        A = R_est[lo:hi].unsqueeze(1) - R_sym
        b = t_est[lo:hi].unsqueeze(1) - t_sym
        pts = _points_of(points, lo, hi)
        pts = pts if pts.dim() == 2 else pts.unsqueeze(1)
        diff = _transform(A, b, pts)  # (c, S, 3, P)
        out[lo:hi] = _norm_cols(diff).amax(dim=-1).amin(dim=-1)
    return out


def mspd(
    R_est: Tensor,
    t_est: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    K: Tensor,
    symmetries: Tensor | None = None,
) -> Tensor:
    r"""MSPD: maximum 2D projection distance, minimised over the object's symmetries (BOP 2019).

    ``MSPD = min_{S} max_p || pi(K (R_est p + t_est)) - pi(K (R_gt S)(p)) ||`` in pixels, as BOP's
    ``mspd``. BOP writes ``mspd(R_e, t_e, R_g, t_g, K, pts, syms)``; here ``points`` keeps the
    fifth place and ``K`` follows. BOP thresholds it at 5..50 px scaled by ``image width / 640``.
    A pose that puts a model point on or behind the camera plane (``z <= 0``) gets an infinite error.

    Args:
        R_est, t_est, R_gt, t_gt: poses as in :func:`add`.
        points: model points ``(P, 3)`` or ``(N, P, 3)``, in the unit of ``t``.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics in pixels.
        symmetries: as in :func:`mssd`.

    Returns:
        ``(N,)`` errors in pixels.

    Example:
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> R, pts = torch.eye(3)[None], torch.zeros(1, 3)
        >>> mspd(R, torch.tensor([[0.0, 0.02, 1.0]]), R, torch.tensor([[0.0, 0.0, 1.0]]), pts, K)
        tensor([10.])
    """
    n = _check_poses(R_est, t_est, R_gt, t_gt)
    points = _check_points(points, n, R_est.device)
    K = _f64(_check_K(K, n, R_est.device))
    symmetries = _f64(_check_symmetries(symmetries, n, R_est.device))
    _warn_on_unit_mixup(points, t_gt)
    out = _mspd(*map(_f64, (R_est, t_est, R_gt, t_gt, points)), K, symmetries)
    return _out(out, R_est)


def _mspd(
    R_est: Tensor, t_est: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, K: Tensor, symmetries: Tensor
) -> Tensor:
    n = R_est.shape[0]
    out = torch.empty(n, dtype=torch.float64, device=R_est.device)
    S, P = symmetries.shape[-3], points.shape[-2]
    step = _chunk_rows(n, S * P * 3)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        pts = _points_of(points, lo, hi)
        Kc = K if K.dim() == 2 else K[lo:hi]
        u_e, v_e = _project(Kc, _transform(R_est[lo:hi], t_est[lo:hi], pts))  # (c, P)
        R_sym, t_sym = _symmetric_gt(R_gt, t_gt, symmetries, lo, hi)
        pts_s = pts if pts.dim() == 2 else pts.unsqueeze(1)
        u_g, v_g = _project(Kc, _transform(R_sym, t_sym, pts_s))  # (c, S, P)
        dist = torch.hypot(u_e.unsqueeze(1) - u_g, v_e.unsqueeze(1) - v_g)
        out[lo:hi] = dist.amax(dim=-1).amin(dim=-1)
    return _infinite_where_undefined(out)


# ------------------------------------------------------------------------ all errors, one pass


def _evaluation_errors(
    R_est: Tensor,
    t_est: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    K: Tensor,
    symmetries: Tensor,
    method: str = "auto",
) -> dict[str, Tensor]:
    """Every per-instance error the evaluator reports, for one object's ``(P, 3)`` points.

    Unchecked float64 inputs (the evaluator validated them); ``K`` is ``(N, 3, 3)``. Gives the same
    numbers as the public functions but poses the points once per chunk for ADD, ADD-S, the
    projection error and MSPD together, which is most of the evaluator's time.
    """
    n, P = R_est.shape[0], points.shape[0]
    dev = R_est.device
    out = {k: torch.empty(n, dtype=torch.float64, device=dev) for k in ("add", "adds", "projection_px", "mspd")}
    if method == "auto":
        method = "kdtree" if dev.type == "cpu" else "cdist"
    tree = None
    if method == "kdtree":
        from scipy.spatial import cKDTree

        tree = cKDTree(points.cpu().numpy())
    eye = torch.eye(4, dtype=symmetries.dtype, device=symmetries.device)
    is_identity = [bool(torch.equal(S, eye)) for S in symmetries]
    step = _chunk_rows(n, P * 3)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        Re, te, Rg, tg, Kc = R_est[lo:hi], t_est[lo:hi], R_gt[lo:hi], t_gt[lo:hi], K[lo:hi]
        posed_est = _transform(Re, te, points)  # (c, 3, P)
        posed_gt = _transform(Rg, tg, points)
        out["add"][lo:hi] = _norm_cols(posed_est - posed_gt).mean(dim=-1)
        q = _queries_in_estimate_frame(Re, te, Rg, tg, points)
        if tree is not None:
            _, idx = tree.query(q.reshape(-1, 3).cpu().numpy(), k=1, workers=_query_workers(q))
            nearest = torch.from_numpy(idx.reshape(hi - lo, P)).to(dev)
        else:
            nearest = _nearest_by_cdist(q, points)
        matched = torch.gather(posed_est, 2, nearest.unsqueeze(1).expand(-1, 3, -1))
        out["adds"][lo:hi] = _norm_cols(posed_gt - matched).mean(dim=-1)
        u_e, v_e = _project(Kc, posed_est)
        u_g, v_g = _project(Kc, posed_gt)
        d = torch.hypot(u_e - u_g, v_e - v_g)
        out["projection_px"][lo:hi] = d.mean(dim=-1)
        worst = torch.full((hi - lo,), math.inf, dtype=torch.float64, device=dev)
        for S, identity in zip(symmetries, is_identity):
            if not identity:
                R_s = Rg @ S[:3, :3]
                t_s = (Rg @ S[:3, 3:]).squeeze(-1) + tg
                u_s, v_s = _project(Kc, _transform(R_s, t_s, points))
                d_s = torch.hypot(u_e - u_s, v_e - v_s)
            else:
                d_s = d
            worst = torch.minimum(worst, d_s.amax(dim=-1))
        out["mspd"][lo:hi] = worst
    out["projection_px"] = _infinite_where_undefined(out["projection_px"])
    out["mspd"] = _infinite_where_undefined(out["mspd"])
    out["mssd"] = _mssd(R_est, t_est, R_gt, t_gt, points, symmetries)
    out["rotation_deg"] = _rotation_error(R_est, R_gt)
    out["rotation_sym_deg"] = _rotation_error_sym(R_est, R_gt, symmetries)
    out["translation_m"] = (t_est - t_gt).norm(dim=-1)
    return out


# ---------------------------------------------------------------------------------------------- VSD


def _distance_image(depth: Tensor, K: Tensor) -> Tensor:
    # Depth along the optical axis -> distance from the camera centre, per pixel (BOP's
    # depth_im_to_dist_im_fast), with OpenCV's pixel centres at integer coordinates.
    H, W = depth.shape[-2:]
    u = torch.arange(W, dtype=depth.dtype, device=depth.device)
    v = torch.arange(H, dtype=depth.dtype, device=depth.device)
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (u[None, None, :] - cx) / fx
    y = (v[None, :, None] - cy) / fy
    return depth * torch.sqrt(x * x + y * y + 1.0)


def vsd(
    depth_est: Tensor,
    depth_gt: Tensor,
    depth_test: Tensor,
    K: Tensor,
    *,
    delta: float,
    taus: Sequence[float],
    diameters: Tensor | None = None,
) -> Tensor:
    r"""VSD: visible surface discrepancy from rendered depth (Hodan et al., ECCVW 2016; BOP 2019).

    Unlike the other errors, VSD needs renders: ``depth_est`` and ``depth_gt`` are depth maps of the
    object alone in the estimated and the ground-truth pose (from a render backend, 0 where the
    object is absent), ``depth_test`` the observed depth. It follows BOP's ``vsd`` with the
    ``"step"`` cost and the ``bop19`` visibility (missing test depth counts as visible):

    * distance images ``D = depth * sqrt(((u - cx)/fx)^2 + ((v - cy)/fy)^2 + 1)``;
    * ``V_gt = D_gt > 0 and (D_gt - D_test <= delta or D_test = 0)``;
      ``V_est = (D_est > 0 and (D_est - D_test <= delta or D_test = 0)) or (V_gt and D_est > 0)``;
    * ``e(tau) = (#{p in V_gt & V_est : |D_gt - D_est| >= tau} + #(V_gt | V_est) - #(V_gt & V_est))
      / #(V_gt | V_est)``, and ``1`` when the union is empty.

    Args:
        depth_est, depth_gt, depth_test: ``(N, H, W)`` depth maps, in the unit of ``delta``
            (metres here; BOP's ``delta = 15 mm`` is ``0.015``).
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics in pixels.
        delta: tolerance of the visibility test.
        taus: misalignment tolerances; in the unit of depth, or fractions of the diameter when
            ``diameters`` is given (BOP 2019: ``0.05, 0.10, ..., 0.50`` of the diameter).
        diameters: ``(N,)`` object diameters to normalise the pixel distances by, or ``None``.

    Returns:
        ``(N, T)`` errors in ``[0, 1]``, one column per ``tau``.

    Example:
        >>> K = torch.tensor([[500.0, 0.0, 2.0], [0.0, 500.0, 2.0], [0.0, 0.0, 1.0]])
        >>> gt = torch.zeros(1, 5, 5); gt[0, 1:4, 1:4] = 1.0
        >>> vsd(gt, gt, gt, K, delta=0.015, taus=[0.05])
        tensor([[0.]])
    """
    depth_est = check_shape(depth_est, ("N", "H", "W"), "depth_est")
    n, H, W = depth_est.shape
    for name, d in (("depth_gt", depth_gt), ("depth_test", depth_test)):
        check_shape(d, (n, H, W), name)
        _check_device(d, name, depth_est.device, "depth_est")
    for name, d in (("depth_est", depth_est), ("depth_gt", depth_gt), ("depth_test", depth_test)):
        check_floating(d, name)
        check_finite(d, name)
    K = _f64(_check_K(K, n, depth_est.device, "depth_est"))
    if not (is_real_number(delta) and 0 <= delta < math.inf):
        raise ValueError(f"delta must be a non-negative number, instead got {delta!r}")
    taus_t = torch.as_tensor(list(taus), dtype=torch.float64, device=depth_est.device)
    if taus_t.dim() != 1 or taus_t.numel() == 0:
        raise ValueError(f"taus must be a non-empty sequence of numbers, instead got {taus!r}")
    if not bool(torch.isfinite(taus_t).all()):
        raise ValueError(f"taus must be finite, instead got {list(taus)!r}")
    if diameters is not None:
        diameters = check_shape(diameters, (n,), "diameters")
        check_finite(diameters, "diameters")
        if bool((diameters <= 0).any()):
            raise ValueError(f"diameters must be positive, instead got {diameters.tolist()}")
    Kb = K if K.dim() == 3 else K.expand(n, 3, 3)
    d_est = _distance_image(_f64(depth_est), Kb)
    d_gt = _distance_image(_f64(depth_gt), Kb)
    d_test = _distance_image(_f64(depth_test), Kb)
    no_test = d_test == 0
    visib_gt = (d_gt > 0) & ((d_gt - d_test <= delta) | no_test)
    visib_est = ((d_est > 0) & ((d_est - d_test <= delta) | no_test)) | (visib_gt & (d_est > 0))
    inter = visib_gt & visib_est
    union = (visib_gt | visib_est).flatten(1).sum(dim=1)
    complement = union - inter.flatten(1).sum(dim=1)
    dist = (d_gt - d_est).abs()
    if diameters is not None:
        dist = dist / _f64(diameters).view(n, 1, 1)
    dist = torch.where(inter, dist, torch.full_like(dist, -math.inf)).flatten(1)  # (N, H*W)
    costs = (dist.unsqueeze(1) >= taus_t.view(1, -1, 1)).sum(dim=-1)  # (N, T)
    e = (costs + complement.unsqueeze(1)).double() / union.clamp(min=1).unsqueeze(1).double()
    e = torch.where(union.unsqueeze(1) > 0, e, torch.ones_like(e))
    return e.to(depth_est.dtype)
