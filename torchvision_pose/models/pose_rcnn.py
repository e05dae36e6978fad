"""PoseRCNN: torchvision's Faster R-CNN with a 6D pose branch, its builders and helpers.

:class:`PoseRCNN` subclasses :class:`~torchvision.models.detection.FasterRCNN` the way torchvision's
``MaskRCNN`` does: same backbone, RPN and box branch, with :class:`~torchvision_pose.models.PoseRoIHeads`
(a pose branch beside the box branch) and :class:`~torchvision_pose.models.PoseRCNNTransform`
(which resizes the intrinsics with the image). It owns an :class:`~torchvision_pose.ObjectSet`
(buffers, saved in the ``state_dict``) and a :class:`~torchvision_pose.ops.PoseCoder`; the number of
classes is ``len(objects) + 1``.

Inputs (``docs/conventions.md`` for frames and units):

* training: ``model(images, targets)`` with per-image ``boxes`` ``(N, 4)``, ``labels`` ``(N,)``
  int64, ``rotations`` ``(N, 3, 3)`` (``R_m2c``), ``translations`` ``(N, 3)`` (``t_m2c``, metres) and
  ``intrinsics`` ``(3, 3)`` (pixels); returns the loss dict with ``loss_pose`` beside torchvision's
  losses;
* inference: ``model(images, intrinsics=K)`` with one ``(3, 3)`` shared by all images, an
  ``(N, 3, 3)`` tensor or a list of ``(3, 3)``, or ``model(images, targets)`` with targets holding
  ``intrinsics``; returns per image ``boxes``, ``labels``, ``scores``, ``rotations`` ``(N, 3, 3)``,
  ``quaternions`` ``(N, 4)`` (wxyz) and ``translations`` ``(N, 3)`` (metres).

Builders: :func:`posercnn_resnet50_fpn`, :func:`posercnn_resnet50_fpn_v2`,
:func:`posercnn_mobilenet_v3_large_fpn` (initialised from torchvision's Faster R-CNN weights if
asked) and :func:`posercnn_resnet18_fpn`, a small CPU-friendly model. :func:`add_pose_head` turns
a trained torchvision Faster R-CNN into a PoseRCNN with identical detections;
:func:`set_trainable` freezes the detector or the pose branch.
"""

import copy
import inspect
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any, Callable, Optional, Union

import torch
from torch import Tensor, nn
from torchvision.models import MobileNet_V3_Large_Weights, ResNet18_Weights, ResNet50_Weights
from torchvision.models.detection import (
    FasterRCNN,
    FasterRCNN_MobileNet_V3_Large_FPN_Weights,
    FasterRCNN_ResNet50_FPN_V2_Weights,
    FasterRCNN_ResNet50_FPN_Weights,
)
from torchvision.models.detection._utils import overwrite_eps
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import (
    BackboneWithFPN,
    _mobilenet_extractor,
    _resnet_fpn_extractor,
    _validate_trainable_layers,
)
from torchvision.models.detection.faster_rcnn import FastRCNNConvFCHead, _default_anchorgen
from torchvision.models.detection.generalized_rcnn import GeneralizedRCNN
from torchvision.models.detection.rpn import RPNHead
from torchvision.models.mobilenetv3 import mobilenet_v3_large
from torchvision.models.resnet import resnet18, resnet50
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops import misc as misc_nn_ops
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from torchvision_pose._checks import check_boxes, check_device, check_intrinsics, check_tensor
from torchvision_pose.models.pose_heads import BoxOnlyPosePredictor, PoseHead, PosePredictor
from torchvision_pose.models.roi_heads import PoseRoIHeads, _box_predictor_classes, check_pose_targets
from torchvision_pose.models.transform import PoseRCNNTransform
from torchvision_pose.objects import ObjectSet
from torchvision_pose.ops import AllLevelsRoIAlign, PoseCoder

__all__ = [
    "PoseRCNN",
    "posercnn_resnet50_fpn",
    "posercnn_resnet50_fpn_v2",
    "posercnn_mobilenet_v3_large_fpn",
    "posercnn_resnet18_fpn",
    "add_pose_head",
    "set_trainable",
]

_TRAINABLE = ("all", "pose", "detector")


# ------------------------------------------------------------------------------------------------
# shared pieces
# ------------------------------------------------------------------------------------------------


def _check_objects(objects: object) -> ObjectSet:
    if not isinstance(objects, ObjectSet):
        raise TypeError(f"objects must be an ObjectSet, instead got {type(objects).__name__}")
    if len(objects) == 0:
        raise ValueError("objects must hold at least one object, instead got an empty ObjectSet")
    return objects


#: What ``FasterRCNN`` does with its ``**kwargs``: hands them to ``GeneralizedRCNNTransform``,
#: which uses these and drops any other without a word.
_TRANSFORM_KWARGS = ("size_divisible", "fixed_size", "_skip_resize")


def _check_detector_kwargs(kwargs: Mapping[str, Any]) -> None:
    """Refuse keyword arguments that ``FasterRCNN`` would pass on to its transform and that the
    transform would ignore (a misspelt option, e.g. ``fpn_out_channel``, would change nothing)."""
    named = set(inspect.signature(FasterRCNN.__init__).parameters) - {"self", "backbone", "num_classes", "kwargs"}
    unknown = sorted(k for k in kwargs if k not in named | set(_TRANSFORM_KWARGS))
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {unknown}: not an option of PoseRCNN, FasterRCNN or its "
                        "transform (nothing would use them)")


def _resolve_num_classes(objects: ObjectSet, num_classes: Optional[int]) -> int:
    """``num_classes`` comes from the object set; an explicit value must agree with it."""
    if num_classes is not None and num_classes != objects.num_classes:
        raise ValueError(
            f"num_classes must be len(objects) + 1 = {objects.num_classes} (it comes from the ObjectSet), "
            f"instead got {num_classes}"
        )
    return objects.num_classes


