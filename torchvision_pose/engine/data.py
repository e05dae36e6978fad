"""Datasets and data loaders of a run, with a data order and augmentation that resume exactly.

Determinism does not depend on the number of workers, on the number of processes or on where a
run was interrupted:

* :class:`EpochSampler` draws each epoch's permutation from ``(seed, epoch)`` alone, shards it
  across ranks (rank ``r`` takes positions ``r, r + W, ...``, so ``W`` processes with batch ``b``
  see the same images per step as one process with batch ``W b``), and can start mid-epoch;
* it yields ``(index, sample_seed)`` pairs, and :class:`SeededDataset` loads item ``index`` with
  the torch, numpy and python RNGs seeded by ``sample_seed`` (and restored afterwards), so random
  augmentation of a sample depends only on ``(seed, epoch, index)``.
"""

from __future__ import annotations

import contextlib
import os
import random
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from torchvision_pose.datasets import collate_fn
from torchvision_pose.objects import ObjectSet

__all__ = [
    "DatasetSplits",
    "synthetic_intrinsics",
    "generate_synthetic",
    "open_dataset",
    "train_augmentation",
    "EpochSampler",
    "ShardSampler",
    "SeededDataset",
    "sample_seed",
    "seeded",
    "build_train_loader",
    "build_eval_loader",
    "batch_to_device",
]


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """A 63-bit seed for item ``index`` in ``epoch`` of a run seeded with ``seed``.

    Example:
        >>> sample_seed(0, 1, 2) == sample_seed(0, 1, 2) != sample_seed(0, 2, 2)
        True
    """
    hi, lo = np.random.SeedSequence([seed & 0xFFFFFFFF, epoch, index & 0xFFFFFFFF]).generate_state(2, np.uint32)
    return ((int(hi) << 32) | int(lo)) & ((1 << 63) - 1)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run a block with the CPU torch, numpy and python RNGs seeded by ``seed``, restoring their
    previous states afterwards (so a data-loading process's own random stream is untouched)."""
    torch_state = torch.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    torch.default_generator.manual_seed(seed)
    np.random.seed(seed % (1 << 32))
    random.seed(seed)
    try:
        yield
    finally:
        torch.set_rng_state(torch_state)
        np.random.set_state(np_state)
        random.setstate(py_state)


class SeededDataset(Dataset):
    """Wraps a dataset indexed by :class:`EpochSampler`'s ``(index, sample_seed)`` pairs.

    Example:
        >>> class Noise(Dataset):
        ...     def __len__(self): return 3
        ...     def __getitem__(self, i): return torch.rand(1)
        >>> ds = SeededDataset(Noise())
        >>> bool(ds[(0, 7)] == ds[(0, 7)])
        True
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int]) -> Any:
        if not (isinstance(key, tuple) and len(key) == 2):
            raise TypeError(f"SeededDataset takes (index, sample_seed) keys, instead got {key!r}")
        index, seed = key
        with seeded(seed):
            return self.dataset[index]


class EpochSampler(Sampler[tuple[int, int]]):
    """Per-epoch shuffled, rank-sharded, resumable order of ``num_samples`` items.

    Each epoch holds ``batches_per_epoch`` full batches of ``batch_size`` per rank (the
    remainder is dropped). Call :meth:`set_epoch` before iterating; ``start_batch`` skips the
    batches a resumed run has already consumed, without loading them.

    Args:
        num_samples: dataset length.
        batch_size: items per batch and rank.
        seed: run seed.
        rank, world_size: this process among the data-parallel processes.
        shuffle: draw a fresh permutation per epoch (else the identity order).

    Example:
        >>> s = EpochSampler(10, batch_size=2, seed=0)
        >>> s.set_epoch(0, start_batch=4)
        >>> len(list(s))
        2
    """

    def __init__(self, num_samples: int, *, batch_size: int, seed: int = 0, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True) -> None:
        if num_samples < 1:
            raise ValueError(f"the training dataset must hold at least one image, instead it holds {num_samples}")
        if num_samples < batch_size * world_size:
            raise ValueError(
                f"the training dataset holds {num_samples} images, fewer than one global batch "
                f"(batch_size {batch_size} x {world_size} processes)"
            )
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.epoch = 0
        self.start_batch = 0

    @property
    def batches_per_epoch(self) -> int:
        """Full batches per rank and epoch."""
        return self.num_samples // (self.batch_size * self.world_size)

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch to iterate and the first batch of it to yield."""
        if not 0 <= start_batch <= self.batches_per_epoch:
            raise ValueError(f"start_batch must be in [0, {self.batches_per_epoch}], instead got {start_batch}")
        self.epoch = int(epoch)
        self.start_batch = int(start_batch)

    def order(self, epoch: int) -> list[int]:
        """The global item order of ``epoch`` (before sharding)."""
        if not self.shuffle:
            return list(range(self.num_samples))
        g = torch.Generator().manual_seed(sample_seed(self.seed, epoch, 0xFFFFFFFF))
        return torch.randperm(self.num_samples, generator=g).tolist()

    def __len__(self) -> int:
        return (self.batches_per_epoch - self.start_batch) * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        used = self.batches_per_epoch * self.batch_size * self.world_size
        mine = self.order(self.epoch)[:used][self.rank::self.world_size]
        for i in mine[self.start_batch * self.batch_size:]:
            yield i, sample_seed(self.seed, self.epoch, i)


class ShardSampler(Sampler[tuple[int, int]]):
    """In-order, non-overlapping shard of ``num_samples`` items for evaluation (rank ``r`` takes
    items ``r, r + W, ...``; no item is repeated, so metrics gathered over ranks count each
    image once). Yields ``(index, sample_seed)`` with a per-item seed fixed by ``seed``."""

    def __init__(self, num_samples: int, *, seed: int = 0, rank: int = 0, world_size: int = 1) -> None:
        self.indices = list(range(num_samples))[rank::world_size]
        self.seed = seed

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for i in self.indices:
            yield i, sample_seed(self.seed, 0, i)


def build_train_loader(dataset: Dataset, sampler: EpochSampler, *, workers: int = 0,
                       pin_memory: bool = False) -> DataLoader:
    """A loader of ``(images, targets)`` lists in :class:`EpochSampler` order.

    The loader gets its own ``torch.Generator``, so creating an iterator never draws from the
    global RNG (which the model's RoI sampling uses): a resumed run's global RNG stream matches
    an uninterrupted run's.
    """
    return DataLoader(
        SeededDataset(dataset), batch_size=sampler.batch_size, sampler=sampler, num_workers=workers,
        collate_fn=collate_fn, pin_memory=pin_memory, drop_last=True,
        generator=torch.Generator().manual_seed(sampler.seed), persistent_workers=False,
    )


def build_eval_loader(dataset: Dataset, *, batch_size: int = 1, workers: int = 0, rank: int = 0,
                      world_size: int = 1, seed: int = 0) -> DataLoader:
    """A loader over this rank's shard of ``dataset`` (see :class:`ShardSampler`)."""
    sampler = ShardSampler(len(dataset), seed=seed, rank=rank, world_size=world_size)  # type: ignore[arg-type]
    return DataLoader(SeededDataset(dataset), batch_size=batch_size, sampler=sampler, num_workers=workers,
                      collate_fn=collate_fn, generator=torch.Generator().manual_seed(seed))


def batch_to_device(images: Sequence[torch.Tensor], targets: Sequence[dict[str, Any]],
                    device: torch.device) -> tuple[list[torch.Tensor], list[dict[str, Any]]]:
    """Move a batch's image tensors and target tensors to ``device`` (other target values are
    kept as they are)."""
    non_blocking = device.type == "cuda"
    imgs = [im.to(device, non_blocking=non_blocking) for im in images]
    tgts = [{k: (v.to(device, non_blocking=non_blocking) if isinstance(v, torch.Tensor) else v)
             for k, v in t.items()} for t in targets]
    return imgs, tgts


# ------------------------------------------------------------------------------ datasets


class DatasetSplits:
    """The datasets of a run: ``train`` and ``val`` (``None`` when not evaluated), the ObjectSet
    they are labelled with and the dataset folder they come from (``root``)."""

    def __init__(self, train: Dataset | None, val: Dataset | None, objects: ObjectSet,
                 root: str | os.PathLike | None = None) -> None:
        self.train = train
        self.val = val
        self.objects = objects
        self.root = root


def synthetic_intrinsics(width: int, height: int) -> list[list[float]]:
    """The camera of the synthetic datasets: ``fx = fy = 1.1 width`` (a 48 degree horizontal
    field of view) and the principal point at the image centre (OpenCV pixel centres)."""
    f = 1.1 * width
    return [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]]


