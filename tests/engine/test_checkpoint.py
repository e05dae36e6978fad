import errno
import os
import pickle
import random
import warnings

import numpy as np
import pytest
import torch

from torchvision_pose.engine import checkpoint as ckpt_mod
from torchvision_pose.engine.checkpoint import (
    capture_rng_state,
    check_compatible,
    load_checkpoint,
    make_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from torchvision_pose.engine.errors import CheckpointError, IncompatibleCheckpointError
from torchvision_pose.objects import ObjectSet


def _objects(names=("a", "b"), scale=0.1):
    g = torch.Generator().manual_seed(0)
    return ObjectSet.from_points([torch.rand(40, 3, generator=g) * scale for _ in names], names=list(names),
                                 num_points=16)


def _ckpt(step=3, **kw):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 ** s)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    sched.step()
    return make_checkpoint(model, builder="posercnn_resnet18_fpn", builder_kwargs={"non_local": True, **kw},
                           objects=_objects(), config={"lr": 0.1, "milestones": [0.5]}, step=step, epoch=1,
                           optimizer=opt, scheduler=sched, rng=[capture_rng_state()], metrics={"add_auc": 0.5})


def test_round_trip_with_weights_only(tmp_path):
    ckpt = _ckpt()
    path = save_checkpoint(ckpt, tmp_path / "run" / "checkpoint.pt")
    loaded = load_checkpoint(path)
    assert loaded["step"] == 3 and loaded["config"] == {"lr": 0.1, "milestones": [0.5]}
    assert torch.equal(loaded["model"]["weight"], ckpt["model"]["weight"])
    assert ObjectSet.from_dict(loaded["objects"]).names == ["a", "b"]
    assert loaded["optimizer"]["state"][0]["momentum_buffer"].shape == (2, 3)
    assert loaded["scheduler"]["last_epoch"] == 1
    assert sorted(os.listdir(tmp_path / "run")) == ["checkpoint.pt"]  # no temporary file left


def test_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = save_checkpoint(_ckpt(step=1), tmp_path / "checkpoint.pt")
    real_save = torch.save

    def disk_full(obj, f, *a, **k):
        f.write(b"PK\x03\x04 half a checkpoint")  # a partial write, then the disk fills up
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt_mod.torch, "save", disk_full)
    with pytest.raises(CheckpointError, match=r"no space left on the device; the previous checkpoint .* is intact"):
        save_checkpoint(_ckpt(step=2), path)
    monkeypatch.setattr(ckpt_mod.torch, "save", real_save)
    assert load_checkpoint(path)["step"] == 1
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


def test_failed_first_write_says_nothing_was_written(tmp_path, monkeypatch):
    def fail(obj, f, *a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(ckpt_mod.torch, "save", fail)
    with pytest.raises(CheckpointError, match="Input/output error; no earlier checkpoint exists there"):
        save_checkpoint({"step": 0}, tmp_path / "c.pt")
    assert os.listdir(tmp_path) == []


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("how", ["torch.save", "pickle"])
def test_malicious_pickle_is_refused(tmp_path, how):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"format": "torchvision_pose.checkpoint", "model": _RunsCode(marker)}
    if how == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(payload, f, protocol=2)
    with pytest.raises(CheckpointError, match=r"refused to load checkpoint .*could run arbitrary code .*system"):
        load_checkpoint(path)
    assert not marker.exists()


def test_corrupt_truncated_missing_and_foreign_files(tmp_path):
    good = save_checkpoint(_ckpt(), tmp_path / "good.pt")
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "noise.pt").write_bytes(b"\x80\x02garbage" * 20)
    with pytest.raises(CheckpointError, match="corrupt or not a torch.save file; it was not unpickled"):
        load_checkpoint(tmp_path / "noise.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(tmp_path / "empty.pt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"state_dict": {"w": torch.zeros(1)}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=r"not a torchvision_pose checkpoint .*state_dict"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path)


def test_check_compatible_says_what_differs():
    ckpt = _ckpt(rotation="quat")
    check_compatible(ckpt, builder="posercnn_resnet18_fpn", builder_kwargs={"non_local": True, "rotation": "quat"},
                     objects=_objects())
    with pytest.raises(IncompatibleCheckpointError) as e:
        check_compatible(ckpt, builder="posercnn_resnet50_fpn",
                         builder_kwargs={"non_local": False, "rotation": "quat", "fpn_out_channels": 64,
                                         "min_size": 64, "rpn_batch_size_per_image": 8})
    msg = str(e.value)
    assert "model builder 'posercnn_resnet18_fpn' instead of 'posercnn_resnet50_fpn'" in msg
    assert "non_local=True instead of False" in msg and "fpn_out_channels unset instead of 64" in msg
    assert "min_size" not in msg and "rpn_batch" not in msg  # settings, not architecture
    with pytest.raises(IncompatibleCheckpointError, match=r"object names \['a', 'b'\] instead of \['a', 'c'\]"):
        check_compatible(ckpt, objects=_objects(("a", "c")))
    with pytest.raises(IncompatibleCheckpointError, match=r"model points differ for \['a', 'b'\]"):
        check_compatible(ckpt, objects=_objects(scale=0.2))