def _build_pose_branch(
    out_channels: int,
    featmap_names: list[str],
    objects: ObjectSet,
    *,
    pose_roi_pool: Optional[nn.Module],
    pose_head: Optional[nn.Module],
    pose_predictor: Optional[nn.Module],
    pose_roi_output_size: Optional[int],
    pose_roi_all_levels: bool,
    rotation_repr: str,
    pose_parameterization: str,
    pose_depth_prior: str,
    non_local: bool,
    non_local_channels: int,
    non_local_scale: bool,
    pose_head_channels: int,
    pose_representation_size: int,
    class_agnostic_pose: bool,
    box_only_pose: bool,
) -> dict[str, Any]:
    """The pose-branch keyword arguments of :class:`PoseRoIHeads`, with the default modules."""
    size = pose_roi_output_size
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 1):
        raise ValueError(f"pose_roi_output_size must be a positive int or None, instead got {size!r}")
    if size is not None and box_only_pose:
        raise ValueError(f"pose_roi_output_size={size} sizes the default pose RoI pooler, instead got "
                         "box_only_pose=True, which pools 1x1 and uses no feature; leave pose_roi_output_size unset")
    if size is not None and pose_roi_pool is not None:
        raise ValueError(f"pose_roi_output_size={size} sizes the default pose RoI pooler, instead got a given "
                         f"pose_roi_pool ({type(pose_roi_pool).__name__}); set its output_size instead")
    if not isinstance(pose_roi_all_levels, bool):
        raise ValueError(f"pose_roi_all_levels must be a bool, instead got {pose_roi_all_levels!r}")
    if pose_roi_all_levels and (box_only_pose or pose_roi_pool is not None):
        given = "box_only_pose=True" if box_only_pose else f"a given pose_roi_pool ({type(pose_roi_pool).__name__})"
        raise ValueError(f"pose_roi_all_levels=True builds the default pose RoI pooler, instead got {given}; pass "
                         "AllLevelsRoIAlign as pose_roi_pool instead")
    coder = PoseCoder(rotation_repr, pose_parameterization, pose_depth_prior)
    head_scales = isinstance(pose_head, PoseHead) and pose_head.has_non_local and pose_head.non_local.use_scale
    if non_local_scale and (box_only_pose or (pose_head is not None and not head_scales)):
        given = "box_only_pose=True" if box_only_pose else f"a given pose_head ({type(pose_head).__name__})"
        raise ValueError(f"non_local_scale=True configures the default PoseHead's non-local block, instead got "
                         f"{given}; build the head with PoseHead(..., non_local_scale=True) instead")
    if box_only_pose:
        if pose_head is not None or (
            pose_predictor is not None and not isinstance(pose_predictor, BoxOnlyPosePredictor)
        ):
            raise ValueError(
                "box_only_pose=True builds its own pose head and predictor, instead got "
                f"pose_head={type(pose_head).__name__}, pose_predictor={type(pose_predictor).__name__}"
            )
        # The box-only pose uses no feature: a 1x1 pooling keeps the branch's cost negligible.
        if pose_roi_pool is None:
            pose_roi_pool = MultiScaleRoIAlign(featmap_names=featmap_names, output_size=1, sampling_ratio=1)
        pose_head = nn.Flatten(start_dim=1)
        if pose_predictor is None:  # a given one is kept: PoseRoIHeads checks its rotation_dim
            pose_predictor = BoxOnlyPosePredictor(coder.rotation_dim)
    if class_agnostic_pose and pose_predictor is not None and not getattr(pose_predictor, "class_agnostic", False):
        raise ValueError(f"class_agnostic_pose=True builds the default pose predictor, instead got a given "
                         f"per-class pose_predictor ({type(pose_predictor).__name__}); build it with "
                         "class_agnostic=True instead")
    if pose_roi_pool is None and pose_roi_all_levels:
        pose_roi_pool = AllLevelsRoIAlign(featmap_names, output_size=size or 14, sampling_ratio=2)
    if pose_roi_pool is None:
        pose_roi_pool = MultiScaleRoIAlign(featmap_names=featmap_names, output_size=size or 14, sampling_ratio=2)
    if pose_head is None:
        output_size = getattr(pose_roi_pool, "output_size", (14, 14))
        if isinstance(output_size, (tuple, list)) and len(set(output_size)) != 1:
            raise ValueError(
                f"pose_roi_pool.output_size must be square for the default PoseHead, instead got "
                f"{tuple(output_size)}; pass a pose_head built for that size"
            )
        resolution = output_size[0] if isinstance(output_size, (tuple, list)) else int(output_size)
        pose_head = PoseHead(
            out_channels,
            resolution,
            non_local=non_local,
            non_local_channels=non_local_channels,
            non_local_scale=non_local_scale,
            conv_channels=pose_head_channels,
            representation_size=pose_representation_size,
        )
    elif not non_local and isinstance(pose_head, PoseHead) and pose_head.has_non_local:
        raise ValueError("non_local=False contradicts the given pose_head, which holds a non-local block")
    if pose_predictor is None:
        in_features = getattr(pose_head, "out_channels", pose_representation_size)
        pose_predictor = PosePredictor(
            in_features, objects.num_classes, rotation_dim=coder.rotation_dim, class_agnostic=class_agnostic_pose
        )
    return {
        "pose_roi_pool": pose_roi_pool,
        "pose_head": pose_head,
        "pose_predictor": pose_predictor,
        "objects": objects,
        "pose_coder": coder,
    }


def _attach_intrinsics(
    targets: Optional[list[dict[str, Tensor]]],
    intrinsics: Optional[Union[Tensor, list[Tensor]]],
    num_images: int,
) -> Optional[list[dict[str, Tensor]]]:
    """Targets with ``intrinsics`` added per image (new dicts; the caller's are not modified)."""
    if intrinsics is None:
        return targets
    Ks: list[Tensor] = []
    if isinstance(intrinsics, Tensor):
        if intrinsics.dim() == 2:
            Ks = [intrinsics for _ in range(num_images)]
        else:
            Ks = list(intrinsics.unbind(0))
    else:
        Ks = intrinsics
    out: list[dict[str, Tensor]] = []
    for i in range(num_images):
        data: dict[str, Tensor] = {}
        if targets is not None:
            for k, v in targets[i].items():
                data[k] = v
        data["intrinsics"] = Ks[i]
        out.append(data)
    return out


