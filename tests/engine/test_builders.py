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


@pytest.mark.parametrize("kw", [KW, {**KW, "pose_roi_output_size": 7}], ids=["default", "roi_7x7"])
def test_rebuilt_from_a_checkpoint_gives_the_same_outputs(kw):
    torch.manual_seed(0)
    model = build_model("posercnn_resnet18_fpn", _objects(), kw).eval()
    ckpt = make_checkpoint(model, builder="posercnn_resnet18_fpn", builder_kwargs=kw, objects=_objects())
    again = model_from_checkpoint(ckpt)
    assert again.roi_heads.pose_roi_pool.output_size == model.roi_heads.pose_roi_pool.output_size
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
    # WeightsEnum.get_state_dict calls the name torchvision.models._api imported, not torch.hub's.
    import torchvision.models._api as api

    def refuse(*args, **kwargs):
        raise AssertionError("a rebuild from a checkpoint must not download weights")

    monkeypatch.setattr(api, "load_state_dict_from_url", refuse)


def test_a_pretrained_backbones_checkpoint_is_rebuilt_offline_with_its_frozen_norms(monkeypatch):
    # A run started from ImageNet weights has FrozenBatchNorm2d layers (no num_batches_tracked) and
    # frozen early stages; the rebuild must give that architecture without downloading anything.
    from torchvision.ops.misc import FrozenBatchNorm2d

    from torchvision_pose.engine.builders import skip_weight_downloads

    _no_network(monkeypatch)
    kw = {**KW, "weights_backbone": "ResNet18_Weights.IMAGENET1K_V1"}
    torch.manual_seed(0)
    with skip_weight_downloads():  # stands for the download of the original run
        model = build_model("posercnn_resnet18_fpn", _objects(), kw).eval()
    assert any(isinstance(m, FrozenBatchNorm2d) for m in model.modules())
    ckpt = make_checkpoint(model, builder="posercnn_resnet18_fpn", builder_kwargs=kw, objects=_objects())
    again = model_from_checkpoint(ckpt)
    assert [type(m) for m in again.modules()] == [type(m) for m in model.modules()]
    assert [p.requires_grad for p in again.parameters()] == [p.requires_grad for p in model.parameters()]
    image, K = torch.rand(3, 48, 64), torch.tensor([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    with torch.no_grad():
        a, b = model([image], intrinsics=K)[0], again([image], intrinsics=K)[0]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("builder, weights", [
    ("posercnn_mobilenet_v3_large_fpn", {"weights_backbone": "MobileNet_V3_Large_Weights.IMAGENET1K_V1"}),
    ("posercnn_mobilenet_v3_large_fpn", {"weights": "COCO_V1"}),
    ("posercnn_resnet50_fpn", {"weights": "COCO_V1"}),
    ("posercnn_resnet50_fpn_v2", {"weights": "COCO_V1"}),
])
def test_every_builders_pretrained_architecture_is_rebuilt_offline(monkeypatch, builder, weights):
    _no_network(monkeypatch)
    from torchvision_pose.engine.builders import rebuild_model

    objs = _objects()
    with pytest.raises(AssertionError, match="must not download"):
        build_model(builder, objs, weights)  # the plain build would download
    model = rebuild_model(builder, objs, weights)
    plain = build_model(builder, objs)  # no weights: another architecture where torchvision's differs
    norms = {type(m).__name__ for m in model.backbone.modules() if "BatchNorm" in type(m).__name__}
    eps = {m.eps for m in model.backbone.modules() if type(m).__name__ == "FrozenBatchNorm2d"}
    if builder == "posercnn_resnet50_fpn_v2":  # torchvision's v2 keeps BatchNorm2d, pretrained or not
        assert norms == {"BatchNorm2d"}
    else:
        assert norms == {"FrozenBatchNorm2d"} and "BatchNorm2d" in {type(m).__name__ for m in plain.backbone.modules()}
    if builder == "posercnn_resnet50_fpn":
        assert eps == {0.0}  # torchvision's overwrite_eps for COCO_V1
    trainable = sum(p.requires_grad for p in model.backbone.parameters())
    assert trainable < sum(p.requires_grad for p in plain.backbone.parameters())  # 3 stages, not all


def test_skip_weight_downloads_acts_in_its_own_thread_only(monkeypatch):
    import threading

    from torchvision.models import ResNet18_Weights

    from torchvision_pose.engine.builders import skip_weight_downloads

    _no_network(monkeypatch)
    inside, outside = threading.Event(), {}

    def other_thread():
        inside.wait(10)
        try:
            ResNet18_Weights.IMAGENET1K_V1.get_state_dict()
        except AssertionError as e:  # it went for the real download
            outside["error"] = str(e)

    t = threading.Thread(target=other_thread)
    t.start()
    with skip_weight_downloads():
        assert ResNet18_Weights.IMAGENET1K_V1.get_state_dict() == {}  # the placeholder, here
        inside.set()
        t.join(10)
    assert outside["error"] == "a rebuild from a checkpoint must not download weights"


def test_skip_weight_downloads_restores_loading():
    from torchvision.models._api import WeightsEnum

    from torchvision_pose.engine.builders import skip_weight_downloads

    before = (WeightsEnum.get_state_dict, torch.nn.Module.load_state_dict)
    with pytest.raises(RuntimeError, match="inside"):
        with skip_weight_downloads():
            with skip_weight_downloads():  # nested
                pass
            assert WeightsEnum.get_state_dict is not before[0]
            raise RuntimeError("inside")
    assert (WeightsEnum.get_state_dict, torch.nn.Module.load_state_dict) == before
    m = torch.nn.Linear(2, 2)
    with pytest.raises(RuntimeError, match="Missing key"):
        m.load_state_dict({})  # strict loading is back
