"""Built-in demo objects: small, textured, procedurally generated meshes.

Six objects, generated in code (no downloads, deterministic), each 10-20 cm across, with a flat
bottom to rest on a table. Each is a low-poly mesh (8 to 280 triangles: every face is exact, so
subdividing would not change the shape) with a texture atlas baked at 1 mm per texel from
colour patterns defined on the 3D surface (stripes, checkers, spots, windows, a logo):

============  ===========================================================  =============
name          shape                                                        symmetry
============  ===========================================================  =============
``bracket``   L-shaped block with unequal arms                             none
``house``     box with a gable roof and an off-centre chimney              none
``mug``       cylinder with a handle set above mid-height, a printed logo  none
``stairs``    three steps                                                  none
``cheese``    triangular wedge with holes painted on                       none
``can``       plain cylinder with horizontal bands                         continuous, z
============  ===========================================================  =============

Model frames follow BOP habits: metres here (the BOP writer converts to millimetres), the origin
at the centre of the axis-aligned bounding box, ``+z`` up, the rest face (the bottom) at
``z = -size_z / 2`` with outward normal ``-z``.

Each mesh carries in ``mesh.metadata``:

* ``"name"``: the name above;
* ``"symmetries_continuous"``: BOP-style ``[{"axis": [x, y, z], "offset": [x, y, z]}]`` in the
  mesh's unit (metres), empty for asymmetric objects;
* ``"symmetries_discrete"``: ``[]`` (BOP-style flattened ``4 x 4`` matrices);
* ``"rest_rotations"``: ``(S, 3, 3)`` rotations from the model frame to a frame whose ``-z`` is
  the table's downward normal (here only the identity: stand on the bottom).

These keys are what :func:`torchvision_pose.render.synth.generate_bop_dataset` and
:mod:`torchvision_pose.render.scenes` read from any mesh.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import trimesh

from torchvision_pose.render.meshes import mesh_diameter, symmetry_transforms

__all__ = ["demo_meshes", "demo_objects", "DEMO_OBJECT_NAMES"]

DEMO_OBJECT_NAMES: tuple[str, ...] = ("bracket", "house", "mug", "stairs", "cheese", "can")

# Texture resolution (metres per texel) of the baked atlas: 1 mm keeps the patterns crisp at
# 640x480 down to ~0.2 m, for ~60k texels per object.
_TEXEL = 0.001
_PAD = 2  # texels around each patch, filled by the colour function (no bleeding seams)
_ATLAS_WIDTH = 512

ColorFn = Callable[[np.ndarray], np.ndarray]


def _rgb(*c: float) -> np.ndarray:
    return np.asarray(c, dtype=np.float64) / 255.0


def _solid(color: np.ndarray) -> ColorFn:
    def fn(p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(color, p.shape).copy()

    return fn


class _Patch:
    """One part of a mesh with its own texture patch: ``uv_m`` are the vertices' coordinates (in
    metres) in the patch, ``point(a, b)`` maps patch coordinates back to 3D for baking."""

    def __init__(self, vertices, faces, normals, uv_m, point, color):
        self.vertices, self.faces, self.normals = vertices, faces, normals
        self.uv_m, self.point, self.color = uv_m, point, color
        size = uv_m.max(0)
        self.w = int(math.ceil(size[0] / _TEXEL)) + 2 * _PAD
        self.h = int(math.ceil(size[1] / _TEXEL)) + 2 * _PAD
        self.x0 = self.y0 = 0

    def bake(self) -> np.ndarray:
        a = (np.arange(self.w) + 0.5 - _PAD) * _TEXEL
        b = (np.arange(self.h) + 0.5 - _PAD) * _TEXEL
        A, B = np.meshgrid(a, b)
        pts = self.point(A.reshape(-1), B.reshape(-1))
        return np.clip(self.color(pts), 0, 1).reshape(self.h, self.w, 3)


class _Builder:
    """Accumulates low-poly parts, each with a texture patch baked from a colour function of the
    3D position; the patches are packed into one atlas per object. Parts never share vertices,
    so flat faces keep their face normal and creases stay sharp."""

    def __init__(self) -> None:
        self.patches: list[_Patch] = []

    def polygon(self, points: Sequence[Sequence[float]], color: ColorFn, outward: Sequence[float]) -> None:
        """A convex planar polygon; its normal is oriented away from the point ``outward``."""
        p = np.asarray(points, float)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n = n / np.linalg.norm(n)
        if n @ (p.mean(0) - np.asarray(outward, float)) < 0:
            p, n = p[::-1].copy(), -n
        u = (p[1] - p[0]) / np.linalg.norm(p[1] - p[0])
        v = np.cross(n, u)
        ab = np.stack([(p - p[0]) @ u, (p - p[0]) @ v], -1)
        lo = ab.min(0)
        origin = p[0] + lo[0] * u + lo[1] * v
        faces = np.array([[0, i, i + 1] for i in range(1, len(p) - 1)])

        def point(a, b, origin=origin, u=u, v=v):
            return origin + a[:, None] * u + b[:, None] * v

        self.patches.append(_Patch(p, faces, np.broadcast_to(n, p.shape).copy(), ab - lo, point, color))

    def box(self, lo: Sequence[float], hi: Sequence[float], color: ColorFn, skip: Sequence[str] = ()) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c = (lo + hi) / 2
        for axis in range(3):
            b, d = (axis + 1) % 3, (axis + 2) % 3
            for side, name in ((lo, "-"), (hi, "+")):
                if name + "xyz"[axis] in skip:
                    continue
                quad = []
                for u, v in ((0, 0), (1, 0), (1, 1), (0, 1)):
                    q = np.empty(3)
                    q[axis] = side[axis]
                    q[b] = (lo, hi)[u][b]
                    q[d] = (lo, hi)[v][d]
                    quad.append(q)
                self.polygon(quad, color, c)

    def prism_x(self, profile_yz: Sequence[Sequence[float]], x0: float, x1: float, color: ColorFn) -> None:
        """A convex polygon of the yz-plane extruded along x."""
        prof = np.asarray(profile_yz, float)
        c = np.array([(x0 + x1) / 2, *prof.mean(0)])
        for x in (x0, x1):
            self.polygon([[x, y, z] for y, z in prof], color, c)
        for i in range(len(prof)):
            (y0, z0), (y1, z1) = prof[i], prof[(i + 1) % len(prof)]
            self.polygon([[x0, y0, z0], [x1, y0, z0], [x1, y1, z1], [x0, y1, z1]], color, c)

    def prism_y(self, profile_xz: Sequence[Sequence[float]], y0: float, y1: float, color: ColorFn) -> None:
        """A convex polygon of the xz-plane extruded along y."""
        prof = np.asarray(profile_xz, float)
        c = np.array([prof[:, 0].mean(), (y0 + y1) / 2, prof[:, 1].mean()])
        for y in (y0, y1):
            self.polygon([[x, y, z] for x, z in prof], color, c)
        for i in range(len(prof)):
            (xa, za), (xb, zb) = prof[i], prof[(i + 1) % len(prof)]
            self.polygon([[xa, y0, za], [xb, y0, zb], [xb, y1, zb], [xa, y1, za]], color, c)

    def cylinder(self, radius: float, z0: float, z1: float, side: ColorFn, bottom: ColorFn, top: ColorFn,
                 segments: int = 64) -> None:
        """A closed cylinder about the z axis; the side is unwrapped (arc length, height)."""
        a = 2 * math.pi * np.arange(segments + 1) / segments  # the seam column is duplicated for uv
        ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
        v = np.concatenate([np.c_[ring, np.full(segments + 1, z0)], np.c_[ring, np.full(segments + 1, z1)]])
        k = np.arange(segments)
        top_row = k + segments + 1
        faces = np.concatenate([np.stack([k, k + 1, top_row + 1], -1), np.stack([k, top_row + 1, top_row], -1)])
        normals = np.c_[np.cos(np.r_[a, a]), np.sin(np.r_[a, a]), np.zeros(2 * (segments + 1))]
        uv = np.stack([np.r_[a, a] * radius, v[:, 2] - z0], -1)

        def point(s, h):
            ang = s / radius
            return np.stack([radius * np.cos(ang), radius * np.sin(ang), z0 + h], -1)

        self.patches.append(_Patch(v, faces, normals, uv, point, side))
        for zc, color, out in ((z0, bottom, z0 + 1), (z1, top, z1 - 1)):
            self.polygon(np.c_[ring[:-1], np.full(segments, zc)], color, [0.0, 0.0, out])

    def _atlas(self) -> np.ndarray:
        # shelf packing, tallest patches first
        order = sorted(range(len(self.patches)), key=lambda i: -self.patches[i].h)
        x = y = shelf = 0
        for i in order:
            pt = self.patches[i]
            if pt.w > _ATLAS_WIDTH:
                raise ValueError(f"a demo part of {pt.w} texels exceeds the atlas width {_ATLAS_WIDTH}")
            if x + pt.w > _ATLAS_WIDTH:
                x, y, shelf = 0, y + shelf, 0
            pt.x0, pt.y0 = x, y
            x += pt.w
            shelf = max(shelf, pt.h)
        height = y + shelf
        atlas = np.zeros((height, _ATLAS_WIDTH, 3))
        for pt in self.patches:
            atlas[pt.y0:pt.y0 + pt.h, pt.x0:pt.x0 + pt.w] = pt.bake()
        return atlas

    def mesh(self, name: str, symmetries_continuous: list[dict] | None = None) -> trimesh.Trimesh:
        from PIL import Image

        atlas = self._atlas()
        H, W = atlas.shape[:2]
        verts, faces, normals, uvs = [], [], [], []
        count = 0
        for pt in self.patches:
            verts.append(pt.vertices)
            faces.append(pt.faces + count)
            normals.append(pt.normals)
            col = pt.x0 + _PAD + pt.uv_m[:, 0] / _TEXEL
            row = pt.y0 + _PAD + pt.uv_m[:, 1] / _TEXEL
            uvs.append(np.stack([col / W, 1.0 - row / H], -1))  # v = 0 is the image's bottom row
            count += len(pt.vertices)
        v = np.concatenate(verts)
        lo, hi = v.min(0), v.max(0)
        image = Image.fromarray(np.round(atlas * 255).astype(np.uint8))
        mesh = trimesh.Trimesh(
            v - (lo + hi) / 2, np.concatenate(faces), vertex_normals=np.concatenate(normals),
            visual=trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=image), process=False,
        )
        mesh.metadata.update(
            name=name,
            symmetries_continuous=list(symmetries_continuous or []),
            symmetries_discrete=[],
            rest_rotations=np.eye(3)[None],
        )
        return mesh


# ---------------------------------------------------------------------------------------- shapes


def _bracket() -> trimesh.Trimesh:
    def base(p):
        t = np.clip(p[:, 0] / 0.14, 0, 1)[:, None]
        c = _rgb(30, 70, 200) * (1 - t) + _rgb(40, 190, 210) * t
        stripe = (np.sin(2 * math.pi * p[:, 0] / 0.02) > 0.6)[:, None]
        return np.where(stripe, _rgb(250, 215, 40), c)

    def upright(p):
        c = np.broadcast_to(_rgb(240, 120, 30), p.shape).copy()
        dot = (np.hypot(p[:, 0] - 0.12, p[:, 2] - 0.075) < 0.012) & (p[:, 1] > 0.059)
        c[dot] = _rgb(250, 250, 250)
        c[p[:, 2] > 0.097] = _rgb(120, 40, 10)
        return c

    b = _Builder()
    b.box([0, 0, 0], [0.14, 0.06, 0.03], base)
    b.box([0.10, 0, 0.03], [0.14, 0.06, 0.10], upright, skip=("-z",))
    return b.mesh("bracket")


def _house() -> trimesh.Trimesh:
    def walls(p):
        c = np.broadcast_to(_rgb(235, 220, 160), p.shape).copy()
        c[p[:, 0] > 0.099] = _rgb(150, 200, 120)  # one gable end painted green
        door = (p[:, 1] < 0.001) & (p[:, 0] > 0.02) & (p[:, 0] < 0.045) & (p[:, 2] < 0.045)
        window = (p[:, 0] > 0.099) & (np.abs(p[:, 1] - 0.04) < 0.015) & (np.abs(p[:, 2] - 0.04) < 0.012)
        window |= (p[:, 1] < 0.001) & (np.abs(p[:, 0] - 0.075) < 0.012) & (np.abs(p[:, 2] - 0.045) < 0.01)
        c[door] = _rgb(110, 60, 20)
        c[window] = _rgb(70, 140, 230)
        return c

    def roof(p):
        tiles = (np.sin(2 * math.pi * p[:, 2] / 0.008) > 0.3)[:, None]
        return np.where(tiles, _rgb(190, 30, 30), _rgb(140, 20, 20))

    def chimney(p):
        brick = ((np.floor(p[:, 2] / 0.006) + np.floor(p[:, 0] / 0.008)) % 2 == 0)[:, None]
        return np.where(brick, _rgb(120, 120, 120), _rgb(80, 80, 80))

    b = _Builder()
    b.box([0, 0, 0], [0.10, 0.08, 0.07], walls)
    b.prism_x([[-0.006, 0.07], [0.086, 0.07], [0.04, 0.112]], -0.006, 0.106, roof)
    b.box([0.07, 0.052, 0.08], [0.086, 0.068, 0.125], chimney, skip=("-z",))
    return b.mesh("house")


def _mug() -> trimesh.Trimesh:
    def body(p):
        c = np.broadcast_to(_rgb(240, 240, 235), p.shape).copy()
        c[(p[:, 2] > 0.075) & (p[:, 2] < 0.085)] = _rgb(200, 30, 60)
        ang = np.arctan2(p[:, 1], p[:, 0])
        logo = (np.abs(ang + math.pi / 2) < 0.45) & (np.abs(p[:, 2] - 0.045) < 0.02)
        c[logo] = _rgb(30, 90, 200)
        c[logo & (np.abs(p[:, 2] - 0.045) < 0.006)] = _rgb(250, 200, 30)
        return c

    handle = _solid(_rgb(200, 30, 60))
    b = _Builder()
    b.cylinder(0.04, 0.0, 0.095, body, _solid(_rgb(90, 90, 90)), _solid(_rgb(70, 40, 20)))
    b.box([0.038, -0.007, 0.075], [0.068, 0.007, 0.087], handle, skip=("-x",))
    b.box([0.056, -0.007, 0.035], [0.068, 0.007, 0.075], handle, skip=("+z", "-z"))
    b.box([0.038, -0.007, 0.023], [0.068, 0.007, 0.035], handle, skip=("-x",))
    return b.mesh("mug")


def _stairs() -> trimesh.Trimesh:
    def step(color):
        def fn(p):
            stripe = (np.sin(2 * math.pi * p[:, 1] / 0.014) > 0.5)[:, None]
            return np.where(stripe, color * 0.55, color)
        return fn

    b = _Builder()
    for i, color in enumerate((_rgb(60, 180, 70), _rgb(20, 150, 160), _rgb(150, 60, 190))):
        b.box([0.04 * i, 0, 0], [0.04 * (i + 1), 0.07, 0.03 * (i + 1)], step(color))
    return b.mesh("stairs")


def _cheese() -> trimesh.Trimesh:
    def fn(p):
        c = np.broadcast_to(_rgb(250, 205, 60), p.shape).copy()
        holes = np.sin(90 * p[:, 0] + 1.0) * np.sin(110 * p[:, 1] + 2.0) * np.sin(130 * p[:, 2] + 0.5) > 0.45
        c[holes] = _rgb(190, 130, 20)
        c[p[:, 0] < 0.001] = _rgb(230, 110, 20)  # the rind
        return c

    b = _Builder()
    b.prism_y([[0, 0], [0.15, 0], [0, 0.065]], 0, 0.085, fn)
    return b.mesh("cheese")


def _can() -> trimesh.Trimesh:
    def side(p):
        # Colour depends on height only, so that the texture keeps the rotational symmetry.
        z = p[:, 2]
        c = np.broadcast_to(_rgb(200, 20, 30), p.shape).copy()
        c[(z > 0.05) & (z < 0.075)] = _rgb(245, 245, 245)
        c[(np.abs(z - 0.045) < 0.002) | (np.abs(z - 0.08) < 0.002)] = _rgb(230, 190, 60)
        return c

    b = _Builder()
    b.cylinder(0.033, 0.0, 0.12, side, _solid(_rgb(60, 60, 65)), _solid(_rgb(190, 190, 200)))
    return b.mesh("can", symmetries_continuous=[{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}])


_BUILDERS = {"bracket": _bracket, "house": _house, "mug": _mug, "stairs": _stairs, "cheese": _cheese, "can": _can}


def demo_meshes(names: Sequence[str] | None = None) -> list[trimesh.Trimesh]:
    """The demo objects as ``trimesh`` meshes in metres (see the module docstring).

    Args:
        names: which objects, in this order (default: all of :data:`DEMO_OBJECT_NAMES`).

    Returns:
        one mesh per name, textured (its baked texture atlas) and with ``metadata``
        (name, symmetries, rest rotations).

    Example:
        >>> meshes = demo_meshes(["can"])
        >>> meshes[0].metadata["symmetries_continuous"][0]["axis"]
        [0.0, 0.0, 1.0]
    """
    names = list(DEMO_OBJECT_NAMES if names is None else names)
    unknown = [n for n in names if n not in _BUILDERS]
    if unknown:
        raise ValueError(f"names must be among {list(DEMO_OBJECT_NAMES)}, instead got {unknown}")
    return [_BUILDERS[n]() for n in names]


def demo_objects(
    names: Sequence[str] | None = None, *, num_points: int = 1024, continuous_steps: int = 36, seed: int = 0
):
    """The demo objects as an :class:`~torchvision_pose.objects.ObjectSet` and as meshes.

    The ``ObjectSet`` has one class per mesh (``obj_ids`` ``1..C``, the ids the BOP writer gives
    them), surface points sampled with ``seed``, and the ``can`` flagged symmetric with its
    continuous symmetry about ``z`` discretised into ``continuous_steps`` rotations.

    Args:
        names: which objects, in this order (default: all).
        num_points: surface points per object in the ``ObjectSet``.
        continuous_steps: rotations per continuous symmetry.
        seed: seed of the surface sampling.

    Returns:
        ``(objects, meshes)``: the ``ObjectSet`` (metres) and the list of ``trimesh.Trimesh``.

    Example:
        >>> objects, meshes = demo_objects()
        >>> objects.names[-1], bool(objects.symmetric[-1]), bool(objects.symmetric[0])
        ('can', True, False)
    """
    from torchvision_pose.objects import ObjectSet

    meshes = demo_meshes(names)
    points, symmetries, diameters = [], [], []
    for i, mesh in enumerate(meshes):
        pts, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed + i)
        points.append(np.asarray(pts, dtype=np.float64))
        symmetries.append(symmetry_transforms(mesh, continuous_steps))
        # from the vertices, as BOP's models_info computes it (not from the sampled points)
        diameters.append(mesh_diameter(mesh.vertices))
    objects = ObjectSet.from_points(
        points,
        [m.metadata["name"] for m in meshes],
        num_points=num_points,
        unit="m",
        symmetric=[bool(m.metadata["symmetries_continuous"]) for m in meshes],
        symmetries=symmetries,
        diameters=diameters,
        seed=seed,
    )
    return objects, meshes
