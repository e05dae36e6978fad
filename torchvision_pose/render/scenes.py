"""Random scenes for synthetic training data: object poses, a camera, lights and backgrounds.

Two samplers, both pure functions of a ``numpy.random.Generator`` (same generator state, same
scene):

* :func:`sample_tabletop_scene`: objects stand on a textured table plane on one of their rest
  faces, rotated freely about the table normal and tilted by at most ``max_tilt_deg``, lifted so
  that they touch the plane without entering it, and never intersecting each other (their
  footprints are disjoint circles). The camera looks at the group from an elevation of
  ``elevation_deg`` above the plane, any azimuth, with a small roll.
* :func:`sample_full_scene`: objects float in front of the camera with uniformly random rotations
  (Shoemake), at random image positions and depths, with disjoint bounding spheres; the
  background is a flat image (no depth).

Objects may occlude each other in both. Units and frames follow ``docs/conventions.md``: metres,
``x_cam = R_m2c @ x_model + t_m2c``, OpenCV camera (``x`` right, ``y`` down, ``z`` forward). The
*world* frame of a tabletop scene is the table: the plane ``z = 0`` with ``+z`` up; for a ``full``
scene it is the camera frame.

The camera distance is chosen from the intrinsics so that the objects' mean diameter spans a
fraction ``object_scale`` of the image's smaller side, which makes the defaults work for any
``K``, image size and object size.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from torchvision_pose._checks import check_intrinsics, check_positive_int, check_shape
from torchvision_pose.render.backgrounds import ImageFolder, procedural_texture

__all__ = [
    "Light",
    "Plane",
    "Scene",
    "SceneObject",
    "rest_rotations",
    "random_rotation",
    "sample_tabletop_scene",
    "sample_full_scene",
    "SAMPLERS",
]

# Nearest distance (metres) from the camera centre an object may come; the GL renderer's near
# plane is well below it.
_MIN_DEPTH = 0.05


@dataclass
class Light:
    """A directional light plus ambient term, Blinn-Phong shading.

    Attributes:
        direction_c: ``(3,)`` direction from the surface towards the light, camera frame (stored
            normalized).
        color: ``(3,)`` RGB intensity (about ``[0, 1.3]``).
        ambient: ambient fraction in ``[0, 1]``.
        specular: specular strength.
        shininess: Blinn-Phong exponent.
    """

    direction_c: np.ndarray
    color: np.ndarray
    ambient: float = 0.3
    specular: float = 0.2
    shininess: float = 32.0

    def __post_init__(self) -> None:
        # Stored unit-length, so that both backends shade with one direction (GL normalized it,
        # the ray caster did not, doubling the diffuse term of a length-2 direction).
        d = np.asarray(self.direction_c, dtype=np.float64)
        norm = float(np.linalg.norm(d)) if d.shape == (3,) else math.nan
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"Light.direction_c must be a finite non-zero 3-vector, instead got {self.direction_c!r}")
        self.direction_c = d / norm
        color = np.asarray(self.color, dtype=np.float64)
        if color.shape != (3,) or not np.isfinite(color).all() or (color < 0).any():
            raise ValueError(f"Light.color must be 3 finite intensities >= 0, instead got {self.color!r}")
        self.color = color


@dataclass
class Plane:
    """A textured square table: the plane ``z = 0`` of its own frame, ``|x|, |y| <= half_size``.

    Attributes:
        R_p2c: ``(3, 3)`` rotation plane -> camera.
        t_p2c: ``(3,)`` plane origin in the camera frame, metres.
        half_size: half the side of the square, metres.
        texture: ``(h, w, 3)`` ``uint8`` RGB, repeated every ``texture_size`` metres.
        texture_size: metres covered by one copy of the texture.
    """

    R_p2c: np.ndarray
    t_p2c: np.ndarray
    half_size: float
    texture: np.ndarray
    texture_size: float


@dataclass
class Scene:
    """Everything a renderer needs for one image.

    Attributes:
        K: ``(3, 3)`` intrinsics (pixels, OpenCV pixel centres).
        width, height: image size in pixels.
        object_indices: ``(N,)`` int, which object (index into the renderer's meshes) each
            instance is.
        R_m2c: ``(N, 3, 3)`` model -> camera rotations.
        t_m2c: ``(N, 3)`` model origins in the camera frame, metres.
        light: the :class:`Light`.
        background: ``(height, width, 3)`` ``uint8`` RGB, seen where no surface is hit.
        plane: the table, or ``None``.
        R_w2c, t_w2c: world -> camera (``(3, 3)``, ``(3,)`` metres).
    """

    K: np.ndarray
    width: int
    height: int
    object_indices: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    light: Light
    background: np.ndarray
    plane: Plane | None = None
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.R_w2c is None:
            self.R_w2c = np.eye(3)
        if self.t_w2c is None:
            self.t_w2c = np.zeros(3)


# ------------------------------------------------------------------------------------ rotations


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (Shoemake's subgroup algorithm).

    Returns:
        ``(3, 3)`` float64 rotation matrix.

    Example:
        >>> R = random_rotation(np.random.default_rng(0))
        >>> bool(np.allclose(R @ R.T, np.eye(3))), round(float(np.linalg.det(R)), 6)
        (True, 1.0)
    """
    u1, u2, u3 = rng.random(3)
    w = math.sqrt(1 - u1) * math.sin(2 * math.pi * u2)
    x = math.sqrt(1 - u1) * math.cos(2 * math.pi * u2)
    y = math.sqrt(u1) * math.sin(2 * math.pi * u3)
    z = math.sqrt(u1) * math.cos(2 * math.pi * u3)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _spherical(elevation: float, azimuth: float) -> np.ndarray:
    # unit vector at `elevation` above the xy-plane, `azimuth` from +x (radians)
    return np.array([
        math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
    ])


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # OpenCV camera at `eye` looking at `target`: z forward, x right, y down (image rows).
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up` (straight down): any horizontal x will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R_w2c = np.stack([x, y, z])
    return R_w2c, -R_w2c @ eye


def rest_rotations(
    mesh: trimesh.Trimesh, max_poses: int = 8, min_probability: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """The rotations that set an object down on a table, and how likely each is.

    Uses ``mesh.metadata["rest_rotations"]`` (equal weights) when present, otherwise
    ``trimesh.poses.compute_stable_poses`` (quasi-static drop analysis on the convex hull,
    deterministic), keeping at most ``max_poses`` poses of probability ``>= min_probability``.

    Returns:
        ``(S, 3, 3)`` rotations model -> table frame (table normal ``+z``) and ``(S,)`` weights
        summing to one.
    """
    given = mesh.metadata.get("rest_rotations")
    if given is not None:
        R = np.asarray(given, dtype=np.float64).reshape(-1, 3, 3)
        if len(R) == 0:
            raise ValueError(f"mesh {mesh.metadata.get('name')!r}: metadata rest_rotations is empty")
        return R, np.full(len(R), 1.0 / len(R))
    # A mesh without volume (a sheet) has no centre of mass (NaN), and trimesh's stable-pose
    # search then never returns: refuse it by name instead.
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh divides by the zero volume
            flat = not (np.isfinite(mesh.center_mass).all() and mesh.convex_hull.volume > 0)
    except Exception:  # qhull: no 3D hull of coplanar points
        flat = True
    if flat:
        raise ValueError(f"mesh {mesh.metadata.get('name')!r} has no volume, so no resting pose on a table: give "
                         f"its metadata['rest_rotations'], or use the 'full' sampler")
    # trimesh's search redraws the centre of mass until it is strictly inside the hull, so one
    # outside it (a mesh whose faces are wound inconsistently, which load_mesh does not repair)
    # never returns: use the hull's then, which is inside by construction.
    hull = mesh.convex_hull
    center_mass = np.asarray(mesh.center_mass, dtype=np.float64)
    if not np.all(np.einsum("ij,ij->i", center_mass - hull.triangles_center, hull.face_normals) < 0):
        warnings.warn(f"mesh {mesh.metadata.get('name')!r}: its centre of mass {center_mass.tolist()} lies outside "
                      "its convex hull (faces wound inconsistently? trimesh.repair.fix_normals mends that): its "
                      "resting poses are computed with the hull's centre of mass instead", RuntimeWarning,
                      stacklevel=2)
        center_mass = np.asarray(hull.center_mass, dtype=np.float64)
    transforms, probs = trimesh.poses.compute_stable_poses(mesh, center_mass=center_mass)
    probs = np.asarray(probs, dtype=np.float64)
    order = np.argsort(-probs, kind="stable")[:max_poses]
    order = [i for i in order if probs[i] >= min_probability] or [int(np.argmax(probs))]
    R = np.stack([np.asarray(transforms[i], float)[:3, :3] for i in order])
    w = probs[order]
    return R, w / w.sum()


@dataclass
class SceneObject:
    """The geometry a sampler needs about one object (computed once per object).

    Attributes:
        name: the object's name.
        hull: ``(H, 3)`` convex-hull vertices, model frame, metres.
        diameter: metres.
        rest_R: ``(S, 3, 3)`` rest rotations (:func:`rest_rotations`), ``rest_w`` ``(S,)`` weights;
            ``None`` when not computed (``rest_poses=False``: the ``full`` sampler needs none).
    """

    name: str
    hull: np.ndarray
    diameter: float
    rest_R: np.ndarray | None
    rest_w: np.ndarray | None

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, *, rest_poses: bool = True) -> SceneObject:
        """Build from a mesh in metres (``metadata`` as in :mod:`torchvision_pose.render.meshes`);
        ``rest_poses=False`` skips :func:`rest_rotations` (which refuses a mesh without volume)."""
        from torchvision_pose.render.meshes import mesh_diameter

        try:
            hull = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
        except Exception:  # flat meshes have no 3D hull
            hull = np.asarray(mesh.vertices, dtype=np.float64)
        R, w = rest_rotations(mesh) if rest_poses else (None, None)
        return cls(str(mesh.metadata.get("name", "object")), hull, mesh_diameter(hull), R, w)

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` centre of the hull's bounding box, model frame."""
        return (self.hull.min(0) + self.hull.max(0)) / 2


# ------------------------------------------------------------------------------------ samplers


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    """``K`` as a float64 ``(3, 3)`` array, checked by ``check_intrinsics`` (finite, last row
    [0, 0, 1], upper triangular, positive focal lengths): the samplers' and the renderers' test."""
    K = np.asarray(K, dtype=np.float64)
    check_intrinsics(check_shape(torch.from_numpy(K.copy()), (3, 3), name), name)  # a copy: any strides
    return K


def _check_camera(K: np.ndarray, width: int, height: int) -> np.ndarray:
    # The renderer's test of K, so that a scene sampled here is one the renderer draws.
    K = _check_K(K, "K")
    check_positive_int(width, "width")
    check_positive_int(height, "height")
    return K


def _check_max_tries(max_tries: int) -> None:
    if isinstance(max_tries, bool) or not isinstance(max_tries, (int, np.integer)) or max_tries < 1:
        raise ValueError(f"max_tries must be an integer >= 1, instead got {max_tries!r}")


def _pick_objects(rng: np.random.Generator, num_available: int, num_objects: int) -> np.ndarray:
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, instead got {num_objects}")
    return rng.choice(num_available, size=num_objects, replace=num_objects > num_available).astype(np.int64)


def _background(rng: np.random.Generator, backgrounds: ImageFolder | None, height: int, width: int) -> np.ndarray:
    if backgrounds is not None:
        return backgrounds.sample(rng, height, width)
    return procedural_texture(rng, height, width)


def _distance_for(rng, K, width, height, diameter, object_scale) -> float:
    lo, hi = object_scale
    if not 0 < lo <= hi:
        raise ValueError(f"object_scale must be (lo, hi) with 0 < lo <= hi, instead got {object_scale}")
    frac = rng.uniform(lo, hi)
    f = math.sqrt(K[0, 0] * K[1, 1])
    return f * diameter / (frac * min(width, height))


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    uvw = X @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def _random_light(rng: np.random.Generator, direction_c: np.ndarray) -> Light:
    tint = rng.uniform(0.85, 1.0, 3)
    return Light(
        direction_c=direction_c / np.linalg.norm(direction_c),
        color=tint * rng.uniform(0.7, 1.25),
        ambient=float(rng.uniform(0.15, 0.5)),
        specular=float(rng.uniform(0.0, 0.4)),
        shininess=float(rng.uniform(8.0, 64.0)),
    )


def sample_tabletop_scene(
    rng: np.random.Generator,
    objects: Sequence[SceneObject],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    num_objects: int,
    backgrounds: ImageFolder | None = None,
    elevation_deg: tuple[float, float] = (20.0, 70.0),
    max_tilt_deg: float = 15.0,
    roll_deg: float = 5.0,
    object_scale: tuple[float, float] = (0.15, 0.4),
    max_tries: int = 30,
) -> Scene:
    """Objects resting on a textured table, seen from above.

    Args:
        rng: the only source of randomness.
        objects: the objects that may appear (:meth:`SceneObject.from_mesh`).
        K: ``(3, 3)`` intrinsics; width, height: image size.
        num_objects: instances in the scene (drawn without replacement when possible). Fewer
            are placed if no free spot is found in ``max_tries`` attempts each, or if no camera of
            ``max_tries`` sees every centre (the camera that sees the most is kept, and the objects
            it does not see are dropped; none seen is a ``ValueError``).
        backgrounds: images for the table texture and the backdrop (default: procedural).
        elevation_deg: range of the angle between the optical axis and the table plane.
        max_tilt_deg: largest angle between an object's rest "up" axis and the table normal.
        roll_deg: largest rotation of the camera about its optical axis.
        object_scale: range of the fraction of ``min(width, height)`` the mean object diameter
            spans at the look-at distance, before the camera steps back by the largest object's
            radius (so that objects around the target fit): the objects appear up to about 15 %
            smaller than the range says.
        max_tries: attempts per object placement and for a camera that sees every object centre.

    Returns:
        a :class:`Scene` with a :class:`Plane` and ``R_w2c``, ``t_w2c`` of the table frame.

    Example:
        >>> import trimesh
        >>> obj = SceneObject.from_mesh(trimesh.creation.box((0.1, 0.1, 0.1)))
        >>> K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
        >>> scene = sample_tabletop_scene(np.random.default_rng(0), [obj], K, 160, 120, num_objects=2)
        >>> scene.R_m2c.shape, scene.plane is not None
        ((2, 3, 3), True)
    """
    K = _check_camera(K, width, height)
    _check_max_tries(max_tries)
    lo_e, hi_e = elevation_deg
    if not 0 < lo_e <= hi_e <= 90:
        raise ValueError(f"elevation_deg must be (lo, hi) with 0 < lo <= hi <= 90, instead got {elevation_deg}")
    if not 0 <= max_tilt_deg < 90:
        raise ValueError(f"max_tilt_deg must be in [0, 90), instead got {max_tilt_deg}")
    idx = _pick_objects(rng, len(objects), num_objects)
    mean_diam = float(np.mean([objects[i].diameter for i in idx]))

    # Place the objects on the table (world frame: plane z = 0, +z up).
    spread = 0.3 * mean_diam * math.sqrt(len(idx))
    placed_idx, R_m2w, p_w, radii = [], [], [], []
    for i in idx:
        obj = objects[int(i)]
        if obj.rest_R is None:
            raise ValueError(f"object {obj.name!r} has no rest rotations (SceneObject.from_mesh(rest_poses=False)): "
                             f"the tabletop sampler needs them")
        R_rest = obj.rest_R[rng.choice(len(obj.rest_R), p=obj.rest_w)]
        R_yaw = _axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * math.pi))
        phi = rng.uniform(0, 2 * math.pi)
        R_tilt = _axis_angle(np.array([math.cos(phi), math.sin(phi), 0.0]), math.radians(rng.uniform(0, max_tilt_deg)))
        R = R_tilt @ R_yaw @ R_rest
        V = obj.hull @ R.T
        r = float(np.linalg.norm(V[:, :2], axis=1).max())
        for attempt in range(max_tries):
            rad = spread * (1 + attempt / 10) * math.sqrt(rng.random())
            ang = rng.uniform(0, 2 * math.pi)
            xy = np.array([rad * math.cos(ang), rad * math.sin(ang)])
            # disjoint footprint circles (+2 mm) => the objects cannot intersect
            if all(np.linalg.norm(xy - q[:2]) >= r + rq + 0.002 for q, rq in zip(p_w, radii)):
                placed_idx.append(int(i))
                R_m2w.append(R)
                p_w.append(np.array([xy[0], xy[1], -V[:, 2].min()]))
                radii.append(r)
                break
    R_m2w = np.stack(R_m2w)
    p_w = np.stack(p_w)
    centres_w = np.stack([R_m2w[k] @ objects[i].centre + p_w[k] for k, i in enumerate(placed_idx)])

    # Camera: look at the group from above.
    up = np.array([0.0, 0.0, 1.0])
    target0 = np.array([centres_w[:, 0].mean(), centres_w[:, 1].mean(), 0.5 * centres_w[:, 2].mean()])
    best: tuple | None = None  # (objects seen, the camera that saw them)
    for _ in range(max_tries):
        elev = math.radians(rng.uniform(lo_e, hi_e))
        azim = rng.uniform(0, 2 * math.pi)
        dist = _distance_for(rng, K, width, height, mean_diam, object_scale) + float(np.max(radii))
        target = target0 + np.r_[rng.normal(0, 0.1 * mean_diam, 2), 0.0]
        eye = target + dist * _spherical(elev, azim)
        R_w2c, t_w2c = _look_at(eye, target, up)
        R_roll = _axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-roll_deg, roll_deg)))
        R_w2c, t_w2c = R_roll @ R_w2c, R_roll @ t_w2c
        c_cam = centres_w @ R_w2c.T + t_w2c
        uv = _project(K, c_cam)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
        seen = inside & (c_cam[:, 2] > _MIN_DEPTH + mean_diam)
        if bool(seen.all()):
            break
        if best is None or int(seen.sum()) > best[0]:
            best = (int(seen.sum()), (R_w2c, t_w2c, dist, seen))
    else:
        # No camera in max_tries saw every centre (a crowded table of small objects): take the one
        # that saw the most and drop the objects it does not see, rather than keep some outside the
        # image or behind the camera.
        assert best is not None
        if best[0] == 0:
            raise ValueError(f"no camera of {max_tries} (max_tries) sees any of the {len(placed_idx)} object centres "
                             f"in front of it: objects this large for the image (object_scale={object_scale}) do not "
                             f"fit; lower object_scale or raise max_tries")
        R_w2c, t_w2c, dist, seen = best[1]
        placed_idx = [i for i, keep in zip(placed_idx, seen) if keep]
        R_m2w, p_w = R_m2w[seen], p_w[seen]

    R_m2c = np.einsum("ij,njk->nik", R_w2c, R_m2w)
    t_m2c = p_w @ R_w2c.T + t_w2c

    # Light from the upper hemisphere of the table.
    le = math.radians(rng.uniform(30, 85))
    la = rng.uniform(0, 2 * math.pi)
    light = _random_light(rng, R_w2c @ _spherical(le, la))

    # Mirrored 2 x 2 so that the repeated texture has no seams.
    tile = _background(rng, backgrounds, 128, 128)
    tile = np.concatenate([tile, tile[:, ::-1]], axis=1)
    tile = np.ascontiguousarray(np.concatenate([tile, tile[::-1]], axis=0))
    plane = Plane(
        R_p2c=R_w2c.copy(),
        t_p2c=t_w2c.copy(),
        half_size=float(max(1.0, 3 * dist)),
        texture=tile,
        texture_size=float(rng.uniform(2.0, 6.0) * mean_diam),
    )
    return Scene(
        K=K, width=int(width), height=int(height), object_indices=np.asarray(placed_idx, np.int64),
        R_m2c=R_m2c, t_m2c=t_m2c, light=light, background=_background(rng, backgrounds, int(height), int(width)),
        plane=plane, R_w2c=R_w2c, t_w2c=t_w2c,
    )


