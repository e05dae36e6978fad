"""Pose-aware transforms on ``(image, target)`` pairs.

Every transform is a callable ``(image, target) -> (image, target)``; ``image`` is a ``(C, H, W)``
float tensor and ``target`` the dict of the dataset loaders (:class:`~torchvision_pose.datasets.BOPDataset`).

**Geometric transforms** (:class:`Resize`, :class:`Crop`, :class:`RandomCrop`, :class:`Pad`,
:class:`Zoom`) are affine pixel maps ``u' = a_x u + b_x``, ``v' = a_y v + b_y`` in the OpenCV
pixel-centre convention of ``docs/conventions.md`` (the centre of pixel column ``i`` is ``u = i``).
They resample the image, ``masks`` and ``depth`` with exactly that map and update

* ``intrinsics``: ``K' = A K`` with ``A = [[a_x, 0, b_x], [0, a_y, b_y], [0, 0, 1]]``, so that a
  pixel's ray is unchanged: ``K'^-1 [u', v', 1]^T = K^-1 [u, v, 1]^T``, and a 3D point projects
  to the mapped pixel. Resizing by ``s`` is ``u' = s (u + 0.5) - 0.5`` (``fx' = s fx``,
  ``cx' = s (cx + 0.5) - 0.5``; the image's outer edges ``-0.5`` and ``W - 0.5`` map to
  ``-0.5`` and ``W' - 0.5``); cropping at ``(x0, y0)`` is ``u' = u - x0`` (``cx' = cx - x0``);
* ``boxes`` (pixel edges, same frame): mapped by the same affine map;
* poses (``rotations``, ``translations``) and depth values: unchanged (the camera centre and axes
  do not move, only its intrinsics change).

Transforms that cut the image (:class:`Crop`, :class:`RandomCrop`, :class:`Zoom`) clip the boxes to
the new image, ``[-0.5, W' - 0.5] x [-0.5, H' - 0.5]``, and drop the instances left with an empty box
(or an empty mask, when ``masks`` is present) from every per-instance field. A clipped box that was
its mask's box (a visible box, the loaders' default) becomes the box of what is left of the mask;
other boxes (e.g. YCB-Video's ``box="file"``) are only clipped. ``visib_fract`` (the visible share
of the object's projection) is multiplied by the share of its mask that is still in the image (mask
pixels after the cut over those before, the latter times the cut's area scale for :class:`Zoom`), so
an object half cut off is half as visible; without ``masks`` it is left as it was.

**Photometric transforms** (:class:`ColorJitter`, :class:`GaussianBlur`, :class:`GaussianNoise`)
change only the image. :class:`RandomBackground` also sets ``depth`` to ``0`` ("no measurement")
on the pixels whose colour it replaces, so that depth never describes a background the image no
longer shows.

:class:`HorizontalFlip` refuses to run unless told how each object maps onto its mirror image:
a mirrored image shows the mirror image of the object, which is not a rigid pose of it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from torchvision_pose._checks import check_positive, is_integer
from torchvision_pose.datasets._boxes import mask_to_box

__all__ = [
    "ColorJitter",
    "Compose",
    "Crop",
    "GaussianBlur",
    "GaussianNoise",
    "HorizontalFlip",
    "Pad",
    "RandomApply",
    "RandomBackground",
    "RandomCrop",
    "Resize",
    "Zoom",
    "INSTANCE_KEYS",
    "affine_intrinsics",
    "select_instances",
]

Target = dict[str, Any]
Transform = Callable[[Tensor, Target], tuple[Tensor, Target]]

#: Target fields with one entry per instance, indexed together when instances are dropped.
INSTANCE_KEYS = ("boxes", "labels", "rotations", "translations", "masks", "visib_fract", "obj_ids")


def _check_image(image: object) -> Tensor:
    if not isinstance(image, Tensor):
        raise TypeError(f"image must be a torch.Tensor, instead got {type(image).__name__}")
    if image.dim() != 3:
        raise ValueError(f"image must have shape (C, H, W), instead got {tuple(image.shape)}")
    if not image.is_floating_point():
        raise TypeError(f"image must be of floating-point type, instead got {image.dtype}")
    return image


def _check_target(image: Tensor, target: Target, transform: str) -> None:
    """The target fields a geometric transform maps must fit the image and each other: resampled
    or cut otherwise, they would silently stop matching it."""
    H, W = image.shape[-2:]
    K = target.get("intrinsics")
    if K is not None and (not isinstance(K, Tensor) or tuple(K.shape) != (3, 3)):
        raise ValueError(f"{transform}: target['intrinsics'] must be a (3, 3) tensor, instead got "
                         f"{tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__}")
    boxes = target.get("boxes")
    if boxes is not None and (not isinstance(boxes, Tensor) or boxes.dim() != 2 or boxes.shape[-1] != 4):
        raise ValueError(f"{transform}: target['boxes'] must be an (N, 4) tensor, instead got "
                         f"{tuple(boxes.shape) if isinstance(boxes, Tensor) else type(boxes).__name__}")
    lengths = {k: len(target[k]) for k in INSTANCE_KEYS if isinstance(target.get(k), Tensor)}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{transform}: the per-instance fields must have one entry per instance, instead got "
                         + ", ".join(f"{k} {n}" for k, n in lengths.items()))
    masks = target.get("masks")
    if isinstance(masks, Tensor) and (masks.dim() != 3 or tuple(masks.shape[-2:]) != (H, W)):
        raise ValueError(f"{transform}: target['masks'] must have shape (N, {H}, {W}) to match the image, "
                         f"instead got {tuple(masks.shape)}")
    depth = target.get("depth")
    if isinstance(depth, Tensor) and tuple(depth.shape) != (H, W):
        raise ValueError(f"{transform}: target['depth'] must have shape ({H}, {W}) to match the image, "
                         f"instead got {tuple(depth.shape)}")


def _pair(value: int | Sequence[int], name: str) -> tuple[int, int]:
    # (height, width) from an int or a pair, like torchvision.
    if is_integer(value):
        pair = (value, value)
    elif isinstance(value, (str, bytes)) or not isinstance(value, Sequence | Tensor):
        pair = (value,)
    else:
        pair = tuple(value.tolist() if isinstance(value, Tensor) else value)
    if len(pair) != 2 or not all(is_integer(v) and v > 0 for v in pair):
        raise ValueError(f"{name} must be a positive int or a (height, width) pair, instead got {value!r}")
    return int(pair[0]), int(pair[1])


# ---------------------------------------------------------------------------- target geometry


def affine_intrinsics(K: Tensor, a_x: float, b_x: float, a_y: float, b_y: float) -> Tensor:
    """``A K`` for the pixel map ``u' = a_x u + b_x``, ``v' = a_y v + b_y``.

    Args:
        K: ``(3, 3)`` intrinsics in pixels.

    Returns:
        ``(3, 3)`` intrinsics of the same dtype, such that ``K'^-1 [u', v', 1] = K^-1 [u, v, 1]``.

    Example:
        >>> K = torch.tensor([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
        >>> affine_intrinsics(K, 0.5, -0.25, 0.5, -0.25)[0]  # resize by 0.5: s(cx + 0.5) - 0.5
        tensor([250.0000,   0.0000, 159.5000])
    """
    A = torch.tensor([[a_x, 0.0, b_x], [0.0, a_y, b_y], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return (A @ K.to(torch.float64)).to(K.dtype)


def _map_target(target: Target, a_x: float, b_x: float, a_y: float, b_y: float) -> Target:
    out = dict(target)
    if "intrinsics" in out:
        out["intrinsics"] = affine_intrinsics(out["intrinsics"], a_x, b_x, a_y, b_y)
    if "boxes" in out:
        b = out["boxes"].to(torch.float64)
        x1, x2 = a_x * b[:, 0] + b_x, a_x * b[:, 2] + b_x
        y1, y2 = a_y * b[:, 1] + b_y, a_y * b[:, 3] + b_y
        out["boxes"] = torch.stack([x1, y1, x2, y2], dim=-1).to(out["boxes"].dtype)
    return out


def select_instances(target: Target, keep: Tensor) -> Target:
    """Index every per-instance field (:data:`INSTANCE_KEYS`) of ``target`` with ``keep``.

    Args:
        keep: ``(N,)`` bool mask or int64 indices.

    Example:
        >>> select_instances({"labels": torch.tensor([1, 2]), "image_id": 3}, torch.tensor([False, True]))
        {'labels': tensor([2]), 'image_id': 3}
    """
    out = dict(target)
    for key in INSTANCE_KEYS:
        if key in out:
            out[key] = out[key][keep]
    return out


def _mask_box(masks: Tensor, i: int) -> Tensor | None:
    mb = mask_to_box(masks[i].detach().cpu().numpy() != 0)
    return None if mb is None else torch.from_numpy(mb)


def _cut_visibility(target: Target, before: Target, area_scale: float) -> Target:
    """Scale ``visib_fract`` by the share of each instance's mask that the cut kept (``area_scale``:
    output pixels per input pixel); without masks it is left as it was."""
    masks, old_masks, visib = target.get("masks"), before.get("masks"), target.get("visib_fract")
    if (visib is None or masks is None or old_masks is None or masks.dim() != 3 or old_masks.dim() != 3
            or not masks.shape[0] == old_masks.shape[0] == visib.shape[0]) or visib.numel() == 0:
        return target
    kept = (masks.flatten(1) != 0).sum(dim=1).to(torch.float64)
    was = (old_masks.flatten(1) != 0).sum(dim=1).to(torch.float64) * area_scale
    # Nearest-pixel resampling can count a few pixels more than the exact area: a share is <= 1.
    share = torch.where(was > 0, (kept / was.clamp(min=1e-12)).clamp(max=1.0), torch.ones_like(was))
    out = dict(target)
    out["visib_fract"] = (visib.to(torch.float64) * share.to(visib.device)).to(visib.dtype)
    return out


def _clip_to_image(target: Target, height: int, width: int, before: Target | None = None,
                   slack: float = 0.0, area_scale: float = 1.0) -> Target:
    """Clip the boxes of a cut's output ``target`` to the image; ``before`` is the cut's input (the
    same instances, in order), whose visible boxes (those equal to their mask's box) are tightened
    and whose ``visib_fract`` is scaled by the share of the mask kept (:func:`_cut_visibility`)."""
    if before is not None:
        target = _cut_visibility(target, before, area_scale)
    if "boxes" not in target:
        return target
    b = target["boxes"].clone()
    b[:, 0::2] = b[:, 0::2].clamp(-0.5, width - 0.5)
    b[:, 1::2] = b[:, 1::2].clamp(-0.5, height - 0.5)
    masks, old_masks = target.get("masks"), None if before is None else before.get("masks")
    if masks is not None and old_masks is not None and masks.dim() == 3 and masks.shape[0] == b.shape[0]:
        # A visible box that the cut clipped is the box of what is left of its mask: the clamped
        # box still spans the parts seen only outside the new image. Each side moves in to the
        # mask's when that is more than `slack` pixels inside (the masks' nearest-pixel rounding
        # of a resampling cut; 0 for an integer crop, whose masks are exact). Boxes that were not
        # their mask's box (amodal ones) are only clamped.
        sign = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=b.dtype, device=b.device)  # inward per side
        for i in torch.nonzero((b != target["boxes"]).any(dim=1)).flatten().tolist():
            was = _mask_box(old_masks, i)
            if was is None or not torch.allclose(before["boxes"][i].detach().cpu().double(), was, atol=1e-3, rtol=0):
                continue
            m = _mask_box(masks, i)
            if m is not None:
                m = m.to(b)
                b[i] = torch.where((m - b[i]) * sign > slack, m, b[i])
    out = dict(target)
    out["boxes"] = b
    keep = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    if "masks" in out and out["masks"].shape[0] == keep.shape[0]:
        keep &= (out["masks"].flatten(1) != 0).any(dim=1)
    if bool(keep.all()):
        return out
    return select_instances(out, keep)


def _crop_dense(x: Tensor, left: int, top: int, width: int, height: int, fill: float = 0.0) -> Tensor:
    # A window of the last two dims; parts outside the input are `fill` (a window inside, across
    # or wholly outside the border: the overlap, if any, is copied).
    H, W = x.shape[-2:]
    out = x.new_full((*x.shape[:-2], height, width), fill)
    x0, x1 = max(left, 0), min(left + width, W)
    y0, y1 = max(top, 0), min(top + height, H)
    if x1 > x0 and y1 > y0:
        out[..., y0 - top:y1 - top, x0 - left:x1 - left] = x[..., y0:y1, x0:x1]
    return out


def _dense_fields(target: Target, fn: Callable[[Tensor, str], Tensor]) -> Target:
    out = dict(target)
    for key in ("masks", "depth"):
        if key in out:
            out[key] = fn(out[key], key)
    return out


# ---------------------------------------------------------------------------- composition


class Compose:
    """Apply transforms in order.

    Example:
        >>> t = Compose([Resize(scale=0.5), GaussianNoise(0.01)])
    """

    def __init__(self, transforms: Sequence[Transform]) -> None:
        for i, t in enumerate(transforms):
            if not callable(t):
                raise TypeError(f"transforms[{i}] must be callable, instead got {type(t).__name__}")
        self.transforms = list(transforms)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        for t in self.transforms:
            image, target = t(image, target)
        return image, target

    def __repr__(self) -> str:
        inner = "\n".join(f"    {t!r}," for t in self.transforms)
        return f"{type(self).__name__}([\n{inner}\n])"


class RandomApply:
    """Apply ``transform`` with probability ``p`` (``torch`` global RNG).

    Example:
        >>> t = RandomApply(GaussianBlur(5), p=0.3)
    """

    def __init__(self, transform: Transform, p: float = 0.5) -> None:
        if not callable(transform):
            raise TypeError(f"transform must be callable, instead got {type(transform).__name__}")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], instead got {p}")
        self.transform, self.p = transform, float(p)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        if torch.rand(()) < self.p:
            return self.transform(image, target)
        return image, target

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.transform!r}, p={self.p})"


# ---------------------------------------------------------------------------- geometric


class Resize:
    """Resize the image to ``size`` or by ``scale``; the pixel map is ``u' = s_x (u + 0.5) - 0.5``.

    ``s_x = W' / W`` and ``s_y = H' / H`` exactly (with ``scale``, ``W' = round(W * scale)``, so the
    applied factor is the rounded one). The image is resampled bilinearly (antialiased when
    shrinking), ``masks`` and ``depth`` by the nearest pixel (``nearest-exact``, the same
    pixel-centre map; depth values are never blended across an object edge). It drops no
    instance: the object is still in the image, though a mask of a few pixels shrunk enough may
    come out empty (its box, mapped exactly, stays).

    Args:
        size: ``(height, width)``, or an int for the shorter side (aspect kept, the longer side
            truncated to an integer, as torchvision).
        scale: a factor instead of ``size``.
        max_size: with an int ``size`` (only), the longer side is at most this (larger than ``size``).
        antialias: antialias the image when shrinking.

    Example:
        >>> K = torch.tensor([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
        >>> image, target = Resize((240, 320))(torch.rand(3, 480, 640), {"intrinsics": K})
        >>> image.shape, target["intrinsics"][0]
        (torch.Size([3, 240, 320]), tensor([250.0000,   0.0000, 159.5000]))
    """

    def __init__(
        self,
        size: int | Sequence[int] | None = None,
        *,
        scale: float | None = None,
        max_size: int | None = None,
        antialias: bool = True,
    ) -> None:
        if (size is None) == (scale is None):
            raise ValueError(f"give exactly one of size and scale, instead got size={size!r}, scale={scale!r}")
        if is_integer(size):
            if size <= 0:  # type: ignore[operator]
                raise ValueError(f"size must be positive, instead got {size}")
            size = int(size)  # type: ignore[arg-type]
        elif size is not None:
            size = _pair(size, "size")
        if scale is not None:
            scale = check_positive(scale, "scale")
        if max_size is not None:
            if not isinstance(size, int):
                raise ValueError(f"max_size applies to an int size (the shorter side), as in torchvision, instead "
                                 f"got max_size={max_size!r} with {'scale' if size is None else 'size'}="
                                 f"{scale if size is None else size!r}")
            if not (is_integer(max_size) and max_size > size):
                raise ValueError(f"max_size must be an int larger than size={size}, instead got {max_size!r}")
        self.size, self.scale, self.max_size, self.antialias = size, scale, max_size, antialias

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        """``(H', W')`` for an input of ``(height, width)``."""
        if self.scale is not None:
            return max(1, round(height * self.scale)), max(1, round(width * self.scale))
        if isinstance(self.size, tuple):
            return self.size
        # torchvision's _compute_resized_output_size: the longer side truncated, not rounded
        short, long = min(height, width), max(height, width)
        new_short, new_long = self.size, int(self.size * long / short)
        if self.max_size is not None and new_long > self.max_size:
            new_short, new_long = int(self.max_size * new_short / new_long), self.max_size
        return (new_short, new_long) if height <= width else (new_long, new_short)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        _check_target(image, target, "Resize")
        H, W = image.shape[-2:]
        Ho, Wo = self.output_size(H, W)
        sx, sy = Wo / W, Ho / H
        shrink = Ho < H or Wo < W
        image = F.interpolate(image[None], size=(Ho, Wo), mode="bilinear", align_corners=False,
                              antialias=self.antialias and shrink)[0]
        target = _map_target(target, sx, 0.5 * sx - 0.5, sy, 0.5 * sy - 0.5)

        def nearest(x: Tensor, key: str) -> Tensor:
            if x.dim() == 3 and x.shape[0] == 0:  # no instances (interpolate refuses an empty stack)
                return x.new_zeros((0, Ho, Wo))
            src = x.to(torch.uint8) if x.dtype == torch.bool else x  # interpolate takes no bool tensors
            x4 = src[None] if x.dim() == 3 else src[None, None]
            y = F.interpolate(x4, size=(Ho, Wo), mode="nearest-exact").to(x.dtype)
            return y[0] if x.dim() == 3 else y[0, 0]

        return image, _dense_fields(target, nearest)

    def __repr__(self) -> str:
        what = f"size={self.size}" if self.scale is None else f"scale={self.scale}"
        return f"{type(self).__name__}({what})"


class Crop:
    """Cut the window ``[left, left + width) x [top, top + height)`` (integer pixels); the map is
    ``u' = u - left``, ``v' = v - top``. Parts of the window outside the image are zero (image,
    masks, depth). Boxes are clipped and emptied instances dropped (module docstring).

    Example:
        >>> image, target = Crop(10, 20, 64, 48)(torch.rand(3, 480, 640), {"intrinsics": torch.eye(3)})
        >>> image.shape, target["intrinsics"][:2, 2]
        (torch.Size([3, 48, 64]), tensor([-10., -20.]))
    """

    def __init__(self, left: int, top: int, width: int, height: int) -> None:
        for name, v in (("left", left), ("top", top)):
            if not is_integer(v):
                raise TypeError(f"{name} must be an int (a pixel index), instead got {v!r}")
        for name, v in (("width", width), ("height", height)):
            if not is_integer(v) or v <= 0:
                raise ValueError(f"{name} must be a positive int, instead got {v!r}")
        self.left, self.top, self.width, self.height = int(left), int(top), int(width), int(height)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        return _crop(image, target, self.left, self.top, self.width, self.height)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(left={self.left}, top={self.top}, width={self.width}, height={self.height})"


def _crop(image: Tensor, target: Target, left: int, top: int, width: int, height: int) -> tuple[Tensor, Target]:
    _check_image(image)
    _check_target(image, target, "Crop")
    image = _crop_dense(image, left, top, width, height)
    out = _map_target(target, 1.0, -float(left), 1.0, -float(top))
    out = _dense_fields(out, lambda x, key: _crop_dense(x, left, top, width, height))
    return image, _clip_to_image(out, height, width, target)


class RandomCrop:
    """Crop a ``size`` window at a uniformly random integer offset (``torch`` global RNG).

    Args:
        size: ``(height, width)`` or an int.
        pad_if_needed: allow windows larger than the image (the outside is zero); otherwise an
            image smaller than ``size`` raises ``ValueError``.

    Example:
        >>> image, target = RandomCrop((240, 320))(torch.rand(3, 480, 640), {"intrinsics": torch.eye(3)})
        >>> image.shape, bool(target["intrinsics"][0, 2] <= 0)
        (torch.Size([3, 240, 320]), True)
    """

    def __init__(self, size: int | Sequence[int], *, pad_if_needed: bool = False) -> None:
        self.size = _pair(size, "size")
        self.pad_if_needed = pad_if_needed

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        H, W = image.shape[-2:]
        h, w = self.size
        if (h > H or w > W) and not self.pad_if_needed:
            raise ValueError(f"RandomCrop size (height, width) = {self.size} is larger than the image "
                             f"({H}, {W}); pass pad_if_needed=True or Resize first")
        # With padding, the window may start left of/above the image by up to the excess size.
        lo_x, hi_x = min(0, W - w), max(0, W - w)
        lo_y, hi_y = min(0, H - h), max(0, H - h)
        left = int(torch.randint(lo_x, hi_x + 1, ()))
        top = int(torch.randint(lo_y, hi_y + 1, ()))
        return _crop(image, target, left, top, w, h)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self.size}, pad_if_needed={self.pad_if_needed})"


class Pad:
    """Pad the image by ``(left, top, right, bottom)`` pixels (an int pads all sides); the map is
    ``u' = u + left``, ``v' = v + top``. The image is padded with ``fill``, masks and depth with 0
    (no object, no measurement).

    Example:
        >>> image, target = Pad((4, 2, 0, 0))(torch.rand(3, 8, 8), {"intrinsics": torch.eye(3)})
        >>> image.shape, target["intrinsics"][:2, 2]
        (torch.Size([3, 10, 12]), tensor([4., 2.]))
    """

    def __init__(self, padding: int | Sequence[int], fill: float = 0.0) -> None:
        pad = (padding,) * 4 if is_integer(padding) else tuple(padding) if isinstance(padding, Sequence) else ()
        if len(pad) != 4 or not all(is_integer(p) and p >= 0 for p in pad):
            raise ValueError(
                f"padding must be an int or (left, top, right, bottom) of ints >= 0, instead got {padding!r}"
            )
        self.padding, self.fill = tuple(int(p) for p in pad), float(fill)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        _check_target(image, target, "Pad")
        left, top, right, bottom = self.padding
        H, W = image.shape[-2:]
        image = _crop_dense(image, -left, -top, W + left + right, H + top + bottom, self.fill)
        target = _map_target(target, 1.0, float(left), 1.0, float(top))
        target = _dense_fields(target, lambda x, key: _crop_dense(x, -left, -top, W + left + right, H + top + bottom))
        return image, target

    def __repr__(self) -> str:
        return f"{type(self).__name__}(padding={self.padding}, fill={self.fill})"


class Zoom:
    """Crop a region of interest and resize it to ``size``: a virtual camera with the same centre
    and axes and new intrinsics.

    The RoI ``(x1, y1, x2, y2)`` (pixel edges) is ``roi`` if given, else the box of instance
    ``instance`` of ``target["boxes"]`` (a uniformly random instance when ``instance`` is ``None``,
    the whole image when there is none), enlarged by ``context`` about its centre and, with
    ``keep_aspect``, widened to the aspect of ``size``. Its edges map to the output's edges:
    ``u' = (u - x1) W' / (x2 - x1) - 0.5``. Sampling is bilinear for the image (no antialiasing:
    meant for enlarging), nearest for masks and depth; outside the image is zero. Boxes are
    clipped and emptied instances dropped (module docstring).

    Args:
        size: output ``(height, width)`` or an int.
        roi: a fixed RoI ``(x1, y1, x2, y2)`` in input pixels.
        instance: which instance's box to zoom on when ``roi`` is ``None``.
        context: scale factor of the RoI about its centre (``1.2`` adds 10% on each side).
        keep_aspect: widen the RoI to the output aspect so the zoom is isotropic
            (``fx' / fx = fy' / fy``).

    Example:
        >>> t = {"intrinsics": torch.eye(3), "boxes": torch.tensor([[99.5, 99.5, 149.5, 149.5]])}
        >>> image, out = Zoom(100, context=1.0)(torch.rand(3, 480, 640), t)
        >>> out["boxes"]
        tensor([[-0.5000, -0.5000, 99.5000, 99.5000]])
    """

    def __init__(
        self,
        size: int | Sequence[int],
        roi: Sequence[float] | Tensor | None = None,
        *,
        instance: int | None = None,
        context: float = 1.0,
        keep_aspect: bool = True,
    ) -> None:
        self.size = _pair(size, "size")
        if roi is not None:
            r = [float(v) for v in (roi.tolist() if isinstance(roi, Tensor) else roi)]
            if len(r) != 4 or not (r[2] > r[0] and r[3] > r[1]):
                raise ValueError(f"roi must be (x1, y1, x2, y2) with x2 > x1 and y2 > y1, instead got {roi!r}")
            roi = r
        context = check_positive(context, "context")
        self.roi, self.instance, self.context, self.keep_aspect = roi, instance, context, keep_aspect

    def _roi(self, target: Target, height: int, width: int) -> list[float]:
        if self.roi is not None:
            return list(self.roi)
        boxes = target.get("boxes")
        if boxes is None or len(boxes) == 0:
            return [-0.5, -0.5, width - 0.5, height - 0.5]
        n = len(boxes)
        if self.instance is None:
            i = int(torch.randint(n, ()))
        elif -n <= self.instance < n:
            i = self.instance
        else:
            raise IndexError(f"Zoom instance {self.instance} is out of range for a target with {n} instances")
        box = [float(v) for v in boxes[i].tolist()]
        if not (all(map(math.isfinite, box)) and box[2] > box[0] and box[3] > box[1]):
            raise ValueError(f"Zoom: the box of instance {i}, {box}, must be finite with x2 > x1 and y2 > y1 to zoom "
                             "on")
        return box

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        _check_target(image, target, "Zoom")
        H, W = image.shape[-2:]
        Ho, Wo = self.size
        x1, y1, x2, y2 = self._roi(target, H, W)
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        rw, rh = (x2 - x1) * self.context, (y2 - y1) * self.context
        if self.keep_aspect:
            aspect = Wo / Ho
            if rw / rh < aspect:
                rw = rh * aspect
            else:
                rh = rw / aspect
        x1, y1 = cx - rw / 2, cy - rh / 2
        a_x, a_y = Wo / rw, Ho / rh
        b_x, b_y = -a_x * x1 - 0.5, -a_y * y1 - 0.5
        # Source pixel of each output pixel centre, in grid_sample's align_corners=False frame
        # (-1 and +1 are the outer edges -0.5 and W - 0.5).
        u = (torch.arange(Wo, dtype=torch.float64) - b_x) / a_x
        v = (torch.arange(Ho, dtype=torch.float64) - b_y) / a_y
        gx = (2 * u + 1) / W - 1
        gy = (2 * v + 1) / H - 1
        grid = torch.stack(torch.meshgrid(gx, gy, indexing="xy"), dim=-1)[None]

        def sample(x: Tensor, mode: str) -> Tensor:
            x4 = x[None] if x.dim() == 3 else x[None, None]
            if x4.shape[1] == 0:
                return x.new_zeros(x.shape[:-2] + (Ho, Wo))
            y = F.grid_sample(x4.to(torch.float64 if x.dtype == torch.float64 else torch.float32),
                              grid.to(torch.float64 if x.dtype == torch.float64 else torch.float32),
                              mode=mode, padding_mode="zeros", align_corners=False)
            y = y.to(x.dtype)
            return y[0] if x.dim() == 3 else y[0, 0]

        image = sample(image, "bilinear")
        out = _map_target(target, a_x, b_x, a_y, b_y)
        out = _dense_fields(out, lambda x, key: sample(x, "nearest"))
        return image, _clip_to_image(out, Ho, Wo, target, slack=1.0, area_scale=a_x * a_y)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self.size}, roi={self.roi}, context={self.context})"


class HorizontalFlip:
    """Mirror the image left-right, for objects whose mirror image is the object itself.

    A mirrored image shows the mirror image of each object. For an object without a mirror
    symmetry that is a different (chiral) object, so no rigid pose ``(R, t)`` of the original
    model explains the flipped image, and training on it teaches wrong poses. This transform
    therefore refuses to run unless ``reflections`` gives, for every label it meets, the
    model-frame reflection ``M`` (``(3, 3)``, ``det M = -1``, through the model origin) that
    maps the model onto itself. The flipped pose is then ``R' = F R M``, ``t' = F t`` with
    ``F = diag(-1, 1, 1)``, a proper rotation; the pixel map is ``u' = W - 1 - u`` and
    ``K'`` has ``cx' = W - 1 - cx`` (and skew ``-s``).

    Args:
        p: flip probability (``torch`` global RNG).
        reflections: label -> ``(3, 3)`` model-frame reflection. Required.

    Raises:
        ValueError: at construction without ``reflections``; when called on a target holding a
            label not in ``reflections``.

    Example:
        >>> HorizontalFlip()
        Traceback (most recent call last):
        ...
        ValueError: HorizontalFlip mirrors the objects: ...
    """

    def __init__(self, p: float = 0.5, *, reflections: Mapping[int, Tensor] | None = None) -> None:
        if reflections is None:
            raise ValueError(
                "HorizontalFlip mirrors the objects: a flipped image shows the mirror image of each "
                "object, which is not a rigid pose (R, t) of its model unless the object is "
                "mirror-symmetric, so the flipped pose targets would be wrong. Pass "
                "reflections={label: M} with each object's model-frame mirror symmetry M "
                "(3x3, det -1) if your objects are mirror-symmetric; otherwise do not flip "
                "(use Zoom / RandomCrop / photometric augmentation instead)."
            )
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], instead got {p}")
        refl = {}
        for label, M in reflections.items():
            M = torch.as_tensor(M, dtype=torch.float64)
            if M.shape != (3, 3):
                raise ValueError(f"reflections[{label}] must have shape (3, 3), instead got {tuple(M.shape)}")
            if not torch.allclose(M.T @ M, torch.eye(3, dtype=torch.float64), atol=1e-6) or \
                    abs(float(torch.linalg.det(M)) + 1) > 1e-6:
                raise ValueError(f"reflections[{label}] must be orthogonal with determinant -1 (a mirror), "
                                 f"instead got det = {float(torch.linalg.det(M)):.4g}")
            refl[int(label)] = M
        self.p, self.reflections = float(p), refl

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        _check_target(image, target, "HorizontalFlip")
        if torch.rand(()) >= self.p:
            return image, target
        W = image.shape[-1]
        out = dict(target)
        if "labels" in out:
            missing = sorted({int(v) for v in out["labels"].tolist()} - set(self.reflections))
            if missing:
                raise ValueError(f"HorizontalFlip has no mirror symmetry for labels {missing}: flipping them "
                                 f"would give non-rigid poses; pass reflections for them or do not flip")
        Fm = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
        if "intrinsics" in out:
            K = out["intrinsics"].to(torch.float64)
            Kf = torch.tensor([[-1.0, 0, W - 1], [0, 1, 0], [0, 0, 1]], dtype=torch.float64) @ K @ Fm
            out["intrinsics"] = Kf.to(out["intrinsics"].dtype)
        if "boxes" in out:
            b = out["boxes"]
            out["boxes"] = torch.stack([W - 1 - b[:, 2], b[:, 1], W - 1 - b[:, 0], b[:, 3]], dim=-1)
        if "rotations" in out:
            R = out["rotations"].to(torch.float64)
            M = torch.stack([self.reflections[int(lab)] for lab in out["labels"].tolist()]) if len(R) else R
            out["rotations"] = (Fm @ R @ M).to(out["rotations"].dtype)
        if "translations" in out:
            out["translations"] = out["translations"] * torch.tensor([-1.0, 1.0, 1.0], dtype=out["translations"].dtype)
        out = _dense_fields(out, lambda x, key: x.flip(-1))
        return image.flip(-1), out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p={self.p}, labels={sorted(self.reflections)})"


# ---------------------------------------------------------------------------- photometric


class ColorJitter:
    """``torchvision.transforms.ColorJitter`` on the image only (brightness, contrast, saturation,
    hue as there).

    Example:
        >>> image, target = ColorJitter(0.3, 0.3, 0.3, 0.02)(torch.rand(3, 8, 8), {})
    """

    def __init__(
        self, brightness: float = 0.0, contrast: float = 0.0, saturation: float = 0.0, hue: float = 0.0
    ) -> None:
        from torchvision.transforms import ColorJitter as _CJ

        self._jitter = _CJ(brightness=brightness, contrast=contrast, saturation=saturation, hue=hue)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        return self._jitter(_check_image(image)), target

    def __repr__(self) -> str:
        return repr(self._jitter)


class GaussianBlur:
    """``torchvision.transforms.GaussianBlur`` on the image only (``sigma`` drawn in the range).

    Example:
        >>> image, target = GaussianBlur(5, (0.1, 2.0))(torch.rand(3, 8, 8), {})
    """

    def __init__(self, kernel_size: int | Sequence[int] = 5, sigma: float | Sequence[float] = (0.1, 2.0)) -> None:
        from torchvision.transforms import GaussianBlur as _GB

        self._blur = _GB(kernel_size, sigma)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        return self._blur(_check_image(image)), target

    def __repr__(self) -> str:
        return repr(self._blur)


class GaussianNoise:
    """Add zero-mean Gaussian noise of standard deviation ``std`` (or one drawn uniformly in a
    ``(low, high)`` range per call) to an image in ``[0, 1]``; the result is clamped to ``[0, 1]``.

    Example:
        >>> image, _ = GaussianNoise((0.0, 0.03))(torch.rand(3, 8, 8), {})
        >>> bool(image.min() >= 0 and image.max() <= 1)
        True
    """

    def __init__(self, std: float | Sequence[float] = 0.02) -> None:
        rng = (float(std), float(std)) if isinstance(std, (int, float)) else tuple(float(s) for s in std)
        if len(rng) != 2 or not 0 <= rng[0] <= rng[1]:
            raise ValueError(f"std must be a number >= 0 or a (low, high) range, instead got {std!r}")
        self.std = rng

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        lo, hi = self.std
        s = lo + (hi - lo) * float(torch.rand(()))
        return (image + s * torch.randn_like(image)).clamp_(0.0, 1.0), target

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.std})"


class RandomBackground:
    """Replace the pixels outside every object mask by a background (needs ``target["masks"]``).

    Backgrounds are drawn uniformly from ``backgrounds`` (image files or ``(3, h, w)`` tensors in
    ``[0, 1]``, resized to the image) or, when ``backgrounds`` is ``None``, generated as
    procedural noise (a smooth random colour field plus fine noise).

    The background is every pixel outside the union of ``target["masks"]``. When the target has
    a ``depth`` map ``(H, W)``, its background pixels become ``0``, BOP's "no measurement": the
    pasted picture has no depth, and keeping the old scene's depth there would pair colour and
    depth of two different scenes. Depth on the object pixels is unchanged. The input target is
    not modified (a new dict with a new ``depth`` tensor is returned); a target without ``depth``
    is returned as is.

    Args:
        backgrounds: background images, or ``None`` for procedural noise.
        p: probability of replacing the background.

    Example:
        >>> masks = torch.zeros(1, 8, 8, dtype=torch.uint8); masks[0, 2:5, 2:5] = 1
        >>> target = {"masks": masks, "depth": torch.full((8, 8), 0.7)}
        >>> image, out = RandomBackground([torch.zeros(3, 4, 4)])(torch.ones(3, 8, 8), target)
        >>> image[0, 3, 3].item(), image[0, 0, 0].item()
        (1.0, 0.0)
        >>> round(out["depth"][3, 3].item(), 3), out["depth"][0, 0].item()  # metres; 0 = no measurement
        (0.7, 0.0)
    """

    def __init__(self, backgrounds: Sequence[str | os.PathLike | Tensor] | None = None, p: float = 1.0) -> None:
        if backgrounds is not None and len(backgrounds) == 0:
            raise ValueError("backgrounds must be None (procedural noise) or a non-empty list")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], instead got {p}")
        self.backgrounds = None if backgrounds is None else list(backgrounds)
        self.p = float(p)

    def _background(self, height: int, width: int, dtype: torch.dtype) -> Tensor:
        if self.backgrounds is None:
            gh, gw = max(2, height // 64), max(2, width // 64)
            smooth = F.interpolate(torch.rand(1, 3, gh, gw), size=(height, width), mode="bicubic",
                                   align_corners=False)[0]
            return (smooth + 0.1 * torch.randn(3, height, width)).clamp_(0, 1).to(dtype)
        bg = self.backgrounds[int(torch.randint(len(self.backgrounds), ()))]
        if not isinstance(bg, Tensor):
            from ._reading import bgr_to_tensor, read_color

            bg = bgr_to_tensor(read_color(os.fspath(bg)))
        if bg.dim() != 3 or bg.shape[0] != 3:
            raise ValueError(f"a background must have shape (3, h, w), instead got {tuple(bg.shape)}")
        return F.interpolate(bg[None].float(), size=(height, width), mode="bilinear", align_corners=False,
                             antialias=True)[0].clamp_(0, 1).to(dtype)

    def __call__(self, image: Tensor, target: Target) -> tuple[Tensor, Target]:
        _check_image(image)
        if "masks" not in target:
            raise ValueError("RandomBackground needs target['masks'] (build the dataset with load_masks=True)")
        if torch.rand(()) >= self.p:
            return image, target
        H, W = image.shape[-2:]
        masks = target["masks"]
        if masks.shape[-2:] != (H, W):
            raise ValueError(
                f"target['masks'] must be (N, {H}, {W}) to match the image, instead got {tuple(masks.shape)}"
            )
        depth = target.get("depth")
        if depth is not None:
            if not isinstance(depth, Tensor):
                raise TypeError(f"target['depth'] must be a torch.Tensor, instead got {type(depth).__name__}")
            if tuple(depth.shape) != (H, W):
                raise ValueError(f"target['depth'] must be ({H}, {W}) to match the image, instead got "
                                 f"{tuple(depth.shape)}")
        fg = masks.bool().any(dim=0) if len(masks) else torch.zeros(H, W, dtype=torch.bool)
        bg = self._background(H, W, image.dtype)
        if image.shape[0] != 3:
            bg = bg.mean(0, keepdim=True).expand(image.shape[0], H, W)
        if depth is not None:
            target = dict(target)
            target["depth"] = depth.masked_fill(~fg.to(depth.device), 0)
        return torch.where(fg[None], image, bg), target

    def __repr__(self) -> str:
        src = "noise" if self.backgrounds is None else f"{len(self.backgrounds)} images"
        return f"{type(self).__name__}({src}, p={self.p})"

