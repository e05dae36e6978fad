"""Read and write pose estimates in the BOP results format, for submission to the BOP evaluation.

The BOP 2019+ format (``docs/bop_challenge_2019.md`` of the BOP toolkit, read by
``inout.load_bop_results``) is a CSV file with the header ``scene_id,im_id,obj_id,score,R,t,time``
and one estimate per line: ``R`` the 9 entries of ``R_m2c`` row-major, ``t`` the 3 entries of
``t_m2c`` in **millimetres**, both space-separated, ``time`` the seconds the method took for the
whole image (the same on every line of an image; ``-1`` when unknown).

Inside ``torchvision_pose`` translations are metres: :func:`write_bop_results` multiplies them by
1000 and :func:`read_bop_results` divides by 1000. Floats are written with Python's shortest
round-trip representation, so nothing is lost beyond that unit conversion.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchvision_pose._checks import check_rotations
from torchvision_pose.objects import ObjectSet

__all__ = [
    "BOP_RESULTS_HEADER",
    "write_bop_results",
    "read_bop_results",
    "predictions_to_bop_results",
    "bop_results_to_predictions",
]

#: The header line of a BOP 2019 results file.
BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

_FIELDS = ("scene_id", "im_id", "obj_id", "score", "R", "t")


def _as_array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = value.detach().cpu().to(torch.float64).numpy() if isinstance(value, Tensor) else np.asarray(value, np.float64)
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{name} must have shape {shape}, instead got {a.shape}")
    a = a.reshape(shape)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, instead got {a.tolist()}")
    return a


def _as_int(value: Any, name: str) -> int:
    if isinstance(value, Tensor):
        value = value.item()
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, instead got {value!r}")
    return int(value)


def _fmt(x: float) -> str:
    return repr(float(x))


def _check_all_rotations(rotations: list[np.ndarray]) -> None:
    # One check of every row's R (a results file has tens of thousands); on failure, the rows are
    # checked one by one so that the error names the first bad one.
    if not rotations:
        return
    try:
        check_rotations(torch.from_numpy(np.stack(rotations)), "R")
    except ValueError:
        for i, R in enumerate(rotations):
            check_rotations(torch.from_numpy(R)[None], f"results[{i}]['R']")
        raise


def write_bop_results(path: str | os.PathLike, results: Iterable[Mapping[str, Any]]) -> int:
    """Write pose estimates to a BOP results CSV file.

    Args:
        path: the file to write (BOP names them ``METHOD_DATASET-test.csv``).
        results: one dict per estimate with ``scene_id``, ``im_id``, ``obj_id`` (ints), ``score``
            (float), ``R`` ``(3, 3)`` rotation model -> camera, ``t`` ``(3,)`` translation in
            **metres** (written as millimetres), and optionally ``time`` (seconds per image, ``-1``
            when missing).

    Returns:
        the number of estimates written.

    Raises:
        ValueError: a missing field, a wrong shape, a non-finite value, or two estimates of the same
            image with different times (BOP rejects such files).

    Example:
        >>> import tempfile
        >>> est = {"scene_id": 48, "im_id": 1, "obj_id": 2, "score": 0.9, "R": torch.eye(3),
        ...        "t": torch.tensor([0.0, 0.0, 0.75]), "time": 0.1}
        >>> path = os.path.join(tempfile.mkdtemp(), "mine_ycbv-test.csv")
        >>> write_bop_results(path, [est])
        1
        >>> open(path).read().splitlines()[1]
        '48,1,2,0.9,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,0.0 0.0 750.0,0.1'
    """
    lines = [BOP_RESULTS_HEADER]
    times: dict[tuple[int, int], float] = {}
    depths: list[float] = []
    rotations: list[np.ndarray] = []
    for i, res in enumerate(results):
        where = f"results[{i}]"
        if not isinstance(res, Mapping):
            raise TypeError(f"{where} must be a dict, instead got {type(res).__name__}")
        missing = [k for k in _FIELDS if k not in res]
        if missing:
            raise ValueError(f"{where} must have the fields {list(_FIELDS)}, missing {missing}")
        scene_id = _as_int(res["scene_id"], f"{where}['scene_id']")
        im_id = _as_int(res["im_id"], f"{where}['im_id']")
        obj_id = _as_int(res["obj_id"], f"{where}['obj_id']")
        score = float(res["score"].item() if isinstance(res["score"], Tensor) else res["score"])
        if not math.isfinite(score):
            raise ValueError(f"{where}['score'] must be finite, instead got {score}")
        R = _as_array(res["R"], (3, 3), f"{where}['R']")
        rotations.append(R)  # checked below, all at once
        t_mm = _as_array(res["t"], (3,), f"{where}['t']") * 1000.0
        depths.append(float(np.linalg.norm(t_mm)))
        run_time = res.get("time", -1.0)
        run_time = float(run_time.item() if isinstance(run_time, Tensor) else run_time)
        if run_time != -1.0 and not (math.isfinite(run_time) and run_time >= 0):
            raise ValueError(f"{where}['time'] must be a finite number of seconds >= 0 or -1 (unknown), "
                             f"instead got {run_time}")
        previous = times.setdefault((scene_id, im_id), run_time)
        if previous != run_time:
            raise ValueError(
                f"{where}['time'] must equal the time of the other estimates of scene {scene_id} image {im_id} "
                f"(BOP counts the time per image), instead got {run_time} and {previous}"
            )
        lines.append(
            ",".join(
                [
                    str(scene_id),
                    str(im_id),
                    str(obj_id),
                    _fmt(score),
                    " ".join(_fmt(x) for x in R.reshape(-1)),
                    " ".join(_fmt(x) for x in t_mm),
                    _fmt(run_time),
                ]
            )
        )
    _check_all_rotations(rotations)  # BOP would score any matrix
    if depths and float(np.median(depths)) > 50_000.0:
        warnings.warn(
            f"the translations put objects {np.median(depths) / 1000:.4g} units away from the camera once "
            "read as metres: were they given in millimetres? write_bop_results expects metres",
            UserWarning,
            stacklevel=2,
        )
    with open(os.fspath(path), "w") as f:
        f.write("\n".join(lines) + "\n")
    return len(lines) - 1


def read_bop_results(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a BOP results CSV file (the header line is optional, as in the BOP toolkit).

    Returns:
        one dict per line: ``scene_id``, ``im_id``, ``obj_id`` (int), ``score``, ``time`` (float),
        ``R`` ``(3, 3)`` float64 tensor, ``t`` ``(3,)`` float64 tensor in **metres**.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a line without 7 comma-separated fields, or with a malformed number; the
            message gives the line number.

    Example:
        >>> import tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "r.csv")
        >>> _ = write_bop_results(path, [{"scene_id": 1, "im_id": 2, "obj_id": 3, "score": 1.0,
        ...                               "R": torch.eye(3), "t": torch.tensor([0.1, 0.0, 1.0])}])
        >>> read_bop_results(path)[0]["t"]
        tensor([0.1000, 0.0000, 1.0000], dtype=torch.float64)
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: file not found")
    out: list[dict[str, Any]] = []
    with open(path) as f:
        for line_no, line in enumerate(f, start=1):
            line = line.strip()
            if not line or (line_no == 1 and line.replace(" ", "") == BOP_RESULTS_HEADER):
                continue
            fields = line.split(",")
            if len(fields) != 7:
                raise ValueError(
                    f"{path}:{line_no}: a line must have 7 comma-separated fields, instead got {len(fields)}"
                )
            try:
                R = [float(x) for x in fields[4].split()]
                t = [float(x) for x in fields[5].split()]
                row = {
                    "scene_id": int(fields[0]),
                    "im_id": int(fields[1]),
                    "obj_id": int(fields[2]),
                    "score": float(fields[3]),
                    "time": float(fields[6]),
                }
            except ValueError as e:
                raise ValueError(f"{path}:{line_no}: malformed number ({e})") from e
            if len(R) != 9 or len(t) != 3:
                raise ValueError(
                    f"{path}:{line_no}: R must have 9 values and t 3 values, instead got {len(R)} and {len(t)}"
                )
            bad = [k for k, v in (("score", [row["score"]]), ("R", R), ("t", t)) if not all(map(math.isfinite, v))]
            if bad:  # float() reads "nan" and "inf"
                raise ValueError(f"{path}:{line_no}: {' and '.join(bad)} must be finite, instead got "
                                 f"{'; '.join(fields[i] for i, k in ((3, 'score'), (4, 'R'), (5, 't')) if k in bad)}")
            row["R"] = torch.tensor(R, dtype=torch.float64).reshape(3, 3)
            row["t"] = torch.tensor(t, dtype=torch.float64) / 1000.0
            out.append(row)
    return out


def predictions_to_bop_results(
    predictions: Mapping[str, Tensor], objects: ObjectSet, *, scene_id: int, im_id: int, time: float = -1.0
) -> list[dict[str, Any]]:
    """Turn one image's model outputs into BOP result rows (labels become the objects' ``obj_ids``).

    Args:
        predictions: ``labels`` ``(N,)``, ``scores`` ``(N,)``, ``rotations`` ``(N, 3, 3)``,
            ``translations`` ``(N, 3)`` metres.
        objects: the object set whose ``obj_ids`` the labels refer to (label ``k + 1`` is object
            ``k``).
        scene_id, im_id: the BOP image.
        time: seconds the method took for this image (``-1`` when unknown).

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(100, 3) * 0.1], num_points=16, obj_ids=[5])
        >>> rows = predictions_to_bop_results({"labels": torch.tensor([1]), "scores": torch.tensor([0.5]),
        ...     "rotations": torch.eye(3)[None], "translations": torch.zeros(1, 3)}, objs, scene_id=1, im_id=7)
        >>> rows[0]["obj_id"], rows[0]["im_id"]
        (5, 7)
    """
    for key in ("labels", "scores", "rotations", "translations"):
        if key not in predictions:
            raise ValueError(f"predictions must have the key {key!r}, instead got keys {sorted(predictions)}")
    labels = objects.check_labels(predictions["labels"], "predictions['labels']").detach().cpu()
    n = labels.shape[0]
    for key, shape in (("scores", (n,)), ("rotations", (n, 3, 3)), ("translations", (n, 3))):
        if tuple(predictions[key].shape) != shape:
            raise ValueError(
                f"predictions[{key!r}] must have shape {shape}, instead got {tuple(predictions[key].shape)}"
            )
    obj_ids = objects.obj_ids.detach().cpu()[labels - 1].tolist()
    scores = predictions["scores"].detach().cpu().double()
    R = predictions["rotations"].detach().cpu().double()
    t = predictions["translations"].detach().cpu().double()
    return [
        {
            "scene_id": int(scene_id),
            "im_id": int(im_id),
            "obj_id": int(obj_ids[i]),
            "score": float(scores[i]),
            "R": R[i],
            "t": t[i],
            "time": float(time),
        }
        for i in range(n)
    ]


def bop_results_to_predictions(
    results: Iterable[Mapping[str, Any]], objects: ObjectSet
) -> dict[tuple[int, int], dict[str, Tensor]]:
    """Group BOP result rows into per-image prediction dicts for :class:`~torchvision_pose.metrics.PoseEvaluator`.

    Returns:
        ``{(scene_id, im_id): {"labels", "scores", "rotations", "translations"}}`` with float64
        poses in metres and labels from the objects' ``obj_ids``; rows keep their file order.

    Raises:
        ValueError: an ``obj_id`` that is not in ``objects.obj_ids``.

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(100, 3) * 0.1], num_points=16, obj_ids=[5])
        >>> rows = [{"scene_id": 1, "im_id": 7, "obj_id": 5, "score": 0.5, "R": torch.eye(3), "t": torch.zeros(3)}]
        >>> bop_results_to_predictions(rows, objs)[(1, 7)]["labels"]
        tensor([1])
    """
    label_of = {int(o): k + 1 for k, o in enumerate(objects.obj_ids.tolist())}
    grouped: dict[tuple[int, int], list[Mapping[str, Any]]] = {}
    for i, r in enumerate(results):
        if int(r["obj_id"]) not in label_of:
            raise ValueError(f"results[{i}]['obj_id'] must be one of {sorted(label_of)}, instead got {r['obj_id']}")
        grouped.setdefault((int(r["scene_id"]), int(r["im_id"])), []).append(r)
    out = {}
    for key, rows in grouped.items():
        out[key] = {
            "labels": torch.tensor([label_of[int(r["obj_id"])] for r in rows], dtype=torch.long),
            "scores": torch.tensor([float(r["score"]) for r in rows], dtype=torch.float64),
            "rotations": torch.stack([torch.as_tensor(r["R"], dtype=torch.float64).reshape(3, 3) for r in rows]),
            "translations": torch.stack([torch.as_tensor(r["t"], dtype=torch.float64).reshape(3) for r in rows]),
        }
    return out
