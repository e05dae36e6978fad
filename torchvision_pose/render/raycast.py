"""The ray-casting backend (Embree through ``embreex``): pip-only, no OpenGL needed.

Each mesh gets one Embree scene in its model frame, built once. For a scene, the rays of the
pixels an object can cover (:func:`~torchvision_pose.render.backends.silhouette_window`) are
moved into its model frame (``o = -R^T t``, ``d = R^T K^-1 [i, j, 1]^T``): rigid motions keep the
ray parameter, and with ``d_z = 1`` in the camera frame that parameter *is* the camera-frame
depth. The object's own hits are its silhouette; a z-buffer over objects and the table (a
closed-form ray-plane intersection) gives the visible surface, which is shaded with
:func:`~torchvision_pose.render.backends.shade`.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import trimesh

from torchvision_pose.render.backends import (
    Renderer,
    RenderMesh,
    RenderOutput,
    Silhouette,
    shade,
    silhouette_window,
)
from torchvision_pose.render.scenes import Scene

__all__ = ["RaycastRenderer"]


def _mul(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X @ M`` for ``X`` ``(P, 3)`` and a small ``M`` ``(3, k)``, written out: BLAS would split
    a 3-wide product over threads, which costs more than it saves (and much more on a busy
    machine)."""
    return X[:, 0:1] * M[0] + X[:, 1:2] * M[1] + X[:, 2:3] * M[2]


