"""Prediction on image files or a video: detections with 6D poses as JSON, BOP CSV, overlays.

Inputs are a folder of images, a glob pattern, a single image, or a video file (each frame is an
image). Every image needs intrinsics ``K`` (pixels), from :func:`parse_intrinsics`:

* a ``3x3`` matrix on the command line, as 9 numbers (row-major) or ``fx,fy,cx,cy``;
* a JSON file holding a ``3x3`` (nested or flat) list, ``{"K": ...}``/``{"cam_K": ...}``, or a
  BOP ``camera.json`` (``fx``, ``fy``, ``cx``, ``cy``);
* a BOP ``scene_camera.json``: one ``cam_K`` per image id, matched to images named by their id
  (``000042.png`` is image 42).

Outputs in ``out_dir``: ``predictions/<image>.json`` per image (units in the file: rotations
``R_m2c``, translations ``t_m2c`` in metres, quaternions ``(w, x, y, z)``; see
``docs/prediction.md``), optionally ``results.csv`` (BOP results format) and
``overlays/<image>.png`` (predicted poses drawn on the image).
"""

from __future__ import annotations

import glob as globlib
import json
import os
import re
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from torchvision_pose.engine.evaluate import predict_batch
from torchvision_pose.objects import ObjectSet

__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "InputImage",
    "Intrinsics",
    "parse_intrinsics",
    "iter_images",
    "detections_to_json",
    "PredictSummary",
    "predict_to_folder",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass
class InputImage:
    """One image to predict on: ``image`` ``(3, H, W)`` uint8 RGB, its output ``name``, and the
    BOP ids it is known by (``im_id`` from a numeric file name, or a video frame's index;
    ``scene_id`` from a BOP ``<scene>/rgb/`` folder, else ``None``)."""

    name: str
    image: torch.Tensor
    im_id: int | None = None
    scene_id: int | None = None
    source: str = ""


# ---------------------------------------------------------------------------------- intrinsics


def _as_K(value: Any, where: str) -> torch.Tensor:
    from torchvision_pose._checks import check_intrinsics

    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: intrinsics must be 9 numbers (a 3x3 matrix), instead got {value!r}") from None
    if a.size == 4 and a.ndim == 1:
        fx, fy, cx, cy = a
        a = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    if a.size != 9:
        raise ValueError(f"{where}: intrinsics must be a 3x3 matrix (9 numbers) or fx,fy,cx,cy, instead got "
                         f"{a.size} numbers")
    K = torch.from_numpy(a.reshape(3, 3)).float()
    try:
        check_intrinsics(K, "K")
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return K


class Intrinsics:
    """Intrinsics for a set of images: one ``K`` for all, or one per BOP image id.

    Example:
        >>> Intrinsics(K=torch.eye(3)).for_image(InputImage("a", torch.zeros(3, 2, 2))).shape
        torch.Size([3, 3])
    """

    def __init__(self, K: torch.Tensor | None = None, per_image: Mapping[int, torch.Tensor] | None = None,
                 source: str = "", scene_id: int | None = None) -> None:
        if (K is None) == (per_image is None):
            raise ValueError("give exactly one of K and per_image")
        self.K = K
        self.per_image = dict(per_image) if per_image is not None else None
        self.source = source
        #: the BOP scene a per-image file belongs to (its folder's name), or ``None``
        self.scene_id = scene_id

    def for_image(self, item: InputImage) -> torch.Tensor:
        """The ``(3, 3)`` intrinsics of ``item``; raises ``ValueError`` when a per-image file has
        none for it."""
        if self.K is not None:
            return self.K
        assert self.per_image is not None
        if item.im_id is None:
            raise ValueError(f"{self.source} gives intrinsics per image id, but the image {item.source or item.name} "
                             f"has no numeric name (BOP images are named like 000042.png)")
        if self.scene_id is not None and item.scene_id is not None and item.scene_id != self.scene_id:
            # image ids repeat across scenes: another scene's image 3 would get this scene's K
            raise ValueError(f"{self.source} is scene {self.scene_id}'s camera file, but the image "
                             f"{item.source or item.name} is in scene {item.scene_id}: predict one scene at a time, "
                             f"with its own scene_camera.json")
        if item.im_id not in self.per_image:
            ids = sorted(self.per_image)
            raise ValueError(f"{self.source} has no intrinsics for image {item.im_id} ({item.source or item.name}); "
                             f"it covers {len(ids)} image ids in [{ids[0]}, {ids[-1]}]" if ids else
                             f"{self.source} holds no image")
        return self.per_image[item.im_id]


