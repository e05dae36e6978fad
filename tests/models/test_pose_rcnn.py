"""Tests of torchvision_pose/models/pose_rcnn.py: PoseRCNN, the builders, add_pose_head, set_trainable."""

import io
import warnings

import pytest
import torch
from _posercnn_testing import (
    TINY,
    H,
    W,
    TinyBackbone,
    camera,
    empty_scene,
    images,
    scene,
    tiny_detector_parts,
    tiny_model,
    tiny_resnet18,
)
from torch import nn
from torchvision.models.detection import FasterRCNN, fasterrcnn_mobilenet_v3_large_fpn
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops.misc import FrozenBatchNorm2d

from torchvision_pose.models import (
    BoxOnlyPosePredictor,
    PoseHead,
    PosePredictor,
    PoseRCNN,
    PoseRCNNTransform,
    PoseRoIHeads,
    add_pose_head,
    posercnn_mobilenet_v3_large_fpn,
    posercnn_resnet18_fpn,
    posercnn_resnet50_fpn,
    posercnn_resnet50_fpn_v2,
    set_trainable,
)
from torchvision_pose.models.pose_rcnn import _load_detector_weights
from torchvision_pose.objects import ObjectSet
from torchvision_pose.ops import AllLevelsRoIAlign, NonLocalBlock2d, PoseCoder, quaternion_to_matrix

POSE_KEYS = {"boxes", "labels", "scores", "rotations", "quaternions", "translations"}


def train_targets(objects):
    return [scene(objects, 0), scene(objects, 1)]


def _same_weights(objects, **kwargs):
    """``tiny_model(objects)`` and ``tiny_model(objects, **kwargs)``, built from the same seed."""
    torch.manual_seed(0)
    base = tiny_model(objects)
    torch.manual_seed(0)
    return base, tiny_model(objects, **kwargs)


def assert_valid_poses(result):
    for r in result:
        assert set(r) >= POSE_KEYS
        n = r["boxes"].shape[0]
        R, q, t = r["rotations"], r["quaternions"], r["translations"]
        assert R.shape == (n, 3, 3) and q.shape == (n, 4) and t.shape == (n, 3)
        torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3).expand(n, 3, 3), atol=1e-5, rtol=0)
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(n), atol=1e-5, rtol=0)
        torch.testing.assert_close(quaternion_to_matrix(q), R, atol=1e-5, rtol=0)
        assert (q[:, 0] >= 0).all() and torch.isfinite(t).all()


# ------------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------------


