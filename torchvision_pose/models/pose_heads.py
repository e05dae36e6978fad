"""The pose branch's head and predictors: RoI features -> per-class pose codes.

The branch follows torchvision's detection heads: a RoI pooler (``pose_roi_pool``, a
:class:`~torchvision.ops.MultiScaleRoIAlign`), a head (:class:`PoseHead`) that turns pooled features
into one vector per RoI, and a predictor (:class:`PosePredictor`) that regresses the pose codes of
``docs/conventions.md`` ("Pose codes"): a rotation code (4 values, a ``(w, x, y, z)`` quaternion, or
6 with the 6D option) and a translation code ``(delta_x, delta_y, delta_z)`` per class.
:class:`BoxOnlyPosePredictor` is the parameter-free baseline that predicts the *box-only* pose,
:class:`ConstantPosePredictor` the baseline with a fixed (fitted) code per class.

The codes are decoded into ``(R_m2c, t_m2c)`` by :class:`~torchvision_pose.ops.PoseCoder` in
:mod:`torchvision_pose.models.roi_heads`, never here.
"""

from typing import Callable, Optional

import torch
from torch import Tensor, nn
from torchvision.ops.misc import Conv2dNormActivation

from torchvision_pose._checks import check_positive_int as _check_positive_int
from torchvision_pose.ops import NonLocalBlock2d
from torchvision_pose.ops.pose_coder import _check_rotation_code, _identity_rotation_code

__all__ = ["PoseHead", "PosePredictor", "BoxOnlyPosePredictor", "ConstantPosePredictor"]


def _check_rotation_dim(rotation_dim: object) -> int:
    if rotation_dim not in (4, 6) or isinstance(rotation_dim, bool):
        raise ValueError(f"rotation_dim must be 4 (quaternion) or 6 (6D), instead got {rotation_dim!r}")
    return int(rotation_dim)  # type: ignore[arg-type]


