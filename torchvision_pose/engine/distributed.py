"""Process-group set-up for ``torchrun`` and the few collectives the engine needs.

The same command runs as one process or under ``torchrun --nproc_per_node N``: torchrun's
environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``) selects
distributed mode, with NCCL when each process has a GPU and Gloo on CPU. Only rank 0 logs and
writes checkpoints; losses and evaluation results are reduced across ranks.

Work that rank 0 does first while the others wait, which can outlast the process group's timeout
(NCCL's default is 10 minutes), such as rendering a synthetic dataset, runs in
:func:`main_process_first`, whose wait has a timeout of its own (:data:`LONG_WAIT_TIMEOUT`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "DistInfo",
    "LONG_WAIT_TIMEOUT",
    "main_process_first",
    "setup_distributed",
    "cleanup_distributed",
    "resolve_device",
    "reduce_mean",
    "gather_objects",
    "broadcast_object",
    "barrier",
    "wrap_ddp",
    "unwrap",
    "broadcast_buffers",
]


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: its rank among ``world_size`` processes and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Whether this process logs and writes files (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether a process group is in use (``world_size > 1``)."""
        return self.world_size > 1


def resolve_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"`` -> ``cuda:LOCAL_RANK`` when a GPU is visible, else ``cpu``; ``"cuda"`` under
    torchrun -> this process's GPU. Raises ``ValueError`` for a device that is not there."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, instead got {name!r}") from e
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but torch sees no CUDA GPU")
        index = local_rank if device.index is None else device.index
        if index >= torch.cuda.device_count():
            raise ValueError(f"device cuda:{index} asked for, but only {torch.cuda.device_count()} GPUs are visible")
        device = torch.device("cuda", index)
    return device


#: How long the other ranks wait for rank 0 in :func:`main_process_first`: a day, for a rank 0
#: rendering a large synthetic dataset. A rank that fails ends the others sooner: torchrun stops
#: every process of the job when one exits with an error.
LONG_WAIT_TIMEOUT = timedelta(hours=24)


def setup_distributed(device: str = "auto") -> DistInfo:
    """Join the process group torchrun describes (if any) and pick this process's device.

    Without torchrun's environment this returns a single-process :class:`DistInfo` and starts
    nothing. A process group the caller started already is used as it is (its backend and
    timeout kept).
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world_size = int(os.environ.get("LOCAL_WORLD_SIZE", str(world_size)))
    if local_world_size > 1 and device.startswith("cuda:"):
        # Every process of the node would take that one GPU, and NCCL fails obscurely on the duplicate.
        raise ValueError(f"device {device!r} names one GPU for all {local_world_size} processes of torchrun on "
                         "this node: use 'cuda' (or 'auto'), which gives each process its LOCAL_RANK's GPU, and "
                         "CUDA_VISIBLE_DEVICES to choose the GPUs")
    dev = resolve_device(device, local_rank)
    if world_size <= 1:
        return DistInfo(device=dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if dist.is_initialized():
        backend = str(dist.get_backend())
    else:
        dist.init_process_group(backend=backend, rank=rank, world_size=world_size)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=dev, backend=backend)


def cleanup_distributed(info: DistInfo, *, wait: bool = True) -> None:
    """Leave the process group (no-op for a single process).

    With ``wait``, all ranks meet at a barrier first: a Gloo rank that tears its group down while
    another is still in its last steps can abort (``terminate called without an active
    exception``). Pass ``wait=False`` when leaving on an error, which the other ranks may never
    reach.
    """
    if info.distributed and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op for a single process)."""
    if info.distributed:
        dist.barrier()


@contextlib.contextmanager
def main_process_first(info: DistInfo, timeout: timedelta = LONG_WAIT_TIMEOUT) -> Iterator[None]:
    """Run the block on rank 0 first, then on the other ranks (for a single process: just run it).

    For work whose result every rank then reads, such as a dataset that rank 0 renders and the
    others only check. The others wait on a Gloo group made for the wait, with ``timeout``
    rather than the default group's (NCCL's is 10 minutes), and removed after it; every rank
    must enter the block. Without Gloo in the build they wait on the default group.

    Example:
        >>> with main_process_first(DistInfo()):
        ...     print("rendered")
        rendered
    """
    if not info.distributed:
        yield
        return
    # new_group is collective: every rank makes it here before rank 0 starts the work.
    group = dist.new_group(backend="gloo", timeout=timeout) if dist.is_gloo_available() else None
    try:
        if not info.is_main:
            dist.barrier(group=group)
        yield
        if info.is_main:
            dist.barrier(group=group)
    finally:
        if group is not None:
            dist.destroy_process_group(group)


def reduce_mean(values: Mapping[str, torch.Tensor | float], info: DistInfo) -> dict[str, float]:
    """The mean over ranks of each scalar in ``values`` (every rank must pass the same keys).

    Example:
        >>> reduce_mean({"loss": torch.tensor(2.0)}, DistInfo())
        {'loss': 2.0}
    """
    keys = sorted(values)
    if not keys:
        return {}
    stacked = torch.stack([torch.as_tensor(values[k], dtype=torch.float64).detach().reshape(()).cpu() for k in keys])
    if info.distributed:
        # NCCL reduces device tensors only; Gloo takes CPU tensors.
        stacked = stacked.to(info.device) if info.backend == "nccl" else stacked
        dist.all_reduce(stacked, op=dist.ReduceOp.SUM)
        stacked = stacked.cpu() / info.world_size
    return {k: float(v) for k, v in zip(keys, stacked.tolist())}


def gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order, on every rank."""
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, info: DistInfo, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank."""
    if not info.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def wrap_ddp(model: nn.Module, info: DistInfo, *, find_unused_parameters: bool = False) -> nn.Module:
    """Wrap ``model`` in ``DistributedDataParallel`` when distributed, else return it as is.

    Frozen parameters (``--trainable``) are ignored by DDP; ``find_unused_parameters`` is needed
    only when a forward pass skips some trainable parameters.
    """
    if not info.distributed:
        return model
    device_ids = [info.device.index] if info.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=device_ids,
                                               find_unused_parameters=find_unused_parameters)


def broadcast_buffers(model: nn.Module, info: DistInfo, src: int = 0) -> None:
    """Copy every buffer of ``model`` (BatchNorm running statistics, ...) from rank ``src`` to the
    other ranks. DDP does so at the start of each training forward only, so after the last step
    each rank holds the statistics of its own batch; an evaluation (or a checkpoint, which holds
    rank 0's) must see one model."""
    if not info.distributed:
        return
    for buffer in unwrap(model).buffers():
        dist.broadcast(buffer.data, src)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` wrapper (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
