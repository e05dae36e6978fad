"""The pose branch trained on cached detector features (engine.feature_cache, TrainConfig.feature_cache)."""

from __future__ import annotations

import json

import pytest
import torch

from torchvision_pose.engine.config import TrainConfig
from torchvision_pose.engine.errors import FeatureCacheTooLargeError
from torchvision_pose.engine.feature_cache import (
    FeatureCache,
    PoseBranchOnFeatures,
    cache_pose_features,
    check_pose_gt_jitter,
)
from torchvision_pose.models import (
    posercnn_loss,
    posercnn_mobilenet_v3_large_fpn,
    posercnn_resnet18_fpn,
    set_trainable,
)
from torchvision_pose.objects import ObjectSet
from torchvision_pose.ops import AllLevelsRoIAlign, PoseCoder


def _model(**kwargs):
    torch.manual_seed(0)
    objects = ObjectSet.from_points([torch.rand(100, 3) * 0.1, torch.rand(100, 3) * 0.08], names=["a", "b"],
                                    num_points=32)
    defaults = dict(min_size=64, max_size=96, fpn_out_channels=16, non_local_channels=8, pose_head_channels=16,
                    pose_representation_size=32, pose_gt_jitter=3, pose_rois_per_image=64)
    model = posercnn_resnet18_fpn(objects=objects, **{**defaults, **kwargs})
    return set_trainable(model, "pose")


def _item(width, height, box, label, z):
    K = torch.tensor([[80.0, 0.0, width / 2], [0.0, 80.0, height / 2], [0.0, 0.0, 1.0]])
    target = {"boxes": torch.tensor([box], dtype=torch.float32), "labels": torch.tensor([label]),
              "rotations": torch.eye(3)[None], "translations": torch.tensor([[0.01, -0.02, z]]),
              "intrinsics": K, "image_id": torch.tensor(7)}
    return torch.rand(3, height, width), target


def _items():
    torch.manual_seed(1)
    return [_item(64, 64, [10.0, 12.0, 40.0, 50.0], 1, 0.6), _item(96, 64, [30.0, 8.0, 70.0, 44.0], 2, 0.8)]


def _live_pose_loss(model, image, target):
    """The pose loss on the ground-truth box itself, features computed now (float32)."""
    model.eval()
    with torch.no_grad():
        images, (resized,) = model.transform([image], [{k: v for k, v in target.items() if k != "image_id"}])
        features = model.backbone(images.tensors)
    heads = model.roi_heads
    boxes = [resized["boxes"]]
    pooled = heads.pose_roi_pool(features, boxes, images.image_sizes)
    rot, trans = heads.pose_predictor(heads.pose_head(pooled))
    return posercnn_loss(rot, trans, boxes, [resized["intrinsics"]], [resized["rotations"]],
                         [resized["translations"]], [resized["labels"]], [torch.tensor([0])], model.objects,
                         PoseCoder(heads.rotation_repr, heads.pose_parameterization))


@pytest.mark.parametrize(("pose_roi_output_size", "all_levels"), [(14, False), (7, False), (7, True)])
def test_cached_features_give_the_live_features_pose_loss(pose_roi_output_size, all_levels):
    # Zero jitter: every pose RoI is the ground-truth box, so the cached branch's loss must be the
    # loss computed from features recomputed now, in the resized image's frame (with either pooler
    # size, and with the pooler that reads every level).
    model = _model(pose_jitter_scale=0.0, pose_jitter_shift=0.0, pose_gt_jitter=1,
                   pose_roi_output_size=pose_roi_output_size, pose_roi_all_levels=all_levels)
    assert model.roi_heads.pose_roi_pool.output_size == (pose_roi_output_size,) * 2
    assert isinstance(model.roi_heads.pose_roi_pool, AllLevelsRoIAlign) == all_levels
    items = _items()
    for dtype, tol in ((torch.float32, 1e-5), (torch.float16, 2e-2)):
        cache = cache_pose_features(model, items, dtype=dtype)
        branch = PoseBranchOnFeatures(model)
        for i, (image, target) in enumerate(items):
            features, cached_target = cache[i]
            assert features.dtype == dtype
            expected = _live_pose_loss(model, image, target)
            actual = branch([features], [cached_target])["loss_pose"]
            torch.testing.assert_close(actual, expected, rtol=tol, atol=1e-7)