class TestTraining:
    def test_forward_backward_reaches_predictor_and_non_local(self, objects):
        model = tiny_model(objects, pose_gt_jitter=2).train()
        losses = model(images(), train_targets(objects))
        assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg", "loss_pose"}
        assert all(torch.isfinite(v) for v in losses.values())
        sum(losses.values()).backward()
        rh = model.roi_heads
        assert rh.pose_predictor.rot_pred.weight.grad.abs().sum() > 0
        assert rh.pose_predictor.trans_pred.weight.grad.abs().sum() > 0
        nl = rh.pose_head.non_local
        assert isinstance(nl, NonLocalBlock2d)
        w_last = list(nl.W.parameters())[-1]  # W's zero-initialised last layer
        assert w_last.grad is not None and w_last.grad.abs().sum() > 0
        assert model.backbone[0][0].weight.grad.abs().sum() > 0  # the pose loss reaches the backbone too

    def test_image_without_objects_gives_exact_zero_pose_loss(self, objects):
        model = tiny_model(objects, pose_gt_jitter=2).train()
        losses = model(images(), [empty_scene(), empty_scene()])
        assert losses["loss_pose"].item() == 0.0
        assert losses["loss_pose"].requires_grad
        losses["loss_pose"].backward()
        assert model.roi_heads.pose_predictor.rot_pred.weight.grad is not None

    @pytest.mark.parametrize(
        "kwargs",
        [
            dict(rotation_repr="6d"),
            dict(class_agnostic_pose=True),
            dict(non_local=False),
            dict(pose_loss="symmetric+corners"),
            dict(pose_parameterization="direct"),
            dict(non_local_scale=True),
            dict(pose_roi_output_size=7),
            dict(pose_roi_output_size=7, pose_roi_all_levels=True),
            dict(pose_depth_prior="roi"),
        ],
        ids=["6d", "class_agnostic", "no_non_local", "symmetric+corners", "direct", "non_local_scale", "roi_7x7",
             "roi_7x7_all_levels", "roi_depth_prior"],
    )
    def test_options(self, objects, kwargs):
        model = tiny_model(objects, **kwargs).train()
        if "non_local_scale" in kwargs:
            assert model.roi_heads.pose_head.non_local.use_scale
        if "pose_roi_output_size" in kwargs:
            assert model.roi_heads.pose_roi_pool.output_size == (7, 7)
            assert model.roi_heads.pose_head.non_local is not None
        if kwargs.get("pose_roi_all_levels"):
            assert isinstance(model.roi_heads.pose_roi_pool, AllLevelsRoIAlign)
            assert model.roi_heads.pose_roi_pool.featmap_names == model.roi_heads.box_roi_pool.featmap_names
        losses = model(images(), train_targets(objects))
        assert torch.isfinite(losses["loss_pose"]) and losses["loss_pose"] > 0
        losses["loss_pose"].backward()
        model.eval()
        with torch.no_grad():
            assert_valid_poses(model(images(), intrinsics=camera()))

    def test_non_local_scale_is_never_dropped(self, objects):
        # The flag configures the default head: with the box-only head or a given head that does
        # not scale, it would be silently lost (and still recorded in a checkpoint).
        with pytest.raises(ValueError, match=r"non_local_scale=True configures the default PoseHead's non-local "
                                             r"block, instead got box_only_pose=True"):
            tiny_model(objects, box_only_pose=True, non_local_scale=True)
        unscaled = PoseHead(32, 14, non_local_channels=8, conv_channels=16, representation_size=32)
        with pytest.raises(ValueError, match=r"instead got a given pose_head \(PoseHead\)"):
            tiny_model(objects, pose_head=unscaled, pose_representation_size=32, non_local_scale=True)
        scaled = PoseHead(32, 14, non_local_channels=8, conv_channels=16, representation_size=32,
                          non_local_scale=True)
        model = tiny_model(objects, pose_head=scaled, pose_representation_size=32, non_local_scale=True)
        assert model.roi_heads.pose_head is scaled

    def test_class_agnostic_pose_is_never_dropped(self, objects):
        # The flag builds the default predictor: a given per-class one would silently replace it.
        with pytest.raises(ValueError, match=r"class_agnostic_pose=True builds the default pose predictor, instead "
                                             r"got a given per-class pose_predictor \(PosePredictor\)"):
            tiny_model(objects, pose_predictor=PosePredictor(32, objects.num_classes), pose_representation_size=32,
                       class_agnostic_pose=True)
        agnostic = PosePredictor(32, objects.num_classes, class_agnostic=True)
        model = tiny_model(objects, pose_predictor=agnostic, pose_representation_size=32, class_agnostic_pose=True)
        assert model.roi_heads.pose_predictor is agnostic
        # The box-only predictor is class-agnostic, and a given one is kept rather than replaced.
        given = BoxOnlyPosePredictor()
        model = tiny_model(objects, box_only_pose=True, pose_predictor=given, class_agnostic_pose=True)
        assert model.roi_heads.pose_predictor is given
        with pytest.raises(ValueError, match=r"pose_predictor.rotation_dim must match pose_coder.rotation_dim \(6"):
            tiny_model(objects, box_only_pose=True, pose_predictor=BoxOnlyPosePredictor(4), rotation_repr="6d")

    def test_pose_roi_output_size_sizes_pooler_and_head(self, objects):
        # The pooled map and the head agree on the size, and the head's input is that size.
        model = tiny_model(objects, pose_roi_output_size=7).eval()
        features = {"0": torch.rand(1, 32, 24, 32)}
        boxes = [torch.tensor([[4.0, 4.0, 60.0, 50.0], [10.0, 20.0, 30.0, 40.0]])]
        pooled = model.roi_heads.pose_roi_pool(features, boxes, [(96, 128)])
        assert pooled.shape[-2:] == (7, 7)
        assert model.roi_heads.pose_head(pooled).shape[0] == 2
        assert tiny_model(objects).roi_heads.pose_roi_pool.output_size == (14, 14)

    def test_pose_roi_all_levels_pools_every_level(self, objects):
        # On an FPN's four levels (the tiny backbone has one): the same weights read with either
        # pooler give the same detections but different poses, as the coarser levels now count too.
        model = tiny_resnet18(objects, pose_roi_all_levels=True).eval()
        pool = model.roi_heads.pose_roi_pool
        assert isinstance(pool, AllLevelsRoIAlign) and pool.output_size == (14, 14) and pool.fusion == "max"
        assert pool.featmap_names == ["0", "1", "2", "3"]
        plain = tiny_resnet18(objects).eval()
        assert isinstance(plain.roi_heads.pose_roi_pool, MultiScaleRoIAlign)
        plain.load_state_dict(model.state_dict())
        with torch.no_grad():
            a, b = model(images(), intrinsics=camera()), plain(images(), intrinsics=camera())
        assert sum(len(x["boxes"]) for x in a) > 0
        for x, y in zip(a, b):
            torch.testing.assert_close(x["boxes"], y["boxes"])
        assert any(not torch.allclose(x["translations"], y["translations"]) for x, y in zip(a, b))
        assert_valid_poses(a)

    def test_pose_roi_all_levels_is_never_dropped(self, objects):
        with pytest.raises(ValueError, match=r"pose_roi_all_levels=True builds the default pose RoI pooler, instead "
                                             r"got box_only_pose=True"):
            tiny_model(objects, box_only_pose=True, pose_roi_all_levels=True)
        with pytest.raises(ValueError, match=r"instead got a given pose_roi_pool \(MultiScaleRoIAlign\); pass "
                                             r"AllLevelsRoIAlign as pose_roi_pool instead"):
            tiny_model(objects, pose_roi_pool=MultiScaleRoIAlign(["0"], 7, 2), pose_roi_all_levels=True)
        with pytest.raises(ValueError, match=r"pose_roi_all_levels must be a bool, instead got 1"):
            tiny_model(objects, pose_roi_all_levels=1)

    @pytest.mark.parametrize("size", [0, -3, 7.0, True, "7"])  # None is valid: the default 14
    def test_pose_roi_output_size_refuses_bad_values(self, objects, size):
        with pytest.raises(ValueError, match=rf"pose_roi_output_size must be a positive int or None, instead got "
                                             rf"{size!r}"):
            tiny_model(objects, pose_roi_output_size=size)

    def test_pose_roi_output_size_is_never_dropped(self, objects):
        # Like non_local_scale: it configures the default pooler only, so with a given pooler or the
        # box-only head it would be silently lost.
        with pytest.raises(ValueError, match=r"pose_roi_output_size=7 sizes the default pose RoI pooler, instead got "
                                             r"box_only_pose=True, which pools 1x1"):
            tiny_model(objects, box_only_pose=True, pose_roi_output_size=7)
        for size in (7, 14):  # 14 too: given explicitly it must not be ignored either
            with pytest.raises(ValueError, match=rf"pose_roi_output_size={size} sizes the default pose RoI pooler, "
                                                 r"instead got a given pose_roi_pool \(MultiScaleRoIAlign\); set its "
                                                 r"output_size instead"):
                tiny_model(objects, pose_roi_pool=MultiScaleRoIAlign(["0"], 7, 2), pose_roi_output_size=size)
        assert tiny_model(objects, pose_roi_output_size=None).roi_heads.pose_roi_pool.output_size == (14, 14)

    def test_direct_parameterization_reaches_the_loss_and_the_decoder(self, objects):
        # The same weights give another loss and other poses when only the parameterization
        # changes: the coder is the one the model was built with, in training and inference.
        roi, direct = _same_weights(objects, pose_parameterization="direct")
        roi.train(), direct.train()
        assert direct.pose_coder.parameterization == "direct" and roi.pose_coder.parameterization == "roi"
        torch.manual_seed(1)
        a = roi(images(), train_targets(objects))["loss_pose"]
        torch.manual_seed(1)
        b = direct(images(), train_targets(objects))["loss_pose"]
        assert torch.isfinite(b) and not torch.allclose(a, b)
        direct.eval()
        codes = {}
        direct.roi_heads.pose_predictor.register_forward_hook(lambda m, i, o: codes.update(out=o))
        with torch.no_grad():
            out = direct(images(1), intrinsics=camera())[0]
        labels = out["labels"]
        idx = torch.arange(labels.shape[0])
        coder = PoseCoder(parameterization="direct")
        R, t = coder.decode(codes["out"][0][idx, labels], codes["out"][1][idx, labels], out["boxes"], camera(),
                            direct.objects.ref_sizes[labels - 1])
        torch.testing.assert_close(out["translations"], t, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out["rotations"], R, atol=1e-4, rtol=1e-4)

    def test_the_depth_prior_reaches_the_decoder(self, objects):
        # The same weights, the other prior: the same codes, depths in the closed-form ratio.
        image, roi = _same_weights(objects, pose_depth_prior="roi")
        image.eval(), roi.eval()
        assert roi.pose_coder.depth_prior == "roi" and image.pose_coder.depth_prior == "image"
        assert roi.roi_heads.pose_depth_prior == "roi"
        with torch.no_grad():
            a, b = image(images(1), intrinsics=camera())[0], roi(images(1), intrinsics=camera())[0]
        assert torch.equal(a["boxes"], b["boxes"]) and a["boxes"].shape[0] > 0
        K = camera()
        centres = torch.stack([(a["boxes"][:, 0] + a["boxes"][:, 2]) / 2, (a["boxes"][:, 1] + a["boxes"][:, 3]) / 2,
                               torch.ones(a["boxes"].shape[0])], 1)
        rays = torch.linalg.solve(K, centres.T).T
        ratio = (rays * rays).sum(1) ** 0.75  # z_prior(roi) / z_prior(image)
        torch.testing.assert_close(b["translations"], a["translations"] * ratio[:, None], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(b["rotations"], a["rotations"], atol=1e-6, rtol=0)
        with pytest.raises(ValueError, match=r"depth_prior='roi' applies to the 'roi' parameterization"):
            tiny_model(objects, pose_parameterization="direct", pose_depth_prior="roi")

    def test_rotation_repr_sets_the_predictor(self, objects):
        model = tiny_model(objects, rotation_repr="6d", class_agnostic_pose=True)
        assert model.pose_coder.rotation_repr == "6d"
        assert model.roi_heads.pose_predictor.rot_pred.out_features == 6

    def test_intrinsics_argument_in_training(self, objects):
        targets = [{k: v for k, v in t.items() if k != "intrinsics"} for t in train_targets(objects)]
        model = tiny_model(objects).train()
        torch.manual_seed(0)
        a = model(images(), targets, intrinsics=camera())
        torch.manual_seed(0)
        b = model(images(), train_targets(objects))
        torch.testing.assert_close(a["loss_pose"], b["loss_pose"])

    def test_box_only_baseline(self, objects):
        model = tiny_model(objects, box_only_pose=True)
        assert isinstance(model.roi_heads.pose_predictor, BoxOnlyPosePredictor)
        model.train()
        losses = model(images(), train_targets(objects))
        assert torch.isfinite(losses["loss_pose"]) and losses["loss_pose"] > 0
        model.eval()
        with torch.no_grad():
            out = model(images(1), intrinsics=camera())[0]
        assert_valid_poses([out])
        rot, trans = PoseCoder().box_only_code(out["boxes"].shape[0])
        R, t = PoseCoder().decode(rot, trans, out["boxes"], camera(), model.objects.ref_sizes[out["labels"] - 1])
        torch.testing.assert_close(out["rotations"], R, atol=1e-5, rtol=0)
        torch.testing.assert_close(out["translations"], t, atol=1e-5, rtol=0)

    def test_autocast_bf16(self, objects):
        # Under mixed precision the head runs in bf16, the pose geometry in float32.
        model = tiny_model(objects).train()
        targets = train_targets(objects)  # float32 ground truth, built outside autocast
        with torch.autocast("cpu", dtype=torch.bfloat16):
            losses = model(images(), targets)
            assert losses["loss_pose"].dtype == torch.float32 and torch.isfinite(losses["loss_pose"])
            losses["loss_pose"].backward()
            model.eval()
            with torch.no_grad():
                out = model(images(), intrinsics=camera())
        assert out[0]["rotations"].dtype == torch.float32
        assert_valid_poses(out)

    def test_overfit_two_images(self, objects):
        # ~100 steps on 2 fixed images with fixed boxes: the pose branch must fit them.
        model = tiny_model(objects, pose_gt_jitter=4, pose_rois_per_image=16)
        set_trainable(model, "pose").train()
        imgs, targets = images(), train_targets(objects)

        def measured() -> float:
            torch.manual_seed(123)  # the same RoI sample and jitter before and after
            with torch.no_grad():
                return model(imgs, targets)["loss_pose"].item()

        before = measured()
        optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
        for _ in range(100):
            loss = model(imgs, targets)["loss_pose"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        after = measured()
        print(f"loss_pose {before:.4f} -> {after:.4f}")
        assert after < before / 4, (before, after)


# ------------------------------------------------------------------------------------------------
# inference
# ------------------------------------------------------------------------------------------------


class TestInference:
    def test_outputs(self, objects):
        model = tiny_model(objects).eval()
        with torch.no_grad():
            out = model(images(), intrinsics=camera())
        assert len(out) == 2
        assert all(set(r) == POSE_KEYS for r in out)
        assert out[0]["boxes"].shape[0] > 0
        assert_valid_poses(out)

    def test_intrinsics_forms_agree(self, objects):
        model = tiny_model(objects).eval()
        imgs, K = images(), camera()
        with torch.no_grad():
            shared = model(imgs, intrinsics=K)
            as_list = model(imgs, intrinsics=[K, K.clone()])
            batched = model(imgs, intrinsics=K.expand(2, 3, 3))
            in_targets = model(imgs, [{"intrinsics": K}, {"intrinsics": K}])
            as_double = model(imgs, intrinsics=K.double())
        for other in (as_list, batched, in_targets, as_double):
            for a, b in zip(shared, other):
                for key in POSE_KEYS:
                    torch.testing.assert_close(a[key], b[key])

    def test_per_image_intrinsics_are_used(self, objects):
        model = tiny_model(objects).eval()
        img = images(1)[0]
        K2 = camera() * torch.tensor([[2.0], [2.0], [1.0]])
        with torch.no_grad():
            a, b = model([img, img], intrinsics=[camera(), K2])
        torch.testing.assert_close(a["boxes"], b["boxes"])
        assert not torch.allclose(a["translations"], b["translations"])

    def test_metrics_evaluate_calls_it_with_intrinsics(self, objects):
        # PoseRCNN takes intrinsics as a keyword (its second argument is targets): the evaluator
        # calls it so, where any other predictor is called as predictor(images, Ks).
        from torchvision_pose.metrics import evaluate

        model = tiny_model(objects).eval()
        imgs = images()
        targets = [{**scene(objects, i), "intrinsics": camera()} for i in range(2)]
        got = evaluate(model, list(zip(imgs, targets)), objects, batch_size=2)
        wrapped = evaluate(lambda ims, Ks: model(ims, intrinsics=Ks), list(zip(imgs, targets)), objects, batch_size=2)
        assert got["overall"] == wrapped["overall"]
        with pytest.raises(ValueError, match="a PoseRCNN in training mode, which needs targets"):
            evaluate(model.train(), list(zip(imgs, targets)), objects)

    def test_poses_are_in_the_original_camera(self, objects):
        # With the image resized by the transform, decoding the raw codes against the *output*
        # boxes and the *original* K gives the returned poses: boxes and K were mapped together.
        model = tiny_model(objects, min_size=64, max_size=90).eval()
        codes = {}
        model.roi_heads.pose_predictor.register_forward_hook(lambda m, i, o: codes.update(out=o))
        with torch.no_grad():
            out = model(images(1), intrinsics=camera())[0]
        assert out["boxes"][:, 2:].max() > 64  # boxes are back in the 128x96 frame
        rot, trans = codes["out"]
        labels = out["labels"]
        idx = torch.arange(labels.shape[0])
        R, t = PoseCoder().decode(
            rot[idx, labels], trans[idx, labels], out["boxes"], camera(), model.objects.ref_sizes[labels - 1]
        )
        torch.testing.assert_close(out["rotations"], R, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out["translations"], t, atol=1e-4, rtol=1e-4)

    def test_mask_branch_beside_pose(self, objects):
        from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
        from torchvision.ops import MultiScaleRoIAlign

        model = tiny_model(objects)
        model.roi_heads.mask_roi_pool = MultiScaleRoIAlign(["0"], 14, 2)
        model.roi_heads.mask_head = MaskRCNNHeads(32, (16,), 1)
        model.roi_heads.mask_predictor = MaskRCNNPredictor(16, 16, objects.num_classes)
        targets = train_targets(objects)
        for t in targets:
            t["masks"] = torch.ones(t["boxes"].shape[0], H, W, dtype=torch.uint8)
        losses = model.train()(images(), targets)
        assert {"loss_mask", "loss_pose"} <= set(losses)
        with torch.no_grad():
            out = model.eval()(images(), intrinsics=camera())
        assert out[0]["masks"].shape[-2:] == (H, W)
        assert_valid_poses(out)


# ------------------------------------------------------------------------------------------------
# add_pose_head, set_trainable, state_dict
# ------------------------------------------------------------------------------------------------


def torchvision_detector(num_classes: int = 3) -> FasterRCNN:
    torch.manual_seed(1)
    options = {k: v for k, v in TINY.items() if not k.startswith(("pose", "non_local"))}
    return FasterRCNN(TinyBackbone(), **options, **tiny_detector_parts(num_classes))


class TestAddPoseHead:
    def test_detections_identical_to_torchvision(self, objects):
        detector = torchvision_detector().eval()
        model = add_pose_head(detector, objects, non_local_channels=16, pose_head_channels=32, pose_representation_size=64)
        assert isinstance(model, PoseRCNN) and isinstance(model.roi_heads, PoseRoIHeads)
        assert isinstance(model.transform, PoseRCNNTransform) and not model.training
        imgs = images()
        with torch.no_grad():
            expected = detector(imgs)
            got = model(imgs, intrinsics=camera())
        assert expected[0]["boxes"].shape[0] > 0
        for e, g in zip(expected, got):
            for key in ("boxes", "labels", "scores"):
                assert torch.equal(e[key], g[key])
        assert_valid_poses(got)

    def test_real_torchvision_builder(self, objects):
        detector = fasterrcnn_mobilenet_v3_large_fpn(
            weights=None, weights_backbone=None, num_classes=3, min_size=96, max_size=128, box_score_thresh=0.0,
            box_detections_per_img=4, rpn_score_thresh=0.0,
        ).eval()
        model = add_pose_head(detector, objects, pose_head_channels=32, pose_representation_size=64)
        img = images(1)
        with torch.no_grad():
            expected, got = detector(img)[0], model(img, intrinsics=camera())[0]
        for key in ("boxes", "labels", "scores"):
            assert torch.equal(expected[key], got[key])
        # the pooler of every level reads the box pooler's levels of the given detector
        all_levels = add_pose_head(detector, objects, pose_head_channels=32, pose_representation_size=64,
                                   pose_roi_all_levels=True)
        pool = all_levels.roi_heads.pose_roi_pool
        assert isinstance(pool, AllLevelsRoIAlign)
        assert pool.featmap_names == detector.roi_heads.box_roi_pool.featmap_names
        with torch.no_grad():
            assert torch.equal(all_levels(img, intrinsics=camera())[0]["boxes"], expected["boxes"])

    def test_a_half_precision_detector_keeps_float32_geometry(self, objects):
        model = add_pose_head(torchvision_detector().to(torch.bfloat16), objects)
        assert model.roi_heads.pose_predictor.rot_pred.weight.dtype == torch.bfloat16
        assert model.objects.points.dtype == model.objects.ref_sizes.dtype == torch.float32
        assert objects.points.dtype == torch.float32 and model.objects is not objects
        for name, value in objects.named_buffers():  # not rounded through bfloat16 on the way
            assert torch.equal(dict(model.objects.named_buffers())[name], value), name

    def test_copy_or_share(self, objects):
        detector = torchvision_detector()
        copied = add_pose_head(detector, objects)
        assert type(detector.roi_heads).__name__ == "RoIHeads"  # the original is untouched
        assert copied.backbone is not detector.backbone
        shared = add_pose_head(detector, objects, inplace=True)
        assert shared.backbone is detector.backbone and shared.rpn is detector.rpn
        assert shared.roi_heads.box_head is detector.roi_heads.box_head

    def test_errors(self, objects):
        with pytest.raises(ValueError, match="box predictor must score len\\(objects\\) \\+ 1 = 3 classes .* instead got 5"):
            add_pose_head(torchvision_detector(5), objects)
        with pytest.raises(TypeError, match="model must be a torchvision FasterRCNN, instead got Linear"):
            add_pose_head(nn.Linear(2, 2), objects)
        with pytest.raises(TypeError, match="model is already a PoseRCNN"):
            add_pose_head(tiny_model(objects), objects)
        with pytest.raises(TypeError, match="objects must be an ObjectSet, instead got list"):
            add_pose_head(torchvision_detector(), [])


def pose_param_names(model):
    return {n for n, _ in model.named_parameters() if n.startswith("roi_heads.pose_")}


class TestSetTrainable:
    def test_pose_detector_all(self, objects):
        model = tiny_model(objects)
        names = {n for n, _ in model.named_parameters()}
        pose = pose_param_names(model)
        assert pose and pose < names

        set_trainable(model, "pose")
        assert {n for n, p in model.named_parameters() if p.requires_grad} == pose
        set_trainable(model, "detector")
        assert {n for n, p in model.named_parameters() if p.requires_grad} == names - pose
        set_trainable(model, "all")
        assert all(p.requires_grad for p in model.parameters())

    def test_all_keeps_what_was_frozen_at_construction(self, objects):
        detector = torchvision_detector()
        detector.backbone[0][0].weight.requires_grad_(False)
        model = add_pose_head(detector, objects)
        set_trainable(model, "pose")
        set_trainable(model, "all")
        assert not model.backbone[0][0].weight.requires_grad
        assert model.backbone[1][0].weight.requires_grad

    def test_frozen_detector_keeps_its_batch_norm_statistics(self, objects):
        model = set_trainable(tiny_model(objects), "pose")
        model.train()
        bn = model.backbone[0][1]
        assert isinstance(bn, nn.BatchNorm2d) and not bn.training
        assert model.roi_heads.pose_head.training
        before = bn.running_mean.clone()
        loss = model(images(), train_targets(objects))["loss_pose"]
        loss.backward()
        assert torch.equal(bn.running_mean, before)
        assert model.backbone[0][0].weight.grad is None
        set_trainable(model, "all").train()
        assert bn.training

    def test_errors(self, objects):
        with pytest.raises(ValueError, match="which must be one of \\('all', 'pose', 'detector'\\), instead got 'rpn'"):
            set_trainable(tiny_model(objects), "rpn")
        with pytest.raises(TypeError, match="model must be a PoseRCNN, instead got FasterRCNN"):
            set_trainable(torchvision_detector(), "pose")


class TestStateDict:
    def test_round_trip_restores_objects(self, objects):
        model = tiny_model(objects)
        state = model.state_dict()
        assert "roi_heads.objects.points" in state and "roi_heads.objects._extra_state" in state
        g = torch.Generator().manual_seed(9)
        flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0])).numpy()  # a half turn about z
        # Same buffer shapes, different values and names: loading must bring back the originals.
        other = ObjectSet.from_points(
            [torch.rand(50, 3, generator=g) * 0.2, torch.rand(50, 3, generator=g) * 0.3],
            names=["x", "y"],
            num_points=64,
            symmetries=[[flip], None],
        )
        fresh = tiny_model(other)
        fresh.load_state_dict(state)
        assert fresh.objects.names == ["box", "can"]
        for key in ("points", "ref_sizes", "corners", "symmetries", "num_symmetries", "symmetric", "diameters"):
            assert torch.equal(getattr(fresh.objects, key), getattr(objects, key)), key
        model.eval(), fresh.eval()
        with torch.no_grad():
            a, b = model(images(1), intrinsics=camera())[0], fresh(images(1), intrinsics=camera())[0]
        for key in POSE_KEYS:
            assert torch.equal(a[key], b[key])

    def test_num_classes_comes_from_objects(self, objects):
        model = tiny_model(objects)
        assert model.roi_heads.box_predictor.cls_score.out_features == 3
        assert model.roi_heads.pose_predictor.num_classes == 3
        assert model.objects is model.roi_heads.objects


