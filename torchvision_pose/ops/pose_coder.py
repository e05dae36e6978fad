"""Pose codes: ``(R_m2c, t_m2c, box, K)`` <-> the per-RoI regression targets and back.

Implements "Pose codes" of ``docs/conventions.md`` exactly. For a RoI with virtual camera
``(K_roi, R_roi)`` (see :mod:`torchvision_pose.ops.roi_camera`):

* rotation: ``R_m2roi = R_roi^T R_m2c``, encoded as a ``(w, x, y, z)`` quaternion with ``w >= 0``
  (``"quat"``, 4 values) or as its first two columns ``(r11, r21, r31, r12, r22, r32)`` (``"6d"``,
  6 values); decoding normalizes raw values, so every decoded rotation is in SO(3);
* translation: ``t_roi = R_roi^T t_m2c = (x_r, y_r, z_r)``, encoded as
  ``delta_x = (fx / r_w) x_r / z_r``, ``delta_y = (fy / r_h) y_r / z_r`` and
  ``delta_z = log(z_r / z_prior)`` with ``z_prior = s_ref sqrt(fx fy / (r_w r_h))`` (the
  ``"image"`` depth prior), or that times ``(1 + x^2 + y^2)^(3/4)``, ``(x, y, 1) = K^-1 [u_c, v_c, 1]``
  (the ``"roi"`` prior: the box's area as the RoI camera sees it, without the off-axis stretch).

The *direct* parameterization (:func:`encode_pose_direct`, ``PoseCoder(parameterization="direct")``)
is the naive integration the virtual RoI camera replaces, kept for the ablation: the egocentric
rotation ``R_m2c`` itself, the projected object centre relative to the box,
``delta_u = (u - b_x) / b_w``, ``delta_v = (v - b_y) / b_h``, and ``delta_z = log(z / 1 m)``.

One differentiable code path (Kornia's axis-angle -> matrix for ``R_roi``, quaternion -> matrix or
Gram-Schmidt for the rotation) serves training targets, training losses and inference alike.
Everything is batched over RoIs, keeps the dtype and device (float16 and bfloat16 inputs are
computed in float32 and rounded once, a decoded translation saturating at the dtype's largest
value), and the codes do not change when the image is resized (``K`` and the boxes mapped by the
same pixel scaling).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchvision_pose._checks import (
    ROTATION_ATOL,
    check_finite,
    check_floating,
    check_rotations,
    check_same_length,
    check_shape,
    check_tensor,
)
from torchvision_pose.ops.roi_camera import (
    _backproject,
    _box_centre_size,
    _check_camera,
    _check_like,
    _expand_intrinsics,
    _roi_rotation,
)
from torchvision_pose.ops.rotations import (
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
)

__all__ = [
    "PoseCoder", "encode_pose", "decode_pose", "encode_pose_direct", "decode_pose_direct", "PARAMETERIZATIONS",
    "DEPTH_PRIORS",
]

_ROTATION_DIMS = {"quat": 4, "6d": 6}
# The norm floor of the code normalizations (kornia.geometry.conversions.normalize_quaternion and
# torch.nn.functional.normalize both default to eps = 1e-12).
_NORMALIZE_FLOOR = 1e-12
# Decoding clamps the depth code before exp, as torchvision's BoxCoder clamps dw/dh: a diverging
# head then decodes to a far but finite depth instead of inf (and 0 * inf = NaN) poses, and to a
# near but non-zero one instead of 0 (a point on the camera centre projects to inf). Not
# torchvision's log(1000 / 16): a depth code is no box ratio, and 62 times the prior is reached by
# real codes (a loose RoI on a small, far object); a million times the prior or a millionth of it
# (1,000 km and 1 um for the direct codes) is not, so decoding stays the exact inverse of encoding.
_DEPTH_CODE_CLIP = math.log(1e6)

#: The choices of ``parameterization`` of :class:`PoseCoder`: ``"roi"`` (the virtual RoI camera,
#: :func:`encode_pose`) and ``"direct"`` (egocentric rotation, image-plane offset and log depth,
#: :func:`encode_pose_direct`).
PARAMETERIZATIONS = ("roi", "direct")

#: The choices of ``depth_prior`` (``docs/conventions.md``, "Translation"): ``"image"`` reads the
#: depth from the box's area in the image; ``"roi"`` from its area as the RoI camera sees it, the
#: image area times ``cos^3`` of the RoI ray's angle to the optical axis (the infinite homography's
#: area scale there), so that an object off the axis, stretched in the image, is not taken as nearer.
DEPTH_PRIORS = ("image", "roi")


def _check_rotation_repr(rotation_repr: object) -> int:
    if not isinstance(rotation_repr, str) or rotation_repr not in _ROTATION_DIMS:
        raise ValueError(f"rotation_repr must be one of {sorted(_ROTATION_DIMS)}, instead got {rotation_repr!r}")
    return _ROTATION_DIMS[rotation_repr]


def _check_parameterization(parameterization: object) -> str:
    if not isinstance(parameterization, str) or parameterization not in PARAMETERIZATIONS:
        raise ValueError(f"parameterization must be one of {PARAMETERIZATIONS}, instead got {parameterization!r}")
    return parameterization


#: Half precision is computed in float32 and rounded once at the end: float16's 65504 is below
#: fx fy, exp(delta_z) beyond 11 and z_prior of a small box (the rounding of every step would also
#: add up).
_HALF_DTYPES = (torch.float16, torch.bfloat16)


def _upcast(*tensors: Tensor) -> tuple[Tensor, ...]:
    """The tensors in float32 if they are in half precision, else as they are."""
    return tuple(t.float() if t.dtype in _HALF_DTYPES else t for t in tensors)


def _round_to(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` in ``dtype``, saturated at its largest finite value (a far decoded depth stays finite)."""
    if x.dtype == dtype:
        return x
    big = torch.finfo(dtype).max
    return x.clamp(-big, big).to(dtype)


