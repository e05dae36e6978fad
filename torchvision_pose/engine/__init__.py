"""The training engine: configuration, training loop, checkpoints, distributed set-up,
evaluation, prediction, export and the demo, each in a module named for its job.

* :mod:`~torchvision_pose.engine.config`: :class:`TrainConfig`, every option of a run (flags ==
  YAML keys);
* :mod:`~torchvision_pose.engine.run`: :func:`train`, a run from a configuration;
* :mod:`~torchvision_pose.engine.trainer`: :func:`fit` and the optimizer / schedule / AMP pieces;
* :mod:`~torchvision_pose.engine.data`: resumable, rank-sharded data order and seeded augmentation;
* :mod:`~torchvision_pose.engine.checkpoint`: atomic save, ``weights_only`` load, compatibility;
* :mod:`~torchvision_pose.engine.builders`: models by builder name, from checkpoints;
* :mod:`~torchvision_pose.engine.distributed`: ``torchrun`` / DDP set-up and collectives;
* :mod:`~torchvision_pose.engine.baselines`: the box-only and fitted-constant pose baselines;
* :mod:`~torchvision_pose.engine.evaluate`, :mod:`~torchvision_pose.engine.predict`,
  :mod:`~torchvision_pose.engine.export`, :mod:`~torchvision_pose.engine.demo`.

Names are imported on first use, so that building the CLI's parser stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "TrainConfig": "config",
    "train": "run",
    "TrainResult": "run",
    "fit": "trainer",
    "build_model": "builders",
    "load_trained_model": "builders",
    "model_from_checkpoint": "builders",
    "rebuild_model": "builders",
    "skip_weight_downloads": "builders",
    "save_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
    "evaluate_model": "evaluate",
    "evaluate_checkpoint": "evaluate",
    "dataset_models": "evaluate",
    "with_dataset_symmetries": "evaluate",
    "evaluation_objects": "evaluate",
    "predict_to_folder": "predict",
    "export_model": "export",
    "run_demo": "demo",
    "CheckpointError": "errors",
    "IncompatibleCheckpointError": "errors",
    "NonFiniteLossError": "errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"{__name__}.{_EXPORTS[name]}")
        value = getattr(module, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