def sample_full_scene(
    rng: np.random.Generator,
    objects: Sequence[SceneObject],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    num_objects: int,
    backgrounds: ImageFolder | None = None,
    object_scale: tuple[float, float] = (0.12, 0.45),
    margin: float = 0.1,
    max_tries: int = 30,
) -> Scene:
    """Objects with uniformly random rotations floating in front of a background image.

    Args:
        rng: the only source of randomness.
        objects: the objects that may appear.
        K: ``(3, 3)`` intrinsics; width, height: image size.
        num_objects: instances (fewer if no free spot is found in ``max_tries`` attempts each).
        backgrounds: images for the backdrop (default: procedural).
        object_scale: range of the fraction of ``min(width, height)`` an object's diameter spans.
        margin: object centres project at least ``margin * size`` pixels inside the image; a
            negative one, down to -0.5 (excluded), lets them fall that far outside (objects cut by
            the image border).
        max_tries: attempts per object.

    Returns:
        a :class:`Scene` without plane; the world frame is the camera frame.

    Example:
        >>> import trimesh
        >>> obj = SceneObject.from_mesh(trimesh.creation.box((0.1, 0.1, 0.1)))
        >>> K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
        >>> sample_full_scene(np.random.default_rng(0), [obj], K, 160, 120, num_objects=1).plane is None
        True
    """
    K = _check_camera(K, width, height)
    _check_max_tries(max_tries)
    if not -0.5 < margin < 0.5:  # NaN too
        raise ValueError(f"margin must be in (-0.5, 0.5), instead got {margin!r}")
    idx = _pick_objects(rng, len(objects), num_objects)
    Kinv = np.linalg.inv(K)
    placed_idx, Rs, ts, spheres = [], [], [], []
    for i in idx:
        obj = objects[int(i)]
        radius = float(np.linalg.norm(obj.hull - obj.centre, axis=1).max())
        for _ in range(max_tries):
            R = random_rotation(rng)
            z = max(_distance_for(rng, K, width, height, obj.diameter, object_scale), _MIN_DEPTH + radius)
            u = rng.uniform(margin * width, (1 - margin) * (width - 1))
            v = rng.uniform(margin * height, (1 - margin) * (height - 1))
            c = z * (Kinv @ np.array([u, v, 1.0]))
            if all(np.linalg.norm(c - q) >= radius + rq + 0.002 for q, rq in spheres):
                placed_idx.append(int(i))
                Rs.append(R)
                ts.append(c - R @ obj.centre)
                spheres.append((c, radius))
                break
    # light from the camera's side of the scene, within 60 degrees of the optical axis
    d = random_rotation(rng)[:, 2]
    d = np.array([d[0], d[1], -abs(d[2])])
    d = d / np.linalg.norm(d)
    axis = np.array([0.0, 0.0, -1.0])
    ang = math.acos(float(np.clip(d @ axis, -1, 1)))
    if ang > math.radians(60):
        perp = d - (d @ axis) * axis
        perp = perp / np.linalg.norm(perp)
        a = math.radians(60) * rng.random()
        d = math.cos(a) * axis + math.sin(a) * perp
    return Scene(
        K=K, width=int(width), height=int(height), object_indices=np.asarray(placed_idx, np.int64),
        R_m2c=np.stack(Rs), t_m2c=np.stack(ts), light=_random_light(rng, d),
        background=_background(rng, backgrounds, int(height), int(width)), plane=None,
    )


SceneSampler = Callable[..., Scene]

#: The samplers by name, as ``generate_bop_dataset(sampler=...)`` and ``tvpose synth --sampler`` use.
SAMPLERS: dict[str, SceneSampler] = {"tabletop": sample_tabletop_scene, "full": sample_full_scene}
