"""A tiny training run shared by the CLI and engine tests (built once per test session).

96x72 synthetic images, a ResNet-18-FPN with 32 FPN channels and small heads, 6 iterations:
a few seconds on two CPU cores. The run uses one thread, as the subprocess runs of the tests
do (``OMP_NUM_THREADS=1``), so that their results can be compared bit for bit.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]

MODEL_KWARGS = [
    "fpn_out_channels=32", "non_local_channels=16", "pose_head_channels=32", "pose_representation_size=64",
    "rpn_batch_size_per_image=64", "box_batch_size_per_image=64", "rpn_pre_nms_top_n_train=200",
    "rpn_post_nms_top_n_train=100", "rpn_pre_nms_top_n_test=100", "rpn_post_nms_top_n_test=50",
    "box_detections_per_img=20", "box_score_thresh=0.0",
]
ITERATIONS = 6


def train_args(output: Path, data: Path, *, iterations: int = ITERATIONS, batch_size: int = 2) -> list[str]:
    """``tvpose train`` arguments of the tiny run."""
    return [
        "train", "--dataset", "synthetic", "--data", str(data), "--synthetic-images", "8",
        "--synthetic-test-images", "4", "--synthetic-size", "96", "72", "--min-size", "72", "--max-size", "96",
        "--model-kwargs", *MODEL_KWARGS, "--pose-rois-per-image", "16", "--iterations", str(iterations),
        "--batch-size", str(batch_size), "--lr", "0.01", "--lr-schedule", "constant", "--warmup-iters", "0",
        "--checkpoint-every", "2", "--log-every", "1", "--workers", "0", "--no-progress",
        "--output", str(output),
    ]


@contextlib.contextmanager
def one_thread():
    """Run a block with one intra-op thread (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def subprocess_env() -> dict[str, str]:
    """Environment of the tests' subprocesses: one thread each, the checkout importable."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def tiny_run(tmp_path_factory) -> Path:
    """The run folder of the tiny run (trained on first use; ``data/`` beside it holds the data)."""
    base = tmp_path_factory.getbasetemp() / "tvpose_tiny"
    run = base / "run"
    if not (run / "summary.json").exists():
        from torchvision_pose.cli import main

        with one_thread():
            assert main(train_args(run, base / "data")) == 0
    return run


def data_dir(tmp_path_factory) -> Path:
    tiny_run(tmp_path_factory)
    return tmp_path_factory.getbasetemp() / "tvpose_tiny" / "data"


def spy_on_evaluator_objects(monkeypatch) -> list:
    """Record the ObjectSet of every ``PoseEvaluator`` built from now on (for the test's duration)."""
    import torchvision_pose.metrics as metrics

    seen: list = []
    original = metrics.PoseEvaluator.__init__

    def spy(self, objects, **kwargs):
        seen.append(objects)
        original(self, objects, **kwargs)

    monkeypatch.setattr(metrics.PoseEvaluator, "__init__", spy)
    return seen