@pytest.mark.parametrize("all_levels", [False, True])
def test_a_backbone_without_some_pooler_levels_caches_the_levels_it_has(all_levels):
    # torchvision's MobileNetV3-FPN returns "0", "1" and "pool" while the poolers list "0"-"3"
    # (they skip what is missing): the cache holds the two present levels, and the branch given
    # the cache's level names computes the live loss.
    torch.manual_seed(0)
    objects = ObjectSet.from_points([torch.rand(100, 3) * 0.1, torch.rand(100, 3) * 0.08], names=["a", "b"],
                                    num_points=32)
    model = posercnn_mobilenet_v3_large_fpn(objects=objects, weights_backbone=None, min_size=64, max_size=96,
                                            pose_gt_jitter=1,
                                            pose_jitter_scale=0.0, pose_jitter_shift=0.0, non_local_channels=8,
                                            pose_head_channels=16, pose_representation_size=32,
                                            pose_roi_all_levels=all_levels)
    model = set_trainable(model, "pose")
    assert list(model.roi_heads.pose_roi_pool.featmap_names) == ["0", "1", "2", "3"]
    items = _items()
    cache = cache_pose_features(model, items, dtype=torch.float32)
    assert cache.level_names == ["0", "1"]
    branch = PoseBranchOnFeatures(model, level_names=cache.level_names)
    for i, (image, target) in enumerate(items):
        features, cached_target = cache[i]
        actual = branch([features], [cached_target])["loss_pose"]
        torch.testing.assert_close(actual, _live_pose_loss(model, image, target), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match=r"cached features have 2 levels, instead of the 4 this branch was given"):
        PoseBranchOnFeatures(model)([cache[0][0]], [cache[0][1]])


def test_cache_holds_resized_targets_and_level_shapes():
    model = _model(min_size=128, max_size=192)  # 2x upscale of both images
    items = _items()
    cache = cache_pose_features(model, items)
    assert isinstance(cache, FeatureCache) and len(cache) == 2
    assert cache.level_names == list(model.roi_heads.pose_roi_pool.featmap_names)
    features, target = cache[1]
    assert sorted(target) == ["boxes", "feature_shapes", "image_size", "intrinsics", "labels", "rotations",
                              "translations"]
    assert target["image_size"].tolist() == [128, 192]
    torch.testing.assert_close(target["boxes"], items[1][1]["boxes"] * 2)
    assert target["intrinsics"][0, 0].item() == pytest.approx(160.0)
    # FPN strides 4, 8, 16, 32 of the (already 32-divisible) 128x192 input.
    assert target["feature_shapes"].tolist() == [[32, 48], [16, 24], [8, 12], [4, 6]]
    assert features.numel() == cache.channels * sum(h * w for h, w in target["feature_shapes"].tolist())
    assert cache.nbytes == sum(f.numel() * 2 for f, _ in cache.items)
    assert model.training  # the mode is restored


def test_images_of_different_sizes_batch_by_padding():
    # Loss is the mean over RoIs; both images have one box and the same number of RoIs, so the
    # batch's loss is the mean of the single-image losses when padding changes nothing.
    model = _model(pose_jitter_scale=0.0, pose_jitter_shift=0.0, pose_gt_jitter=2)
    cache = cache_pose_features(model, _items(), dtype=torch.float32)
    branch = PoseBranchOnFeatures(model)
    (fa, ta), (fb, tb) = cache[0], cache[1]
    assert ta["feature_shapes"].tolist() != tb["feature_shapes"].tolist()
    single = [branch([f], [t])["loss_pose"] for f, t in ((fa, ta), (fb, tb))]
    batched = branch([fa, fb], [ta, tb])["loss_pose"]
    torch.testing.assert_close(batched, (single[0] + single[1]) / 2, rtol=1e-5, atol=1e-7)
    levels = branch._levels([fa, fb], [ta, tb])
    h, w = ta["feature_shapes"][0].tolist()
    assert levels["0"].shape[-2:] == tuple(tb["feature_shapes"][0].tolist())
    assert torch.all(levels["0"][0, :, :, w:] == 0)  # image a's padding
    assert levels["0"][0, :, :h, :w].abs().sum() > 0


