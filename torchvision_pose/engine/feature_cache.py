"""Training the pose branch on cached detector features (``feature_cache``).

In a pose-only stage (``trainable="pose"``) the backbone, FPN, RPN and box branch are frozen, so
every step recomputes the same features of the same images, and on a CPU that is most of the
step. :func:`cache_pose_features` computes them once: per training image (and per augmented
draw, ``copies``), the FPN levels the pose pooler reads (``roi_heads.pose_roi_pool``'s
``featmap_names``), flattened into one float16 tensor, with the targets in the resized image's
frame. The image is resized as in training (a multi-scale ``min_size`` draws one scale per
draw). :class:`PoseBranchOnFeatures` is the model :func:`~torchvision_pose.engine.trainer.fit`
then trains: it pools jittered ground-truth boxes (``pose_gt_jitter`` copies per box; the box
branch's proposals are not computed) from the cached levels and returns the pose loss.

What changes against the uncached stage: the pose RoIs are jittered ground truth only (no RPN
proposals), and each image is seen with ``copies`` fixed augmentations instead of a new one per
step. Memory: ``C * sum(h_l * w_l) * 2`` bytes per image and copy, e.g. 0.5 MB for a 64-channel
FPN at 256x192 and 13 MB for the default 256 channels at 640x480 (:attr:`FeatureCache.nbytes`);
the whole cache is in host memory (in each process of a distributed run), so
:func:`cache_pose_features` checks it against the memory available after the first image.

Example:
    >>> from torchvision_pose.models import posercnn_resnet18_fpn
    >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
    >>> model = posercnn_resnet18_fpn(objects=objects, min_size=64, max_size=64, pose_gt_jitter=2)
    >>> target = {"boxes": torch.tensor([[8.0, 8.0, 40.0, 40.0]]), "labels": torch.tensor([1]),
    ...           "rotations": torch.eye(3)[None], "translations": torch.tensor([[0.0, 0.0, 0.5]]),
    ...           "intrinsics": torch.tensor([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])}
    >>> cache = cache_pose_features(model, [(torch.rand(3, 64, 64), target)])
    >>> features, t = cache[0]
    >>> features.dtype, sorted(t)[:3]
    (torch.float16, ['boxes', 'feature_shapes', 'image_size'])
    >>> sorted(PoseBranchOnFeatures(model)([features], [t]))
    ['loss_pose']
"""

from __future__ import annotations

import math
import os
import sys
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import Dataset

from torchvision_pose.engine.data import seeded
from torchvision_pose.engine.errors import FeatureCacheTooLargeError
from torchvision_pose.objects import ObjectSet  # noqa: F401  (the doctest's namespace)

__all__ = ["FeatureCache", "PoseBranchOnFeatures", "cache_pose_features", "check_pose_gt_jitter", "POSE_TARGET_KEYS"]

#: Target keys the pose loss reads; the cache keeps only these (plus its own two).
POSE_TARGET_KEYS = ("boxes", "labels", "rotations", "translations", "intrinsics")


class FeatureCache(Dataset):
    """Cached pose-pooler features and resized targets: item ``i`` is ``(features, target)``.

    ``features`` is ``(C * sum_l h_l * w_l,)`` (the levels flattened and concatenated, in the
    pooler's level order); ``target`` holds :data:`POSE_TARGET_KEYS` in the resized image's frame,
    ``image_size`` ``(2,)`` (height, width before padding) and ``feature_shapes`` ``(L, 2)``.
    """

    def __init__(self, items: list[tuple[Tensor, dict[str, Tensor]]], level_names: Sequence[str], channels: int
                 ) -> None:
        self.items = items
        self.level_names = list(level_names)
        self.channels = int(channels)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> tuple[Tensor, dict[str, Tensor]]:
        return self.items[index]

    @property
    def nbytes(self) -> int:
        """Bytes held by the cached features."""
        return sum(f.numel() * f.element_size() for f, _ in self.items)


def _pose_pooler(model: nn.Module) -> Any:
    roi_heads = getattr(model, "roi_heads", None)
    pooler = getattr(roi_heads, "pose_roi_pool", None)
    if pooler is None:
        raise ValueError(f"model must be a PoseRCNN with a pose branch (roi_heads.pose_roi_pool), instead got "
                         f"{type(model).__name__} without one")
    return pooler


