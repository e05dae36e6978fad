"""The training loop, as functions of explicit objects (model, optimizer, scheduler, loader).

* :func:`build_optimizer`, :func:`build_lr_scheduler` (linear warm-up, then multi-step or
  cosine decay, per optimizer step; :func:`lr_factor` is the pure schedule);
* :func:`resolve_amp_dtype`, :func:`make_grad_scaler` (bf16 needs no scaler; fp16 on GPU does);
* :func:`train_step`: forward, loss reduction across ranks, the non-finite check, backward,
  clipping, step;
* :func:`fit`: epochs of :class:`~torchvision_pose.engine.data.EpochSampler` order from any
  step, with logging, periodic evaluation and checkpoint callbacks.

The model computes its own losses: ``model(images, targets)`` returns a dict of scalar losses
(torchvision's detection convention) and the loop minimises their sum.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from torchvision_pose.engine.data import EpochSampler, batch_to_device
from torchvision_pose.engine.distributed import DistInfo, gather_objects, reduce_mean
from torchvision_pose.engine.errors import NonFiniteLossError
from torchvision_pose.engine.run_log import ProgressBar, RunLog

__all__ = [
    "flush_subnormals_to_zero",
    "subnormals_flushed",
    "build_optimizer",
    "lr_factor",
    "build_lr_scheduler",
    "resolve_amp_dtype",
    "make_grad_scaler",
    "autocast",
    "train_step",
    "StepResult",
    "FitResult",
    "fit",
]


def flush_subnormals_to_zero() -> bool:
    """Make this process's CPU arithmetic flush subnormal floats (below ~1.2e-38) to zero.

    Sharp softmax attention fills a non-local block's weights and gradients with subnormals, which
    x86 CPUs process tens of times slower than normal floats: a pose-only training step on this
    project's CPU grew from 1.4 to 4.6 s within 100 steps. :class:`~torchvision_pose.ops.NonLocalBlock2d`
    keeps its own attention clear of them (its ``floor_affinities``); this flag is the process-wide
    guard for any other layer. Flushing them changes results by less than 1e-38 per value. The setting is per
    thread and threads inherit it when they start, so ``tvpose`` calls this before any parallel
    work; :func:`~torchvision_pose.engine.run.train` does it for the run and restores the previous
    mode afterwards (which covers its own thread and the threads started meanwhile). No effect on
    GPU kernels.

    Returns:
        whether the CPU supports it (``torch.set_flush_denormal``).
    """
    return bool(torch.set_flush_denormal(True))


def subnormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal floats to zero (1e-30 * 1e-10 gives 0)."""
    return bool((torch.tensor([1e-30]) * torch.tensor([1e-10]))[0] == 0)


def build_optimizer(params: Iterable[nn.Parameter], *, name: str = "sgd", lr: float = 0.01, momentum: float = 0.9,
                    weight_decay: float = 1e-4) -> torch.optim.Optimizer:
    """SGD (with momentum) or AdamW (``momentum`` is beta1) over the parameters that require
    gradients.

    Example:
        >>> opt = build_optimizer(nn.Linear(2, 2).parameters(), name="adamw", lr=1e-3)
        >>> type(opt).__name__
        'AdamW'
    """
    trainable = [p for p in params if p.requires_grad]
    if not trainable:
        raise ValueError("no parameter requires a gradient: check --trainable and the model's frozen layers")
    if name == "sgd":
        return torch.optim.SGD(trainable, lr=lr, momentum=momentum, weight_decay=weight_decay)
    if name == "adamw":
        return torch.optim.AdamW(trainable, lr=lr, betas=(momentum, 0.999), weight_decay=weight_decay)
    raise ValueError(f"optimizer must be 'sgd' or 'adamw', instead got {name!r}")