class PoseHead(nn.Module):
    """Pooled RoI features -> one feature vector per RoI, with optional non-local attention.

    Layers: an optional :class:`~torchvision_pose.ops.NonLocalBlock2d` on the pooled map (the
    paper's self-attention "after the RoI pooling"), then ``num_convs`` 3x3 convolutions of stride 2
    (each halves the side, rounding up: 14x14 -> 7x7 -> 4x4 at the default ``S = 14``), then one
    fully connected layer with ReLU.

    Why this shape (cost, for the default 256-channel FPN, 14x14 pooling, ``inter_channels=128``):
    about 36 MMAC (multiply-adds) per RoI for the non-local block, 38 MMAC for the two strided
    convolutions and 4 MMAC for the FC layer, ~80 MMAC per RoI in all. At inference the branch runs
    on the final detections only (at most ``detections_per_img``, typically a handful per image in
    pose datasets): 100 detections add ~8 GMAC, against the 134 GFLOPS torchvision lists for its
    ResNet-50-FPN Faster R-CNN at 800 px (about 6 % if that count is multiply-adds, 3 % if not),
    and 10 detections under 1 %. In training it runs on at most ``pose_rois_per_image`` RoIs per
    image (64 by default: ~5 GMAC forward, against ~134 for the detector). At ``S = 7``
    (``PoseRCNN(pose_roi_output_size=7)``) the same layers take about 7, 12 and 1 MMAC, ~20 in all.
    These are estimates from layer sizes; latency is for a benchmark script to measure
    (``benchmarks/speed.py``). The strided convolutions shrink the map before the FC layer, which
    keeps the head far lighter than Mask R-CNN's (four 256-channel convolutions at 14x14, ~460
    MMAC per RoI). The box head's pooled 7x7 features are not reused: at inference the
    box head sees the proposals, not the refined detections the pose must be read from; and the
    paper's block attends over a 14x14 map (at 7x7 it has 49 positions to attend over, whose
    effect on accuracy ``benchmarks/accuracy.py``'s ``roi_nl_7x7`` variant measures).

    Args:
        in_channels: channels ``C`` of the pooled features (the FPN's ``out_channels``).
        resolution: spatial size ``S`` of the pooled features (``pose_roi_pool.output_size``).
        non_local: insert the non-local block (``False`` is the paper's ablation without
            self-attention; the block's parameters are then absent, and the ``non_local_*``
            options below but ``non_local_channels`` must keep their defaults).
        non_local_channels: ``inter_channels`` of the non-local block; ignored without it, so that
            one set of model arguments builds both arms of the ablation (as the benchmark's do).
        non_local_mode: ``"embedded_gaussian"`` | ``"dot_product"`` | ``"gaussian"``.
        non_local_sub_sample: 2x2 max-pool the non-local keys and values.
        non_local_scale: scale the non-local affinities by ``1 / sqrt(d)``, ``d`` =
            ``non_local_channels`` (``in_channels`` in ``"gaussian"`` mode):
            ``NonLocalBlock2d(use_scale=True)``; default off, the paper's formula.
        non_local_bn: batch norm after the non-local block's output convolution ``W`` (default, as
            Wang et al. and the paper; ``NonLocalBlock2d(bn_layer=...)``). It is the one norm layer
            of the default head, and it normalizes over the RoIs of a batch: in training its
            statistics come from the sampled pose RoIs (many of them jittered copies of a few
            ground-truth boxes), at inference from its running averages. ``False`` makes the head
            independent of its batch-mates (``W`` then starts at zero instead of the norm's
            ``gamma``).
        conv_channels: channels of the strided convolutions.
        num_convs: number of stride-2 convolutions.
        representation_size: length of the output vector.
        norm_layer: normalization after each strided convolution (default none, as torchvision's
            ``MaskRCNNHeads``; batch norm there would make each RoI's features depend on its
            batch-mates, as ``non_local_bn`` does in the non-local block).

    Shape:
        - input: ``(R, C, S, S)`` pooled RoI features.
        - output: ``(R, representation_size)``.

    Example:
        >>> head = PoseHead(32, 14, non_local_channels=16, conv_channels=32, representation_size=64)
        >>> head(torch.randn(5, 32, 14, 14)).shape
        torch.Size([5, 64])
    """

    __jit_unused_properties__ = ["has_non_local"]

    def __init__(
        self,
        in_channels: int,
        resolution: int = 14,
        *,
        non_local: bool = True,
        non_local_channels: int = 128,
        non_local_mode: str = "embedded_gaussian",
        non_local_sub_sample: bool = False,
        non_local_scale: bool = False,
        non_local_bn: bool = True,
        conv_channels: int = 256,
        num_convs: int = 2,
        representation_size: int = 1024,
        norm_layer: Optional[Callable[..., nn.Module]] = None,
    ) -> None:
        super().__init__()
        in_channels = _check_positive_int(in_channels, "in_channels")
        resolution = _check_positive_int(resolution, "resolution")
        conv_channels = _check_positive_int(conv_channels, "conv_channels")
        representation_size = _check_positive_int(representation_size, "representation_size")
        if isinstance(num_convs, bool) or not isinstance(num_convs, int) or num_convs < 0:
            raise ValueError(f"num_convs must be a non-negative int, instead got {num_convs!r}")
        if non_local_scale and not non_local:
            raise ValueError("non_local_scale=True needs the non-local block, instead got non_local=False")
        block_options = {"non_local_bn": (non_local_bn, True), "non_local_sub_sample": (non_local_sub_sample, False),
                         "non_local_mode": (non_local_mode, "embedded_gaussian")}
        for option, (value, default) in block_options.items():
            if not non_local and value != default:
                raise ValueError(f"{option}={value!r} configures the non-local block, instead got non_local=False")
        if non_local_scale and non_local_mode == "dot_product":
            raise ValueError("non_local_scale=True applies to the softmax modes, instead got "
                             "non_local_mode='dot_product'")
        self.in_channels = in_channels
        self.resolution = resolution
        self.out_channels = representation_size

        self.non_local: nn.Module = (
            NonLocalBlock2d(in_channels, non_local_channels, mode=non_local_mode, sub_sample=non_local_sub_sample,
                            bn_layer=non_local_bn, use_scale=non_local_scale)
            if non_local
            else nn.Identity()
        )
        blocks = []
        channels, size = in_channels, resolution
        for _ in range(num_convs):
            blocks.append(
                Conv2dNormActivation(channels, conv_channels, kernel_size=3, stride=2, norm_layer=norm_layer)
            )
            channels, size = conv_channels, (size - 1) // 2 + 1
        self.convs = nn.Sequential(*blocks)
        self.fc = nn.Linear(channels * size * size, representation_size)
        for module in self.convs.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    @property
    def has_non_local(self) -> bool:
        """Whether the head holds a non-local block."""
        return isinstance(self.non_local, NonLocalBlock2d)

    def forward(self, x: Tensor) -> Tensor:
        if not torch.jit.is_scripting() and (x.dim() != 4 or x.shape[-2:] != (self.resolution, self.resolution)):
            raise ValueError(
                f"PoseHead input must have shape (R, C, {self.resolution}, {self.resolution}) (its resolution), "
                f"instead got {tuple(x.shape)}"
            )
        x = self.non_local(x)
        x = self.convs(x)
        return torch.relu(self.fc(x.flatten(start_dim=1)))


