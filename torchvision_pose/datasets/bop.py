"""A ``torch.utils.data.Dataset`` over a dataset in the BOP format (``bop_toolkit``'s
``docs/bop_datasets_format.md``, the "BOP-scenewise" layout).

Conventions (``docs/conventions.md``, ``docs/datasets.md``): the loader converts BOP's
millimetres to metres (``cam_t_m2c``, depth via ``depth_scale``); rotations are ``R_m2c``; boxes are
``(x1, y1, x2, y2)`` pixel edges in the OpenCV pixel-centre frame of ``K``
(:func:`~torchvision_pose.datasets.bop_bbox_to_xyxy`); object ``k`` of the :class:`ObjectSet`
has label ``k + 1``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import ROTATION_ATOL, check_intrinsics, is_real_number
from ..objects import ObjectSet
from ._boxes import bop_bbox_to_xyxy
from ._reading import (
    bgr_to_tensor,
    list_images,
    load_sample,
    read_color,
    read_depth,
    read_json,
    read_label_image,
)
from ._report import DatasetReport

__all__ = ["BOPDataset"]

Transform = Callable[[Tensor, dict[str, Any]], tuple[Tensor, dict[str, Any]]]


class _Broken(Exception):
    """An image or instance that cannot be loaded; raised as ``exc_type`` unless skip_invalid."""

    def __init__(self, reason: str, message: str, exc_type: type[Exception] = ValueError) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.exc_type = exc_type


class _Frame:
    """One indexed image: file paths, camera and the kept instances (numpy, float64)."""

    __slots__ = (
        "scene_id", "im_id", "rgb_path", "depth_path", "mask_paths", "K", "depth_scale",
        "obj_ids", "labels", "R", "t", "boxes", "visib_fract",
    )

    def __init__(self, **kw: Any) -> None:
        for k, v in kw.items():
            setattr(self, k, v)


def _numbers(value: Any, n: int) -> list[float] | None:
    # A JSON list of exactly n finite numbers, else None (the caller names the file and field).
    # Plain Python: this runs a few times per instance while indexing, where numpy's per-call
    # overhead would dominate.
    if type(value) is not list or len(value) != n:
        return None
    try:
        total = sum(value)  # TypeError for strings, None, nested lists
    except TypeError:
        return None
    # A finite sum means finite entries (short of entries near 1e308, also rejected).
    return value if math.isfinite(total) else None


def _rotation_errors(R: np.ndarray) -> np.ndarray:
    # max(|R^T R - I|, |det R - 1|) per matrix of R (M, 3, 3).
    ortho = np.abs(np.einsum("mji,mjk->mik", R, R) - np.eye(3)).max(axis=(1, 2))
    return np.maximum(ortho, np.abs(np.linalg.det(R) - 1.0))


class BOPDataset(torch.utils.data.Dataset):
    """Images and 6D pose annotations of one split of a BOP dataset.

    The layout read is ``root/<split>/<scene_id:06d>/`` with ``scene_camera.json``,
    ``scene_gt.json``, ``scene_gt_info.json``, ``rgb/`` or ``gray/`` (PNG or JPEG),
    ``depth/`` and ``mask_visib/`` (``{im_id:06d}_{gt_idx:06d}.png``). The three JSON files of a
    scene are parsed once, at construction, into an index; ``__getitem__`` only decodes images.

    Multi-sensor BOP datasets (e.g. IPD, with sensors ``cam1``, ``cam2``, ``cam3``, ``photoneo``)
    store one set of files per sensor in each scene folder: ``scene_camera_<sensor>.json``,
    ``scene_gt_<sensor>.json``, ``scene_gt_info_<sensor>.json``, ``rgb_<sensor>/`` or
    ``gray_<sensor>/``, ``depth_<sensor>/`` and ``mask_visib_<sensor>/``. ``sensor=`` reads those
    names instead; one dataset object reads one sensor.

    Each item is ``(image, target)``:

    * ``image``: ``(3, H, W)`` float32 RGB in ``[0, 1]`` (grey images are replicated);
    * ``target["boxes"]``: ``(N, 4)`` float32 ``(x1, y1, x2, y2)``, the outer pixel edges of
      ``bbox_visib`` (``box="visib"``) or ``bbox_obj`` (``box="full"``, the amodal box, which may
      extend past the image): BOP's integer ``[x, y, w, h]`` (``w = x_max - x_min``, as the BOP
      toolkit computes it) becomes ``(x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5)`` in the OpenCV
      pixel-centre frame of ``K`` (:func:`~torchvision_pose.datasets.bop_bbox_to_xyxy`);
    * ``labels`` ``(N,)`` int64: ``k + 1`` for object ``k`` of ``objects``
      (:attr:`obj_id_to_label`, :attr:`label_to_obj_id`); ``obj_ids`` ``(N,)`` int64 BOP ids;
    * ``rotations`` ``(N, 3, 3)`` float32 ``R_m2c``; ``translations`` ``(N, 3)`` float32
      ``t_m2c`` in metres;
    * ``intrinsics`` ``(3, 3)`` float32 ``K`` in pixels;
    * ``visib_fract`` ``(N,)`` float32; ``scene_id``, ``image_id`` ints;
    * with ``load_masks``: ``masks`` ``(N, H, W)`` uint8 in ``{0, 1}``, from ``mask_visib``;
    * with ``load_depth``: ``depth`` ``(H, W)`` float32 metres (``raw * depth_scale / 1000``;
      ``0`` = no measurement).

    Instances are dropped, and counted in :attr:`report`, when their ``obj_id`` is not in
    ``obj_ids``, their image/object is not a target of ``targets_file``, they have no visible
    pixel, or ``visib_fract < min_visib_fract``. Images left with no instance are kept (an image
    with no objects is a valid detection sample).

    Args:
        root: the dataset folder (holding ``models/`` and the split folders).
        split: the split folder, e.g. ``"test"``, ``"train_pbr"``, ``"train_real"``, ``"val"``.
        objects: the known objects; default ``ObjectSet.from_bop_models(root/models_dir,
            obj_ids=obj_ids, num_points=num_points)``. Every kept ``obj_id`` must be in
            ``objects.obj_ids``.
        models_dir: the models folder, relative to ``root`` (``"models"``, ``"models_eval"``) or
            absolute; used only when ``objects`` is ``None``.
        num_points: model points per object when ``objects`` is built here.
        box: ``"visib"`` (``bbox_visib``) or ``"full"`` (``bbox_obj``).
        min_visib_fract: drop instances whose ``visib_fract`` is below this.
        targets_file: a BOP targets file (e.g. ``test_targets_bop19.json``, relative to ``root``
            or absolute): keep only the listed images and, in each, the listed ``obj_id`` s.
        load_masks: add ``masks`` (visible masks).
        load_depth: add ``depth`` (needs ``depth_scale`` in ``scene_camera.json``).
        transforms: a callable ``(image, target) -> (image, target)`` applied last
            (:mod:`torchvision_pose.datasets.transforms`).
        skip_invalid: drop broken images and instances (recorded in :attr:`report`, with a
            warning) instead of raising.
        obj_ids: keep only these BOP object ids (default: all of ``objects``).
        camera_file: a ``camera.json`` giving ``width`` and ``height`` that every image must
            match (relative to ``root`` or absolute); default ``root/camera.json`` when it exists,
            or, with ``sensor``, ``root/camera_<sensor>.json`` when that exists (a multi-sensor
            dataset's ``camera.json``, if any, describes another sensor, so it is not used).
        check_image_size: check images against ``camera_file``'s size (off for splits rendered
            at another size than the sensor's). Depth maps and masks are always checked against
            their colour image.
        sensor: the sensor of a multi-sensor dataset, e.g. ``"photoneo"``: read the files and
            folders suffixed ``_<sensor>`` (above). ``None`` (default) reads the unsuffixed names.
            The first scene must have ``scene_camera_<sensor>.json``; otherwise a ``ValueError``
            lists the sensors it has.

    Raises:
        FileNotFoundError, ValueError: on a missing or malformed file or field, naming the file
        and the field (unless ``skip_invalid`` and the problem is local to an image or instance).
        ValueError: on a ``sensor`` that the first scene has no files for.

    Example:
        >>> ds = BOPDataset("/data/bop/ycbv", "test", targets_file="test_targets_bop19.json")  # doctest: +SKIP
        >>> image, target = ds[0]  # doctest: +SKIP
        >>> image.shape, target["boxes"].shape, target["translations"][0]  # doctest: +SKIP
        (torch.Size([3, 480, 640]), torch.Size([5, 4]), tensor([-0.0513, 0.0728, 0.8921]))
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "test",
        *,
        objects: ObjectSet | None = None,
        models_dir: str = "models",
        num_points: int = 1024,
        box: str = "visib",
        min_visib_fract: float = 0.0,
        targets_file: str | os.PathLike | None = None,
        load_masks: bool = False,
        load_depth: bool = False,
        transforms: Transform | None = None,
        skip_invalid: bool = False,
        obj_ids: Sequence[int] | None = None,
        camera_file: str | os.PathLike | None = None,
        check_image_size: bool = True,
        sensor: str | None = None,
    ) -> None:
        super().__init__()
        if sensor is not None:
            if not isinstance(sensor, str):
                raise TypeError(f"sensor must be a str or None, instead got {type(sensor).__name__}")
            if not sensor or "/" in sensor or "\\" in sensor:
                raise ValueError(
                    f"sensor must be a non-empty sensor name without path separators (e.g. 'photoneo'), "
                    f"instead got {sensor!r}"
                )
        if box not in ("visib", "full"):
            raise ValueError(f"box must be 'visib' or 'full', instead got {box!r}")
        if not (is_real_number(min_visib_fract) and 0.0 <= min_visib_fract <= 1.0):
            raise ValueError(f"min_visib_fract must be a number in [0, 1], instead got {min_visib_fract!r}")
        if transforms is not None and not callable(transforms):
            raise TypeError(f"transforms must be callable, instead got {type(transforms).__name__}")
        self.root = os.fspath(root)
        if not os.path.isdir(self.root):
            raise FileNotFoundError(f"{self.root}: dataset root folder not found")
        self.split = split
        self.split_dir = os.path.join(self.root, split)
        if not os.path.isdir(self.split_dir):
            available = sorted(d for d in os.listdir(self.root) if os.path.isdir(os.path.join(self.root, d)))
            raise FileNotFoundError(f"{self.split_dir}: split folder not found; folders in root: {available}")
        self.box = box
        self.min_visib_fract = float(min_visib_fract)
        self.load_masks = bool(load_masks)
        self.load_depth = bool(load_depth)
        self.transforms = transforms
        self.skip_invalid = bool(skip_invalid)
        self.sensor = sensor
        # The per-scene file and folder names: "scene_gt" -> "scene_gt_<sensor>", and so on.
        suffix = "" if sensor is None else f"_{sensor}"
        self._names = {name: name + suffix for name in (
            "scene_camera", "scene_gt", "scene_gt_info", "rgb", "gray", "depth", "mask_visib")}
        self.report = DatasetReport()

        if obj_ids is not None:
            obj_ids = [int(i) for i in obj_ids]
            if len(set(obj_ids)) != len(obj_ids) or not obj_ids:
                raise ValueError(f"obj_ids must be a non-empty list of distinct ids, instead got {obj_ids}")
        if objects is None:
            mdir = models_dir if os.path.isabs(models_dir) else os.path.join(self.root, models_dir)
            objects = ObjectSet.from_bop_models(mdir, obj_ids=obj_ids, num_points=num_points)
        elif not isinstance(objects, ObjectSet):
            raise TypeError(f"objects must be an ObjectSet, instead got {type(objects).__name__}")
        self.objects = objects
        model_ids = [int(i) for i in objects.obj_ids.tolist()]
        self.obj_id_to_label: dict[int, int] = {oid: k + 1 for k, oid in enumerate(model_ids)}
        self.label_to_obj_id: dict[int, int] = {k + 1: oid for k, oid in enumerate(model_ids)}
        if obj_ids is not None:
            unknown = [i for i in obj_ids if i not in self.obj_id_to_label]
            if unknown:
                raise ValueError(f"obj_ids {unknown} are not in objects.obj_ids {model_ids}")
        self._selected = None if obj_ids is None else set(obj_ids)

        self.camera_file = self._camera_file(camera_file) if check_image_size else None
        self.image_size = self._read_image_size(self.camera_file)  # (width, height) or None
        self.targets_file = None if targets_file is None else self._resolve(targets_file)
        targets = None if self.targets_file is None else self._read_targets(self.targets_file)

        scenes = sorted(
            d for d in os.listdir(self.split_dir) if d.isdigit() and os.path.isdir(os.path.join(self.split_dir, d))
        )
        if targets is not None:
            target_scenes = {s for s, _ in targets}
            missing = sorted(target_scenes - {int(s) for s in scenes})
            for s in missing:
                n = sum(1 for key in targets if key[0] == s)
                self._record(_Broken(
                    "target scene not found",
                    f"{self.targets_file}: scene_id {s} ({n} target images) has no folder in {self.split_dir}",
                ), count=n)
            scenes = [s for s in scenes if int(s) in target_scenes]
        if sensor is not None and scenes:
            self._check_sensor(os.path.join(self.split_dir, scenes[0]))
        self._frames: list[_Frame] = []
        self._valid_K: set[tuple[float, ...]] = set()
        for scene in scenes:
            self._index_scene(scene, targets)
        self._bad: set[int] = set()
        self.report.num_images = len(self._frames)
        self.report.num_instances = int(sum(len(f.labels) for f in self._frames))
        self.report.warn_if_invalid(type(self).__name__)

    # ------------------------------------------------------------------ construction helpers

    def _resolve(self, path: str | os.PathLike) -> str:
        path = os.fspath(path)
        return path if os.path.isabs(path) else os.path.join(self.root, path)

    def _camera_file(self, camera_file: str | os.PathLike | None) -> str | None:
        if camera_file is not None:
            path = self._resolve(camera_file)
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{path}: camera_file not found")
            return path
        name = "camera.json" if self.sensor is None else f"camera_{self.sensor}.json"
        default = os.path.join(self.root, name)
        return default if os.path.isfile(default) else None

    @staticmethod
    def _sensors_in(scene_dir: str) -> list[str]:
        # The sensors of a multi-sensor scene, from its scene_camera_<sensor>.json files.
        prefix, ext = "scene_camera_", ".json"
        try:
            names = os.listdir(scene_dir)
        except FileNotFoundError:
            return []
        return sorted(n[len(prefix):-len(ext)] for n in names
                      if n.startswith(prefix) and n.endswith(ext) and len(n) > len(prefix) + len(ext))

    def _check_sensor(self, scene_dir: str) -> None:
        # A wrong sensor is a bad argument, not a broken scene: it raises even with skip_invalid.
        if os.path.isfile(os.path.join(scene_dir, f"{self._names['scene_camera']}.json")):
            return
        available = self._sensors_in(scene_dir)
        hint = "" if available else " (it has no scene_camera_<sensor>.json; pass sensor=None)"
        raise ValueError(
            f"sensor must be one of the sensors of {scene_dir}, {available} (from its "
            f"scene_camera_<sensor>.json files){hint}, instead got {self.sensor!r}"
        )

    @staticmethod
    def _read_image_size(path: str | None) -> tuple[int, int] | None:
        if path is None:
            return None
        cam = read_json(path)
        if not isinstance(cam, dict):
            raise ValueError(f"{path}: expected a JSON object, instead got {type(cam).__name__}")
        if "width" not in cam and "height" not in cam:
            return None
        for key in ("width", "height"):
            v = cam.get(key)
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"{path}: field {key!r} must be a positive integer, instead got {v!r}")
        return int(cam["width"]), int(cam["height"])

    @staticmethod
    def _read_targets(path: str) -> dict[tuple[int, int], set[int]]:
        data = read_json(path)
        if not isinstance(data, list):
            raise ValueError(f"{path}: expected a list of targets, instead got {type(data).__name__}")
        targets: dict[tuple[int, int], set[int]] = {}
        for i, entry in enumerate(data):
            if not isinstance(entry, dict):
                raise ValueError(f"{path}: target {i} must be an object, instead got {entry!r}")
            for key in ("scene_id", "im_id", "obj_id"):
                if not isinstance(entry.get(key), int):
                    raise ValueError(
                        f"{path}: target {i} field {key!r} must be an integer, instead got {entry.get(key)!r}"
                    )
            targets.setdefault((entry["scene_id"], entry["im_id"]), set()).add(entry["obj_id"])
        return targets

    def _record(self, broken: _Broken, count: int = 1) -> None:
        if not self.skip_invalid:
            raise broken.exc_type(broken.message) from None
        self.report.add_invalid(broken.reason, broken.message, count)

    def _index_scene(self, scene: str, targets: dict[tuple[int, int], set[int]] | None) -> None:
        scene_dir = os.path.join(self.split_dir, scene)
        scene_id = int(scene)
        files = {}
        try:
            for name in ("scene_camera", "scene_gt", "scene_gt_info"):
                path = os.path.join(scene_dir, f"{self._names[name]}.json")
                try:
                    content = read_json(path)
                except FileNotFoundError as e:
                    message = str(e)
                    sensors = self._sensors_in(scene_dir) if self.sensor is None else []
                    if sensors:
                        message += f" (the scene has per-sensor files for sensors {sensors}; pass sensor=)"
                    raise _Broken("missing scene file", message, FileNotFoundError) from None
                except ValueError as e:
                    raise _Broken("malformed scene file", str(e)) from None
                if not isinstance(content, dict):
                    raise _Broken("malformed scene file",
                                  f"{path}: expected an object keyed by image id, instead got {type(content).__name__}")
                files[name] = (path, content)
            rgb, gray = self._names["rgb"], self._names["gray"]
            img_dir = next((os.path.join(scene_dir, d) for d in (rgb, gray)
                            if os.path.isdir(os.path.join(scene_dir, d))), None)
            if img_dir is None:
                raise _Broken("missing image folder", f"{scene_dir}: has neither an {rgb}/ nor a {gray}/ folder",
                              FileNotFoundError)
        except _Broken as b:
            n_images = len(files["scene_gt"][1]) if "scene_gt" in files else 1
            self._record(b, count=max(n_images, 1))
            return
        images = list_images(img_dir)
        depths = list_images(os.path.join(scene_dir, self._names["depth"])) if self.load_depth else {}
        mask_dir = os.path.join(scene_dir, self._names["mask_visib"])
        masks = set(os.listdir(mask_dir)) if self.load_masks and os.path.isdir(mask_dir) else set()

        gt_path, gts = files["scene_gt"]
        im_keys = {}
        for key in gts:
            if not str(key).isdigit():
                self._record(_Broken("malformed scene file", f"{gt_path}: key {key!r} is not an image id"))
                continue
            im_keys[int(key)] = key
        im_ids = sorted(im_keys)
        if targets is not None:
            wanted = sorted(im for (s, im) in targets if s == scene_id)
            for im in wanted:
                if im not in im_keys:
                    self._record(_Broken("target image not found",
                                         f"{self.targets_file}: scene_id {scene_id} im_id {im} is not in {gt_path}"))
            self.report.add_filtered("image not in targets_file", len(set(im_ids) - set(wanted)))
            im_ids = [im for im in wanted if im in im_keys]
        for im_id in im_ids:
            try:
                frame = self._index_image(scene_dir, scene_id, im_id, im_keys[im_id], files, img_dir, images,
                                          depths, masks, None if targets is None else targets[(scene_id, im_id)])
            except _Broken as b:
                self._record(b)
                continue
            self._frames.append(frame)

    def _index_image(
        self, scene_dir: str, scene_id: int, im_id: int, key: str, files: dict[str, tuple[str, Any]],
        img_dir: str, images: dict[int, str], depths: dict[int, str], masks: set[str],
        target_obj_ids: set[int] | None,
    ) -> _Frame:
        cam_path, cams = files["scene_camera"]
        gt_path, gts = files["scene_gt"]
        info_path, infos = files["scene_gt_info"]
        where = f"image {im_id}"
        cam = cams.get(key, cams.get(str(im_id)))
        if not isinstance(cam, dict):
            raise _Broken("missing camera entry", f"{cam_path}: {where} has no entry")
        K_list = _numbers(cam.get("cam_K"), 9)
        if K_list is None:
            raise _Broken("malformed camera entry",
                          f"{cam_path}: {where} field 'cam_K' must be 9 finite numbers (row-major 3x3), "
                          f"instead got {cam.get('cam_K')!r}")
        K = np.array(K_list, dtype=np.float64).reshape(3, 3)
        if tuple(K_list) not in self._valid_K:  # most images of a scene share one camera
            try:
                check_intrinsics(torch.from_numpy(K), "cam_K")
            except ValueError as e:
                raise _Broken("malformed camera entry", f"{cam_path}: {where}: {e}") from None
            self._valid_K.add(tuple(K_list))
        depth_scale = cam.get("depth_scale")
        depth_path = None
        if self.load_depth:
            if not isinstance(depth_scale, (int, float)) or not math.isfinite(depth_scale) or depth_scale <= 0:
                raise _Broken("missing depth_scale",
                              f"{cam_path}: {where} field 'depth_scale' must be a positive number to load depth, "
                              f"instead got {depth_scale!r}")
            depth_dir = os.path.join(scene_dir, self._names["depth"])
            if im_id not in depths:
                raise _Broken("missing depth file", f"{depth_dir}: no depth image for {where}", FileNotFoundError)
            depth_path = os.path.join(depth_dir, depths[im_id])
        if im_id not in images:
            raise _Broken("missing image file", f"{img_dir}: no image file for {where}", FileNotFoundError)
        gt_list = gts[key]
        info_list = infos.get(key, infos.get(str(im_id)))
        if not isinstance(gt_list, list):
            raise _Broken("malformed scene file", f"{gt_path}: {where} must be a list of instances")
        if not isinstance(info_list, list) or len(info_list) != len(gt_list):
            n = len(info_list) if isinstance(info_list, list) else info_list
            raise _Broken("malformed scene file",
                          f"{info_path}: {where} must list one entry per instance of {os.path.basename(gt_path)} "
                          f"({len(gt_list)}), instead got {n!r}")
        box_field = "bbox_visib" if self.box == "visib" else "bbox_obj"
        rows: list[tuple[int, int, list, list, list, float]] = []  # (gt_idx, obj_id, R, t_mm, bbox, visib)
        for gt_idx, (gt, info) in enumerate(zip(gt_list, info_list)):
            inst = f"{where} instance {gt_idx}"
            if not isinstance(gt, dict) or not isinstance(info, dict):
                self._record(_Broken("malformed instance", f"{gt_path}/{info_path}: {inst} is not an object"))
                continue
            obj_id = gt.get("obj_id")
            if not isinstance(obj_id, int):
                self._record(_Broken("malformed instance",
                                     f"{gt_path}: {inst} field 'obj_id' must be an integer, instead got {obj_id!r}"))
                continue
            if self._selected is not None and obj_id not in self._selected:
                self.report.add_filtered("obj_id not in obj_ids")
                continue
            if obj_id not in self.obj_id_to_label:
                self._record(_Broken("obj_id without model",
                                     f"{gt_path}: {inst} has obj_id {obj_id}, which has no model in objects "
                                     f"(obj_ids {sorted(self.obj_id_to_label)}); pass obj_ids= to keep a subset"))
                continue
            if target_obj_ids is not None and obj_id not in target_obj_ids:
                self.report.add_filtered("object not in targets_file")
                continue
            R = _numbers(gt.get("cam_R_m2c"), 9)
            t = _numbers(gt.get("cam_t_m2c"), 3)
            bbox = _numbers(info.get(box_field), 4)
            bbox_visib = bbox if box_field == "bbox_visib" else _numbers(info.get("bbox_visib"), 4)
            visib = info.get("visib_fract")
            problem = None
            if R is None:
                problem = (f"{gt_path}: {inst} field 'cam_R_m2c' must be 9 finite numbers, "
                           f"instead got {gt.get('cam_R_m2c')!r}")
            elif t is None:
                problem = (f"{gt_path}: {inst} field 'cam_t_m2c' must be 3 finite numbers, "
                           f"instead got {gt.get('cam_t_m2c')!r}")
            elif bbox is None:
                problem = (f"{info_path}: {inst} field {box_field!r} must be 4 numbers, "
                           f"instead got {info.get(box_field)!r}")
            elif bbox_visib is None:
                problem = (f"{info_path}: {inst} field 'bbox_visib' must be 4 numbers, "
                           f"instead got {info.get('bbox_visib')!r}")
            elif not isinstance(visib, (int, float)) or not 0.0 <= visib <= 1.0:
                problem = f"{info_path}: {inst} field 'visib_fract' must be a number in [0, 1], instead got {visib!r}"
            if problem is not None:
                self._record(_Broken("malformed instance", problem))
                continue
            px_visib = info.get("px_count_visib")
            if bbox_visib[2] < 0 or bbox_visib[3] < 0 or (isinstance(px_visib, int) and px_visib <= 0):
                self.report.add_filtered("no visible pixels")
                continue
            if bbox[2] < 0 or bbox[3] < 0:
                self._record(_Broken("malformed instance",
                                     f"{info_path}: {inst} field {box_field!r} has a negative size: {bbox}"))
                continue
            if visib < self.min_visib_fract:
                self.report.add_filtered("visib_fract < min_visib_fract")
                continue
            rows.append((gt_idx, obj_id, R, t, bbox, float(visib)))
        if rows:
            errors = _rotation_errors(np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 3, 3))
            if (errors > ROTATION_ATOL).any():
                good = []
                for r, err in zip(rows, errors.tolist()):
                    if err > ROTATION_ATOL:
                        self._record(_Broken("malformed instance",
                                             f"{gt_path}: {where} instance {r[0]} field 'cam_R_m2c' is not a "
                                             f"rotation matrix (off by {err:.3g}, tolerance {ROTATION_ATOL})"))
                    else:
                        good.append(r)
                rows = good
        mask_dir = os.path.join(scene_dir, self._names["mask_visib"])
        if self.load_masks:
            for r in rows:
                name = f"{im_id:06d}_{r[0]:06d}.png"
                if name not in masks:
                    raise _Broken("missing mask file", f"{os.path.join(mask_dir, name)}: mask file "
                                  f"not found ({where} instance {r[0]})", FileNotFoundError)
        n = len(rows)
        return _Frame(
            scene_id=scene_id,
            im_id=im_id,
            rgb_path=os.path.join(img_dir, images[im_id]),
            depth_path=depth_path,
            mask_paths=[os.path.join(mask_dir, f"{im_id:06d}_{r[0]:06d}.png") for r in rows]
            if self.load_masks else None,
            K=K,
            depth_scale=None if depth_scale is None else float(depth_scale),
            obj_ids=np.array([r[1] for r in rows], dtype=np.int64),
            labels=np.array([self.obj_id_to_label[r[1]] for r in rows], dtype=np.int64),
            R=np.array([r[2] for r in rows], dtype=np.float64).reshape(n, 3, 3),
            t=np.array([r[3] for r in rows], dtype=np.float64).reshape(n, 3) / 1000.0,
            boxes=np.array([r[4] for r in rows], dtype=np.float64).reshape(n, 4),
            visib_fract=np.array([r[5] for r in rows], dtype=np.float64),
        )

    # ------------------------------------------------------------------ Dataset protocol

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def image_ids(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of every item, in item order."""
        return [(f.scene_id, f.im_id) for f in self._frames]

    def __getitem__(self, index: int) -> tuple[Tensor, dict[str, Any]]:
        n = len(self._frames)
        if not -n <= index < n:
            raise IndexError(f"index {index} is out of range for a dataset of {n} images")
        index %= n
        return load_sample("BOPDataset", index, n, lambda i: self._load(self._frames[i]),
                           skip_invalid=self.skip_invalid, bad=self._bad, report=self.report,
                           transforms=self.transforms)

    def _load(self, f: _Frame) -> tuple[Tensor, dict[str, Any]]:
        bgr = read_color(f.rgb_path)
        H, W = bgr.shape[:2]
        if self.image_size is not None and (W, H) != self.image_size:
            raise ValueError(
                f"{f.rgb_path}: image is {W}x{H} (width x height) but {self.camera_file} gives "
                f"width={self.image_size[0]}, height={self.image_size[1]} (pass camera_file= for another "
                f"sensor's file, or check_image_size=False for a split of another size)"
            )
        image = bgr_to_tensor(bgr)
        target: dict[str, Any] = {
            "boxes": bop_bbox_to_xyxy(f.boxes) if len(f.boxes) else torch.zeros(0, 4),
            "labels": torch.tensor(f.labels, dtype=torch.int64),
            "rotations": torch.tensor(f.R, dtype=torch.float32).reshape(-1, 3, 3),
            "translations": torch.tensor(f.t, dtype=torch.float32).reshape(-1, 3),
            "intrinsics": torch.tensor(f.K, dtype=torch.float32),
            "visib_fract": torch.tensor(f.visib_fract, dtype=torch.float32),
            "obj_ids": torch.tensor(f.obj_ids, dtype=torch.int64),
            "scene_id": f.scene_id,
            "image_id": f.im_id,
        }
        if self.load_depth:
            raw = read_depth(f.depth_path)
            if raw.shape != (H, W):
                raise ValueError(
                    f"{f.depth_path}: depth image is {raw.shape[1]}x{raw.shape[0]} but its colour image "
                    f"{f.rgb_path} is {W}x{H} (width x height)"
                )
            depth = torch.from_numpy(raw.astype(np.float32))
            target["depth"] = depth.mul_(f.depth_scale / 1000.0)
        if self.load_masks:
            masks = torch.zeros(len(f.mask_paths), H, W, dtype=torch.uint8)
            for i, path in enumerate(f.mask_paths):
                m = read_label_image(path)
                if m.shape != (H, W):
                    raise ValueError(
                        f"{path}: mask is {m.shape[1]}x{m.shape[0]} but its colour image {f.rgb_path} is "
                        f"{W}x{H} (width x height)"
                    )
                masks[i] = torch.from_numpy(m > 0)
            target["masks"] = masks
        return image, target

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={self.root!r}, split={self.split!r}, images={len(self)}, "
            f"instances={self.report.num_instances}, objects={len(self.objects)}, box={self.box!r}"
            + ("" if self.sensor is None else f", sensor={self.sensor!r}") + ")"
        )