def lr_factor(step: int, *, total_steps: int, schedule: str = "multistep", warmup_iters: int = 0,
              warmup_factor: float = 0.001, milestones: Sequence[float] = (0.67, 0.89), gamma: float = 0.1) -> float:
    """The learning-rate multiplier at optimizer step ``step`` (0-based).

    A linear warm-up from ``warmup_factor`` to 1 over ``warmup_iters`` steps (capped at a tenth
    of the run), then ``"constant"``, ``"multistep"`` (times ``gamma`` at each milestone, given as
    fractions of ``total_steps``) or ``"cosine"`` (from 1 to 0 at ``total_steps``).

    Example:
        >>> [round(lr_factor(s, total_steps=10, schedule="multistep", milestones=[0.5]), 3) for s in (0, 4, 5)]
        [1.0, 1.0, 0.1]
    """
    if schedule not in ("constant", "multistep", "cosine"):
        raise ValueError(f"schedule must be 'constant', 'multistep' or 'cosine', instead got {schedule!r}")
    warm = min(warmup_iters, total_steps // 10)
    factor = 1.0
    if schedule == "multistep":
        factor = gamma ** sum(step >= round(m * total_steps) for m in milestones)
    elif schedule == "cosine":
        start = warm
        span = max(total_steps - start, 1)
        progress = min(max(step - start, 0) / span, 1.0)
        factor = 0.5 * (1.0 + math.cos(math.pi * progress))
    if step < warm:
        alpha = step / warm
        factor *= warmup_factor * (1 - alpha) + alpha
    return factor


def build_lr_scheduler(optimizer: torch.optim.Optimizer, *, total_steps: int, schedule: str = "multistep",
                       warmup_iters: int = 0, warmup_factor: float = 0.001,
                       milestones: Sequence[float] = (0.67, 0.89),
                       gamma: float = 0.1) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-step ``LambdaLR`` of :func:`lr_factor` (its ``state_dict`` is plain numbers, and
    restoring it continues the same schedule)."""
    lr_factor(0, total_steps=total_steps, schedule=schedule)  # validates the name
    milestones = tuple(milestones)

    def factor(step: int) -> float:
        return lr_factor(step, total_steps=total_steps, schedule=schedule, warmup_iters=warmup_iters,
                         warmup_factor=warmup_factor, milestones=milestones, gamma=gamma)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# ------------------------------------------------------------------------------------ AMP


def resolve_amp_dtype(device: torch.device, amp: bool, amp_dtype: str = "auto") -> torch.dtype | None:
    """The autocast dtype for ``--amp``/``--amp-dtype`` on ``device`` (``None``: no autocast).

    GPUs use bf16 where supported (``auto``) or fp16; the CPU supports bf16 only.
    """
    if not amp:
        return None
    if amp_dtype not in ("auto", "bf16", "fp16"):
        raise ValueError(f"amp_dtype must be 'auto', 'bf16' or 'fp16', instead got {amp_dtype!r}")
    if device.type == "cuda":
        if amp_dtype == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if amp_dtype == "bf16" else torch.float16
    if device.type == "cpu":
        if amp_dtype == "fp16":
            raise ValueError("amp_dtype 'fp16' needs a GPU; on the CPU use bf16 (--amp-dtype bf16 or auto)")
        return torch.bfloat16
    raise ValueError(f"AMP is supported on cuda and cpu devices, instead got {device}")


def make_grad_scaler(device: torch.device, amp_dtype: torch.dtype | None) -> torch.amp.GradScaler | None:
    """A gradient scaler for fp16 autocast (bf16 and fp32 need none)."""
    if amp_dtype == torch.float16:
        return torch.amp.GradScaler(device.type)
    return None


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """``torch.autocast`` for ``dtype``, or a no-op context when ``dtype`` is ``None``."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


# ------------------------------------------------------------------------------- one step


@dataclass
class StepResult:
    """Losses of one step, averaged over ranks, and the terms that were not finite."""

    losses: dict[str, float]
    nonfinite: list[str]
    local_nonfinite: list[str]
    grad_norm: float | None = None


def train_step(
    model: nn.Module,
    images: Sequence[torch.Tensor],
    targets: Sequence[Mapping[str, Any]],
    optimizer: torch.optim.Optimizer,
    *,
    scaler: torch.amp.GradScaler | None = None,
    amp_dtype: torch.dtype | None = None,
    clip_grad_norm: float | None = None,
    dist: DistInfo = DistInfo(),
) -> StepResult:
    """One optimizer step on a batch already on the model's device.

    The loss terms are averaged over ranks *before* the backward pass, so every rank sees the
    same values: when a term is NaN/inf on any rank, every rank returns without stepping (the
    caller stops the run) and no collective is left waiting.
    """
    device = images[0].device if images else torch.device("cpu")
    with autocast(device, amp_dtype):
        loss_dict = model(list(images), list(targets))
    if not isinstance(loss_dict, Mapping) or not loss_dict:
        raise TypeError(f"the model must return a dict of losses in training mode, instead got "
                        f"{type(loss_dict).__name__}")
    local_bad = [k for k, v in loss_dict.items() if not bool(torch.isfinite(v.detach()).all())]
    losses = reduce_mean({k: v.detach().float() for k, v in loss_dict.items()}, dist)
    bad = [k for k, v in losses.items() if not math.isfinite(v)]
    if bad:
        return StepResult(losses, bad, local_bad)
    total = sum(v.float() for v in loss_dict.values())
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(total).backward()
    else:
        total.backward()
    grad_norm = None
    if clip_grad_norm is not None:
        if scaler is not None:
            scaler.unscale_(optimizer)
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, clip_grad_norm))
        if scaler is None and not math.isfinite(grad_norm):
            # Finite losses, a NaN/inf gradient (a backward overflow, a bad custom op): clipping
            # would spread it into every gradient and the step into every weight. The gradients
            # are all-reduced, so every rank sees the same norm and stops alike. (A GradScaler
            # skips such steps itself and lowers its scale: that is how float16 training goes on.)
            # Without clipping the norm is not computed (it would cost a second device sync per
            # step); weights that a bad gradient made non-finite are caught before the next
            # evaluation or checkpoint (fit), or by the next step's loss.
            optimizer.zero_grad(set_to_none=True)
            return StepResult(losses, ["gradient"], ["gradient"], grad_norm)
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    return StepResult(losses, [], [], grad_norm)