# ------------------------------------------------------------------------------------------------
# TorchScript
# ------------------------------------------------------------------------------------------------


def _script(model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.jit.script(model)


class TestTorchScript:
    @pytest.mark.parametrize("non_local, scale, all_levels",
                             [(False, False, False), (True, False, False), (True, True, False), (True, False, True)])
    def test_script_matches_eager(self, objects, non_local, scale, all_levels):
        model = tiny_model(objects, non_local=non_local, non_local_scale=scale, pose_roi_all_levels=all_levels).eval()
        scripted = _script(model)
        imgs = images()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            expected = model(imgs, intrinsics=camera())
            losses, got = scripted(imgs, None, camera())
            _, got_list = scripted(imgs, None, [camera(), camera()])
        assert losses == {}
        for e, g, gl in zip(expected, got, got_list):
            for key in POSE_KEYS:
                torch.testing.assert_close(e[key], g[key])
                torch.testing.assert_close(e[key], gl[key])
        scripted.train()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            losses, _ = scripted(imgs, train_targets(objects))
        assert torch.isfinite(losses["loss_pose"]) and losses["loss_pose"].requires_grad

    def test_scripted_model_cannot_be_saved(self, objects):
        # The pose decoder and losses run on Kornia, which TorchScript cannot compile; they stay
        # Python calls (torch.jit.ignore), so the scripted model runs in Python but cannot be saved.
        scripted = _script(tiny_model(objects, non_local=False))
        with pytest.raises(RuntimeError, match="Could not export Python function call '_pose_"), warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            torch.jit.save(scripted, io.BytesIO())

# ------------------------------------------------------------------------------------------------
# builders
# ------------------------------------------------------------------------------------------------


SMALL = dict(min_size=H, max_size=W, box_detections_per_img=3, box_score_thresh=0.0, rpn_post_nms_top_n_test=50)

BUILDERS = [
    pytest.param(posercnn_resnet50_fpn, marks=pytest.mark.slow, id="resnet50_fpn"),
    pytest.param(posercnn_resnet50_fpn_v2, marks=pytest.mark.slow, id="resnet50_fpn_v2"),
    pytest.param(posercnn_mobilenet_v3_large_fpn, id="mobilenet_v3_large_fpn"),
    pytest.param(posercnn_resnet18_fpn, id="resnet18_fpn"),
]


class TestBuilders:
    @pytest.mark.parametrize("builder", BUILDERS)
    def test_a_misspelt_option_is_refused(self, builder, objects):
        # FasterRCNN hands unknown keywords to its transform, which ignores them: without the
        # check, fpn_out_channel=64 would build the default 256-channel FPN without a word.
        with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['fpn_out_channel'\]"):
            builder(weights=None, weights_backbone=None, objects=objects, fpn_out_channel=64)
        # the transform's own options still reach it
        model = builder(weights=None, weights_backbone=None, objects=objects, size_divisible=16, **SMALL)
        assert model.transform.size_divisible == 16

    @pytest.mark.parametrize("builder", BUILDERS)
    def test_builds_and_runs(self, builder, objects):
        torch.manual_seed(0)
        model = builder(weights=None, weights_backbone=None, objects=objects, **SMALL).eval()
        assert isinstance(model, PoseRCNN) and model.roi_heads.has_pose()
        assert model.roi_heads.box_predictor.cls_score.out_features == objects.num_classes
        with torch.no_grad():
            out = model(images(1), intrinsics=camera())
        assert set(out[0]) == POSE_KEYS
        assert_valid_poses(out)

    @pytest.mark.parametrize(
        "builder", [posercnn_resnet50_fpn, posercnn_resnet50_fpn_v2, posercnn_mobilenet_v3_large_fpn, posercnn_resnet18_fpn]
    )
    def test_num_classes_must_match_objects(self, builder, objects):
        with pytest.raises(ValueError, match="num_classes must be len\\(objects\\) \\+ 1 = 3 .* instead got 91"):
            builder(weights=None, weights_backbone=None, objects=objects, num_classes=91)

    def test_objects_required(self):
        with pytest.raises(TypeError, match="objects must be an ObjectSet, instead got NoneType"):
            posercnn_resnet18_fpn(objects=None)

    def test_resnet18_options(self, objects):
        with pytest.raises(ValueError, match="weights must be None for posercnn_resnet18_fpn"):
            posercnn_resnet18_fpn(weights="COCO", objects=objects)
        model = tiny_resnet18(objects)
        assert model.backbone.out_channels == 32
        assert not any(isinstance(m, FrozenBatchNorm2d) for m in model.modules())
        assert all(p.requires_grad for p in model.parameters())  # no pretrained weights: all trainable
        gn = posercnn_resnet18_fpn(objects=objects, norm_layer=lambda c: nn.GroupNorm(8, c), fpn_out_channels=16, **SMALL)
        assert isinstance(gn.backbone.body.bn1, nn.GroupNorm)
        gn.train()
        losses = gn(images(), train_targets(objects))
        assert torch.isfinite(sum(losses.values()))

    def test_detector_weights_initialise_all_but_the_pose_branch(self, objects):
        torch.manual_seed(3)
        coco_like = fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, num_classes=91)
        model = posercnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, objects=objects)
        pose_before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("roi_heads.pose_")}
        predictor_before = model.roi_heads.box_predictor.cls_score.weight.clone()
        _load_detector_weights(model, coco_like.state_dict(), num_categories=91)
        state = model.state_dict()
        for k, v in coco_like.state_dict().items():
            if not k.startswith("roi_heads.box_predictor."):
                assert torch.equal(state[k], v), k
        assert torch.equal(model.roi_heads.box_predictor.cls_score.weight, predictor_before)  # 91 != 3: not loaded
        for k, v in pose_before.items():
            assert torch.equal(state[k], v), k
        # Matching classes: the box predictor is kept too.
        same = fasterrcnn_mobilenet_v3_large_fpn(weights=None, weights_backbone=None, num_classes=3)
        _load_detector_weights(model, same.state_dict(), num_categories=3)
        assert torch.equal(model.roi_heads.box_predictor.cls_score.weight, same.roi_heads.box_predictor.cls_score.weight)

    def test_detector_weights_must_fit(self, objects):
        model = tiny_model(objects)
        with pytest.raises(RuntimeError, match="unexpected keys"):
            _load_detector_weights(model, {"foo.weight": torch.zeros(1)}, num_categories=3)
        with pytest.raises(RuntimeError, match="missing keys \\['backbone"):
            _load_detector_weights(model, {}, num_categories=3)