def parse_intrinsics(spec: str) -> Intrinsics:
    """Intrinsics from a command-line value: numbers or a JSON file (see the module docstring).

    Example:
        >>> parse_intrinsics("500,500,320,240").K[0].tolist()
        [500.0, 0.0, 320.0]
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError("intrinsics must be 9 numbers, fx,fy,cx,cy, or a JSON file, instead got nothing")
    if os.path.isfile(spec):
        try:
            with open(spec) as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{spec}: not valid JSON ({e})") from e
        return _intrinsics_from_json(data, spec)
    if spec.endswith(".json") or os.sep in spec:
        raise FileNotFoundError(f"intrinsics file {spec} does not exist")
    try:
        numbers = [float(x) for x in re.split(r"[,\s;]+", spec.strip().strip("[]")) if x]
    except ValueError:
        raise ValueError(f"intrinsics must be 9 numbers, fx,fy,cx,cy, or an existing JSON file, instead got "
                         f"{spec!r}") from None
    return Intrinsics(K=_as_K(numbers, "intrinsics"), source="the command line")


def _intrinsics_from_json(data: Any, path: str) -> Intrinsics:
    if isinstance(data, Mapping):
        for key in ("K", "cam_K", "intrinsics"):
            if key in data:
                return Intrinsics(K=_as_K(data[key], f"{path} [{key!r}]"), source=path)
        if all(k in data for k in ("fx", "fy", "cx", "cy")):
            return Intrinsics(K=_as_K([data["fx"], data["fy"], data["cx"], data["cy"]], path), source=path)
        if data and all(str(k).isdigit() for k in data):
            per = {}
            for k, v in data.items():
                if not isinstance(v, Mapping) or "cam_K" not in v:
                    raise ValueError(f"{path}: entry {k!r} has no 'cam_K' (a BOP scene_camera.json holds one "
                                     f"per image)")
                per[int(k)] = _as_K(v["cam_K"], f"{path} [{k!r}]['cam_K']")
            folder = Path(os.path.abspath(path)).parent.name  # not resolved: as the images' paths are read
            return Intrinsics(per_image=per, source=path, scene_id=int(folder) if folder.isdigit() else None)
        raise ValueError(f"{path}: found no intrinsics: expected a 3x3 list, a 'K' or 'cam_K' entry, fx/fy/cx/cy, or "
                         f"a BOP scene_camera.json; instead got keys {sorted(map(str, data))[:8]}")
    return Intrinsics(K=_as_K(data, path), source=path)


# ---------------------------------------------------------------------------------- inputs


def _read_image(path: str) -> torch.Tensor:
    import cv2

    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: cannot read the image (not an image file, or corrupt)")
    return torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1])).permute(2, 0, 1).contiguous()


def _ids_of(path: str) -> tuple[int | None, int | None]:
    p = Path(os.path.abspath(path))  # "rgb/000001.png" from inside a scene folder has its scene id too
    im_id = int(p.stem) if p.stem.isdigit() else None
    scene_id = None
    if p.parent.name in ("rgb", "gray") and p.parent.parent.name.isdigit():
        scene_id = int(p.parent.parent.name)
    return im_id, scene_id


def _image_files(spec: str) -> list[str]:
    if os.path.isdir(spec):
        files = sorted(str(p) for p in Path(spec).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise FileNotFoundError(f"folder {spec} holds no image ({', '.join(IMAGE_EXTENSIONS)})")
        return files
    if any(ch in spec for ch in "*?["):
        files = sorted(f for f in globlib.glob(spec, recursive=True) if Path(f).suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise FileNotFoundError(f"the pattern {spec!r} matches no image file")
        return files
    if os.path.isfile(spec):
        return [spec]
    raise FileNotFoundError(f"input {spec} does not exist (give a folder, a glob pattern, an image or a video)")


def iter_images(spec: str, *, stride: int = 1, max_images: int | None = None) -> Iterator[InputImage]:
    """The images named by ``spec`` (folder, glob, image file or video file), in order.

    Video frames are named ``frame_000000``, ... and take their frame index (counted before
    ``stride``) as ``im_id``, no ``scene_id``; ``stride`` keeps every ``stride``-th frame (or image).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, instead got {stride}")
    count = 0
    if os.path.isfile(spec) and Path(spec).suffix.lower() in VIDEO_EXTENSIONS:
        import cv2

        cap = cv2.VideoCapture(spec)
        if not cap.isOpened():
            raise ValueError(f"{spec}: cannot open the video (unsupported codec or corrupt file)")
        try:
            index = 0
            while max_images is None or count < max_images:
                ok, bgr = cap.read()
                if not ok:
                    break
                if index % stride == 0:
                    rgb = torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1])).permute(2, 0, 1).contiguous()
                    yield InputImage(f"frame_{index:06d}", rgb, im_id=index, source=f"{spec} frame {index}")
                    count += 1
                index += 1
        finally:
            cap.release()
        if count == 0:
            raise ValueError(f"{spec}: the video has no readable frame")
        return
    seen: dict[str, int] = {}
    for i, path in enumerate(_image_files(spec)):
        if i % stride:
            continue
        if max_images is not None and count >= max_images:
            break
        stem = Path(path).stem
        im_id, scene_id = _ids_of(path)
        name = stem if scene_id is None else f"{scene_id:06d}_{stem}"
        if name in seen:
            seen[name] += 1
            name = f"{name}_{seen[name]}"
        else:
            seen[name] = 0
        yield InputImage(name, _read_image(path), im_id=im_id, scene_id=scene_id, source=path)
        count += 1


