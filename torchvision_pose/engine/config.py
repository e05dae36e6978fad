"""The options of a training run, as one dataclass: one source of truth for flags, YAML and records.

Every field of :class:`TrainConfig` is a ``tvpose train`` flag (``batch_size`` is
``--batch-size``) and a key of the optional YAML file (either spelling, ``batch_size`` or
``batch-size``). The resolved configuration is printed at the start of a run, written to the run
folder as ``config.yaml`` and stored, as plain types, in every checkpoint.

This module never reads a file: the CLI reads the YAML file and hands its mapping to
:meth:`TrainConfig.from_dict`.

Example:
    >>> cfg = TrainConfig.from_dict({"batch-size": 4, "iterations": 10})
    >>> cfg.batch_size, cfg.iterations
    (4, 10)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "TrainConfig",
    "DATASET_KINDS",
    "OPTIMIZERS",
    "LR_SCHEDULES",
    "TRAINABLE",
    "AMP_DTYPES",
    "POSE_LOSSES",
    "add_config_arguments",
    "config_from_sources",
    "config_to_yaml",
    "RESUME_SAFE_FIELDS",
    "parse_key_values",
]

DATASET_KINDS = ("synthetic", "bop", "ycbv")
OPTIMIZERS = ("sgd", "adamw")
LR_SCHEDULES = ("multistep", "cosine", "constant")
TRAINABLE = ("all", "pose", "detector")
AMP_DTYPES = ("auto", "bf16", "fp16")
# == torchvision_pose.models.POSE_LOSSES (a test checks it), written out so that building the
# CLI's parser does not import torchvision.
POSE_LOSSES = ("points", "symmetric", "corners", "points+corners", "symmetric+corners")


def _opt(default: Any, help: str, *, choices: tuple[str, ...] | None = None, metavar: str | None = None,
         group: str = "run", nargs: str | None = None) -> Any:
    meta = {"help": help, "choices": choices, "metavar": metavar, "group": group, "nargs": nargs}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class TrainConfig:
    """Every option of ``tvpose train``; field names are the flags and the YAML keys.

    Lengths are in metres, image sizes in pixels, steps are optimizer iterations (one global
    batch each). See ``docs/training.md`` for a walk-through.
    """

    # ---- data
    dataset: str = _opt("synthetic", "dataset kind: a BOP folder, a YCB-Video folder, or a synthetic "
                        "BOP-format dataset of the built-in demo objects generated before training",
                        choices=DATASET_KINDS, group="data")
    data: str | None = _opt(None, "dataset root (BOP: the folder holding models/ and the split folders; "
                            "synthetic: where to generate it, default OUTPUT/data)", metavar="DIR", group="data")
    split: str = _opt("train", "training split (BOP: e.g. train_pbr; YCB-Video: an image set of ROOT/image_sets "
                      "such as train or keyframe, a list file, data_syn or all)", group="data")
    val_split: str | None = _opt("test", "split evaluated periodically and at the end ('none' to skip)",
                                 group="data")
    val_max_images: int | None = _opt(None, "evaluate on at most this many images of the val split",
                                      metavar="N", group="data")
    augment: bool = _opt(True, "photometric augmentation of training images (colour jitter, noise)",
                         group="data")
    synthetic_images: int = _opt(64, "synthetic dataset: images of the training split", metavar="N",
                                 group="data")
    synthetic_test_images: int | None = _opt(None, "synthetic dataset: images of the val split (default: a "
                                             "quarter of --synthetic-images, at least 4)", metavar="N",
                                             group="data")
    synthetic_size: list[int] = _opt([320, 240], "synthetic dataset: image width and height",
                                     metavar="W H", group="data", nargs="2")
    synthetic_sampler: str = _opt("tabletop", "synthetic dataset: scene sampler", choices=("tabletop", "full"),
                                  group="data")
    # ---- model
    model: str = _opt("posercnn_resnet18_fpn", "model builder of torchvision_pose.models", group="model")
    non_local: bool = _opt(True, "non-local attention block in the pose head", group="model")
    rotation: str = _opt("quat", "rotation representation of the pose head", choices=("quat", "6d"),
                         group="model")
    pose_parameterization: str = _opt("roi", "pose codes: in the RoI's virtual camera (the paper's) or direct "
                                      "(egocentric rotation, image-plane offset, log depth; the ablation's "
                                      "baseline)", choices=("roi", "direct"), group="model")
    pose_depth_prior: str = _opt("image", "the RoI codes' depth prior: from the box's area in the image, or in the "
                                 "RoI camera (free of the off-axis stretch that reads objects near the image's "
                                 "edges as nearer)", choices=("image", "roi"), group="model")
    pose_loss: str = _opt("points", "pose loss: point matching, its symmetric variant, corner "
                          "reprojection, or a sum", choices=POSE_LOSSES, group="model")
    class_agnostic: bool = _opt(False, "one pose output shared by all classes instead of one per class",
                                group="model")
    pose_rois_per_image: int | None = _opt(None, "RoIs per image the pose head trains on (builder default if unset)",
                                           metavar="N", group="model")
    pose_gt_jitter: int | None = _opt(None, "jittered copies of each ground-truth box added to the pose "
                                      "head's training RoIs (builder default if unset)", metavar="N", group="model")
    min_size: int | None = _opt(None, "shorter image side the model resizes to (builder default if unset)",
                                metavar="PX", group="model")
    max_size: int | None = _opt(None, "longer image side limit of the resize (builder default if unset)",
                                metavar="PX", group="model")
    weights: str | None = _opt(None, "pretrained weights of the whole model (a weights enum name)", group="model")
    weights_backbone: str | None = _opt(None, "pretrained backbone weights (a torchvision weights enum name, "
                                        "e.g. ResNet18_Weights.IMAGENET1K_V1); none by default", group="model")
    model_kwargs: dict[str, Any] = _opt({}, "further keyword arguments of the builder, KEY=VALUE "
                                        "(values parsed as YAML)", metavar="KEY=VALUE", group="model", nargs="*")
    init: str | None = _opt(None, "initial weights: a tvpose checkpoint (e.g. the detector stage before a "
                            "pose-only stage; same architecture and objects), or the state_dict file of a "
                            "torchvision Faster R-CNN with the same backbone and len(objects) + 1 classes "
                            "(its detector part is loaded)", metavar="CKPT", group="model")
    trainable: str = _opt("all", "which parameters train; the rest are frozen", choices=TRAINABLE,
                          group="model")
    feature_cache: int = _opt(0, "with --trainable pose: compute the frozen detector's features of every "
                              "training image N times (N augmented draws) before training and train the pose "
                              "branch on them, on jittered ground-truth boxes (0: off)", metavar="N",
                              group="model")
    # ---- optimisation
    optimizer: str = _opt("sgd", "optimizer", choices=OPTIMIZERS, group="optim")
    lr: float = _opt(0.01, "peak learning rate", group="optim")
    momentum: float = _opt(0.9, "SGD momentum (AdamW: beta1)", group="optim")
    weight_decay: float = _opt(1e-4, "weight decay", group="optim")
    lr_schedule: str = _opt("multistep", "learning-rate schedule after the warm-up", choices=LR_SCHEDULES,
                            group="optim")
    warmup_iters: int = _opt(100, "linear warm-up length in iterations (capped at a tenth of the run)",
                             metavar="N", group="optim")
    warmup_factor: float = _opt(0.001, "learning-rate factor at the start of the warm-up", group="optim")
    milestones: list[float] = _opt([0.67, 0.89], "multistep: fractions of the run where the LR is "
                                   "multiplied by --gamma", metavar="F", group="optim", nargs="*")
    gamma: float = _opt(0.1, "multistep: LR factor at each milestone", group="optim")
    clip_grad_norm: float | None = _opt(None, "clip the gradients' global L2 norm to this value",
                                        metavar="NORM", group="optim")
    batch_size: int = _opt(2, "images per optimizer step and process (the global batch is "
                           "batch_size x processes)", metavar="N", group="optim")
    epochs: int | None = _opt(None, "training length in epochs, passes over the training images (with "
                              "--feature-cache N too, not over its N draws of each; one of --epochs, --iterations)",
                              metavar="N", group="optim")
    iterations: int | None = _opt(None, "training length in optimizer iterations (default: 12 epochs)",
                                  metavar="N", group="optim")
    amp: bool = _opt(False, "automatic mixed precision (bf16/fp16 on GPU, bf16 on CPU)", group="optim")
    amp_dtype: str = _opt("auto", "AMP dtype (auto: bf16 where supported, else fp16 on GPU)",
                          choices=AMP_DTYPES, group="optim")
    # ---- run
    output: str = _opt("runs/train", "run folder: config, checkpoint, logs", metavar="DIR")
    resume: str | None = _opt(None, "continue from OUTPUT/checkpoint.pt (or the given checkpoint, in its "
                              "folder unless --output is given) with the same results as an uninterrupted "
                              "run", metavar="CKPT")
    device: str = _opt("auto", "device: auto, cpu, cuda or cuda:N (torchrun: one GPU per process)")
    workers: int = _opt(2, "data-loading worker processes", metavar="N")
    seed: int = _opt(0, "seed of the model initialisation, the data order and augmentation")
    log_every: int = _opt(10, "write losses to TensorBoard/CSV every N iterations", metavar="N")
    checkpoint_every: int = _opt(500, "save a checkpoint every N iterations (and at the end)", metavar="N")
    eval_every: int = _opt(0, "evaluate every N iterations (0: only at the end)", metavar="N")
    progress: bool = _opt(True, "show a progress bar")
    ddp_find_unused: bool = _opt(False, "DDP: look for parameters without a gradient each step (needed only "
                                 "by models whose forward skips trainable parts)")

    # ------------------------------------------------------------------ (de)serialisation

    @classmethod
    def from_dict(cls, mapping: Mapping[str, Any]) -> TrainConfig:
        """Build from a mapping whose keys are field names, with ``-`` or ``_``.

        Unknown keys raise ``ValueError`` naming them and the known keys; values are checked
        against the field types (see :meth:`validate`).
        """
        if not isinstance(mapping, Mapping):
            raise TypeError(f"a configuration must be a mapping of option -> value, instead got "
                            f"{type(mapping).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, Any] = {}
        for key, value in mapping.items():
            name = str(key).replace("-", "_")
            if name not in known:
                raise ValueError(f"unknown option {key!r}; known options: {sorted(known)}")
            values[name] = _coerce(name, value, _field_types()[name])
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (str, int, float, bool, None, lists, dicts): safe in a checkpoint."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with some fields changed."""
        return TrainConfig.from_dict({**self.to_dict(), **changes})

    def validate(self) -> None:
        """Raise ``ValueError`` for inconsistent options (names the option and the value)."""
        for name, choices in (("dataset", DATASET_KINDS), ("optimizer", OPTIMIZERS), ("pose_loss", POSE_LOSSES),
                              ("rotation", ("quat", "6d")),
                              ("pose_parameterization", ("roi", "direct")), ("pose_depth_prior", ("image", "roi")),
                              ("synthetic_sampler", ("tabletop", "full")),
                              ("lr_schedule", LR_SCHEDULES), ("trainable", TRAINABLE), ("amp_dtype", AMP_DTYPES)):
            value = getattr(self, name)
            if value not in choices:
                raise ValueError(f"{name} must be one of {choices}, instead got {value!r}")
        if self.pose_parameterization == "direct" and self.pose_depth_prior != "image":
            raise ValueError(f"pose_depth_prior={self.pose_depth_prior!r} applies to pose_parameterization='roi'; the "
                             "direct codes have no depth prior")
        if self.epochs is not None and self.iterations is not None:
            raise ValueError(f"give one of epochs and iterations, instead got epochs={self.epochs} and "
                             f"iterations={self.iterations}")
        for name in ("batch_size", "log_every", "checkpoint_every", "synthetic_images"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, instead got {getattr(self, name)}")
        if self.pose_gt_jitter is not None and self.pose_gt_jitter < 0:
            raise ValueError(f"pose_gt_jitter must be >= 0, instead got {self.pose_gt_jitter}")
        for name in ("epochs", "iterations", "val_max_images", "synthetic_test_images", "pose_rois_per_image",
                     "min_size", "max_size"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, instead got {value}")
        if self.feature_cache and self.trainable != "pose":
            raise ValueError(f"feature_cache needs trainable='pose' (only a frozen detector's features can be "
                             f"cached), instead got trainable={self.trainable!r}")
        for name in ("eval_every", "workers", "warmup_iters", "feature_cache"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, instead got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, instead got {self.lr}")
        for name in ("lr", "clip_grad_norm"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, instead got {value}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, instead got {self.weight_decay}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum must be in [0, 1) (SGD momentum, AdamW beta1), instead got {self.momentum}")
        if not 0 <= self.warmup_factor <= 1:
            raise ValueError(f"warmup_factor must be in [0, 1], instead got {self.warmup_factor}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1] (the factor of each milestone), instead got {self.gamma}")
        self._check_weights()
        if any(not 0 < m < 1 for m in self.milestones) or list(self.milestones) != sorted(self.milestones):
            raise ValueError(f"milestones must be increasing fractions of the run in (0, 1), instead got "
                             f"{self.milestones}")
        if len(self.synthetic_size) != 2 or min(self.synthetic_size) < 16:
            raise ValueError(f"synthetic_size must be [width, height] of at least 16 px, instead got "
                             f"{self.synthetic_size}")
        if self.dataset in ("bop", "ycbv") and not self.data:
            raise ValueError(f"dataset {self.dataset!r} needs its root folder: give data (--data DIR)")

    def _check_weights(self) -> None:
        # A wrong weights name is a KeyError deep in the builder, after the data is rendered.
        enums = _WEIGHT_ENUMS.get(self.model)
        if enums is None:  # an unknown builder: build_model names it
            return
        from torchvision import models

        for name, enum_name in (("weights", enums[0]), ("weights_backbone", enums[1])):
            value = getattr(self, name)
            if value is None:
                continue
            if enum_name is None:
                raise ValueError(f"{name}: model {self.model} has no torchvision detector weights, instead got "
                                 f"{value!r} (give weights_backbone, or another model)")
            enum = getattr(models.detection, enum_name, None) or getattr(models, enum_name)
            try:
                enum.verify(value)
            except (KeyError, TypeError, ValueError):
                example = f"{enum_name}.{next(iter(enum.__members__))}"
                raise ValueError(f"{name} must name an entry of {enum_name} (model {self.model}), such as "
                                 f"{example!r}, instead got {value!r}") from None

    def builder_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of the model builder this configuration asks for (plain types;
        the ObjectSet is passed separately). Options left unset are omitted so that the builder's
        defaults apply."""
        kwargs: dict[str, Any] = {
            "non_local": self.non_local,
            "rotation_repr": self.rotation,
            "pose_parameterization": self.pose_parameterization,
            "pose_depth_prior": self.pose_depth_prior,
            "pose_loss": self.pose_loss,
            "class_agnostic_pose": self.class_agnostic,
        }
        for name in ("pose_rois_per_image", "pose_gt_jitter", "min_size", "max_size", "weights",
                     "weights_backbone"):
            if getattr(self, name) is not None:
                kwargs[name] = getattr(self, name)
        kwargs.update(self.model_kwargs)
        return kwargs


# The torchvision weights enums of each builder: (detector ``weights``, ``weights_backbone``).
_WEIGHT_ENUMS = {
    "posercnn_resnet18_fpn": (None, "ResNet18_Weights"),
    "posercnn_mobilenet_v3_large_fpn": ("FasterRCNN_MobileNet_V3_Large_FPN_Weights", "MobileNet_V3_Large_Weights"),
    "posercnn_resnet50_fpn": ("FasterRCNN_ResNet50_FPN_Weights", "ResNet50_Weights"),
    "posercnn_resnet50_fpn_v2": ("FasterRCNN_ResNet50_FPN_V2_Weights", "ResNet50_Weights"),
}

# Options that may change when a run is resumed without changing its results up to that point.
RESUME_SAFE_FIELDS = frozenset({
    "output", "resume", "device", "workers", "log_every", "eval_every", "checkpoint_every",
    "progress", "val_max_images", "data", "ddp_find_unused",
    "init",  # the starting weights, which a resume replaces by the checkpoint's
})


def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainConfig)


def _split_optional(tp: Any) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if (typing.get_origin(tp) in (typing.Union, types.UnionType)) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return tp, False


_NONE_WORDS = ("none", "null", "")


def _coerce(name: str, value: Any, tp: Any) -> Any:
    # YAML and flags both end here, so a value means the same whichever way it came.
    base, optional = _split_optional(tp)
    if value is None or (optional and isinstance(value, str) and value.lower() in _NONE_WORDS):
        if optional:
            return None
        raise ValueError(f"option {name} must not be empty, instead got {value!r}")
    origin = typing.get_origin(base)
    if origin is list:
        (item,) = typing.get_args(base)
        if isinstance(value, (str, int, float)):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"option {name} must be a list, instead got {value!r}")
        return [_coerce(name, v, item) for v in value]
    if origin is dict:
        if isinstance(value, (list, tuple)):  # KEY=VALUE strings from the command line
            value = parse_key_values(value, name)
        if not isinstance(value, Mapping):
            raise TypeError(f"option {name} must be a mapping, instead got {value!r}")
        return {str(k): _plain(v) for k, v in value.items()}
    if base is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1", "false", "no", "off", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise TypeError(f"option {name} must be true or false, instead got {value!r}")
    if base is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)) or (
                isinstance(value, str) and not value.strip().lstrip("-").isdigit()):
            raise TypeError(f"option {name} must be an integer, instead got {value!r}")
        return int(value)
    if base is float:
        if isinstance(value, bool):
            raise TypeError(f"option {name} must be a number, instead got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise TypeError(f"option {name} must be a number, instead got {value!r}") from None
    if base is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise TypeError(f"option {name} must be a string, instead got {value!r}")
        return str(value)
    return value


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"configuration values must be plain types, instead got {type(value).__name__}: {value!r}")


def parse_key_values(items: Iterable[str], name: str = "model_kwargs") -> dict[str, Any]:
    """Parse ``KEY=VALUE`` strings, each value as a YAML scalar or list (``3``, ``true``, ``[1, 2]``).

    Example:
        >>> parse_key_values(["trainable_backbone_layers=3", "box_score_thresh=0.5"])
        {'trainable_backbone_layers': 3, 'box_score_thresh': 0.5}
    """
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"{name} entries must be KEY=VALUE, instead got {item!r}")
        key, text = item.split("=", 1)
        out[key.strip()] = _plain(yaml.safe_load(text))
    return out


# ---------------------------------------------------------------------------------- flags


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser, *, exclude: Iterable[str] = ()) -> None:
    """Add one flag per :class:`TrainConfig` field to ``parser``, grouped as in ``--help``.

    Every flag defaults to ``argparse.SUPPRESS``, so the parsed namespace holds only what the
    user typed; :func:`config_from_sources` layers it over the YAML file and the defaults.
    """
    titles = {"data": "data", "model": "model", "optim": "optimisation", "run": "run"}
    groups = {key: parser.add_argument_group(title) for key, title in titles.items()}
    hints = _field_types()
    defaults = TrainConfig()
    skip = set(exclude)
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip:
            continue
        meta = f.metadata
        base, optional = _split_optional(hints[f.name])
        default = getattr(defaults, f.name)
        shown = " ".join(map(str, default)) if isinstance(default, list) else default
        help_text = f"{meta['help']} (default: {shown})" if default not in (None, {}, []) else meta["help"]
        kwargs: dict[str, Any] = {"default": argparse.SUPPRESS, "help": help_text, "dest": f.name}
        if base is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = str
            if meta["choices"]:
                kwargs["choices"] = meta["choices"]
            if meta["metavar"]:
                kwargs["metavar"] = meta["metavar"] if meta["nargs"] != "2" else tuple(meta["metavar"].split())
            if meta["nargs"] == "2":
                kwargs["nargs"] = 2
            elif meta["nargs"]:
                kwargs["nargs"] = meta["nargs"]
        if f.name == "resume":
            kwargs["nargs"] = "?"
            kwargs["const"] = "last"
        groups[meta["group"]].add_argument(_flag(f.name), **kwargs)


def config_from_sources(*layers: Mapping[str, Any] | None) -> TrainConfig:
    """Merge option mappings, later layers winning (e.g. checkpoint, YAML file, typed flags),
    over the defaults, and validate.

    Example:
        >>> config_from_sources({"lr": 0.1, "epochs": 2}, {"lr": "0.02"}).lr
        0.02
    """
    merged: dict[str, Any] = {}
    for layer in layers:
        if layer is None:
            continue
        if not isinstance(layer, Mapping):
            raise TypeError(f"a configuration layer must be a mapping, instead got {type(layer).__name__}")
        seen: dict[str, str] = {}
        for key, value in layer.items():
            name = str(key).replace("-", "_")
            if name in seen:
                raise ValueError(f"option {name} is given twice in one source, as {seen[name]!r} and {key!r}")
            seen[name] = str(key)
            merged[name] = value
    return TrainConfig.from_dict(merged)


def config_to_yaml(cfg: TrainConfig) -> str:
    """The configuration as YAML text whose keys are the flag names (``batch_size`` for
    ``--batch-size``), loadable again with ``tvpose train --config``."""
    import yaml

    return yaml.safe_dump(cfg.to_dict(), sort_keys=False, default_flow_style=None)