def generate_synthetic(root: str | os.PathLike, *, splits: Sequence[tuple[str, int]], width: int, height: int,
                       sampler: str = "tabletop", seed: int = 0, progress: bool = False) -> ObjectSet:
    """Render (or, when already there with the same settings, reuse) a BOP-format dataset of
    the built-in demo objects with one split per ``(name, num_images)``; split ``i`` is seeded
    with ``seed + i`` so the splits hold different scenes.

    Returns:
        the demo objects' :class:`ObjectSet` (names ``bracket``, ``house``, ...; BOP ``obj_ids``
        as written).
    """
    from torchvision_pose.render import demo_meshes, generate_bop_dataset

    K = synthetic_intrinsics(width, height)
    objects = None
    for i, (split, n) in enumerate(splits):
        res = generate_bop_dataset(root, demo_meshes(), num_images=int(n), K=K, width=width, height=height,
                                   split=split, sampler=sampler, seed=seed + i, progress=progress)
        objects = res.objects
    if objects is None:
        raise ValueError("splits must name at least one split")
    return objects


def _ycbv_image_set(root: str, split: str) -> str | None:
    if split in ("all", ""):
        return None
    if split == "data_syn":  # every synthetic frame (a folder, not a list: YCBVideoDataset takes the name)
        return split
    candidate = os.path.join(root, "image_sets", f"{split}.txt")
    if os.path.isfile(candidate):
        return candidate
    if os.path.isfile(split) or os.path.isfile(os.path.join(root, split)):
        return split
    sets = sorted(p.stem for p in Path(root, "image_sets").glob("*.txt")) if os.path.isdir(
        os.path.join(root, "image_sets")) else []
    raise FileNotFoundError(
        f"YCB-Video split {split!r}: neither {candidate} nor a list file {split!r} exists"
        + (f"; image sets there: {sets}" if sets else "") + " ('all' takes every frame, 'data_syn' every synthetic one)"
    )