# ---------------------------------------------------------------------------------- outputs


def detections_to_json(prediction: Mapping[str, torch.Tensor], objects: ObjectSet,
                       score_threshold: float = 0.0) -> list[dict[str, Any]]:
    """One image's detections as JSON-ready dicts (highest score first), those scoring below
    ``score_threshold`` left out.

    Each has ``label`` (object name), ``label_id`` (1-based), ``obj_id`` (dataset id),
    ``score``, ``box`` ``[x1, y1, x2, y2]`` pixels, ``R_m2c`` (3x3, row-major nested),
    ``t_m2c`` (metres) and ``quaternion_wxyz``.
    """
    scores = prediction["scores"]
    order = torch.argsort(scores, descending=True)
    out = []
    for i in order.tolist():
        s = float(scores[i])
        if s < score_threshold:
            continue
        label = int(prediction["labels"][i])
        det: dict[str, Any] = {
            "label": objects.names[label - 1],
            "label_id": label,
            "obj_id": int(objects.obj_ids[label - 1]),
            "score": s,
            "R_m2c": prediction["rotations"][i].double().tolist(),
            "t_m2c": prediction["translations"][i].double().tolist(),
        }
        if "boxes" in prediction:
            det["box"] = prediction["boxes"][i].double().tolist()
        if "quaternions" in prediction:
            det["quaternion_wxyz"] = prediction["quaternions"][i].double().tolist()
        out.append(det)
    return out


@dataclass
class PredictSummary:
    """What :func:`predict_to_folder` wrote."""

    out_dir: Path
    num_images: int = 0
    num_detections: int = 0
    json_files: list[Path] = field(default_factory=list)
    overlay_files: list[Path] = field(default_factory=list)
    bop_csv: Path | None = None
    seconds_per_image: float = float("nan")