def _check_intrinsics_argument(intrinsics: object, targets: object, num_images: int,
                               device: Optional[torch.device] = None) -> None:
    if intrinsics is None:
        return
    if isinstance(targets, (list, tuple)) and any(isinstance(t, dict) and "intrinsics" in t for t in targets):
        raise ValueError(
            "intrinsics must be given once, either as model(images, intrinsics=K) or in the targets, "
            "instead got both"
        )
    if isinstance(targets, (list, tuple)) and len(targets) != num_images:
        raise ValueError(f"targets must have one entry per image ({num_images}), instead got {len(targets)}")
    if isinstance(intrinsics, Tensor):
        if device is not None:  # first: the value checks below would compute on the other device
            check_device(intrinsics, device, "intrinsics")
        K = check_intrinsics(intrinsics, "intrinsics")
        if K.dim() == 3 and K.shape[0] != num_images:
            raise ValueError(
                f"intrinsics must have shape (3, 3) or ({num_images}, 3, 3) (one per image), "
                f"instead got {tuple(K.shape)}"
            )
    elif isinstance(intrinsics, (list, tuple)):
        if len(intrinsics) != num_images:
            raise ValueError(
                f"intrinsics must have one (3, 3) entry per image ({num_images}), instead got {len(intrinsics)}"
            )
        for i, K in enumerate(intrinsics):
            K = check_tensor(K, f"intrinsics[{i}]")
            if device is not None:
                check_device(K, device, f"intrinsics[{i}]")
            K = check_intrinsics(K, f"intrinsics[{i}]")
            if K.dim() != 2:
                raise ValueError(f"intrinsics[{i}] must have shape (3, 3), instead got {tuple(K.shape)}")
    else:
        raise TypeError(
            f"intrinsics must be a (3, 3) or (N, 3, 3) tensor or a list of (3, 3) tensors, instead got "
            f"{type(intrinsics).__name__}"
        )


def _norm_modules(module: nn.Module) -> list[nn.Module]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------