def open_dataset(kind: str, root: str | os.PathLike, split: str, *, objects: ObjectSet | None = None,
                 transforms: Any = None) -> Dataset:
    """Open one split of a dataset of ``kind`` (``"bop"``, ``"synthetic"``, which is a BOP
    folder, or ``"ycbv"``); ``objects`` labels it (default: the dataset's own models).

    For YCB-Video, ``split`` is an image set of ``root/image_sets`` (``train``, ``keyframe``, ...),
    a list file, or ``"all"``.

    Raises:
        FileNotFoundError: ``root`` or the split does not exist (the message lists what does).
    """
    from torchvision_pose.datasets import BOPDataset, YCBVideoDataset

    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    if kind in ("bop", "synthetic"):
        return BOPDataset(root, split, objects=objects, transforms=transforms)
    if kind == "ycbv":
        return YCBVideoDataset(root, _ycbv_image_set(root, split), objects=objects, transforms=transforms)
    raise ValueError(f"dataset kind must be 'bop', 'synthetic' or 'ycbv', instead got {kind!r}")


def train_augmentation() -> Any:
    """Photometric augmentation of training images (colour jitter, then Gaussian noise).

    Geometric augmentation is left out on purpose: a mirrored image is not a rigid pose of the
    object, and crops change the camera (the datasets' transforms handle that when asked).
    """
    from torchvision_pose.datasets import transforms as T

    return T.Compose([T.ColorJitter(brightness=0.3, contrast=0.3, saturation=0.3, hue=0.02),
                      T.GaussianNoise((0.0, 0.02))])