def test_copies_draw_the_dataset_under_distinct_reproducible_seeds():
    items = _items()

    class Noisy(torch.utils.data.Dataset):
        def __len__(self):
            return 2

        def __getitem__(self, i):
            image, target = items[i]
            return image * 0 + torch.rand(()), target  # one random grey level per read

    model = _model()
    first = cache_pose_features(model, Noisy(), copies=2, seed=3)
    again = cache_pose_features(model, Noisy(), copies=2, seed=3)
    assert len(first) == 4
    for (fa, _), (fb, _) in zip(first.items, again.items):
        torch.testing.assert_close(fa, fb)
    assert not torch.equal(first[0][0], first[2][0])  # image 0, draws 0 and 1


def test_the_cache_resizes_as_training_does():
    # A multi-scale min_size draws a scale per draw (reproducibly, as its seed fixes it), and a
    # transform that skips resizing in training leaves the image's size, as the live stage would.
    model = _model(min_size=(64, 128), max_size=192)
    items = _items()
    first = cache_pose_features(model, items, copies=8, seed=5)
    again = cache_pose_features(model, items, copies=8, seed=5)
    sizes = [tuple(t["image_size"].tolist()) for _, t in first.items]
    assert sizes == [tuple(t["image_size"].tolist()) for _, t in again.items]
    assert set(sizes[0::2]) == {(64, 64), (128, 128)} and set(sizes[1::2]) == {(64, 96), (128, 192)}
    for (_, t), (image, target) in zip(first.items, items * 8):
        scale = t["image_size"][0].item() / image.shape[-2]
        torch.testing.assert_close(t["boxes"], target["boxes"] * scale)
    model = _model(min_size=128, max_size=192)
    model.transform._skip_resize = True
    cache = cache_pose_features(model, items)
    assert [t["image_size"].tolist() for _, t in cache.items] == [[64, 64], [64, 96]]
    torch.testing.assert_close(cache[1][1]["boxes"], items[1][1]["boxes"])
    assert model.training and model.transform.training


def test_the_cache_keeps_the_levels_in_the_backbones_order():
    # MultiScaleRoIAlign reads the levels it lists in the feature dict's order (finest first),
    # whatever order it lists them in: the cache must hand them over in that order too.
    model = _model(pose_jitter_scale=0.0, pose_jitter_shift=0.0, pose_gt_jitter=1)
    model.roi_heads.pose_roi_pool.featmap_names = ["3", "1", "2", "0"]
    items = _items()
    cache = cache_pose_features(model, items, dtype=torch.float32)
    assert cache.level_names == ["0", "1", "2", "3"]
    branch = PoseBranchOnFeatures(model, level_names=cache.level_names)
    for i, (image, target) in enumerate(items):
        actual = branch([cache[i][0]], [cache[i][1]])["loss_pose"]
        torch.testing.assert_close(actual, _live_pose_loss(model, image, target), rtol=1e-5, atol=1e-7)