def _identity_rotation_code(rotation_dim: int) -> list[float]:
    """The identity's rotation code: ``(1, 0, 0, 0)`` as a wxyz quaternion (``rotation_dim`` 4),
    its first two columns ``(1, 0, 0, 0, 1, 0)`` in 6D (6; an all-zero 6D code is no rotation)."""
    return [1.0, 0.0, 0.0, 0.0] if rotation_dim == 4 else [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def _check_depth_prior(depth_prior: object) -> str:
    if not isinstance(depth_prior, str) or depth_prior not in DEPTH_PRIORS:
        raise ValueError(f"depth_prior must be one of {DEPTH_PRIORS}, instead got {depth_prior!r}")
    return depth_prior


def _check_vector(value: object, length: int | str, name: str, reference: Tensor) -> Tensor:
    value = check_shape(value, ("N", length), name)
    check_floating(value, name)
    check_finite(value, name)
    _check_like(value, reference, name, "K")
    return value


def _check_ref_size(ref_size: object, boxes: Tensor, K: Tensor) -> Tensor:
    ref_size = check_shape(ref_size, ("N",), "ref_size")
    check_floating(ref_size, "ref_size")
    check_finite(ref_size, "ref_size")
    _check_like(ref_size, K, "ref_size", "K")
    check_same_length(ref_size, boxes, "ref_size", "boxes")
    if ref_size.numel() and bool((ref_size <= 0).any()):
        raise ValueError(f"ref_size must be positive (metres), instead got {ref_size.min().item()}")
    return ref_size


def _check_rotations(R: object, name: str) -> Tensor:
    """``check_rotations`` at any float dtype.

    ``torch.linalg.det`` has no float16/bfloat16 kernels, and a rotation rounded to those dtypes
    is off by more than ``ROTATION_ATOL``: check them in float32 at their own precision.
    """
    R = check_tensor(R, name)
    if R.dtype in _HALF_DTYPES:
        check_rotations(R.float(), name, atol=max(ROTATION_ATOL, 8 * torch.finfo(R.dtype).eps))
        return R
    return check_rotations(R, name)


def _check_rotation_code(rot_code: Tensor, rotation_repr: str, name: str = "rot_code", first_row: int = 0) -> None:
    """Reject codes that normalize to no rotation (a zero quaternion, parallel 6D columns); the
    error names ``name`` and the row, counted from ``first_row``.

    The normalizations floor a norm at ``_NORMALIZE_FLOOR`` (Kornia's and ``F.normalize``'s 1e-12):
    below it a code would decode to a matrix that is no rotation, so that floor (or the dtype's
    smallest normal number, if larger: float16) is the absolute threshold; the dtype's epsilon
    only bounds how parallel the two 6D columns may be.
    """
    if not rot_code.numel():
        return
    floor = max(torch.finfo(rot_code.dtype).tiny, _NORMALIZE_FLOOR)
    eps = torch.finfo(rot_code.dtype).eps
    (rot_code,) = _upcast(rot_code)  # |a1| |a2| of a valid float16 code can pass 65504
    if rotation_repr == "quat":
        norm = torch.linalg.vector_norm(rot_code, dim=-1)
        bad = norm <= floor
        what = f"a non-zero quaternion (norm above {floor:.3g})"
    else:
        a1, a2 = rot_code[:, :3], rot_code[:, 3:]
        cross = torch.linalg.vector_norm(torch.linalg.cross(a1, a2, dim=-1), dim=-1)
        n1 = torch.linalg.vector_norm(a1, dim=-1)
        scale = n1 * torch.linalg.vector_norm(a2, dim=-1)
        # cross / |a1| is the length of a2's part orthogonal to a1, which Gram-Schmidt normalizes.
        bad = (cross <= eps * scale) | (n1 <= floor) | (cross <= floor * n1)
        what = (f"two linearly independent columns (the first, and the second's part orthogonal to it, of "
                f"norm above {floor:.3g})")
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0])
        raise ValueError(f"{name} must be {what} in every row, instead got {rot_code[i].tolist()} at index "
                         f"{i + first_row}")