class PosePredictor(nn.Module):
    """Per-class (or class-agnostic) pose codes from a RoI feature vector.

    Two linear layers, like torchvision's ``FastRCNNPredictor``: one for the rotation code
    (``rotation_dim`` = 4 for a ``(w, x, y, z)`` quaternion, 6 for the 6D code) and one for the
    translation code ``(delta_x, delta_y, delta_z)``, each per class. The weights start small
    (normal, std 0.001) and the biases at the *box-only* code (identity rotation in the RoI frame,
    zero translation code), so a fresh predictor already outputs the sensible box-only pose and
    never a degenerate (near-zero) rotation code.

    Args:
        in_channels: length of the input vector (``PoseHead.out_channels``).
        num_classes: number of detection classes, background included (codes are produced for
            the background too, as torchvision's box predictor does, so a label indexes directly).
        rotation_dim: 4 or 6 (``PoseCoder.rotation_dim``).
        class_agnostic: predict one code shared by all classes.

    Shape:
        - input: ``(R, in_channels)`` (or ``(R, in_channels, 1, 1)``).
        - output: ``(rot_codes (R, K, rotation_dim), trans_codes (R, K, 3))`` with ``K = num_classes``,
          or ``K = 1`` if ``class_agnostic``.

    Example:
        >>> predictor = PosePredictor(64, num_classes=3)
        >>> rot, trans = predictor(torch.randn(5, 64))
        >>> rot.shape, trans.shape
        (torch.Size([5, 3, 4]), torch.Size([5, 3, 3]))
    """

    def __init__(
        self, in_channels: int, num_classes: int, *, rotation_dim: int = 4, class_agnostic: bool = False
    ) -> None:
        super().__init__()
        in_channels = _check_positive_int(in_channels, "in_channels")
        num_classes = _check_positive_int(num_classes, "num_classes")
        self.rotation_dim = _check_rotation_dim(rotation_dim)
        self.num_classes = num_classes
        self.class_agnostic = bool(class_agnostic)
        self.num_outputs = 1 if class_agnostic else num_classes
        self.rot_pred = nn.Linear(in_channels, self.num_outputs * self.rotation_dim)
        self.trans_pred = nn.Linear(in_channels, self.num_outputs * 3)
        for layer in (self.rot_pred, self.trans_pred):
            nn.init.normal_(layer.weight, std=0.001)
            nn.init.zeros_(layer.bias)
        with torch.no_grad():
            identity = torch.tensor(_identity_rotation_code(self.rotation_dim))
            self.rot_pred.bias.copy_(identity.repeat(self.num_outputs))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = x.flatten(start_dim=1)
        rot = self.rot_pred(x).reshape(x.shape[0], self.num_outputs, self.rotation_dim)
        trans = self.trans_pred(x).reshape(x.shape[0], self.num_outputs, 3)
        return rot, trans


class BoxOnlyPosePredictor(nn.Module):
    """The box-only baseline: every RoI gets the code of the box-only pose, whatever its features.

    The translation code is all zeros (the object centre on the RoI ray at the depth prior
    ``z_prior``) and the rotation code is the identity's (``R_m2c = R_roi``), class-agnostic. It has
    no parameters; it measures what the RoI camera alone gives, the floor any learned head must
    beat.

    Args:
        rotation_dim: 4 or 6 (``PoseCoder.rotation_dim``).

    Shape:
        - input: ``(R, ...)``, only ``R``, dtype and device are used.
        - output: ``(rot_codes (R, 1, rotation_dim), trans_codes (R, 1, 3))``.

    Example:
        >>> rot, trans = BoxOnlyPosePredictor()(torch.randn(2, 8))
        >>> rot[:, 0], trans.abs().sum()
        (tensor([[1., 0., 0., 0.],
                [1., 0., 0., 0.]]), tensor(0.))
    """

    def __init__(self, rotation_dim: int = 4) -> None:
        super().__init__()
        self.rotation_dim = _check_rotation_dim(rotation_dim)
        self.class_agnostic = True
        self.num_outputs = 1
        identity = torch.tensor(_identity_rotation_code(self.rotation_dim))
        self.register_buffer("identity_code", identity, persistent=False)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        n = x.shape[0]
        rot = self.identity_code.to(x.dtype).expand(n, 1, self.rotation_dim).clone()
        trans = x.new_zeros((n, 1, 3))
        return rot, trans


