"""Generate a complete synthetic dataset in the BOP format.

:func:`generate_bop_dataset` samples scenes (:mod:`torchvision_pose.render.scenes`), renders them
(:mod:`torchvision_pose.render.backends`) and writes, under ``out_dir``::

    camera.json                              fx, fy, cx, cy, width, height, depth_scale
    models/obj_{obj_id:06d}.ply              meshes in millimetres (normals, vertex colours and, for
                                             textured meshes, texture_u/v + obj_{obj_id:06d}.png)
    models/models_info.json                  diameter, min_x/y/z, size_x/y/z, symmetries (mm)
    tvpose_synth_{split}.json                the generation settings (used to resume safely)
    {split}/{scene_id:06d}/
        rgb/{im_id:06d}.png                  8-bit RGB (or .jpg with image_format="jpg")
        depth/{im_id:06d}.png                16-bit, depth_mm = value * depth_scale
        mask/{im_id:06d}_{gt_idx:06d}.png    object silhouette, ignoring occlusion (0/255)
        mask_visib/{im_id:06d}_{gt_idx:06d}.png   visible part (0/255)
        scene_camera.json                    cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
        scene_gt.json                        cam_R_m2c (row-major), cam_t_m2c (mm), obj_id
        scene_gt_info.json                   bbox_obj, bbox_visib, px_count_*, visib_fract

``scene_gt_info`` and ``mask_visib`` are computed as the BOP toolkit computes them
(``scripts/calc_gt_info.py``, ``calc_gt_masks.py``): the object is rendered alone on a canvas three
times the image size (so ``px_count_all`` and ``bbox_obj`` include the truncated part), a pixel
of its silhouette is visible when the scene's distance image is at most ``visib_delta`` (15 mm)
in front of the object's own distance, or has no depth (``visib_mode="bop19"``), and boxes are
``[x, y, w, h]`` with ``w = x_max - x_min`` (``misc.calc_2d_bbox``), ``[-1, -1, -1, -1]`` for an
object with no visible pixel.

Image ``n`` (``0 <= n < num_images``) is scene ``n // images_per_scene``, image
``n % images_per_scene``, and is generated from its own seed ``SeedSequence([seed, n])``: the
output does not depend on ``workers`` or on how often a run was interrupted and resumed.
Finished images are recorded one by one (an atomically written record per image, merged into the
scene JSON files, which are themselves written atomically), so an interrupted run continues where
it stopped.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import multiprocessing
import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from torchvision_pose._checks import is_real_number
from torchvision_pose._files import atomic_write_text
from torchvision_pose.render.backends import BACKENDS, RenderMesh, _material_image, _mesh_texture, create_renderer
from torchvision_pose.render.backgrounds import ImageFolder
from torchvision_pose.render.meshes import (
    UNITS,
    load_mesh_folder,
    mesh_diameter,
    prepare_meshes,
    scale_mesh,
    symmetry_transforms,
)
from torchvision_pose.render.scenes import SAMPLERS, Scene, SceneObject

__all__ = ["generate_bop_dataset", "SynthResult"]

# What a split's images are for given settings and seed; a resume across versions would mix them.
# 2: the tabletop sampler drops the objects its camera does not see (27f9637, 905c3a4), visibility is
# computed from the depth as the PNG holds it (3a69888), discrete and continuous symmetries are
# composed (5729846).
_FORMAT_VERSION = 2
_PARTS = ".tvpose_parts"  # per-image records, inside each scene folder until merged
_IMAGE_DIRS = ("rgb", "depth", "mask", "mask_visib")  # a scene folder's image files, all written here
_FLUSH_EVERY = 200  # merge records into the scene JSON files this often


@dataclass
class SynthResult:
    """What :func:`generate_bop_dataset` did.

    Attributes:
        root: the dataset folder (``out_dir``).
        split_dir: ``root / split``.
        num_images: images the split now holds (``num_images`` asked for).
        num_rendered: images rendered by this call.
        num_skipped: images found finished and skipped (resume).
        backend: the renderer used (``"gl"`` or ``"raycast"``; when nothing was rendered, the one
            the manifest records for the split's images, else the requested one).
        objects: the objects as an :class:`~torchvision_pose.objects.ObjectSet` (metres,
            ``obj_ids`` as written).
    """

    root: Path
    split_dir: Path
    num_images: int
    num_rendered: int
    num_skipped: int
    backend: str
    objects: Any


# ------------------------------------------------------------------------------------ file i/o


def _bop_json(d: dict) -> str:
    # One top-level entry per line (as bop_toolkit's inout.save_json), keys in numeric order.
    def key(k):
        return (0, int(k)) if str(k).isdigit() else (1, str(k))

    items = sorted(d.items(), key=lambda kv: key(kv[0]))
    if not items:
        return "{}\n"
    return "{\n" + ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in items) + "\n}\n"


def _write_json(path: Path, d: dict) -> None:
    atomic_write_text(path, _bop_json(d))


def _read_json(path: Path) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e}); delete it or choose another out_dir") from e


def _plain_number(value: Any) -> Any:
    # json.dumps's fallback for numpy numbers (np.int64(5) -> 5); anything else stays an error.
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def _imwrite(path: Path, image: np.ndarray, params: Sequence[int] = ()) -> None:
    if not cv2.imwrite(str(path), image, list(params)):
        raise OSError(f"cannot write image {path}")


# ------------------------------------------------------------------------------------ one image


def _bbox_xywh(mask: np.ndarray, x0: int, y0: int) -> list[int]:
    # bop_toolkit misc.calc_2d_bbox (clip=False) of the mask's pixels, offset by (x0, y0):
    # [x_min, y_min, x_max - x_min, y_max - y_min]
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    return [int(cols[0] + x0), int(rows[0] + y0), int(cols[-1] - cols[0]), int(rows[-1] - rows[0])]


def _draw_scene(cfg: dict, scene_objects: list[SceneObject], K: np.ndarray, backgrounds: ImageFolder | None,
                n: int) -> Scene:
    """The scene of image ``n``: a function of the manifest's settings and ``n`` alone."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg["seed"], n]))
    lo, hi = cfg["objects_per_image"]
    return SAMPLERS[cfg["sampler"]](
        rng, scene_objects, K, cfg["width"], cfg["height"], num_objects=int(rng.integers(lo, hi + 1)),
        backgrounds=backgrounds, **cfg["sampler_options"],
    )


def _check_sampler_options(sampler: str, options: dict[str, Any]) -> None:
    """Refuse an option the sampler does not take, naming the ones it does."""
    params = inspect.signature(SAMPLERS[sampler]).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return  # a sampler taking **options checks them itself
    accepted = [name for name, p in params.items() if p.kind is p.KEYWORD_ONLY and name not in _SAMPLER_ARGS]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(f"sampler_options: the {sampler!r} sampler takes {accepted}, instead got {unknown}")


#: What the generator itself passes to the sampler (not sampler options).
_SAMPLER_ARGS = ("num_objects", "backgrounds")


class _ImageWriter:
    """Samples, renders and writes image ``n``; one per process (it owns a renderer)."""

    def __init__(self, cfg: dict, render_meshes: list[RenderMesh], scene_objects: list[SceneObject],
                 obj_ids: list[int], split_dir: str, backend: str) -> None:
        self.cfg = cfg
        self.scene_objects = scene_objects
        self.obj_ids = obj_ids
        self.split_dir = Path(split_dir)
        self.renderer = create_renderer(render_meshes, backend)
        # image encoding (zlib) runs in threads, in parallel with itself and the next render
        self.io = ThreadPoolExecutor(max_workers=2, thread_name_prefix="tvpose-synth-io")
        self.backgrounds = ImageFolder(cfg["background_dir"]) if cfg["background_dir"] else None
        K = np.asarray(cfg["K"], np.float64).reshape(3, 3)
        self.K = K
        W, H = cfg["width"], cfg["height"]
        jj, ii = np.mgrid[0:H, 0:W].astype(np.float64)
        x = (ii - K[0, 2] - K[0, 1] * (jj - K[1, 2]) / K[1, 1]) / K[0, 0]
        y = (jj - K[1, 2]) / K[1, 1]
        # |K^-1 [i, j, 1]|: distance = depth * ray_norm (bop_toolkit depth_im_to_dist_im)
        self.ray_norm = np.sqrt(x * x + y * y + 1.0).astype(np.float32)

    def __call__(self, n: int) -> dict:
        """Render and write image ``n``; returns its record once every file is written."""
        record, jobs = self.start(n)
        return self.finish(record, jobs)

    @staticmethod
    def finish(record: dict, jobs: list) -> dict:
        for job in jobs:
            job.result()  # re-raises a failed write
        return record

    def start(self, n: int) -> tuple[dict, list]:
        """Render image ``n`` and queue its files for writing; returns the record and the
        pending writes (so that encoding overlaps the next image's rendering)."""
        cfg = self.cfg
        scene_id, im_id = divmod(n, cfg["images_per_scene"])
        try:
            scene = _draw_scene(cfg, self.scene_objects, self.K, self.backgrounds, n)
        except ValueError as e:  # the same draw fails on every resume: say which one
            raise ValueError(f"image {n} (scene {scene_id}, im_id {im_id}) of seed {cfg['seed']} cannot be drawn: "
                             f"{e}") from e
        out = self.renderer.render(scene, silhouettes=True)
        jobs: list = []
        record = _write_image_files(
            self.split_dir / f"{scene_id:06d}", im_id, scene, out, [self.obj_ids[i] for i in scene.object_indices],
            ray_norm=self.ray_norm, depth_scale=cfg["depth_scale"], visib_delta=cfg["visib_delta"],
            image_ext=cfg["image_ext"], pool=self.io, jobs=jobs,
        )
        record["scene_id"] = scene_id
        record["im_id"] = im_id
        record["backend"] = self.renderer.name
        return record, jobs

    def close(self) -> None:
        self.io.shutdown(wait=True)
        self.renderer.close()


def _depth_png_units(depth_m: np.ndarray, instance: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth in the PNG's units (``depth_scale`` mm each), 0 beyond its 16 bits (no measurement,
    as a sensor's). Warns where that drops object pixels: the far edge of a tabletop scene's
    table is often beyond the default range, and a missing table measurement changes nothing
    (visibility and ``px_count_valid`` read the depth under the objects only)."""
    units = np.rint(depth_m * np.float32(1000.0 / depth_scale))
    beyond = units > 65535
    if beyond.any():
        on_objects = int((beyond & (instance > 0)).sum())
        if on_objects:
            warnings.warn(f"the depth of {on_objects} object pixels is beyond the depth PNG's range "
                          f"({65535 * depth_scale:.2f} mm at depth_scale {depth_scale:g}) and is written as 0 (no "
                          f"measurement, as a sensor's); a larger depth_scale keeps it", RuntimeWarning, stacklevel=3)
        units[beyond] = 0
    return units


def _write_image_files(
    scene_dir: Path, im_id: int, scene, out, obj_ids: Sequence[int], *, ray_norm: np.ndarray,
    depth_scale: float, visib_delta: float, image_ext: str = ".png", pool: ThreadPoolExecutor | None = None,
    jobs: list | None = None,
) -> dict:
    """Write one rendered image's files in the BOP layout and return its JSON entries.

    Args:
        scene_dir: the ``{split}/{scene_id:06d}`` folder.
        im_id: the image id.
        scene: the :class:`~torchvision_pose.render.scenes.Scene`.
        out: its :class:`~torchvision_pose.render.backends.RenderOutput` (with silhouettes).
        obj_ids: the BOP ``obj_id`` of each instance.
        ray_norm: ``(H, W)`` ``|K^-1 [i, j, 1]|`` (depth -> distance along the ray).
        depth_scale: millimetres per depth-PNG unit.
        visib_delta: the visibility tolerance in metres (BOP: 15 mm).
        image_ext: ``".png"`` or ``".jpg"`` for the colour image.
        pool: threads that encode the images (OpenCV releases the GIL); without ``jobs`` they
            are all finished on return.
        jobs: a list that receives the pending writes instead (the caller waits for them).

    Returns:
        ``{"scene_gt": [...], "scene_camera": {...}, "scene_gt_info": [...]}`` for this image.
    """
    W, H = scene.width, scene.height
    for sub in _IMAGE_DIRS:
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    wait = jobs is None
    jobs = [] if jobs is None else jobs

    def write(path: Path, image: np.ndarray, params: Sequence[int] = ()) -> None:
        if pool is None:
            _imwrite(path, image, params)
        else:
            jobs.append(pool.submit(_imwrite, path, image, params))

    jpeg = [cv2.IMWRITE_JPEG_QUALITY, 95] if image_ext == ".jpg" else []
    write(scene_dir / "rgb" / f"{im_id:06d}{image_ext}", cv2.cvtColor(out.rgb, cv2.COLOR_RGB2BGR), jpeg)
    depth_units = _depth_png_units(out.depth_m, out.instance, depth_scale)
    write(scene_dir / "depth" / f"{im_id:06d}.png", depth_units.astype(np.uint16))

    # Visibility is computed from the depth as the file holds it (quantized, 0 beyond the range),
    # as the BOP toolkit's calc_gt_info does from the depth files.
    dist_im = depth_units.astype(np.float32) * np.float32(depth_scale / 1000.0) * ray_norm
    gts, infos = [], []
    for k, (R, t, sil) in enumerate(zip(scene.R_m2c, scene.t_m2c, out.silhouettes)):
        # everything below is computed on the silhouette's window only (the rest is empty)
        h, w = sil.depth_m.shape
        xa, ya = max(sil.x0, 0), max(sil.y0, 0)
        xb, yb = min(sil.x0 + w, W), min(sil.y0 + h, H)
        mask = np.zeros((H, W), np.uint8)
        visib = np.zeros((H, W), np.uint8)
        px_valid = px_visib = 0
        if xa < xb and ya < yb:
            d_gt = sil.depth_m[ya - sil.y0:yb - sil.y0, xa - sil.x0:xb - sil.x0]
            m = d_gt > 0
            dist_gt = d_gt * ray_norm[ya:yb, xa:xb]
            d_im = dist_im[ya:yb, xa:xb]
            # bop_toolkit visibility.estimate_visib_mask_gt, visib_mode="bop19"
            v = m & ((dist_gt - d_im <= visib_delta) | (d_im == 0))
            mask[ya:yb, xa:xb] = m * np.uint8(255)
            visib[ya:yb, xa:xb] = v * np.uint8(255)
            px_valid = int((d_im[m] > 0).sum())
            px_visib = int(v.sum())
        full = sil.depth_m > 0
        px_all = int(full.sum())
        bbox_obj = bbox_visib = [-1, -1, -1, -1]
        if px_visib > 0:
            bbox_obj = _bbox_xywh(full, sil.x0, sil.y0)
            bbox_visib = _bbox_xywh(visib > 0, 0, 0)
        name = f"{im_id:06d}_{k:06d}.png"
        write(scene_dir / "mask" / name, mask)
        write(scene_dir / "mask_visib" / name, visib)
        gts.append({
            "cam_R_m2c": [float(x) for x in np.asarray(R).reshape(-1)],
            "cam_t_m2c": [float(x) * 1000.0 for x in t],
            "obj_id": int(obj_ids[k]),
        })
        infos.append({
            "bbox_obj": bbox_obj,
            "bbox_visib": bbox_visib,
            "px_count_all": px_all,
            "px_count_valid": px_valid,
            "px_count_visib": px_visib,
            "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
        })
    camera = {
        "cam_K": [float(x) for x in np.asarray(scene.K).reshape(-1)],
        "depth_scale": float(depth_scale),
        "cam_R_w2c": [float(x) for x in np.asarray(scene.R_w2c).reshape(-1)],
        "cam_t_w2c": [float(x) * 1000.0 for x in scene.t_w2c],
    }
    if wait:
        for job in jobs:
            job.result()  # re-raises a failed write
    return {"scene_gt": gts, "scene_camera": camera, "scene_gt_info": infos}


# worker-process state (spawned processes build their own renderer once)
_WORKER: _ImageWriter | None = None


def _init_worker(args: tuple) -> None:
    global _WORKER
    _WORKER = _ImageWriter(*args)


def _run_worker(n: int) -> dict:
    if _WORKER is None:
        raise RuntimeError("worker process was not initialised")
    return _WORKER(n)


# ------------------------------------------------------------------------------------ dataset


def _resolve_meshes(objects, unit: str | None) -> tuple[list[trimesh.Trimesh], str]:
    if isinstance(objects, (str, os.PathLike)):
        if unit is None:
            raise ValueError(
                "unit is required with a mesh folder: pass unit='mm' (BOP models), 'cm' or 'm'; "
                "a wrong guess would silently scale every pose"
            )
        return load_mesh_folder(objects, unit), unit
    if isinstance(objects, trimesh.Trimesh) or not isinstance(objects, Sequence):
        raise TypeError(
            f"objects must be a mesh folder or a sequence of trimesh.Trimesh, instead got {type(objects).__name__}"
        )
    unit = "m" if unit is None else unit
    return prepare_meshes(objects, unit), unit


def _object_set(meshes: list[trimesh.Trimesh], unit: str):
    """The ObjectSet of the meshes, built in the user's unit so that its plausibility check names
    the unit they gave."""
    from torchvision_pose.objects import ObjectSet

    s = 1.0 / UNITS[unit]
    pts = [trimesh.sample.sample_surface(m, 1024, seed=i)[0] * s for i, m in enumerate(meshes)]
    syms = []
    for m in meshes:
        T = [t.copy() for t in symmetry_transforms(m)]
        for t in T:
            t[:3, 3] *= s
        syms.append(T)
    return ObjectSet.from_points(
        pts, [m.metadata["name"] for m in meshes], unit=unit, symmetries=syms,
        obj_ids=[m.metadata["obj_id"] for m in meshes],
        diameters=[mesh_diameter(m.vertices) * s for m in meshes],
    )


def _models_info(mesh_mm: trimesh.Trimesh) -> dict:
    v = np.asarray(mesh_mm.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    info: dict[str, Any] = {"diameter": mesh_diameter(v)}
    for i, a in enumerate("xyz"):
        info[f"min_{a}"] = float(lo[i])
    for i, a in enumerate("xyz"):
        info[f"size_{a}"] = float(hi[i] - lo[i])
    if mesh_mm.metadata.get("symmetries_continuous"):
        info["symmetries_continuous"] = mesh_mm.metadata["symmetries_continuous"]
    if mesh_mm.metadata.get("symmetries_discrete"):
        info["symmetries_discrete"] = mesh_mm.metadata["symmetries_discrete"]
    return info


def _background_record(folder: ImageFolder) -> dict[str, Any]:
    """The images a background draw chooses among: their count and a digest of their names and
    sizes (a file's bytes are not read: a folder of thousands of photos would take minutes)."""
    h = hashlib.sha1()
    for path in folder.paths:
        h.update(f"{os.path.basename(path)}\t{os.path.getsize(path)}\n".encode())
    return {"images": len(folder.paths), "digest": h.hexdigest()[:16]}


def _mesh_digest(m: trimesh.Trimesh) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(m.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(m.faces, np.int64).tobytes())
    return h.hexdigest()[:16]


def _appearance_digest(m: trimesh.Trimesh) -> str:
    """A digest of how a mesh looks beyond its geometry (which ``models/`` also holds): its
    texture image and coordinates, or its vertex / face colours."""
    h = hashlib.sha1()
    visual = m.visual
    kind = getattr(visual, "kind", None)
    h.update(f"{kind}\n".encode())
    if kind == "texture":
        image = _material_image(visual.material)
        if image is not None:
            h.update(f"{image.shape}\n".encode())
            h.update(np.ascontiguousarray(image).tobytes())
        if visual.uv is not None:
            h.update(np.ascontiguousarray(visual.uv, np.float64).tobytes())
    elif kind == "vertex":
        h.update(np.ascontiguousarray(visual.vertex_colors, np.uint8).tobytes())
    elif kind == "face":
        h.update(np.ascontiguousarray(visual.face_colors, np.uint8).tobytes())
    return h.hexdigest()[:16]


def _rest_digest(m: trimesh.Trimesh) -> str | None:
    """A digest of ``metadata["rest_rotations"]``, how the tabletop sampler stands the object
    (``None`` without it: the sampler then finds the mesh's stable poses, from its geometry)."""
    rest = m.metadata.get("rest_rotations")
    if rest is None:
        return None
    return hashlib.sha1(np.ascontiguousarray(rest, np.float64).tobytes()).hexdigest()[:16]


def _bop_ply(mesh_mm: trimesh.Trimesh, texture_file: str | None) -> bytes:
    """A binary PLY as the BOP models are stored: ``x y z nx ny nz red green blue`` and, for a
    textured mesh, ``texture_u texture_v`` with a ``comment TextureFile`` (what bop_toolkit's
    ``inout.load_ply`` and trimesh read)."""
    v = np.asarray(mesh_mm.vertices, np.float64)
    f = np.asarray(mesh_mm.faces, np.int64)
    visual = mesh_mm.visual
    uv = None
    if texture_file is not None:
        uv = np.asarray(visual.uv, np.float64)
        colors = visual.to_color().vertex_colors[:, :3]  # for readers that ignore the texture
    elif getattr(visual, "kind", None) in ("vertex", "face"):
        colors = visual.vertex_colors[:, :3]
    else:
        colors = np.full((len(v), 3), 178)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vert = np.zeros(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v.T
    vert["nx"], vert["ny"], vert["nz"] = np.asarray(mesh_mm.vertex_normals, np.float64).T
    vert["red"], vert["green"], vert["blue"] = np.asarray(colors, np.uint8).T
    if uv is not None:
        vert["texture_u"], vert["texture_v"] = uv.T
    face = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0"]
    if texture_file is not None:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(v)}")
    header += [f"property {types[t]} {n}" for n, t in fields]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _models_infos(meshes: list[trimesh.Trimesh]) -> dict[str, dict]:
    return {str(int(m.metadata["obj_id"])): _models_info(scale_mesh(m, 1000.0)) for m in meshes}


def _check_models(root: Path, info: dict[str, dict]) -> None:
    """Refuse an ``out_dir`` whose ``models/`` describes other objects (its ids or diameters) than
    ``info`` (:func:`_models_infos`)."""
    info_path = root / "models" / "models_info.json"
    if not info_path.exists():
        return
    old = _read_json(info_path)
    if set(old) != set(info):
        raise ValueError(
            f"{info_path} describes other objects (obj_ids {sorted(map(int, old))}) than the ones "
            f"given (obj_ids {sorted(map(int, info))}); choose another out_dir"
        )
    for k in sorted(info, key=int):
        if abs(old[k].get("diameter", -1) - info[k]["diameter"]) > 1e-3:
            raise ValueError(
                f"{info_path} describes other objects: obj_id {k} has diameter {old[k].get('diameter')} mm there, "
                f"{info[k]['diameter']:.6g} mm given (another mesh, or another unit); choose another out_dir"
            )


def _write_models(root: Path, meshes: list[trimesh.Trimesh], info: dict[str, dict], *, replace: bool = False) -> None:
    """Write ``models/`` (``info``: the meshes' :func:`_models_infos`); ``replace``: remove the model
    files of objects no longer in the set."""
    models = root / "models"
    info_path = models / "models_info.json"
    models.mkdir(parents=True, exist_ok=True)
    if replace:
        keep = {f"obj_{int(k):06d}" for k in info}
        for path in models.glob("obj_*"):
            if path.stem not in keep and path.suffix in (".ply", ".png"):
                path.unlink()
    for m in meshes:
        mm = scale_mesh(m, 1000.0)
        stem = f"obj_{int(m.metadata['obj_id']):06d}"
        texture_file = None
        image = _mesh_texture(mm)
        if image is not None:
            texture_file = f"{stem}.png"
            ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            if not ok:
                raise OSError(f"cannot encode the texture of {stem}")
            _atomic_write_bytes(models / texture_file, png.tobytes())
        _atomic_write_bytes(models / f"{stem}.ply", _bop_ply(mm, texture_file))
    _write_json(info_path, info)


def _finished(split_dir: Path) -> dict[int, set[int]]:
    done: dict[int, set[int]] = {}
    if not split_dir.is_dir():
        return done
    for entry in sorted(split_dir.iterdir()):
        if not (entry.is_dir() and entry.name.isdigit()):
            continue
        ids = set()
        info = entry / "scene_gt_info.json"
        if info.exists():
            ids |= {int(k) for k in _read_json(info)}
        parts = entry / _PARTS
        if parts.is_dir():
            ids |= {int(p.stem) for p in parts.glob("*.json") if _read_part(p) is not None}
        done[int(entry.name)] = ids
    return done


def _save_record(split_dir: Path, rec: dict) -> None:
    parts = split_dir / f"{rec['scene_id']:06d}" / _PARTS
    parts.mkdir(parents=True, exist_ok=True)
    # no fsync per image: after a power cut a record may be empty, and is then re-rendered
    atomic_write_text(parts / f"{rec['im_id']:06d}.json", json.dumps(rec), fsync=False)


def _read_part(path: Path) -> dict | None:
    """A per-image record, or ``None`` (and the file removed) if it is unreadable."""
    try:
        rec = json.loads(path.read_text())
        if all(k in rec for k in ("im_id", "scene_gt", "scene_camera", "scene_gt_info")):
            return rec
    except (OSError, ValueError):
        pass
    path.unlink(missing_ok=True)
    return None


def _sync_files() -> None:
    """Flush the images and records written so far to disk before the scene files that list them
    (fsynced) are replaced: after a power cut no image is listed as finished with its file empty."""
    sync = getattr(os, "sync", None)  # POSIX
    if sync is not None:
        sync()


def _merge_scene(scene_dir: Path) -> None:
    parts_dir = scene_dir / _PARTS
    part_files = sorted(parts_dir.glob("*.json")) if parts_dir.is_dir() else []
    if not part_files:
        return
    tables = {}
    for name in ("scene_gt", "scene_camera", "scene_gt_info"):
        path = scene_dir / f"{name}.json"
        tables[name] = _read_json(path) if path.exists() else {}
    for p in part_files:
        rec = _read_part(p)
        if rec is None:
            continue  # unreadable: the image is rendered again on resume
        for name in tables:
            tables[name][str(rec["im_id"])] = rec[name]
    # scene_gt_info last: it is what marks an image finished
    for name in ("scene_gt", "scene_camera", "scene_gt_info"):
        _write_json(scene_dir / f"{name}.json", tables[name])
    for p in part_files:
        p.unlink()
    try:
        parts_dir.rmdir()
    except OSError:
        pass


def _check_writable(root: Path) -> None:
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=root, prefix=".tvpose_write_test.")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise PermissionError(f"out_dir: cannot write to {root} ({type(e).__name__}: {e})") from e


def _mp_context():
    # forkserver where it exists: one clean server process (no GL context, no threads of this
    # process) imports this module once, and every worker is forked from it, so N workers do not
    # each pay for importing torch & co. Fork from this process is not safe (it may hold a GL
    # context: forked EGL state hangs). Like spawn, this re-imports the calling script in the
    # workers: scripts must guard their entry point with `if __name__ == "__main__":`.
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # torchvision.ops too: the GL renderer imports it before its EGL context (see GLRenderer),
        # about 1.7 s per worker here when each worker pays it.
        ctx.set_forkserver_preload([__name__, "torchvision.ops"])
        return ctx
    return multiprocessing.get_context("spawn")


#: What the splits of one dataset share: its ``camera.json`` and its ``models/``.
_SHARED_SETTINGS = ("K", "width", "height", "depth_scale", "objects", "appearance")

#: Manifest keys that earlier versions of the generator did not write: a manifest without one is
#: taken as it is (its split is resumed, its models/ shared) rather than refused.
_RECORDED_LATER = ("backgrounds", "appearance", "rest_rotations")


#: What draws the images: two splits that agree on these and on the camera and objects hold the
#: same scenes (in other backgrounds at most).
_DRAW_SETTINGS = ("seed", "sampler", "sampler_options", "objects_per_image")


def _changed_ids(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The obj_ids (manifest keys) whose recorded digest differs between two manifests."""
    return [k for k in sorted(set(old) | set(new), key=int) if old.get(k) != new.get(k)]


def _describe_change(key: str, old: Any, new: Any) -> str:
    """A manifest key that differs, with which objects or how many background images."""
    if isinstance(old, dict) and isinstance(new, dict):
        if key in ("appearance", "rest_rotations"):
            return f"{key} of obj_ids {', '.join(_changed_ids(old, new))}"
        if key == "backgrounds":
            return f"backgrounds ({old.get('images')} images there, {new.get('images')} here)"
    return key


def _check_other_splits(root: Path, split: str, cfg: dict) -> None:
    """Refuse a split whose camera or objects differ from another split's in ``root`` (a BOP
    dataset has one ``camera.json`` and one ``models/``, which writing this split would replace),
    or that would repeat another split's images (image ``n`` is drawn from ``(seed, n)`` alone)."""
    for path in sorted(root.glob("tvpose_synth_*.json")):
        other = _read_json(path)
        if other.get("split") in (None, split):
            continue
        diff = [k for k in _SHARED_SETTINGS
                if (k in other or k not in _RECORDED_LATER) and other.get(k) != cfg[k]]
        if diff:
            shown = {k: (other.get(k), cfg[k]) for k in diff if k not in ("objects", "appearance")}
            detail = ", ".join(f"{k} {a} there, {b} here" for k, (a, b) in shown.items())
            if "objects" in diff:
                detail += (", " if detail else "") + "other objects (ids, names or meshes)"
            elif "appearance" in diff:
                detail += ((", " if detail else "") + "other textures or colours of obj_ids "
                           + ", ".join(_changed_ids(other["appearance"], cfg["appearance"])))
            raise ValueError(
                f"{root} holds a '{other['split']}' split rendered with another camera or object set ({detail}); "
                f"the splits of a dataset share its camera.json and models/, so render split '{split}' with the "
                "same camera and objects, or into another out_dir"
            )
        if all(other.get(k) == cfg[k] for k in _DRAW_SETTINGS):  # the camera and objects are the same too
            raise ValueError(
                f"{root} holds a '{other['split']}' split drawn with seed {cfg['seed']} and the same sampler, "
                f"options and objects: split '{split}' would repeat its images (image n of a split is drawn from "
                f"the seed and n alone), so give it another seed (tvpose synth --seed)"
            )


def generate_bop_dataset(
    out_dir: str | os.PathLike,
    objects: str | os.PathLike | Sequence[trimesh.Trimesh],
    *,
    num_images: int,
    K: np.ndarray | Sequence[Sequence[float]],
    width: int,
    height: int,
    unit: str | None = None,
    split: str = "train_pbr",
    sampler: str = "tabletop",
    objects_per_image: tuple[int, int] = (1, 4),
    seed: int = 0,
    backend: str = "auto",
    workers: int = 1,
    resume: bool = True,
    progress: bool = True,
    background_dir: str | os.PathLike | None = None,
    images_per_scene: int = 1000,
    depth_scale: float = 0.1,
    visib_delta: float = 0.015,
    image_format: str = "png",
    sampler_options: dict[str, Any] | None = None,
) -> SynthResult:
    """Render a synthetic dataset and write it in the BOP format (layout in the module docstring).

    Args:
        out_dir: the dataset folder (created).
        objects: a folder of meshes (``unit`` required; a BOP ``models/`` folder works, its
            ``models_info.json`` gives the symmetries) or a sequence of ``trimesh.Trimesh``
            (``metadata`` keys as in :mod:`torchvision_pose.render.meshes`; e.g.
            :func:`~torchvision_pose.render.demo_objects.demo_meshes`).
        num_images: images of the split (on resume: the total wanted, not the number to add).
        K: ``(3, 3)`` intrinsics in pixels (OpenCV pixel centres).
        width, height: image size in pixels.
        unit: the meshes' unit, ``"mm"``, ``"cm"`` or ``"m"`` (default ``"m"`` for in-memory
            meshes; required for a folder).
        split: the split folder name (BOP: ``train_pbr``).
        sampler: ``"tabletop"`` or ``"full"`` (:data:`~torchvision_pose.render.scenes.SAMPLERS`).
        objects_per_image: ``(lo, hi)``, inclusive range of instances per image.
        seed: the dataset seed; image ``n`` uses ``SeedSequence([seed, n])``.
        backend: ``"auto"``, ``"gl"`` or ``"raycast"`` (:func:`~torchvision_pose.render.backends.create_renderer`).
        workers: processes rendering in parallel (each with its own renderer), started from a
            clean fork server: like ``multiprocessing`` with spawn, the calling script is
            re-imported in them, so a script must guard its entry point with
            ``if __name__ == "__main__":`` (``tvpose synth`` does).
        resume: continue a previous run into ``out_dir`` with the same settings (an error if the
            settings differ); ``False`` regenerates every image.
        progress: show a ``tqdm`` progress bar.
        background_dir: a folder of images for backgrounds and table textures (default:
            procedural textures).
        images_per_scene: images per scene folder (BOP PBR: 1000).
        depth_scale: millimetres per unit of the depth PNGs (0.1: up to 6.5 m).
        visib_delta: BOP's visibility tolerance, metres.
        image_format: ``"png"`` (lossless) or ``"jpg"`` (quality 95, as BOP's PBR images; about
            10x faster to encode) for ``rgb/``.
        sampler_options: extra keyword arguments of the sampler (e.g. ``{"max_tilt_deg": 5}``).

    Returns:
        a :class:`SynthResult`.

    Raises:
        ValueError: bad settings, a missing or implausible mesh unit, an empty mesh folder, an
            ``out_dir`` holding a different dataset.
        PermissionError: ``out_dir`` cannot be written.
        FileExistsError: the split folder exists but was not written by this generator.

    Example:
        >>> from torchvision_pose.render import demo_meshes
        >>> K = [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]
        >>> res = generate_bop_dataset("/tmp/demo_bop", demo_meshes(), num_images=2, K=K,
        ...                            width=160, height=120, progress=False)  # doctest: +SKIP
        >>> sorted(p.name for p in res.root.iterdir())                         # doctest: +SKIP
        ['camera.json', 'models', 'train_pbr', 'tvpose_synth_train_pbr.json']
    """
    # ---- settings
    if isinstance(num_images, bool) or not isinstance(num_images, (int, np.integer)) or num_images < 0:
        raise ValueError(f"num_images must be an integer >= 0, instead got {num_images!r}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite (3, 3) matrix, instead got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, instead got {K.tolist()}")
    if K[0, 1] != 0:
        raise ValueError(f"K must have no skew (K[0, 1] = 0) for a BOP dataset: its camera.json has no field for "
                         f"it and the BOP toolkit's renderers ignore it, instead got K[0, 1] = {K[0, 1]}")
    try:
        # As the manifest stores them (JSON: tuples become lists, numpy numbers plain ones), so
        # that a resume with the same options compares equal.
        sampler_options = json.loads(json.dumps(dict(sampler_options or {}), default=_plain_number))
    except (TypeError, ValueError) as e:
        raise ValueError(f"sampler_options must be a mapping of option names to JSON values (numbers, strings, "
                         f"lists), instead got {sampler_options!r} ({e})") from None
    for name, v in (("width", width), ("height", height), ("images_per_scene", images_per_scene), ("workers", workers)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, instead got {v!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {sorted(SAMPLERS)}, instead got {sampler!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, instead got {backend!r}")
    try:
        lo, hi = (int(x) for x in objects_per_image)
    except (TypeError, ValueError):
        raise ValueError(f"objects_per_image must be (lo, hi), instead got {objects_per_image!r}") from None
    if not 1 <= lo <= hi:
        raise ValueError(f"objects_per_image must be (lo, hi) with 1 <= lo <= hi, instead got {objects_per_image!r}")
    if not split or os.sep in split or split.startswith(".") or (os.altsep and os.altsep in split):
        raise ValueError(f"split must be a plain folder name, instead got {split!r}")
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', instead got {image_format!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 (numpy's SeedSequence takes no other), instead got {seed!r}")
    if not is_real_number(visib_delta) or not 0 < visib_delta <= 0.1:
        raise ValueError(f"visib_delta must be in (0, 0.1] metres (BOP's tolerance of 15 mm is 0.015), "
                         f"instead got {visib_delta!r}")
    if not is_real_number(depth_scale) or not (0 < depth_scale and math.isfinite(depth_scale)):
        raise ValueError(f"depth_scale must be a finite number > 0 (millimetres per unit of the depth PNGs), "
                         f"instead got {depth_scale!r}")
    if depth_scale > 500 * visib_delta:
        raise ValueError(f"depth_scale must be at most {500 * visib_delta:g} (mm per unit: half of visib_delta, "
                         f"{1000 * visib_delta:g} mm): the visibility test reads depths quantized to depth_scale mm, "
                         f"instead got {depth_scale!r}")
    _check_sampler_options(sampler, sampler_options)
    # Fail now, with its clear message, rather than in a worker; the manifest records which images
    # the draws choose among (image n picks the i-th file of the sorted list).
    backgrounds_folder = None if background_dir is None else ImageFolder(background_dir)
    backgrounds = None if backgrounds_folder is None else _background_record(backgrounds_folder)

    meshes, unit = _resolve_meshes(objects, unit)
    object_set = _object_set(meshes, unit)  # also checks that the unit is plausible
    scene_objects = [SceneObject.from_mesh(m, rest_poses=sampler == "tabletop") for m in meshes]
    root = Path(out_dir)
    split_dir = root / split

    cfg = {
        "format": _FORMAT_VERSION,
        "split": split,
        "sampler": sampler,
        "sampler_options": sampler_options,
        "K": [float(x) for x in K.reshape(-1)],
        "width": int(width),
        "height": int(height),
        "objects_per_image": [lo, hi],
        "seed": int(seed),
        "images_per_scene": int(images_per_scene),
        "depth_scale": float(depth_scale),
        "visib_delta": float(visib_delta),
        "image_ext": f".{image_format}",
        "background_dir": None if background_dir is None else os.path.abspath(os.fspath(background_dir)),
        "backgrounds": backgrounds,
        "objects": [
            {"obj_id": int(m.metadata["obj_id"]), "name": m.metadata["name"], "digest": _mesh_digest(m)}
            for m in meshes
        ],
        # By obj_id: a texture, colours or (tabletop) rest rotations changed under the same geometry
        # would draw the images still to render otherwise than the finished ones.
        "appearance": {str(int(m.metadata["obj_id"])): _appearance_digest(m) for m in meshes},
        "rest_rotations": {str(int(m.metadata["obj_id"])): _rest_digest(m) for m in meshes}
        if sampler == "tabletop" else None,
    }
    # Image 0 as the renderer will draw it (the sampler's own checks of its options, a table too
    # small for the objects): a failure here would fail the render, after the files below are written.
    try:
        _draw_scene(cfg, scene_objects, K, backgrounds_folder, 0)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the {sampler!r} sampler cannot draw image 0 with these settings "
                         f"(sampler_options {sampler_options}): {e}") from e

    manifest_path = root / f"tvpose_synth_{split}.json"
    other_format = None  # the format of a split written by another version of the generator
    rendered_with: list[str] = []  # the resolved backends of the images a resumed split holds
    if manifest_path.exists():
        old = _read_json(manifest_path)
        rendered_with = list(old.get("rendered_with") or []) if resume else []
        if resume:
            other_format = old.get("format") if old.get("format") != cfg["format"] else None
            ignored = ("backend", "format", "rendered_with")
            ignored += tuple(k for k in _RECORDED_LATER if k not in old)
            diff = sorted(k for k in set(old) | set(cfg) if k not in ignored and old.get(k) != cfg.get(k))
            if "objects" in diff:  # other objects: their looks and rest rotations differ as a consequence
                diff = [k for k in diff if k not in ("appearance", "rest_rotations")]
            if diff:
                changes = ", ".join(_describe_change(k, old.get(k), cfg.get(k)) for k in diff)
                raise ValueError(
                    f"{root} holds a '{split}' split generated with other settings ({changes} differ); "
                    "use the same settings to resume, resume=False (tvpose synth --no-resume) to regenerate it, "
                    "or another out_dir"
                )
    elif split_dir.exists() and any(split_dir.iterdir()):
        raise FileExistsError(
            f"{split_dir} exists and was not written by tvpose synth (no {manifest_path.name}); choose another out_dir"
        )
    _check_other_splits(root, split, cfg)
    # Regenerating this split may replace models/ (the other splits were just checked to share its
    # objects); otherwise models/ must describe these objects already.
    replace_models = not resume and manifest_path.exists()
    models_info = _models_infos(meshes)  # checked here, written below
    if not replace_models:
        _check_models(root, models_info)
    if not resume:
        _check_writable(root)  # before removing anything
        # Every check passed: nothing was removed before. Whole scene folders go (a scene the new
        # split does not reach would be left without annotations; an image of another extension,
        # png before jpg, would be read with the new ones).
        for scene_dir in split_dir.glob("[0-9]*"):
            if scene_dir.is_dir():  # every check passed: a failure to remove must stop the run
                shutil.rmtree(scene_dir)
    done = _finished(split_dir)  # the images already rendered (none left after resume=False's clean-up)
    if resume:
        held = sum(len(ids) for ids in done.values())
        if held > num_images:
            raise ValueError(
                f"{root} holds {held} images in its '{split}' split, more than num_images={num_images}; resuming "
                f"would keep them all: ask for {held} (or more), regenerate with resume=False (tvpose synth "
                f"--no-resume), or use another out_dir"
            )
    todo = [n for n in range(num_images) if (n % images_per_scene) not in done.get(n // images_per_scene, set())]
    if other_format is not None:
        if todo:
            raise ValueError(
                f"{root} holds a '{split}' split written by another version of the generator (format "
                f"{other_format!r}, this one writes {cfg['format']}) and lacks {len(todo)} of the {num_images} "
                "images asked for, which would be drawn differently: regenerate it with resume=False (tvpose synth "
                "--no-resume; a training run's --synthetic-* data: another --data folder), or use another out_dir"
            )
        # Complete: nothing is drawn, so the split is reused as it is, and its manifest keeps its format.
        warnings.warn(f"{root}: reusing the complete '{split}' split written by format {other_format!r} of the "
                      f"generator (this one writes {cfg['format']}); its images stay as they were drawn then",
                      stacklevel=2)
        cfg["format"] = other_format
    unmerged = any((split_dir / f"{s:06d}" / _PARTS).is_dir() for s in done)
    recorded = all(p.is_file() for p in (manifest_path, root / "camera.json", root / "models" / "models_info.json"))
    if resume and not todo and not unmerged and recorded:
        # Complete, with the same settings: nothing is written (every rank of a training run checks
        # its data so; a dataset on a read-only mount is used as it is).
        return SynthResult(root=root, split_dir=split_dir, num_images=num_images, num_rendered=0,
                           num_skipped=num_images, backend=rendered_with[0] if len(rendered_with) == 1 else backend,
                           objects=object_set)
    if resume:
        _check_writable(root)  # (resume=False checked it before removing the old scenes)

    render_meshes = [RenderMesh.from_trimesh(m) for m in meshes]
    obj_ids = [int(m.metadata["obj_id"]) for m in meshes]

    _write_models(root, meshes, models_info, replace=replace_models)
    _write_json(root / "camera.json", {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(height), "width": int(width),
    })
    if rendered_with:
        cfg["rendered_with"] = rendered_with
    atomic_write_text(manifest_path, json.dumps(cfg, indent=1) + "\n")
    split_dir.mkdir(parents=True, exist_ok=True)

    skipped = num_images - len(todo)

    from tqdm.auto import tqdm

    writer_args = (cfg, render_meshes, scene_objects, obj_ids, str(split_dir), backend)
    touched: set[int] = set()
    backends_used: set[str] = set()
    bar = None

    def consume(rec: dict) -> None:
        backends_used.add(rec.pop("backend"))
        _save_record(split_dir, rec)
        touched.add(rec["scene_id"])
        bar.update(1)
        if (bar.n - skipped) % _FLUSH_EVERY == 0:
            _sync_files()
            for s in sorted(touched):
                _merge_scene(split_dir / f"{s:06d}")

    def progress_bar():
        return tqdm(total=num_images, initial=skipped, disable=not progress, desc="tvpose synth", unit="img")

    try:
        if todo and workers == 1:
            writer = _ImageWriter(*writer_args)
            bar = progress_bar()
            try:
                pending = None  # the previous image, whose files are still being encoded
                for n in todo:
                    current = writer.start(n)
                    if pending is not None:
                        consume(writer.finish(*pending))
                    pending = current
                if pending is not None:
                    consume(writer.finish(*pending))
            finally:
                writer.close()
        elif todo:
            with _mp_context().Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(writer_args,)) as pool:
                bar = progress_bar()
                for rec in pool.imap_unordered(_run_worker, todo, chunksize=1):
                    consume(rec)
    finally:
        if bar is not None:
            bar.close()
        if touched:
            _sync_files()
        for s in sorted(touched | set(done)):
            _merge_scene(split_dir / f"{s:06d}")
        # Recorded also when the render stops halfway (its images are kept for the resume), and
        # "unknown" for images found from a manifest that did not record its renderer.
        recorded = set(rendered_with) | backends_used | ({"unknown"} if skipped and not rendered_with else set())
        if recorded - set(rendered_with):
            cfg["rendered_with"] = sorted(recorded)
            atomic_write_text(manifest_path, json.dumps(cfg, indent=1) + "\n")

    if len(backends_used) > 1:  # "auto" resolved differently in different workers
        warnings.warn(
            f"workers rendered with different backends: {sorted(backends_used)}", RuntimeWarning, stacklevel=2
        )
    elif backends_used and skipped and rendered_with and set(rendered_with) != backends_used:
        # "auto" resolved otherwise than for the images found (no GL context here, say): the two
        # agree to about 99 % of the mask pixels and 1 mm of depth, not exactly.
        warnings.warn(
            f"{root}: the '{split}' split's {skipped} earlier images were rendered with {', '.join(rendered_with)}, "
            f"the {len(todo)} new ones with {sorted(backends_used)[0]}: masks and depth may differ by a pixel at "
            f"object edges between them (pass backend= to choose one)", RuntimeWarning, stacklevel=2
        )
    backend_name = sorted(backends_used)[0] if backends_used else backend
    return SynthResult(
        root=root, split_dir=split_dir, num_images=num_images, num_rendered=len(todo), num_skipped=skipped,
        backend=backend_name, objects=object_set,
    )
