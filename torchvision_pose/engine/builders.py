"""Models by builder name: build one for a run, rebuild one from a checkpoint.

A checkpoint stores the builder's name, its keyword arguments (plain types) and the ObjectSet;
:func:`model_from_checkpoint` calls the same builder again and loads the weights, so no pickled
module is ever needed. Only the ``posercnn_*`` builders of :mod:`torchvision_pose.models` can be
named (a checkpoint cannot make the engine call an arbitrary function).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any
from unittest import mock

import torch
from torch import nn

from torchvision_pose.engine.checkpoint import check_compatible
from torchvision_pose.engine.errors import IncompatibleCheckpointError
from torchvision_pose.objects import ObjectSet

__all__ = ["BUILDERS", "build_model", "model_from_checkpoint", "load_model_weights", "load_trained_model",
           "load_detector_weights", "rebuild_model", "skip_weight_downloads"]

#: The builders a run or a checkpoint may name.
BUILDERS = (
    "posercnn_resnet18_fpn",
    "posercnn_mobilenet_v3_large_fpn",
    "posercnn_resnet50_fpn",
    "posercnn_resnet50_fpn_v2",
)


def build_model(name: str, objects: ObjectSet, kwargs: Mapping[str, Any] | None = None) -> nn.Module:
    """``torchvision_pose.models.<name>(objects=objects, **kwargs)``.

    ``weights_backbone`` defaults to ``None`` here (no download unless asked for): the builders'
    own defaults for it are ImageNet weights.

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(100, 3) * 0.1], names=["a"], num_points=16)
        >>> m = build_model("posercnn_resnet18_fpn", objs, {"fpn_out_channels": 16})
        >>> type(m).__name__
        'PoseRCNN'
    """
    from torchvision_pose import models

    if name not in BUILDERS:
        raise ValueError(f"model must be one of {BUILDERS}, instead got {name!r}")
    kwargs = {"weights_backbone": None, **dict(kwargs or {})}
    try:
        return getattr(models, name)(objects=objects, **kwargs)
    except TypeError as e:
        raise TypeError(f"{name}: {e} (builder arguments given: {sorted(kwargs)})") from e


class _NotDownloaded(dict):
    """Stands for pretrained weights that a rebuild does not fetch (a checkpoint replaces them)."""


# skip_weight_downloads: the threads inside the block (a thread-local depth), and how many are;
# the patches are installed while any thread is inside and act only for those threads.
_SKIPPING = threading.local()
_PATCH_LOCK = threading.Lock()
_patch_users = 0
_patches: list[Any] = []


def _skipping() -> bool:
    return getattr(_SKIPPING, "depth", 0) > 0


def _install_patches() -> list[Any]:
    from torchvision.models._api import WeightsEnum

    from torchvision_pose.models import pose_rcnn

    get_state_dict = WeightsEnum.get_state_dict
    load = nn.Module.load_state_dict
    load_detector = pose_rcnn._load_detector_weights

    def get_state_dict_unless_skipping(self: Any, *args: Any, **kwargs: Any) -> Mapping[str, Any]:
        return _NotDownloaded() if _skipping() else get_state_dict(self, *args, **kwargs)

    def load_unless_placeholder(module: nn.Module, state_dict: Mapping[str, Any], *args: Any, **kwargs: Any):
        if isinstance(state_dict, _NotDownloaded):
            return torch.nn.modules.module._IncompatibleKeys([], [])
        return load(module, state_dict, *args, **kwargs)

    def detector_weights_unless_placeholder(model: nn.Module, state_dict: Mapping[str, Any], *args: Any) -> None:
        if not isinstance(state_dict, _NotDownloaded):
            load_detector(model, state_dict, *args)

    patches = [mock.patch.object(WeightsEnum, "get_state_dict", get_state_dict_unless_skipping),
               mock.patch.object(nn.Module, "load_state_dict", load_unless_placeholder),
               mock.patch.object(pose_rcnn, "_load_detector_weights", detector_weights_unless_placeholder)]
    for patch in patches:
        patch.start()
    return patches


@contextlib.contextmanager
def skip_weight_downloads() -> Iterator[None]:
    """Build models as if their torchvision weights (``weights``, ``weights_backbone``) had been
    loaded, without fetching them: the architecture is the pretrained one (``FrozenBatchNorm2d``,
    the frozen early stages, COCO's ``eps``), the weights stay at their initialisation.

    For rebuilding a model whose checkpoint holds all of its weights (a resume, an ``--init``,
    an evaluation), on a machine that may be offline. Building without the weights instead would
    give another architecture (``BatchNorm2d``, every stage trainable). Inside the block,
    ``WeightsEnum.get_state_dict`` returns a placeholder that ``load_state_dict`` skips. Only the
    calling thread is affected (other threads load weights as usual meanwhile), and everything is
    restored on leaving the block, also on an exception.
    """
    global _patch_users, _patches
    with _PATCH_LOCK:
        if _patch_users == 0:
            _patches = _install_patches()
        _patch_users += 1
    depth = getattr(_SKIPPING, "depth", 0)
    _SKIPPING.depth = depth + 1
    try:
        yield
    finally:
        _SKIPPING.depth = depth
        with _PATCH_LOCK:
            _patch_users -= 1
            if _patch_users == 0:
                for patch in reversed(_patches):
                    patch.stop()
                _patches = []


def rebuild_model(name: str, objects: ObjectSet, kwargs: Mapping[str, Any] | None = None) -> nn.Module:
    """:func:`build_model` for a model whose weights will all be loaded from a checkpoint: the
    architecture its ``weights``/``weights_backbone`` give, nothing downloaded
    (:func:`skip_weight_downloads`)."""
    kwargs = dict(kwargs or {})
    if kwargs.get("weights") is None and kwargs.get("weights_backbone") is None:
        return build_model(name, objects, kwargs)
    with skip_weight_downloads():
        return build_model(name, objects, kwargs)


def load_model_weights(model: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """``model.load_state_dict(state_dict)`` with an error that lists what does not fit."""
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    shapes = [f"{k} {tuple(state_dict[k].shape)} instead of {tuple(own[k].shape)}" for k in own
              if k in state_dict and isinstance(own[k], torch.Tensor) and isinstance(state_dict[k], torch.Tensor)
              and own[k].shape != state_dict[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing entries (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected entries (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"{len(shapes)} entries of another shape (e.g. {shapes[:3]})")
        raise IncompatibleCheckpointError(f"the weights of {source} do not fit the model: " + "; ".join(parts))
    model.load_state_dict(dict(state_dict))


def model_from_checkpoint(checkpoint: Mapping[str, Any], *, device: torch.device | str = "cpu",
                          expected_objects: ObjectSet | None = None, source: str = "checkpoint") -> nn.Module:
    """Rebuild the model a checkpoint was saved from, with its weights, in eval mode.

    Args:
        checkpoint: a dict from :func:`~torchvision_pose.engine.checkpoint.load_checkpoint`.
        device: where the model goes.
        expected_objects: if given, the checkpoint's ObjectSet must be this one (else
            :class:`IncompatibleCheckpointError` says what differs).
        source: how to name the checkpoint in messages (its path).
    """
    if expected_objects is not None:
        check_compatible(checkpoint, objects=expected_objects, source=source)
    # Cloned: the model's buffers are loaded in place and must not write into the checkpoint dict.
    objects = ObjectSet.from_dict({k: (v.clone() if isinstance(v, torch.Tensor) else v)
                                   for k, v in checkpoint["objects"].items()})
    model = rebuild_model(checkpoint["builder"], objects, checkpoint["builder_kwargs"])
    load_model_weights(model, checkpoint["model"], source)
    return model.to(device).eval()


def load_trained_model(path: str | os.PathLike, *, device: torch.device | str = "cpu",
                       score_threshold: float | None = None) -> tuple[nn.Module, ObjectSet, dict[str, Any]]:
    """Load a checkpoint file safely and rebuild its model (eval mode, on ``device``).

    Args:
        path: a checkpoint written by ``tvpose train`` (or a run folder holding ``checkpoint.pt``).
        device: where the model goes.
        score_threshold: if given and lower than the model's box score threshold, lowers it so
            that detections down to this score come out.

    Returns:
        ``(model, objects, checkpoint)``.
    """
    from torchvision_pose.engine.checkpoint import load_checkpoint

    p = Path(path)
    if p.is_dir() and (p / "checkpoint.pt").exists():
        p = p / "checkpoint.pt"
    ckpt = load_checkpoint(p)
    model = model_from_checkpoint(ckpt, device=device, source=f"checkpoint {p}")
    if score_threshold is not None and hasattr(model, "roi_heads"):
        model.roi_heads.score_thresh = min(float(model.roi_heads.score_thresh), float(score_threshold))
    objects = getattr(model, "objects", None)
    return model, objects if isinstance(objects, ObjectSet) else ObjectSet.from_dict(ckpt["objects"]), ckpt


# Entries a torchvision Faster R-CNN's state_dict does not have: the pose branch and the objects.
_POSE_PREFIXES = ("roi_heads.pose_", "roi_heads.objects.")


def load_detector_weights(model: nn.Module, state_dict: Mapping[str, torch.Tensor],
                          source: str = "detector weights") -> None:
    """Load the ``state_dict`` of a torchvision Faster R-CNN (same backbone, ``len(objects) + 1``
    classes) into the detector part of a PoseRCNN; the pose branch keeps its initialisation.

    Raises:
        IncompatibleCheckpointError: entries other than the pose branch's are missing, unexpected
            or of another shape (the message lists them).
    """
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict and not k.startswith(_POSE_PREFIXES)]
    unexpected = [k for k in state_dict if k not in own]
    shapes = [f"{k} {tuple(v.shape)} instead of {tuple(own[k].shape)}" for k, v in state_dict.items()
              if k in own and isinstance(v, torch.Tensor) and v.shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing entries (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected entries (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"{len(shapes)} entries of another shape (e.g. {shapes[:3]}; the box predictor must "
                         f"score len(objects) + 1 classes)")
        raise IncompatibleCheckpointError(f"{source} do not fit the model's detector: " + "; ".join(parts))
    model.load_state_dict(dict(state_dict), strict=False)