@torch.no_grad()
def cache_pose_features(model: nn.Module, dataset: Any, *, copies: int = 1, seed: int = 0,
                        device: torch.device | str | None = None, dtype: torch.dtype = torch.float16,
                        progress: bool = False, max_bytes: int | None = None) -> FeatureCache:
    """Run the frozen part of ``model`` once over ``dataset`` and keep what the pose branch needs.

    Args:
        model: a :class:`~torchvision_pose.models.PoseRCNN`; its ``transform`` and ``backbone`` run
            in eval mode (the model's mode is restored afterwards).
        dataset: ``(image, target)`` items, targets with :data:`POSE_TARGET_KEYS`.
        copies: draws per image; item ``c * len(dataset) + i`` is draw ``c`` of image ``i``, read
            under the seed ``(seed, c, i)`` so that random augmentation differs between draws and
            is the same in every run.
        seed: the base seed of the draws.
        device: where the backbone runs (default: the model's device); the cache is on the CPU.
        dtype: storage dtype of the features (float16 halves the memory; the pose branch computes
            in float32).
        progress: print a line every 10 % of the images.
        max_bytes: the most the cache may hold; after each image its size is estimated as the
            items so far plus the largest one's size for each item still to come, and a larger one
            raises :class:`~torchvision_pose.engine.errors.FeatureCacheTooLargeError` (a
            ``MemoryError``) before the rest is computed. Default: the host memory available now
            (``MemAvailable``), shared by the node's processes (torchrun's ``LOCAL_WORLD_SIZE``);
            none where unknown.

    Returns:
        the :class:`FeatureCache`.

    Raises:
        FeatureCacheTooLargeError: the estimated cache is over ``max_bytes``.
        ValueError: an image's features are not finite in ``dtype`` (beyond float16's 65504, or
            nan/inf from the backbone), named by its dataset index.
    """
    if isinstance(copies, bool) or not isinstance(copies, int) or copies < 1:
        raise ValueError(f"copies must be an int >= 1, instead got {copies!r}")
    names = list(_pose_pooler(model).featmap_names)
    device = torch.device(device) if device is not None else next(model.parameters()).device
    if max_bytes is None:
        max_bytes = _available_memory()
        if max_bytes is not None:
            max_bytes //= max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    was_training = model.training
    model.eval()
    model.transform.train()  # resized as in training; the backbone runs in eval mode
    items: list[tuple[Tensor, dict[str, Tensor]]] = []
    held_bytes = largest = 0
    channels = 0
    n = len(dataset)
    total = copies * n
    try:
        for c in range(copies):
            for i in range(n):
                with seeded(((seed * 1_000_003 + c) * 1_000_003 + i) % (1 << 31)):
                    image, target = dataset[i]
                    missing = [k for k in POSE_TARGET_KEYS if k not in target]
                    if missing:
                        raise ValueError(f"dataset item {i}: the target lacks {missing} (the pose loss needs "
                                         f"{list(POSE_TARGET_KEYS)}), instead it has {sorted(target)}")
                    target = {k: target[k].to(device) for k in POSE_TARGET_KEYS}
                    images, (resized,) = model.transform([image.to(device)], [target])  # its scale is drawn
                features = model.backbone(images.tensors)
                if isinstance(features, Tensor):
                    features = OrderedDict([("0", features)])
                if not items:
                    names = _present_levels(names, features)
                levels = [features[name][0] for name in names]
                channels = levels[0].shape[0]
                flat = torch.cat([lv.reshape(-1) for lv in levels]).to("cpu", dtype)
                if not bool(torch.isfinite(flat).all()):
                    _refuse_non_finite(levels, dtype, i, c)
                entry = {k: resized[k].cpu() for k in POSE_TARGET_KEYS}
                entry["image_size"] = torch.tensor(images.image_sizes[0], dtype=torch.int64)
                entry["feature_shapes"] = torch.tensor([list(lv.shape[-2:]) for lv in levels], dtype=torch.int64)
                items.append((flat, entry))
                item_bytes = flat.numel() * flat.element_size()
                held_bytes += item_bytes
                largest = max(largest, item_bytes)
                if max_bytes is not None:
                    # Each item's size counts (a multi-scale min_size draws larger ones later).
                    _check_size(held_bytes, largest, total - len(items), total, max_bytes)
                done = len(items)
                if progress and (done == total or done % max(1, total // 10) == 0):
                    print(f"feature cache: {done}/{total} images", file=sys.stderr, flush=True)
    finally:
        model.train(was_training)
    return FeatureCache(items, names, channels)


def _refuse_non_finite(levels: Sequence[Tensor], dtype: torch.dtype, index: int, copy: int) -> None:
    """Raise for features that are not finite in the storage dtype: out of its range, or already so."""
    peak = max(float(lv.detach().abs().max()) for lv in levels)
    where = f"feature_cache: dataset item {index} (draw {copy})"
    if math.isfinite(peak):
        raise ValueError(f"{where}: the backbone's features reach {peak:.4g}, beyond the largest {dtype} "
                         f"({torch.finfo(dtype).max:.4g}) the cache stores: cache in a wider dtype "
                         "(cache_pose_features(dtype=torch.bfloat16 or torch.float32)) or train the pose stage "
                         "without a cache (feature_cache: 0)")
    raise ValueError(f"{where}: the backbone's features are not finite (nan or inf) before caching: the "
                     "detector's weights or the image are broken")


def _available_memory() -> int | None:
    """Bytes of host memory available now (Linux's ``MemAvailable``, else the free pages), or
    ``None`` where neither is known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def _check_size(held_bytes: int, item_bytes: int, remaining: int, items: int, max_bytes: int) -> None:
    """Refuse a cache whose items so far (``held_bytes``) and ``remaining`` more of the largest
    item so far (``item_bytes``) would exceed ``max_bytes``."""
    need = held_bytes + item_bytes * remaining
    if need > max_bytes:
        raise FeatureCacheTooLargeError(
            f"feature_cache: the cache would hold about {need / 2**30:.1f} GiB (up to {item_bytes / 2**20:.2f} MiB per "
            f"image and draw x {items} draws), more than the {max_bytes / 2**30:.1f} GiB of memory it may use: lower "
            f"min_size/max_size or fpn_out_channels, use fewer images or copies (feature_cache), or train the "
            f"pose stage without a cache")


def _present_levels(names: Sequence[str], features: Mapping[str, Tensor]) -> list[str]:
    """The pooler's levels that the backbone returns, in the backbone's order, as
    ``MultiScaleRoIAlign`` reads them (torchvision's MobileNetV3-FPN lists ``"0"``-``"3"`` and
    returns ``"0"``, ``"1"`` and ``"pool"``)."""
    present = [n for n in features if n in names]
    if not present:
        raise ValueError(f"the backbone returns none of the pose pooler's levels {list(names)}, instead it returns "
                         f"{list(features)}")
    return present


def check_pose_gt_jitter(model: nn.Module) -> None:
    """Raise unless ``model``'s pose branch draws jittered ground-truth RoIs, the only RoIs a
    :class:`PoseBranchOnFeatures` has (call it before the minutes of :func:`cache_pose_features`)."""
    jitter = int(getattr(model.roi_heads, "pose_gt_jitter", 0))
    if jitter < 1:
        raise ValueError(f"training on cached features uses jittered ground-truth boxes only: pose_gt_jitter "
                         f"must be >= 1, instead got {jitter}")


class PoseBranchOnFeatures(nn.Module):
    """The pose branch of a model, run on cached features: ``forward(features, targets)`` -> ``{"loss_pose"}``.

    Shares its modules with ``model`` (training this trains ``model.roi_heads``' pose branch).
    Each step's RoIs are ``pose_gt_jitter`` jittered copies of every ground-truth box, at most
    ``pose_rois_per_image`` per image (as :meth:`~torchvision_pose.models.PoseRoIHeads.select_pose_samples`
    without proposals).

    Args:
        model: a :class:`~torchvision_pose.models.PoseRCNN` whose ``roi_heads.pose_gt_jitter`` is at least 1.
        level_names: the cached levels, in order (:attr:`FeatureCache.level_names`; default the pose
            pooler's ``featmap_names``, which is what the cache holds when the backbone returns them all).
    """

    def __init__(self, model: nn.Module, level_names: Sequence[str] | None = None) -> None:
        super().__init__()
        pooler = _pose_pooler(model)
        check_pose_gt_jitter(model)
        self.roi_heads = model.roi_heads
        self.level_names = list(pooler.featmap_names if level_names is None else level_names)

    def _levels(self, features: Sequence[Tensor], targets: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        per_image: list[list[Tensor]] = []
        for flat, t in zip(features, targets):
            shapes = t["feature_shapes"].tolist()
            if len(shapes) != len(self.level_names):
                raise ValueError(f"cached features have {len(shapes)} levels, instead of the {len(self.level_names)} "
                                 f"this branch was given ({self.level_names}; pass the cache's level_names)")
            sizes = [h * w for h, w in shapes]
            channels = flat.numel() // sum(sizes)
            if channels * sum(sizes) != flat.numel():
                raise ValueError(f"cached features of {flat.numel()} values do not split into levels "
                                 f"{shapes} of equal channels")
            chunks = torch.split(flat.float(), [channels * s for s in sizes])
            per_image.append([c.view(channels, h, w) for c, (h, w) in zip(chunks, shapes)])
        levels: dict[str, Tensor] = OrderedDict()
        for li, name in enumerate(self.level_names):
            maps = [im[li] for im in per_image]
            height = max(m.shape[-2] for m in maps)
            width = max(m.shape[-1] for m in maps)
            levels[name] = torch.stack([m if m.shape[-2:] == (height, width)
                                        else F.pad(m, (0, width - m.shape[-1], 0, height - m.shape[-2]))
                                        for m in maps])
        return levels

    def forward(self, features: list[Tensor], targets: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        if len(features) != len(targets):
            raise ValueError(f"features and targets must have one entry per image, instead got {len(features)} "
                             f"and {len(targets)}")
        heads = self.roi_heads
        levels = self._levels(features, targets)
        image_shapes = [(int(t["image_size"][0]), int(t["image_size"][1])) for t in targets]
        empty = [t["boxes"].new_zeros((0, 4)) for t in targets]
        no_labels = [t["labels"].new_zeros((0,)) for t in targets]
        rois, matched = heads.select_pose_samples(empty, no_labels, no_labels, targets, image_shapes)
        pooled = heads.pose_roi_pool(levels, rois, image_shapes)
        rot_codes, trans_codes = heads.pose_predictor(heads.pose_head(pooled))
        return {"loss_pose": heads._pose_loss(rot_codes, trans_codes, rois, matched, targets)}
