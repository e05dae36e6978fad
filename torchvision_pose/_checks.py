"""Input checks that raise with the argument's name, the expected and the actual value.

Used at the public boundaries of the package (ops, models, datasets, metrics) so that bad input
fails early with a message a user can act on, never deep inside a kernel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

# Tolerance on ``R^T R = I`` and ``det R = 1`` for user-supplied rotations. Rotations read from
# text files (BOP JSON, YCB-Video .mat) are often stored with 6-8 significant digits, so the check
# must accept about 1e-5 of drift in float32 while rejecting anything that is not a rotation.
ROTATION_ATOL = 1e-3


def is_real_number(value: object) -> bool:
    """A Python or numpy integer or float, not a ``bool`` (``True`` is no length of 1)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def is_integer(value: object) -> bool:
    """A Python or numpy integer, not a ``bool``."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_positive_int(value: object, name: str) -> int:
    """An integer > 0 (a channel count, a size), not a ``bool``, as an ``int``."""
    if not is_integer(value) or value <= 0:  # type: ignore[operator]
        raise ValueError(f"{name} must be a positive int, instead got {value!r}")
    return int(value)  # type: ignore[arg-type]


def check_positive(value: object, name: str) -> float:
    """A finite number > 0 (a threshold, a limit), as a ``float``."""
    if not is_real_number(value) or not 0 < value < math.inf:  # type: ignore[operator]
        raise ValueError(f"{name} must be a finite number > 0, instead got {value!r}")
    return float(value)  # type: ignore[arg-type]


def check_tensor(value: object, name: str) -> Tensor:
    """Raise ``TypeError`` unless ``value`` is a tensor."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, instead got {type(value).__name__}")
    return value


def check_shape(value: object, shape: Sequence[int | str | None], name: str) -> Tensor:
    """Check a tensor's shape against a pattern.

    Args:
        value: the tensor to check.
        shape: the expected shape; an ``int`` must match exactly, ``None`` or a string (a named
            dimension such as ``"N"``) matches any size, and a leading ``"*"`` matches any number
            of leading dimensions.
        name: the argument's name, used in the message.

    Example:
        >>> check_shape(torch.zeros(5, 3, 3), ("N", 3, 3), "rotations").shape
        torch.Size([5, 3, 3])
    """
    value = check_tensor(value, name)
    pattern = list(shape)
    actual = tuple(value.shape)
    if pattern and pattern[0] == "*":
        tail = pattern[1:]
        ok = len(actual) >= len(tail) and all(
            p is None or isinstance(p, str) or p == a for p, a in zip(tail, actual[len(actual) - len(tail):])
        )
    else:
        ok = len(actual) == len(pattern) and all(
            p is None or isinstance(p, str) or p == a for p, a in zip(pattern, actual)
        )
    if not ok:
        expected = "(" + ", ".join(str(p) for p in pattern) + ")"
        raise ValueError(f"{name} must have shape {expected}, instead got {actual}")
    return value


def check_floating(value: Tensor, name: str) -> Tensor:
    """Raise ``TypeError`` unless ``value`` has a floating-point dtype."""
    if not value.is_floating_point():
        raise TypeError(f"{name} must be of floating-point type, instead got {value.dtype}")
    return value


def check_finite(value: Tensor, name: str) -> Tensor:
    """Raise ``ValueError`` if ``value`` holds NaN or infinite entries."""
    if value.numel() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(f"{name} must be finite, instead got {bad} NaN/inf entries")
    return value


def check_same_length(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    """Raise ``ValueError`` unless both tensors have the same first dimension."""
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same number of entries, instead got "
            f"{a.shape[0]} and {b.shape[0]}"
        )


def check_device(value: Tensor, device: torch.device, name: str, what: str = "the images'") -> Tensor:
    """Raise ``ValueError`` unless ``value`` is on ``device`` (``what`` names whose device it is)."""
    if value.device != device:
        raise ValueError(f"{name} must be on {what} device {device}, instead got {value.device}")
    return value


def check_intrinsics(K: object, name: str = "K") -> Tensor:
    """Check camera intrinsics: ``(3, 3)`` or ``(N, 3, 3)``, finite, last row ``[0, 0, 1]``,
    positive focal lengths (hence invertible)."""
    K = check_shape(K, ("*", 3, 3), name)
    check_floating(K, name)
    if K.dim() not in (2, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (N, 3, 3), instead got {tuple(K.shape)}")
    check_finite(K, name)
    Kb = K.reshape(-1, 3, 3)
    if Kb.shape[0] == 0:
        return K
    last = Kb[:, 2]
    expected_last = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)

    def first(bad: Tensor) -> tuple[int, str]:  # the first bad entry, named as the caller knows it
        i = int(bad.nonzero()[0, 0])
        return i, f"{name}[{i}]" if K.dim() == 3 else name

    bad = ~torch.isclose(last, expected_last.expand_as(last)).all(dim=1)
    if bool(bad.any()):
        i, where = first(bad)
        raise ValueError(f"{where} must have last row [0, 0, 1], instead got {last[i].tolist()}")
    bad = Kb[:, 1, 0] != 0
    if bool(bad.any()):
        i, where = first(bad)
        raise ValueError(f"{where} must be upper triangular, instead got K[1, 0] = {Kb[i, 1, 0].item()}")
    fx, fy = Kb[:, 0, 0], Kb[:, 1, 1]
    bad = (fx <= 0) | (fy <= 0)
    if bool(bad.any()):
        i, where = first(bad)
        raise ValueError(
            f"{where} must have positive focal lengths (fx, fy > 0; a singular K is not a camera), "
            f"instead got fx={fx[i].item()}, fy={fy[i].item()}"
        )
    return K