# ------------------------------------------------------------------------------------------------
# bad input through the model
# ------------------------------------------------------------------------------------------------


def _without(key):
    return lambda objects: [{k: v for k, v in t.items() if k != key} for t in train_targets(objects)]


def _with(index, key, value):
    def make(objects):
        targets = train_targets(objects)
        targets[index][key] = value(targets[index]) if callable(value) else value
        return targets

    return make


BAD_TRAINING = [
    ("no intrinsics", _without("intrinsics"), ValueError, r"targets\[0\] must have the keys .*missing \['intrinsics'\]"),
    ("no translations", _without("translations"), ValueError, r"missing \['translations'\]"),
    ("rotations not 3x3", _with(1, "rotations", lambda t: t["rotations"][..., :2]), ValueError,
     r"targets\[1\]\['rotations'\] must have shape \(N, 3, 3\), instead got \(2, 3, 2\)"),
    ("not orthonormal", _with(0, "rotations", lambda t: t["rotations"] + 0.1), ValueError,
     r"targets\[0\]\['rotations'\] must be rotation matrices"),
    ("translations (N, 2)", _with(0, "translations", lambda t: t["translations"][:, :2]), ValueError,
     r"targets\[0\]\['translations'\] must have shape \(2, 3\), instead got \(2, 2\)"),
    ("label outside set", _with(0, "labels", torch.tensor([1, 7])), ValueError,
     r"targets\[0\]\['labels'\] must be in \[1, 2\] \(the object set's labels\), instead got values in \[1, 7\]"),
    ("NaN translation", _with(1, "translations", lambda t: t["translations"] * float("nan")), ValueError,
     r"targets\[1\]\['translations'\] must be finite"),
    ("inf box", _with(0, "boxes", lambda t: t["boxes"] * float("inf")), ValueError, r"targets\[0\]\['boxes'\] must be finite"),
    ("degenerate box", _with(0, "boxes", lambda t: t["boxes"][:, [0, 1, 0, 3]]), ValueError,
     r"targets\[0\]\['boxes'\] must have positive width and height .* at index 0"),
    ("K singular", _with(0, "intrinsics", torch.tensor([[150.0, 0, 64], [0, 0.0, 48], [0, 0, 1]])), ValueError,
     r"targets\[0\]\['intrinsics'\] must have positive focal lengths .*fy=0.0"),
    ("K 2x3", _with(0, "intrinsics", torch.zeros(2, 3)), ValueError, r"targets\[0\]\['intrinsics'\] must have shape \(\*, 3, 3\)"),
]