def _check_finite_parameters(model: nn.Module, step: int, lr: float) -> None:
    """Refuse to evaluate or checkpoint weights that became non-finite (too large a step, or a
    NaN gradient unclipped): the last good checkpoint and evaluation must stay what they were."""
    named = list(model.named_parameters())
    if not named:
        return
    finite = torch.stack([torch.isfinite(p.detach()).all() for _, p in named]).tolist()  # one device sync
    bad = [name for (name, _), ok in zip(named, finite) if not ok]
    if bad:
        shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        raise NonFiniteLossError(
            f"the model's parameters became non-finite at step {step} ({shown}; lr {lr:.3g}): neither an "
            f"evaluation nor the checkpoint of this step was made; the last checkpoint is as it was",
            terms=["parameters"], step=step, diagnostic=None,
        )


# --------------------------------------------------------------------------------- the loop


@dataclass
class FitResult:
    """What :func:`fit` did: the last step, its losses, the last evaluation, and step times."""

    step: int
    losses: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    step_times: list[float] = field(default_factory=list)
    #: True while ``on_checkpoint`` saves a step before that step's evaluation has run.
    evaluation_pending: bool = False

    @property
    def mean_step_time(self) -> float:
        """Mean seconds per step, the first two (warm-up) steps excluded when there are more."""
        times = self._timed_steps()
        return sum(times) / len(times) if times else float("nan")

    def _timed_steps(self) -> list[float]:
        return self.step_times[2:] if len(self.step_times) > 4 else self.step_times

    def step_time_record(self, earlier: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
        """The step times as a checkpoint stores them, ``{"steps": n, "mean_s": seconds}``
        (warm-up steps excluded as in :attr:`mean_step_time`), merged with ``earlier``, the record
        of the part of the run before a resume; ``None`` when no step was timed.

        Example:
            >>> FitResult(step=3, step_times=[1.0, 2.0]).step_time_record({"steps": 2, "mean_s": 3.0})
            {'steps': 4, 'mean_s': 2.25}
        """
        times = self._timed_steps()
        steps, total = len(times), sum(times)
        if earlier and earlier.get("steps"):
            steps += int(earlier["steps"])
            total += int(earlier["steps"]) * float(earlier["mean_s"])
        return {"steps": steps, "mean_s": total / steps} if steps else None


def _write_diagnostic(folder: Path, step: int, rank: int, losses: Mapping[str, float], bad: Sequence[str],
                      images: Sequence[torch.Tensor], targets: Sequence[Mapping[str, Any]], lr: float) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"nonfinite_step{step:07d}_rank{rank}.pt"
    torch.save({
        "step": step, "rank": rank, "lr": lr, "nonfinite_terms": list(bad),
        "losses": {k: float(v) for k, v in losses.items()},
        "images": [im.detach().cpu() for im in images],
        "targets": [{k: (v.detach().cpu() if isinstance(v, torch.Tensor) else v) for k, v in t.items()}
                    for t in targets],
    }, path)
    return str(path)


def fit(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    loader: DataLoader,
    sampler: EpochSampler,
    *,
    total_steps: int,
    start_step: int = 0,
    device: torch.device = torch.device("cpu"),
    dist: DistInfo = DistInfo(),
    scaler: torch.amp.GradScaler | None = None,
    amp_dtype: torch.dtype | None = None,
    clip_grad_norm: float | None = None,
    log: RunLog | None = None,
    log_every: int = 10,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[int, FitResult], None] | None = None,
    eval_every: int = 0,
    on_evaluate: Callable[[int], dict[str, float]] | None = None,
    diagnostic_dir: str | os.PathLike | None = None,
    progress: bool = True,
    metrics: Mapping[str, float] | None = None,
    losses: Mapping[str, float] | None = None,
    evaluate_first: bool = False,
) -> FitResult:
    """Train from ``start_step`` to ``total_steps`` optimizer steps.

    Step ``s`` (0-based) uses batch ``s mod B`` of epoch ``s // B`` (``B`` =
    ``sampler.batches_per_epoch``), so a run restarted at ``start_step`` with restored model,
    optimizer, scheduler and RNG states continues exactly as an uninterrupted one.

    ``on_evaluate(step)`` runs every ``eval_every`` steps and at the end (all ranks; returns
    scalar metrics); ``on_checkpoint(step, result)`` (``result`` the :class:`FitResult` so far: last
    losses, last metrics, step times) runs every ``checkpoint_every`` steps and at the end (all
    ranks; it writes on rank 0); at a step that also evaluates, once before the evaluation (so that
    a failing one loses no weights; ``result.evaluation_pending`` is then True) and once after it
    (with its metrics). ``metrics``: a resumed run's last evaluation, the result's metrics until
    the next one (as an uninterrupted run's checkpoints hold it); ``losses``: its last step's losses,
    likewise until the next step. ``evaluate_first``: the resumed
    checkpoint was saved before its step's evaluation finished, so that evaluation runs (and the
    checkpoint is saved again) before training goes on, also when no step is left.

    Raises:
        NonFiniteLossError: a loss term became NaN/inf; the rank(s) where it did saved the batch
            and the loss values to ``diagnostic_dir``, and no step was taken with it.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, instead got {total_steps}")
    per_epoch = sampler.batches_per_epoch
    step = start_step
    result = FitResult(step=step, losses=dict(losses or {}), metrics=dict(metrics or {}))
    bar = ProgressBar(total_steps, initial=min(step, total_steps), enabled=progress and dist.is_main,
                      echo=dist.is_main)
    global_batch = sampler.batch_size * dist.world_size
    try:
        if evaluate_first and on_evaluate is not None:
            result.metrics = on_evaluate(step)
            if result.metrics:
                bar.write(f"step {step} (its evaluation, left by the interrupted run): "
                          + ", ".join(f"{k} {v:.4g}" for k, v in result.metrics.items()))
            if on_checkpoint is not None:
                on_checkpoint(step, result)
        model.train()
        while step < total_steps:
            epoch, start_batch = divmod(step, per_epoch)
            sampler.set_epoch(epoch, start_batch)
            t_last = time.perf_counter()
            for images, targets in loader:
                images, targets = batch_to_device(images, targets, device)
                out = train_step(model, images, targets, optimizer, scaler=scaler, amp_dtype=amp_dtype,
                                 clip_grad_norm=clip_grad_norm, dist=dist)
                lr = optimizer.param_groups[0]["lr"]
                if out.nonfinite:
                    diag = None
                    if out.local_nonfinite and diagnostic_dir is not None:
                        diag = _write_diagnostic(Path(diagnostic_dir), step, dist.rank, out.losses,
                                                 out.local_nonfinite, images, targets, lr)
                    paths = [p for p in gather_objects(diag, dist) if p]
                    where = f"; the batch and loss values were saved to {', '.join(paths)}" if paths else ""
                    if out.nonfinite == ["gradient"]:
                        values = ", ".join(f"{k}={v:.4g}" for k, v in out.losses.items())
                        what = (f"the gradient became non-finite (norm {out.grad_norm}) at step {step} (epoch "
                                f"{epoch}, lr {lr:.3g}) though every loss term was finite ({values})")
                    else:
                        values = ", ".join(f"{k}={out.losses[k]}" for k in out.nonfinite)
                        what = (f"loss term{'s' if len(out.nonfinite) > 1 else ''} {', '.join(out.nonfinite)} "
                                f"became non-finite ({values}) at step {step} (epoch {epoch}, lr {lr:.3g})")
                    raise NonFiniteLossError(
                        f"{what}{where}; no update was made with it, and the last checkpoint is as it was",
                        terms=out.nonfinite, step=step, diagnostic=paths[0] if paths else None,
                    )
                scheduler.step()
                step += 1
                now = time.perf_counter()
                dt, t_last = now - t_last, now
                result.step_times.append(dt)
                result.step, result.losses = step, out.losses
                bar.update(out.losses, global_batch / dt if dt > 0 else float("nan"))
                if log is not None and (step % log_every == 0 or step == total_steps):
                    scalars = {**out.losses, "loss": sum(out.losses.values()), "lr": lr,
                               "images_per_s": global_batch / dt if dt > 0 else 0.0}
                    if out.grad_norm is not None:
                        scalars["grad_norm"] = out.grad_norm
                    log.scalars(step, scalars, prefix="train/")
                final = step >= total_steps
                evaluate = on_evaluate is not None and (final or bool(eval_every and step % eval_every == 0))
                save = on_checkpoint is not None and (final or bool(checkpoint_every and step % checkpoint_every == 0))
                if evaluate or save:
                    _check_finite_parameters(model, step, lr)
                if evaluate and save:
                    # First the weights: an evaluation that fails (out of memory, a full disk) must
                    # not lose the step's checkpoint, marked so that a resume evaluates it. Saved
                    # again below, with the new metrics.
                    result.evaluation_pending = True
                    on_checkpoint(step, result)  # type: ignore[misc]
                if evaluate:
                    result.metrics = on_evaluate(step)  # type: ignore[misc]
                    result.evaluation_pending = False
                    model.train()
                    if result.metrics:
                        bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.metrics.items()))
                if save:
                    on_checkpoint(step, result)  # type: ignore[misc]
                t_last = time.perf_counter()  # evaluation and checkpoints are not step time
                if final:
                    break
    finally:
        bar.close()
    return result
