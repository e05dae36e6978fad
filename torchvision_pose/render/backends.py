"""Renderer backends: what they take, what they return, and how one is chosen.

Two backends render a :class:`~torchvision_pose.render.scenes.Scene` into the same outputs:

* ``"gl"`` (:class:`~torchvision_pose.render.gl.GLRenderer`): OpenGL 3.3 through ``moderngl`` on
  a headless EGL context (a GPU driver, or Mesa's llvmpipe on CPU);
* ``"raycast"`` (:class:`~torchvision_pose.render.raycast.RaycastRenderer`): Embree ray casting
  through ``embreex``, pip-only, slower.

Both sample each pixel at its centre in the OpenCV convention (``docs/conventions.md``): pixel
``(i, j)`` (column, row) sees the ray through ``K^-1 [i, j, 1]^T``. The GL backend gets there with
a projection matrix built from ``K`` (:func:`projection_from_K`), the ray caster by casting those
rays, so masks agree but for pixels whose centre lies on a silhouette's edge (the tests ask for at
least 99 % of the pixels) and depths within a millimetre (GL's depth buffer is quantized; GL also
clips at ``NEAR_M`` and ``FAR_M``, the ray caster does not). Both shade with the same
two-sided Blinn-Phong model (:func:`shade`), so colours agree closely too (texture filtering
differs: GL uses mipmaps).

Outputs (:class:`RenderOutput`): ``rgb`` ``(H, W, 3)`` ``uint8`` RGB, ``depth_m`` ``(H, W)``
``float32`` metric depth (the camera-frame ``z``, ``0`` where nothing is hit), ``instance``
``(H, W)`` ``int32`` (``k + 1`` where the front-most surface is the scene's ``k``-th object, ``0``
for the table or the background), and optionally one :class:`Silhouette` per object: its depth
rendered alone, unoccluded, on a window that also covers the parts outside the image (clipped, as
BOP does, to a canvas three times the image size).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from torchvision_pose.render.scenes import Scene, _check_K

__all__ = [
    "RenderMesh",
    "RenderOutput",
    "Silhouette",
    "Renderer",
    "create_renderer",
    "projection_from_K",
    "silhouette_window",
    "shade",
    "BACKENDS",
]

BACKENDS = ("auto", "gl", "raycast")

# Per-corner normals: a corner keeps the smooth vertex normal unless it deviates from its face's
# normal by more than this, so that boxes stay crisp and cylinders smooth whatever the file holds.
_CREASE_DEG = 40.0

# GL clip planes (metres). Scenes keep objects beyond 5 cm; far covers a 6.5 m table corner.
NEAR_M = 0.01
FAR_M = 100.0


@dataclass
class RenderMesh:
    """A mesh as the renderers draw it: a triangle soup with per-corner attributes, metres.

    Attributes:
        positions: ``(F, 3, 3)`` float32 corner positions, model frame.
        normals: ``(F, 3, 3)`` float32 unit shading normals.
        colors: ``(F, 3, 3)`` float32 RGB albedo in ``[0, 1]``.
        uvs: ``(F, 3, 2)`` float32 texture coordinates (``v = 0`` at the image's bottom row).
        texture: ``(h, w, 3)`` ``uint8`` RGB or ``None``; the albedo is ``colors * texture(uv)``.
        bounds: ``(2, 3)`` axis-aligned bounds.
    """

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    uvs: np.ndarray
    texture: np.ndarray | None
    bounds: np.ndarray

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh) -> RenderMesh:
        """Convert a mesh in metres: vertex, face or texture colours (grey when it has none).

        Example:
            >>> rm = RenderMesh.from_trimesh(trimesh.creation.box((0.1, 0.1, 0.1)))
            >>> rm.positions.shape, rm.texture is None
            ((12, 3, 3), True)
        """
        faces = np.asarray(mesh.faces, dtype=np.int64)
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        F = len(faces)
        fn = np.asarray(mesh.face_normals, dtype=np.float64)
        vn = np.asarray(mesh.vertex_normals, dtype=np.float64)[faces]
        smooth = (vn * fn[:, None]).sum(-1) > math.cos(math.radians(_CREASE_DEG))
        normals = np.where(smooth[..., None], vn, fn[:, None])
        colors = np.full((F, 3, 3), 0.7, dtype=np.float32)
        uvs = np.zeros((F, 3, 2), dtype=np.float32)
        texture = None
        visual = mesh.visual
        kind = getattr(visual, "kind", None)
        if kind == "vertex":
            colors = np.asarray(visual.vertex_colors, dtype=np.float32)[faces, :3] / 255.0
        elif kind == "face":
            colors = np.repeat(np.asarray(visual.face_colors, dtype=np.float32)[:, None, :3] / 255.0, 3, axis=1)
        elif kind == "texture":
            image = _mesh_texture(mesh)
            if image is not None:
                texture = image
                uvs = np.asarray(visual.uv, dtype=np.float32)[faces]
                colors = np.ones((F, 3, 3), dtype=np.float32)
        return cls(
            positions=verts[faces].astype(np.float32),
            normals=normals.astype(np.float32),
            colors=np.ascontiguousarray(colors, dtype=np.float32),
            uvs=np.ascontiguousarray(uvs, dtype=np.float32),
            texture=texture,
            bounds=np.stack([verts.min(0), verts.max(0)]),
        )


def _mesh_texture(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """A textured mesh's ``(H, W, 3)`` ``uint8`` RGB image, or ``None`` when the mesh has none or
    cannot use it (no texture coordinates, or not one per vertex: it is then rendered and written
    without texture, with a warning)."""
    visual = mesh.visual
    if getattr(visual, "kind", None) != "texture":
        return None
    image = _material_image(visual.material)
    if image is None:
        return None
    n_uv = 0 if visual.uv is None else len(visual.uv)
    if n_uv != len(mesh.vertices):
        warnings.warn(f"mesh {mesh.metadata.get('name', '')!r} has a texture image but {n_uv} texture coordinates "
                      f"for its {len(mesh.vertices)} vertices: it is used without its texture", RuntimeWarning,
                      stacklevel=3)
        return None
    return image


def _material_image(material) -> np.ndarray | None:
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


@dataclass
class Silhouette:
    """One object rendered alone: its depth on a window of the (extended) image plane.

    Attributes:
        x0, y0: image pixel coordinates of ``depth_m[0, 0]`` (may be negative).
        depth_m: ``(h, w)`` float32 camera-frame depth of the object alone, ``0`` where it is not.
    """

    x0: int
    y0: int
    depth_m: np.ndarray

    def in_image(self, width: int, height: int) -> np.ndarray:
        """The part inside the image, as a ``(height, width)`` float32 depth map."""
        out = np.zeros((height, width), np.float32)
        h, w = self.depth_m.shape
        xa, ya = max(self.x0, 0), max(self.y0, 0)
        xb, yb = min(self.x0 + w, width), min(self.y0 + h, height)
        if xa < xb and ya < yb:
            out[ya:yb, xa:xb] = self.depth_m[ya - self.y0:yb - self.y0, xa - self.x0:xb - self.x0]
        return out


@dataclass
class RenderOutput:
    """What a renderer returns for one scene (see the module docstring for the conventions)."""

    rgb: np.ndarray
    depth_m: np.ndarray
    instance: np.ndarray
    silhouettes: list[Silhouette] | None = None


def projection_from_K(K: np.ndarray, width: int, height: int, near: float = NEAR_M, far: float = FAR_M) -> np.ndarray:
    """The OpenGL projection matrix that reproduces the OpenCV camera ``K`` pixel for pixel.

    It maps camera-frame points (OpenCV frame, ``z`` forward, no flip to GL's ``-z``) to clip
    space such that the pixel centre ``(u, v) = (i, j)`` of OpenCV lands on the window pixel
    centre ``(i + 0.5, j + 0.5)`` of GL, with image row ``j`` on framebuffer row ``j`` (so the
    read-back array needs no vertical flip; triangle winding is mirrored, which does not matter
    as nothing is culled). With ``u = fx x/z + s y/z + cx`` and ``v = fy y/z + cy``::

        x_ndc = (2 (u + 0.5)) / W - 1        y_ndc = (2 (v + 0.5)) / H - 1

    and ``z_ndc`` the usual perspective depth in ``[-1, 1]`` for ``z`` in ``[near, far]``.

    Args:
        K: ``(3, 3)`` intrinsics; width, height: framebuffer size in pixels.

    Returns:
        ``(4, 4)`` float64 row-major matrix ``P`` with ``clip = P @ [x, y, z, 1]``.

    Example:
        >>> K = np.array([[100.0, 0, 20.0], [0, 100.0, 10.0], [0, 0, 1]])
        >>> clip = projection_from_K(K, 40, 30) @ np.array([0.0, 0.0, 2.0, 1.0])
        >>> ndc = clip[:2] / clip[3]
        >>> ((ndc + 1) / 2 * [40, 30] - 0.5).tolist()   # the principal point (cx, cy)
        [20.0, 10.0]
    """
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    W, H = float(width), float(height)
    return np.array([
        [2 * fx / W, 2 * s / W, (2 * cx + 1) / W - 1, 0.0],
        [0.0, 2 * fy / H, (2 * cy + 1) / H - 1, 0.0],
        [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, 1.0, 0.0],
    ])


def silhouette_window(
    K: np.ndarray, width: int, height: int, R_m2c: np.ndarray, t_m2c: np.ndarray, bounds: np.ndarray, *, extended: bool
) -> tuple[int, int, int, int]:
    """The pixel window ``(x0, y0, x1, y1)`` (``x1``, ``y1`` exclusive) that an object can cover.

    From the projection of its 3D bounding box, one pixel wider each side. ``extended`` keeps
    parts outside the image up to BOP's canvas of three times the image size (``[-W, 2W) x
    [-H, 2H)``); otherwise the window is clipped to the image. An empty window has ``x0 >= x1``.
    """
    lo, hi = -width if extended else 0, 2 * width if extended else width
    vlo, vhi = -height if extended else 0, 2 * height if extended else height
    corners = np.array([[bounds[(i >> 2) & 1, 0], bounds[(i >> 1) & 1, 1], bounds[i & 1, 2]] for i in range(8)])
    X = corners @ R_m2c.T + t_m2c
    if (X[:, 2] <= NEAR_M).any():
        return lo, vlo, hi, vhi
    uv = X[:, :2] / X[:, 2:3]
    uv = uv @ K[:2, :2].T + K[:2, 2]
    x0 = max(lo, math.floor(uv[:, 0].min()) - 1)
    y0 = max(vlo, math.floor(uv[:, 1].min()) - 1)
    x1 = min(hi, math.ceil(uv[:, 0].max()) + 2)
    y1 = min(vhi, math.ceil(uv[:, 1].max()) + 2)
    return x0, y0, max(x0, x1), max(y0, y1)


def shade(
    albedo: np.ndarray, normal_c: np.ndarray, point_c: np.ndarray, light
) -> np.ndarray:
    """Two-sided Blinn-Phong shading, the same formula as the GL fragment shader.

    Args:
        albedo: ``(P, 3)`` RGB in ``[0, 1]``.
        normal_c: ``(P, 3)`` shading normals, camera frame (need not be unit or outward).
        point_c: ``(P, 3)`` surface points, camera frame, metres.
        light: a :class:`~torchvision_pose.render.scenes.Light`.

    Returns:
        ``(P, 3)`` float32 RGB, not clipped.
    """
    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.maximum(np.sqrt(np.einsum("pi,pi->p", x, x)), 1e-12)[:, None]

    n = unit(np.asarray(normal_c, np.float32))
    view = unit(-np.asarray(point_c, np.float32))
    n *= np.where(np.einsum("pi,pi->p", n, view) < 0, -1.0, 1.0).astype(np.float32)[:, None]
    L = np.asarray(light.direction_c, dtype=np.float32)
    diff = np.maximum(n[:, 0] * L[0] + n[:, 1] * L[1] + n[:, 2] * L[2], 0.0)  # no BLAS for 3-vectors
    h = unit(L[None] + view)
    spec = np.float32(light.specular) * np.maximum(np.einsum("pi,pi->p", n, h), 0.0) ** np.float32(light.shininess)
    color = np.asarray(light.color, dtype=np.float32)
    lit = (np.float32(light.ambient) + np.float32(1 - light.ambient) * diff)[:, None]
    return (np.asarray(albedo, np.float32) * lit + spec[:, None]) * color


class Renderer:
    """Base class of the backends: holds the meshes, renders scenes.

    Args:
        meshes: the objects, ``scene.object_indices`` index into this list (``RenderMesh`` or
            ``trimesh.Trimesh`` in metres).
    """

    name = "base"

    def __init__(self, meshes: Sequence[RenderMesh | trimesh.Trimesh]) -> None:
        self.meshes = [m if isinstance(m, RenderMesh) else RenderMesh.from_trimesh(m) for m in meshes]
        if not self.meshes:
            raise ValueError("meshes must hold at least one mesh, instead got none")

    def render(self, scene: Scene, *, silhouettes: bool = False) -> RenderOutput:
        """Render ``scene``; with ``silhouettes`` also each object alone (for BOP masks)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the backend's resources."""

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_scene(self, scene: Scene) -> None:
        # The backends read K differently (GL only fx, s, cx, fy, cy; the ray caster inverts all of
        # it) and zip the per-object arrays: a K or arrays that disagree would draw two images.
        _check_K(scene.K, "scene.K")
        n = len(scene.object_indices)
        for name, value, shape in (("R_m2c", scene.R_m2c, (n, 3, 3)), ("t_m2c", scene.t_m2c, (n, 3)),
                                   ("background", scene.background, (scene.height, scene.width, 3))):
            if np.shape(value) != shape:
                raise ValueError(f"scene.{name} must have shape {shape} ({n} objects, an image of {scene.width}x"
                                 f"{scene.height}), instead got {np.shape(value)}")
        bad = [int(i) for i in scene.object_indices if not 0 <= int(i) < len(self.meshes)]
        if bad:
            raise ValueError(f"scene.object_indices must be in [0, {len(self.meshes)}), instead got {bad}")


def create_renderer(meshes: Sequence[RenderMesh | trimesh.Trimesh], backend: str = "auto") -> Renderer:
    """Create a renderer for ``meshes``.

    Args:
        meshes: the objects (``RenderMesh`` or ``trimesh.Trimesh`` in metres).
        backend: ``"gl"`` (OpenGL on headless EGL; raises if unavailable), ``"raycast"``
            (Embree), or ``"auto"``: GL if an EGL context can be created, otherwise the ray
            caster with a ``RuntimeWarning`` saying why.

    Example:
        >>> import trimesh
        >>> r = create_renderer([trimesh.creation.box((0.1, 0.1, 0.1))], backend="raycast")
        >>> r.name
        'raycast'
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, instead got {backend!r}")
    # Converted (and checked) once, outside the fallback below: an error in the meshes is not the
    # GL context's.
    meshes = [m if isinstance(m, RenderMesh) else RenderMesh.from_trimesh(m) for m in meshes]
    if not meshes:
        raise ValueError("meshes must hold at least one mesh, instead got none")
    if backend in ("gl", "auto"):
        try:
            from torchvision_pose.render.gl import GLRenderer

            return GLRenderer(meshes)
        except Exception as e:  # no moderngl, no EGL, no GL 3.3: all mean "use the fallback"
            if backend == "gl":
                raise RuntimeError(
                    f"backend='gl' needs moderngl and a headless EGL OpenGL 3.3 context, which failed: {e}. "
                    "Install moderngl and an EGL driver (e.g. Mesa's libegl1), or use backend='raycast'"
                ) from e
            warnings.warn(
                f"OpenGL rendering is unavailable ({type(e).__name__}: {e}); falling back to the "
                "Embree ray caster (backend='raycast'), which is slower",
                RuntimeWarning,
                stacklevel=2,
            )
    from torchvision_pose.render.raycast import RaycastRenderer

    return RaycastRenderer(meshes)