def _check_pose_inputs(R_m2c: object, t_m2c: object, boxes: object, K: object) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The checks shared by the encoders: camera, rotations, translations, one per box."""
    K, boxes = _check_camera(K, boxes)
    R_m2c = _check_rotations(R_m2c, "R_m2c")
    _check_like(R_m2c, K, "R_m2c", "K")
    check_same_length(R_m2c, boxes, "R_m2c", "boxes")
    t_m2c = _check_vector(t_m2c, 3, "t_m2c", K)
    check_same_length(t_m2c, boxes, "t_m2c", "boxes")
    return R_m2c, t_m2c, boxes, K


def _check_code_inputs(
    rot_code: object, trans_code: object, boxes: object, K: object, rotation_repr: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The checks shared by the decoders: camera, codes of the representation's width, one per box."""
    rot_dim = _ROTATION_DIMS[rotation_repr]
    K, boxes = _check_camera(K, boxes)
    rot_code = _check_vector(rot_code, "D", "rot_code", K)
    if rot_code.shape[-1] != rot_dim:
        raise ValueError(
            f"rot_code must have shape (N, {rot_dim}) for rotation_repr={rotation_repr!r}, "
            f"instead got {tuple(rot_code.shape)}"
        )
    check_same_length(rot_code, boxes, "rot_code", "boxes")
    _check_rotation_code(rot_code, rotation_repr)
    trans_code = _check_vector(trans_code, 3, "trans_code", K)
    check_same_length(trans_code, boxes, "trans_code", "boxes")
    return rot_code, trans_code, boxes, K


