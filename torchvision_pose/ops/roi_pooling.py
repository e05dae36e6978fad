"""RoI pooling from every FPN level at once, fused per position (Liu et al., "Path Aggregation Network
for Instance Segmentation", CVPR 2018, "adaptive feature pooling").

torchvision's :class:`~torchvision.ops.MultiScaleRoIAlign` reads each box from one level, chosen
by the box's size (Lin et al., FPN, Eq. 1): on small images every object lands on the finest level,
whose features come from the shallowest backbone stage plus the top-down path. Pooling the box from
all levels and keeping the per-position maximum lets the head see the coarser levels' larger
receptive fields too, at the cost of one ``roi_align`` per level (small against the head that
follows).
"""

from __future__ import annotations

import math
from typing import Union

import torch
from torch import Tensor, nn
from torchvision.ops import roi_align

__all__ = ["AllLevelsRoIAlign"]

_FUSIONS = ("max", "mean")


def _level_scale(feature: Tensor, image_size: tuple[int, int], name: str) -> float:
    """``2 ** k`` nearest to the feature map's size over the (padded) image's, the same from both
    sides (as :class:`~torchvision.ops.MultiScaleRoIAlign` infers its scales)."""
    scales = []
    for f, s in zip(feature.shape[-2:], image_size):
        scales.append(2.0 ** round(math.log2(float(f) / float(s))))
    if scales[0] != scales[1]:
        raise ValueError(f"feature map {name!r} must have one power-of-two scale against the image, instead got "
                         f"{tuple(feature.shape[-2:])} for an image of {tuple(image_size)} (scales {scales})")
    return scales[0]


class AllLevelsRoIAlign(nn.Module):
    """RoIAlign of every box on every listed feature level, fused by the per-position max (or mean).

    A drop-in replacement for :class:`~torchvision.ops.MultiScaleRoIAlign` (same call, same
    output shape): it has ``featmap_names`` and ``output_size``, takes the feature dict, the per-image
    boxes and the images' sizes, and returns ``(K, C, S, S)`` for the ``K`` boxes of all images in
    order. Each level's scale is inferred from its size against the largest image of the batch
    (the padded batch's), as torchvision does; ``aligned=False`` as there. No parameters: the levels
    must have the same channels (an FPN's).

    Args:
        featmap_names: the levels to pool from, keys of the feature dict (e.g. ``["0", "1", "2",
            "3"]`` for torchvision's FPN without its ``"pool"`` level).
        output_size: side ``S`` (int) or ``(S_h, S_w)`` of the pooled maps.
        sampling_ratio: bilinear samples per bin side (``roi_align``'s; ``<= 0``: adaptive).
        fusion: ``"max"`` (PANet's choice) or ``"mean"`` over the levels.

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
        missing = [n for n in self.featmap_names if n not in x]
        if missing:
            raise ValueError(f"x must hold the levels {self.featmap_names}, instead got keys {sorted(x)} "
                             f"(missing {missing})")
        if len(boxes) != len(image_shapes):
            raise ValueError(f"boxes and image_shapes must have one entry per image, instead got {len(boxes)} "
                             f"and {len(image_shapes)}")
        levels = [x[n] for n in self.featmap_names]
        channels = levels[0].shape[1]
        if any(f.shape[1] != channels for f in levels):
            raise ValueError(f"the levels must have the same channels, instead got "
                             f"{[int(f.shape[1]) for f in levels]} for {self.featmap_names}")
        # The padded batch's size, as torchvision's MultiScaleRoIAlign takes it.
        padded = (max(int(s[0]) for s in image_shapes), max(int(s[1]) for s in image_shapes)) if image_shapes \
            else (int(levels[0].shape[-2]), int(levels[0].shape[-1]))
        rois = torch.cat(
            [torch.cat([torch.full_like(b[:, :1], float(i)), b], dim=1) for i, b in enumerate(boxes)], dim=0
        ) if boxes else levels[0].new_zeros((0, 5))
        rois = rois.to(dtype=levels[0].dtype)
        pooled = [
            roi_align(f, rois, self.output_size, spatial_scale=_level_scale(f, padded, n),
                      sampling_ratio=self.sampling_ratio, aligned=False)
            for n, f in zip(self.featmap_names, levels)
        ]
        stacked = torch.stack(pooled, dim=0)
        if self.fusion == "max":
            return stacked.amax(dim=0)
        return stacked.mean(dim=0)

    def extra_repr(self) -> str:
        return (f"featmap_names={self.featmap_names}, output_size={self.output_size}, "
                f"sampling_ratio={self.sampling_ratio}, fusion={self.fusion!r}")