def _warn_on_principal_point_outside(K: torch.Tensor, item: InputImage, warned: set) -> None:
    """Warn (once per image size and principal point) when ``K``'s principal point lies outside
    the image: usually intrinsics of another resolution (e.g. 640x480 ones for a 320x240 image)."""
    h, w = int(item.image.shape[-2]), int(item.image.shape[-1])
    cx, cy = float(K[0, 2]), float(K[1, 2])
    key = (w, h, cx, cy)
    if key in warned or (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        return
    warned.add(key)
    warnings.warn(f"intrinsics: the principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {w}x{h} image "
                  f"{item.source or item.name}; are they the intrinsics of another resolution? Poses would be off",
                  RuntimeWarning, stacklevel=3)


def predict_to_folder(
    model: nn.Module,
    objects: ObjectSet,
    images: Iterator[InputImage] | Sequence[InputImage],
    intrinsics: Intrinsics,
    out_dir: str | os.PathLike,
    *,
    device: torch.device = torch.device("cpu"),
    batch_size: int = 1,
    score_threshold: float = 0.5,
    overlays: bool = True,
    bop_csv: bool = False,
    scene_id: int = 0,
    amp_dtype: torch.dtype | None = None,
    overwrite: bool = False,
) -> PredictSummary:
    """Predict on every image and write the JSON files, overlays and BOP CSV (module docstring).

    Args:
        model: a PoseRCNN in eval mode, on ``device``.
        objects: its ObjectSet (label names and BOP ids).
        images: from :func:`iter_images`.
        intrinsics: from :func:`parse_intrinsics`.
        out_dir: the output folder (created).
        batch_size: images per forward pass.
        score_threshold: detections scoring below it are left out of every output.
        overlays: draw the predicted poses on each image (``overlays/``).
        bop_csv: write ``results.csv`` (BOP format; ``scene_id`` for images outside a BOP
            ``<scene>/rgb/`` folder, ``im_id`` from numeric file names, else the image's index).
        amp_dtype: autocast dtype of the forward pass.
        overwrite: replace the outputs of an earlier run in ``out_dir`` (its ``predictions/*.json``,
            ``overlays/*.png`` and ``results.csv``); without it such a folder is refused, since its
            old files would mix with the new ones. The outputs are written into a temporary folder
            in ``out_dir`` and moved into place at the end: a run that fails before then (an image
            refused or unreadable, an interruption) changes nothing.
    """
    out = Path(out_dir)
    earlier = [*(out / "predictions").glob("*.json"), *(out / "overlays").glob("*.png"),
               *([out / "results.csv"] if (out / "results.csv").is_file() else [])]
    if earlier and not overwrite:
        raise ValueError(f"{out} holds the outputs of an earlier prediction ({len(earlier)} files, e.g. {earlier[0]}), "
                         "which would mix with this one's: give another --output, or --overwrite to replace them")
    # Written into a folder of its own inside out_dir and moved into place at the end: an error or
    # an interruption halfway leaves out_dir's earlier outputs as they were, and no part of new ones.
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".tvpose-predict-", dir=out))
    try:
        summary = _predict_into(stage, out, model, objects, images, intrinsics, device=device, batch_size=batch_size,
                                score_threshold=score_threshold, overlays=overlays, bop_csv=bop_csv,
                                scene_id=scene_id, amp_dtype=amp_dtype)
        _move_into_place(stage, out, earlier)
        return summary
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # this run's own temporary folder


def _move_into_place(stage: Path, out: Path, earlier: list[Path]) -> None:
    """Move the finished outputs from ``stage`` into ``out``: first the new files over theirs, then
    the earlier files that no new one replaced go (until now an error left them as they were)."""
    moved = set()
    for path in sorted(stage.rglob("*")):
        if path.is_file():
            final = out / path.relative_to(stage)
            final.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, final)
            moved.add(final)
    for path in earlier:
        if path not in moved:
            path.unlink()