class PoseRCNN(FasterRCNN):
    """Faster R-CNN with a 6D object pose branch (Mei, Ding and Jiang, "Object 6D Pose Estimation
    with Non-local Attention").

    The detector is torchvision's ``FasterRCNN`` unchanged; the pose branch (``roi_heads.pose_*``,
    see :class:`PoseRoIHeads`) pools 14x14 FPN features per RoI (``pose_roi_output_size``),
    applies a non-local block and a small conv/FC head (:class:`PoseHead`) and regresses per-class
    pose codes in the RoI's virtual camera (:class:`PosePredictor`), decoded into ``R_m2c`` and
    ``t_m2c`` by a :class:`PoseCoder`.

    Args:
        backbone: as ``FasterRCNN`` (needs ``out_channels``).
        objects: the objects to detect; label ``k + 1`` is ``objects`` entry ``k``.
        num_classes: optional; if given it must be ``len(objects) + 1``. ``None`` if a
            ``box_predictor`` is passed.
        pose_roi_pool, pose_head, pose_predictor: custom pose modules (defaults: a
            ``pose_roi_output_size`` square ``MultiScaleRoIAlign`` on the box pooler's levels,
            :class:`PoseHead`, :class:`PosePredictor`).
        pose_roi_output_size: side of the default pose RoI pooler's output (``None``: 14). 7
            takes about a quarter of the multiply-adds per detection (20 against 78 MMAC: the
            non-local block's affinity is 49x49 instead of 196x196; :class:`PoseHead`).
        pose_roi_all_levels: the default pose RoI pooler reads every RoI from all of the box
            pooler's levels and keeps the per-position maximum
            (:class:`~torchvision_pose.ops.AllLevelsRoIAlign`, a parameter-free form of PANet's
            adaptive feature pooling) instead of one level chosen by the box's size
            (torchvision's ``MultiScaleRoIAlign``).
            On small images the size rule puts every object on the finest level; this lets the
            head see the coarser levels too. Costs one ``roi_align`` per level. On the tabletop
            benchmark (objects 14-65 px) it was worse than the default (``docs/training.md``).
        rotation_repr: ``"quat"`` (default) or ``"6d"``.
        pose_parameterization: ``"roi"`` (default: codes in the RoI's virtual camera, the paper's
            normalization) or ``"direct"`` (egocentric rotation, image-plane offset and log depth,
            the ablation's naive baseline); see :class:`~torchvision_pose.ops.PoseCoder`.
        pose_depth_prior: the RoI codes' depth prior: ``"image"`` (default: from the box's area in
            the image) or ``"roi"`` (from its area in the RoI camera, free of the off-axis stretch
            that makes the image prior read objects near the image's edges as nearer;
            :func:`~torchvision_pose.ops.encode_pose`).
        non_local: use the non-local block in the default head (``False``: the ablation).
        non_local_channels: the non-local block's ``inter_channels``.
        non_local_scale: divide the non-local affinities by ``sqrt(non_local_channels)``
            (default ``False``, the paper's formula; see :class:`~torchvision_pose.ops.NonLocalBlock2d`).
        pose_head_channels: channels of the head's strided convolutions.
        pose_representation_size: the head's output length. ``non_local_channels``,
            ``pose_head_channels`` and ``pose_representation_size`` size the default head only:
            they are ignored with a given ``pose_head`` (but for ``pose_representation_size``
            sizing the default predictor's input when that head has no ``out_channels``), with
            ``box_only_pose`` and (the first) with ``non_local=False``, so that one set of
            arguments builds every variant (the options that would change a given head's function,
            ``non_local_scale``, ``pose_roi_output_size``, are refused there instead).
        class_agnostic_pose: one pose code for all classes instead of one per class (the default
            predictor's; a given ``pose_predictor`` must then be class-agnostic itself).
        box_only_pose: the box-only baseline (:class:`BoxOnlyPosePredictor`, no learned pose).
        pose_rois_per_image, pose_gt_jitter, pose_jitter_scale, pose_jitter_shift, pose_loss,
            pose_point_weight, pose_corner_weight, pose_point_beta, pose_corner_beta: training of
            the pose branch, see :class:`PoseRoIHeads`.
        **kwargs: ``FasterRCNN``'s arguments (``min_size``, ``max_size``, ``rpn_*``, ``box_*``, ...).

    Example:
        >>> from torchvision_pose.models import posercnn_resnet18_fpn
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = posercnn_resnet18_fpn(objects=objects, min_size=96, max_size=128).eval()
        >>> K = torch.tensor([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
        >>> out = model([torch.rand(3, 96, 128)], intrinsics=K)
        >>> sorted(out[0])
        ['boxes', 'labels', 'quaternions', 'rotations', 'scores', 'translations']
    """

    __jit_unused_properties__ = ["objects", "pose_coder"]

    def __init__(
        self,
        backbone: nn.Module,
        objects: ObjectSet,
        num_classes: Optional[int] = None,
        *,
        pose_roi_pool: Optional[nn.Module] = None,
        pose_head: Optional[nn.Module] = None,
        pose_predictor: Optional[nn.Module] = None,
        pose_roi_output_size: Optional[int] = None,
        pose_roi_all_levels: bool = False,
        rotation_repr: str = "quat",
        pose_parameterization: str = "roi",
        pose_depth_prior: str = "image",
        non_local: bool = True,
        non_local_channels: int = 128,
        non_local_scale: bool = False,
        pose_head_channels: int = 256,
        pose_representation_size: int = 1024,
        class_agnostic_pose: bool = False,
        box_only_pose: bool = False,
        pose_rois_per_image: int = 64,
        pose_gt_jitter: int = 0,
        pose_jitter_scale: float = 0.1,
        pose_jitter_shift: float = 0.1,
        pose_loss: str = "points",
        pose_point_weight: float = 1.0,
        pose_corner_weight: float = 1.0,
        pose_point_beta: float = 0.01,
        pose_corner_beta: float = 0.01,
        **kwargs: Any,
    ) -> None:
        objects = _check_objects(objects)
        _check_detector_kwargs(kwargs)
        box_predictor = kwargs.get("box_predictor")
        if box_predictor is not None:
            if num_classes is not None:
                raise ValueError(f"num_classes must be None when box_predictor is given, instead got {num_classes}")
            given = _box_predictor_classes(box_predictor)
            if given is not None and given != objects.num_classes:
                raise ValueError(
                    f"box_predictor must score len(objects) + 1 = {objects.num_classes} classes, instead got {given}"
                )
        else:
            num_classes = _resolve_num_classes(objects, num_classes)
        super().__init__(backbone, num_classes=num_classes, **kwargs)

        pose_branch = _build_pose_branch(
            backbone.out_channels,
            list(self.roi_heads.box_roi_pool.featmap_names),
            objects,
            pose_roi_pool=pose_roi_pool,
            pose_head=pose_head,
            pose_predictor=pose_predictor,
            pose_roi_output_size=pose_roi_output_size,
            pose_roi_all_levels=pose_roi_all_levels,
            rotation_repr=rotation_repr,
            pose_parameterization=pose_parameterization,
            pose_depth_prior=pose_depth_prior,
            non_local=non_local,
            non_local_channels=non_local_channels,
            non_local_scale=non_local_scale,
            pose_head_channels=pose_head_channels,
            pose_representation_size=pose_representation_size,
            class_agnostic_pose=class_agnostic_pose,
            box_only_pose=box_only_pose,
        )
        self.transform = PoseRCNNTransform.from_transform(self.transform)
        self.roi_heads = PoseRoIHeads.from_roi_heads(
            self.roi_heads,
            **pose_branch,
            pose_rois_per_image=pose_rois_per_image,
            pose_gt_jitter=pose_gt_jitter,
            pose_jitter_scale=pose_jitter_scale,
            pose_jitter_shift=pose_jitter_shift,
            pose_loss=pose_loss,
            pose_point_weight=pose_point_weight,
            pose_corner_weight=pose_corner_weight,
            pose_point_beta=pose_point_beta,
            pose_corner_beta=pose_corner_beta,
        )
        self._init_trainability()

    def _init_trainability(self) -> None:
        # What the builder froze (e.g. backbone layers beyond trainable_backbone_layers) stays frozen
        # under set_trainable(model, "all").
        self._frozen_at_init: list[str] = [n for n, p in self.named_parameters() if not p.requires_grad]
        self._frozen_part: str = ""

    @classmethod
    def _from_parts(
        cls, backbone: nn.Module, rpn: nn.Module, roi_heads: PoseRoIHeads, transform: PoseRCNNTransform
    ) -> "PoseRCNN":
        # GeneralizedRCNN's constructor on existing modules (FasterRCNN's would build new ones).
        model = cls.__new__(cls)
        GeneralizedRCNN.__init__(model, backbone, rpn, roi_heads, transform)
        model._init_trainability()
        return model

    @property
    def objects(self) -> ObjectSet:
        """The model's :class:`~torchvision_pose.ObjectSet` (held by ``roi_heads``)."""
        return self.roi_heads.objects

    @property
    def pose_coder(self) -> PoseCoder:
        """The :class:`~torchvision_pose.ops.PoseCoder` of the pose branch."""
        return self.roi_heads.pose_coder

    def train(self, mode: bool = True) -> "PoseRCNN":
        """``nn.Module.train``, keeping the batch-norm layers of a part frozen by :func:`set_trainable`
        in eval mode (their running statistics must not drift while their weights are frozen)."""
        super().train(mode)
        if mode and getattr(self, "_frozen_part", ""):
            pose_norms = {id(norm) for part in _pose_modules(self) for norm in _norm_modules(part)}
            for norm in _norm_modules(self):
                if (id(norm) in pose_norms) == (self._frozen_part == "pose"):
                    norm.eval()
        return self

    def forward(
        self,
        images: list[Tensor],
        targets: Optional[list[dict[str, Tensor]]] = None,
        intrinsics: Optional[Union[Tensor, list[Tensor]]] = None,
    ) -> tuple[dict[str, Tensor], list[dict[str, Tensor]]]:
        """
        Args:
            images: ``C x H x W`` float images in ``[0, 1]`` (sizes may differ).
            targets: per image; in training ``boxes`` ``(N, 4)``, ``labels`` ``(N,)`` int64,
                ``rotations`` ``(N, 3, 3)``, ``translations`` ``(N, 3)`` metres and ``intrinsics``
                ``(3, 3)`` pixels (plus ``masks``/``keypoints`` for those branches); at inference
                optional, holding ``intrinsics`` if ``intrinsics`` is not given.
            intrinsics: ``(3, 3)`` shared by all images, ``(N, 3, 3)`` or a list of ``(3, 3)``,
                pixels of the input images (instead of ``targets[i]["intrinsics"]``).

        Returns:
            training: the loss dict (``loss_classifier``, ``loss_box_reg``, ``loss_objectness``,
            ``loss_rpn_box_reg``, ``loss_pose``, ...). Inference: per image a dict with ``boxes``
            ``(N, 4)``, ``labels``, ``scores``, ``rotations`` ``(N, 3, 3)``, ``quaternions``
            ``(N, 4)`` (wxyz, ``w >= 0``) and ``translations`` ``(N, 3)`` metres. (Scripted: the
            ``(losses, detections)`` tuple, as torchvision's models.)
        """
        if not torch.jit.is_scripting():
            if not isinstance(images, (list, tuple)) or not all(isinstance(img, Tensor) for img in images):
                raise TypeError(f"images must be a list of (C, H, W) tensors, instead got {type(images).__name__}")
            device = images[0].device if len(images) else None
            _check_intrinsics_argument(intrinsics, targets, len(images), device)
        targets = _attach_intrinsics(targets, intrinsics, len(images))
        if not torch.jit.is_scripting():
            if targets is None:
                if self.training:
                    raise ValueError("targets must be given in training mode, instead got None")
                raise ValueError(
                    "intrinsics are required at inference: pass model(images, intrinsics=K) with K (3, 3) or "
                    "one (3, 3) per image, or targets=[{'intrinsics': K}, ...]; instead got neither"
                )
            check_pose_targets(targets, self.objects, training=self.training, num_images=len(images), device=device)

        original_image_sizes: list[tuple[int, int]] = []
        for img in images:
            val = img.shape[-2:]
            torch._assert(
                len(val) == 2,
                f"expecting the last two dimensions of the Tensor to be H and W instead got {img.shape[-2:]}",
            )
            original_image_sizes.append((val[0], val[1]))

        images_list, targets = self.transform(images, targets)
        features = self.backbone(images_list.tensors)
        if isinstance(features, Tensor):
            features = OrderedDict([("0", features)])
        proposals, proposal_losses = self.rpn(images_list, features, targets)
        detections, detector_losses = self.roi_heads(features, proposals, images_list.image_sizes, targets)
        detections = self.transform.postprocess(detections, images_list.image_sizes, original_image_sizes)

        losses: dict[str, Tensor] = {}
        losses.update(detector_losses)
        losses.update(proposal_losses)

        if torch.jit.is_scripting():
            if not self._has_warned:
                warnings.warn("RCNN always returns a (Losses, Detections) tuple in scripting")
                self._has_warned = True
            return losses, detections
        return self.eager_outputs(losses, detections)

    @torch.jit.unused
    def predict_poses(
        self,
        images: list[Tensor],
        boxes: list[Tensor],
        labels: list[Tensor],
        intrinsics: Union[Tensor, list[Tensor]],
    ) -> list[dict[str, Tensor]]:
        """Poses for given boxes: the pose branch alone, on boxes from elsewhere.

        Runs the backbone and the pose branch (no RPN, no box head) on ``boxes``, e.g. ground-truth
        boxes (to measure the pose head apart from detection) or another detector's output. Runs
        without gradients and in eval mode, also when called on a model in training (which it is
        again afterwards): in train mode the transform would pick a random training size and the
        BatchNorm layers would update their statistics from these boxes.

        Args:
            images: ``C x H x W`` float images in ``[0, 1]``.
            boxes: per image, ``(N_i, 4)`` boxes in the input image's pixels (any float dtype;
                the returned ``boxes`` are these).
            labels: per image, ``(N_i,)`` int64 labels in ``1..len(objects)``.
            intrinsics: ``(3, 3)`` shared by all images or one ``(3, 3)`` per image.

        Returns:
            per image a dict with ``boxes``, ``labels``, ``rotations`` ``(N_i, 3, 3)``,
            ``quaternions`` ``(N_i, 4)`` and ``translations`` ``(N_i, 3)`` metres.

        Example:
            >>> from torchvision_pose.models import posercnn_resnet18_fpn
            >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
            >>> model = posercnn_resnet18_fpn(objects=objects, min_size=96, max_size=128).eval()
            >>> K = torch.tensor([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
            >>> out = model.predict_poses([torch.rand(3, 96, 128)], [torch.tensor([[10.0, 10, 50, 60]])],
            ...                           [torch.tensor([1])], K)
            >>> out[0]["rotations"].shape, out[0]["translations"].shape
            (torch.Size([1, 3, 3]), torch.Size([1, 3]))
        """
        if len(boxes) != len(images) or len(labels) != len(images):
            raise ValueError(
                f"boxes and labels must have one entry per image ({len(images)}), instead got "
                f"{len(boxes)} and {len(labels)}"
            )
        if intrinsics is None:
            raise ValueError("intrinsics must be given: (3, 3) shared by all images or one (3, 3) per image, instead got None")
        device = images[0].device if len(images) else None
        _check_intrinsics_argument(intrinsics, None, len(images), device)
        targets = _attach_intrinsics(None, intrinsics, len(images))
        if targets is None:  # unreachable with intrinsics given; keeps the type checker and TorchScript honest
            raise ValueError("intrinsics must be given")
        for i, (b, lab) in enumerate(zip(boxes, labels)):
            if device is not None:
                check_device(check_tensor(b, f"boxes[{i}]"), device, f"boxes[{i}]")
                check_device(check_tensor(lab, f"labels[{i}]"), device, f"labels[{i}]")
            check_boxes(b, f"boxes[{i}]")
            if lab.shape != (b.shape[0],):
                raise ValueError(f"labels[{i}] must have shape ({b.shape[0]},), instead got {tuple(lab.shape)}")
            self.objects.check_labels(lab, f"labels[{i}]")
            targets[i]["boxes"] = b
        modes = {m: m.training for m in self.modules()}  # each module's own (a frozen BatchNorm stays so)
        self.eval()
        try:
            return self._predict_poses(images, boxes, labels, targets)
        finally:
            for m, training in modes.items():
                m.training = training

    @torch.jit.unused
    def _predict_poses(self, images: list[Tensor], boxes: list[Tensor], labels: list[Tensor],
                       targets: list[dict[str, Tensor]]) -> list[dict[str, Tensor]]:
        with torch.no_grad():
            images_list, targets = self.transform(images, targets)
            features = self.backbone(images_list.tensors)
            if isinstance(features, Tensor):
                features = OrderedDict([("0", features)])
            rh = self.roi_heads
            # The pooler gets the boxes in the features' dtype (roi_align takes no float64 boxes for
            # float32 features); decoding gets them in at least float32 (bfloat16 features under
            # autocast would round a box at x = 300 to 2 px).
            dtype = next(iter(features.values())).dtype
            pooled = rh.pose_roi_pool(features, [t["boxes"].to(dtype) for t in targets], images_list.image_sizes)
            rot_codes, trans_codes = rh.pose_predictor(rh.pose_head(pooled))
            exact = [t["boxes"].to(torch.promote_types(t["boxes"].dtype, torch.float32)) for t in targets]
            Rs, qs, ts = rh._pose_inference(
                rot_codes, trans_codes, exact, list(labels), [t["intrinsics"] for t in targets]
            )
        return [
            {"boxes": b, "labels": lab, "rotations": R, "quaternions": q, "translations": t}
            for b, lab, R, q, t in zip(boxes, labels, Rs, qs, ts)
        ]