def _pixel_rays(Kinv: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """``(P, 3)`` rays ``K^-1 [i, j, 1]`` (``z = 1``) of the pixels of a window, row-major."""
    jj, ii = np.mgrid[y0:y1, x0:x1]
    pix = np.stack([ii, jj, np.ones_like(ii)], -1).reshape(-1, 3).astype(np.float64)
    return _mul(pix, Kinv.T).astype(np.float32)


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, repeating texture look-up; ``v = 0`` is the bottom row (the GL convention).

    ``texture`` ``(h, w, 3)`` uint8, ``uv`` ``(P, 2)``; returns ``(P, 3)`` float32 in ``[0, 1]``.
    """
    h, w = texture.shape[:2]
    P = len(uv)
    if P == 0:
        return np.zeros((0, 3), np.float32)
    # cv2.remap wants 2D maps of bounded width: lay the P look-ups out in rows of 1024.
    cols = min(P, 1024)
    rows = -(-P // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    # Wrapped to one copy first (in float64): far repeats (a table's tiled texture) would lose
    # float32 precision in the pixel coordinate, which GL's repeat does not.
    uv = np.asarray(uv, dtype=np.float64)
    uv = uv - np.floor(uv)
    mx[:P] = uv[:, 0] * w - 0.5
    my[:P] = (1.0 - uv[:, 1]) * h - 0.5
    out = cv2.remap(texture, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:P].astype(np.float32) / 255.0


class RaycastRenderer(Renderer):
    """Render scenes by casting one ray through each pixel centre (Embree, CPU).

    Args:
        meshes: the objects (``RenderMesh`` or ``trimesh.Trimesh`` in metres).

    Example:
        >>> import trimesh
        >>> from torchvision_pose.render.scenes import SceneObject, sample_full_scene
        >>> box = trimesh.creation.box((0.1, 0.1, 0.1))
        >>> K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
        >>> objects = [SceneObject.from_mesh(box)]
        >>> scene = sample_full_scene(np.random.default_rng(0), objects, K, 160, 120, num_objects=1)
        >>> out = RaycastRenderer([box]).render(scene)
        >>> out.rgb.shape, bool((out.instance == 1).any())
        ((120, 160, 3), True)
    """

    name = "raycast"

    def __init__(self, meshes: Sequence[RenderMesh | trimesh.Trimesh]) -> None:
        super().__init__(meshes)
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scenes = []
        for m in self.meshes:
            s = rtcore_scene.EmbreeScene(robust=True)  # watertight: no rays through shared edges
            F = len(m.positions)
            TriangleMesh(
                scene=s,
                vertices=np.ascontiguousarray(m.positions.reshape(-1, 3), dtype=np.float32),
                indices=np.arange(3 * F, dtype=np.int32).reshape(F, 3),
            )
            self._scenes.append(s)
        self._rays_key = None
        self._rays = None

    def _cast(self, k: int, R: np.ndarray, t: np.ndarray, dirs_c: np.ndarray) -> tuple[np.ndarray, ...]:
        d_m = _mul(dirs_c, R).astype(np.float32)  # R^T d for each row
        o_m = np.broadcast_to((-R.T @ t).astype(np.float32), d_m.shape).copy()
        res = self._scenes[k].run(o_m, np.ascontiguousarray(d_m), output=1)
        return res["tfar"], res["primID"], res["u"], res["v"]

    def render(self, scene: Scene, *, silhouettes: bool = False) -> RenderOutput:
        self._check_scene(scene)
        W, H, K = scene.width, scene.height, np.asarray(scene.K, np.float64)
        Kinv = np.linalg.inv(K)
        depth = np.zeros((H, W), np.float32)
        inst = np.zeros((H, W), np.int32)
        prim = np.full((H, W), -1, np.int64)
        bu = np.zeros((H, W), np.float32)
        bv = np.zeros((H, W), np.float32)
        plane_hit = np.zeros((H, W), bool)
        rgb = np.asarray(scene.background, np.float32) * np.float32(1 / 255)

        key = (K.tobytes(), W, H)
        if self._rays_key != key:
            self._rays_key, self._rays = key, _pixel_rays(Kinv, 0, 0, W, H)
        dirs_img = self._rays

        plane = scene.plane
        if plane is not None:
            # closed form: n . (t d - p0) = 0, with the plane-frame (x, y) for bounds and texture
            n = plane.R_p2c[:, 2]
            denom = _mul(dirs_img, n[:, None].astype(np.float32))[:, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = np.float32(plane.t_p2c @ n) / denom
            ok = np.isfinite(tp) & (tp > 0)
            tp = np.where(ok, tp, 0).astype(np.float32)
            # x_p = R^T (t d - p0) = t (R^T d) - R^T p0, only the first two rows
            Rt = plane.R_p2c[:, :2].astype(np.float32)
            plane_xy = tp[:, None] * _mul(dirs_img, Rt) - (plane.t_p2c @ plane.R_p2c[:, :2]).astype(np.float32)
            ok &= (np.abs(plane_xy[:, 0]) <= plane.half_size) & (np.abs(plane_xy[:, 1]) <= plane.half_size)
            plane_hit = ok.reshape(H, W)
            depth[plane_hit] = tp.reshape(H, W)[plane_hit]

        sils: list[Silhouette] = []
        for k, (mi, R, t) in enumerate(zip(scene.object_indices, scene.R_m2c, scene.t_m2c)):
            mi = int(mi)
            x0, y0, x1, y1 = silhouette_window(K, W, H, R, t, self.meshes[mi].bounds, extended=silhouettes)
            sd = np.zeros((max(0, y1 - y0), max(0, x1 - x0)), np.float32)
            if sd.size:
                wj, wi = np.mgrid[y0:y1, x0:x1]
                dirs = _pixel_rays(Kinv, x0, y0, x1, y1)
                tfar, pid, u, v = self._cast(mi, R, t, dirs)
                hit = pid >= 0
                sd.reshape(-1)[hit] = tfar[hit]
                # z-buffer the in-image part
                wi, wj = wi.reshape(-1), wj.reshape(-1)
                inside = hit & (wi >= 0) & (wi < W) & (wj >= 0) & (wj < H)
                pi, pj = wi[inside], wj[inside]
                z = tfar[inside]
                cur = depth[pj, pi]
                front = (cur == 0) | (z < cur)
                pi, pj = pi[front], pj[front]
                depth[pj, pi] = z[front]
                inst[pj, pi] = k + 1
                prim[pj, pi] = pid[inside][front]
                bu[pj, pi] = u[inside][front]
                bv[pj, pi] = v[inside][front]
                plane_hit[pj, pi] = False
            sils.append(Silhouette(x0, y0, sd))

        # shading
        dirs_hw = dirs_img.reshape(H, W, 3)
        if plane is not None and plane_hit.any():
            X = dirs_hw[plane_hit] * depth[plane_hit][:, None]
            albedo = _sample_texture(plane.texture, plane_xy.reshape(H, W, 2)[plane_hit] / plane.texture_size)
            nrm = np.broadcast_to(plane.R_p2c[:, 2], X.shape)
            rgb[plane_hit] = shade(albedo, nrm, X, scene.light)
        for k, (mi, R) in enumerate(zip(scene.object_indices, scene.R_m2c)):
            sel = inst == k + 1
            if not sel.any():
                continue
            m = self.meshes[int(mi)]
            f = prim[sel]
            w1, w2 = bu[sel][:, None], bv[sel][:, None]
            w0 = 1.0 - w1 - w2

            def interp(a):
                return a[f, 0] * w0 + a[f, 1] * w1 + a[f, 2] * w2

            albedo = interp(m.colors)
            if m.texture is not None:
                albedo = albedo * _sample_texture(m.texture, interp(m.uvs))
            X = dirs_hw[sel] * depth[sel][:, None]
            rgb[sel] = shade(albedo, _mul(interp(m.normals), R.T.astype(np.float32)), X, scene.light)

        out = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return RenderOutput(rgb=out, depth_m=depth, instance=inst, silhouettes=sils if silhouettes else None)