def test_other_input_normalization_is_allowed_but_said():
    ckpt = _ckpt(rotation="quat")
    kwargs = {"non_local": True, "rotation": "quat"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # unset and torchvision's defaults given explicitly are the same
        check_compatible(ckpt, builder_kwargs={**kwargs, "image_mean": [0.485, 0.456, 0.406]})
    with pytest.warns(UserWarning, match=r"was trained with image_std=\[0.229, 0.224, 0.225\], this model normalizes "
                                         r"its images with \[1.0, 1.0, 1.0\]: its weights see shifted inputs"):
        check_compatible(ckpt, builder_kwargs={**kwargs, "image_std": [1.0, 1.0, 1.0]})


@pytest.mark.parametrize(
    ("name", "same", "other", "message"),
    [
        # built with the RoI camera's codes
        ("pose_parameterization", ("roi",), "direct", "pose_parameterization='roi' instead of 'direct'"),
        ("non_local_scale", (False,), True, "non_local_scale=False instead of True"),
        ("pose_roi_output_size", (14, None), 7, "pose_roi_output_size=14 instead of 7"),
        # the same weights, another function of them: not to be mixed up silently
        ("pose_roi_all_levels", (False,), True, "pose_roi_all_levels=False instead of True"),
        # the depth codes of the image prior, read with the RoI prior, give other depths
        ("pose_depth_prior", ("image",), "roi", "pose_depth_prior='image' instead of 'roi'"),
    ],
)
def test_checkpoint_from_before_an_added_argument_reads_as_its_old_value(name, same, other, message):
    # Checkpoints written before the option existed were built with the value it has by default.
    ckpt = _ckpt(rotation="quat")
    assert name not in ckpt["builder_kwargs"]
    for value in same:
        check_compatible(ckpt, builder_kwargs={**ckpt["builder_kwargs"], name: value})
    with pytest.raises(IncompatibleCheckpointError, match=message):
        check_compatible(ckpt, builder_kwargs={**ckpt["builder_kwargs"], name: other})


def test_an_added_argument_given_as_its_default_matches_it_left_unset():
    # Both ways round: a checkpoint that records the default explicitly matches a config that
    # leaves it out, and a None that stands for the default matches the default.
    ckpt = _ckpt(rotation="quat")
    plain = dict(ckpt["builder_kwargs"])
    explicit = {**ckpt, "builder_kwargs": {**plain, "non_local_scale": False, "pose_roi_output_size": 14}}
    check_compatible(explicit, builder_kwargs=plain)
    check_compatible(explicit, builder_kwargs={**plain, "pose_roi_output_size": None})
    with pytest.raises(IncompatibleCheckpointError, match="non_local_scale=False instead of True"):
        check_compatible(explicit, builder_kwargs={**plain, "non_local_scale": True})
    seven = {**ckpt, "builder_kwargs": {**plain, "pose_roi_output_size": 7}}
    with pytest.raises(IncompatibleCheckpointError, match="pose_roi_output_size=7 instead of 14"):
        check_compatible(seven, builder_kwargs=plain)


def test_rng_state_round_trip_through_a_file(tmp_path):
    state = capture_rng_state()
    expected = (torch.rand(3), np.random.rand(2), random.random())
    save_checkpoint({"rng": state}, tmp_path / "r.pt")
    restore_rng_state(torch.load(tmp_path / "r.pt", weights_only=True)["rng"])
    got = (torch.rand(3), np.random.rand(2), random.random())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]) and got[2] == expected[2]


def test_cuda_rng_states_are_restored_only_onto_as_many_devices_and_a_mismatch_warns(monkeypatch):
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", restored.append)
    state = {**capture_rng_state(), "cuda": [torch.zeros(4, dtype=torch.uint8)] * 2}
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    restore_rng_state(state)
    assert restored == [state["cuda"]]
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.warns(RuntimeWarning, match="RNG states of 2 CUDA devices, this process sees 1"):
        restore_rng_state(state)
    assert len(restored) == 1

def test_make_checkpoint_rejects_non_plain_config():
    with pytest.raises(TypeError, match=r"config\['f'\] must hold only tensors and plain types"):
        make_checkpoint(torch.nn.Linear(1, 1), builder="x", builder_kwargs={}, objects=_objects(),
                        config={"f": object()})


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_an_exported_program_is_named_as_such(tmp_path):
    # `tvpose export` writes model.pt / model.onnx: handed to eval or predict, they are not
    # "corrupt" but the wrong kind of file, and the error says so.
    scripted = torch.jit.script(torch.nn.Linear(2, 2))
    ts = tmp_path / "model.pt"
    torch.jit.save(scripted, str(ts), _extra_files={"tvpose.json": "{}"})
    with pytest.raises(CheckpointError, match=r"model.pt is a TorchScript program \(a `tvpose export` output\), "
                                              r"not a training checkpoint"):
        load_checkpoint(ts)
    onnx_file = tmp_path / "model.onnx"
    onnx_file.write_bytes(b"\x08\x08")
    with pytest.raises(CheckpointError, match=r"model.onnx is an ONNX model, not a training checkpoint"):
        load_checkpoint(onnx_file)
    # a torch.save archive is still read as one (here: not a tvpose checkpoint)
    plain = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="is not a torchvision_pose checkpoint"):
        load_checkpoint(plain)