def _pose_modules(model: PoseRCNN) -> list[nn.Module]:
    rh = model.roi_heads
    return [m for m in (rh.pose_roi_pool, rh.pose_head, rh.pose_predictor) if m is not None]


# ------------------------------------------------------------------------------------------------
# helpers on models
# ------------------------------------------------------------------------------------------------


def add_pose_head(
    model: FasterRCNN,
    objects: ObjectSet,
    *,
    inplace: bool = False,
    pose_roi_pool: Optional[nn.Module] = None,
    pose_head: Optional[nn.Module] = None,
    pose_predictor: Optional[nn.Module] = None,
    pose_roi_output_size: Optional[int] = None,
    pose_roi_all_levels: bool = False,
    rotation_repr: str = "quat",
    pose_parameterization: str = "roi",
    pose_depth_prior: str = "image",
    non_local: bool = True,
    non_local_channels: int = 128,
    non_local_scale: bool = False,
    pose_head_channels: int = 256,
    pose_representation_size: int = 1024,
    class_agnostic_pose: bool = False,
    box_only_pose: bool = False,
    **pose_kwargs: Any,
) -> PoseRCNN:
    """Turn a torchvision Faster R-CNN (or Mask / Keypoint R-CNN) into a :class:`PoseRCNN`.

    The backbone, RPN, box branch (and mask / keypoint branches) and all their settings are kept,
    so boxes, labels and scores come out identical to the original model's (given the same
    weights, mode and input); a fresh pose branch is added and the transform is replaced by the
    intrinsics-aware :class:`PoseRCNNTransform` with the same settings.

    Args:
        model: a ``FasterRCNN``, whose box predictor scores ``len(objects) + 1`` classes.
        objects: the objects; label ``k + 1`` of the detector is ``objects`` entry ``k``.
        inplace: ``False`` (default) deep-copies ``model`` first. ``True`` reuses its modules: the
            returned model shares them (and their parameters) with ``model``.
        pose_roi_pool ... box_only_pose: the pose branch, as in :class:`PoseRCNN`.
        **pose_kwargs: training settings of the branch (``pose_rois_per_image``, ``pose_loss``, ...,
            see :class:`PoseRoIHeads`).

    Returns:
        the :class:`PoseRCNN`, in the mode (train / eval) of ``model``.

    Example:
        >>> from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_fpn
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> detector = fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, num_classes=2)
        >>> model = add_pose_head(detector, objects)
        >>> model.roi_heads.has_pose()
        True
    """
    if not isinstance(model, FasterRCNN):
        raise TypeError(f"model must be a torchvision FasterRCNN, instead got {type(model).__name__}")
    if isinstance(model, PoseRCNN):
        raise TypeError("model is already a PoseRCNN")
    objects = _check_objects(objects)
    given = _box_predictor_classes(model.roi_heads.box_predictor)
    if given is not None and given != objects.num_classes:
        raise ValueError(
            f"model's box predictor must score len(objects) + 1 = {objects.num_classes} classes (label k + 1 "
            f"is object k), instead got {given}; replace model.roi_heads.box_predictor first"
        )
    if not inplace:
        model = copy.deepcopy(model)
    backbone = model.backbone
    featmap_names = list(getattr(model.roi_heads.box_roi_pool, "featmap_names", ["0", "1", "2", "3"]))
    pose_branch = _build_pose_branch(
        backbone.out_channels,
        featmap_names,
        objects,
        pose_roi_pool=pose_roi_pool,
        pose_head=pose_head,
        pose_predictor=pose_predictor,
        pose_roi_output_size=pose_roi_output_size,
        pose_roi_all_levels=pose_roi_all_levels,
        rotation_repr=rotation_repr,
        pose_parameterization=pose_parameterization,
        pose_depth_prior=pose_depth_prior,
        non_local=non_local,
        non_local_channels=non_local_channels,
        non_local_scale=non_local_scale,
        pose_head_channels=pose_head_channels,
        pose_representation_size=pose_representation_size,
        class_agnostic_pose=class_agnostic_pose,
        box_only_pose=box_only_pose,
    )
    roi_heads = PoseRoIHeads.from_roi_heads(model.roi_heads, **pose_branch, **pose_kwargs)
    transform = PoseRCNNTransform.from_transform(model.transform)
    new = PoseRCNN._from_parts(backbone, model.rpn, roi_heads, transform)
    new.train(model.training)
    # The new branch follows the detector's device and dtype; the objects' geometry is never in
    # half precision (decoding and the losses run in at least float32).
    ref = next(iter(model.parameters()), None)
    if ref is not None:
        new.roi_heads.to(device=ref.device, dtype=ref.dtype)
        if ref.dtype in (torch.float16, torch.bfloat16):
            # Not even rounded through it: a copy of the caller's set, moved by device only.
            new.roi_heads.objects = copy.deepcopy(objects).to(device=ref.device)
    return new