@pytest.fixture(scope="module")
def model():
    """One tiny model shared by the bad-input tests (they never reach an optimizer step)."""
    return tiny_model()


class TestBadInput:
    @pytest.mark.parametrize("name, make, error, match", BAD_TRAINING, ids=[b[0] for b in BAD_TRAINING])
    def test_training(self, model, objects, name, make, error, match):
        model.train()
        with pytest.raises(error, match=match):
            model(images(), make(objects))

    def test_training_needs_targets(self, model):
        with pytest.raises(ValueError, match="targets must be given in training mode"):
            model.train()(images())

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            (dict(), ValueError, r"intrinsics are required at inference: pass model\(images, intrinsics=K\)"),
            (dict(targets=[{}, {}]), ValueError, r"targets\[0\] must have the keys \['intrinsics'\] \(inference needs them\)"),
            (dict(intrinsics=torch.eye(4)), ValueError, r"intrinsics must have shape \(\*, 3, 3\), instead got \(4, 4\)"),
            (dict(intrinsics=torch.eye(3).expand(3, 3, 3)), ValueError,
             r"intrinsics must have shape \(3, 3\) or \(2, 3, 3\) \(one per image\), instead got \(3, 3, 3\)"),
            (dict(intrinsics=[torch.eye(3)]), ValueError, r"intrinsics must have one \(3, 3\) entry per image \(2\), instead got 1"),
            (dict(intrinsics=[torch.eye(3), [[1.0]]]), TypeError, r"intrinsics\[1\] must be a torch.Tensor, instead got list"),
            (dict(intrinsics=torch.diag(torch.tensor([150.0, -1.0, 1.0]))), ValueError,
             r"intrinsics must have positive focal lengths"),
            (dict(intrinsics=torch.eye(3).long()), TypeError, r"intrinsics must be of floating-point type, instead got torch.int64"),
            (dict(intrinsics=camera(), targets=[{"intrinsics": camera()}] * 2), ValueError, "intrinsics must be given once"),
            (dict(intrinsics="K"), TypeError, "intrinsics must be a \\(3, 3\\) or \\(N, 3, 3\\) tensor or a list"),
        ],
        ids=["none", "targets_without_K", "K_4x4", "K_count", "list_count", "list_entry_type", "singular", "int", "twice", "str"],
    )
    def test_inference(self, model, kwargs, error, match):
        model.eval()
        with pytest.raises(error, match=match), torch.no_grad():
            model(images(), **kwargs)

    def test_intrinsics_on_another_device(self, model):
        # checked before any value check, which would compute on that device
        model.eval()
        with pytest.raises(ValueError, match="intrinsics must be on the images' device cpu, instead got meta"), \
                torch.no_grad():
            model(images(), intrinsics=camera().to("meta"))
        with pytest.raises(ValueError, match=r"intrinsics\[1\] must be on the images' device cpu, instead got meta"), \
                torch.no_grad():
            model(images(), intrinsics=[camera(), camera().to("meta")])
        with pytest.raises(ValueError, match=r"targets\[1\]\['intrinsics'\] must be on the images' device cpu, "
                                             r"instead got meta"), torch.no_grad():
            model(images(), [{"intrinsics": camera()}, {"intrinsics": camera().to("meta")}])
        # a tensor the model does not read may be anywhere (torchvision ignores it too)
        with torch.no_grad():
            out = model(images(), [{"intrinsics": camera(), "image_id": torch.zeros(1, device="meta")}] * 2)
        assert len(out) == 2

    def test_images_must_be_a_list(self, model):
        with pytest.raises(TypeError, match="images must be a list of \\(C, H, W\\) tensors, instead got Tensor"):
            model.eval()(torch.rand(2, 3, H, W), intrinsics=camera())

    def test_constructor(self, objects):
        with pytest.raises(ValueError, match="num_classes must be len\\(objects\\) \\+ 1 = 3 .*instead got 4"):
            PoseRCNN(TinyBackbone(), objects, num_classes=4)
        with pytest.raises(ValueError, match="box_predictor must score len\\(objects\\) \\+ 1 = 3 classes, instead got 5"):
            PoseRCNN(TinyBackbone(), objects, **tiny_detector_parts(5))
        with pytest.raises(ValueError, match="rotation_repr must be one of"):
            tiny_model(objects, rotation_repr="euler")
        with pytest.raises(ValueError, match="objects must hold at least one object"):
            PoseRCNN(TinyBackbone(), ObjectSet([], torch.zeros(0, 4, 3)))
        with pytest.raises(ValueError, match=r"pose_roi_pool.output_size must be square for the default PoseHead, "
                                             r"instead got \(14, 7\); pass a pose_head"):
            tiny_model(objects, pose_roi_pool=MultiScaleRoIAlign(["0"], (14, 7), 2))


