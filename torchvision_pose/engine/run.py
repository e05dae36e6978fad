"""A training run from a :class:`~torchvision_pose.engine.config.TrainConfig`, start to finish.

:func:`train` is what ``tvpose train`` calls (under ``torchrun`` too). It sets up the process
group, the datasets (generating the synthetic one if asked), the model, optimizer and schedule,
restores a checkpoint when resuming, and hands explicit objects to
:func:`~torchvision_pose.engine.trainer.fit`. The run folder (``cfg.output``) receives:

* ``config.yaml``: the resolved configuration (keys are the flag names; ``resume`` left out and the
  folders absolute, so that ``tvpose train --config`` with it repeats the run from anywhere);
* ``checkpoint.pt``: the latest checkpoint, replaced atomically (rank 0 only);
* ``metrics.csv`` and ``tensorboard/``: losses, learning rate, throughput, evaluation metrics;
* ``eval/``: the evaluator's JSON, Markdown and curves of the last evaluation;
* ``nonfinite_step*.pt``: a diagnostic, if a loss or the gradient became NaN/inf.
"""

from __future__ import annotations

import json
import os
import random
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchvision_pose.engine import checkpoint as ckpt_io
from torchvision_pose.engine.builders import build_model, load_detector_weights, load_model_weights, rebuild_model
from torchvision_pose.engine.config import RESUME_SAFE_FIELDS, TrainConfig, config_to_yaml
from torchvision_pose.engine.data import (
    DatasetSplits,
    EpochSampler,
    build_train_loader,
    generate_synthetic,
    open_dataset,
    train_augmentation,
)
from torchvision_pose.engine.distributed import (
    DistInfo,
    broadcast_buffers,
    cleanup_distributed,
    gather_objects,
    main_process_first,
    setup_distributed,
    wrap_ddp,
)
from torchvision_pose.engine.errors import CheckpointError, IncompatibleCheckpointError
from torchvision_pose.engine.evaluate import evaluate_model, evaluation_objects, scalar_metrics
from torchvision_pose.engine.run_log import RunLog
from torchvision_pose.engine.trainer import (
    build_lr_scheduler,
    build_optimizer,
    flush_subnormals_to_zero,
    fit,
    make_grad_scaler,
    resolve_amp_dtype,
    subnormals_flushed,
)
from torchvision_pose.objects import ObjectSet

__all__ = ["TrainResult", "train", "resolve_resume_path", "build_datasets", "DEFAULT_EPOCHS", "CHECKPOINT_NAME"]

CHECKPOINT_NAME = "checkpoint.pt"
#: Training length when neither ``epochs`` nor ``iterations`` is given.
DEFAULT_EPOCHS = 12


@dataclass
class TrainResult:
    """What a run produced (on rank 0; other ranks get the same numbers and no files)."""

    output: Path
    checkpoint: Path
    step: int
    total_steps: int
    losses: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    mean_step_time_s: float = float("nan")
    resumed_from: int | None = None
    is_main: bool = True


def resolve_resume_path(cfg: TrainConfig) -> Path | None:
    """The checkpoint ``cfg.resume`` names: ``"last"`` -> ``OUTPUT/checkpoint.pt``."""
    if cfg.resume is None:
        return None
    path = Path(cfg.output) / CHECKPOINT_NAME if cfg.resume == "last" else Path(cfg.resume)
    if not path.exists():
        raise FileNotFoundError(
            f"--resume: no checkpoint at {path} (a run writes OUTPUT/{CHECKPOINT_NAME}; start without "
            f"--resume to begin a new run)"
        )
    return path