class ConstantPosePredictor(nn.Module):
    """A fixed pose code per class, whatever the features: the *fitted* box-only baseline.

    :class:`BoxOnlyPosePredictor` predicts the identity-and-zero code for every class; this one
    predicts given per-class codes, e.g. those that fit a training set best (the benchmark fits the
    per-class median translation code and the chordal mean rotation). No parameters; the codes are
    buffers, saved in the ``state_dict``.

    Args:
        rot_codes: ``(K, rotation_dim)`` rotation codes, row ``k`` for label ``k`` (row 0, the
            background, is never used), ``rotation_dim`` 4 or 6; every other row must be a valid
            code (a non-zero quaternion, two independent 6D columns).
        trans_codes: ``(K, 3)`` translation codes.

    Shape:
        - input: ``(R, ...)``, only ``R``, dtype and device are used.
        - output: ``(rot_codes (R, K, rotation_dim), trans_codes (R, K, 3))``.

    Example:
        >>> predictor = ConstantPosePredictor(torch.tensor([[1.0, 0, 0, 0], [0.0, 0, 0, 1]]), torch.zeros(2, 3))
        >>> rot, trans = predictor(torch.randn(3, 8))
        >>> rot.shape, rot[0, 1]
        (torch.Size([3, 2, 4]), tensor([0., 0., 0., 1.]))
    """

    def __init__(self, rot_codes: Tensor, trans_codes: Tensor) -> None:
        super().__init__()
        if not isinstance(rot_codes, Tensor) or rot_codes.dim() != 2 or rot_codes.shape[1] not in (4, 6):
            shape = tuple(rot_codes.shape) if isinstance(rot_codes, Tensor) else type(rot_codes).__name__
            raise ValueError(f"rot_codes must have shape (K, 4) or (K, 6), instead got {shape}")
        if not isinstance(trans_codes, Tensor) or tuple(trans_codes.shape) != (rot_codes.shape[0], 3):
            shape = tuple(trans_codes.shape) if isinstance(trans_codes, Tensor) else type(trans_codes).__name__
            raise ValueError(f"trans_codes must have shape ({rot_codes.shape[0]}, 3), instead got {shape}")
        for name, codes in (("rot_codes", rot_codes), ("trans_codes", trans_codes)):
            if not codes.is_floating_point():
                raise TypeError(f"{name} must be a floating-point tensor, instead got dtype {codes.dtype}")
            if not bool(torch.isfinite(codes).all()):
                raise ValueError(f"{name} must be finite, instead got {int((~torch.isfinite(codes)).sum())} "
                                 f"non-finite values")
        if rot_codes.shape[0] < 2:
            raise ValueError(f"rot_codes must have a row per label, the background's (row 0, never used) and one per "
                             f"object: at least 2 rows, instead got {rot_codes.shape[0]}")
        # Decoding trusts the predictor's codes (no per-RoI check): refuse one that is no rotation.
        _check_rotation_code(rot_codes[1:], "quat" if rot_codes.shape[1] == 4 else "6d", "rot_codes", first_row=1)
        self.rotation_dim = int(rot_codes.shape[1])
        self.class_agnostic = False
        self.num_outputs = int(rot_codes.shape[0])
        self.register_buffer("rot_codes", rot_codes.detach().clone())
        self.register_buffer("trans_codes", trans_codes.detach().clone())

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        n = x.shape[0]
        rot = self.rot_codes.to(x.dtype).unsqueeze(0).expand(n, -1, -1).clone()
        trans = self.trans_codes.to(x.dtype).unsqueeze(0).expand(n, -1, -1).clone()
        return rot, trans
