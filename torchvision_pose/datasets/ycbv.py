"""The YCB-Video dataset in its original layout (Xiang et al., PoseCNN, RSS 2018).

Layout: ``root/data/VVVV/NNNNNN-{color.png, depth.png, label.png, meta.mat, box.txt}`` (or the
video folders directly under ``root``), the synthetic frames
``root/data_syn/NNNNNN-{color.png, depth.png, label.png, meta.mat}`` (no ``-box.txt``) and
``root/models/<class>/points.xyz``. Everything in this format is already in metres; see
``docs/datasets.md`` for the fields of ``meta.mat``.

Class index ``c`` (1-based, as in ``meta.mat``'s ``cls_indexes`` and the label images) is the
``c``-th model folder in sorted order, which is YCB-Video's ``classes.txt`` order; it is also the
detection label (object ``c - 1`` of the :class:`ObjectSet`, ``docs/conventions.md``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import ROTATION_ATOL, check_intrinsics
from ..objects import ObjectSet
from ._boxes import mask_to_box
from ._reading import bgr_to_tensor, load_sample, read_color, read_depth, read_label_image, read_mat
from ._report import DatasetReport

__all__ = ["YCBV_SYMMETRIC_OBJECTS", "YCBVideoDataset", "ycbv_objects"]

Transform = Callable[[Tensor, dict[str, Any]], tuple[Tensor, dict[str, Any]]]

#: The objects YCB-Video's evaluation scores with ADD-S (the symmetric point-matching distance).
YCBV_SYMMETRIC_OBJECTS = ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")


def _model_classes(models_dir: str) -> list[str]:
    if not os.path.isdir(models_dir):
        raise FileNotFoundError(f"{models_dir}: models folder not found")
    classes = sorted(d for d in os.listdir(models_dir) if os.path.isdir(os.path.join(models_dir, d)))
    if not classes:
        raise ValueError(f"{models_dir}: models folder has no class folders")
    return classes


def _read_points(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: points file not found")
    try:
        pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: cannot parse 'x y z' lines ({e})") from e
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"{path}: expected lines of 3 numbers 'x y z', instead got an array of shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{path}: points must be finite, instead got NaN/inf entries")
    return pts


def ycbv_objects(models_dir: str | os.PathLike, num_points: int | None = None, *, seed: int = 0) -> ObjectSet:
    """The YCB-Video objects, from ``models_dir/<class>/points.xyz`` (metres).

    Objects are the class folders in sorted order (YCB-Video's ``classes.txt`` order), with
    ``obj_ids`` ``1..C`` equal to YCB-Video's class indices (and to BOP's ``ycbv`` object ids).
    The five objects of :data:`YCBV_SYMMETRIC_OBJECTS` are flagged ``symmetric`` (ADD-S). Diameters
    are computed from all the points of each file.

    Args:
        models_dir: the ``models`` folder.
        num_points: points kept per object. An :class:`ObjectSet` holds the same number for every
            object, so the default ``None`` keeps as many as the smallest file has: all points of
            that file and a seeded subset of the others (YCB-Video's files have 2,620 or 2,621
            points, so at most one point per object is left out). An integer resamples every
            object to that many points.
        seed: seed of the subsampling.

    Returns:
        an :class:`ObjectSet` of ``C`` objects (21 for YCB-Video).

    Example:
        >>> objs = ycbv_objects("/data/YCB_Video_Dataset/models")  # doctest: +SKIP
        >>> objs.names[0], objs.points.shape, objs.symmetric.sum().item()  # doctest: +SKIP
        ('002_master_chef_can', torch.Size([21, 2620, 3]), 5)
    """
    models_dir = os.fspath(models_dir)
    classes = _model_classes(models_dir)
    points = [_read_points(os.path.join(models_dir, c, "points.xyz")) for c in classes]
    if num_points is None:
        num_points = min(len(p) for p in points)
    elif not isinstance(num_points, int) or num_points <= 0:
        raise ValueError(f"num_points must be a positive integer or None, instead got {num_points!r}")
    return ObjectSet.from_points(
        points, classes, num_points=num_points, unit="m",
        symmetric=[c in YCBV_SYMMETRIC_OBJECTS for c in classes],
        obj_ids=list(range(1, len(classes) + 1)), seed=seed,
    )


class _Broken(Exception):
    def __init__(self, reason: str, message: str, exc_type: type[Exception] = ValueError) -> None:
        super().__init__(message)
        self.reason, self.message, self.exc_type = reason, message, exc_type


_FRAME_FILES = {"color": "-color.png", "meta": "-meta.mat", "depth": "-depth.png", "label": "-label.png",
                "box": "-box.txt"}

# The folder of YCB-Video's synthetic frames, under root, and the image_set value that selects all of them.
_SYN = "data_syn"


def _color_stems(folder: str) -> list[str]:
    # The frame numbers NNNNNN of the NNNNNN-color.png files of a folder, sorted.
    suffix = _FRAME_FILES["color"]
    return sorted(s for s in (n[: -len(suffix)] for n in os.listdir(folder) if n.endswith(suffix)) if s.isdigit())


class YCBVideoDataset(torch.utils.data.Dataset):
    """Frames of YCB-Video, in the dataset's original layout.

    Each item is ``(image, target)``:

    * ``image``: ``(3, H, W)`` float32 RGB in ``[0, 1]``;
    * ``target["boxes"]``: ``(N, 4)`` float32 ``(x1, y1, x2, y2)``. With ``box="label"`` the outer
      pixel edges of the object's pixels in ``-label.png`` (pixels ``x_min..x_max`` give
      ``(x_min - 0.5, ..., x_max + 0.5)``, OpenCV pixel-centre frame of ``K``: the visible box);
      with ``box="file"`` the values of ``-box.txt`` as stored (YCB-Video's boxes of the projected
      model clipped to the image, so they include occluded parts);
    * ``labels`` ``(N,)`` int64: the YCB-Video class index (1..21) = object index + 1 of
      ``objects``; ``obj_ids`` the same values;
    * ``rotations`` ``(N, 3, 3)`` float32 ``R_m2c`` and ``translations`` ``(N, 3)`` float32
      metres, from ``meta.mat``'s ``poses`` (3, 4, n);
    * ``intrinsics`` ``(3, 3)`` float32, ``meta.mat``'s ``intrinsic_matrix``;
    * ``scene_id`` (the video number, :attr:`SYN_SCENE_ID` ``= -1`` for a ``data_syn`` frame) and
      ``image_id`` (the frame number), ints;
    * with ``load_masks``: ``masks`` ``(N, H, W)`` uint8, ``label == class``;
    * with ``load_depth``: ``depth`` ``(H, W)`` float32 metres (``raw / factor_depth``).

    With ``box="label"``, an object listed in ``meta.mat`` with no pixel in the label image is
    dropped (counted in :attr:`report` under ``filtered``).

    ``meta.mat`` is read in ``__getitem__`` (one small file per frame; parsing 130k of them up
    front would take minutes); the existence of every needed file is checked at construction.

    **Synthetic frames.** YCB-Video's ``root/data_syn/NNNNNN-*`` (80,000 rendered frames, in one
    flat folder, with ``-color``, ``-depth``, ``-label`` and ``-meta`` files but no ``-box.txt``)
    are read when ``image_set`` is ``"data_syn"`` (all of them) or lists ``"data_syn/NNNNNN"``
    entries, which may be mixed with video frames. They have no video: their ``scene_id`` is
    :attr:`SYN_SCENE_ID` (``-1``), and :attr:`image_ids` gives ``(-1, NNNNNN)``. They need
    ``box="label"`` (``box="file"`` raises ``ValueError``).

    Args:
        root: the dataset folder (``root/data/VVVV`` or ``root/VVVV``, ``root/data_syn``, and
            ``root/models``).
        image_set: ``None`` for every video frame found (``data_syn`` not included; the test videos
            0048-0059, which ``keyframe.txt`` samples, included: train on ``image_sets/train.txt``); ``"data_syn"``
            for every frame of ``root/data_syn``; a path to a list file such as
            ``image_sets/keyframe.txt`` (one ``VVVV/NNNNNN`` or ``data_syn/NNNNNN`` per line,
            relative to ``root`` or absolute); or a list of such strings.
        objects: the objects, in YCB-Video class order; default
            ``ycbv_objects(root/models, num_points)``.
        box: ``"label"`` or ``"file"`` (video frames only).
        load_depth, load_masks: add ``depth`` / ``masks``.
        transforms: a callable ``(image, target) -> (image, target)`` applied last.
        skip_invalid: drop broken frames and instances (recorded in :attr:`report`, with a
            warning) instead of raising. Errors of ``transforms`` are raised all the same.
        num_points: passed to :func:`ycbv_objects` when ``objects`` is ``None``.

    Example:
        >>> ds = YCBVideoDataset("/data/YCB_Video_Dataset", "image_sets/keyframe.txt")  # doctest: +SKIP
        >>> image, target = ds[0]  # doctest: +SKIP
        >>> target["labels"], target["translations"].shape  # doctest: +SKIP
        (tensor([ 1,  2,  5, 10, 14]), torch.Size([5, 3]))
        >>> syn = YCBVideoDataset("/data/YCB_Video_Dataset", "data_syn")  # doctest: +SKIP
        >>> len(syn), syn.image_ids[0]  # doctest: +SKIP
        (80000, (-1, 0))
    """

    #: ``scene_id`` of the frames of ``data_syn``, which belong to no video.
    SYN_SCENE_ID = -1

    def __init__(
        self,
        root: str | os.PathLike,
        image_set: str | os.PathLike | Sequence[str] | None = None,
        *,
        objects: ObjectSet | None = None,
        box: str = "label",
        load_depth: bool = False,
        load_masks: bool = False,
        transforms: Transform | None = None,
        skip_invalid: bool = False,
        num_points: int | None = None,
    ) -> None:
        super().__init__()
        if box not in ("label", "file"):
            raise ValueError(f"box must be 'label' or 'file', instead got {box!r}")
        if transforms is not None and not callable(transforms):
            raise TypeError(f"transforms must be callable, instead got {type(transforms).__name__}")
        self.root = os.fspath(root)
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root}: dataset root folder not found")
        data = os.path.join(self.root, "data")
        self.data_dir = data if os.path.isdir(data) else self.root
        self.box = box
        self.load_depth = bool(load_depth)
        self.load_masks = bool(load_masks)
        self.transforms = transforms
        self.skip_invalid = bool(skip_invalid)
        self.report = DatasetReport()
        if objects is None:
            objects = ycbv_objects(os.path.join(self.root, "models"), num_points)
        elif not isinstance(objects, ObjectSet):
            raise TypeError(f"objects must be an ObjectSet, instead got {type(objects).__name__}")
        self.objects = objects
        self.classes: list[str] = list(objects.names)
        # meta.mat's cls_indexes are YCB-Video class indices, the objects' obj_ids; a label is the
        # object's position in the ObjectSet (+1), whatever order a custom set has.
        self._label_of = {int(o): k + 1 for k, o in enumerate(objects.obj_ids.tolist())}
        self._counted: set[tuple[int, int]] = set()  # frames whose filtered instances the report holds

        needed = ["color", "meta"]
        if box == "label" or load_masks:
            needed.append("label")
        if box == "file":
            needed.append("box")
        if load_depth:
            needed.append("depth")
        self._needed = needed
        frames = self._frame_list(image_set)
        if box == "file":
            syn = next((frame for video, frame in frames if video == _SYN), None)
            if syn is not None:
                raise ValueError(f"box must be 'label' for the frames of {_SYN} (they have no -box.txt files), "
                                 f"instead got box='file' (image_set holds {_SYN}/{syn})")
        listings: dict[str, set[str] | None] = {}
        self._frames: list[tuple[int, int, str]] = []
        for video, frame in frames:
            vdir = os.path.join(self.root, _SYN) if video == _SYN else os.path.join(self.data_dir, video)
            if video not in listings:
                listings[video] = set(os.listdir(vdir)) if os.path.isdir(vdir) else None
            names = listings[video]
            missing = [frame + _FRAME_FILES[k] for k in needed if names is None or frame + _FRAME_FILES[k] not in names]
            if missing:
                self._record(_Broken("missing file", f"{os.path.join(vdir, missing[0])}: file not found "
                                     f"(frame {video}/{frame})", FileNotFoundError))
                continue
            scene_id = self.SYN_SCENE_ID if video == _SYN else int(video)
            self._frames.append((scene_id, int(frame), os.path.join(vdir, frame)))
        self._bad: set[int] = set()
        self.report.num_images = len(self._frames)
        self.report.num_instances = None  # annotations are read per item (see the class docstring)
        self.report.warn_if_invalid(type(self).__name__)

    # ------------------------------------------------------------------ construction helpers

    def _record(self, broken: _Broken) -> None:
        if not self.skip_invalid:
            raise broken.exc_type(broken.message) from None
        self.report.add_invalid(broken.reason, broken.message)

    def _frame_list(self, image_set: str | os.PathLike | Sequence[str] | None) -> list[tuple[str, str]]:
        # (folder, frame) pairs: folder is a video "VVVV" (under data_dir) or "data_syn" (under root).
        if image_set is None:
            out = []
            for video in sorted(os.listdir(self.data_dir)):
                vdir = os.path.join(self.data_dir, video)
                if not (video.isdigit() and os.path.isdir(vdir)):
                    continue
                out.extend((video, s) for s in _color_stems(vdir))
            if not out:
                raise FileNotFoundError(f"{self.data_dir}: no video folders with NNNNNN-color.png frames")
            return out
        if isinstance(image_set, str) and image_set == _SYN:
            syn_dir = os.path.join(self.root, _SYN)
            if not os.path.isdir(syn_dir):
                raise FileNotFoundError(f"{syn_dir}: folder not found (image_set={_SYN!r} reads the synthetic frames)")
            out = [(_SYN, s) for s in _color_stems(syn_dir)]
            if not out:
                raise FileNotFoundError(f"{syn_dir}: no NNNNNN-color.png frames (image_set={_SYN!r})")
            return out
        if isinstance(image_set, (str, os.PathLike)):
            path = os.fspath(image_set)
            path = path if os.path.isabs(path) else os.path.join(self.root, path)
            try:
                with open(path) as f:
                    lines = [(i + 1, ln.strip()) for i, ln in enumerate(f)]
            except FileNotFoundError:
                raise FileNotFoundError(f"{path}: image_set file not found") from None
            except IsADirectoryError:
                raise ValueError(f"image_set must be a list file, {_SYN!r} or a list of frames, instead got "
                                 f"{image_set!r}, a folder ({path})") from None
            source = path
        else:
            lines = [(i + 1, str(s).strip()) for i, s in enumerate(image_set)]
            source = "image_set"
        out = []
        for lineno, line in lines:
            if not line:
                continue
            parts = line.split("/")
            if len(parts) == 3 and parts[0] == "data" and parts[1] != _SYN:  # data_syn is not under data/
                parts = parts[1:]
            if len(parts) != 2 or not ((parts[0].isdigit() or parts[0] == _SYN) and parts[1].isdigit()):
                raise ValueError(f"{source}: line {lineno} must be 'VVVV/NNNNNN' or '{_SYN}/NNNNNN', "
                                 f"instead got {line!r}")
            out.append((parts[0], parts[1]))
        return out

    # ------------------------------------------------------------------ Dataset protocol

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def image_ids(self) -> list[tuple[int, int]]:
        """``(video, frame)`` of every item, in item order (video :attr:`SYN_SCENE_ID` for ``data_syn``)."""
        return [(v, f) for v, f, _ in self._frames]

    def __getitem__(self, index: int) -> tuple[Tensor, dict[str, Any]]:
        n = len(self._frames)
        if not -n <= index < n:
            raise IndexError(f"index {index} is out of range for a dataset of {n} frames")
        index %= n
        return load_sample("YCBVideoDataset", index, n, lambda i: self._load(*self._frames[i]),
                           skip_invalid=self.skip_invalid, bad=self._bad, report=self.report,
                           transforms=self.transforms)

    def _read_meta(self, path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float | None]:
        # (cls (n,), R_m2c (n, 3, 3), t_m2c (n, 3) metres, K (3, 3), factor_depth or None)
        fields = ["cls_indexes", "poses", "intrinsic_matrix"] + (["factor_depth"] if self.load_depth else [])
        meta = read_mat(path, fields)
        cls = meta["cls_indexes"].astype(np.int64).ravel()
        poses = meta["poses"].astype(np.float64)
        if poses.ndim == 2:  # MATLAB drops a trailing singleton dimension: one object is (3, 4)
            poses = poses[:, :, None]
        if poses.shape[:2] != (3, 4) or poses.ndim != 3 or poses.shape[2] != len(cls):
            raise ValueError(f"{path}: field 'poses' must have shape (3, 4, {len(cls)}) to match "
                             f"'cls_indexes', instead got {meta['poses'].shape}")
        bad = [int(c) for c in cls if int(c) not in self._label_of]
        if bad:
            raise ValueError(f"{path}: field 'cls_indexes' has class indices {bad} that are not among the "
                             f"objects' obj_ids {sorted(self._label_of)}")
        K = meta["intrinsic_matrix"].astype(np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"{path}: field 'intrinsic_matrix' must have shape (3, 3), instead got {K.shape}")
        try:
            check_intrinsics(torch.from_numpy(K), "intrinsic_matrix")
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        R = poses[:, :3, :].transpose(2, 0, 1)
        for i, Ri in enumerate(R):
            finite = np.isfinite(Ri).all()
            err = float(max(np.abs(Ri.T @ Ri - np.eye(3)).max(), abs(np.linalg.det(Ri) - 1))) if finite else np.nan
            if not err <= ROTATION_ATOL:  # NaN too
                raise ValueError(f"{path}: field 'poses'[:, :3, {i}] is not a rotation matrix (off by {err:.3g})")
        if not np.isfinite(poses[:, 3, :]).all():
            i = int(np.flatnonzero(~np.isfinite(poses[:, 3, :]).all(axis=0))[0])
            raise ValueError(f"{path}: field 'poses'[:, 3, {i}] (a translation) must be finite, instead got "
                             f"{poses[:, 3, i].tolist()}")
        factor = None
        if self.load_depth:
            f = np.asarray(meta["factor_depth"], dtype=np.float64).ravel()
            if f.size != 1 or not np.isfinite(f[0]) or f[0] <= 0:
                raise ValueError(f"{path}: field 'factor_depth' must be one positive number, instead got {f.tolist()}")
            factor = float(f[0])
        return cls, R, poses[:, 3, :].T, K, factor

    def _read_boxes(self, path: str) -> dict[str, np.ndarray]:
        boxes = {}
        with open(path) as f:
            for lineno, line in enumerate(f, 1):
                parts = line.split()
                if not parts:
                    continue
                try:
                    if len(parts) != 5:
                        raise ValueError
                    box = np.array([float(p) for p in parts[1:]], dtype=np.float64)
                except ValueError:
                    raise ValueError(f"{path}: line {lineno} must be '<class> x1 y1 x2 y2', instead got "
                                     f"{line.strip()!r}") from None
                if not (np.isfinite(box).all() and box[2] > box[0] and box[3] > box[1]):
                    raise ValueError(f"{path}: line {lineno} must be a finite box with x2 > x1 and y2 > y1, "
                                     f"instead got {line.strip()!r}")
                boxes[parts[0]] = box
        return boxes

    def _load(self, video: int, frame: int, prefix: str) -> tuple[Tensor, dict[str, Any]]:
        color_path = prefix + _FRAME_FILES["color"]
        bgr = read_color(color_path)
        H, W = bgr.shape[:2]
        cls, R, t, K, factor = self._read_meta(prefix + _FRAME_FILES["meta"])
        label = None
        if "label" in self._needed:
            label = read_label_image(prefix + _FRAME_FILES["label"])
            if label.shape != (H, W):
                raise ValueError(f"{prefix + _FRAME_FILES['label']}: label image is {label.shape[1]}x{label.shape[0]} "
                                 f"but {color_path} is {W}x{H} (width x height)")
        keep, boxes = [], []
        if self.box == "label":
            key = (video, frame)
            for i, c in enumerate(cls):
                b = mask_to_box(label == c)
                if b is None:
                    if key not in self._counted:  # once per frame, not once per epoch
                        self.report.add_filtered("no visible pixels")
                    continue
                keep.append(i)
                boxes.append(b)
            self._counted.add(key)
        else:
            box_path = prefix + _FRAME_FILES["box"]
            file_boxes = self._read_boxes(box_path)
            for i, c in enumerate(cls):
                name = self.classes[self._label_of[int(c)] - 1]
                if name not in file_boxes:
                    raise ValueError(f"{box_path}: no box for class {name!r} (listed in the meta file)")
                keep.append(i)
                boxes.append(file_boxes[name])
        keep_a = np.array(keep, dtype=np.int64)
        cls_k = cls[keep_a]
        target: dict[str, Any] = {
            "boxes": torch.tensor(np.array(boxes).reshape(-1, 4), dtype=torch.float32),
            "labels": torch.tensor([self._label_of[int(c)] for c in cls_k], dtype=torch.int64),
            "rotations": torch.tensor(R[keep_a], dtype=torch.float32).reshape(-1, 3, 3),
            "translations": torch.tensor(t[keep_a], dtype=torch.float32).reshape(-1, 3),
            "intrinsics": torch.tensor(K, dtype=torch.float32),
            "obj_ids": torch.tensor(cls_k, dtype=torch.int64),
            "scene_id": video,
            "image_id": frame,
        }
        if self.load_depth:
            depth_path = prefix + _FRAME_FILES["depth"]
            raw = read_depth(depth_path)
            if raw.shape != (H, W):
                raise ValueError(f"{depth_path}: depth image is {raw.shape[1]}x{raw.shape[0]} but {color_path} "
                                 f"is {W}x{H} (width x height)")
            target["depth"] = torch.from_numpy(raw.astype(np.float32)).div_(factor)
        if self.load_masks:
            target["masks"] = torch.from_numpy(
                (label[None] == cls_k[:, None, None]).astype(np.uint8)
            ).reshape(len(cls_k), H, W)
        image = bgr_to_tensor(bgr)
        return image, target

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(root={self.root!r}, frames={len(self)}, classes={len(self.classes)}, "
                f"box={self.box!r})")