def _depth_prior(K: Tensor, boxes: Tensor, ref_size: Tensor, depth_prior: str = "image") -> Tensor:
    """``z_prior = s_ref sqrt(fx fy / (r_w r_h))``, ``(N,)`` metres, times ``(1 + x^2 + y^2)^(3/4)``
    for the ``"roi"`` prior.

    An object at distance ``z_r`` on a ray at angle ``theta`` from the optical axis spans
    ``f s / z_r`` in the RoI camera, but its image is stretched by ``1 / cos^2 theta`` along the
    radial direction and ``1 / cos theta`` across it, so its image area is ``1 / cos^3 theta`` larger
    and the image prior reads it ``cos^(3/2) theta`` nearer. With ``(x, y, 1) = K^-1 [u_c, v_c, 1]``,
    ``1 / cos^2 theta = 1 + x^2 + y^2``.
    """
    uc, vc, rw, rh = _box_centre_size(boxes)
    # sqrt(fx / r_w) sqrt(fy / r_h) rather than sqrt(fx fy / (r_w r_h)): the products overflow float16.
    prior = ref_size * torch.sqrt(K[:, 0, 0] / rw) * torch.sqrt(K[:, 1, 1] / rh)
    if depth_prior == "roi":
        x, y = _backproject(K, uc, vc)
        prior = prior * (1 + x * x + y * y) ** 0.75
    return prior


def encode_pose(
    R_m2c: Tensor,
    t_m2c: Tensor,
    boxes: Tensor,
    K: Tensor,
    ref_size: Tensor,
    *,
    rotation_repr: str = "quat",
    depth_prior: str = "image",
    validate: bool = True,
) -> tuple[Tensor, Tensor]:
    r"""Encode object poses as per-RoI regression codes (``docs/conventions.md``, "Pose codes").

    Args:
        R_m2c: model -> camera rotations ``(N, 3, 3)``.
        t_m2c: model origins in the camera frame ``(N, 3)``, metres; must lie in front of the
            camera (``z > 0``) and of the RoI camera (``z_roi > 0``).
        boxes: RoIs ``(N, 4)``, ``(x1, y1, x2, y2)`` pixels in ``K``'s frame.
        K: intrinsics ``(3, 3)`` shared by all RoIs, or ``(N, 3, 3)``.
        ref_size: per-RoI reference size ``s_ref`` ``(N,)``, metres.
        rotation_repr: ``"quat"`` (4 values, ``(w, x, y, z)``, ``w >= 0``) or ``"6d"`` (6 values,
            the first two columns of ``R_m2roi``).
        depth_prior: ``"image"`` (the box's area in the image) or ``"roi"`` (its area in the RoI
            camera: off the optical axis, the image prior is biased, :data:`DEPTH_PRIORS`).
        validate: check shapes, dtypes, finiteness, that ``R_m2c`` are rotations and that the
            objects are in front of the camera. ``False`` skips every check (and every
            host-device sync) for a hot path with known-good inputs.

    Returns:
        ``(rot_code, trans_code)``: ``(N, 4)`` or ``(N, 6)``, and ``(N, 3)`` =
        ``(delta_x, delta_y, delta_z)``.

    Example:
        >>> K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]])  # centred on the principal point
        >>> rot, trans = encode_pose(torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.6]]), boxes, K,
        ...                          torch.tensor([0.1]))
        >>> rot, trans  # the box-only pose: identity rotation, z = z_prior = 0.1 * 600 / 100
        (tensor([[1., 0., 0., 0.]]), tensor([[0., 0., 0.]]))
    """
    rot_dim = _check_rotation_repr(rotation_repr)
    _check_depth_prior(depth_prior)
    if validate:
        R_m2c, t_m2c, boxes, K = _check_pose_inputs(R_m2c, t_m2c, boxes, K)
        ref_size = _check_ref_size(ref_size, boxes, K)
    dtype = K.dtype
    R_m2c, t_m2c, boxes, K, ref_size = _upcast(R_m2c, t_m2c, boxes, K, ref_size)
    K = _expand_intrinsics(K, boxes.shape[0])
    R_roi = _roi_rotation(K, boxes)
    R_roi_t = R_roi.transpose(-1, -2)

    R_m2roi = R_roi_t @ R_m2c
    rot_code = matrix_to_quaternion(R_m2roi) if rot_dim == 4 else matrix_to_rotation_6d(R_m2roi)

    t_roi = (R_roi_t @ t_m2c.unsqueeze(-1)).squeeze(-1)
    x_r, y_r, z_r = t_roi.unbind(-1)
    # In front of the image plane (z > 0) and along the RoI ray (z_roi > 0): at a wide field of view
    # the second can hold without the first, for a point behind the camera's image plane.
    behind = (z_r <= 0) | (t_m2c[:, 2] <= 0)
    if validate and z_r.numel() and bool(behind.any()):
        i = int(torch.nonzero(behind)[0])
        raise ValueError(
            "t_m2c must place the object in front of the camera (z > 0, and along the RoI ray), instead "
            f"got t_m2c = {t_m2c[i].tolist()} (z = {t_m2c[i, 2].item():.4g}, z_roi = {z_r[i].item():.4g}) at index {i}"
        )
    _, _, rw, rh = _box_centre_size(boxes)
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    delta_x = fx / rw * x_r / z_r
    delta_y = fy / rh * y_r / z_r
    delta_z = torch.log(z_r / _depth_prior(K, boxes, ref_size, depth_prior))
    return _round_to(rot_code, dtype), _round_to(torch.stack([delta_x, delta_y, delta_z], dim=-1), dtype)


