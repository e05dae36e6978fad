"""Export a trained model to TorchScript or ONNX, checked against eager mode.

The exported program is :class:`PoseExportModule`: one image and its intrinsics in, a tuple of
tensors out::

    boxes (N, 4), labels (N,), scores (N,), rotations (N, 3, 3), quaternions (N, 4), translations (N, 3)

(``R_m2c``, ``t_m2c`` in metres, quaternions ``(w, x, y, z)``, as the eager model; labels are
``1..C`` of the ObjectSet, whose names travel in the export's metadata).

TorchScript is produced by ``torch.jit.script`` where the model scripts to a program that can be
saved, else by ``torch.jit.trace`` on an example input (``method="auto"``); the PoseRCNN models
always take the second way, since their pose decoding and loss stay Python calls in a scripted
model (Kornia code TorchScript cannot compile), which cannot be saved. ONNX comes from PyTorch's
TorchScript-based exporter (tracing, opset 17). A traced export may be specific to the example's
image size (the tracer can record size-dependent values of the resize as constants) but not to its
content: the number of detections, boxes and poses are computed by the exported graph. A traced
TorchScript export refuses images of another size (a scripted check around the trace; an ONNX
graph has fixed input sizes). Every export is run on the example and on the example mirrored
with another camera, and compared with eager mode on both, before it is reported as done.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from torchvision_pose._checks import check_intrinsics, check_shape
from torchvision_pose.objects import ObjectSet

__all__ = ["OUTPUT_NAMES", "PoseExportModule", "ExportResult", "ExportError", "export_model", "compare_outputs",
           "example_input"]

OUTPUT_NAMES = ("boxes", "labels", "scores", "rotations", "quaternions", "translations")


class ExportError(RuntimeError):
    """The model could not be exported, or the export does not reproduce eager mode."""


class PoseExportModule(nn.Module):
    """A PoseRCNN as a function of one image: ``(image (3, H, W) float in [0, 1], K (3, 3))`` ->
    ``(boxes, labels, scores, rotations, quaternions, translations)``."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``(boxes, labels, scores, rotations, quaternions, translations)`` of one image."""
        out = self.model([image], intrinsics=[K])
        if isinstance(out, tuple):  # a scripted detection model returns (losses, detections)
            out = out[1]
        d = out[0]
        return d["boxes"], d["labels"], d["scores"], d["rotations"], d["quaternions"], d["translations"]


