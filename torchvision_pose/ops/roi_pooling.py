"""RoI pooling from every FPN level at once, fused per position: a parameter-free form of the
"adaptive feature pooling" of Liu et al., "Path Aggregation Network for Instance Segmentation"
(CVPR 2018), which passes each level's pooled grid through its own layer before the fusion.

torchvision's :class:`~torchvision.ops.MultiScaleRoIAlign` reads each box from one level, chosen
by the box's size (Lin et al., FPN, Eq. 1): a box under 112 px (the square root of its area) reads
the finest level, whose features come from the shallowest backbone stage plus the top-down path.
Pooling the box from all levels and keeping the per-position maximum lets the head see the
coarser levels' larger receptive fields too, at the cost of one ``roi_align`` per level. (On
``benchmarks/accuracy.py``'s tabletop suite, whose objects all read the finest level, it made the
pose worse: ``benchmarks/README.md``, "Pooling every FPN level".)"""

from __future__ import annotations

from typing import Optional, Union

import torch
from torch import Tensor, nn
from torchvision.ops import roi_align

__all__ = ["AllLevelsRoIAlign"]

_FUSIONS = ("max", "mean")


def _level_scale(feature: Tensor, image_height: int) -> float:
    """``2 ** k`` nearest to the level's height over the largest image's (torchvision's
    ``MultiScaleRoIAlign`` infers its scales the same way, from the first side)."""
    approx = float(feature.shape[-2]) / float(image_height)
    return 2.0 ** float(torch.tensor(approx).log2().round())


def _rois(boxes: list[Tensor]) -> Tensor:
    """``(K, 5)`` rows ``(image index, x1, y1, x2, y2)`` in the boxes' own dtype (torchvision's
    format; under autocast ``roi_align`` computes in float32 whatever the features' dtype)."""
    ids = [torch.full_like(b[:, :1], float(i)) for i, b in enumerate(boxes)]
    return torch.cat([torch.cat(ids, dim=0), torch.cat(boxes, dim=0)], dim=1)


class AllLevelsRoIAlign(nn.Module):
    """RoIAlign of every box on every listed feature level, fused by the per-position max (or mean).

    A drop-in replacement for :class:`~torchvision.ops.MultiScaleRoIAlign` (same call, same
    output shape): it has ``featmap_names`` and ``output_size``, takes the feature dict, the per-image
    boxes and the images' sizes, and returns ``(K, C, S, S)`` for the ``K`` boxes of all images in
    order. It pools from the listed levels the dict holds (others are skipped, as there). As
    there, each level's scale is the power of two nearest to its height over the largest height in
    ``image_shapes`` (the resized images before padding), and ``aligned=False``; unlike there, the
    scales are inferred on every call, not cached from the first. Boxes keep their
    dtype: the features and boxes must share it, or run under autocast (as ``roi_align`` needs). No
    parameters: the levels must have the same channels (an FPN's).

    Args:
        featmap_names: the levels to pool from, keys of the feature dict (e.g. ``["0", "1", "2",
            "3"]`` for torchvision's FPN without its ``"pool"`` level).
        output_size: side ``S`` (int) or ``(S_h, S_w)`` of the pooled maps.
        sampling_ratio: bilinear samples per bin side (``roi_align``'s; ``<= 0``: adaptive).
        fusion: ``"max"`` or ``"mean"`` over the levels (PANet fuses by max or sum).

    Shape:
        - ``x``: ``{name: (B, C, H_l, W_l)}``.
        - ``boxes``: ``B`` tensors ``(N_i, 4)``, ``(x1, y1, x2, y2)`` in the image's pixels.
        - ``image_shapes``: ``B`` ``(height, width)`` pairs.
        - output: ``(sum N_i, C, S_h, S_w)``.

    Example:
        >>> pool = AllLevelsRoIAlign(["0", "1"], output_size=7, sampling_ratio=2)
        >>> x = {"0": torch.rand(2, 8, 32, 32), "1": torch.rand(2, 8, 16, 16)}
        >>> boxes = [torch.tensor([[0.0, 0.0, 20.0, 30.0]]), torch.tensor([[4.0, 4.0, 60.0, 60.0]])]
        >>> pool(x, boxes, [(64, 64), (64, 64)]).shape
        torch.Size([2, 8, 7, 7])
    """

    def __init__(
        self,
        featmap_names: list[str],
        output_size: Union[int, tuple[int, int], list[int]],
        sampling_ratio: int,
        *,
        fusion: str = "max",
    ) -> None:
        super().__init__()
        if not isinstance(featmap_names, (list, tuple)) or not featmap_names or not all(
            isinstance(n, str) for n in featmap_names
        ):
            raise ValueError(f"featmap_names must be a non-empty list of str, instead got {featmap_names!r}")
        sizes = (output_size, output_size) if isinstance(output_size, int) else output_size
        if (
            not isinstance(sizes, (tuple, list))
            or len(sizes) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes)
        ):
            raise ValueError(f"output_size must be a positive int or a pair of them, instead got {output_size!r}")
        if isinstance(sampling_ratio, bool) or not isinstance(sampling_ratio, int):
            raise ValueError(f"sampling_ratio must be an int, instead got {sampling_ratio!r}")
        if fusion not in _FUSIONS:
            raise ValueError(f"fusion must be one of {_FUSIONS}, instead got {fusion!r}")
        self.featmap_names = list(featmap_names)
        self.output_size = (int(sizes[0]), int(sizes[1]))
        self.sampling_ratio = sampling_ratio
        self.fusion = fusion

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]) -> Tensor:
        if len(image_shapes) == 0:
            raise ValueError("image_shapes must hold one (height, width) per image, instead got an empty list")
        if len(boxes) != len(image_shapes):
            raise ValueError(f"boxes and image_shapes must have one entry per image, instead got {len(boxes)} "
                             f"and {len(image_shapes)}")
        # The largest (unpadded) image, as torchvision's MultiScaleRoIAlign takes it.
        height = 0
        for shape in image_shapes:
            height = max(height, shape[0])
        rois = _rois(boxes)
        fused: Optional[Tensor] = None
        channels = -1
        used = 0
        for name in self.featmap_names:
            # The listed levels that x holds, as MultiScaleRoIAlign filters them (torchvision's
            # MobileNetV3-FPN lists "0"-"3" and returns "0", "1" and "pool").
            if name not in x:
                continue
            used += 1
            feature = x[name]
            if channels >= 0 and feature.shape[1] != channels:
                raise ValueError(f"the levels must have the same channels, instead got {feature.shape[1]} for "
                                 f"level '{name}' and {channels} for the ones before it")
            channels = feature.shape[1]
            pooled = roi_align(feature, rois, self.output_size, spatial_scale=_level_scale(feature, height),
                               sampling_ratio=self.sampling_ratio, aligned=False)
            # A running max / sum: one level's pooled maps held at a time, not all of them.
            if fused is None:
                fused = pooled
            elif self.fusion == "max":
                fused = torch.maximum(fused, pooled)
            else:
                fused = fused + pooled
        if fused is None:
            raise ValueError(f"x must hold at least one of the levels {self.featmap_names}, instead got keys "
                             f"{list(x.keys())}")
        if self.fusion == "mean":
            fused = fused / float(used)
        return fused

    def extra_repr(self) -> str:
        return (f"featmap_names={self.featmap_names}, output_size={self.output_size}, "
                f"sampling_ratio={self.sampling_ratio}, fusion={self.fusion!r}")