def check_boxes(boxes: object, name: str = "boxes") -> Tensor:
    """Check ``(N, 4)`` boxes in ``(x1, y1, x2, y2)`` with ``x2 > x1`` and ``y2 > y1``."""
    boxes = check_shape(boxes, ("N", 4), name)
    check_floating(boxes, name)
    check_finite(boxes, name)
    if boxes.numel():
        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        bad = (w <= 0) | (h <= 0)
        if bool(bad.any()):
            i = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"{name} must have positive width and height (x2 > x1, y2 > y1), instead got "
                f"{boxes[i].tolist()} at index {i}"
            )
    return boxes


def _rotation_error(R: Tensor) -> Tensor:
    """``max(|R^T R - I|, |det R - 1|)`` per matrix of ``(..., 3, 3)`` ``R``, shape ``(...)``."""
    # Half precision is too coarse for the check; float32 is enough whatever the input's dtype.
    Rf = R.float() if R.dtype in (torch.float16, torch.bfloat16) else R
    eye = torch.eye(3, dtype=Rf.dtype, device=R.device)
    ortho_err = (Rf.transpose(-1, -2) @ Rf - eye).abs().amax(dim=(-1, -2))
    # Closed-form 3x3 determinant (row0 x row1 . row2): torch.linalg.det dispatches to LAPACK
    # and costs ~15 ms per call on a busy CPU, this is ~600x cheaper.
    det = (torch.linalg.cross(Rf[..., 0, :], Rf[..., 1, :], dim=-1) * Rf[..., 2, :]).sum(-1)
    return torch.maximum(ortho_err, (det - 1).abs())


def _first_bad(err: Tensor, atol: float) -> tuple[int, ...] | None:
    """The index of the largest error above ``atol``, or ``None`` when there is none."""
    if not bool((err > atol).any()):
        return None
    flat = int(torch.argmax(err))
    return tuple(int(i) for i in np.unravel_index(flat, tuple(err.shape)))


def check_rotations(R: object, name: str = "rotations", atol: float = ROTATION_ATOL) -> Tensor:
    """Check ``(N, 3, 3)`` rotation matrices: ``R^T R = I`` and ``det R = +1`` within ``atol``."""
    R = check_shape(R, ("N", 3, 3), name)
    check_floating(R, name)
    check_finite(R, name)
    if R.numel():
        err = _rotation_error(R)
        bad = _first_bad(err, atol)
        if bad is not None:
            raise ValueError(
                f"{name} must be rotation matrices (R^T R = I, det R = 1, tolerance {atol}), "
                f"instead entry {bad[0]} is off by {err[bad].item():.3g}"
            )
    return R


def check_symmetry_transforms(T: Tensor, name: str = "symmetries") -> Tensor:
    """Check ``(..., S, 4, 4)`` model-frame symmetry transforms: each a rigid transform (its
    rotation block a rotation within :data:`ROTATION_ATOL`, its last row ``[0, 0, 0, 1]``), the
    identity among the ``S`` of every set (BOP's ``models_info.json`` lists only the non-trivial
    ones; without the identity a perfect estimate is scored against a flipped pose)."""
    if T.dim() >= 3 and T.shape[-3] == 0:
        raise ValueError(f"{name} must hold at least one transform (the identity) per set, instead got shape "
                         f"{tuple(T.shape)}")
    if T.numel() == 0:
        return T
    Tf = T.float() if T.dtype in (torch.float16, torch.bfloat16) else T
    check_floating(T, name)
    check_finite(T, name)
    err = _rotation_error(Tf[..., :3, :3])
    bad = _first_bad(err, ROTATION_ATOL)
    if bad is not None:
        raise ValueError(f"the rotation blocks of {name} must be rotation matrices (R^T R = I, det R = 1, tolerance "
                         f"{ROTATION_ATOL}), instead {name}[{', '.join(map(str, bad))}] is off by "
                         f"{err[bad].item():.3g}")
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=Tf.dtype, device=T.device)
    bad = (Tf[..., 3, :] - last).abs().amax(dim=-1) > 1e-6
    if bool(bad.any()):
        index = [int(j) for j in torch.nonzero(bad)[0]]
        raise ValueError(f"{name} must be rigid transforms with last row [0, 0, 0, 1], instead {name}"
                         f"[{', '.join(map(str, index))}] has {Tf[tuple(index)][3].tolist()}")
    eye = torch.eye(4, dtype=Tf.dtype, device=T.device)
    has_identity = ((Tf - eye).abs().amax(dim=(-1, -2)) <= 1e-6).any(dim=-1).reshape(-1)
    if not bool(has_identity.all()):
        i = int(torch.nonzero(~has_identity)[0])
        where = "" if T.dim() == 3 else f" (set {i})"
        raise ValueError(f"{name} must include the identity among the transforms of each object{where}: BOP's "
                         f"models_info.json lists only the non-trivial symmetries, add np.eye(4)")
    return T
