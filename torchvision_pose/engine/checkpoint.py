"""Checkpoints: written atomically, read without unpickling arbitrary objects, checked for fit.

A checkpoint is one ``torch.save`` file of tensors and plain types only (so it loads with
``torch.load(..., weights_only=True)``, which refuses any pickled class or function):

======================  ===================================================================
key                     value
======================  ===================================================================
``format``, ``version`` ``"torchvision_pose.checkpoint"``, :data:`FORMAT_VERSION`
``builder``             name of the model builder in :mod:`torchvision_pose.models`
``builder_kwargs``      its keyword arguments (plain types; the ObjectSet is separate)
``objects``             :meth:`ObjectSet.to_dict` of the model's objects
``model``               the model's ``state_dict``
``config``              the run's :meth:`TrainConfig.to_dict` (or ``None``)
``step``, ``epoch``     optimizer steps done, and the epoch the next step belongs to
``optimizer``, ...      ``optimizer``/``scheduler``/``scaler`` state dicts (training only)
``rng``                 per process, the torch/numpy/python RNG states (:func:`capture_rng_state`)
``metrics``, ``losses``  the last evaluation summary and the last step's losses (plain types)
``step_time``           ``{"steps": n, "mean_s": seconds}`` over the whole run, resumes included
                        (absent when unknown)
======================  ===================================================================

A model is rebuilt from ``builder`` + ``builder_kwargs`` + ``objects`` (see
:func:`~torchvision_pose.engine.builders.model_from_checkpoint`), never from a pickled module.
"""

from __future__ import annotations

import errno
import os
import pickle
import random
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchvision_pose import __version__
from torchvision_pose.engine.errors import CheckpointError, IncompatibleCheckpointError
from torchvision_pose.objects import ObjectSet

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "save_checkpoint",
    "remove_stale_temporaries",
    "load_checkpoint",
    "read_checkpoint_config",
    "make_checkpoint",
    "check_compatible",
    "is_architecture_argument",
    "objects_differences",
    "capture_rng_state",
    "restore_rng_state",
]

FORMAT = "torchvision_pose.checkpoint"
FORMAT_VERSION = 1
_REQUIRED = ("format", "version", "builder", "builder_kwargs", "objects", "model")


def make_checkpoint(
    model: torch.nn.Module,
    *,
    builder: str,
    builder_kwargs: Mapping[str, Any],
    objects: ObjectSet,
    config: Mapping[str, Any] | None = None,
    step: int = 0,
    epoch: int = 0,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    scaler: Any = None,
    rng: list[dict[str, Any]] | None = None,
    metrics: Mapping[str, Any] | None = None,
    losses: Mapping[str, float] | None = None,
    step_time: Mapping[str, Any] | None = None,
    train_images: int | None = None,
    evaluation_pending: bool = False,
) -> dict[str, Any]:
    """Assemble the checkpoint dict of a model (a ``DistributedDataParallel`` wrapper is
    unwrapped) and, for training, its optimizer, scheduler, AMP scaler and RNG states, and the
    size of the training split (``train_images``; a resume checks it). ``evaluation_pending``:
    saved just before the step's evaluation, whose result ``metrics`` does not hold yet (a resume
    runs it first).

    Example:
        >>> objs = ObjectSet.from_points([torch.rand(50, 3) * 0.1], names=["cube"], num_points=8)
        >>> ckpt = make_checkpoint(torch.nn.Linear(2, 2), builder="posercnn_resnet18_fpn",
        ...                        builder_kwargs={}, objects=objs)
        >>> ckpt["format"], ckpt["step"]
        ('torchvision_pose.checkpoint', 0)
    """
    module = model.module if hasattr(model, "module") else model
    ckpt: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "torchvision_pose_version": __version__,
        "builder": str(builder),
        "builder_kwargs": _check_plain(dict(builder_kwargs), "builder_kwargs"),
        "objects": objects.to_dict(),
        "model": {k: v.detach().cpu() if isinstance(v, torch.Tensor) else v for k, v in module.state_dict().items()},
        "config": None if config is None else _check_plain(dict(config), "config"),
        "step": int(step),
        "epoch": int(epoch),
        "metrics": None if metrics is None else _check_plain(dict(metrics), "metrics"),
        "losses": None if losses is None else {str(k): float(v) for k, v in losses.items()},
    }
    if step_time is not None:
        ckpt["step_time"] = {"steps": int(step_time["steps"]), "mean_s": float(step_time["mean_s"])}
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        ckpt["scheduler"] = scheduler.state_dict()
    if scaler is not None:
        ckpt["scaler"] = scaler.state_dict()
    if rng is not None:
        ckpt["rng"] = rng
    if train_images is not None:
        ckpt["train_images"] = int(train_images)
    if evaluation_pending:
        ckpt["evaluation_pending"] = True
    return ckpt