def build_datasets(cfg: TrainConfig, dist: DistInfo = DistInfo(), *, objects: ObjectSet | None = None,
                   with_train: bool = True) -> DatasetSplits:
    """The training and validation datasets a configuration asks for.

    A synthetic dataset is rendered by rank 0 into ``cfg.data`` (default ``OUTPUT/data``) while
    the other ranks wait (``main_process_first``: up to a day, not the process group's timeout),
    then reused by later runs with the same settings.
    """
    root = cfg.data
    if cfg.dataset == "synthetic":
        root = root or str(Path(cfg.output) / "data")
        w, h = cfg.synthetic_size
        splits = [(cfg.split, cfg.synthetic_images)]
        if cfg.val_split:
            splits.append((cfg.val_split, cfg.synthetic_test_images or max(4, cfg.synthetic_images // 4)))
        with main_process_first(dist):  # the other ranks then find it there: a quick check
            gen_objects = generate_synthetic(root, splits=splits, width=w, height=h, sampler=cfg.synthetic_sampler,
                                             seed=cfg.seed, progress=cfg.progress and dist.is_main)
        objects = objects if objects is not None else gen_objects
    assert root is not None  # validated by TrainConfig
    train_ds = None
    if with_train:
        train_ds = open_dataset(cfg.dataset, root, cfg.split, objects=objects,
                                transforms=train_augmentation() if cfg.augment else None)
        objects = objects if objects is not None else train_ds.objects  # type: ignore[attr-defined]
    val_ds = None
    if cfg.val_split:
        val_ds = open_dataset(cfg.dataset, root, cfg.val_split, objects=objects)
        objects = objects if objects is not None else val_ds.objects  # type: ignore[attr-defined]
    if objects is None:
        raise ValueError("no dataset to take the objects from: give a training split or a val_split")
    return DatasetSplits(train_ds, val_ds, objects, root)


def _read_init(path: str) -> tuple[dict[str, Any] | None, dict[str, torch.Tensor] | None]:
    """``--init``: a tvpose checkpoint, or the ``state_dict`` of a torchvision Faster R-CNN (a
    file of ``torch.save(model.state_dict())``, or a dict holding it under ``"model"``)."""
    try:
        return ckpt_io.load_checkpoint(path), None
    except CheckpointError as e:
        if "is not a torchvision_pose checkpoint" not in str(e):
            raise
    state = torch.load(path, map_location="cpu", weights_only=True)  # already known to load safely
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"--init {path}: neither a torchvision_pose checkpoint nor a state_dict of tensors")
    return None, state


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def _absolute(path: str | None) -> str | None:
    return None if path is None else os.path.abspath(path)


def _check_resumed_config(stored: dict[str, Any], cfg: TrainConfig, path: Path) -> None:
    # Results match an uninterrupted run only if nothing that shapes them changed.
    current = cfg.to_dict()
    changed = [f"{k}: {stored.get(k)!r} -> {current[k]!r}" for k in current
               if k not in RESUME_SAFE_FIELDS and k in stored and stored[k] != current[k]]
    if changed:
        raise IncompatibleCheckpointError(
            f"--resume from {path}: these options differ from the checkpoint's run, so the result would not "
            f"match an uninterrupted run: {'; '.join(changed)} (resume without them, or start a new run "
            f"with --init {path})"
        )


def train(cfg: TrainConfig, *, dist: DistInfo | None = None) -> TrainResult:
    """Run training as ``cfg`` says; see the module docstring for the files written.

    Raises:
        FileNotFoundError: a dataset or checkpoint path does not exist.
        FileExistsError: ``cfg.output`` holds a checkpoint and ``cfg.resume`` is not set.
        IncompatibleCheckpointError: ``--resume``/``--init`` names a checkpoint of another
            architecture or ObjectSet (the message lists what differs).
        CheckpointError: a checkpoint cannot be read or written (the last good one is kept).
        NonFiniteLossError: a loss term or the gradient became NaN/inf (a diagnostic file is
            written), or the weights did before a checkpoint (which is then not written).
    """
    cfg.validate()
    flushed = subnormals_flushed()
    flush_subnormals_to_zero()  # see its docstring: several times faster CPU steps
    # A process group the caller started (before calling train) is the caller's to end.
    own_group = dist is None and not torch.distributed.is_initialized()
    dist = setup_distributed(cfg.device) if dist is None else dist
    finished = False
    try:
        result = _train(cfg, dist)
        finished = True
        return result
    finally:
        if own_group:
            cleanup_distributed(dist, wait=finished)
        if not flushed:
            torch.set_flush_denormal(False)


def _say(dist: DistInfo, message: str) -> None:
    if dist.is_main:
        print(message, file=sys.stderr, flush=True)


def _train(cfg: TrainConfig, dist: DistInfo) -> TrainResult:
    output = Path(cfg.output)
    resume_path = resolve_resume_path(cfg)
    own = output / CHECKPOINT_NAME
    # A new run, or the resume of another run's checkpoint, would replace the run in `output`.
    if resume_path is None and own.exists():
        raise FileExistsError(
            f"{output} already holds a training run ({own}): continue it with --resume, or give another --output"
        )
    if resume_path is not None and own.exists() and not own.samefile(resume_path):
        raise FileExistsError(
            f"{output} already holds a training run ({own}); resuming {resume_path} there would replace it: "
            f"give another --output (or --resume alone to continue the run in {output})"
        )
    resume = ckpt_io.load_checkpoint(resume_path) if resume_path is not None else None
    if resume is not None:
        missing = [k for k in ("config", "optimizer", "scheduler", "step") if resume.get(k) is None]
        if missing:
            raise ckpt_io.CheckpointError(
                f"{resume_path}: holds no {', '.join(missing)} to resume training from (a checkpoint written "
                "for inference, e.g. by make_checkpoint without an optimizer); start a new run from its weights "
                "with --init instead")
    if resume is not None and resume.get("config"):
        _check_resumed_config(resume["config"], cfg, resume_path)  # type: ignore[arg-type]
    init = None
    detector_state = None
    if cfg.init and resume is None:
        init, detector_state = _read_init(cfg.init)

    _say(dist, f"tvpose train: {dist.world_size} process(es) on {dist.device}"
               + (f" ({dist.backend})" if dist.backend else "") + "\n" + config_to_yaml(cfg).rstrip())
    if dist.is_main:
        output.mkdir(parents=True, exist_ok=True)
        for tmp in ckpt_io.remove_stale_temporaries(output / CHECKPOINT_NAME):
            _say(dist, f"removed {tmp}, left by a checkpoint write that was interrupted")
        for tmp in ckpt_io.remove_stale_temporaries(output / "metrics.csv"):  # RunLog's rewrite, the same way
            _say(dist, f"removed {tmp}, left by a metrics.csv rewrite that was interrupted")

    data = build_datasets(cfg, dist)
    objects = data.objects
    # What config.yaml and the checkpoints record is the run, not how this invocation reached it:
    # without `resume`, `tvpose train --config OUTPUT/config.yaml` repeats the run, resumed or not;
    # with absolute paths, `tvpose eval` and `export` find its data, and the YAML file its --init,
    # from any working directory. The data is the folder the datasets were read from (a synthetic
    # run's OUTPUT/data without --data), so that a resume into another --output reads those images
    # rather than rendering them again.
    recorded = cfg.replace(resume=None, data=_absolute(data.root), output=_absolute(cfg.output),
                           init=_absolute(cfg.init))
    held = resume.get("train_images") if resume is not None else None
    if held is not None and data.train is not None and len(data.train) != held:  # type: ignore[arg-type]
        # --data may move (another mount), not change: other images mean another data order.
        raise IncompatibleCheckpointError(
            f"--resume from {resume_path}: its run trained on {held} images of split {cfg.split!r}, the data "
            f"{cfg.data or '(synthetic)'} holds {len(data.train)} there (another dataset), so the result would "  # type: ignore[arg-type]
            f"not match an uninterrupted run: resume with its data, or start a new run with --init {resume_path}"
        )
    builder_kwargs = cfg.builder_kwargs()
    for source, ck in ((resume_path, resume), (cfg.init, init)):
        if ck is not None:
            ckpt_io.check_compatible(ck, builder=cfg.model, builder_kwargs=builder_kwargs, objects=objects,
                                     source=f"checkpoint {source}")
    if dist.is_main:  # written once the run is accepted: a refused resume leaves the folder as it was
        (output / "config.yaml").write_text(config_to_yaml(recorded))
    # Validation errors use the dataset's own symmetries at the BOP toolkit's sampling, as
    # `tvpose eval` does (the model's may be coarser, for its loss).
    eval_objects = evaluation_objects(objects, cfg.dataset, data.root) if data.val is not None else objects

    # Same initial weights on every rank (DDP also broadcasts rank 0's), then per-rank streams.
    _seed_everything(cfg.seed)
    # A resume or an --init loads every weight from its checkpoint: the architecture of the
    # pretrained weights it names, without downloading them (an offline node can resume).
    model = (rebuild_model if resume is not None or init is not None else build_model)(cfg.model, objects,
                                                                                      builder_kwargs)
    if resume is not None:
        load_model_weights(model, resume["model"], f"checkpoint {resume_path}")
    elif init is not None:
        load_model_weights(model, init["model"], f"checkpoint {cfg.init}")
    elif detector_state is not None:
        load_detector_weights(model, detector_state, f"the weights in {cfg.init}")
    from torchvision_pose.models import set_trainable

    set_trainable(model, cfg.trainable)
    model.to(dist.device)
    train_model: torch.nn.Module = model
    train_set = data.train
    if cfg.feature_cache:
        from torchvision_pose.engine.feature_cache import (
            PoseBranchOnFeatures,
            cache_pose_features,
            check_pose_gt_jitter,
        )

        check_pose_gt_jitter(model)
        train_set = cache_pose_features(model, data.train, copies=cfg.feature_cache, seed=cfg.seed,
                                        device=dist.device, progress=dist.is_main)
        train_model = PoseBranchOnFeatures(model, level_names=train_set.level_names)
        _say(dist, f"feature cache: {len(train_set)} items ({cfg.feature_cache} per image), "
                   f"{train_set.nbytes / 2**20:.0f} MiB")
    _seed_everything(cfg.seed + 1000 * dist.rank + 1)

    sampler = EpochSampler(len(train_set), batch_size=cfg.batch_size, seed=cfg.seed, rank=dist.rank,  # type: ignore[arg-type]
                           world_size=dist.world_size)
    # An epoch is a pass over the training images, with a feature cache too (not over its draws).
    per_epoch = EpochSampler(len(data.train), batch_size=cfg.batch_size,  # type: ignore[arg-type]
                             world_size=dist.world_size).batches_per_epoch
    total_steps = cfg.iterations or (cfg.epochs or DEFAULT_EPOCHS) * per_epoch
    optimizer = build_optimizer(model.parameters(), name=cfg.optimizer, lr=cfg.lr, momentum=cfg.momentum,
                                weight_decay=cfg.weight_decay)
    scheduler = build_lr_scheduler(optimizer, total_steps=total_steps, schedule=cfg.lr_schedule,
                                   warmup_iters=cfg.warmup_iters, warmup_factor=cfg.warmup_factor,
                                   milestones=cfg.milestones, gamma=cfg.gamma)
    amp_dtype = resolve_amp_dtype(dist.device, cfg.amp, cfg.amp_dtype)
    scaler = make_grad_scaler(dist.device, amp_dtype)

    start_step = 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        if scaler is not None and "scaler" in resume:
            scaler.load_state_dict(resume["scaler"])
        start_step = int(resume["step"])
        rng = resume.get("rng") or []
        if len(rng) == dist.world_size:
            ckpt_io.restore_rng_state(rng[dist.rank])
        else:
            warnings.warn(f"the checkpoint holds RNG states of {len(rng)} processes, this run has "
                          f"{dist.world_size}: the random streams restart, and the global batch (batch_size x "
                          f"processes), hence the images each step sees, changes, so results will differ from "
                          f"an uninterrupted run", RuntimeWarning, stacklevel=2)
        _say(dist, f"resuming from {resume_path} at step {start_step} of {total_steps}")

    ddp_model = wrap_ddp(train_model, dist, find_unused_parameters=cfg.ddp_find_unused)
    # The cache is in this process's memory: worker processes would each get a copy.
    loader = build_train_loader(train_set, sampler, workers=0 if cfg.feature_cache else cfg.workers,  # type: ignore[arg-type]
                                pin_memory=dist.device.type == "cuda")
    eval_model = model if cfg.feature_cache else ddp_model
    evaluation_pending = bool(resume is not None and resume.get("evaluation_pending"))
    log = RunLog(output, enabled=dist.is_main, start_step=start_step,
                 rerun_prefix="val/" if evaluation_pending else None)
    if start_step == 0:
        log.text("config", "```\n" + config_to_yaml(recorded) + "```")
    checkpoint_path = output / CHECKPOINT_NAME

    def on_evaluate(step: int) -> dict[str, float]:
        if data.val is None:
            return {}
        # Every rank scores its share of the split with rank 0's BatchNorm statistics, those the
        # checkpoint holds (DDP syncs them at each training forward only, before the step).
        broadcast_buffers(model, dist)
        result = evaluate_model(eval_model, data.val, eval_objects, device=dist.device, dist=dist,
                                max_images=cfg.val_max_images, out_dir=output / "eval", amp_dtype=amp_dtype,
                                workers=min(cfg.workers, 2), seed=cfg.seed)
        metrics = scalar_metrics(result)
        log.scalars(step, metrics, prefix="val/")
        return metrics

    earlier_step_time = resume.get("step_time") if resume is not None else None

    def on_checkpoint(step: int, state: Any) -> None:
        rng = gather_objects(ckpt_io.capture_rng_state(), dist)
        if not dist.is_main:
            return
        state = ckpt_io.make_checkpoint(
            model, builder=cfg.model, builder_kwargs=builder_kwargs, objects=objects,
            config=recorded.to_dict(), step=step, epoch=step // per_epoch, optimizer=optimizer,
            scheduler=scheduler, scaler=scaler, rng=rng, metrics=state.metrics, losses=state.losses,
            step_time=state.step_time_record(earlier_step_time), train_images=len(data.train),  # type: ignore[arg-type]
            evaluation_pending=state.evaluation_pending,
        )
        ckpt_io.save_checkpoint(state, checkpoint_path)
        print(f"checkpoint saved: {checkpoint_path} (step {step})", file=sys.stderr, flush=True)

    try:
        result = fit(
            ddp_model, optimizer, scheduler, loader, sampler, total_steps=total_steps, start_step=start_step,
            device=dist.device, dist=dist, scaler=scaler, amp_dtype=amp_dtype, clip_grad_norm=cfg.clip_grad_norm,
            log=log, log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every, on_checkpoint=on_checkpoint,
            eval_every=cfg.eval_every, on_evaluate=on_evaluate, diagnostic_dir=output, progress=cfg.progress,
            metrics=resume.get("metrics") if resume is not None else None,
            losses=resume.get("losses") if resume is not None else None,
            evaluate_first=evaluation_pending,
        )
    finally:
        log.close()
    if resume is not None and not result.step_times:  # the resumed run was already complete
        if dist.is_main and not checkpoint_path.exists():
            # Resumed into a new folder: the run's checkpoint is there too, as the summary says.
            ckpt_io.save_checkpoint({**resume, "config": recorded.to_dict()}, checkpoint_path)
    step_time = result.step_time_record(earlier_step_time)
    mean_step_time = step_time["mean_s"] if step_time else None
    if dist.is_main:
        summary = {"step": result.step, "total_steps": total_steps, "losses": result.losses,
                   "metrics": result.metrics, "mean_step_time_s": mean_step_time,
                   "processes": dist.world_size, "checkpoint": str(checkpoint_path)}
        (output / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return TrainResult(output=output, checkpoint=checkpoint_path, step=result.step, total_steps=total_steps,
                       losses=result.losses, metrics=result.metrics,
                       mean_step_time_s=float("nan") if mean_step_time is None else mean_step_time,
                       resumed_from=start_step if resume is not None else None, is_main=dist.is_main)