def test_a_cache_larger_than_the_memory_it_may_use_fails_as_soon_as_it_is_known(monkeypatch):
    from torchvision_pose.engine import feature_cache

    model = _model()
    items = _items() + _items()[:1]  # 64x64, 96x64 (1.5 times the features), 64x64
    item_bytes = cache_pose_features(model, items[:1]).nbytes
    wide_bytes = cache_pose_features(model, items[1:2]).nbytes
    assert wide_bytes > item_bytes
    # After the wide image the estimate is what is held plus the largest item's size per item to come.
    assert len(cache_pose_features(model, items, max_bytes=item_bytes + 2 * wide_bytes)) == 3
    # A user's choice of sizes, reported by the CLI without a traceback (a MemoryError is not).
    from torchvision_pose.engine.errors import USER_ERRORS

    assert issubclass(FeatureCacheTooLargeError, MemoryError) and FeatureCacheTooLargeError in USER_ERRORS
    # The first image's size times three would fit: the larger second one is counted as it comes.
    with pytest.raises(FeatureCacheTooLargeError, match=r"up to .* MiB per image and draw x 3 draws"):
        cache_pose_features(model, items, max_bytes=3 * item_bytes)
    reads = []

    class Counted(torch.utils.data.Dataset):
        def __len__(self):
            return len(items)

        def __getitem__(self, i):
            reads.append(i)
            return items[i]

    with pytest.raises(MemoryError, match=r"feature_cache: the cache would hold about .* GiB \(up to .* MiB per "
                                          r"image and draw x 6 draws\), more than the .* GiB of memory it may use"):
        cache_pose_features(model, Counted(), copies=2, max_bytes=6 * item_bytes - 1)
    assert reads == [0]  # nothing computed past the first image
    # By default: the memory available now, shared by the node's processes.
    monkeypatch.setattr(feature_cache, "_available_memory", lambda: 4 * item_bytes)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    assert len(cache_pose_features(model, items)) == 3
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    with pytest.raises(MemoryError, match="x 3 draws"):
        cache_pose_features(model, items)
    monkeypatch.setattr(feature_cache, "_available_memory", lambda: None)  # unknown: not checked
    assert len(cache_pose_features(model, items)) == 3
    available = feature_cache._available_memory()
    assert available is None or available > 0


def test_bad_inputs_are_named():
    model = _model()
    with pytest.raises(ValueError, match="copies must be an int >= 1, instead got 0"):
        cache_pose_features(model, _items(), copies=0)
    image, target = _items()[0]
    del target["rotations"]
    with pytest.raises(ValueError, match=r"item 0: the target lacks \['rotations'\]"):
        cache_pose_features(model, [(image, target)])
    with pytest.raises(ValueError, match="pose_gt_jitter must be >= 1, instead got 0"):
        PoseBranchOnFeatures(_model(pose_gt_jitter=0))
    with pytest.raises(ValueError, match="pose_gt_jitter must be >= 1, instead got 0"):
        check_pose_gt_jitter(_model(pose_gt_jitter=0))
    check_pose_gt_jitter(_model(pose_gt_jitter=1))
    with pytest.raises(ValueError, match="roi_heads.pose_roi_pool"):
        cache_pose_features(torch.nn.Linear(2, 2), _items())
    with pytest.raises(ValueError, match="feature_cache needs trainable='pose'.*trainable='all'"):
        TrainConfig.from_dict({"feature_cache": 1})
    with pytest.raises(ValueError, match="feature_cache must be >= 0, instead got -1"):
        TrainConfig.from_dict({"feature_cache": -1, "trainable": "pose"})


def test_features_beyond_the_storage_dtypes_range_are_refused_not_stored_as_inf():
    model = _model()
    items = _items()
    scaled = [items[0], (items[1][0] * 1e6, items[1][1])]  # huge pixels: features far beyond float16's 65504
    model.eval()
    with torch.no_grad():
        live = model.backbone(model.transform([scaled[1][0]])[0].tensors)
    model.train()
    assert max(float(v.abs().max()) for v in live.values()) > torch.finfo(torch.float16).max  # the premise
    with pytest.raises(ValueError, match=r"dataset item 1 \(draw 0\): the backbone's features reach .*beyond the "
                                         r"largest torch.float16 \(6.55e\+04\).*feature_cache: 0"):
        cache_pose_features(model, scaled)
    cache = cache_pose_features(model, scaled, dtype=torch.float32)  # a wider dtype holds them
    assert all(bool(torch.isfinite(flat).all()) for flat, _ in cache.items)
    broken = [(torch.full_like(items[0][0], float("nan")), items[0][1])]
    with pytest.raises(ValueError, match=r"dataset item 0 \(draw 0\): the backbone's features are not finite"):
        cache_pose_features(model, broken, dtype=torch.float32)