def decode_pose(
    rot_code: Tensor,
    trans_code: Tensor,
    boxes: Tensor,
    K: Tensor,
    ref_size: Tensor,
    *,
    rotation_repr: str = "quat",
    depth_prior: str = "image",
    validate: bool = True,
) -> tuple[Tensor, Tensor]:
    r"""Decode per-RoI regression codes into poses; the exact inverse of :func:`encode_pose`.

    Raw network outputs are accepted: the quaternion is normalized and the 6D code
    orthonormalized, so ``R_m2c`` is always in SO(3). Differentiable with respect to every input.

    Args:
        rot_code: ``(N, 4)`` quaternions ``(w, x, y, z)`` (any non-zero norm) or ``(N, 6)`` 6D codes,
            matching ``rotation_repr``.
        trans_code: ``(N, 3)``, ``(delta_x, delta_y, delta_z)``; ``delta_z`` is clamped to
            ``[-log(1e6), log(1e6)]`` before ``exp`` (as torchvision's box coder clamps), so that the
            depth can neither overflow nor vanish.
        boxes: RoIs ``(N, 4)``, ``(x1, y1, x2, y2)`` pixels in ``K``'s frame.
        K: intrinsics ``(3, 3)`` shared by all RoIs, or ``(N, 3, 3)``.
        ref_size: per-RoI reference size ``s_ref`` ``(N,)``, metres.
        rotation_repr: ``"quat"`` or ``"6d"``.
        depth_prior: ``"image"`` or ``"roi"``, as the codes were encoded (:func:`encode_pose`).
        validate: check shapes, dtypes, finiteness and that ``rot_code`` is not degenerate.
            ``False`` skips every check for the model's hot path.

    Returns:
        ``(R_m2c, t_m2c)``: ``(N, 3, 3)`` rotations and ``(N, 3)`` translations in metres.

    Example:
        >>> K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]])
        >>> rot, trans = PoseCoder().box_only_code(1)
        >>> R, t = decode_pose(rot, trans, boxes, K, torch.tensor([0.1]))
        >>> t  # on the RoI ray at the prior depth 0.1 * 600 / 100
        tensor([[0.0000, 0.0000, 0.6000]])
    """
    rot_dim = _check_rotation_repr(rotation_repr)
    _check_depth_prior(depth_prior)
    if validate:
        rot_code, trans_code, boxes, K = _check_code_inputs(rot_code, trans_code, boxes, K, rotation_repr)
        ref_size = _check_ref_size(ref_size, boxes, K)
    dtype = K.dtype
    rot_code, trans_code, boxes, K, ref_size = _upcast(rot_code, trans_code, boxes, K, ref_size)
    K = _expand_intrinsics(K, boxes.shape[0])
    R_roi = _roi_rotation(K, boxes)

    R_m2roi = quaternion_to_matrix(rot_code) if rot_dim == 4 else rotation_6d_to_matrix(rot_code)
    R_m2c = R_roi @ R_m2roi

    delta_x, delta_y, delta_z = trans_code.unbind(-1)
    _, _, rw, rh = _box_centre_size(boxes)
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    z_r = _depth_prior(K, boxes, ref_size, depth_prior) * torch.exp(delta_z.clamp(-_DEPTH_CODE_CLIP, _DEPTH_CODE_CLIP))
    x_r = delta_x * z_r * rw / fx
    y_r = delta_y * z_r * rh / fy
    t_roi = torch.stack([x_r, y_r, z_r], dim=-1)
    t_m2c = (R_roi @ t_roi.unsqueeze(-1)).squeeze(-1)
    return _round_to(R_m2c, dtype), _round_to(t_m2c, dtype)


