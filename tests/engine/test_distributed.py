import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tiny  # noqa: E402
from engine_toys import ToyDataset, ToyModel  # noqa: E402

from torchvision_pose.engine.data import EpochSampler, build_train_loader  # noqa: E402
from torchvision_pose.engine.distributed import DistInfo, gather_objects, reduce_mean, wrap_ddp  # noqa: E402
from torchvision_pose.engine.trainer import build_lr_scheduler, build_optimizer, fit  # noqa: E402

# Runs under torchrun: DDP over Gloo, batch 2 per process, 3 steps; rank 0 writes what it saw.
SCRIPT = textwrap.dedent("""
    import json, sys, torch
    sys.path.insert(0, {here!r})
    from engine_toys import ToyDataset, ToyModel
    from torchvision_pose.engine.data import EpochSampler, build_train_loader
    from torchvision_pose.engine.distributed import (broadcast_buffers, cleanup_distributed, gather_objects,
                                                     setup_distributed, unwrap, wrap_ddp)
    from torchvision_pose.engine.trainer import build_lr_scheduler, build_optimizer, fit

    dist = setup_distributed("cpu")
    torch.manual_seed(0)
    model = ToyModel()
    opt = build_optimizer(model.parameters(), lr=0.05)
    sched = build_lr_scheduler(opt, total_steps=3, schedule="constant")
    sampler = EpochSampler(8, batch_size=2, seed=0, rank=dist.rank, world_size=dist.world_size)
    losses = []
    result = fit(wrap_ddp(model, dist), opt, sched, build_train_loader(ToyDataset(8), sampler), sampler,
                 total_steps=3, dist=dist, progress=False,
                 on_checkpoint=lambda step, m: None)
    ranks = gather_objects(dist.rank, dist)
    # Statistics each rank updated from its own batch (as BatchNorm's after a step): rank 0's after.
    model.register_buffer("stat", torch.full((3,), 10.0 + dist.rank))
    broadcast_buffers(model, dist)
    stats = gather_objects(model.stat.tolist(), dist)
    if dist.is_main:
        json.dump({{"losses": result.losses, "ranks": ranks, "backend": dist.backend, "stats": stats,
                   "weight": unwrap(model).lin.weight.tolist(), "bias": unwrap(model).lin.bias.tolist()}},
                  open({out!r}, "w"))
    cleanup_distributed(dist)
""")


def test_single_process_helpers():
    info = DistInfo()
    assert not info.distributed and info.is_main
    assert reduce_mean({"b": 1.0, "a": torch.tensor(3.0)}, info) == {"a": 3.0, "b": 1.0}
    assert gather_objects({"x": 1}, info) == [{"x": 1}]
    model = torch.nn.Linear(1, 1)
    assert wrap_ddp(model, info) is model


def test_one_gpu_for_every_torchrun_process_is_refused(monkeypatch):
    from torchvision_pose.engine.distributed import setup_distributed

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    with pytest.raises(ValueError, match=r"device 'cuda:1' names one GPU for all 2 processes of torchrun on this "
                                         r"node: use 'cuda'"):
        setup_distributed("cuda:1")
    # One process per node (torchrun --nnodes 2 --nproc_per_node 1): its one GPU may be named.
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    with pytest.raises(ValueError, match=r"asked for, but|torch sees no CUDA GPU"):  # no GPU here: past the check
        setup_distributed("cuda:1")