def set_trainable(model: PoseRCNN, which: str) -> PoseRCNN:
    """Choose which part of a :class:`PoseRCNN` trains; the rest is frozen (``requires_grad=False``).

    * ``"all"``: everything the model was built to train (backbone layers frozen by
      ``trainable_backbone_layers`` stay frozen);
    * ``"pose"``: only the pose branch (``roi_heads.pose_roi_pool``, ``pose_head``,
      ``pose_predictor``): fine-tune poses on a fixed detector;
    * ``"detector"``: everything but the pose branch.

    Batch-norm layers of the frozen part are kept in eval mode by ``model.train()`` from now on,
    so their running statistics do not drift either (detections of a ``"pose"``-trained model
    stay those of the detector it started from).

    Args:
        model: the model (modified in place).
        which: ``"all"`` | ``"pose"`` | ``"detector"``.

    Returns:
        ``model``.

    Example:
        >>> from torchvision_pose.models import posercnn_resnet18_fpn
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = set_trainable(posercnn_resnet18_fpn(objects=objects), "pose")
        >>> any(p.requires_grad for p in model.backbone.parameters())
        False
    """
    if not isinstance(model, PoseRCNN):
        raise TypeError(f"model must be a PoseRCNN, instead got {type(model).__name__}")
    if which not in _TRAINABLE:
        raise ValueError(f"which must be one of {_TRAINABLE}, instead got {which!r}")
    pose_params = {id(p) for m in _pose_modules(model) for p in m.parameters()}
    frozen_at_init = set(model._frozen_at_init)
    for name, p in model.named_parameters():
        trainable = name not in frozen_at_init
        if which == "pose":
            trainable = trainable and id(p) in pose_params
        elif which == "detector":
            trainable = trainable and id(p) not in pose_params
        p.requires_grad_(trainable)
    model._frozen_part = {"all": "", "pose": "detector", "detector": "pose"}[which]
    model.train(model.training)
    return model


