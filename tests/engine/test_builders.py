import pytest
import torch

from torchvision_pose.engine.builders import build_model, load_model_weights, model_from_checkpoint
from torchvision_pose.engine.checkpoint import make_checkpoint
from torchvision_pose.engine.errors import IncompatibleCheckpointError
from torchvision_pose.objects import ObjectSet

KW = {"fpn_out_channels": 8, "non_local_channels": 4, "pose_head_channels": 8, "pose_representation_size": 16,
      "min_size": 48, "max_size": 64}


def _objects(names=("a", "b")):
    g = torch.Generator().manual_seed(0)
    return ObjectSet.from_points([torch.rand(60, 3, generator=g) * 0.1 for _ in names], names=list(names),
                                 num_points=16)


def test_unknown_builder_is_refused():
    with pytest.raises(ValueError, match=r"model must be one of .*posercnn_resnet18_fpn.*instead got 'os.system'"):
        build_model("os.system", _objects())


def test_rebuilt_from_a_checkpoint_gives_the_same_outputs():
    torch.manual_seed(0)
    model = build_model("posercnn_resnet18_fpn", _objects(), KW).eval()
    ckpt = make_checkpoint(model, builder="posercnn_resnet18_fpn", builder_kwargs=KW, objects=_objects())
    again = model_from_checkpoint(ckpt)
    image, K = torch.rand(3, 48, 64), torch.tensor([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    with torch.no_grad():
        a, b = model([image], intrinsics=K)[0], again([image], intrinsics=K)[0]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(IncompatibleCheckpointError, match=r"object names \['a', 'b'\] instead of \['a', 'c'\]"):
        model_from_checkpoint(ckpt, expected_objects=_objects(("a", "c")))


def test_weights_of_another_shape_are_listed():
    small = build_model("posercnn_resnet18_fpn", _objects(), KW)
    other = build_model("posercnn_resnet18_fpn", _objects(("a", "b", "c")), KW)
    with pytest.raises(IncompatibleCheckpointError,
                       match=r"entries of another shape \(e\.g\. \['roi_heads\.box_predictor"):
        load_model_weights(small, other.state_dict(), "x.pt")


def _no_network(monkeypatch):
    import torch.hub

    def refuse(*args, **kwargs):
        raise AssertionError("a rebuild from a checkpoint must not download weights")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)


def test_a_pretrained_backbones_checkpoint_is_rebuilt_offline_with_its_frozen_norms(monkeypatch):
    # A run started from ImageNet weights has FrozenBatchNorm2d layers (no num_batches_tracked) and
    # frozen early stages; the rebuild must give that architecture without downloading anything.
    from torchvision.ops.misc import FrozenBatchNorm2d

    from torchvision_pose.engine.builders import skip_weight_downloads

    kw = {**KW, "weights_backbone": "ResNet18_Weights.IMAGENET1K_V1"}
    torch.manual_seed(0)
    with skip_weight_downloads():  # stands for the download of the original run
        model = build_model("posercnn_resnet18_fpn", _objects(), kw).eval()
    assert any(isinstance(m, FrozenBatchNorm2d) for m in model.modules())
    ckpt = make_checkpoint(model, builder="posercnn_resnet18_fpn", builder_kwargs=kw, objects=_objects())
    _no_network(monkeypatch)
    again = model_from_checkpoint(ckpt)
    assert [type(m) for m in again.modules()] == [type(m) for m in model.modules()]
    assert [p.requires_grad for p in again.parameters()] == [p.requires_grad for p in model.parameters()]
    image, K = torch.rand(3, 48, 64), torch.tensor([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    with torch.no_grad():
        a, b = model([image], intrinsics=K)[0], again([image], intrinsics=K)[0]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_skip_weight_downloads_restores_loading():
    from torchvision.models._api import WeightsEnum

    from torchvision_pose.engine.builders import skip_weight_downloads

    before = (WeightsEnum.get_state_dict, torch.nn.Module.load_state_dict)
    with pytest.raises(RuntimeError, match="inside"):
        with skip_weight_downloads():
            raise RuntimeError("inside")
    assert (WeightsEnum.get_state_dict, torch.nn.Module.load_state_dict) == before
    m = torch.nn.Linear(2, 2)
    with pytest.raises(RuntimeError, match="Missing key"):
        m.load_state_dict({})  # strict loading is back