class _FixedSize(nn.Module):
    """A traced program with the check it cannot hold: images of the size it was traced for (the
    tracer may have recorded size-dependent values of the resize as constants, which would give
    wrong boxes and poses for another size, silently)."""

    def __init__(self, traced: nn.Module, height: int, width: int) -> None:
        super().__init__()
        self.traced = traced
        self.height = height
        self.width = width

    def forward(self, image: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        if image.shape[-2] != self.height or image.shape[-1] != self.width:
            raise RuntimeError(
                "this traced export takes images of " + str(self.width) + "x" + str(self.height) + " pixels (the "
                "example it was traced on), instead got " + str(image.shape[-1]) + "x" + str(image.shape[-2])
                + ": export again with an example of that size (tvpose export --image-size W H)"
            )
        return self.traced(image, K)


_SECOND_INPUT = "a second input (the example mirrored, another K)"


def _second_input(example: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """Another input of the example's size, other content and camera: the image mirrored, the
    focal lengths 1.25 times the example's and the principal point mirrored with it. The check
    on it catches what a trace may have fixed to the example (a number of detections, a camera
    read as Python numbers)."""
    image, K = example
    K2 = K.clone()
    K2[0, 0] *= 1.25
    K2[1, 1] *= 1.25
    K2[0, 2] = (image.shape[-1] - 1) - K[0, 2]
    return torch.flip(image, dims=[-1]).contiguous(), K2


@dataclass
class ExportResult:
    """What :func:`export_model` wrote and how closely it reproduces eager mode."""

    path: Path
    format: str
    method: str
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    num_detections: int = 0
    verified: bool = False
    notes: list[str] = field(default_factory=list)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    # torch.jit warns that it is deprecated and the tracer warns about every Python-side check of
    # a tensor value; the export is verified against eager mode instead.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


class _PlainObjectSet(ObjectSet):
    # The ONNX exporter's tracer takes every state_dict entry for a tensor; the ObjectSet's names
    # (its extra state, a list of strings) are not, and the names live in the metadata instead.
    get_extra_state = nn.Module.get_extra_state
    set_extra_state = nn.Module.set_extra_state


def _without_extra_state(model: nn.Module) -> nn.Module:
    for module in model.modules():
        if type(module) is ObjectSet:
            module.__class__ = _PlainObjectSet
    return model


def compare_outputs(expected: tuple[Tensor, ...], actual: tuple[Tensor, ...]) -> dict[str, float]:
    """Per output, the largest absolute difference (``inf`` when the shapes differ)."""
    diffs = {}
    for name, a, b in zip(OUTPUT_NAMES, expected, actual):
        b = torch.as_tensor(b)
        if tuple(a.shape) != tuple(b.shape):
            diffs[name] = float("inf")
        elif a.numel() == 0:
            diffs[name] = 0.0
        else:
            diffs[name] = float((a.detach().double() - b.detach().double()).abs().max())
    return diffs


def _metadata(objects: ObjectSet, example: tuple[Tensor, Tensor], method: str, fmt: str) -> dict[str, Any]:
    return {
        "format": fmt, "method": method, "inputs": {"image": "(3, H, W) float32 RGB in [0, 1]", "K": "(3, 3) pixels"},
        "outputs": list(OUTPUT_NAMES), "label_names": list(objects.names),
        "obj_ids": [int(i) for i in objects.obj_ids.tolist()],
        "example_image_size": [int(example[0].shape[-2]), int(example[0].shape[-1])],
        "units": {"translations": "m", "boxes": "px", "quaternions": "wxyz"},
    }


def export_model(
    model: nn.Module,
    objects: ObjectSet,
    path: str | os.PathLike,
    example: tuple[Tensor, Tensor],
    *,
    format: str = "torchscript",
    method: str = "auto",
    atol: float = 1e-4,
) -> ExportResult:
    """Export ``model`` (a PoseRCNN in eval mode, on the CPU) and check it on ``example``.

    Args:
        model: the model (not modified: a copy is exported).
        objects: its ObjectSet (names for the metadata).
        path: output file (``.pt``/``.ts`` for TorchScript, ``.onnx``).
        example: ``(image (3, H, W), K (3, 3))``, used for tracing and for the check.
        format: ``"torchscript"`` or ``"onnx"``.
        method: TorchScript only: ``"script"``, ``"trace"`` or ``"auto"`` (script, else trace).
        atol: largest accepted difference to eager mode on the example.

    Raises:
        ExportError: scripting failed with ``method="script"`` (the message says whether compiling
            or saving, and where in the source), the export failed, or its outputs
            differ from eager mode by more than ``atol`` (nothing is left at ``path`` then).
    """
    import copy

    if format not in ("torchscript", "onnx"):
        raise ValueError(f"format must be 'torchscript' or 'onnx', instead got {format!r}")
    if method not in ("auto", "script", "trace"):
        raise ValueError(f"method must be 'auto', 'script' or 'trace', instead got {method!r}")
    if format == "onnx" and method == "script":
        raise ValueError("ONNX export traces the model; method must be 'auto' or 'trace'")
    image, K = example
    check_shape(image, (3, "H", "W"), "example image")
    check_intrinsics(check_shape(K, (3, 3), "example K"), "example K")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = PoseExportModule(copy.deepcopy(model).cpu().eval()).eval()
    image, K = image.cpu().float(), K.cpu().float()
    second = _second_input((image, K))
    with torch.no_grad():
        expected = wrapper(image, K)
        expected_second = wrapper(*second)
    notes: list[str] = []
    tmp = path.with_name(f".{path.name}.tmp")
    if format == "torchscript":
        methods = ["script", "trace"] if method == "auto" else [method]
        for i, m in enumerate(methods):
            try:
                result = _torchscript_attempt(wrapper, (image, K), second, (expected, expected_second), objects, m,
                                              tmp, atol)
                break
            except ExportError as e:
                tmp.unlink(missing_ok=True)
                if i == len(methods) - 1:
                    raise
                notes.append(f"{e}; exported with torch.jit.trace instead, for images of "
                             f"{image.shape[-1]}x{image.shape[-2]} pixels")
        result.path = path
        result.notes = notes + result.notes
    else:
        try:
            import onnx  # noqa: F401  (the exporter writes its protobuf with it)
        except ImportError:
            raise ExportError("ONNX export needs the onnx package (pip install onnx; and onnxruntime to check "
                              "the export against eager mode)") from None
        plain = PoseExportModule(_without_extra_state(copy.deepcopy(wrapper.model))).eval()
        try:
            with _quiet(), torch.no_grad():
                torch.onnx.export(plain, (image, K), str(tmp), dynamo=False, opset_version=17,
                                  input_names=["image", "K"], output_names=list(OUTPUT_NAMES))
        except Exception as e:
            tmp.unlink(missing_ok=True)
            raise ExportError(f"ONNX export failed: {type(e).__name__}: {_first_line(e)}") from e
        try:
            actual = _run_onnx(tmp, image, K, notes)
            actual_second = None if actual is None else _run_onnx(tmp, *second, notes)
        except Exception as e:  # onnxruntime refuses the graph, or fails running it
            tmp.unlink(missing_ok=True)
            raise ExportError(f"the ONNX export does not run in onnxruntime: {type(e).__name__}: "
                              f"{_first_line(e)}") from e
        result = ExportResult(path=path, format=format, method="trace", notes=notes,
                              num_detections=int(expected[0].shape[0]))
        if actual is not None:
            _check(result, expected, actual, atol, tmp)
            _check(result, expected_second, actual_second, atol, tmp, what=_SECOND_INPUT)
        meta = _metadata(objects, (image, K), "trace", format)
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    if result.num_detections == 0:
        result.notes.append("the example gave no detections, so the check compared no poses: pass an image "
                            "with the objects in view (--image and --intrinsics) to check them")
    os.replace(tmp, path)
    return result


def _first_line(e: BaseException) -> str:
    return " ".join(str(e).strip().split())[:400] or type(e).__name__


def _check(result: ExportResult, expected: tuple[Tensor, ...], actual: tuple[Tensor, ...], atol: float,
           tmp: Path, what: str = "the example") -> None:
    diffs = compare_outputs(expected, actual)
    result.max_abs_diff = {k: max(v, result.max_abs_diff.get(k, 0.0)) for k, v in diffs.items()}
    result.verified = True
    bad = {k: v for k, v in diffs.items() if not v <= atol}
    if bad:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"the {result.format} export ({result.method}) does not reproduce eager mode on "
                          f"{what}: largest differences {bad} (tolerance {atol})")


def _torchscript_attempt(wrapper: PoseExportModule, example: tuple[Tensor, Tensor], second: tuple[Tensor, Tensor],
                         expected: tuple[tuple[Tensor, ...], tuple[Tensor, ...]], objects: ObjectSet, method: str,
                         tmp: Path, atol: float) -> ExportResult:
    image, K = example
    name = ("torch.jit.script cannot export the model (compiling)" if method == "script"
            else "torch.jit.trace cannot export the model (tracing)")
    try:
        with _quiet(), torch.no_grad():
            if method == "script":
                exported = torch.jit.script(wrapper)
            else:
                traced = torch.jit.trace(wrapper, example, check_trace=False)
                exported = torch.jit.script(_FixedSize(traced, int(image.shape[-2]), int(image.shape[-1])))
            actual = exported(image, K)
            actual_second = exported(*second)
    except Exception as e:
        raise ExportError(f"{name}: {_first_line(e)}") from e
    result = ExportResult(path=tmp, format="torchscript", method=method, num_detections=int(expected[0][0].shape[0]))
    _check(result, expected[0], actual, atol, tmp)
    _check(result, expected[1], actual_second, atol, tmp, what=_SECOND_INPUT)
    try:
        with _quiet():
            torch.jit.save(exported, str(tmp), _extra_files={"tvpose.json": json.dumps(
                _metadata(objects, example, method, "torchscript"))})
    except Exception as e:
        raise ExportError(f"torch.jit.{method} cannot export the model (saving): {_first_line(e)}") from e
    return result


def _run_onnx(path: Path, image: Tensor, K: Tensor, notes: list[str]) -> tuple[Tensor, ...] | None:
    try:
        import onnxruntime as ort
    except ImportError:
        notes.append("not verified against eager mode: onnxruntime is not installed (pip install onnxruntime)")
        return None
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outputs = session.run(None, {"image": image.numpy(), "K": K.numpy()})
    return tuple(torch.from_numpy(o) for o in outputs)


def example_input(checkpoint: dict[str, Any], objects: ObjectSet, *, image: str | None = None,
                  intrinsics: str | None = None, image_size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
    """An example ``(image, K)`` for tracing and checking an export: the given image file (with
    ``intrinsics``), else random noise of ``image_size`` if given, else the first image of the
    checkpoint's validation split (or, if that cannot be opened, of its training split) when the
    dataset is on disk, else, for a run on synthetic data, random noise of its image size (a run
    on BOP or YCB-Video data not on disk needs ``image`` or ``image_size``)."""
    from torchvision_pose.engine.data import synthetic_intrinsics

    if image is None and intrinsics is not None:
        raise ValueError("--intrinsics describes the camera of --image, instead got no --image (the example would be "
                         "another image with its own camera): give --image too, or leave --intrinsics out")
    if image is not None:
        from torchvision_pose.engine.predict import iter_images, parse_intrinsics

        if intrinsics is None:
            raise ValueError("--image needs --intrinsics (the example's camera)")
        item = next(iter_images(image))
        return item.image.float() / 255.0, parse_intrinsics(intrinsics).for_image(item)
    cfg = checkpoint.get("config") or {}
    if image_size is None:
        root = cfg.get("data") or (str(Path(cfg["output"]) / "data") if cfg.get("output") else None)
        if root and Path(root).is_dir() and cfg.get("dataset") in ("bop", "synthetic", "ycbv"):
            from torchvision_pose.engine.evaluate import open_eval_dataset

            # a split is a folder (BOP, synthetic) or an image set / list file (YCB-Video): opening
            # it is the one test of whether it is there
            for split in dict.fromkeys(s for s in (cfg.get("val_split"), cfg.get("split")) if s):
                try:
                    dataset = open_eval_dataset(cfg["dataset"], root, split, objects)
                except FileNotFoundError:
                    continue
                if len(dataset):
                    img, target = dataset[0]
                    return img, target["intrinsics"]
        if cfg.get("dataset", "synthetic") != "synthetic":
            # noise of the synthetic size would trace a model of another dataset on the wrong size
            raise ValueError(f"no example image: the run's {cfg['dataset']} data ({root}) is not on disk here; give "
                             "--image with --intrinsics (an image of the size the export will see), or "
                             "--image-size W H")
        image_size = tuple(cfg.get("synthetic_size") or (0, 0))  # type: ignore[assignment]
        if not all(image_size):
            raise ValueError("no example image: give --image with --intrinsics, or --image-size W H")
    w, h = image_size
    g = torch.Generator().manual_seed(0)
    return torch.rand(3, h, w, generator=g), torch.tensor(synthetic_intrinsics(w, h))