# ------------------------------------------------------------------------------------------------
# builders
# ------------------------------------------------------------------------------------------------


def _load_detector_weights(model: PoseRCNN, state_dict: Mapping[str, Tensor], num_categories: int) -> None:
    """Load torchvision Faster R-CNN weights into the detector part of ``model``.

    The box predictor is kept only when the weights' number of categories equals the model's
    ``num_classes`` (otherwise its class rows mean other things); the pose branch and the object
    set are not in the weights and keep their initialisation.
    """
    state = dict(state_dict)
    if num_categories != model.objects.num_classes:
        state = {k: v for k, v in state.items() if not k.startswith("roi_heads.box_predictor.")}
    result = model.load_state_dict(state, strict=False)
    if result.unexpected_keys:
        raise RuntimeError(f"the detector weights do not fit this model: unexpected keys {result.unexpected_keys[:5]}")
    allowed = ("roi_heads.pose_", "roi_heads.objects.", "roi_heads.box_predictor.")
    missing = [k for k in result.missing_keys if not k.startswith(allowed)]
    if missing:
        raise RuntimeError(f"the detector weights do not fit this model: missing keys {missing[:5]}")


def _posercnn(
    backbone: nn.Module,
    objects: ObjectSet,
    num_classes: Optional[int],
    weights: Any,
    progress: bool,
    **kwargs: Any,
) -> PoseRCNN:
    model = PoseRCNN(backbone, objects, num_classes=num_classes, **kwargs)
    if weights is not None:
        _load_detector_weights(
            model, weights.get_state_dict(progress=progress, check_hash=True), len(weights.meta["categories"])
        )
    return model


def posercnn_resnet50_fpn(
    *,
    weights: Optional[FasterRCNN_ResNet50_FPN_Weights] = None,
    progress: bool = True,
    objects: ObjectSet,
    num_classes: Optional[int] = None,
    weights_backbone: Optional[ResNet50_Weights] = ResNet50_Weights.IMAGENET1K_V1,
    trainable_backbone_layers: Optional[int] = None,
    **kwargs: Any,
) -> PoseRCNN:
    """PoseRCNN with torchvision's ResNet-50-FPN Faster R-CNN (``fasterrcnn_resnet50_fpn``) as detector.

    Args:
        weights: torchvision ``FasterRCNN_ResNet50_FPN_Weights`` for the detector (backbone, RPN,
            box head; the box predictor only if ``len(objects) + 1`` equals the weights' number of
            categories). The pose branch starts fresh.
        progress: show the download progress.
        objects: the objects (required); ``num_classes = len(objects) + 1``.
        num_classes: optional, must equal ``len(objects) + 1``.
        weights_backbone: ImageNet weights of the ResNet-50 (ignored when ``weights`` is given).
        trainable_backbone_layers: ResNet stages to train, 0-5 (default 3 with pretrained weights).
        **kwargs: :class:`PoseRCNN` / ``FasterRCNN`` arguments.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = posercnn_resnet50_fpn(objects=objects, weights_backbone=None)
    """
    weights = FasterRCNN_ResNet50_FPN_Weights.verify(weights)
    weights_backbone = ResNet50_Weights.verify(weights_backbone)
    objects = _check_objects(objects)
    num_classes = _resolve_num_classes(objects, num_classes)
    if weights is not None:
        weights_backbone = None
    is_trained = weights is not None or weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 5, 3)
    norm_layer = misc_nn_ops.FrozenBatchNorm2d if is_trained else nn.BatchNorm2d
    backbone = resnet50(weights=weights_backbone, progress=progress, norm_layer=norm_layer)
    backbone = _resnet_fpn_extractor(backbone, trainable_backbone_layers)
    model = _posercnn(backbone, objects, num_classes, weights, progress, **kwargs)
    if weights == FasterRCNN_ResNet50_FPN_Weights.COCO_V1:
        overwrite_eps(model, 0.0)
    return model


def posercnn_resnet50_fpn_v2(
    *,
    weights: Optional[FasterRCNN_ResNet50_FPN_V2_Weights] = None,
    progress: bool = True,
    objects: ObjectSet,
    num_classes: Optional[int] = None,
    weights_backbone: Optional[ResNet50_Weights] = None,
    trainable_backbone_layers: Optional[int] = None,
    **kwargs: Any,
) -> PoseRCNN:
    """PoseRCNN with torchvision's improved ResNet-50-FPN Faster R-CNN (``fasterrcnn_resnet50_fpn_v2``).

    Args: as :func:`posercnn_resnet50_fpn`, with ``FasterRCNN_ResNet50_FPN_V2_Weights``.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = posercnn_resnet50_fpn_v2(objects=objects)
    """
    weights = FasterRCNN_ResNet50_FPN_V2_Weights.verify(weights)
    weights_backbone = ResNet50_Weights.verify(weights_backbone)
    objects = _check_objects(objects)
    num_classes = _resolve_num_classes(objects, num_classes)
    if weights is not None:
        weights_backbone = None
    is_trained = weights is not None or weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 5, 3)
    backbone = resnet50(weights=weights_backbone, progress=progress)
    backbone = _resnet_fpn_extractor(backbone, trainable_backbone_layers, norm_layer=nn.BatchNorm2d)
    rpn_anchor_generator = _default_anchorgen()
    rpn_head = RPNHead(backbone.out_channels, rpn_anchor_generator.num_anchors_per_location()[0], conv_depth=2)
    box_head = FastRCNNConvFCHead(
        (backbone.out_channels, 7, 7), [256, 256, 256, 256], [1024], norm_layer=nn.BatchNorm2d
    )
    return _posercnn(
        backbone,
        objects,
        num_classes,
        weights,
        progress,
        rpn_anchor_generator=rpn_anchor_generator,
        rpn_head=rpn_head,
        box_head=box_head,
        **kwargs,
    )