@pytest.mark.slow
def test_ddp_on_two_gloo_processes_equals_one_process_on_the_global_batch(tmp_path):
    out = tmp_path / "ddp.json"
    script = tmp_path / "ddp_toy.py"
    script.write_text(SCRIPT.format(here=str(Path(__file__).resolve().parent), out=str(out)))
    for attempt in range(2):
        proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
                               "2", str(script)], capture_output=True, text=True, env=tiny.subprocess_env(), timeout=300)
        # Gloo's teardown can still race after the final barrier (a rank aborts with this message,
        # seen once so far, in a full-suite run on the 2-core machine): one more try, never more.
        if proc.returncode == 0 or "terminate called without an active exception" not in proc.stderr:
            break
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = json.loads(out.read_text())
    assert ddp["ranks"] == [0, 1] and ddp["backend"] == "gloo"
    assert ddp["stats"] == [[10.0] * 3, [10.0] * 3]  # broadcast_buffers: every rank holds rank 0's

    torch.manual_seed(0)
    model = ToyModel()
    opt = build_optimizer(model.parameters(), lr=0.05)
    sched = build_lr_scheduler(opt, total_steps=3, schedule="constant")
    sampler = EpochSampler(8, batch_size=4, seed=0)
    single = fit(model, opt, sched, build_train_loader(ToyDataset(8), sampler), sampler, total_steps=3,
                 progress=False)
    for k, v in single.losses.items():
        assert ddp["losses"][k] == pytest.approx(v, rel=1e-6, abs=1e-9), k
    assert torch.allclose(torch.tensor(ddp["weight"]), model.lin.weight, atol=1e-6)
    assert torch.allclose(torch.tensor(ddp["bias"]), model.lin.bias, atol=1e-6)


# Runs under torchrun with a default group that times out after 2 s; rank 0 is 4 s late to each wait.
WAIT_SCRIPT = textwrap.dedent("""
    import datetime, json, os, time, torch.distributed as dist
    from torchvision_pose.engine.distributed import barrier, main_process_first, setup_distributed

    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=2))
    info = setup_distributed("cpu")
    seen = {{"backend": info.backend}}
    with main_process_first(info, timeout=datetime.timedelta(seconds=60)):
        if info.is_main:
            time.sleep(4)
        seen["block_ended"] = time.time()
    try:  # the default group's wait last: its failure breaks the group
        if info.is_main:
            time.sleep(4)
        barrier(info)
        seen["default"] = "passed"
    except RuntimeError as e:
        seen["default"] = "timed out" if "Timed out" in str(e) else "failed: " + str(e)[:200]
    json.dump(seen, open({out!r} + str(info.rank), "w"))
    os._exit(0)  # no teardown of a group whose barrier failed
""")


@pytest.mark.slow
def test_main_process_first_outlasts_the_default_groups_timeout(tmp_path):
    # Rank 1 waits for rank 0's block (4 s) on main_process_first's own group and runs its block
    # after; the same wait on the default group (2 s timeout) fails. A group the caller started
    # is used as it is.
    out = tmp_path / "wait.json"
    script = tmp_path / "wait.py"
    script.write_text(WAIT_SCRIPT.format(out=str(out)))
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script)], capture_output=True, text=True, env=tiny.subprocess_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    main, waiter = (json.loads(Path(f"{out}{r}").read_text()) for r in (0, 1))
    assert main["backend"] == waiter["backend"] == "gloo"
    assert waiter["block_ended"] >= main["block_ended"]
    assert waiter["default"] == "timed out"


def test_main_process_first_in_one_process_just_runs_the_block():
    from torchvision_pose.engine.distributed import main_process_first

    ran = []
    with main_process_first(DistInfo()):
        ran.append(1)
    assert ran == [1]


def test_build_datasets_renders_in_main_process_first(tmp_path, monkeypatch):
    # Rank 0 renders a synthetic dataset inside main_process_first (the other ranks' long wait),
    # and only rank 0 shows the progress bar.
    import contextlib

    import torchvision_pose.engine.run as run
    from torchvision_pose.engine.config import TrainConfig

    calls = []

    @contextlib.contextmanager
    def recording(info):
        calls.append(("enter", info.rank))
        yield
        calls.append(("exit", info.rank))

    def fake_generate(root, **kwargs):
        calls.append(("render", kwargs["progress"]))
        return "objects"

    monkeypatch.setattr(run, "main_process_first", recording)
    monkeypatch.setattr(run, "generate_synthetic", fake_generate)
    cfg = TrainConfig.from_dict({"dataset": "synthetic", "output": str(tmp_path), "val_split": None, "progress": True})
    for rank in (0, 1):
        data = run.build_datasets(cfg, DistInfo(rank=rank, world_size=2), with_train=False, objects="given")
        assert data.objects == "given" and data.root == str(tmp_path / "data")
    assert calls == [("enter", 0), ("render", True), ("exit", 0), ("enter", 1), ("render", False), ("exit", 1)]