def _predict_into(stage: Path, out: Path, model: nn.Module, objects: ObjectSet,
                  images: Iterator[InputImage] | Sequence[InputImage], intrinsics: Intrinsics, *,
                  device: torch.device, batch_size: int, score_threshold: float, overlays: bool, bop_csv: bool,
                  scene_id: int, amp_dtype: torch.dtype | None) -> PredictSummary:
    """:func:`predict_to_folder`'s work, its files written under ``stage`` (the summary names them
    where they will be, under ``out``)."""
    import cv2

    (stage / "predictions").mkdir()
    if overlays:
        (stage / "overlays").mkdir()
    summary = PredictSummary(out_dir=out)
    rows: list[dict[str, Any]] = []
    elapsed = 0.0
    batch: list[tuple[InputImage, torch.Tensor]] = []

    def flush() -> None:
        nonlocal elapsed
        t0 = time.perf_counter()
        imgs = [item.image.to(device).float().div_(255.0) for item, _ in batch]
        preds = predict_batch(model, imgs, [K.to(device) for _, K in batch], amp_dtype=amp_dtype)
        dt = time.perf_counter() - t0
        elapsed += dt
        for (item, K), pred in zip(batch, preds):
            dets = detections_to_json(pred, objects, score_threshold)
            record = {"image": item.source or item.name, "name": item.name, "width": int(item.image.shape[-1]),
                      "height": int(item.image.shape[-2]), "intrinsics": K.double().tolist(),
                      "units": {"t_m2c": "m", "box": "px", "quaternion": "wxyz"}, "detections": dets}
            if item.im_id is not None:
                record["im_id"] = item.im_id
            if item.scene_id is not None:
                record["scene_id"] = item.scene_id
            (stage / "predictions" / f"{item.name}.json").write_text(json.dumps(record, indent=2) + "\n")
            summary.json_files.append(out / "predictions" / f"{item.name}.json")
            summary.num_detections += len(dets)
            keep = pred["scores"] >= score_threshold
            kept = {k: v[keep] for k, v in pred.items()}
            if bop_csv:
                from torchvision_pose.metrics import predictions_to_bop_results

                im_id = item.im_id if item.im_id is not None else summary.num_images
                rows.extend(predictions_to_bop_results(
                    kept, objects, scene_id=item.scene_id if item.scene_id is not None else scene_id, im_id=im_id,
                    time=dt / len(batch)))
            if overlays:
                from torchvision_pose.visualization import draw_poses

                drawn = draw_poses(item.image, kept, objects, K, score_threshold=score_threshold)
                opath = stage / "overlays" / f"{item.name}.png"
                if not cv2.imwrite(str(opath), np.ascontiguousarray(drawn.permute(1, 2, 0).numpy()[:, :, ::-1])):
                    raise OSError(f"could not write the overlay {opath}")
                summary.overlay_files.append(out / "overlays" / opath.name)
            summary.num_images += 1
        batch.clear()

    warned: set[tuple[int, int, float, float]] = set()
    seen_names: dict[str, str] = {}
    seen_ids: dict[tuple[int, int], str] = {}
    for item in images:
        # Two images may not write one JSON file, nor one (scene_id, im_id) of the BOP CSV.
        where = item.source or item.name
        if item.name in seen_names:
            raise ValueError(f"{where} and {seen_names[item.name]} would both write predictions/{item.name}.json: "
                             "predict the folders one at a time, into different --output folders")
        seen_names[item.name] = where
        if bop_csv:
            key = (item.scene_id if item.scene_id is not None else scene_id,
                   item.im_id if item.im_id is not None else summary.num_images + len(batch))
            if key in seen_ids:
                raise ValueError(f"{where} and {seen_ids[key]} would both be scene {key[0]} image {key[1]} of the "
                                 "BOP results: give the images numeric names that differ, or predict them with "
                                 "different --scene-id values")
            seen_ids[key] = where
        K = intrinsics.for_image(item)
        _warn_on_principal_point_outside(K, item, warned)
        batch.append((item, K))
        if len(batch) == batch_size:
            flush()
    if batch:
        flush()
    if summary.num_images == 0:
        raise ValueError("no image to predict on")
    if bop_csv:
        from torchvision_pose.metrics import write_bop_results

        write_bop_results(stage / "results.csv", rows)
        summary.bop_csv = out / "results.csv"
    summary.seconds_per_image = elapsed / summary.num_images
    return summary