def posercnn_mobilenet_v3_large_fpn(
    *,
    weights: Optional[FasterRCNN_MobileNet_V3_Large_FPN_Weights] = None,
    progress: bool = True,
    objects: ObjectSet,
    num_classes: Optional[int] = None,
    weights_backbone: Optional[MobileNet_V3_Large_Weights] = MobileNet_V3_Large_Weights.IMAGENET1K_V1,
    trainable_backbone_layers: Optional[int] = None,
    **kwargs: Any,
) -> PoseRCNN:
    """PoseRCNN with torchvision's MobileNetV3-Large-FPN Faster R-CNN (``fasterrcnn_mobilenet_v3_large_fpn``).

    Args: as :func:`posercnn_resnet50_fpn`, with ``FasterRCNN_MobileNet_V3_Large_FPN_Weights`` and
    ``MobileNet_V3_Large_Weights``; ``trainable_backbone_layers`` in 0-6.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = posercnn_mobilenet_v3_large_fpn(objects=objects, weights_backbone=None)
    """
    weights = FasterRCNN_MobileNet_V3_Large_FPN_Weights.verify(weights)
    weights_backbone = MobileNet_V3_Large_Weights.verify(weights_backbone)
    objects = _check_objects(objects)
    num_classes = _resolve_num_classes(objects, num_classes)
    if weights is not None:
        weights_backbone = None
    is_trained = weights is not None or weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 6, 3)
    norm_layer = misc_nn_ops.FrozenBatchNorm2d if is_trained else nn.BatchNorm2d
    backbone = mobilenet_v3_large(weights=weights_backbone, progress=progress, norm_layer=norm_layer)
    backbone = _mobilenet_extractor(backbone, True, trainable_backbone_layers)
    anchor_sizes = ((32, 64, 128, 256, 512),) * 3
    aspect_ratios = ((0.5, 1.0, 2.0),) * len(anchor_sizes)
    kwargs = {"rpn_score_thresh": 0.05, **kwargs}
    return _posercnn(
        backbone,
        objects,
        num_classes,
        weights,
        progress,
        rpn_anchor_generator=AnchorGenerator(anchor_sizes, aspect_ratios),
        **kwargs,
    )


def posercnn_resnet18_fpn(
    *,
    weights: None = None,
    progress: bool = True,
    objects: ObjectSet,
    num_classes: Optional[int] = None,
    weights_backbone: Optional[ResNet18_Weights] = None,
    trainable_backbone_layers: Optional[int] = None,
    fpn_out_channels: int = 256,
    norm_layer: Optional[Callable[[int], nn.Module]] = None,
    **kwargs: Any,
) -> PoseRCNN:
    """A small PoseRCNN on a ResNet-18-FPN, for CPUs, tests and quick experiments.

    torchvision has no Faster R-CNN weights for this backbone, so ``weights`` must be ``None``; the
    backbone may start from ImageNet weights. Without them the norm layers are trainable
    ``BatchNorm2d`` (torchvision's ``FrozenBatchNorm2d`` would be a fixed identity); with them,
    ``FrozenBatchNorm2d`` as in torchvision's builders.

    Args:
        weights: must be ``None`` (kept for the common builder signature).
        progress: show the download progress of ``weights_backbone``.
        objects: the objects (required); ``num_classes = len(objects) + 1``.
        num_classes: optional, must equal ``len(objects) + 1``.
        weights_backbone: ``ResNet18_Weights`` or ``None`` (default: random initialisation).
        trainable_backbone_layers: ResNet stages to train, 0-5 (default 3 with pretrained weights,
            5 without).
        fpn_out_channels: channels of the FPN (and so of the RPN and RoI features); 256 as
            torchvision, fewer for a lighter model.
        norm_layer: the backbone's norm layer, e.g. ``lambda c: nn.GroupNorm(8, c)`` (default above).
        **kwargs: :class:`PoseRCNN` / ``FasterRCNN`` arguments.

    Example:
        >>> objects = ObjectSet.from_points([torch.rand(200, 3) * 0.1], names=["a"], num_points=32)
        >>> model = posercnn_resnet18_fpn(objects=objects, fpn_out_channels=64, min_size=96, max_size=128)
        >>> model.backbone.out_channels
        64
    """
    if weights is not None:
        raise ValueError(
            f"weights must be None for posercnn_resnet18_fpn (torchvision has no Faster R-CNN weights for "
            f"ResNet-18; use weights_backbone), instead got {weights!r}"
        )
    weights_backbone = ResNet18_Weights.verify(weights_backbone)
    objects = _check_objects(objects)
    num_classes = _resolve_num_classes(objects, num_classes)
    if isinstance(fpn_out_channels, bool) or not isinstance(fpn_out_channels, int) or fpn_out_channels <= 0:
        raise ValueError(f"fpn_out_channels must be a positive int, instead got {fpn_out_channels!r}")
    is_trained = weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 5, 3)
    if norm_layer is None:
        norm_layer = misc_nn_ops.FrozenBatchNorm2d if is_trained else nn.BatchNorm2d
    body = resnet18(weights=weights_backbone, progress=progress, norm_layer=norm_layer)
    # torchvision's _resnet_fpn_extractor, with the FPN width as a parameter.
    layers_to_train = ["layer4", "layer3", "layer2", "layer1", "conv1"][:trainable_backbone_layers]
    if trainable_backbone_layers == 5:
        layers_to_train.append("bn1")
    for name, parameter in body.named_parameters():
        if all(not name.startswith(layer) for layer in layers_to_train):
            parameter.requires_grad_(False)
    in_channels_stage2 = body.inplanes // 8
    backbone = BackboneWithFPN(
        body,
        {"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"},
        [in_channels_stage2 * 2 ** (i - 1) for i in (1, 2, 3, 4)],
        fpn_out_channels,
        extra_blocks=LastLevelMaxPool(),
    )
    return _posercnn(backbone, objects, num_classes, None, progress, **kwargs)
