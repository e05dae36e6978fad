"""Rotation helpers on top of Kornia: quaternions, the 6D representation and the geodesic angle.

Conventions (``docs/conventions.md``): rotation matrices act on column vectors from the left,
quaternions are ``(w, x, y, z)`` (scalar first, Kornia's order, Hamilton product), angles are in
radians. The 6D representation (Zhou et al., CVPR 2019) is the first two **columns** of the
matrix, ``(r11, r21, r31, r12, r22, r32)``. Every function takes any number of leading batch
dimensions, keeps the dtype and device, and is differentiable.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from torchvision_pose._checks import check_floating, check_shape
from torchvision_pose.ops.roi_camera import _check_like

__all__ = [
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "rotation_angle",
]


def _check_input(value: object, shape: tuple, name: str) -> Tensor:
    value = check_shape(value, shape, name)
    return check_floating(value, name)


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    r"""Convert ``(w, x, y, z)`` quaternions ``(*, 4)`` to rotation matrices ``(*, 3, 3)``.

    The input need not be unit: it is normalized first (raw network outputs are fine), and ``q`` and
    ``-q`` give the same matrix. Delegates to Kornia's
    :func:`~kornia.geometry.conversions.quaternion_to_rotation_matrix`; note that Kornia maps the
    exactly-zero quaternion, which is no rotation, to the identity.

    Args:
        quaternion: ``(*, 4)``, scalar first.

    Returns:
        rotation matrices ``(*, 3, 3)``.

    Example:
        >>> c = 2.0 ** -0.5
        >>> R = quaternion_to_matrix(torch.tensor([c, 0.0, 0.0, c]))  # 90 degrees about +z
        >>> R @ torch.tensor([1.0, 0.0, 0.0])  # x -> y
        tensor([-1.1921e-07,  1.0000e+00,  0.0000e+00])
    """
    quaternion = _check_input(quaternion, ("*", 4), "quaternion")
    return quaternion_to_rotation_matrix(quaternion)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    r"""Convert rotation matrices ``(*, 3, 3)`` to unit ``(w, x, y, z)`` quaternions with ``w >= 0``.

    Of the two quaternions ``q`` and ``-q`` of a rotation, the one with a non-negative scalar part is
    returned (Kornia's :func:`~kornia.geometry.conversions.rotation_matrix_to_quaternion` returns
    either). For a half turn (``w = 0``) both qualify and Kornia's choice is kept.

    Args:
        R: rotation matrices ``(*, 3, 3)``; not checked for orthonormality here. A matrix a little
            off a rotation (rotations read from text files are, by about 1e-6) gives the unit
            quaternion of Kornia's result, normalized.

    Returns:
        quaternions ``(*, 4)`` of unit norm, scalar first, ``w >= 0``.

    Example:
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> matrix_to_quaternion(R)  # 90 degrees about +z: (cos 45, 0, 0, sin 45)
        tensor([0.7071, 0.0000, 0.0000, 0.7071])
    """
    R = _check_input(R, ("*", 3, 3), "R")
    q = torch.nn.functional.normalize(rotation_matrix_to_quaternion(R), dim=-1)
    # A constant sign per row: the flip moves no gradient through the comparison.
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def rotation_6d_to_matrix(rotation_6d: Tensor) -> Tensor:
    r"""Convert 6D rotation codes ``(*, 6)`` to rotation matrices ``(*, 3, 3)`` by Gram-Schmidt.

    The code holds two 3-vectors ``a1 = (r11, r21, r31)`` and ``a2 = (r12, r22, r32)``, the first
    two **columns** of the matrix (Zhou et al., CVPR 2019). The result has columns
    ``b1 = a1 / |a1|``, ``b2 = normalize(a2 - (b1 . a2) b1)`` and ``b3 = b1 x b2``, so it is in SO(3)
    for any input whose two vectors are linearly independent (raw network outputs are fine).

    Args:
        rotation_6d: ``(*, 6)``.

    Returns:
        rotation matrices ``(*, 3, 3)``.

    Example:
        >>> rotation_6d_to_matrix(torch.tensor([2.0, 0.0, 0.0, 1.0, 3.0, 0.0]))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    rotation_6d = _check_input(rotation_6d, ("*", 6), "rotation_6d")
    a1, a2 = rotation_6d[..., :3], rotation_6d[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    r"""Convert rotation matrices ``(*, 3, 3)`` to 6D codes ``(*, 6)``: the first two columns.

    The order is ``(r11, r21, r31, r12, r22, r32)``; :func:`rotation_6d_to_matrix` inverts it
    exactly on rotation matrices.

    Args:
        R: rotation matrices ``(*, 3, 3)``.

    Returns:
        6D codes ``(*, 6)``.

    Example:
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> matrix_to_rotation_6d(R)
        tensor([ 0.,  1.,  0., -1.,  0.,  0.])
    """
    R = _check_input(R, ("*", 3, 3), "R")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _safe_norm(x: Tensor) -> Tensor:
    """Euclidean norm of the last axis with a zero (not NaN) gradient at ``x = 0``.

    ``sqrt`` has an infinite derivative at 0; the geodesic angle is a cone there (not
    differentiable), and zero is the subgradient that keeps optimisers well behaved.
    """
    sq = (x * x).sum(dim=-1)
    nonzero = sq > 0
    safe = torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq)))
    return torch.where(nonzero, safe, torch.zeros_like(sq))


def rotation_angle(R1: Tensor, R2: Tensor) -> Tensor:
    r"""Geodesic angle in radians, in ``[0, pi]``, between rotations ``R1`` and ``R2``.

    The angle of ``R = R1^T R2`` is computed as ``atan2(sin, cos)`` with
    ``sin = |vee(R - R^T)| / 2`` and ``cos = (trace(R) - 1) / 2``, which stays accurate near 0 and
    near pi, where ``acos`` of the trace loses half the digits and has an infinite derivative.
    At exactly 0 and pi (where the angle is not differentiable) the gradient is finite.

    Args:
        R1: rotation matrices ``(*, 3, 3)``.
        R2: rotation matrices ``(*, 3, 3)``, broadcastable against ``R1``.

    Returns:
        angles ``(*,)`` in radians.

    Example:
        >>> Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> rotation_angle(torch.eye(3), Rz)  # pi / 2
        tensor(1.5708)
    """
    R1 = _check_input(R1, ("*", 3, 3), "R1")
    R2 = _check_input(R2, ("*", 3, 3), "R2")
    _check_like(R2, R1, "R2", "R1")
    try:
        torch.broadcast_shapes(R1.shape[:-2], R2.shape[:-2])
    except RuntimeError:
        raise ValueError(f"R2 must have a shape broadcastable against R1's {tuple(R1.shape)}, instead got "
                         f"{tuple(R2.shape)}") from None
    R = R1.transpose(-1, -2) @ R2
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1)
    sin = 0.5 * _safe_norm(skew)
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return torch.atan2(sin, cos)