def encode_pose_direct(
    R_m2c: Tensor,
    t_m2c: Tensor,
    boxes: Tensor,
    K: Tensor,
    *,
    rotation_repr: str = "quat",
    validate: bool = True,
) -> tuple[Tensor, Tensor]:
    r"""Encode object poses as *direct* (egocentric, image-plane) per-RoI codes.

    The naive integration of pose into a detector, without the virtual RoI camera: the rotation
    code is ``R_m2c`` itself (the same representations as :func:`encode_pose`), and the translation
    is the projected object centre ``(u, v) = \pi(K t_m2c)`` relative to the box, with the depth
    taken as is:

    .. math::

        \delta_u = (u - b_x) / b_w, \quad \delta_v = (v - b_y) / b_h, \quad \delta_z = \log(z / 1\,\mathrm{m})

    (``(b_x, b_y)`` the box centre, ``b_w, b_h`` its size). A rotation code then means different
    appearances at different places in the image, and the depth code must be read from RoI
    features whose scale the pooling removed: what the RoI normalization of :func:`encode_pose`
    corrects. Kept as the ablation's ``direct`` variant.

    Args:
        R_m2c: model -> camera rotations ``(N, 3, 3)``.
        t_m2c: model origins in the camera frame ``(N, 3)``, metres, with ``z > 0``.
        boxes: RoIs ``(N, 4)``, ``(x1, y1, x2, y2)`` pixels in ``K``'s frame.
        K: intrinsics ``(3, 3)`` shared by all RoIs, or ``(N, 3, 3)``.
        rotation_repr: ``"quat"`` or ``"6d"``, as in :func:`encode_pose`.
        validate: check the inputs (see :func:`encode_pose`).

    Returns:
        ``(rot_code, trans_code)``: ``(N, 4)`` or ``(N, 6)``, and ``(N, 3)`` =
        ``(delta_u, delta_v, delta_z)``.

    Example:
        >>> K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]])
        >>> rot, trans = encode_pose_direct(torch.eye(3)[None], torch.tensor([[0.05, 0.0, 1.0]]), boxes, K)
        >>> rot, trans  # the centre projects to u = 350, 0.3 box widths right of the box centre
        (tensor([[1., 0., 0., 0.]]), tensor([[0.3000, 0.0000, 0.0000]]))
    """
    rot_dim = _check_rotation_repr(rotation_repr)
    if validate:
        R_m2c, t_m2c, boxes, K = _check_pose_inputs(R_m2c, t_m2c, boxes, K)
        z = t_m2c[:, 2]
        if z.numel() and bool((z <= 0).any()):
            i = int(torch.nonzero(z <= 0)[0])
            raise ValueError(
                f"t_m2c must place the object in front of the camera (z > 0), instead got {t_m2c[i].tolist()} "
                f"at index {i}"
            )
    dtype = K.dtype
    R_m2c, t_m2c, boxes, K = _upcast(R_m2c, t_m2c, boxes, K)
    K = _expand_intrinsics(K, boxes.shape[0])
    rot_code = matrix_to_quaternion(R_m2c) if rot_dim == 4 else matrix_to_rotation_6d(R_m2c)
    p = (K @ t_m2c.unsqueeze(-1)).squeeze(-1)
    z = t_m2c[:, 2]
    u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    bx, by, bw, bh = _box_centre_size(boxes)
    trans_code = torch.stack([(u - bx) / bw, (v - by) / bh, torch.log(z)], dim=-1)
    return _round_to(rot_code, dtype), _round_to(trans_code, dtype)


