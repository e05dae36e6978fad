"""The known objects of a pose model: model points, sizes and symmetries per class.

An :class:`ObjectSet` is an ``nn.Module`` that holds only buffers, so a model that owns one
carries its objects in its ``state_dict`` and checkpoints (see ``docs/conventions.md`` for units:
everything is in metres, in the object's model frame).

Class ``k`` of the set (0-based) is detection label ``k + 1``; label ``0`` is the background.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from torchvision_pose._checks import check_finite, check_symmetry_transforms

__all__ = ["BOP_CONTINUOUS_STEPS", "ObjectSet", "UNITS", "bop_symmetries", "box_corners", "continuous_symmetries",
           "max_distance", "reference_size"]

# A mesh whose diameter falls outside this range (in metres) after unit conversion almost surely
# had its unit given wrong (a mug of 100 m, a car of 0.2 mm).
_PLAUSIBLE_DIAMETER_M = (1e-3, 10.0)

#: Length units accepted for meshes and points, as metres per unit.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: Angles at which the BOP toolkit samples a continuous symmetry for evaluation
#: (``misc.get_symmetry_transformations`` with ``max_sym_disc_step = 0.01``: ``ceil(pi / 0.01)``,
#: so that no surface point moves more than 1 % of the diameter between two samples).
BOP_CONTINUOUS_STEPS = math.ceil(math.pi / 0.01)


def box_corners(points: Tensor) -> Tensor:
    """The 8 corners of the axis-aligned 3D bounding box of a point set.

    Corner ``i`` takes ``x = max`` if bit 2 of ``i`` is set, ``y = max`` if bit 1 is set and
    ``z = max`` if bit 0 is set (so corner 0 is ``(min, min, min)`` and corner 7 is
    ``(max, max, max)``).

    Args:
        points: ``(*, P, 3)`` points.

    Returns:
        ``(*, 8, 3)`` corners.

    Example:
        >>> box_corners(torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]))[7]
        tensor([1., 2., 3.])
    """
    lo = points.amin(dim=-2)
    hi = points.amax(dim=-2)
    bits = torch.tensor(
        [[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=points.dtype, device=points.device
    )
    return lo.unsqueeze(-2) + bits * (hi - lo).unsqueeze(-2)


def _fixed_rotations(n: int, dtype: torch.dtype = torch.float64) -> Tensor:
    # Deterministic, roughly uniform rotations (Shoemake's method on a seeded generator) so that
    # the reference size of an object never depends on the global RNG state.
    g = torch.Generator().manual_seed(12345)
    u = torch.rand(n, 3, generator=g, dtype=dtype)
    q = torch.stack(
        [
            torch.sqrt(1 - u[:, 0]) * torch.sin(2 * math.pi * u[:, 1]),
            torch.sqrt(1 - u[:, 0]) * torch.cos(2 * math.pi * u[:, 1]),
            torch.sqrt(u[:, 0]) * torch.sin(2 * math.pi * u[:, 2]),
            torch.sqrt(u[:, 0]) * torch.cos(2 * math.pi * u[:, 2]),
        ],
        dim=-1,
    )
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(n, 3, 3)


def reference_size(points: Tensor, num_rotations: int = 256) -> Tensor:
    """The depth prior's reference size of an object, in the points' unit.

    The mean, over a fixed set of rotations, of ``sqrt(area)`` of the axis-aligned 2D box of the
    points in orthographic projection. An object of reference size ``s`` at depth ``z`` seen by a
    camera of focal lengths ``fx, fy`` spans a box of about ``fx fy s^2 / z^2`` square pixels, which
    is what the depth prior of the pose coder assumes (``docs/conventions.md``).

    Args:
        points: ``(P, 3)`` model points.
        num_rotations: how many fixed rotations to average over.

    Returns:
        a 0-dim tensor.

    Example:
        >>> cube = box_corners(torch.tensor([[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]))
        >>> 0.1 < float(reference_size(cube)) < 0.1 * 3 ** 0.5
        True
    """
    R = _fixed_rotations(num_rotations).to(points.device)
    p = torch.einsum("rij,pj->rpi", R, points.to(torch.float64))
    extent = p[..., :2].amax(dim=1) - p[..., :2].amin(dim=1)
    return torch.sqrt(extent[:, 0] * extent[:, 1]).mean().to(points.dtype)


def max_distance(points: np.ndarray) -> float:
    """The largest distance between two points (an object's diameter, BOP's ``diameter``), in the
    points' unit.

    Args:
        points: ``(P, 3)`` points (mesh vertices or surface samples).

    Example:
        >>> max_distance(np.array([[0.0, 0, 0], [3, 4, 0], [1, 1, 0]]))
        5.0
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must have shape (P, 3) with P > 0, instead got {pts.shape}")
    # The farthest pair is a pair of convex-hull vertices, which keeps this cheap for meshes of
    # many thousand vertices.
    if len(pts) > 64:
        try:
            from scipy.spatial import ConvexHull

            pts = pts[ConvexHull(pts).vertices]
        except Exception:  # degenerate (flat) point sets have no 3D hull
            pass
    d = 0.0
    for start in range(0, len(pts), 1024):
        chunk = pts[start:start + 1024]
        d = max(d, float(np.sqrt(((chunk[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).max()))
    return d


def _resample(points: np.ndarray, num_points: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    replace = len(points) < num_points
    idx = rng.choice(len(points), size=num_points, replace=replace)
    if not replace:
        idx = np.sort(idx)
    return points[idx]


def continuous_symmetries(axis: Sequence[float], offset: Sequence[float], steps: int) -> list[np.ndarray]:
    """A BOP continuous symmetry (rotation about ``axis`` through ``offset``) sampled at ``steps``
    equally spaced angles, identity first (the BOP toolkit samples likewise, at its default of
    ``max_sym_disc_step = 0.01`` rad: 315 angles).

    Args:
        axis: ``(3,)`` rotation axis (any length).
        offset: ``(3,)`` a point on the axis, in the model's unit.
        steps: number of angles ``2 pi k / steps``, ``k = 0..steps-1``.

    Returns:
        ``steps`` model-frame ``(4, 4)`` float64 transforms.

    Example:
        >>> T = continuous_symmetries([0, 0, 1], [0, 0, 0], 4)
        >>> np.round(T[1][:3, :3]).astype(int).tolist()
        [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    """
    axis_v = np.asarray(axis, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(axis_v)) if axis_v.shape == (3,) else float("nan")
    if not (math.isfinite(norm) and norm > 0):
        raise ValueError(f"axis must be 3 finite numbers, not all zero, instead got {list(np.asarray(axis).ravel())}")
    axis_v = axis_v / norm
    off = np.asarray(offset, dtype=np.float64)
    kx = np.array([[0, -axis_v[2], axis_v[1]], [axis_v[2], 0, -axis_v[0]], [-axis_v[1], axis_v[0], 0]])
    out = []
    for i in range(steps):
        a = 2 * math.pi * i / steps
        R = np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = off - R @ off
        out.append(T)
    return out


def bop_symmetries(discrete: Sequence[Any], continuous: Sequence[Mapping[str, Any]], steps: int,
                   where: str = "symmetries") -> list[np.ndarray]:
    """The symmetry transforms of a BOP ``models_info`` entry, identity first: every discrete one
    (``symmetries_discrete``, 16 numbers each) composed with every sampled turn of the continuous
    ones (``symmetries_continuous``, ``{"axis", "offset"}``, ``steps`` angles each), ``T_cont T_disc``,
    as the BOP toolkit's ``get_symmetry_transformations`` combines them (so a cylinder that may
    also be flipped end over end gets the flipped turns too, not only the flip and the turns).

    Args:
        discrete: ``symmetries_discrete``, row-major ``(4, 4)`` transforms as 16 numbers each.
        continuous: ``symmetries_continuous``, ``axis`` ``(3,)`` and ``offset`` ``(3,)`` (a point on
            the axis, default the origin).
        steps: angles per continuous symmetry.
        where: what to name in errors (e.g. the file and object).

    Returns:
        ``(1 + D) * (1 + C * (steps - 1))`` model-frame ``(4, 4)`` float64 transforms, identity first,
        translations in the unit of the entries (millimetres in BOP's ``models_info.json``).

    Example:
        >>> flip = np.diag([1.0, -1.0, -1.0, 1.0]).ravel().tolist()
        >>> len(bop_symmetries([flip], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], 4))
        8
    """
    disc = [np.eye(4)]
    for j, flat in enumerate(discrete):
        m = np.asarray(flat, dtype=np.float64)
        if m.size != 16:
            raise ValueError(f"{where}: symmetries_discrete[{j}] must have 16 values, instead got {m.size}")
        disc.append(m.reshape(4, 4))
    cont = [np.eye(4)]
    for j, sym in enumerate(continuous):
        if "axis" not in sym:
            raise ValueError(f"{where}: symmetries_continuous[{j}] has no field 'axis'")
        cont.extend(continuous_symmetries(sym["axis"], sym.get("offset", [0, 0, 0]), steps)[1:])
    return [c @ d for d in disc for c in cont]


class ObjectSet(nn.Module):
    """Model points, diameters, 3D box corners, depth-prior sizes and symmetries of ``C`` objects.

    Buffers (all in metres, model frame):

    * ``points`` ``(C, P, 3)``: a fixed number of surface points per object;
    * ``diameters`` ``(C,)``: the maximum distance between two points of the object;
    * ``corners`` ``(C, 8, 3)``: the corners of the axis-aligned 3D bounding box (order in
      :func:`box_corners`);
    * ``ref_sizes`` ``(C,)``: the depth prior's reference size (:func:`reference_size`);
    * ``symmetric`` ``(C,)`` bool: evaluate / train with the symmetric (ADD-S) variant;
    * ``symmetries`` ``(C, S, 4, 4)``: model-frame symmetry transforms (identity first, padded
      with identities), ``num_symmetries`` ``(C,)`` the valid count per object;
    * ``obj_ids`` ``(C,)``: the dataset's object ids (BOP ``obj_id``), default ``1..C``.

    ``names`` is kept as the module's extra state, so it travels in ``state_dict`` too.

    Args:
        names: one name per object.
        points: ``(C, P, 3)`` model points in metres.
        diameters, ref_sizes, symmetric, symmetries, num_symmetries, obj_ids: as above; computed
            from ``points`` when ``None``.

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(500, 3) * 0.1], names=["cube"], num_points=64)
        >>> objs.points.shape, objs.num_classes
        (torch.Size([1, 64, 3]), 2)
    """

    def __init__(
        self,
        names: Sequence[str],
        points: Tensor,
        *,
        diameters: Tensor | None = None,
        ref_sizes: Tensor | None = None,
        symmetric: Tensor | None = None,
        symmetries: Tensor | None = None,
        num_symmetries: Tensor | None = None,
        obj_ids: Tensor | None = None,
    ) -> None:
        super().__init__()
        names = [str(n) for n in names]
        if not isinstance(points, Tensor) or points.dim() != 3 or points.shape[-1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"points must have shape (C, P, 3), instead got {shape}")
        C = points.shape[0]
        if len(names) != C:
            raise ValueError(f"names must have one entry per object ({C}), instead got {len(names)}")
        if len(set(names)) != len(names):
            raise ValueError(f"names must be unique, instead got {names}")
        if not torch.isfinite(points).all():
            raise ValueError("points must be finite, instead got NaN/inf entries")
        # Own copies: a model loading weights into its ObjectSet must not write through to the
        # caller's tensors (e.g. a checkpoint dict the set was built from).
        points = points.detach().to(torch.float32, copy=True)
        if diameters is None:
            diameters = torch.tensor([max_distance(p.detach().cpu().double().numpy()) for p in points],
                                     dtype=torch.float32)
        if ref_sizes is None:
            ref_sizes = torch.stack([reference_size(p) for p in points]) if C else torch.zeros(0)
        if symmetries is None:
            symmetries = torch.eye(4).expand(C, 1, 4, 4).clone()
            num_symmetries = torch.ones(C, dtype=torch.long)
        elif num_symmetries is None:
            num_symmetries = torch.full((C,), symmetries.shape[1], dtype=torch.long)
        if symmetric is None:
            symmetric = num_symmetries > 1
        if obj_ids is None:
            obj_ids = torch.arange(1, C + 1)
        for field, value, shape in (
            ("diameters", diameters, (C,)),
            ("ref_sizes", ref_sizes, (C,)),
            ("symmetric", symmetric, (C,)),
            ("num_symmetries", num_symmetries, (C,)),
            ("obj_ids", obj_ids, (C,)),
        ):
            if tuple(value.shape) != shape:
                raise ValueError(f"{field} must have shape {shape}, instead got {tuple(value.shape)}")
        if symmetries.dim() != 4 or symmetries.shape[0] != C or symmetries.shape[2:] != (4, 4):
            raise ValueError(f"symmetries must have shape ({C}, S, 4, 4), instead got {tuple(symmetries.shape)}")
        symmetries = symmetries.detach().to(torch.float32, copy=True)  # integer matrices too, as before
        check_symmetry_transforms(check_finite(symmetries, "symmetries"), "symmetries")
        eye = torch.eye(4, dtype=torch.float64, device=symmetries.device)
        first = (symmetries[:, 0].double() - eye).abs().amax(dim=(-1, -2))
        if C and bool((first > 1e-6).any()):
            i = int(torch.nonzero(first > 1e-6)[0])
            raise ValueError(f"symmetries[{i}, 0] must be the identity (each object's transforms start with it), "
                             f"instead got {symmetries[i, 0].tolist()}")
        if bool((diameters <= 0).any()) or bool((ref_sizes <= 0).any()):
            raise ValueError(
                f"objects must have positive size, instead got diameters {diameters.tolist()} and "
                f"ref_sizes {ref_sizes.tolist()}"
            )
        self.names = names
        self.register_buffer("points", points)
        self.register_buffer("diameters", diameters.detach().to(torch.float32, copy=True))
        self.register_buffer("corners", box_corners(points))
        self.register_buffer("ref_sizes", ref_sizes.detach().to(torch.float32, copy=True))
        self.register_buffer("symmetric", symmetric.detach().to(torch.bool, copy=True))
        self.register_buffer("symmetries", symmetries)  # the float32 copy made above
        self.register_buffer("num_symmetries", num_symmetries.detach().to(torch.long, copy=True))
        self.register_buffer("obj_ids", obj_ids.detach().to(torch.long, copy=True))

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_points(
        cls,
        points: Sequence[Tensor | np.ndarray],
        names: Sequence[str] | None = None,
        *,
        num_points: int = 1024,
        unit: str = "m",
        symmetric: Sequence[bool] | None = None,
        symmetries: Sequence[Sequence[np.ndarray] | None] | None = None,
        obj_ids: Sequence[int] | None = None,
        diameters: Sequence[float] | None = None,
        seed: int = 0,
    ) -> ObjectSet:
        """Build from one point array ``(P_i, 3)`` per object, resampled to ``num_points`` points.

        Args:
            points: per object, its surface points in ``unit``.
            names: per object, a name (default ``obj_000001``, ...).
            num_points: points kept per object (a seeded subset, or drawn with replacement when
                an object has fewer).
            unit: ``"m"``, ``"cm"`` or ``"mm"``.
            symmetric: per object, whether it is evaluated with ADD-S.
            symmetries: per object, a list of ``(4, 4)`` model-frame symmetry transforms in
                ``unit`` (the identity is added if missing).
            obj_ids: dataset object ids.
            diameters: per object, its diameter in ``unit`` (computed when not given).
            seed: seed of the resampling.
        """
        scale = _unit_scale(unit)
        arrays = []
        for i, p in enumerate(points):
            a = p.detach().cpu().double().numpy() if isinstance(p, Tensor) else np.asarray(p, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
                raise ValueError(f"points[{i}] must have shape (P, 3) with P > 0, instead got {a.shape}")
            arrays.append(a * scale)
        C = len(arrays)
        if obj_ids is not None:  # a list, an array or a tensor of ids
            obj_ids = [int(i) for i in obj_ids]
        if names is None:
            names = [f"obj_{(obj_ids[i] if obj_ids is not None else i + 1):06d}" for i in range(C)]
        diam = [(max_distance(a) if diameters is None else float(diameters[i]) * scale) for i, a in enumerate(arrays)]
        for name, d in zip(names, diam):
            _check_plausiblemax_distance(name, d, unit)
        sampled = np.stack([_resample(a, num_points, seed + i) for i, a in enumerate(arrays)])
        sym_t, sym_n = _pack_symmetries(symmetries, C, scale)
        sym_flag = None if symmetric is None else torch.tensor([bool(s) for s in symmetric])
        return cls(
            names,
            torch.from_numpy(sampled).float(),
            diameters=torch.tensor(diam, dtype=torch.float32),
            symmetric=sym_flag if sym_flag is not None else (sym_n > 1),
            symmetries=sym_t,
            num_symmetries=sym_n,
            obj_ids=None if obj_ids is None else torch.tensor(list(obj_ids)),
        )

    @classmethod
    def from_meshes(
        cls,
        paths: Sequence[str | os.PathLike],
        *,
        unit: str,
        names: Sequence[str] | None = None,
        num_points: int = 1024,
        symmetric: Sequence[bool] | None = None,
        symmetries: Sequence[Sequence[np.ndarray] | None] | None = None,
        obj_ids: Sequence[int] | None = None,
        seed: int = 0,
    ) -> ObjectSet:
        """Build from mesh files (PLY, OBJ, ... anything ``trimesh`` reads).

        The points are a seeded uniform sample of each mesh's surface.

        Args:
            paths: one mesh file per object.
            unit: the meshes' length unit, ``"m"``, ``"cm"`` or ``"mm"`` (required: BOP meshes are
                in millimetres, most others in metres, and a wrong guess silently scales poses).
            names: per object, a name (default: the file stem).
        """
        import trimesh

        arrays, diam = [], []
        for i, path in enumerate(paths):
            mesh = load_mesh(path)
            pts, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed + i)
            arrays.append(np.asarray(pts, dtype=np.float64))
            diam.append(max_distance(np.asarray(mesh.vertices, dtype=np.float64)))
        if names is None:
            names = [os.path.splitext(os.path.basename(os.fspath(p)))[0] for p in paths]
        return cls.from_points(
            arrays, names, num_points=num_points, unit=unit, symmetric=symmetric,
            symmetries=symmetries, obj_ids=obj_ids, diameters=diam, seed=seed,
        )

    @classmethod
    def from_bop_models(
        cls,
        models_dir: str | os.PathLike,
        *,
        obj_ids: Sequence[int] | None = None,
        num_points: int = 1024,
        continuous_steps: int = 36,
        seed: int = 0,
    ) -> ObjectSet:
        """Build from a BOP ``models/`` (or ``models_eval/``) folder.

        Reads ``models_info.json`` (diameters and symmetries in millimetres) and the meshes
        ``obj_{id:06d}.ply``. Objects with ``symmetries_discrete`` or ``symmetries_continuous``
        are flagged symmetric; continuous symmetries are sampled at ``continuous_steps`` angles and
        composed with the discrete ones (:func:`bop_symmetries`).

        Args:
            models_dir: the folder holding ``models_info.json``.
            obj_ids: the objects to keep, in this order (default: all, sorted).
        """
        import trimesh

        info_path = os.path.join(os.fspath(models_dir), "models_info.json")
        info = _read_json(info_path)
        try:
            available = sorted(int(k) for k in info)
        except ValueError as e:
            raise ValueError(f"{info_path}: keys must be integer obj_ids, instead got {list(info)[:5]}") from e
        ids = available if obj_ids is None else [int(i) for i in obj_ids]
        arrays, diam, syms, names = [], [], [], []
        for i, obj_id in enumerate(ids):
            entry = info.get(str(obj_id))
            if entry is None:
                raise ValueError(f"{info_path}: obj_id {obj_id} has no entry; available: {available}")
            if "diameter" not in entry:
                raise ValueError(f"{info_path}: obj_id {obj_id} has no field 'diameter'")
            mesh_path = os.path.join(os.fspath(models_dir), f"obj_{obj_id:06d}.ply")
            mesh = load_mesh(mesh_path)
            pts, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed + i)
            arrays.append(np.asarray(pts, dtype=np.float64))
            diam.append(float(entry["diameter"]))
            syms.append(bop_symmetries(entry.get("symmetries_discrete", []), entry.get("symmetries_continuous", []),
                                       continuous_steps, f"{info_path}: obj_id {obj_id}"))
            names.append(f"obj_{obj_id:06d}")
        return cls.from_points(
            arrays, names, num_points=num_points, unit="mm", symmetries=syms, obj_ids=ids,
            diameters=diam, seed=seed,
        )

    # ------------------------------------------------------------------ accessors

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_classes(self) -> int:
        """Number of detection classes, background included (``len(self) + 1``)."""
        return len(self.names) + 1

    def label_of(self, name: str) -> int:
        """Detection label (1-based) of the object called ``name``."""
        try:
            return self.names.index(name) + 1
        except ValueError:
            raise ValueError(f"name must be one of {self.names}, instead got {name!r}") from None

    def check_labels(self, labels: Tensor, name: str = "labels") -> Tensor:
        """Raise ``ValueError`` unless every label is an object of this set (``1..C``)."""
        # the integer types torch indexes with (bool and uint8 index as masks, not as labels)
        if labels.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"{name} must be of int64 (or int32) type, instead got {labels.dtype}")
        if labels.numel():
            lo, hi = int(labels.min()), int(labels.max())
            if lo < 1 or hi > len(self):
                raise ValueError(
                    f"{name} must be in [1, {len(self)}] (the object set's labels), instead got values in [{lo}, {hi}]"
                )
        return labels

    def extra_repr(self) -> str:
        return f"names={self.names}, num_points={self.points.shape[1]}"

    # ------------------------------------------------------------------ serialisation

    def get_extra_state(self) -> dict[str, Any]:
        return {"names": list(self.names)}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        names = list(state["names"])
        if len(names) != len(self.names):
            raise ValueError(f"state holds {len(names)} objects, this ObjectSet has {len(self.names)}")
        self.names = names

    def to_dict(self) -> dict[str, Any]:
        """Tensors and plain types only, safe to save and to load with ``weights_only=True``."""
        d: dict[str, Any] = {k: v.detach().cpu().clone() for k, v in self._buffers.items() if v is not None}
        d.pop("corners", None)
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectSet:
        """Inverse of :meth:`to_dict`."""
        missing = [k for k in ("names", "points") if k not in d]
        if missing:
            raise ValueError(f"an ObjectSet dict needs the fields {missing}, instead got {sorted(d)}")
        return cls(
            d["names"], d["points"], diameters=d.get("diameters"), ref_sizes=d.get("ref_sizes"),
            symmetric=d.get("symmetric"), symmetries=d.get("symmetries"),
            num_symmetries=d.get("num_symmetries"), obj_ids=d.get("obj_ids"),
        )

    def with_symmetries(self, symmetries: Sequence[Tensor | np.ndarray | Sequence[np.ndarray] | None]) -> ObjectSet:
        """A copy whose symmetry transforms are ``symmetries`` (one entry per object: ``(S_k, 4, 4)``
        model-frame transforms in metres, or ``None`` for none; the identity is added if missing),
        on this set's device. The ``symmetric`` flags are kept.

        For instance the evaluation's copy of a model's objects with a dataset's symmetries sampled
        as densely as the BOP toolkit samples them (``continuous_steps=BOP_CONTINUOUS_STEPS``),
        while the model keeps the coarser sampling its symmetric loss pays for.
        """
        sym_t, sym_n = _pack_symmetries(
            [None if s is None else [np.asarray(m.detach().cpu().double() if isinstance(m, Tensor) else m)
                                     for m in s] for s in symmetries],
            len(self), 1.0,
        )
        d = self.to_dict()
        d["symmetries"], d["num_symmetries"] = sym_t, sym_n
        return ObjectSet.from_dict(d).to(self.points.device)

    def with_ref_sizes(self, ref_sizes: Tensor) -> ObjectSet:
        """A copy whose depth-prior reference sizes are ``ref_sizes`` ``(C,)`` metres (e.g. fitted
        on a training set so that a zero depth code is the typical depth), on this set's device."""
        d = self.to_dict()
        d["ref_sizes"] = ref_sizes.detach().cpu().float()
        return ObjectSet.from_dict(d).to(self.points.device)


def _unit_scale(unit: str) -> float:
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {sorted(UNITS)}, instead got {unit!r}")
    return UNITS[unit]


def _check_plausiblemax_distance(name: str, diameter_m: float, unit: str) -> None:
    lo, hi = _PLAUSIBLE_DIAMETER_M
    if not lo <= diameter_m <= hi:
        raise ValueError(
            f"object {name!r} has a diameter of {diameter_m:.4g} m with unit={unit!r}, outside the "
            f"plausible range [{lo}, {hi}] m: is the unit right?"
        )


def _pack_symmetries(
    symmetries: Sequence[Sequence[np.ndarray] | None] | None, C: int, scale: float
) -> tuple[Tensor, Tensor]:
    if symmetries is None:
        return torch.eye(4).expand(C, 1, 4, 4).clone(), torch.ones(C, dtype=torch.long)
    if len(symmetries) != C:
        raise ValueError(f"symmetries must have one entry per object ({C}), instead got {len(symmetries)}")
    lists = []
    for i, syms in enumerate(symmetries):
        mats = [np.eye(4)]
        for j, s in enumerate(syms or []):
            m = np.asarray(s, dtype=np.float64)
            if m.shape != (4, 4):
                raise ValueError(f"symmetries[{i}][{j}] must have shape (4, 4), instead got {m.shape}")
            m = m.copy()
            m[:3, 3] *= scale
            if not np.allclose(m, np.eye(4)):
                mats.append(m)
        lists.append(mats)
    S = max(len(m) for m in lists) if lists else 1
    out = torch.eye(4, dtype=torch.float64).expand(C, S, 4, 4).clone()
    for i, mats in enumerate(lists):
        out[i, : len(mats)] = torch.from_numpy(np.stack(mats))
    return out.float(), torch.tensor([len(m) for m in lists], dtype=torch.long)


def _read_json(path: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from e


def load_mesh(path: str | os.PathLike):
    """Load one mesh with trimesh as a single ``trimesh.Trimesh`` (scenes are merged), with a clear
    error for missing or unreadable files."""
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:
        raise ValueError(f"{path}: cannot read mesh ({e})") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: mesh has no faces")
    return mesh
