"""Drawing 6D poses on images: projected 3D boxes, object axes and model silhouettes.

The functions follow :func:`torchvision.utils.draw_bounding_boxes`: they take an image, draw on a
copy and return it, so the input is never modified. An image is either

* a ``torch.Tensor`` of shape ``(3, H, W)`` and dtype ``uint8``, or a float dtype with values in
  ``[0, 1]`` (what the datasets return; drawn on its uint8 rounding, as torchvision does, and
  returned in its dtype) (torchvision's layout), or
* a ``numpy.ndarray`` of shape ``(H, W, 3)`` and dtype ``uint8`` (OpenCV's layout),

with channels in RGB order, and the result has the type, layout (and, for tensors, device) of the
input. An image read with ``cv2.imread`` is BGR: convert it with ``cv2.cvtColor`` first, or the
colours come out with red and blue swapped.

Poses follow ``docs/conventions.md``: ``x_cam = R_m2c @ x_model + t_m2c`` with lengths in metres,
intrinsics ``K`` in pixels with OpenCV's pixel-centre convention (the centre of pixel column ``i``,
row ``j`` is ``(u, v) = (i, j)``). Geometry is computed in float64 on the CPU whatever the inputs'
dtype and device; drawing is done with OpenCV. Lines are drawn without anti-aliasing so that every
drawn pixel has exactly the requested colour.

Parts of the scene behind the camera are handled by clipping at a near plane ``z = 1 mm``: a box
edge or axis that crosses it is cut there, and a mesh triangle with a vertex behind it is left
out, so an object behind the camera draws nothing and one that straddles the camera plane draws
only what is in front of it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, TypeVar, Union

import cv2
import numpy as np
import torch
from torch import Tensor

from .._checks import check_finite, check_floating, check_intrinsics, check_rotations, check_shape, check_tensor
from ..objects import ObjectSet

__all__ = ["draw_pose_boxes", "draw_pose_axes", "draw_pose_contours", "draw_poses"]

ImageT = TypeVar("ImageT", Tensor, np.ndarray)
Color = Union[str, tuple[int, int, int]]
Colors = Union[Color, Sequence[Color], None]
# Geometry may come as tensors (any device) or numpy arrays, of any floating dtype.
Array = Union[Tensor, np.ndarray]

# Points closer to the camera plane than this (metres) are clipped: their projection blows up as
# z -> 0 and flips sign behind the camera.
_Z_NEAR_M = 1e-3
# Sub-pixel precision of OpenCV's drawing calls (coordinates are passed as fixed-point integers
# with this many fractional bits), so a corner lands on the pixel nearest its true projection.
_SHIFT = 4
_ONE = 1 << _SHIFT
# Projected mesh vertices farther than this from the origin (pixels) come only from geometry
# grazing the near plane; dropping their triangles keeps OpenCV's fixed-point arithmetic in range.
_MAX_PIXEL = 1e6

# Corner i of `box_corners` has x = max iff bit 2 is set, y iff bit 1, z iff bit 0: an edge of the
# box joins two corners that differ in exactly one bit.
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, i | (1 << b)) for b in (2, 1, 0) for i in range(8) if not i & (1 << b)
)

_AXIS_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))
# matplotlib's tab10, for objects drawn without explicit colours.
_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
_SHOW = ("box2d", "box", "axes", "contour")


# ---------------------------------------------------------------------------------------------
# Public functions


def draw_pose_boxes(
    image: ImageT,
    R_m2c: Array,
    t_m2c: Array,
    K: Array,
    corners: Array,
    colors: Colors = None,
    labels: Sequence[str] | None = None,
    width: int = 2,
) -> ImageT:
    """Draw the projected 3D bounding box (8 corners, 12 edges) of each posed object.

    Args:
        image: ``(3, H, W)`` uint8 tensor or ``(H, W, 3)`` uint8 array, RGB.
        R_m2c: ``(N, 3, 3)`` rotations model -> camera.
        t_m2c: ``(N, 3)`` translations model -> camera, metres.
        K: ``(3, 3)`` intrinsics, pixels.
        corners: ``(N, 8, 3)`` box corners in the model frame, metres, in the order of
            :func:`torchvision_pose.objects.box_corners` (e.g. ``objects.corners[labels - 1]``).
        colors: one colour for all boxes or one per box: a colour name or ``"#RRGGBB"`` (PIL's
            names) or an RGB tuple. Default: a fixed palette.
        labels: ``N`` strings written above the top-left of each projected box.
        width: line width in pixels.

    Returns:
        A new image of the same type and layout as ``image``.

    Example:
        >>> from torchvision_pose.objects import box_corners
        >>> img = torch.zeros(3, 480, 640, dtype=torch.uint8)
        >>> K = torch.tensor([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
        >>> corners = box_corners(torch.tensor([[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]))[None]
        >>> out = draw_pose_boxes(img, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]), K, corners,
        ...                       colors="lime", labels=["cube"])
        >>> out.shape, out.dtype
        (torch.Size([3, 480, 640]), torch.uint8)
    """
    canvas, restore = _to_canvas(image)
    R, t = _check_poses(R_m2c, t_m2c)
    Kn = _check_K(K)
    c = _as_float_tensor(corners, "corners")
    check_shape(c, ("N", 8, 3), "corners")
    _check_count(c, R, "corners")
    cols = _parse_colors(colors, len(R))
    labs = _check_labels(labels, len(R))
    _check_width(width)
    _draw_boxes(canvas, R, t, Kn, _np(c), cols, width)
    if labs is not None:
        anchors = _label_anchors(R, t, Kn, _np(c), canvas.shape)
        for text, anchor, col in zip(labs, anchors, cols):
            if anchor is not None:
                _put_label(canvas, text, anchor, col)
    return restore(canvas)


def draw_pose_axes(
    image: ImageT,
    R_m2c: Array,
    t_m2c: Array,
    K: Array,
    length: Array | float,
    width: int = 2,
) -> ImageT:
    """Draw each object's model-frame axes: ``x`` red, ``y`` green, ``z`` blue.

    Each axis is a segment from the model origin ``t_m2c`` to ``t_m2c + length * R_m2c[:, k]``;
    the axes of one object are drawn farthest first, so the one pointing at the camera is on top.

    Args:
        image: ``(3, H, W)`` uint8 tensor or ``(H, W, 3)`` uint8 array, RGB.
        R_m2c: ``(N, 3, 3)`` rotations model -> camera.
        t_m2c: ``(N, 3)`` translations model -> camera, metres.
        K: ``(3, 3)`` intrinsics, pixels.
        length: axis length in metres, one for all objects or ``(N,)`` (e.g.
            ``0.5 * objects.diameters[labels - 1]``).
        width: line width in pixels.

    Returns:
        A new image of the same type and layout as ``image``.

    Example:
        >>> img = np.zeros((480, 640, 3), dtype=np.uint8)
        >>> K = torch.tensor([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
        >>> out = draw_pose_axes(img, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]), K, 0.1)
        >>> out[240, 330].tolist()  # on the x axis, 10 px right of the origin
        [255, 0, 0]
    """
    canvas, restore = _to_canvas(image)
    R, t = _check_poses(R_m2c, t_m2c)
    Kn = _check_K(K)
    lengths = _check_lengths(length, len(R))
    _check_width(width)
    _draw_axes(canvas, R, t, Kn, lengths, width)
    return restore(canvas)


def draw_pose_contours(
    image: ImageT,
    R_m2c: Array,
    t_m2c: Array,
    K: Array,
    models: Any,
    colors: Colors = None,
    alpha: float = 0.4,
    fill: bool = False,
    width: int = 2,
) -> ImageT:
    """Draw the outline of each posed model's projected silhouette (optionally filled).

    A mesh is projected and its triangles rasterised (``cv2.fillConvexPoly``) into a mask whose
    contours (``cv2.findContours``, holes included) are drawn: the exact silhouette. A point set
    is splatted into a mask that a morphological closing (kernel sized from the projected point
    spacing) turns into a region, whose outer contour is drawn: an approximation that fills
    concavities narrower than the point spacing.

    Args:
        image: ``(3, H, W)`` uint8 tensor or ``(H, W, 3)`` uint8 array, RGB.
        R_m2c: ``(N, 3, 3)`` rotations model -> camera.
        t_m2c: ``(N, 3)`` translations model -> camera, metres.
        K: ``(3, 3)`` intrinsics, pixels.
        models: the ``N`` models in their model frame, metres: a ``(N, P, 3)`` tensor or array of
            points (e.g. ``objects.points[labels - 1]``), or a sequence of ``N`` items, each a
            mesh (a ``trimesh.Trimesh`` or any object with ``vertices`` ``(V, 3)`` and ``faces``
            ``(F, 3)``, or a ``(vertices, faces)`` pair) or a ``(P, 3)`` point set.
        colors: one colour for all or one per object (see :func:`draw_pose_boxes`).
        alpha: opacity of the silhouette fill, in ``[0, 1]`` (used when ``fill`` is true).
        fill: also blend the silhouette's interior with the colour.
        width: outline width in pixels.

    Returns:
        A new image of the same type and layout as ``image``.

    Example:
        >>> import trimesh
        >>> cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
        >>> img = torch.zeros(3, 480, 640, dtype=torch.uint8)
        >>> K = torch.tensor([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
        >>> out = draw_pose_contours(img, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]), K, [cube],
        ...                          colors="lime", fill=True)
    """
    canvas, restore = _to_canvas(image)
    R, t = _check_poses(R_m2c, t_m2c)
    Kn = _check_K(K)
    parsed = _parse_models(models, len(R), "models")
    cols = _parse_colors(colors, len(R))
    _check_alpha(alpha)
    _check_width(width)
    for i in range(len(R)):
        _draw_contour(canvas, parsed[i], R[i], t[i], Kn, cols[i], alpha, bool(fill), width)
    return restore(canvas)


def draw_poses(
    image: ImageT,
    prediction: Mapping[str, Array] | None,
    objects: ObjectSet,
    K: Array,
    *,
    target: Mapping[str, Array] | None = None,
    score_threshold: float = 0.5,
    meshes: Sequence[Any] | Mapping[str, Any] | None = None,
    show: Sequence[str] = ("box", "axes", "contour"),
    prediction_color: Color = (255, 0, 255),
    target_color: Color = (0, 255, 0),
    width: int = 2,
) -> ImageT:
    """Draw a pose model's output for one image, and optionally its ground truth.

    The ground truth is drawn first in ``target_color`` (green), then the predictions scoring at
    least ``score_threshold`` in ``prediction_color`` (magenta), each labelled with its object's
    name and score. Axes are always red/green/blue.

    Args:
        image: ``(3, H, W)`` uint8 tensor or ``(H, W, 3)`` uint8 array, RGB.
        prediction: one image's output of the model in eval mode, with ``labels`` ``(N,)``,
            ``scores`` ``(N,)``, ``rotations`` ``(N, 3, 3)`` (``R_m2c``), ``translations``
            ``(N, 3)`` (``t_m2c``, metres) and, for ``"box2d"``, ``boxes`` ``(N, 4)``; or ``None``
            to draw the ground truth only.
        objects: the model's objects; label ``k + 1`` is ``objects.names[k]``.
        K: ``(3, 3)`` intrinsics of ``image``, pixels.
        target: the ground truth, with ``labels``, ``rotations``, ``translations`` (and ``boxes``
            for ``"box2d"``).
        score_threshold: predictions scoring below it are not drawn.
        meshes: models for the contours: a sequence with one mesh per object of ``objects`` (in
            its order), or a mapping from object name to mesh (objects it lacks use their
            points); any item :func:`draw_pose_contours` accepts. Default: ``objects.points``.
        show: what to draw, any of ``"box2d"`` (the detection box), ``"box"`` (the projected 3D
            box), ``"axes"`` (half a diameter long) and ``"contour"``.
        prediction_color, target_color: colour names or RGB tuples.
        width: line width in pixels.

    Returns:
        A new image of the same type and layout as ``image``.

    Example:
        >>> from torchvision_pose.objects import ObjectSet
        >>> objs = ObjectSet.from_points([torch.rand(500, 3) * 0.1 - 0.05], names=["cube"], num_points=256)
        >>> K = torch.tensor([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
        >>> pose = {"labels": torch.tensor([1]), "rotations": torch.eye(3)[None],
        ...         "translations": torch.tensor([[0.0, 0.0, 0.5]])}
        >>> pred = dict(pose, scores=torch.tensor([0.9]))
        >>> img = draw_poses(torch.zeros(3, 480, 640, dtype=torch.uint8), pred, objs, K, target=pose)
    """
    canvas, restore = _to_canvas(image)
    if not isinstance(objects, ObjectSet):
        raise TypeError(f"objects must be an ObjectSet, instead got {type(objects).__name__}")
    Kn = _check_K(K)
    show = _check_show(show)
    _check_width(width)
    if not isinstance(score_threshold, (int, float)) or isinstance(score_threshold, bool):
        raise TypeError(f"score_threshold must be a number, instead got {type(score_threshold).__name__}")
    pred_col = _parse_colors(prediction_color, 1, "prediction_color")[0]
    gt_col = _parse_colors(target_color, 1, "target_color")[0]

    corners_all = _np(objects.corners)
    diameters = _np(objects.diameters)
    mesh_items = _check_meshes(meshes, objects)
    model_cache: dict[int, tuple] = {}

    def model_of(k: int) -> tuple:
        # Parsed once per object, on first use: a mesh may have tens of thousands of faces.
        if k not in model_cache:
            item = mesh_items[k]
            if item is None:
                model_cache[k] = _parse_model(objects.points[k], f"objects.points[{k}]")
            else:
                model_cache[k] = _parse_model(item, f"meshes[{objects.names[k]!r}]")
        return model_cache[k]

    layers = []
    if target is not None:
        layers.append((_check_pose_dict(target, "target", objects, show, need_scores=False), gt_col, None))
    if prediction is not None:
        p = _check_pose_dict(prediction, "prediction", objects, show, need_scores=True)
        keep = p["scores"] >= score_threshold
        p = {k: v[keep] for k, v in p.items()}
        names = [f"{objects.names[int(label) - 1]} {float(s):.2f}" for label, s in zip(p["labels"], p["scores"])]
        layers.append((p, pred_col, names))

    for pose, col, names in layers:
        R, t, idx = pose["rotations"], pose["translations"], pose["labels"].astype(np.int64) - 1
        cols = [col] * len(R)
        if "contour" in show:
            for i in range(len(R)):
                _draw_contour(canvas, model_of(int(idx[i])), R[i], t[i], Kn, col, 0.0, False, width)
        if "box2d" in show:
            _draw_boxes_2d(canvas, pose["boxes"], cols, width)
        if "box" in show:
            _draw_boxes(canvas, R, t, Kn, corners_all[idx], cols, width)
        if "axes" in show:
            _draw_axes(canvas, R, t, Kn, 0.5 * diameters[idx], width)
        if names is not None:
            anchors = _label_anchors(R, t, Kn, corners_all[idx], canvas.shape)
            if "box2d" in show:
                anchors = [(float(b[0]), float(b[1])) for b in pose["boxes"]]
            for text, anchor in zip(names, anchors):
                if anchor is not None:
                    _put_label(canvas, text, anchor, col)
    return restore(canvas)


# ---------------------------------------------------------------------------------------------
# Input checks and conversions


def _to_canvas(image: object):
    """A writable ``(H, W, 3)`` uint8 RGB copy of ``image`` and a function turning a canvas back
    into the caller's type, layout and device."""
    if isinstance(image, Tensor):
        if image.dtype != torch.uint8 and not image.is_floating_point():
            raise TypeError(f"image must be of dtype torch.uint8 or a float dtype (values in [0, 1]), instead got "
                            f"{image.dtype}")
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"image tensor must have shape (3, H, W), instead got {tuple(image.shape)}")
        device, dtype = image.device, image.dtype
        pixels = image.detach()
        if dtype != torch.uint8:  # as torchvision's draw_bounding_boxes: floats in [0, 1], drawn as uint8
            pixels = (pixels.float() * 255).round().clamp(0, 255).to(torch.uint8)
        canvas = np.ascontiguousarray(pixels.permute(1, 2, 0).cpu().numpy()).copy()

        def restore(c: np.ndarray) -> Tensor:
            out = torch.from_numpy(c).permute(2, 0, 1).contiguous()
            return (out if dtype == torch.uint8 else out.to(dtype) / 255).to(device)

        return canvas, restore
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise TypeError(f"image must be of dtype uint8, instead got {image.dtype}")
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image array must have shape (H, W, 3), instead got {image.shape}")
        return np.ascontiguousarray(image).copy(), lambda c: c
    raise TypeError(f"image must be a torch.Tensor or a numpy.ndarray, instead got {type(image).__name__}")


def _as_float_tensor(value: object, name: str) -> Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    value = check_tensor(value, name)
    check_floating(value, name)
    check_finite(value, name)
    return value


def _np(x: Tensor) -> np.ndarray:
    return x.detach().cpu().to(torch.float64).numpy()


def _check_poses(R_m2c: object, t_m2c: object) -> tuple[np.ndarray, np.ndarray]:
    R = _as_float_tensor(R_m2c, "R_m2c")
    check_rotations(R, "R_m2c")
    t = _as_float_tensor(t_m2c, "t_m2c")
    check_shape(t, ("N", 3), "t_m2c")
    if t.shape[0] != R.shape[0]:
        raise ValueError(
            f"R_m2c and t_m2c must have the same number of entries, instead got {R.shape[0]} and {t.shape[0]}"
        )
    return _np(R), _np(t)


def _check_K(K: object) -> np.ndarray:
    K = K if not isinstance(K, np.ndarray) else torch.from_numpy(K)
    K = check_intrinsics(K, "K")
    if K.dim() != 2:
        raise ValueError(f"K must have shape (3, 3) (the intrinsics of one image), instead got {tuple(K.shape)}")
    return _np(K)


def _check_count(value: Tensor, R: np.ndarray, name: str) -> None:
    if value.shape[0] != len(R):
        raise ValueError(f"{name} must have one entry per pose ({len(R)}), instead got {value.shape[0]}")


def _check_width(width: object) -> None:
    if not isinstance(width, int) or isinstance(width, bool):
        raise TypeError(f"width must be an int, instead got {type(width).__name__}")
    if width < 1:
        raise ValueError(f"width must be at least 1 pixel, instead got {width}")


def _check_alpha(alpha: object) -> None:
    if not isinstance(alpha, (int, float)) or isinstance(alpha, bool):
        raise TypeError(f"alpha must be a number, instead got {type(alpha).__name__}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], instead got {alpha}")


def _check_labels(labels: object, n: int) -> list[str] | None:
    if labels is None:
        return None
    if isinstance(labels, str) or not isinstance(labels, Sequence):
        raise TypeError(f"labels must be a sequence of strings, instead got {type(labels).__name__}")
    if len(labels) != n:
        raise ValueError(f"labels must have one entry per pose ({n}), instead got {len(labels)}")
    return [str(s) for s in labels]


def _check_lengths(length: object, n: int) -> np.ndarray:
    if isinstance(length, (int, float)) and not isinstance(length, bool):
        lengths = np.full(n, float(length))
    else:
        t = _as_float_tensor(length, "length")
        check_shape(t, ("N",), "length")
        if t.shape[0] != n:
            raise ValueError(f"length must have one entry per pose ({n}), instead got {t.shape[0]}")
        lengths = _np(t)
    if lengths.size and not (np.isfinite(lengths).all() and (lengths > 0).all()):
        raise ValueError(f"length must be positive and finite (metres), instead got {lengths.tolist()}")
    return lengths


def _check_show(show: object) -> tuple[str, ...]:
    if isinstance(show, str):
        show = (show,)
    if not isinstance(show, Sequence):
        raise TypeError(f"show must be a sequence of strings, instead got {type(show).__name__}")
    bad = [s for s in show if s not in _SHOW]
    if bad:
        raise ValueError(f"show must hold only {list(_SHOW)}, instead got {bad}")
    return tuple(show)


def _parse_colors(colors: Colors, n: int, name: str = "colors") -> list[tuple[int, int, int]]:
    if colors is None:
        return [_PALETTE[i % len(_PALETTE)] for i in range(n)]
    if isinstance(colors, (str, tuple)):
        return [_parse_color(colors, name)] * n
    if not isinstance(colors, Sequence):
        raise TypeError(f"{name} must be a colour or a sequence of colours, instead got {type(colors).__name__}")
    if len(colors) < n:
        raise ValueError(f"{name} must have at least one colour per object ({n}), instead got {len(colors)}")
    return [_parse_color(c, f"{name}[{i}]") for i, c in enumerate(colors[:n])]


def _parse_color(color: object, name: str) -> tuple[int, int, int]:
    if isinstance(color, str):
        from PIL import ImageColor

        try:
            rgb = ImageColor.getrgb(color)
        except ValueError:
            raise ValueError(f"{name} must be a colour name or '#RRGGBB', instead got {color!r}") from None
        return tuple(int(v) for v in rgb[:3])  # type: ignore[return-value]
    if isinstance(color, tuple) and len(color) == 3 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 <= v <= 255 for v in color
    ):
        return tuple(int(v) for v in color)  # type: ignore[return-value]
    raise ValueError(f"{name} must be a colour name or an RGB tuple of ints in [0, 255], instead got {color!r}")


def _parse_models(models: object, n: int, name: str) -> list[tuple]:
    if isinstance(models, (Tensor, np.ndarray)):
        pts = _as_float_tensor(models, name)
        check_shape(pts, ("N", "P", 3), name)
        if pts.shape[0] != n:
            raise ValueError(f"{name} must have one entry per pose ({n}), instead got {pts.shape[0]}")
        return [_points_model(p) for p in _np(pts)]
    if isinstance(models, (str, bytes)) or not isinstance(models, Sequence):
        raise TypeError(
            f"{name} must be a (N, P, 3) tensor of points or a sequence of meshes / point sets, "
            f"instead got {type(models).__name__}"
        )
    if len(models) != n:
        raise ValueError(f"{name} must have one entry per pose ({n}), instead got {len(models)}")
    return [_parse_model(m, f"{name}[{i}]") for i, m in enumerate(models)]


def _parse_model(model: object, name: str) -> tuple:
    """``("mesh", vertices (V, 3) float64, faces (F, 3) int64)`` or :func:`_points_model`."""
    if hasattr(model, "vertices") and hasattr(model, "faces"):
        vertices, faces = model.vertices, model.faces  # type: ignore[attr-defined]
    elif isinstance(model, (tuple, list)) and len(model) == 2:
        vertices, faces = model
    else:
        if not isinstance(model, (Tensor, np.ndarray)):
            raise TypeError(
                f"{name} must be a mesh (vertices and faces) or a (P, 3) point set, instead got "
                f"{type(model).__name__}"
            )
        pts = _as_float_tensor(model, name)
        check_shape(pts, ("P", 3), name)
        return _points_model(_np(pts))
    v = _as_float_tensor(np.asarray(vertices) if not isinstance(vertices, Tensor) else vertices, f"{name} vertices")
    check_shape(v, ("V", 3), f"{name} vertices")
    f = faces if isinstance(faces, Tensor) else torch.from_numpy(np.asarray(faces))
    check_shape(f, ("F", 3), f"{name} faces")
    if f.is_floating_point() or f.dtype == torch.bool:
        raise TypeError(f"{name} faces must be of integer type, instead got {f.dtype}")
    f = f.detach().cpu().to(torch.int64).numpy()
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(
            f"{name} faces must index the {v.shape[0]} vertices, instead got indices in [{f.min()}, {f.max()}]"
        )
    return ("mesh", _np(v), f)


def _points_model(P: np.ndarray) -> tuple:
    """``("points", P (P, 3), spacing)``: ``spacing`` (metres) is the 90th percentile, over the
    points, of the distance to their 4th nearest neighbour. Model point sets are often far from
    uniform (mesh vertices are sparse on flat faces), and a closing sized from that percentile
    bridges the sparse parts (the nearest-neighbour distance alone leaves holes there)."""
    from scipy.spatial import cKDTree

    if len(P) < 2:
        return ("points", P, 0.0)
    k = min(5, len(P))  # the point itself and its 4 nearest neighbours
    d, _ = cKDTree(P).query(P, k=k)
    return ("points", P, float(np.quantile(d[:, -1], 0.9)))


def _check_meshes(meshes: object, objects: ObjectSet) -> list[Any]:
    """Per object of ``objects``, its mesh from ``meshes`` or ``None`` (use its points)."""
    if meshes is None:
        return [None] * len(objects)
    if isinstance(meshes, Mapping):
        unknown = sorted(set(meshes) - set(objects.names))
        if unknown:
            raise ValueError(
                f"meshes must be keyed by object names {objects.names}, instead got unknown keys {unknown}"
            )
        return [meshes.get(name) for name in objects.names]
    if isinstance(meshes, (str, bytes)) or not isinstance(meshes, Sequence):
        raise TypeError(f"meshes must be a sequence or a mapping of meshes, instead got {type(meshes).__name__}")
    if len(meshes) != len(objects):
        raise ValueError(f"meshes must have one entry per object ({len(objects)}), instead got {len(meshes)}")
    return list(meshes)


def _check_pose_dict(
    d: object, name: str, objects: ObjectSet, show: tuple[str, ...], need_scores: bool
) -> dict[str, np.ndarray]:
    if not isinstance(d, Mapping):
        raise TypeError(f"{name} must be a dict of tensors, instead got {type(d).__name__}")
    required = ["labels", "rotations", "translations"] + (["scores"] if need_scores else [])
    if "box2d" in show:
        required.append("boxes")
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{name} must have the keys {required}, instead it lacks {missing}")
    labels = d["labels"] if not isinstance(d["labels"], np.ndarray) else torch.from_numpy(d["labels"])
    labels = check_shape(labels, ("N",), f"{name}['labels']")
    if not labels.is_floating_point() and labels.dtype != torch.bool:
        labels = labels.long()  # drawn through numpy int64: any integer type will do
    objects.check_labels(labels, f"{name}['labels']")
    R = _as_float_tensor(d["rotations"], f"{name}['rotations']")
    check_rotations(R, f"{name}['rotations']")
    t = _as_float_tensor(d["translations"], f"{name}['translations']")
    check_shape(t, ("N", 3), f"{name}['translations']")
    out = {"labels": labels.detach().cpu().numpy(), "rotations": _np(R), "translations": _np(t)}
    if need_scores:
        s = _as_float_tensor(d["scores"], f"{name}['scores']")
        out["scores"] = _np(check_shape(s, ("N",), f"{name}['scores']"))
    if "box2d" in show:
        b = _as_float_tensor(d["boxes"], f"{name}['boxes']")
        out["boxes"] = _np(check_shape(b, ("N", 4), f"{name}['boxes']"))
    n = len(out["labels"])
    for k, v in out.items():
        if len(v) != n:
            raise ValueError(f"{name}['{k}'] must have one entry per label ({n}), instead got {len(v)}")
    return out


# ---------------------------------------------------------------------------------------------
# Geometry


def _to_camera(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``(..., M, 3)`` model points -> camera frame, for ``R`` ``(..., 3, 3)``, ``t`` ``(..., 3)``."""
    return X @ np.swapaxes(R, -1, -2) + t[..., None, :]


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``(..., 3)`` camera points (``z > 0``) -> ``(..., 2)`` pixels."""
    x = X @ K.T
    return x[..., :2] / x[..., 2:3]


def _clip_near(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut ``(S, 3)`` camera-frame segments ``a -> b`` at ``z = _Z_NEAR_M``; returns the parts in
    front of the plane and the indices of the segments they come from."""
    keep = np.flatnonzero((a[:, 2] >= _Z_NEAR_M) | (b[:, 2] >= _Z_NEAR_M))
    a, b = a[keep], b[keep]
    za, zb = a[:, 2:3], b[:, 2:3]
    # A kept segment with an end behind the plane crosses it, so zb != za there; elsewhere the
    # ratio is unused and the denominator is replaced to avoid 0 / 0.
    crosses = (za < _Z_NEAR_M) | (zb < _Z_NEAR_M)
    s = (_Z_NEAR_M - za) / np.where(crosses, zb - za, 1.0)
    cut = a + s * (b - a)
    return np.where(za < _Z_NEAR_M, cut, a), np.where(zb < _Z_NEAR_M, cut, b), keep


def _clip_rect(
    a: np.ndarray, b: np.ndarray, lo: tuple[float, float], hi: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Liang-Barsky clipping of ``(S, 2)`` segments to a rectangle; returns the clipped ends and a
    mask of the segments that meet it. Keeps OpenCV's fixed-point coordinates in int32 range."""
    d = b - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    ok = np.ones(len(a), dtype=bool)
    for k in range(2):
        for p, q in ((-d[:, k], a[:, k] - lo[k]), (d[:, k], hi[k] - a[:, k])):
            parallel = p == 0
            ok &= ~(parallel & (q < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = q / p
            t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    ok &= t0 <= t1
    return a + t0[:, None] * d, a + t1[:, None] * d, ok


def _fixed(p: np.ndarray) -> tuple[int, int]:
    # OpenCV rounds a fixed-point end to the pixel (q + 2^(s-1)) >> s. With q = floor(2^s x) that
    # is exactly round-half-up of x (floor(floor(y) / n) = floor(y / n)), so an end lands on the
    # pixel nearest its true projection; rounding q instead could push x = 9.49 to 9.5, pixel 10.
    return int(np.floor(p[0] * _ONE)), int(np.floor(p[1] * _ONE))


# ---------------------------------------------------------------------------------------------
# Drawing on a (H, W, 3) uint8 canvas, in place


def _draw_segments(
    canvas: np.ndarray, a: np.ndarray, b: np.ndarray, K: np.ndarray, colors: Sequence[tuple[int, int, int]], width: int
) -> None:
    """Draw ``(S, 3)`` camera-frame segments, each in its colour."""
    if not len(a):
        return
    a, b, src = _clip_near(a, b)
    H, W = canvas.shape[:2]
    margin = width + 2
    ua, ub, inside = _clip_rect(_project(K, a), _project(K, b), (-margin, -margin), (W - 1 + margin, H - 1 + margin))
    for i in np.flatnonzero(inside):
        cv2.line(canvas, _fixed(ua[i]), _fixed(ub[i]), colors[src[i]], width, cv2.LINE_8, _SHIFT)


def _draw_boxes(
    canvas: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, corners: np.ndarray,
    colors: Sequence[tuple[int, int, int]], width: int,
) -> None:
    if not len(R):
        return
    X = _to_camera(R, t, corners)  # (N, 8, 3)
    i, j = np.array(BOX_EDGES).T
    a, b = X[:, i].reshape(-1, 3), X[:, j].reshape(-1, 3)
    _draw_segments(canvas, a, b, K, [c for c in colors for _ in BOX_EDGES], width)


def _draw_axes(
    canvas: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, lengths: np.ndarray, width: int
) -> None:
    for n in range(len(R)):
        ends = t[n] + (R[n] * lengths[n]).T  # row k: the end of axis k
        order = np.argsort(-ends[:, 2], kind="stable")  # farthest first
        _draw_segments(
            canvas, np.repeat(t[n][None], 3, axis=0)[order], ends[order], K,
            [_AXIS_COLORS[k] for k in order], width,
        )


def _draw_boxes_2d(canvas: np.ndarray, boxes: np.ndarray, colors: Sequence[tuple[int, int, int]], width: int) -> None:
    for box, col in zip(boxes, colors):
        cv2.rectangle(canvas, _fixed(box[:2]), _fixed(box[2:]), col, width, cv2.LINE_8, _SHIFT)


def _silhouette_mask(model: tuple, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` uint8 mask (0/1) of the projected model."""
    H, W = shape
    mask = np.zeros((H, W), dtype=np.uint8)
    if model[0] == "mesh":
        _, V, F = model
        Xc = _to_camera(R, t, V)
        front = Xc[:, 2] >= _Z_NEAR_M
        F = F[front[F].all(axis=1)]
        if not len(F):
            return mask
        uv = _project(K, np.where(front[:, None], Xc, 1.0))
        tri = uv[F]  # (T, 3, 2)
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        keep = (
            (np.abs(tri) < _MAX_PIXEL).all(axis=(1, 2))
            & (hi[:, 0] >= -1) & (hi[:, 1] >= -1) & (lo[:, 0] <= W) & (lo[:, 1] <= H)
        )
        # cv2.fillPoly fills a set of polygons with the even-odd rule (overlapping triangles
        # cancel), so each triangle is filled on its own.
        for tr in np.round(tri[keep] * _ONE).astype(np.int32):
            cv2.fillConvexPoly(mask, tr, 1, cv2.LINE_8, _SHIFT)
        return mask
    _, P, spacing_m = model
    Xc = _to_camera(R, t, P)
    Xc = Xc[Xc[:, 2] >= _Z_NEAR_M]
    if not len(Xc):
        return mask
    uv = _project(K, Xc)
    keep = (np.abs(uv) < _MAX_PIXEL).all(axis=1)
    uv, z = uv[keep], Xc[keep, 2]
    if not len(uv):
        return mask
    # A closing as wide as the model's point spacing seen at the object's depth (an upper bound
    # on the spacing in the image, which projection only shrinks) joins neighbouring points.
    spacing_px = spacing_m * max(K[0, 0], K[1, 1]) / float(np.median(z))
    k = int(np.clip(2 * np.ceil(spacing_px) + 1, 3, max(3, min(H, W) // 2)))
    pad = k
    big = np.zeros((H + 2 * pad, W + 2 * pad), dtype=np.uint8)
    ij = np.round(uv).astype(np.int64) + pad
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < W + 2 * pad) & (ij[:, 1] >= 0) & (ij[:, 1] < H + 2 * pad)
    big[ij[ok, 1], ij[ok, 0]] = 1
    big = cv2.morphologyEx(big, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return np.ascontiguousarray(big[pad:pad + H, pad:pad + W])


def _draw_contour(
    canvas: np.ndarray, model: tuple, R: np.ndarray, t: np.ndarray, K: np.ndarray,
    color: tuple[int, int, int], alpha: float, fill: bool, width: int,
) -> None:
    mask = _silhouette_mask(model, R, t, K, canvas.shape[:2])
    if not mask.any():
        return
    if fill and alpha > 0:
        sel = mask.astype(bool)
        blended = (1 - alpha) * canvas[sel].astype(np.float64) + alpha * np.asarray(color, dtype=np.float64)
        canvas[sel] = np.round(blended).astype(np.uint8)
    # Holes of a splatted point set are artefacts of the sampling, those of a mesh are real.
    mode = cv2.RETR_LIST if model[0] == "mesh" else cv2.RETR_EXTERNAL
    contours, _ = cv2.findContours(mask, mode, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(canvas, contours, -1, color, width, cv2.LINE_8)


def _label_anchors(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, corners: np.ndarray, shape: tuple[int, ...]
) -> list[tuple[float, float] | None]:
    """Per object, the top-left of its projected box corners in front of the camera, or ``None``
    when no corner is in front of it or the box is off the image."""
    H, W = shape[:2]
    out: list[tuple[float, float] | None] = []
    for X in _to_camera(R, t, corners):
        X = X[X[:, 2] >= _Z_NEAR_M]
        if not len(X):
            out.append(None)
            continue
        uv = _project(K, X)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if hi[0] < 0 or hi[1] < 0 or lo[0] > W - 1 or lo[1] > H - 1:
            out.append(None)
        else:
            out.append((float(lo[0]), float(lo[1])))
    return out


def _put_label(canvas: np.ndarray, text: str, anchor: tuple[float, float], color: tuple[int, int, int]) -> None:
    """Write ``text`` just above ``anchor`` (kept inside the image), outlined in black so that it
    reads on any background."""
    H, W = canvas.shape[:2]
    scale = 0.5 * max(1.0, min(H, W) / 480)
    thickness = max(1, int(round(scale * 2)))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    x = int(np.clip(anchor[0], 0, max(0, W - tw)))
    y = int(np.clip(anchor[1] - 4, th + 1, H - base - 1))
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)