class TestPredictPoses:
    def test_matches_forward_on_its_own_detections(self, objects):
        torch.manual_seed(0)
        model = tiny_model(objects).eval()
        imgs = images()
        with torch.no_grad():
            out = model(imgs, intrinsics=camera())
        got = model.predict_poses(imgs, [o["boxes"] for o in out], [o["labels"] for o in out], camera())
        for o, g in zip(out, got):
            assert o["boxes"].shape[0] > 0
            for key in ("rotations", "quaternions", "translations"):
                torch.testing.assert_close(g[key], o[key], atol=1e-5, rtol=1e-4)

    def test_a_model_in_training_is_run_in_eval_mode_and_left_as_it_was(self, objects):
        # In train mode the non-local block's BatchNorm would learn statistics from the given boxes.
        torch.manual_seed(0)
        model = tiny_model(objects).eval()
        imgs, box, label = images(1), [torch.tensor([[10.0, 10.0, 40.0, 50.0]])], [torch.tensor([1])]
        expected = model.predict_poses(imgs, box, label, camera())[0]
        model.train()
        stats = {k: v.clone() for k, v in model.state_dict().items() if "running" in k or "num_batches" in k}
        model.backbone.eval()  # a part the user keeps in eval mode while training stays so
        got = model.predict_poses(imgs, box, label, camera())[0]
        assert model.training and not any(m.training for m in model.backbone.modules())
        assert all(m.training for m in model.roi_heads.modules())
        assert stats and all(torch.equal(model.state_dict()[k], v) for k, v in stats.items())
        torch.testing.assert_close(got["translations"], expected["translations"])

    def test_decoding_under_autocast_uses_the_exact_boxes(self, objects):
        # The box-only pose depends on the box alone: bfloat16 features must not round it.
        model = tiny_model(objects, box_only_pose=True).eval()
        imgs, label = images(1), [torch.tensor([1])]
        box = [torch.tensor([[101.3, 20.7, 127.9, 47.1]])]
        exact = model.predict_poses(imgs, box, label, camera())[0]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            rounded = model.predict_poses(imgs, box, label, camera())[0]
        torch.testing.assert_close(rounded["translations"], exact["translations"], atol=1e-5, rtol=1e-5)

    def test_float64_boxes_give_the_float32_poses(self, objects):
        model = tiny_model(objects).eval()
        imgs, box, label = images(1), torch.tensor([[10.0, 10.0, 40.0, 50.0]]), [torch.tensor([1])]
        f32 = model.predict_poses(imgs, [box], label, camera())[0]
        f64 = model.predict_poses(imgs, [box.double()], label, camera())[0]
        for key in ("rotations", "quaternions", "translations"):
            torch.testing.assert_close(f64[key], f32[key])
        assert f64["boxes"].dtype == torch.float64  # the boxes given, returned as they came

    def test_bad_input(self, objects):
        model = tiny_model(objects).eval()
        imgs = images(1)
        box = [torch.tensor([[10.0, 10.0, 40.0, 50.0]])]
        with pytest.raises(ValueError, match="intrinsics must be given"):
            model.predict_poses(imgs, box, [torch.tensor([1])], None)
        with pytest.raises(ValueError, match="one entry per image"):
            model.predict_poses(imgs, box * 2, [torch.tensor([1])], camera())
        with pytest.raises(ValueError, match=r"labels\[0\] must be in"):
            model.predict_poses(imgs, box, [torch.tensor([99])], camera())
        with pytest.raises(ValueError, match=r"boxes\[0\] must be on the images' device cpu, instead got meta"):
            model.predict_poses(imgs, [box[0].to("meta")], [torch.tensor([1])], camera())
        with pytest.raises(ValueError, match=r"labels\[0\] must be on the images' device cpu, instead got meta"):
            model.predict_poses(imgs, box, [torch.tensor([1], device="meta")], camera())
        with pytest.raises(TypeError, match=r"labels\[0\] must be of int64 \(or int32\) type, instead got torch.uint8"):
            model.predict_poses(imgs, box, [torch.tensor([1], dtype=torch.uint8)], camera())
        with pytest.raises(ValueError, match=r"boxes\[0\] must have positive width"):
            model.predict_poses(imgs, [torch.tensor([[10.0, 10.0, 10.0, 50.0]])], [torch.tensor([1])], camera())