def _pose_stage(tmp_path, init, data, name, iterations, **extra):
    return TrainConfig.from_dict({
        "dataset": "synthetic", "data": str(data), "synthetic_images": 8, "synthetic_test_images": 4,
        "synthetic_size": [96, 72], "min_size": 72, "max_size": 96, "val_split": None,
        "model_kwargs": _tiny_kwargs(), "init": str(init), "trainable": "pose", "feature_cache": 2,
        "pose_gt_jitter": 4, "pose_rois_per_image": 16, "iterations": iterations, "batch_size": 2,
        "optimizer": "adamw", "lr": 1e-3, "warmup_iters": 0, "lr_schedule": "constant", "checkpoint_every": 2,
        "workers": 0, "progress": False, "output": str(tmp_path / name), **extra,
    })


def _tiny_kwargs():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from tiny import MODEL_KWARGS

    from torchvision_pose.engine.config import parse_key_values

    return parse_key_values(MODEL_KWARGS)


def test_train_with_feature_cache_trains_only_the_pose_branch_and_resumes(tmp_path, tmp_path_factory, monkeypatch):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from tiny import data_dir, one_thread, tiny_run

    from torchvision_pose.engine.builders import load_trained_model
    from torchvision_pose.engine.checkpoint import load_checkpoint
    from torchvision_pose.engine.run import train

    init = tiny_run(tmp_path_factory) / "checkpoint.pt"
    data = data_dir(tmp_path_factory)
    from torchvision_pose.engine import checkpoint as ckpt_io

    save = ckpt_io.save_checkpoint

    def save_then_crash(state, path):
        save(state, path)
        if state["step"] == 2:
            raise KeyboardInterrupt  # a crash right after the first checkpoint

    with one_thread():
        straight = train(_pose_stage(tmp_path, init, data, "straight", 4))
        monkeypatch.setattr(ckpt_io, "save_checkpoint", save_then_crash)
        with pytest.raises(KeyboardInterrupt):
            train(_pose_stage(tmp_path, init, data, "resumed", 4))
        monkeypatch.setattr(ckpt_io, "save_checkpoint", save)
        resumed = train(_pose_stage(tmp_path, init, data, "resumed", 4, resume="last"))
    assert resumed.resumed_from == 2
    assert straight.step == resumed.step == 4
    assert set(straight.losses) == {"loss_pose"}
    assert resumed.losses == straight.losses

    before = load_checkpoint(init)["model"]
    after = load_checkpoint(straight.checkpoint)["model"]
    resumed_state = load_checkpoint(resumed.checkpoint)["model"]
    pose_keys = [k for k in after if k.startswith(("roi_heads.pose_head", "roi_heads.pose_predictor"))]
    assert pose_keys
    assert any(not torch.equal(before[k], after[k]) for k in pose_keys)
    for k in (k for k, v in after.items() if isinstance(v, torch.Tensor)):
        torch.testing.assert_close(resumed_state[k], after[k])
        if k not in pose_keys:
            torch.testing.assert_close(after[k], before[k], msg=f"{k} changed but is frozen")
    model, _, _ = load_trained_model(straight.checkpoint)  # an ordinary checkpoint of the whole model
    assert model.roi_heads.pose_gt_jitter == 4
    summary = json.loads((tmp_path / "straight" / "summary.json").read_text())
    assert summary["step"] == 4


def test_epochs_count_passes_over_the_images_not_the_cached_draws(tmp_path, tmp_path_factory):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from tiny import data_dir, one_thread, tiny_run

    from torchvision_pose.engine.run import train

    init = tiny_run(tmp_path_factory) / "checkpoint.pt"
    with one_thread():
        # 8 images, batch 2, 2 draws each: one epoch is 4 steps, not the 8 of a pass over the draws.
        result = train(_pose_stage(tmp_path, init, data_dir(tmp_path_factory), "epoch", None, epochs=1))
    assert result.step == 4
    # The checkpoint's epoch (that of the next step) counts the same passes: the run did one.
    from torchvision_pose.engine.checkpoint import load_checkpoint

    assert load_checkpoint(result.checkpoint)["epoch"] == 1
