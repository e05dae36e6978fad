"""Reading dataset files (JSON, images, depth maps, masks, MATLAB files) with errors that name the
file, and conversion of decoded arrays to the tensors the datasets return.

Every reader raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a file that
exists but cannot be decoded, and puts the path first in the message.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

# Decoding is the hot path of a data loader; cv2 decodes a 640x480 PNG in a few milliseconds on
# one core. Extensions are tried in this order when an image's file name is looked up by id.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def _missing_or_undecodable(path: str, what: str) -> Exception:
    if not os.path.isfile(path):
        return FileNotFoundError(f"{path}: {what} file not found")
    return ValueError(f"{path}: cannot decode {what} file (corrupt or not an image)")


def read_json(path: str) -> Any:
    """Parse a JSON file; ``FileNotFoundError`` / ``ValueError`` naming ``path`` on failure."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from e


def read_color(path: str) -> np.ndarray:
    """Decode a colour or grey image as ``(H, W, 3)`` uint8 BGR (grey is replicated)."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise _missing_or_undecodable(path, "image")
    return img


def read_depth(path: str) -> np.ndarray:
    """Decode a single-channel depth map (16-bit PNG or float TIFF) as ``(H, W)``, raw units."""
    depth = cv2.imread(path, cv2.IMREAD_ANYDEPTH)
    if depth is None:
        raise _missing_or_undecodable(path, "depth")
    if depth.ndim != 2:
        raise ValueError(f"{path}: depth image must have one channel, instead got shape {depth.shape}")
    return depth


def read_label_image(path: str) -> np.ndarray:
    """Decode a single-channel label or mask image as ``(H, W)`` integers."""
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _missing_or_undecodable(path, "label/mask")
    if img.ndim == 3:
        # A mask saved as RGB(A) by an image editor: all colour channels carry the same value. A
        # colour-coded label image (or a palette PNG, which cv2 expands to colours) does not, and
        # its first channel alone would merge or drop classes.
        colour = img[..., :3]
        differ = (colour != colour[..., :1]).any(axis=-1)
        if differ.any():
            row, col = (int(x) for x in np.argwhere(differ)[0])
            raise ValueError(f"{path}: a label/mask image must hold one value per pixel (a single channel, or "
                             f"equal colour channels), instead its colour channels differ, e.g. at row {row}, "
                             f"column {col}: BGR {colour[row, col].tolist()} (colour-coded labels?)")
        img = img[..., 0]
    return img


def read_mat(path: str, fields: Sequence[str]) -> dict[str, np.ndarray]:
    """Read the named variables of a MATLAB v5 file; ``ValueError`` naming the file and the first
    missing field."""
    import scipy.io

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: file not found")
    try:
        mat = scipy.io.loadmat(path, variable_names=list(fields))
    except Exception as e:  # scipy raises several types for truncated or foreign files
        raise ValueError(f"{path}: cannot read MATLAB file ({type(e).__name__}: {e})") from e
    for field in fields:
        if field not in mat:
            raise ValueError(f"{path}: missing field {field!r}")
    return {k: np.asarray(mat[k]) for k in fields}


def list_images(folder: str) -> dict[int, str]:
    """Map image id -> file name for the files ``NNNNNN.<ext>`` of ``folder`` (empty if absent)."""
    out: dict[int, str] = {}
    try:
        entries = os.listdir(folder)
    except FileNotFoundError:
        return out
    rank = {ext: i for i, ext in enumerate(IMAGE_EXTENSIONS)}
    for name in entries:
        stem, ext = os.path.splitext(name)
        ext = ext.lower()
        if ext in rank and stem.isdigit():
            im_id = int(stem)
            if im_id not in out or rank[ext] < rank[os.path.splitext(out[im_id])[1].lower()]:
                out[im_id] = name
    return out


def bgr_to_tensor(img: np.ndarray) -> Tensor:
    """``(H, W, 3)`` uint8 BGR -> ``(3, H, W)`` float32 RGB in ``[0, 1]``, contiguous."""
    rgb = np.ascontiguousarray(img[..., ::-1].transpose(2, 0, 1))
    return torch.from_numpy(rgb).to(torch.float32).div_(255.0)


Sample = tuple[Tensor, dict[str, Any]]


def load_sample(dataset: str, index: int, count: int, load: Callable[[int], Sample], *, skip_invalid: bool,
                bad: set[int], report: Any, transforms: Callable[[Tensor, dict[str, Any]], Sample] | None) -> Sample:
    """Item ``index`` of ``count``: ``load(i)`` reads item ``i`` from its files, then ``transforms``
    run on it.

    With ``skip_invalid``, an item whose files fail (``FileNotFoundError``, ``ValueError``) is
    added to ``bad``, reported (``report.add_invalid``), warned about and replaced by the next
    loadable one, so that a long training run survives a few corrupt files. Only file errors are
    skipped: an error of ``transforms`` is the transform's, raised as it is (a random transform
    failing now and then must not ban its item for the rest of training).
    """
    if not skip_invalid:
        image, target = load(index)
    else:
        for step in range(count):
            i = (index + step) % count
            if i in bad:
                continue
            try:
                image, target = load(i)
                break
            except (FileNotFoundError, ValueError) as e:
                bad.add(i)
                report.add_invalid("unreadable sample", str(e))
                warnings.warn(f"{dataset}: skipping item {i} ({e}); loading the next item instead", RuntimeWarning,
                              stacklevel=3)
        else:
            raise RuntimeError(f"{dataset}: every one of the {count} items failed to load; see .report")
    if transforms is not None:
        image, target = transforms(image, target)
    return image, target
