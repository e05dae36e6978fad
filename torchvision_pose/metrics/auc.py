"""Aggregates of per-instance pose errors: areas under accuracy curves, accuracies and BOP recalls.

All scores are percentages (``0..100``), BOP's average recalls included (BOP's scripts print them
in ``[0, 1]``). Each function takes one error per ground-truth instance; a ground-truth instance
without a matching estimate carries an infinite error, which counts as a failure at every
threshold. NaN errors are rejected (they would silently count as failures or successes depending on
the comparison). An empty input gives ``nan`` with a ``RuntimeWarning``: there is no accuracy of
nothing.

Which benchmark uses which aggregate (``docs/metrics.md`` has the formulas):

* YCB-Video (PoseCNN, Xiang et al., RSS 2018): :func:`ycbv_auc` of ADD and of ADD-S, pooled over
  all instances and per class; later papers also give the AUC of ADD(-S).
* LINEMOD / Occlusion-LINEMOD (Hinterstoisser et al., ACCV 2012): :func:`add_accuracy`, ADD(-S)
  below 10% of the diameter, per object and then averaged over objects (:func:`per_class`,
  :func:`class_average`); also :func:`rete_accuracy` (5 cm 5 deg, Shotton et al., CVPR 2013) and
  :func:`projection_accuracy` (2D projection below 5 px, Brachmann et al., CVPR 2016).
* BOP 2019+ (Hodan et al., ECCV 2018 / ECCVW 2020): :func:`bop_average_recall` of MSSD, MSPD and
  VSD over the thresholds :data:`BOP_MSSD_THRESHOLDS`, :data:`BOP_MSPD_THRESHOLDS`,
  :data:`BOP_VSD_TAUS` x :data:`BOP_VSD_THRESHOLDS`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchvision_pose._checks import check_positive

__all__ = [
    "BOP_MSSD_THRESHOLDS",
    "BOP_MSPD_THRESHOLDS",
    "BOP_VSD_TAUS",
    "BOP_VSD_THRESHOLDS",
    "BOP_VSD_DELTA",
    "ycbv_auc",
    "accuracy_curve",
    "threshold_accuracy",
    "add_accuracy",
    "rete_accuracy",
    "projection_accuracy",
    "per_class",
    "class_average",
    "bop_matches",
    "bop_recalls",
    "bop_average_recall",
]

# The thresholds of BOP 2019's scripts/eval_bop19_pose.py, built as BOP builds them
# (np.arange), so that an error equal to a threshold compares exactly as in the BOP toolkit.
#: MSSD correctness thresholds, fractions of the object diameter.
BOP_MSSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: MSPD correctness thresholds in pixels for a 640-pixel-wide image (errors are scaled by
#: ``640 / image width`` before the comparison).
BOP_MSPD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))
#: VSD misalignment tolerances, fractions of the object diameter.
BOP_VSD_TAUS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: VSD correctness thresholds (VSD is in ``[0, 1]``).
BOP_VSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: VSD visibility tolerance in metres (BOP: 15 mm for all datasets but ITODD, 5 mm).
BOP_VSD_DELTA: float = 0.015


# ------------------------------------------------------------------------------------ input checks


def _as_errors(errors: Any, name: str = "errors") -> np.ndarray:
    if isinstance(errors, Tensor):
        a = errors.detach().cpu().to(torch.float64).numpy()
    else:
        try:
            a = np.asarray(errors, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"{name} must be a 1-D tensor or array of numbers, instead got {type(errors).__name__}"
            ) from e
    if a.ndim != 1:
        raise ValueError(f"{name} must have shape (N,), instead got {a.shape}")
    if np.isnan(a).any():
        raise ValueError(
            f"{name} must not hold NaN (give a missed instance an infinite error), instead got "
            f"{int(np.isnan(a).sum())} NaN entries"
        )
    if (a < 0).any():
        raise ValueError(f"{name} must be non-negative, instead got a minimum of {a.min()}")
    return a


def _thresholds(value: Any, n: int, name: str) -> np.ndarray:
    a = value.detach().cpu().to(torch.float64).numpy() if isinstance(value, Tensor) else np.asarray(value, np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a number or have shape ({n},), instead got {a.shape}")
    if np.isnan(a).any() or (a < 0).any():
        raise ValueError(f"{name} must be non-negative numbers, instead got {a.tolist()[:5]}...")
    return a


def _empty(what: str) -> float:
    warnings.warn(f"{what} of an empty set of instances is undefined: returning nan", RuntimeWarning, stacklevel=3)
    return math.nan


# ------------------------------------------------------------------------------------ YCB-Video AUC


def ycbv_auc(errors: Tensor | np.ndarray | Sequence[float], *, max_threshold: float = 0.1) -> float:
    r"""Area under the accuracy-threshold curve, exactly as the YCB-Video toolbox computes it.

    This is the PoseCNN / YCB-Video definition (Xiang et al., RSS 2018; ``plot_accuracy_keyframe.m``
    and its ``VOCap`` in the YCB-Video toolbox), for ADD or ADD-S distances in metres:

    1. errors above ``max_threshold`` (0.1 m) become infinite, i.e. failures, as do missed
       instances;
    2. the ``n`` errors are sorted, ``d_1 <= ... <= d_n``, and the accuracy at ``d_k`` is ``k / n``
       (all instances count in ``n``, failures included);
    3. the finite ``(d_k, k / n)`` are closed with ``(0, 0)`` in front and
       ``(max_threshold, m / n)`` behind (``m`` the number of finite errors), the accuracies made
       non-decreasing, and VOC-style the area is summed over the points where the distance changes,
       ``sum_i (r_i - r_{i-1}) * a_i`` (a right-endpoint step sum: a run of equal distances counts
       with the accuracy of its first member);
    4. the area is divided by ``max_threshold`` and multiplied by 100.

    Equivalently, with no ties, ``AUC = 100 / n * (sum_{k <= m} (1 - d_k / 0.1) + d_m / 0.1)``: the
    exact area under the empirical accuracy curve plus a ``d_m / (0.1 n)`` term from the toolbox's
    right-endpoint rule. It is **not** the mean of the accuracies at a few thresholds
    (``mean_j acc(d < j cm)`` for ``j = 1..10``) that some repositories report under the same name:
    that 10-point Riemann sum ignores how errors spread inside each centimetre and is several points
    away from the toolbox's number for typical error distributions.

    Args:
        errors: ``(N,)`` ADD or ADD-S distances in metres, ``inf`` for missed instances.
        max_threshold: the end of the curve, 0.1 m in the YCB-Video protocol.

    Returns:
        the area in percent, ``0..100``; ``nan`` (with a ``RuntimeWarning``) for an empty input.

    Example:
        >>> round(ycbv_auc([0.02, 0.04, 0.06, 0.08]), 9)  # (.02 * (1/4 + 2/4 + 3/4 + 1) + .02) / .1
        70.0
        >>> ycbv_auc([0.0, 0.0, float("inf"), 0.5])  # two perfect, two failures
        50.0
    """
    d = _as_errors(errors)
    max_threshold = check_positive(max_threshold, "max_threshold")
    n = d.size
    if n == 0:
        return _empty("ycbv_auc")
    d = np.sort(np.where(d > max_threshold, np.inf, d))
    accuracy = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    rec, prec = d[finite], accuracy[finite]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate(([0.0], rec, [float(max_threshold)]))
    mpre = np.maximum.accumulate(np.concatenate(([0.0], prec, [prec[-1]])))
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    area = float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]))
    return 100.0 * area / float(max_threshold)


def accuracy_curve(
    errors: Tensor | np.ndarray | Sequence[float], thresholds: Tensor | np.ndarray | Sequence[float]
) -> np.ndarray:
    """Percentage of instances with an error at most each threshold (the curve YCB-Video plots).

    Args:
        errors: ``(N,)`` errors, ``inf`` for missed instances.
        thresholds: ``(T,)`` thresholds in the unit of ``errors``.

    Returns:
        ``(T,)`` float64 array of percentages; all ``nan`` (with a warning) for an empty input.

    Example:
        >>> accuracy_curve([0.01, 0.03, float("inf")], [0.0, 0.01, 0.05]).round(2).tolist()
        [0.0, 33.33, 66.67]
    """
    d = _as_errors(errors)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if np.isnan(th).any():
        first = int(np.flatnonzero(np.isnan(th))[0])
        raise ValueError(f"thresholds must not hold NaN, instead got NaN at index {first} of {th.size}")
    if d.size == 0:
        _empty("accuracy_curve")
        return np.full(th.shape, np.nan)
    d = np.sort(d)
    return 100.0 * np.searchsorted(d, th, side="right") / d.size


# ------------------------------------------------------------------------------ threshold accuracies


def threshold_accuracy(errors: Tensor | np.ndarray | Sequence[float], threshold: float | Tensor | np.ndarray) -> float:
    """Percentage of instances whose error is strictly below ``threshold``.

    ``threshold`` is one number or one per instance (e.g. ``0.1 * diameter``). Strict, as the BOP
    toolkit's matching (``error < threshold``).

    Example:
        >>> threshold_accuracy([0.5, 1.0, 2.0, float("inf")], 1.0)
        25.0
    """
    d = _as_errors(errors)
    if d.size == 0:
        return _empty("threshold_accuracy")
    th = _thresholds(threshold, d.size, "threshold")
    return 100.0 * float(np.mean(d < th))


def add_accuracy(
    errors: Tensor | np.ndarray | Sequence[float],
    diameters: Tensor | np.ndarray | Sequence[float],
    *,
    factor: float = 0.1,
) -> float:
    """LINEMOD's ADD(-S) accuracy: percentage of instances with an error below ``factor x diameter``.

    Pass ADD errors, ADD-S errors, or :func:`~torchvision_pose.metrics.add_or_adds` errors (ADD-S for
    the objects flagged symmetric: the LINEMOD protocol's "ADD(-S)"). The LINEMOD tables give it per
    object and average over objects: ``class_average(per_class(add_accuracy, labels, e, d))``.

    Args:
        errors: ``(N,)`` distances, ``inf`` for missed instances.
        diameters: ``(N,)`` object diameters in the unit of ``errors`` (or one number).
        factor: the fraction of the diameter, 0.1 in the protocol.

    Example:
        >>> add_accuracy([0.005, 0.02], [0.1, 0.1])
        50.0
    """
    d = _as_errors(errors)
    factor = check_positive(factor, "factor")  # refused on an empty input too
    if d.size == 0:
        return _empty("add_accuracy")
    diam = _thresholds(diameters, d.size, "diameters")
    return 100.0 * float(np.mean(d < factor * diam))


def rete_accuracy(
    rotation_errors: Tensor | np.ndarray | Sequence[float],
    translation_errors: Tensor | np.ndarray | Sequence[float],
    *,
    max_degrees: float = 5.0,
    max_translation: float = 0.05,
) -> float:
    """The "5 cm 5 deg" accuracy: percentage of instances with both errors strictly below the limits.

    Args:
        rotation_errors: ``(N,)`` degrees (:func:`~torchvision_pose.metrics.rotation_error`).
        translation_errors: ``(N,)`` in the unit of ``max_translation`` (metres: 0.05 is 5 cm).
        max_degrees, max_translation: the limits.

    Example:
        >>> rete_accuracy([1.0, 6.0, 1.0], [0.01, 0.01, 0.06])
        33.33333333333333
    """
    r = _as_errors(rotation_errors, "rotation_errors")
    t = _as_errors(translation_errors, "translation_errors")
    if r.shape != t.shape:
        raise ValueError(
            f"rotation_errors and translation_errors must have the same shape, instead got {r.shape} and {t.shape}"
        )
    max_degrees = check_positive(max_degrees, "max_degrees")
    max_translation = check_positive(max_translation, "max_translation")
    if r.size == 0:
        return _empty("rete_accuracy")
    return 100.0 * float(np.mean((r < max_degrees) & (t < max_translation)))


def projection_accuracy(errors: Tensor | np.ndarray | Sequence[float], *, max_pixels: float = 5.0) -> float:
    """The "2D projection" accuracy: percentage of instances whose projection error is below 5 px.

    Example:
        >>> projection_accuracy([1.0, 4.9, 5.0, float("inf")])
        50.0
    """
    d = _as_errors(errors)
    max_pixels = check_positive(max_pixels, "max_pixels")
    if d.size == 0:
        return _empty("projection_accuracy")
    return 100.0 * float(np.mean(d < max_pixels))


def per_class(
    metric: Callable[..., float], labels: Tensor | np.ndarray | Sequence[int], *values: Any, **kwargs: Any
) -> dict[int, float]:
    """Apply an aggregate to the instances of each label separately.

    Args:
        metric: an aggregate of this module, e.g. :func:`ycbv_auc` or :func:`add_accuracy`.
        labels: ``(N,)`` integer class of each instance.
        *values: the metric's per-instance arguments, each ``(N,)``.
        **kwargs: the metric's keyword arguments.

    Returns:
        ``{label: score}`` for the labels present, in increasing label order.

    Example:
        >>> per_class(threshold_accuracy, [1, 1, 2], [0.0, 1.0, 0.0], threshold=0.5)
        {1: 50.0, 2: 100.0}
    """
    lab = labels.detach().cpu().numpy() if isinstance(labels, Tensor) else np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels must have shape (N,), instead got {lab.shape}")
    arrays = []
    for i, v in enumerate(values):
        a = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
        if a.shape[:1] != lab.shape:
            raise ValueError(
                f"values[{i}] must have {lab.shape[0]} entries (one per label), instead got shape {a.shape}"
            )
        arrays.append(a)
    return {int(c): metric(*(a[lab == c] for a in arrays), **kwargs) for c in np.unique(lab)}


def class_average(scores: Mapping[Any, float]) -> float:
    """Mean of per-class scores (the LINEMOD convention); ``nan`` with a warning when empty.

    Example:
        >>> class_average({1: 50.0, 2: 100.0})
        75.0
    """
    if len(scores) == 0:
        return _empty("class_average")
    return float(np.mean([float(v) for v in scores.values()]))


# ------------------------------------------------------------------------------------ BOP recalls


def _group(scores: Any, errors: Any, index: int) -> tuple[np.ndarray, np.ndarray]:
    s = (
        scores.detach().cpu().to(torch.float64).numpy()
        if isinstance(scores, Tensor)
        else np.asarray(scores, np.float64)
    )
    e = (
        errors.detach().cpu().to(torch.float64).numpy()
        if isinstance(errors, Tensor)
        else np.asarray(errors, np.float64)
    )
    if s.ndim != 1:
        raise ValueError(f"groups[{index}] scores must have shape (E,), instead got {s.shape}")
    if e.ndim != 2 or e.shape[0] != s.shape[0]:
        raise ValueError(f"groups[{index}] errors must have shape ({s.shape[0]}, G), instead got {e.shape}")
    if np.isnan(e).any() or np.isnan(s).any():
        raise ValueError(f"groups[{index}] must not hold NaN scores or errors")
    return s, e


def bop_matches(scores: Tensor | np.ndarray, errors: Tensor | np.ndarray, threshold: float) -> np.ndarray:
    """BOP's greedy matching of the estimates of one object in one image (``pose_matching.py``).

    Only the ``G`` highest-scoring estimates are considered (BOP's ``n_top = -1``: as many as there
    are ground-truth instances of the object in the image). In decreasing score order (ties keep
    their order), each estimate is matched to the not yet matched ground-truth instance with the
    lowest error, provided that error is strictly below ``threshold``.

    Args:
        scores: ``(E,)`` confidence of each estimate.
        errors: ``(E, G)`` error of each estimate against each ground-truth instance, normalised as
            the threshold expects (MSSD / diameter, MSPD x 640 / image width).
        threshold: the correctness threshold.

    Returns:
        ``(G,)`` int64 array: the matched estimate of each ground-truth instance, or ``-1``.

    Example:
        >>> bop_matches(np.array([0.9, 0.8]), np.array([[0.1, 0.05], [0.02, 0.3]]), 0.2).tolist()
        [1, 0]
    """
    s, e = _group(scores, errors, 0)
    G = e.shape[1]
    matched = np.full(G, -1, dtype=np.int64)
    order = np.argsort(-s, kind="stable")[:G]
    for est in order:
        row = np.where((matched < 0) & (e[est] < threshold), e[est], np.inf)
        if np.isfinite(row).any():
            matched[int(np.argmin(row))] = est
    return matched


def bop_recalls(
    groups: Iterable[tuple[Tensor | np.ndarray, Tensor | np.ndarray]], thresholds: Sequence[float]
) -> np.ndarray:
    """BOP recall at each threshold: matched ground-truth instances over all ground-truth instances.

    Each group holds the estimates and ground-truth instances of one object in one image:
    ``(scores (E,), errors (E, G))``. Every ground-truth instance is a target (``G`` per group,
    also when ``E = 0``), and the matching is :func:`bop_matches`, redone at each threshold, as in
    ``score.calc_localization_scores`` of the BOP toolkit.

    Returns:
        ``(T,)`` recalls in percent; all ``nan`` (with a warning) when there are no targets.

    Example:
        >>> bop_recalls([(np.array([0.9]), np.array([[0.1]])), (np.zeros(0), np.zeros((0, 1)))], [0.05, 0.2]).tolist()
        [0.0, 50.0]
    """
    th = np.asarray(list(thresholds), dtype=np.float64)
    if th.ndim != 1 or th.size == 0:
        raise ValueError(f"thresholds must be a non-empty sequence of numbers, instead got {thresholds!r}")
    singles: list[float] = []  # one estimate against one target: matched iff error < threshold
    tp = np.zeros(th.size, dtype=np.int64)
    targets = 0
    for i, (scores, errors) in enumerate(groups):
        s, e = _group(scores, errors, i)
        E, G = e.shape
        targets += G
        if E == 0 or G == 0:
            continue
        if G == 1:
            singles.append(float(e[int(np.argsort(-s, kind="stable")[0]), 0]))
            continue
        for k, t in enumerate(th):
            tp[k] += int((bop_matches(s, e, float(t)) >= 0).sum())
    if singles:
        tp += (np.asarray(singles)[:, None] < th[None, :]).sum(axis=0)
    if targets == 0:
        _empty("bop_recalls")
        return np.full(th.shape, np.nan)
    return 100.0 * tp / targets


def bop_average_recall(
    groups: Iterable[tuple[Tensor | np.ndarray, Tensor | np.ndarray]], thresholds: Sequence[float]
) -> float:
    """BOP's average recall: the mean of :func:`bop_recalls` over the thresholds, in percent.

    ``AR_MSSD`` uses MSSD / diameter with :data:`BOP_MSSD_THRESHOLDS`, ``AR_MSPD`` uses
    MSPD x 640 / image width with :data:`BOP_MSPD_THRESHOLDS`, and ``AR_VSD`` averages over
    :data:`BOP_VSD_TAUS` x :data:`BOP_VSD_THRESHOLDS` (call this once per tau and average).

    Example:
        >>> g = [(np.array([1.0]), np.array([[0.12]]))]
        >>> bop_average_recall(g, BOP_MSSD_THRESHOLDS)  # correct at 0.15 .. 0.5: 8 of 10
        80.0
    """
    r = bop_recalls(groups, thresholds)
    return float(np.mean(r))