def decode_pose_direct(
    rot_code: Tensor,
    trans_code: Tensor,
    boxes: Tensor,
    K: Tensor,
    *,
    rotation_repr: str = "quat",
    validate: bool = True,
) -> tuple[Tensor, Tensor]:
    r"""Decode *direct* per-RoI codes into poses; the exact inverse of :func:`encode_pose_direct`.

    Raw network outputs are accepted (normalized as in :func:`decode_pose`); differentiable with
    respect to every input.

    Args:
        rot_code: ``(N, 4)`` or ``(N, 6)`` codes of ``R_m2c``, matching ``rotation_repr``.
        trans_code: ``(N, 3)``, ``(delta_u, delta_v, delta_z)``; ``delta_z`` clamped as in
            :func:`decode_pose`.
        boxes: RoIs ``(N, 4)``, ``(x1, y1, x2, y2)`` pixels in ``K``'s frame.
        K: intrinsics ``(3, 3)`` shared by all RoIs, or ``(N, 3, 3)``.
        rotation_repr: ``"quat"`` or ``"6d"``.
        validate: check the inputs (see :func:`decode_pose`).

    Returns:
        ``(R_m2c (N, 3, 3), t_m2c (N, 3))``.

    Example:
        >>> K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]])
        >>> rot, trans = PoseCoder(parameterization="direct").box_only_code(1)
        >>> R, t = decode_pose_direct(rot, trans, boxes, K)
        >>> t  # on the ray through the box centre, 1 m away
        tensor([[0., 0., 1.]])
    """
    rot_dim = _check_rotation_repr(rotation_repr)
    if validate:
        rot_code, trans_code, boxes, K = _check_code_inputs(rot_code, trans_code, boxes, K, rotation_repr)
    dtype = K.dtype
    rot_code, trans_code, boxes, K = _upcast(rot_code, trans_code, boxes, K)
    K = _expand_intrinsics(K, boxes.shape[0])
    R_m2c = quaternion_to_matrix(rot_code) if rot_dim == 4 else rotation_6d_to_matrix(rot_code)
    delta_u, delta_v, delta_z = trans_code.unbind(-1)
    bx, by, bw, bh = _box_centre_size(boxes)
    x, y = _backproject(K, bx + delta_u * bw, by + delta_v * bh)
    z = torch.exp(delta_z.clamp(-_DEPTH_CODE_CLIP, _DEPTH_CODE_CLIP))
    return _round_to(R_m2c, dtype), _round_to(torch.stack([x * z, y * z, z], dim=-1), dtype)


