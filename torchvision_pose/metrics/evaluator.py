"""Evaluate a pose model on a dataset: matching, every benchmark's numbers, JSON, Markdown and plots.

:class:`PoseEvaluator` is fed one image at a time with the model's outputs and the ground truth
(torchvision-style dicts, ``docs/conventions.md`` for units) and computes, per class and overall,
the YCB-Video AUCs, the LINEMOD accuracies and the BOP average recalls of
:mod:`torchvision_pose.metrics.auc`. :func:`evaluate` runs a model (any callable from images and
intrinsics to predictions) or a list of stored predictions over a dataset and does the same.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchvision_pose._checks import (
    check_boxes,
    check_finite,
    check_floating,
    check_intrinsics,
    check_positive,
    check_rotations,
    check_shape,
    check_tensor,
    is_integer,
)
from torchvision_pose.metrics import auc as _auc
from torchvision_pose.metrics import pose_errors as _pe
from torchvision_pose.objects import ObjectSet

__all__ = ["PoseEvaluator", "evaluate", "METRIC_NAMES"]

_MATCHINGS = ("score", "bop")

#: The keys of every ``overall`` / ``per_class`` entry of :meth:`PoseEvaluator.compute`, with what
#: they mean (and how the ``overall`` value is pooled).
METRIC_NAMES: dict[str, str] = {
    "auc_add": "YCB-Video AUC of ADD, 0-0.1 m (PoseCNN); overall pools all instances",
    "auc_adds": "YCB-Video AUC of ADD-S, 0-0.1 m (PoseCNN); overall pools all instances",
    "auc_add_or_adds": "YCB-Video AUC of ADD(-S) (ADD-S for symmetric objects); overall pools all instances",
    "add_0.1d": "ADD < 0.1 diameter, % (LINEMOD); overall is the mean over classes",
    "adds_0.1d": "ADD-S < 0.1 diameter, %; overall is the mean over classes",
    "add_or_adds_0.1d": "ADD(-S) < 0.1 diameter, % (LINEMOD ADD(-S)); overall is the mean over classes",
    "5cm5deg": "rotation error < 5 deg and translation error < 5 cm, %; overall is the mean over classes",
    "proj_5px": "2D projection error < 5 px, %; overall is the mean over classes",
    "bop_ar_mssd": "BOP average recall of MSSD, thresholds 0.05-0.5 diameter, %; overall pools all instances",
    "bop_ar_mspd": "BOP average recall of MSPD, thresholds 5-50 px x width/640, %; overall pools all instances",
    "bop_ar_vsd": "BOP average recall of VSD (only with a depth renderer), %; overall pools all instances",
    "bop_ar": "mean of the three BOP average recalls (only with a depth renderer), %",
    "median_rotation_error_deg": "median rotation error, degrees (inf when most instances are missed)",
    "median_rotation_error_sym_deg": "median rotation error, the smallest over the object's symmetries, degrees",
    "median_translation_error_m": "median translation error, metres (inf when most instances are missed)",
}

# The per-instance errors a ground-truth instance carries; missed instances hold inf.
_INSTANCE_ERRORS = (
    "add", "adds", "add_or_adds", "rotation_deg", "rotation_sym_deg", "translation_m", "projection_px", "mssd", "mspd"
)


def _target_value(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"{where} must have the key {key!r}, instead got keys {sorted(d)}")
    return d[key]


def _check_labels(labels: object, name: str, objects: ObjectSet) -> Tensor:
    labels = check_shape(labels, ("N",), name)
    return objects.check_labels(labels, name)


def _rows(value: Tensor, n: int, name: str) -> None:
    if value.shape[0] != n:
        raise ValueError(f"{name} must have {n} rows (one per label), instead got {value.shape[0]}")


def _as_id(value: Any, name: str) -> int:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name} must be a single integer, instead got a tensor of shape {tuple(value.shape)}")
        value = value.item()
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, instead got {type(value).__name__}")
    return int(value)


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # (E, 4), (G, 4) boxes (x1, y1, x2, y2) -> (E, G) intersection over union.
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(axis=-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(axis=-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


class PoseEvaluator:
    """Accumulate per-image predictions and ground truth; compute every benchmark's pose metrics.

    **Matching.** Detections are matched to ground-truth instances per image and per class. Of the
    detections of a class, only the ``G`` highest-scoring are candidates, ``G`` the number of
    ground-truth instances of that class in the image (this is the YCB-Video and LINEMOD rule,
    "the highest-scoring detection of the object", for ``G = 1``, and BOP's ``n_top = -1``).
    With ``matching="score"`` the candidates are paired with the instances in decreasing score,
    each to the unpaired instance whose box overlaps it most (box IoU; ties and missing boxes fall
    back to the smallest ADD(-S)); with ``matching="bop"`` each goes, BOP-style greedily, to the
    unpaired instance with the smallest ADD(-S). For ``G = 1`` both are the same. Detections of
    other classes, and those beyond the ``G`` best, are ignored (neither protocol penalises them).
    **A ground-truth instance without a detection of its class counts as a failure**: all its
    errors are infinite, it is in every denominator, never skipped.

    The BOP recalls always follow BOP's own protocol (``pose_matching.py``): the same candidates,
    re-matched at every threshold, to the unmatched instance of lowest error below the threshold.

    **Inputs** (``docs/conventions.md``; any device, stored on the CPU). Predictions: a dict or a
    list of dicts with ``labels`` ``(N,)`` int64 (1-based, as the ``ObjectSet``), ``scores``
    ``(N,)``, ``rotations`` ``(N, 3, 3)`` ``R_m2c``, ``translations`` ``(N, 3)`` metres, and
    optionally ``boxes`` ``(N, 4)``. Targets: ``labels``, ``rotations``, ``translations``,
    ``intrinsics`` ``(3, 3)``, and optionally ``boxes``, ``scene_id``, ``image_id``,
    ``image_size`` ``(H, W)`` (for BOP's MSPD scaling; default ``image_width``) and ``depth``
    ``(H, W)`` metres (for VSD, with ``render_depth``).

    Args:
        objects: the objects (points, diameters, symmetric flags, symmetries, names) in metres.
        matching: ``"score"`` or ``"bop"``, see above.
        image_width: image width (pixels) assumed for MSPD when a target has no ``image_size``.
        auc_max_threshold: end of the YCB-Video accuracy curves, metres.
        render_depth: optional renderer for VSD, ``render_depth(label, R (3, 3), t (3,), K (3, 3),
            (H, W)) -> depth (H, W)`` in metres (0 where the object is absent); without it VSD and
            ``bop_ar`` are left out (``nan``).
        vsd_delta: VSD visibility tolerance, metres (BOP: 0.015).
        device: where the errors are computed (default: CPU).
        adds_method: nearest-neighbour search of ADD-S, see :func:`~torchvision_pose.metrics.adds`.

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["box"], num_points=64)
        >>> R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 1.0]])
        >>> K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        >>> ev = PoseEvaluator(objs)
        >>> ev.update({"labels": torch.tensor([1]), "scores": torch.tensor([0.9]), "rotations": R,
        ...            "translations": t}, {"labels": torch.tensor([1]), "rotations": R,
        ...            "translations": t, "intrinsics": K})
        >>> ev.compute()["overall"]["auc_add"]
        100.0
    """

    def __init__(
        self,
        objects: ObjectSet,
        *,
        matching: str = "score",
        image_width: int = 640,
        auc_max_threshold: float = 0.1,
        render_depth: Callable[[int, Tensor, Tensor, Tensor, tuple[int, int]], Tensor] | None = None,
        vsd_delta: float = _auc.BOP_VSD_DELTA,
        device: torch.device | str | None = None,
        adds_method: str = "auto",
    ) -> None:
        if not isinstance(objects, ObjectSet):
            raise TypeError(f"objects must be an ObjectSet, instead got {type(objects).__name__}")
        if matching not in _MATCHINGS:
            raise ValueError(f"matching must be one of {_MATCHINGS}, instead got {matching!r}")
        if not (is_integer(image_width) and image_width > 0):
            raise ValueError(f"image_width must be a positive integer, instead got {image_width!r}")
        check_positive(auc_max_threshold, "auc_max_threshold")
        check_positive(vsd_delta, "vsd_delta")
        if adds_method not in _pe._ADDS_METHODS:
            raise ValueError(f"adds_method must be one of {_pe._ADDS_METHODS}, instead got {adds_method!r}")
        if render_depth is not None and not callable(render_depth):
            raise TypeError(f"render_depth must be callable, instead got {type(render_depth).__name__}")
        self.objects = objects
        self.matching = matching
        self.image_width = image_width
        self.auc_max_threshold = float(auc_max_threshold)
        self.render_depth = render_depth
        self.vsd_delta = float(vsd_delta)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.adds_method = adds_method
        self.reset()

    # ---------------------------------------------------------------------------------- feeding

    def reset(self) -> None:
        """Forget every image added so far."""
        self._images: list[dict[str, Any]] = []
        self._keys: set[tuple[int, int]] = set()
        self._warned_units = False
        self._warned_prediction_units = False
        self._result: dict[str, Any] | None = None
        self._instances: dict[str, Any] | None = None

    def __len__(self) -> int:
        return len(self._images)

    def update(
        self,
        predictions: Mapping[str, Tensor] | Sequence[Mapping[str, Tensor]],
        targets: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    ) -> None:
        """Add one image (two dicts) or a batch (two lists of dicts, one entry per image).

        Raises:
            ValueError, TypeError: a missing key, a wrong shape or dtype, labels outside the object
                set, rotations that are not rotations, or an image added twice; the message names
                the entry and the key.
        """
        if isinstance(predictions, Mapping) != isinstance(targets, Mapping):
            raise TypeError(
                "predictions and targets must both be dicts (one image) or both lists of dicts, instead got "
                f"{type(predictions).__name__} and {type(targets).__name__}"
            )
        if isinstance(predictions, Mapping):
            predictions, targets = [predictions], [targets]
        predictions, targets = list(predictions), list(targets)
        if len(predictions) != len(targets):
            raise ValueError(
                "predictions and targets must have one entry per image each, instead got "
                f"{len(predictions)} and {len(targets)}"
            )
        self._pending_keys: set[tuple[int, int]] = set()
        checked = [
            self._check_image(pred, tgt, len(self._images) + i)
            for i, (pred, tgt) in enumerate(zip(predictions, targets))
        ]
        self._check_all_rotations(checked, len(self._images))
        for im in checked:
            if im["key"] is not None:
                self._keys.add(im["key"])
        self._images.extend(checked)
        self._result = None

    @staticmethod
    def _check_all_rotations(checked: list[dict[str, Any]], first: int) -> None:
        # One check of every rotation of the call (a determinant per call, not two per image); on
        # failure the per-entry checks name the entry.
        everything = [r for im in checked for r in (im["R"], im["pred_R"])]
        if not everything:
            return
        try:
            check_rotations(torch.cat(everything), "rotations")
        except ValueError:
            for i, im in enumerate(checked):
                check_rotations(im["R"], f"targets[{first + i}]['rotations']")
                check_rotations(im["pred_R"], f"predictions[{first + i}]['rotations']")
            raise

    def _check_image(self, pred: Mapping[str, Any], tgt: Mapping[str, Any], index: int) -> dict[str, Any]:
        if not isinstance(pred, Mapping) or not isinstance(tgt, Mapping):
            raise TypeError(
                f"image {index}: predictions and targets must be dicts, instead got {type(pred).__name__} "
                f"and {type(tgt).__name__}"
            )
        w = f"targets[{index}]"
        labels = _check_labels(_target_value(tgt, "labels", w), f"{w}['labels']", self.objects)
        G = labels.shape[0]
        R = check_shape(_target_value(tgt, "rotations", w), ("N", 3, 3), f"{w}['rotations']")
        check_floating(R, f"{w}['rotations']")
        check_finite(R, f"{w}['rotations']")
        t = check_shape(_target_value(tgt, "translations", w), ("N", 3), f"{w}['translations']")
        check_floating(t, f"{w}['translations']")
        check_finite(t, f"{w}['translations']")
        _rows(R, G, f"{w}['rotations']")
        _rows(t, G, f"{w}['translations']")
        K = check_intrinsics(_target_value(tgt, "intrinsics", w), f"{w}['intrinsics']")
        if K.dim() != 2:
            raise ValueError(f"{w}['intrinsics'] must have shape (3, 3), instead got {tuple(K.shape)}")
        boxes = None
        if tgt.get("boxes") is not None:
            boxes = check_boxes(tgt["boxes"], f"{w}['boxes']")
            _rows(boxes, G, f"{w}['boxes']")
        width = self.image_width
        size = None
        if tgt.get("image_size") is not None:
            size = tuple(
                int(s)
                for s in (tgt["image_size"].tolist() if isinstance(tgt["image_size"], Tensor) else tgt["image_size"])
            )
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"{w}['image_size'] must be (H, W) with positive sizes, instead got {size}")
            width = size[1]
        depth = None
        if self.render_depth is not None:
            depth = check_shape(
                _target_value(tgt, "depth", f"{w} (VSD needs the observed depth)"), ("H", "W"), f"{w}['depth']"
            )
            check_floating(depth, f"{w}['depth']")
            check_finite(depth, f"{w}['depth']")
            if size is None:
                width = depth.shape[1]
            elif tuple(depth.shape) != size:
                raise ValueError(f"{w}['depth'] must have shape image_size {size}, instead got {tuple(depth.shape)}")
            depth = depth.detach().cpu()
        key = None
        if tgt.get("scene_id") is not None or tgt.get("image_id") is not None:
            key = (
                _as_id(tgt.get("scene_id", 0), f"{w}['scene_id']"),
                _as_id(tgt.get("image_id", 0), f"{w}['image_id']"),
            )
            if key in self._keys or key in self._pending_keys:
                raise ValueError(f"{w}: image (scene_id={key[0]}, image_id={key[1]}) was already added")
            self._pending_keys.add(key)

        p = f"predictions[{index}]"
        plabels = _check_labels(_target_value(pred, "labels", p), f"{p}['labels']", self.objects)
        E = plabels.shape[0]
        scores = check_shape(_target_value(pred, "scores", p), ("N",), f"{p}['scores']")
        check_floating(scores, f"{p}['scores']")
        check_finite(scores, f"{p}['scores']")
        pR = check_shape(_target_value(pred, "rotations", p), ("N", 3, 3), f"{p}['rotations']")
        check_floating(pR, f"{p}['rotations']")
        check_finite(pR, f"{p}['rotations']")
        pt = check_shape(_target_value(pred, "translations", p), ("N", 3), f"{p}['translations']")
        check_floating(pt, f"{p}['translations']")
        check_finite(pt, f"{p}['translations']")
        for name, v in (("scores", scores), ("rotations", pR), ("translations", pt)):
            _rows(v, E, f"{p}[{name!r}]")
        pboxes = None
        if pred.get("boxes") is not None:
            pboxes = check_tensor(pred["boxes"], f"{p}['boxes']")
            check_shape(pboxes, ("N", 4), f"{p}['boxes']")
            check_floating(pboxes, f"{p}['boxes']")
            check_finite(pboxes, f"{p}['boxes']")  # a NaN box matches nothing by overlap, silently
            _rows(pboxes, E, f"{p}['boxes']")

        if G and not self._warned_units:
            diam = self.objects.diameters.detach().cpu()[labels.detach().cpu() - 1]
            depth_m = float(t.detach().cpu().double().norm(dim=-1).median())
            if _pe._warn_on_size_over_depth(float(diam.double().median()), depth_m, "the object set's points"):
                self._warned_units = True
        if G and E and not self._warned_prediction_units:
            # Every estimate 1000x off (a BOP CSV's millimetres read as metres) scores 0 everywhere.
            est_m = float(pt.detach().cpu().double().norm(dim=-1).median())
            gt_m = float(t.detach().cpu().double().norm(dim=-1).median())
            if gt_m > 0 and not 0.01 <= est_m / gt_m <= 100:
                warnings.warn(f"{p}['translations'] are {est_m / gt_m:.3g} times as far from the camera as the "
                              f"targets' (median {est_m:.4g} against {gt_m:.4g}): predictions and targets in "
                              "different units (millimetres and metres)?", stacklevel=3)
                self._warned_prediction_units = True

        def cpu(x: Tensor | None, dtype: torch.dtype = torch.float64) -> Tensor | None:
            return None if x is None else x.detach().to("cpu", dtype)

        return {
            "key": key,
            "labels": labels.detach().cpu().long(),
            "R": cpu(R),
            "t": cpu(t),
            "K": cpu(K),
            "boxes": cpu(boxes),
            "width": width,
            "size": size,
            "depth": depth,
            "pred_labels": plabels.detach().cpu().long(),
            "scores": cpu(scores),
            "pred_R": cpu(pR),
            "pred_t": cpu(pt),
            "pred_boxes": cpu(pboxes),
        }

    # --------------------------------------------------------------------------------- computing

    def _candidates(self) -> tuple[list[dict[str, Any]], dict[str, Tensor], dict[str, Tensor]]:
        # One group per (image, class present in the ground truth): its ground-truth instances and
        # the G best-scoring detections of that class. Pairs are every (detection, instance) of a group.
        gt_parts: dict[str, list[Tensor]] = {k: [] for k in ("labels", "R", "t", "K", "width", "image")}
        pair_parts: dict[str, list[Tensor]] = {k: [] for k in ("R", "t", "gt")}
        groups: list[dict[str, Any]] = []
        gt_offset = pair_offset = 0
        for i, im in enumerate(self._images):
            G = im["labels"].shape[0]
            gt_parts["labels"].append(im["labels"])
            gt_parts["R"].append(im["R"])
            gt_parts["t"].append(im["t"])
            gt_parts["K"].append(im["K"].expand(G, 3, 3))
            gt_parts["width"].append(torch.full((G,), float(im["width"]), dtype=torch.float64))
            gt_parts["image"].append(torch.full((G,), i, dtype=torch.long))
            for c in torch.unique(im["labels"]).tolist():
                gt_idx = torch.nonzero(im["labels"] == c).squeeze(1)
                det_idx = torch.nonzero(im["pred_labels"] == c).squeeze(1)
                order = torch.sort(im["scores"][det_idx], descending=True, stable=True).indices
                det_idx = det_idx[order][: gt_idx.numel()]
                E, Gc = det_idx.numel(), gt_idx.numel()
                est = det_idx.repeat_interleave(Gc)
                gts = gt_idx.repeat(E)
                pair_parts["R"].append(im["pred_R"][est])
                pair_parts["t"].append(im["pred_t"][est])
                pair_parts["gt"].append(gts + gt_offset)
                groups.append(
                    {
                        "image": i,
                        "label": c,
                        "gt": gt_idx + gt_offset,
                        "gt_local": gt_idx,
                        "det": det_idx,
                        "scores": im["scores"][det_idx],
                        "pairs": torch.arange(pair_offset, pair_offset + E * Gc).reshape(E, Gc),
                    }
                )
                pair_offset += E * Gc
            gt_offset += G
        gt = {k: (torch.cat(v) if v else None) for k, v in gt_parts.items()}
        if gt["labels"] is None:
            gt = {
                "labels": torch.zeros(0, dtype=torch.long),
                "R": torch.zeros(0, 3, 3, dtype=torch.float64),
                "t": torch.zeros(0, 3, dtype=torch.float64),
                "K": torch.zeros(0, 3, 3, dtype=torch.float64),
                "width": torch.zeros(0, dtype=torch.float64),
                "image": torch.zeros(0, dtype=torch.long),
            }
        pairs = {
            "R": torch.cat(pair_parts["R"]) if pair_parts["R"] else torch.zeros(0, 3, 3, dtype=torch.float64),
            "t": torch.cat(pair_parts["t"]) if pair_parts["t"] else torch.zeros(0, 3, dtype=torch.float64),
            "gt": torch.cat(pair_parts["gt"]) if pair_parts["gt"] else torch.zeros(0, dtype=torch.long),
        }
        return groups, gt, pairs

    def _pair_errors(self, gt: dict[str, Tensor], pairs: dict[str, Tensor]) -> dict[str, Tensor]:
        n = pairs["gt"].shape[0]
        out = {k: torch.empty(n, dtype=torch.float64) for k in _INSTANCE_ERRORS}
        if n == 0:
            return out
        dev = self.device
        objs = self.objects
        labels = gt["labels"][pairs["gt"]]
        # Inputs were validated by update(); the unchecked float64 kernels of pose_errors do the work.
        for c in torch.unique(labels).tolist():
            idx = torch.nonzero(labels == c).squeeze(1)
            g = pairs["gt"][idx]
            Re, te = pairs["R"][idx].to(dev), pairs["t"][idx].to(dev)
            Rg, tg, K = gt["R"][g].to(dev), gt["t"][g].to(dev), gt["K"][g].to(dev)
            pts = objs.points[c - 1].detach().to(dev, torch.float64)
            S = int(objs.num_symmetries[c - 1])
            syms = objs.symmetries[c - 1, :S].detach().to(dev, torch.float64)
            values = _pe._evaluation_errors(Re, te, Rg, tg, pts, K, syms, self.adds_method)
            values["add_or_adds"] = values["adds"] if bool(objs.symmetric[c - 1]) else values["add"]
            for k, v in values.items():
                out[k][idx] = v.detach().cpu().double()
        return out

    def _match(self, groups: list[dict[str, Any]], pair_err: dict[str, Tensor], num_gt: int) -> Tensor:
        # The pair index matched to each ground-truth instance, -1 when none.
        matched = torch.full((num_gt,), -1, dtype=torch.long)
        crit = pair_err["add_or_adds"].numpy()
        for grp in groups:
            pairs = grp["pairs"]
            E, G = pairs.shape
            if E == 0:
                continue
            if E == 1 and G == 1:
                matched[grp["gt"][0]] = pairs[0, 0]
                continue
            err = crit[pairs.numpy()]  # (E, G)
            iou = np.zeros_like(err)
            im = self._images[grp["image"]]
            if self.matching == "score" and im["boxes"] is not None and im["pred_boxes"] is not None:
                iou = _box_iou(im["pred_boxes"][grp["det"]].numpy(), im["boxes"][grp["gt_local"]].numpy())
            taken = np.zeros(G, dtype=bool)
            for e in range(E):  # detections are already in decreasing score order
                free = np.nonzero(~taken)[0]
                if free.size == 0:
                    break
                # Largest IoU first (all zero under "bop"), then smallest ADD(-S), then lowest index.
                best = free[np.lexsort((free, err[e, free], -iou[e, free]))[0]]
                taken[best] = True
                matched[grp["gt"][best]] = pairs[e, best]
        return matched

    def _vsd_errors(
        self, groups: list[dict[str, Any]], gt: dict[str, Tensor], pairs: dict[str, Tensor]
    ) -> dict[int, np.ndarray]:
        # VSD of every candidate pair, (E, G, T) per group; renders each pose once.
        out: dict[int, np.ndarray] = {}
        taus = _auc.BOP_VSD_TAUS
        for gi, grp in enumerate(groups):
            E, G = grp["pairs"].shape
            if E == 0:
                continue
            im = self._images[grp["image"]]
            H, W = im["depth"].shape
            K = im["K"]
            c = grp["label"]

            def render(R: Tensor, t: Tensor) -> Tensor:
                d = self.render_depth(c, R, t, K, (H, W))
                d = check_shape(d, (H, W), "render_depth(...)")
                return d.detach().to("cpu", torch.float64)

            est_depth = [render(pairs["R"][grp["pairs"][e, 0]], pairs["t"][grp["pairs"][e, 0]]) for e in range(E)]
            gt_depth = [render(gt["R"][g], gt["t"][g]) for g in grp["gt"].tolist()]
            d_est = torch.stack([est_depth[e] for e in range(E) for _ in range(G)])
            d_gt = torch.stack([gt_depth[g] for _ in range(E) for g in range(G)])
            d_test = im["depth"].to(torch.float64).expand(E * G, H, W)
            diam = self.objects.diameters[c - 1].detach().cpu().double().expand(E * G)
            e = _pe.vsd(d_est, d_gt, d_test, K, delta=self.vsd_delta, taus=taus, diameters=diam)
            out[gi] = e.reshape(E, G, len(taus)).numpy()
        return out

    def compute(self) -> dict[str, Any]:
        """Match, compute every error, and aggregate.

        Returns:
            ``{"protocol": {...}, "num_images", "num_instances", "num_matched", "overall": {metric:
            value}, "per_class": {name: {metric: value, "num_instances", "num_matched"}}}`` with the
            metrics of :data:`METRIC_NAMES` (percentages, except the medians). Classes without a
            ground-truth instance are absent from ``per_class``; with no instance at all every
            metric is ``nan`` (with a ``RuntimeWarning``).
        """
        groups, gt, pairs = self._candidates()
        pair_err = self._pair_errors(gt, pairs)
        M = gt["labels"].shape[0]
        matched = self._match(groups, pair_err, M)
        hit = matched >= 0
        inst = {}
        for k in _INSTANCE_ERRORS:
            v = torch.full((M,), math.inf, dtype=torch.float64)
            v[hit] = pair_err[k][matched[hit]]
            inst[k] = v.numpy()
        labels = gt["labels"].numpy()
        diam = self.objects.diameters.detach().cpu().double().numpy()[labels - 1] if M else np.zeros(0)
        inst["label"] = labels
        inst["diameter"] = diam
        inst["matched"] = hit.numpy()
        inst["image"] = gt["image"].numpy()
        self._instances = inst

        # BOP groups: normalised MSSD / MSPD error matrices of every candidate pair.
        widths = gt["width"].numpy()
        bop_mssd, bop_mspd, group_labels = [], [], []
        for grp in groups:
            pi = grp["pairs"].numpy()
            d = diam[grp["gt"].numpy()][None, :]
            w = widths[grp["gt"].numpy()][None, :]
            s = grp["scores"].numpy()
            bop_mssd.append((s, pair_err["mssd"].numpy()[pi].reshape(pi.shape) / d))
            bop_mspd.append((s, pair_err["mspd"].numpy()[pi].reshape(pi.shape) * (640.0 / w)))
            group_labels.append(grp["label"])
        vsd = self._vsd_errors(groups, gt, pairs) if self.render_depth is not None else None
        group_labels_a = np.asarray(group_labels, dtype=np.int64)

        def bop_scores(sel: np.ndarray) -> dict[str, float]:
            chosen = np.nonzero(sel)[0]
            if chosen.size == 0:
                return {"bop_ar_mssd": math.nan, "bop_ar_mspd": math.nan, "bop_ar_vsd": math.nan, "bop_ar": math.nan}
            r = {
                "bop_ar_mssd": _auc.bop_average_recall([bop_mssd[i] for i in chosen], _auc.BOP_MSSD_THRESHOLDS),
                "bop_ar_mspd": _auc.bop_average_recall([bop_mspd[i] for i in chosen], _auc.BOP_MSPD_THRESHOLDS),
                "bop_ar_vsd": math.nan,
                "bop_ar": math.nan,
            }
            if vsd is not None:
                per_tau = []
                for k in range(len(_auc.BOP_VSD_TAUS)):
                    grps = []
                    for i in chosen:
                        E, G = groups[i]["pairs"].shape
                        e = vsd[i][:, :, k] if i in vsd else np.zeros((0, G))
                        grps.append((bop_mssd[i][0], e))
                    per_tau.append(_auc.bop_recalls(grps, _auc.BOP_VSD_THRESHOLDS))
                r["bop_ar_vsd"] = float(np.mean(per_tau))
                r["bop_ar"] = float(np.mean([r["bop_ar_vsd"], r["bop_ar_mssd"], r["bop_ar_mspd"]]))
            return r

        def class_scores(sel: np.ndarray) -> dict[str, float]:
            e = {k: inst[k][sel] for k in _INSTANCE_ERRORS}
            d = diam[sel]
            mt = self.auc_max_threshold
            return {
                "auc_add": _auc.ycbv_auc(e["add"], max_threshold=mt),
                "auc_adds": _auc.ycbv_auc(e["adds"], max_threshold=mt),
                "auc_add_or_adds": _auc.ycbv_auc(e["add_or_adds"], max_threshold=mt),
                "add_0.1d": _auc.add_accuracy(e["add"], d),
                "adds_0.1d": _auc.add_accuracy(e["adds"], d),
                "add_or_adds_0.1d": _auc.add_accuracy(e["add_or_adds"], d),
                "5cm5deg": _auc.rete_accuracy(e["rotation_deg"], e["translation_m"]),
                "proj_5px": _auc.projection_accuracy(e["projection_px"]),
                "median_rotation_error_deg": float(np.median(e["rotation_deg"])),
                "median_rotation_error_sym_deg": float(np.median(e["rotation_sym_deg"])),
                "median_translation_error_m": float(np.median(e["translation_m"])),
            }

        per_class: dict[str, dict[str, Any]] = {}
        for c in np.unique(labels).tolist():
            sel = labels == c
            row = class_scores(sel)
            row.update(bop_scores(group_labels_a == c))
            row["num_instances"] = int(sel.sum())
            row["num_matched"] = int(inst["matched"][sel].sum())
            per_class[self.objects.names[c - 1]] = row

        if M == 0:
            warnings.warn(
                "PoseEvaluator.compute: no ground-truth instance was added; every metric is nan",
                RuntimeWarning,
                stacklevel=2,
            )
            overall = {k: math.nan for k in METRIC_NAMES}
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                overall = class_scores(np.ones(M, dtype=bool))
            overall.update(bop_scores(np.ones(len(groups), dtype=bool)))
            # LINEMOD-style accuracies: per object, then averaged over objects.
            for k in ("add_0.1d", "adds_0.1d", "add_or_adds_0.1d", "5cm5deg", "proj_5px"):
                overall[k] = _auc.class_average({n: r[k] for n, r in per_class.items()})
        self._result = {
            "protocol": {
                "matching": self.matching,
                "auc_max_threshold_m": self.auc_max_threshold,
                "bop_mssd_thresholds": list(_auc.BOP_MSSD_THRESHOLDS),
                "bop_mspd_thresholds_px_at_640": list(_auc.BOP_MSPD_THRESHOLDS),
                "vsd": self.render_depth is not None,
                "metrics": dict(METRIC_NAMES),
            },
            "num_images": len(self._images),
            "num_instances": int(M),
            "num_matched": int(inst["matched"].sum()),
            "overall": overall,
            "per_class": per_class,
        }
        return self._result

    def instance_errors(self) -> dict[str, np.ndarray]:
        """Per ground-truth instance, in the order they were added (computing first if needed).

        Returns:
            ``(M,)`` float64 arrays ``add``, ``adds``, ``add_or_adds``, ``translation_m``, ``mssd``
            (metres), ``rotation_deg``, ``rotation_sym_deg`` (the smallest over the object's
            symmetries, :func:`~torchvision_pose.metrics.rotation_error`), ``projection_px``,
            ``mspd`` (``inf`` where missed), and
            ``label``, ``diameter``, ``matched`` (bool) and ``image`` (index in :meth:`update` order).
        """
        if self._instances is None or self._result is None:
            self.compute()
        assert self._instances is not None
        return dict(self._instances)

    # ---------------------------------------------------------------------------------- writing

    def _results(self) -> dict[str, Any]:
        return self._result if self._result is not None else self.compute()

    def write_json(self, path: str | os.PathLike) -> None:
        """Write :meth:`compute`'s dict as JSON (``nan`` as ``null``, ``inf`` as ``"inf"``)."""

        def clean(x: Any) -> Any:
            if isinstance(x, dict):
                return {str(k): clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, (float, np.floating)):
                x = float(x)
                return None if math.isnan(x) else ("inf" if math.isinf(x) else x)
            if isinstance(x, np.integer):
                return int(x)
            return x

        with open(os.fspath(path), "w") as f:
            json.dump(clean(self._results()), f, indent=2)
            f.write("\n")

    def markdown(self, digits: int = 1) -> str:
        """The per-class and overall numbers as a Markdown table (one row per class, then "all")."""
        res = self._results()
        cols = [k for k in METRIC_NAMES if not k.startswith("median")]
        if not res["protocol"]["vsd"]:
            cols = [k for k in cols if k not in ("bop_ar_vsd", "bop_ar")]

        def fmt(v: Any) -> str:
            return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"

        lines = [
            "| class | instances | " + " | ".join(cols) + " |",
            "| --- | ---: | " + " | ".join("---:" for _ in cols) + " |",
        ]
        for name, row in res["per_class"].items():
            lines.append(f"| {name} | {row['num_instances']} | " + " | ".join(fmt(row[k]) for k in cols) + " |")
        lines.append(f"| **all** | {res['num_instances']} | " + " | ".join(fmt(res["overall"][k]) for k in cols) + " |")
        return "\n".join(lines) + "\n"

    def write_markdown(self, path: str | os.PathLike, digits: int = 1) -> None:
        """Write :meth:`markdown` to ``path``."""
        with open(os.fspath(path), "w") as f:
            f.write(self.markdown(digits))

    def plot_curves(self, path: str | os.PathLike, error: str = "add", *, num_thresholds: int = 201) -> None:
        """Plot the YCB-Video accuracy-threshold curves of ``error`` (``"add"``, ``"adds"`` or
        ``"add_or_adds"``) per class and for all instances, 0 to ``auc_max_threshold`` metres, as a
        PNG (matplotlib's Agg canvas; the global backend is left alone)."""
        if error not in ("add", "adds", "add_or_adds"):
            raise ValueError(f"error must be one of ('add', 'adds', 'add_or_adds'), instead got {error!r}")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        res = self._results()
        inst = self.instance_errors()
        th = np.linspace(0.0, self.auc_max_threshold, num_thresholds)
        fig = Figure(figsize=(8, 6), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        key = f"auc_{error}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for name, row in res["per_class"].items():
                sel = inst["label"] == self.objects.label_of(name)
                ax.plot(th, _auc.accuracy_curve(inst[error][sel], th), linewidth=1, label=f"{name} ({row[key]:.1f})")
            if inst["label"].size:
                ax.plot(
                    th,
                    _auc.accuracy_curve(inst[error], th),
                    "k",
                    linewidth=2.5,
                    label=f"all ({res['overall'][key]:.1f})",
                )
        label = {"add": "ADD", "adds": "ADD-S", "add_or_adds": "ADD(-S)"}[error]
        ax.set_xlabel(f"{label} threshold (m)")
        ax.set_ylabel("accuracy (%)")
        ax.set_xlim(0.0, self.auc_max_threshold)
        ax.set_ylim(0.0, 100.0)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{label} accuracy-threshold curves (AUC in brackets)")
        ax.legend(loc="lower right", fontsize="small", ncol=2 if len(res["per_class"]) > 8 else 1)
        fig.tight_layout()
        fig.savefig(os.fspath(path), format="png")

    def write(self, out_dir: str | os.PathLike) -> dict[str, str]:
        """Write ``metrics.json``, ``metrics.md``, ``add_curves.png`` and ``adds_curves.png`` into
        ``out_dir`` (created if needed); returns their paths by kind."""
        out = os.fspath(out_dir)
        os.makedirs(out, exist_ok=True)
        paths = {
            "json": os.path.join(out, "metrics.json"),
            "markdown": os.path.join(out, "metrics.md"),
            "add_curves": os.path.join(out, "add_curves.png"),
            "adds_curves": os.path.join(out, "adds_curves.png"),
        }
        self.write_json(paths["json"])
        self.write_markdown(paths["markdown"])
        self.plot_curves(paths["add_curves"], "add")
        self.plot_curves(paths["adds_curves"], "adds")
        return paths


def _pose_rcnn_predictor(model: Any) -> Callable[[list[Tensor], list[Tensor]], Any] | None:
    """``model(images, intrinsics=Ks)`` for a ``PoseRCNN`` (which takes intrinsics as a keyword, not
    as its second argument, ``targets``); ``None`` for any other callable."""
    from torchvision_pose.models import PoseRCNN  # not at import time: models import metrics

    if not isinstance(model, PoseRCNN):
        return None
    if model.training:
        raise ValueError("model_or_predictions is a PoseRCNN in training mode, which needs targets and returns "
                         "losses; call model.eval() first")
    return lambda images, Ks: model(images, intrinsics=Ks)


def _no_estimate(target: Mapping[str, Any]) -> dict[str, Tensor]:
    """The prediction of an image without any estimate, on the target's device."""
    dev = target["labels"].device if isinstance(target.get("labels"), Tensor) else None
    f64 = dict(dtype=torch.float64, device=dev)
    return {"labels": torch.zeros(0, dtype=torch.long, device=dev), "scores": torch.zeros(0, **f64),
            "rotations": torch.zeros(0, 3, 3, **f64), "translations": torch.zeros(0, 3, **f64)}


def evaluate(
    model_or_predictions: (
        Callable[[list[Tensor], list[Tensor]], Sequence[Mapping[str, Tensor]]] | Iterable[Mapping[str, Tensor]]
    ),
    dataset: Iterable[tuple[Tensor, Mapping[str, Any]]],
    objects: ObjectSet,
    *,
    batch_size: int = 1,
    device: torch.device | str | None = None,
    out_dir: str | os.PathLike | None = None,
    **evaluator_kwargs: Any,
) -> dict[str, Any]:
    """Evaluate a model, or stored predictions, on a dataset of ``(image, target)`` pairs.

    Model-agnostic: ``model_or_predictions`` is either a callable mapping a list of images and a
    list of their ``(3, 3)`` intrinsics to a list of prediction dicts (wrap a model as
    ``lambda images, Ks: model(images, [{"intrinsics": K} for K in Ks])`` if it takes them in
    targets; put it in eval mode first), an iterable of prediction dicts, one per image, in the
    dataset's order, or a mapping from ``(scene_id, image_id)`` to an image's prediction dict (what
    :func:`~torchvision_pose.metrics.bop_results_to_predictions` returns), looked up by the targets'
    ``scene_id`` and ``image_id``: an image without an entry has no estimate (its instances are
    failures, as BOP scores them), an entry no image has is warned about. A
    :class:`~torchvision_pose.models.PoseRCNN` needs no wrapper: it is called as
    ``model(images, intrinsics=Ks)`` (in eval mode; one in training mode is refused). Targets
    lacking ``image_size`` get it from the image's shape ``(C, H, W)``.

    Args:
        model_or_predictions: the predictor, the predictions in the dataset's order, or the
            predictions keyed by ``(scene_id, image_id)``.
        dataset: iterable of ``(image (C, H, W), target dict)``.
        objects: the object set.
        batch_size: images per predictor call.
        device: where images and intrinsics go before the predictor is called (default: as they are).
        out_dir: if given, :meth:`PoseEvaluator.write` the results there.
        **evaluator_kwargs: passed to :class:`PoseEvaluator` (``matching``, ``render_depth``, ...).

    Returns:
        :meth:`PoseEvaluator.compute`'s dict.

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["box"], num_points=64)
        >>> K = torch.tensor([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])
        >>> tgt = {"labels": torch.tensor([1]), "rotations": torch.eye(3)[None],
        ...        "translations": torch.tensor([[0.0, 0.0, 1.0]]), "intrinsics": K}
        >>> oracle = lambda images, Ks: [{"labels": tgt["labels"], "scores": torch.ones(1),
        ...     "rotations": tgt["rotations"], "translations": tgt["translations"]} for _ in images]
        >>> evaluate(oracle, [(torch.zeros(3, 48, 64), tgt)], objs)["overall"]["auc_adds"]
        100.0
    """
    if not (is_integer(batch_size) and batch_size > 0):
        raise ValueError(f"batch_size must be a positive integer, instead got {batch_size!r}")
    ev = PoseEvaluator(objects, **evaluator_kwargs)

    def with_size(image: Tensor, target: Mapping[str, Any]) -> dict[str, Any]:
        t = dict(target)
        if t.get("image_size") is None and isinstance(image, Tensor) and image.dim() >= 2:
            t["image_size"] = (int(image.shape[-2]), int(image.shape[-1]))
        return t

    if callable(model_or_predictions):
        predictor = _pose_rcnn_predictor(model_or_predictions) or model_or_predictions
        batch: list[tuple[Tensor, dict[str, Any]]] = []

        def flush() -> None:
            images = [im.to(device) if device is not None else im for im, _ in batch]
            Ks = [t["intrinsics"].to(device) if device is not None else t["intrinsics"] for _, t in batch]
            with torch.inference_mode():
                preds = list(predictor(images, Ks))
            if len(preds) != len(batch):
                raise ValueError(
                    f"the predictor must return one prediction per image ({len(batch)}), instead got {len(preds)}"
                )
            ev.update(preds, [t for _, t in batch])
            batch.clear()

        for image, target in dataset:
            batch.append((image, with_size(image, target)))
            if len(batch) == batch_size:
                flush()
        if batch:
            flush()
    elif isinstance(model_or_predictions, Mapping):
        used = set()
        for i, (image, target) in enumerate(dataset):
            missing = [k for k in ("scene_id", "image_id") if k not in target]
            if missing:
                raise ValueError(f"predictions keyed by (scene_id, image_id) need both in every target, instead "
                                 f"target {i} has no {' or '.join(repr(k) for k in missing)}")
            key = (int(target["scene_id"]), int(target["image_id"]))
            used.add(key)
            pred = model_or_predictions.get(key)
            ev.update(_no_estimate(target) if pred is None else pred, with_size(image, target))
        unused = sorted(set(model_or_predictions) - used)
        if unused:
            warnings.warn(f"{len(unused)} of the {len(model_or_predictions)} predicted images are not in the dataset "
                          f"(e.g. (scene_id, image_id) {unused[:3]}): another split, or a subset of it?", stacklevel=2)
    else:
        preds_iter = iter(model_or_predictions)
        for i, (image, target) in enumerate(dataset):
            try:
                pred = next(preds_iter)
            except StopIteration:
                raise ValueError(
                    f"model_or_predictions ran out after {i} predictions; the dataset has more images"
                ) from None
            ev.update(pred, with_size(image, target))
        if next(preds_iter, None) is not None:
            raise ValueError("model_or_predictions has more predictions than the dataset has images")
    result = ev.compute()
    if out_dir is not None:
        ev.write(out_dir)
    return result
