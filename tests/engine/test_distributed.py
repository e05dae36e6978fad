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


# Runs under torchrun with a default group that times out after 2 s; rank 0 is 4 s late to each barrier.
WAIT_SCRIPT = textwrap.dedent("""
    import datetime, json, os, time, torch.distributed as dist
    from torchvision_pose.engine.distributed import barrier, setup_distributed

    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=2))
    info = setup_distributed("cpu", long_wait_timeout=datetime.timedelta(seconds=60))
    seen = {{}}
    for name, long_wait in (("long", True), ("default", False)):  # the default group's last: it breaks
        if info.is_main:
            time.sleep(4)
        try:
            barrier(info, long_wait=long_wait)
            seen[name] = "passed"
        except RuntimeError as e:
            seen[name] = "timed out" if "Timed out" in str(e) else "failed: " + str(e)[:200]
            break
    json.dump(seen, open({out!r} + str(info.rank), "w"))
    os._exit(0)  # no teardown of a group whose barrier failed
""")


@pytest.mark.slow
def test_long_wait_barrier_outlasts_the_default_groups_timeout(tmp_path):
    # The other ranks wait for rank 0 to render a dataset through the long-wait group: a wait
    # longer than the default group's timeout passes there and fails on the default group.
    out = tmp_path / "wait.json"
    script = tmp_path / "wait.py"
    script.write_text(WAIT_SCRIPT.format(out=str(out)))
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script)], capture_output=True, text=True, env=tiny.subprocess_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    waiter = json.loads(Path(str(out) + "1").read_text())  # rank 1 waited for rank 0 twice
    assert waiter == {"long": "passed", "default": "timed out"}