def save_checkpoint(checkpoint: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``checkpoint`` to ``path`` atomically: a temporary file in the same folder, flushed
    to disk, then renamed over ``path``. A failure at any point (disk full, killed process)
    leaves the previous file at ``path`` as it was and removes the temporary file.

    Raises:
        CheckpointError: the write failed; the message says whether a previous checkpoint
            survives.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "ckpt.pt"
        >>> save_checkpoint({"step": 1}, path).name
        'ckpt.pt'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path, str(os.getpid()))
    try:
        with open(tmp, "wb") as f:
            torch.save(dict(checkpoint), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        if isinstance(e, OSError):
            reason = "no space left on the device" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            kept = (f"the previous checkpoint {path} is intact" if path.exists()
                    else "no earlier checkpoint exists there")
            raise CheckpointError(f"could not write checkpoint {path}: {reason}; {kept}") from e
        raise
    _fsync_dir(path.parent)
    return path


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete what interrupted :func:`save_checkpoint` calls left beside ``path`` (a process
    killed while writing: ``.{name}.tmp-{pid}``, one checkpoint-sized file per crash); call it
    when a run starts in that folder, before any write of its own. Returns the files removed."""
    path = Path(path)
    prefix = _temporary(path, "").name
    removed = []
    for tmp in path.parent.glob(f"{prefix}*"):
        if tmp.name[len(prefix):].isdigit() and tmp.is_file():
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _temporary(path: Path, pid: str) -> Path:
    # Where save_checkpoint (and RunLog, for metrics.csv) writes before renaming over `path` (one
    # name per writing process), and so what remove_stale_temporaries sweeps.
    return path.with_name(f".{path.name}.tmp-{pid}")


def _fsync_dir(folder: Path) -> None:
    # Makes the rename itself durable; not possible on every platform (Windows), hence best effort.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _exported_program(path: Path) -> str | None:
    """What kind of exported program ``path`` is (a TorchScript archive, an ONNX model), if any."""
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            return None
        # torch.save archives hold data.pkl; TorchScript ones their compiled code and constants
        if any(n.endswith("/constants.pkl") for n in names) or any("/code/" in n for n in names):
            tvpose = any(n.endswith("extra/tvpose.json") for n in names)
            return "a TorchScript program" + (" (a `tvpose export` output)" if tvpose else "")
        return None
    if path.suffix.lower() == ".onnx":
        return "an ONNX model" + (" (a `tvpose export` output)" if path.with_suffix(".json").exists() else "")
    return None


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, without running pickled code.

    The file is read with ``torch.load(..., weights_only=True)``: a file that holds any Python
    object other than tensors and plain containers (a crafted pickle that would run code, or a
    whole pickled ``nn.Module``) is refused.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is corrupt or truncated, holds disallowed objects, or is not a
            ``torchvision_pose`` checkpoint.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder; give the .pt file (e.g. {path / 'checkpoint.pt'})")
    exported = _exported_program(path)
    if exported is not None:
        raise CheckpointError(f"{path} is {exported}, not a training checkpoint: give the run's checkpoint.pt "
                              "(what `tvpose train` writes); the exported file runs on its own (docs/export.md)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        glob = next((line.strip() for line in text.splitlines() if "GLOBAL" in line), None)
        if glob is not None:
            raise CheckpointError(
                f"refused to load checkpoint {path}: it holds Python objects other than tensors and "
                f"plain types, and unpickling them could run arbitrary code ({glob})"
            ) from e
        detail = next((line.strip() for line in text.splitlines() if line.strip().startswith("Unsupported")),
                      _first_line(e))
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a torch.save file; it was not unpickled ({detail})"
        ) from e
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated ({_first_line(e)})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        kind = type(ckpt).__name__ if not isinstance(ckpt, dict) else f"a dict with keys {sorted(map(str, ckpt))[:8]}"
        raise CheckpointError(f"{path} is not a torchvision_pose checkpoint (it holds {kind})")
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the entries {missing}")
    if int(ckpt["version"]) > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {ckpt['version']}, newer than this torchvision_pose "
            f"({__version__}) reads ({FORMAT_VERSION}); upgrade torchvision_pose"
        )
    return ckpt


def read_checkpoint_config(path: str | os.PathLike) -> dict[str, Any] | None:
    """The run configuration stored in a checkpoint (a plain dict, or ``None``), read without
    loading the tensors into memory (``mmap``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        ckpt = load_checkpoint(path)  # raises the detailed error
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        load_checkpoint(path)  # raises the detailed error
    return ckpt.get("config")


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def _check_plain(value: Any, name: str) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _check_plain(v, f"{name}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_check_plain(v, f"{name}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    raise TypeError(f"{name} must hold only tensors and plain types, instead got {type(value).__name__}")


# ------------------------------------------------------------------------------ compatibility


def objects_differences(expected: ObjectSet, actual: ObjectSet, atol: float = 1e-6) -> list[str]:
    """Human-readable differences between two object sets (empty when they are the same)."""
    diffs: list[str] = []
    if list(expected.names) != list(actual.names):
        diffs.append(f"object names {list(actual.names)} instead of {list(expected.names)}")
        return diffs
    for field in ("points", "diameters", "ref_sizes", "symmetric", "obj_ids"):
        a, b = getattr(expected, field), getattr(actual, field)
        if a.shape != b.shape:
            diffs.append(f"{field} of shape {tuple(b.shape)} instead of {tuple(a.shape)}")
        elif a.dtype == torch.bool or not a.is_floating_point():
            if not torch.equal(a, b):
                diffs.append(f"{field} {b.tolist()} instead of {a.tolist()}")
        elif not torch.allclose(a, b, atol=atol, rtol=1e-5):
            if field == "points":
                bad = [expected.names[i] for i in range(len(a)) if not torch.allclose(a[i], b[i], atol=atol)]
                diffs.append(f"model points differ for {bad}")
            else:
                diffs.append(f"{field} {b.tolist()} instead of {a.tolist()}")
    return diffs


# Builder arguments that change training or inference but neither the set and shapes of the
# weights nor the function they compute.
_SETTINGS = frozenset({
    "weights", "weights_backbone", "progress", "trainable_backbone_layers", "min_size", "max_size",
    "image_mean", "image_std", "pose_rois_per_image", "pose_gt_jitter", "pose_jitter_scale", "pose_jitter_shift",
    "pose_loss", "pose_point_weight", "pose_corner_weight", "pose_point_beta", "pose_corner_beta",
    "box_score_thresh", "box_nms_thresh", "box_detections_per_img", "box_fg_iou_thresh", "box_bg_iou_thresh",
    "box_batch_size_per_image", "box_positive_fraction", "bbox_reg_weights",
})


# Architecture arguments added after checkpoints were first written: a checkpoint without one was
# built with this value.
# (Filled in on both sides: a value given explicitly equals the default left unset.)
_ADDED_ARCHITECTURE_DEFAULTS = {"pose_parameterization": "roi", "non_local_scale": False, "pose_roi_output_size": 14,
                               "pose_roi_all_levels": False, "pose_depth_prior": "image"}
# Architecture arguments whose None stands for a value.
_NONE_MEANS = {"pose_roi_output_size": 14}


def is_architecture_argument(name: str) -> bool:
    """Whether a builder argument shapes the model's weights or the function they compute
    (``fpn_out_channels``, ``non_local``, ``rotation_repr``, ``non_local_scale``, ...) rather than
    only how it trains or infers (``rpn_*`` sampling and NMS settings, ``box_*`` thresholds,
    ``pose_loss``, image sizes, ...).

    Example:
        >>> is_architecture_argument("non_local"), is_architecture_argument("rpn_batch_size_per_image")
        (True, False)
    """
    return name not in _SETTINGS and not (name.startswith("rpn_") and name != "rpn_head")


def check_compatible(
    checkpoint: Mapping[str, Any],
    *,
    builder: str | None = None,
    builder_kwargs: Mapping[str, Any] | None = None,
    objects: ObjectSet | None = None,
    source: str = "checkpoint",
) -> None:
    """Raise :class:`IncompatibleCheckpointError` listing every difference between the
    checkpoint's architecture/objects and the expected ones (``None`` skips a check).

    Only arguments that shape the weights are compared (:func:`is_architecture_argument`):
    training and inference settings (RoI sampling, loss, thresholds, image sizes, initial
    weights) may differ, e.g. between a detector stage and a pose-only stage.
    """
    diffs: list[str] = []
    if builder is not None and checkpoint["builder"] != builder:
        diffs.append(f"model builder {checkpoint['builder']!r} instead of {builder!r}")
    if builder_kwargs is not None:
        have = {k: v for k, v in checkpoint["builder_kwargs"].items() if is_architecture_argument(k)}
        want = {k: v for k, v in builder_kwargs.items() if is_architecture_argument(k)}
        for kwargs in (have, want):
            kwargs.update({k: v for k, v in _NONE_MEANS.items() if k in kwargs and kwargs[k] is None})
        for key, default in _ADDED_ARCHITECTURE_DEFAULTS.items():
            if key in want or key in have:
                have.setdefault(key, default)
                want.setdefault(key, default)
        for key in sorted(set(have) | set(want)):
            if key not in have:
                diffs.append(f"builder argument {key} unset instead of {want[key]!r}")
            elif key not in want:
                diffs.append(f"builder argument {key}={have[key]!r} instead of unset")
            elif have[key] != want[key]:
                diffs.append(f"builder argument {key}={have[key]!r} instead of {want[key]!r}")
    if objects is not None:
        stored = ObjectSet.from_dict(checkpoint["objects"])
        diffs.extend(objects_differences(objects, stored))
    if diffs:
        raise IncompatibleCheckpointError(f"{source} does not match: it has " + "; ".join(diffs))
    if builder_kwargs is not None:
        _warn_on_other_normalization(checkpoint["builder_kwargs"], builder_kwargs, source)


# torchvision's GeneralizedRCNNTransform defaults, what an unset image_mean / image_std means.
_NORMALIZATION_DEFAULTS = {"image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]}


def _warn_on_other_normalization(have: Mapping[str, Any], want: Mapping[str, Any], source: str) -> None:
    """The weights fit the inputs they were trained on: other image_mean / image_std are allowed
    (a deliberate change, fine-tuned away), but said, since the weights then see shifted inputs."""
    for key, default in _NORMALIZATION_DEFAULTS.items():
        a = [float(x) for x in (have.get(key) or default)]
        b = [float(x) for x in (want.get(key) or default)]
        if len(a) != len(b) or any(abs(x - y) > 1e-6 for x, y in zip(a, b)):
            warnings.warn(f"{source} was trained with {key}={a}, this model normalizes its images with {b}: its "
                          "weights see shifted inputs until fine-tuned", UserWarning, stacklevel=3)


# ------------------------------------------------------------------------------ RNG states


def capture_rng_state() -> dict[str, Any]:
    """The torch (CPU and CUDA), numpy and python RNG states of this process, as tensors and
    plain types (so they survive ``weights_only`` loading)."""
    version, mt, gauss = random.getstate()
    np_state = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": {"version": int(version), "mt": torch.tensor(mt, dtype=torch.int64), "gauss": gauss},
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"].cpu())
    py = state["python"]
    random.setstate((py["version"], tuple(int(x) for x in py["mt"].tolist()), py["gauss"]))
    npst = state["numpy"]
    np.random.set_state(("MT19937", npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"],
                         npst["cached_gaussian"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        else:
            warnings.warn(f"the checkpoint holds the RNG states of {len(cuda)} CUDA devices, this process sees "
                          f"{torch.cuda.device_count()}: the CUDA random streams restart, so results will differ "
                          f"from an uninterrupted run", RuntimeWarning, stacklevel=2)