class PoseCoder:
    r"""Encode poses into per-RoI regression codes and decode them back.

    A thin, stateless wrapper that fixes the rotation representation and the parameterization
    (see ``docs/conventions.md``, "Pose codes").

    Args:
        rotation_repr: ``"quat"`` (unit ``(w, x, y, z)`` quaternion, 4 values) or ``"6d"`` (first two
            columns of the rotation, 6 values).
        parameterization: ``"roi"`` (default, the paper's virtual RoI camera: :func:`encode_pose`)
            or ``"direct"`` (egocentric rotation, image-plane offset and log depth, the ablation's
            baseline: :func:`encode_pose_direct`). ``ref_size`` is unused by ``"direct"``.
        depth_prior: the ``"roi"`` parameterization's depth prior, ``"image"`` (default) or
            ``"roi"`` (:func:`encode_pose`); the direct codes have none, so only ``"image"`` goes
            with ``"direct"``.

    Example:
        >>> coder = PoseCoder("6d")
        >>> coder.rotation_dim
        6
        >>> K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
        >>> boxes = torch.tensor([[300.0, 200.0, 420.0, 300.0]])
        >>> R, t = torch.eye(3)[None], torch.tensor([[0.1, 0.0, 0.8]])
        >>> rot, trans = coder.encode(R, t, boxes, K, torch.tensor([0.1]))
        >>> R2, t2 = coder.decode(rot, trans, boxes, K, torch.tensor([0.1]))
        >>> torch.allclose(t2, t, atol=1e-6), torch.allclose(R2, R, atol=1e-6)
        (True, True)
    """

    def __init__(self, rotation_repr: str = "quat", parameterization: str = "roi", depth_prior: str = "image") -> None:
        _check_rotation_repr(rotation_repr)
        self.rotation_repr = rotation_repr
        self.parameterization = _check_parameterization(parameterization)
        self.depth_prior = _check_depth_prior(depth_prior)
        if parameterization == "direct" and depth_prior != "image":
            raise ValueError(f"depth_prior={depth_prior!r} applies to the 'roi' parameterization; the direct codes "
                             "have no depth prior (log depth in metres), so leave depth_prior='image'")

    @property
    def rotation_dim(self) -> int:
        """Number of values of the rotation code: 4 for ``"quat"``, 6 for ``"6d"``."""
        return _ROTATION_DIMS[self.rotation_repr]

    def encode(
        self,
        R_m2c: Tensor,
        t_m2c: Tensor,
        boxes: Tensor,
        K: Tensor,
        ref_size: Tensor,
        *,
        validate: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """``(rot_code (N, rotation_dim), trans_code (N, 3))``; see :func:`encode_pose` and
        :func:`encode_pose_direct`."""
        if self.parameterization == "direct":
            return encode_pose_direct(R_m2c, t_m2c, boxes, K, rotation_repr=self.rotation_repr, validate=validate)
        return encode_pose(R_m2c, t_m2c, boxes, K, ref_size, rotation_repr=self.rotation_repr,
                           depth_prior=self.depth_prior, validate=validate)

    def decode(
        self,
        rot_code: Tensor,
        trans_code: Tensor,
        boxes: Tensor,
        K: Tensor,
        ref_size: Tensor,
        *,
        validate: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """``(R_m2c (N, 3, 3), t_m2c (N, 3))``; see :func:`decode_pose` and :func:`decode_pose_direct`."""
        if self.parameterization == "direct":
            return decode_pose_direct(
                rot_code, trans_code, boxes, K, rotation_repr=self.rotation_repr, validate=validate
            )
        return decode_pose(rot_code, trans_code, boxes, K, ref_size, rotation_repr=self.rotation_repr,
                           depth_prior=self.depth_prior, validate=validate)

    def box_only_code(
        self, num_rois: int, *, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> tuple[Tensor, Tensor]:
        """The code of the *box-only* pose: identity rotation code, zero translation code.

        With ``"roi"`` it decodes to ``R_m2c = R_roi`` and the object centre on the RoI ray at depth
        ``z_prior``; with ``"direct"`` to ``R_m2c = I`` and the centre on the box centre's ray, 1 m
        away. The translation part is all zeros; the rotation part is the identity's code,
        ``(1, 0, 0, 0)`` or ``(1, 0, 0, 0, 1, 0)`` (an all-zero 6D code is no rotation).

        Returns:
            ``(rot_code (num_rois, rotation_dim), trans_code (num_rois, 3))``.
        """
        if not isinstance(num_rois, int) or isinstance(num_rois, bool) or num_rois < 0:
            raise ValueError(f"num_rois must be a non-negative int, instead got {num_rois!r}")
        identity = torch.tensor(_identity_rotation_code(self.rotation_dim), dtype=dtype, device=device)
        rot = identity.expand(num_rois, -1).clone()
        trans = torch.zeros(num_rois, 3, dtype=rot.dtype, device=device)
        return rot, trans

    def __repr__(self) -> str:
        prior = f", depth_prior={self.depth_prior!r}" if self.depth_prior != "image" else ""
        return (f"{type(self).__name__}(rotation_repr={self.rotation_repr!r}, "
                f"parameterization={self.parameterization!r}{prior})")
