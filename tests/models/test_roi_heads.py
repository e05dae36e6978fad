"""Tests of torchvision_pose/models/roi_heads.py: PoseRoIHeads, posercnn_loss, posercnn_inference,
jitter_boxes and check_pose_targets."""

import math

import pytest
import torch
from _posercnn_testing import H, W, camera, empty_scene, make_objects, rot_z, scene
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.keypoint_rcnn import KeypointRCNNHeads, KeypointRCNNPredictor
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import MultiScaleRoIAlign, box_iou

from torchvision_pose.models import (
    POSE_LOSSES,
    PoseHead,
    PosePredictor,
    PoseRoIHeads,
    check_pose_targets,
    jitter_boxes,
    posercnn_inference,
    posercnn_loss,
)
from torchvision_pose.ops import PoseCoder, quaternion_to_matrix

C = 8  # feature channels


def make_heads(object_set, /, *, rotation_repr="quat", **kwargs) -> PoseRoIHeads:
    torch.manual_seed(0)
    objects = object_set
    coder = PoseCoder(rotation_repr)
    options = dict(
        pose_roi_pool=MultiScaleRoIAlign(["0"], 14, 2),
        pose_head=PoseHead(C, 14, non_local_channels=4, conv_channels=8, representation_size=16),
        pose_predictor=PosePredictor(16, objects.num_classes, rotation_dim=coder.rotation_dim),
        objects=objects,
        pose_coder=coder,
    )
    options.update(kwargs)
    return PoseRoIHeads(
        MultiScaleRoIAlign(["0"], 7, 2),
        TwoMLPHead(C * 49, 32),
        FastRCNNPredictor(32, objects.num_classes),
        0.5,
        0.5,
        32,
        0.25,
        None,
        0.0,
        0.5,
        5,
        **options,
    )


def features(n: int = 2) -> dict[str, torch.Tensor]:
    return {"0": torch.randn(n, C, H // 4, W // 4, generator=torch.Generator().manual_seed(1))}


def proposals_around(targets, n_random: int = 20) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    out = []
    for t in targets:
        xy = torch.rand(n_random, 2, generator=g) * torch.tensor([W - 30.0, H - 30.0])
        wh = 10 + torch.rand(n_random, 2, generator=g) * 20
        rand = torch.cat([xy, xy + wh], 1)
        near = t["boxes"] + torch.randn(t["boxes"].shape, generator=g)
        out.append(torch.cat([rand, near]))
    return out


def perfect_codes(objects, targets, proposals, matched, coder, num_classes, garbage=True):
    """Per-class codes that hold the exact ground-truth code in each RoI's label slot."""
    rots, transs = [], []
    for t, p, m in zip(targets, proposals, matched):
        ref = objects.ref_sizes[t["labels"][m] - 1].to(p.dtype)
        rot, trans = coder.encode(t["rotations"][m], t["translations"][m], p, t["intrinsics"], ref)
        rots.append(rot)
        transs.append(trans)
    rot, trans = torch.cat(rots), torch.cat(transs)
    labels = torch.cat([t["labels"][m] for t, m in zip(targets, matched)])
    g = torch.Generator().manual_seed(3)
    fill = (lambda *s: torch.randn(*s, generator=g)) if garbage else (lambda *s: torch.zeros(*s))
    rot_codes = fill(rot.shape[0], num_classes, rot.shape[1]).to(rot.dtype)
    trans_codes = fill(rot.shape[0], num_classes, 3).to(rot.dtype)
    idx = torch.arange(rot.shape[0])
    rot_codes[idx, labels] = rot
    trans_codes[idx, labels] = trans
    return rot_codes, trans_codes


def loss_inputs(objects, targets):
    proposals = [t["boxes"] + 0.5 for t in targets]
    matched = [torch.arange(t["boxes"].shape[0]) for t in targets]
    return proposals, matched


def call_loss(rot_codes, trans_codes, objects, targets, proposals, matched, coder, **kwargs):
    return posercnn_loss(
        rot_codes,
        trans_codes,
        proposals,
        [t["intrinsics"] for t in targets],
        [t["rotations"] for t in targets],
        [t["translations"] for t in targets],
        [t["labels"] for t in targets],
        matched,
        objects,
        coder,
        **kwargs,
    )


# ------------------------------------------------------------------------------------------------
# posercnn_loss
# ------------------------------------------------------------------------------------------------


class TestPosercnnLoss:
    @pytest.mark.parametrize("loss", POSE_LOSSES)
    @pytest.mark.parametrize("repr_", ["quat", "6d"])
    def test_zero_at_the_ground_truth(self, loss, repr_):
        objects, coder = make_objects(), PoseCoder(repr_)
        targets = [scene(objects, 0), scene(objects, 1)]
        proposals, matched = loss_inputs(objects, targets)
        rot, trans = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes)
        value = call_loss(rot, trans, objects, targets, proposals, matched, coder, loss=loss)
        assert value.shape == ()
        assert value.item() < 1e-6

    @pytest.mark.parametrize("loss", POSE_LOSSES)
    def test_positive_and_differentiable_off_the_ground_truth(self, loss):
        objects, coder = make_objects(), PoseCoder()
        targets = [scene(objects, 0)]
        proposals, matched = loss_inputs(objects, targets)
        rot, trans = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes)
        trans = (trans + 0.2).requires_grad_()
        rot = (rot + 0.1).requires_grad_()
        value = call_loss(rot, trans, objects, targets, proposals, matched, coder, loss=loss)
        assert value.item() > 1e-4
        value.backward()
        assert trans.grad.abs().sum() > 0 and rot.grad.abs().sum() > 0

    def test_uses_the_label_slot_only(self):
        # Garbage in the other classes' slots does not change the loss.
        objects, coder = make_objects(), PoseCoder()
        targets = [scene(objects, 0)]
        proposals, matched = loss_inputs(objects, targets)
        a = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes, garbage=True)
        b = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes, garbage=False)
        la = call_loss(a[0] + 0.05, a[1] + 0.05, objects, targets, proposals, matched, coder)
        lb = call_loss(b[0] + 0.05, b[1] + 0.05, objects, targets, proposals, matched, coder)
        torch.testing.assert_close(la, lb)

    def test_class_agnostic_codes(self):
        objects, coder = make_objects(), PoseCoder()
        targets = [scene(objects, 0)]
        proposals, matched = loss_inputs(objects, targets)
        rot, trans = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes)
        labels = targets[0]["labels"]
        idx = torch.arange(labels.shape[0])
        value = call_loss(rot[idx, labels][:, None], trans[idx, labels][:, None], objects, targets, proposals, matched, coder)
        assert value.item() < 1e-6

    def test_no_rois_gives_exact_zero_that_backpropagates(self):
        objects, coder = make_objects(), PoseCoder()
        targets = [empty_scene(), empty_scene()]
        rot = torch.randn(0, 3, 4, requires_grad=True)
        trans = torch.randn(0, 3, 3, requires_grad=True)
        empty = [torch.zeros(0, 4), torch.zeros(0, 4)]
        matched = [torch.zeros(0, dtype=torch.long)] * 2
        for loss in POSE_LOSSES:
            value = call_loss(rot, trans, objects, targets, empty, matched, coder, loss=loss)
            assert value.item() == 0.0 and value.requires_grad
            value.backward()

    def test_symmetric_loss_forgives_the_symmetry(self):
        # "can" (label 2) is symmetric under a half turn about its z axis: predicting the turned
        # pose costs nothing with "symmetric", a lot with "points".
        objects, coder = make_objects(), PoseCoder()
        t = scene(objects, 1, num_objects=1)
        assert int(t["labels"][0]) == 2 and bool(objects.symmetric[1])
        turned = dict(t, rotations=t["rotations"] @ rot_z(math.pi))
        proposals, matched = loss_inputs(objects, [t])
        rot, trans = perfect_codes(objects, [turned], proposals, matched, coder, objects.num_classes)
        sym = call_loss(rot, trans, objects, [t], proposals, matched, coder, loss="symmetric")
        plain = call_loss(rot, trans, objects, [t], proposals, matched, coder, loss="points")
        assert sym.item() < 1e-6 < 1e-3 < plain.item()

    def test_symmetric_equals_points_for_asymmetric_objects(self):
        objects, coder = make_objects(), PoseCoder()
        t = scene(objects, 0, num_objects=1)
        assert int(t["labels"][0]) == 1 and not bool(objects.symmetric[0])
        proposals, matched = loss_inputs(objects, [t])
        rot, trans = perfect_codes(objects, [t], proposals, matched, coder, objects.num_classes)
        args = (rot + 0.1, trans + 0.1, objects, [t], proposals, matched, coder)
        torch.testing.assert_close(call_loss(*args, loss="symmetric"), call_loss(*args, loss="points"))

    def test_weights(self):
        objects, coder = make_objects(), PoseCoder()
        targets = [scene(objects, 0)]
        proposals, matched = loss_inputs(objects, targets)
        rot, trans = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes)
        args = (rot + 0.1, trans + 0.1, objects, targets, proposals, matched, coder)
        points = call_loss(*args, loss="points")
        corners = call_loss(*args, loss="corners")
        both = call_loss(*args, loss="points+corners", point_weight=2.0, corner_weight=0.5)
        torch.testing.assert_close(both, 2.0 * points + 0.5 * corners)

    def test_gradcheck(self):
        objects, coder = make_objects(), PoseCoder()
        targets = [{k: (v.double() if v.is_floating_point() else v) for k, v in scene(objects, 0).items()}]
        proposals, matched = loss_inputs(objects, targets)
        rot, trans = perfect_codes(objects, targets, proposals, matched, coder, objects.num_classes)
        rot = (rot + 0.3).double().requires_grad_()
        trans = (trans + 0.3).double().requires_grad_()

        def f(r, t):
            return call_loss(r, t, objects, targets, proposals, matched, coder, loss="points+corners", point_beta=1.0, corner_beta=1.0)

        assert torch.autograd.gradcheck(f, (rot, trans), eps=1e-6, atol=1e-5)

    def test_bad_loss_name(self):
        objects = make_objects()
        with pytest.raises(ValueError, match="pose loss must be one of .*instead got 'add'"):
            call_loss(torch.zeros(0, 3, 4), torch.zeros(0, 3, 3), objects, [], [], [], PoseCoder(), loss="add")


# ------------------------------------------------------------------------------------------------
# posercnn_inference
# ------------------------------------------------------------------------------------------------


class TestPosercnnInference:
    @pytest.mark.parametrize("repr_", ["quat", "6d"])
    def test_matches_the_decoder_and_splits_per_image(self, repr_):
        objects, coder = make_objects(), PoseCoder(repr_)
        g = torch.Generator().manual_seed(0)
        boxes = [torch.tensor([[10.0, 10.0, 50.0, 40.0], [60.0, 20.0, 90.0, 70.0]]), torch.tensor([[30.0, 30.0, 70.0, 80.0]])]
        labels = [torch.tensor([1, 2]), torch.tensor([2])]
        Ks = [camera(), camera() * torch.tensor([[1.2], [1.2], [1.0]])]
        rot = torch.randn(3, objects.num_classes, coder.rotation_dim, generator=g)
        trans = 0.1 * torch.randn(3, objects.num_classes, 3, generator=g)
        R, q, t = posercnn_inference(rot, trans, boxes, labels, Ks, objects, coder)
        assert [r.shape[0] for r in R] == [2, 1] and [x.shape for x in q] == [(2, 4), (1, 4)]
        # Image 1, detection 0 (label 2): the decoder on its own.
        ref = objects.ref_sizes[1:2]
        R_ref, t_ref = coder.decode(rot[2, 2][None], trans[2, 2][None], boxes[1], Ks[1], ref)
        torch.testing.assert_close(R[1], R_ref)
        torch.testing.assert_close(t[1], t_ref)

    def test_rotations_are_rotations_and_quaternions_match(self):
        objects, coder = make_objects(), PoseCoder()
        g = torch.Generator().manual_seed(1)
        boxes = [torch.tensor([[10.0, 10.0, 50.0, 40.0]] * 6)]
        labels = [torch.tensor([1, 2, 1, 2, 1, 2])]
        rot = torch.randn(6, 3, 4, generator=g)
        R, q, _ = posercnn_inference(rot, torch.zeros(6, 3, 3), boxes, labels, [camera()], objects, coder)
        eye = torch.eye(3).expand(6, 3, 3)
        torch.testing.assert_close(R[0].transpose(1, 2) @ R[0], eye, atol=1e-5, rtol=0)
        torch.testing.assert_close(torch.linalg.det(R[0]), torch.ones(6), atol=1e-5, rtol=0)
        torch.testing.assert_close(quaternion_to_matrix(q[0]), R[0], atol=1e-5, rtol=0)
        torch.testing.assert_close(q[0].norm(dim=1), torch.ones(6))
        assert (q[0][:, 0] >= 0).all()

    def test_bad_input_is_named(self):
        # Label 0 indexed the last object's reference size (ref_sizes[-1]); lists of other lengths
        # were cut to the shortest by zip.
        objects, coder = make_objects(), PoseCoder()
        box, K = [torch.tensor([[10.0, 10.0, 50.0, 40.0]])], [camera()]
        rot, trans = torch.ones(1, 3, 4), torch.zeros(1, 3, 3)
        with pytest.raises(ValueError, match=r"labels must be in \[1, 2\] \(the object set's labels\), instead got "
                                             r"values in \[0, 0\]"):
            posercnn_inference(rot, trans, box, [torch.tensor([0])], K, objects, coder)
        with pytest.raises(ValueError, match=r"one entry per image each, instead got lengths boxes 1, labels 1, "
                                             r"intrinsics 2"):
            posercnn_inference(rot, trans, box, [torch.tensor([1])], K * 2, objects, coder)
        with pytest.raises(ValueError, match=r"rot_codes must have shape \(2, K, D\), one row per RoI of all images, "
                                             r"instead got \(1, 3, 4\)"):
            posercnn_inference(rot, trans, box * 2, [torch.tensor([1])] * 2, K * 2, objects, coder)
        with pytest.raises(ValueError, match=r"gt_labels \(of the matched RoIs\) must be in \[1, 2\]"):
            posercnn_loss(rot, trans, box, K, [torch.eye(3)[None]], [torch.tensor([[0.0, 0, 1]])],
                          [torch.tensor([0])], [torch.tensor([0])], objects, coder)
        with pytest.raises(ValueError, match=r"instead got lengths proposals 1, intrinsics 1, gt_rotations 1, "
                                             r"gt_translations 1, gt_labels 1, pose_matched_idxs 2"):
            posercnn_loss(rot, trans, box, K, [torch.eye(3)[None]], [torch.tensor([[0.0, 0, 1]])],
                          [torch.tensor([1])], [torch.tensor([0])] * 2, objects, coder)
        R, _, _ = posercnn_inference(rot, trans, box, [torch.tensor([0])], K, objects, coder, validate=False)
        assert R[0].shape == (1, 3, 3)  # unchecked, as the heads call it

    def test_heads_refuse_targets_for_other_images(self, objects):
        heads = make_heads(objects).eval()
        with pytest.raises(ValueError, match=r"targets must have one entry per image \(2 proposal lists\), instead "
                                             r"got 1"):
            heads(features(), [torch.tensor([[1.0, 1, 20, 20]])] * 2, [(H, W)] * 2, [{"intrinsics": camera()}])

    def test_no_detections(self):
        objects = make_objects()
        R, q, t = posercnn_inference(
            torch.zeros(0, 3, 4), torch.zeros(0, 3, 3), [torch.zeros(0, 4)], [torch.zeros(0, dtype=torch.long)],
            [camera()], objects, PoseCoder(),
        )
        assert R[0].shape == (0, 3, 3) and q[0].shape == (0, 4) and t[0].shape == (0, 3)


# ------------------------------------------------------------------------------------------------
# jitter_boxes
# ------------------------------------------------------------------------------------------------


class TestJitterBoxes:
    boxes = torch.tensor([[10.0, 20.0, 50.0, 60.0], [80.0, 10.0, 120.0, 40.0]])

    def test_shapes_and_index(self):
        out, index = jitter_boxes(self.boxes, 3, 0.1, 0.1, (H, W))
        assert out.shape == (6, 4)
        assert index.tolist() == [0, 1, 0, 1, 0, 1]

    def test_seeded_by_torch(self):
        torch.manual_seed(5)
        a, _ = jitter_boxes(self.boxes, 4, 0.2, 0.2, (H, W))
        torch.manual_seed(5)
        b, _ = jitter_boxes(self.boxes, 4, 0.2, 0.2, (H, W))
        c, _ = jitter_boxes(self.boxes, 4, 0.2, 0.2, (H, W))
        assert torch.equal(a, b) and not torch.equal(a, c)

    def test_no_jitter_is_identity(self):
        out, index = jitter_boxes(self.boxes, 2, 0.0, 0.0, (H, W))
        assert torch.equal(out, self.boxes[index])

    def test_bounded_and_inside_the_image(self):
        torch.manual_seed(0)
        out, index = jitter_boxes(self.boxes, 200, 0.1, 0.1, (H, W))
        src = self.boxes[index]
        size = torch.cat([src[:, 2:] - src[:, :2]] * 2, 1)
        # Each coordinate moves by at most (shift + scale / 2) of the box size.
        assert ((out - src).abs() <= 0.15 * size + 1e-4).all()
        assert (out[:, 0::2] >= 0).all() and (out[:, 0::2] <= W).all()
        assert (out[:, 1::2] >= 0).all() and (out[:, 1::2] <= H).all()
        assert (box_iou(out, self.boxes).amax(1) > 0.5).all()

    def test_empty(self):
        out, index = jitter_boxes(torch.zeros(0, 4), 3, 0.1, 0.1, (H, W))
        assert out.shape == (0, 4) and index.shape == (0,)


# ------------------------------------------------------------------------------------------------
# PoseRoIHeads
# ------------------------------------------------------------------------------------------------


class TestPoseRoIHeads:
    def test_train_losses_and_gradients(self, objects):
        heads = make_heads(objects).train()
        targets = [scene(objects, 0), scene(objects, 1)]
        result, losses = heads(features(), proposals_around(targets), [(H, W)] * 2, targets)
        assert result == []
        assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_pose"}
        assert all(torch.isfinite(v) for v in losses.values())
        losses["loss_pose"].backward()
        assert heads.pose_predictor.rot_pred.weight.grad.abs().sum() > 0
        assert heads.pose_predictor.trans_pred.weight.grad.abs().sum() > 0

    def test_pose_rois_are_matched_positives(self, objects):
        heads = make_heads(objects).train()
        targets = [scene(objects, 0), scene(objects, 1)]
        proposals, matched, labels, _ = heads.select_training_samples(proposals_around(targets), targets)
        pose_props, pose_idxs = heads.select_pose_samples(proposals, labels, matched, targets, [(H, W)] * 2)
        for p, i, t, lab in zip(pose_props, pose_idxs, targets, labels):
            assert p.shape[0] == int((lab > 0).sum()) > 0
            iou = box_iou(p, t["boxes"])[torch.arange(p.shape[0]), i]
            assert (iou >= 0.5).all()

    def test_cap_and_jitter(self, objects):
        targets = [scene(objects, 0), scene(objects, 1)]
        heads = make_heads(objects, pose_gt_jitter=5, pose_rois_per_image=1000).train()
        proposals, matched, labels, _ = heads.select_training_samples(proposals_around(targets), targets)
        props, idxs = heads.select_pose_samples(proposals, labels, matched, targets, [(H, W)] * 2)
        for p, lab, t in zip(props, labels, targets):
            assert p.shape[0] == int((lab > 0).sum()) + 5 * t["boxes"].shape[0]
        capped = make_heads(objects, pose_gt_jitter=5, pose_rois_per_image=3).train()
        props, idxs = capped.select_pose_samples(proposals, labels, matched, targets, [(H, W)] * 2)
        assert [p.shape[0] for p in props] == [3, 3] and [i.shape[0] for i in idxs] == [3, 3]

    def test_images_without_objects(self, objects):
        heads = make_heads(objects, pose_gt_jitter=2).train()
        targets = [empty_scene(), empty_scene()]
        _, losses = heads(features(), proposals_around(targets), [(H, W)] * 2, targets)
        assert losses["loss_pose"].item() == 0.0 and losses["loss_pose"].requires_grad
        sum(losses.values()).backward()

    def test_eval_outputs(self, objects):
        heads = make_heads(objects).eval()
        targets = [{"intrinsics": camera()}, {"intrinsics": camera()}]
        with torch.no_grad():
            result, losses = heads(features(), proposals_around([scene(objects, 0)] * 2), [(H, W)] * 2, targets)
        assert losses == {}
        for r in result:
            assert set(r) == {"boxes", "labels", "scores", "rotations", "quaternions", "translations"}
            n = r["boxes"].shape[0]
            assert 0 < n <= 5
            assert r["rotations"].shape == (n, 3, 3) and r["quaternions"].shape == (n, 4)
            assert r["translations"].shape == (n, 3)
            torch.testing.assert_close(torch.linalg.det(r["rotations"]), torch.ones(n), atol=1e-5, rtol=0)

    def test_eval_needs_intrinsics(self, objects):
        heads = make_heads(objects).eval()
        with pytest.raises(ValueError, match="the pose branch needs targets with 'intrinsics'"):
            heads(features(), proposals_around([scene(objects, 0)] * 2), [(H, W)] * 2, None)
        with pytest.raises(ValueError, match="should have an intrinsics key"):
            heads(features(), proposals_around([scene(objects, 0)] * 2), [(H, W)] * 2, [{}, {}])

    def test_train_needs_pose_targets(self, objects):
        heads = make_heads(objects).train()
        targets = [scene(objects, 0), scene(objects, 1)]
        del targets[1]["rotations"]
        with pytest.raises(ValueError, match="should have a rotations key"):
            heads(features(), proposals_around(targets), [(H, W)] * 2, targets)

    def test_without_pose_branch_is_torchvision(self, objects):
        heads = make_heads(objects, pose_roi_pool=None, pose_head=None, pose_predictor=None).eval()
        assert not heads.has_pose()
        with torch.no_grad():
            result, _ = heads(features(), proposals_around([scene(objects, 0)] * 2), [(H, W)] * 2)
        assert set(result[0]) == {"boxes", "labels", "scores"}

    def test_mask_branch_beside_pose(self, objects):
        heads = make_heads(
            objects,
        )
        heads.mask_roi_pool = MultiScaleRoIAlign(["0"], 14, 2)
        heads.mask_head = MaskRCNNHeads(C, (8, 8), 1)
        heads.mask_predictor = MaskRCNNPredictor(8, 8, objects.num_classes)
        assert heads.has_mask() and heads.has_pose()
        targets = [scene(objects, 0), scene(objects, 1)]
        for t in targets:
            masks = torch.zeros(t["boxes"].shape[0], H, W, dtype=torch.uint8)
            for j, b in enumerate(t["boxes"].round().long()):
                masks[j, b[1] : b[3], b[0] : b[2]] = 1
            t["masks"] = masks
        heads.train()
        _, losses = heads(features(), proposals_around(targets), [(H, W)] * 2, targets)
        assert {"loss_mask", "loss_pose"} <= set(losses)
        sum(losses.values()).backward()
        heads.eval()
        with torch.no_grad():
            result, _ = heads(features(), proposals_around(targets), [(H, W)] * 2, [{"intrinsics": camera()}] * 2)
        n = result[0]["boxes"].shape[0]
        assert result[0]["masks"].shape == (n, 1, 28, 28) and result[0]["rotations"].shape == (n, 3, 3)

    def test_keypoint_branch_beside_pose(self, objects):
        heads = make_heads(objects)
        heads.keypoint_roi_pool = MultiScaleRoIAlign(["0"], 14, 2)
        heads.keypoint_head = KeypointRCNNHeads(C, (8,))
        heads.keypoint_predictor = KeypointRCNNPredictor(8, 4)
        targets = [scene(objects, 0), scene(objects, 1)]
        for t in targets:
            b = t["boxes"]
            centre = 0.5 * (b[:, :2] + b[:, 2:])
            t["keypoints"] = torch.cat([centre[:, None].expand(-1, 4, 2), torch.ones(b.shape[0], 4, 1)], -1).contiguous()
        heads.train()
        _, losses = heads(features(), proposals_around(targets), [(H, W)] * 2, targets)
        assert {"loss_keypoint", "loss_pose"} <= set(losses)
        heads.eval()
        with torch.no_grad():
            result, _ = heads(features(), proposals_around(targets), [(H, W)] * 2, [{"intrinsics": camera()}] * 2)
        assert {"keypoints", "rotations"} <= set(result[0])

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            (dict(pose_head=None), ValueError, "must be given together"),
            (dict(objects=None), TypeError, "objects must be an ObjectSet with a pose branch, instead got NoneType"),
            (dict(pose_coder=PoseCoder("6d")), ValueError, "rotation_dim must match pose_coder.rotation_dim \\(6"),
            (dict(pose_predictor=PosePredictor(16, 2)), ValueError,
             "pose_predictor must predict 1 code per RoI \\(class-agnostic\\) or one per label, len\\(objects\\) "
             "\\+ 1 = 3, instead got 2"),
            (dict(pose_rois_per_image=0), ValueError, "pose_rois_per_image must be a positive int, instead got 0"),
            (dict(pose_gt_jitter=-1), ValueError, "pose_gt_jitter must be a non-negative int, instead got -1"),
            (dict(pose_jitter_scale=1.5), ValueError, "pose_jitter_scale must be in \\[0, 1\\), instead got 1.5"),
            (dict(pose_loss="l2"), ValueError, "pose loss must be one of .* instead got 'l2'"),
            (dict(pose_point_weight=-1.0), ValueError, "pose_point_weight must be a non-negative number"),
        ],
    )
    def test_bad_arguments(self, objects, kwargs, error, match):
        with pytest.raises(error, match=match):
            make_heads(objects, **kwargs)

    def test_a_box_predictor_for_other_classes_is_refused(self, objects):
        # A detection labelled beyond the objects would index past them when its pose is decoded.
        heads = make_heads(objects)
        with pytest.raises(ValueError, match=r"box_predictor must score len\(objects\) \+ 1 = 3 classes \(label k \+ 1 "
                                             r"is object k\), instead got 5"):
            PoseRoIHeads(heads.box_roi_pool, heads.box_head, FastRCNNPredictor(32, 5), 0.5, 0.5, 32, 0.25, None, 0.0,
                         0.5, 5, pose_roi_pool=heads.pose_roi_pool, pose_head=heads.pose_head,
                         pose_predictor=heads.pose_predictor, objects=objects)

    def test_a_one_row_predictor_must_be_class_agnostic(self, objects):
        class OneRow(torch.nn.Module):  # a per-class predictor holding only the background's row
            rotation_dim, num_outputs, class_agnostic = 4, 1, False

            def forward(self, x):
                return torch.ones(x.shape[0], 1, 4), torch.zeros(x.shape[0], 1, 3)

        with pytest.raises(ValueError, match=r"pose_predictor predicts 1 code per RoI but is not class-agnostic"):
            make_heads(objects, pose_predictor=OneRow())
        make_heads(objects, pose_predictor=PosePredictor(16, objects.num_classes, class_agnostic=True))

    def test_the_heads_own_their_objects(self, objects):
        # Two heads built from one set: moving or loading one leaves the other and the caller's set.
        a, b = make_heads(objects), make_heads(objects)
        assert a.objects is not objects and a.objects is not b.objects
        a.double()
        assert b.objects.points.dtype == objects.points.dtype == torch.float32
        with torch.no_grad():
            a.objects.ref_sizes.mul_(2)
        torch.testing.assert_close(b.objects.ref_sizes, objects.ref_sizes)

    def test_from_roi_heads_keeps_settings(self, objects):
        base = make_heads(objects, pose_roi_pool=None, pose_head=None, pose_predictor=None)
        heads = PoseRoIHeads.from_roi_heads(
            base,
            pose_roi_pool=MultiScaleRoIAlign(["0"], 14, 2),
            pose_head=PoseHead(C, 14, non_local_channels=4, conv_channels=8, representation_size=16),
            pose_predictor=PosePredictor(16, objects.num_classes),
            objects=objects,
        )
        assert heads.box_head is base.box_head and heads.box_predictor is base.box_predictor
        assert heads.detections_per_img == 5 and heads.fg_bg_sampler.batch_size_per_image == 32
        assert heads.box_coder.weights == base.box_coder.weights and heads.has_pose()


# ------------------------------------------------------------------------------------------------
# check_pose_targets
# ------------------------------------------------------------------------------------------------


def _bad(field, value):
    def make(objects):
        t = scene(objects, 0)
        t[field] = value(t) if callable(value) else value
        return t

    return make


BAD_TARGETS = [
    ("no intrinsics", lambda o: {k: v for k, v in scene(o, 0).items() if k != "intrinsics"}, ValueError,
     r"targets\[0\] must have the keys .* missing \['intrinsics'\]"),
    ("K not 3x3", _bad("intrinsics", torch.eye(4)), ValueError, r"targets\[0\]\['intrinsics'\] must have shape \(\*, 3, 3\), instead got \(4, 4\)"),
    ("K batched", _bad("intrinsics", torch.eye(3).expand(2, 3, 3)), ValueError,
     r"targets\[0\]\['intrinsics'\] must have shape \(3, 3\), instead got \(2, 3, 3\)"),
    ("K singular", _bad("intrinsics", torch.tensor([[0.0, 0, 64], [0, 150.0, 48], [0, 0, 1]])), ValueError,
     r"targets\[0\]\['intrinsics'\] must have positive focal lengths .* fx=0.0"),
    ("K NaN", _bad("intrinsics", torch.tensor([[float("nan"), 0, 64], [0, 150.0, 48], [0, 0, 1]])), ValueError,
     r"targets\[0\]\['intrinsics'\] must be finite"),
    ("rotations shape", _bad("rotations", lambda t: t["rotations"][:, :2]), ValueError,
     r"targets\[0\]\['rotations'\] must have shape \(N, 3, 3\), instead got \(2, 2, 3\)"),
    ("rotations count", _bad("rotations", lambda t: t["rotations"][:1]), ValueError,
     r"targets\[0\]\['rotations'\] must have shape \(2, 3, 3\) \(one per box\), instead got \(1, 3, 3\)"),
    ("not orthonormal", _bad("rotations", lambda t: t["rotations"] * 1.1), ValueError,
     r"targets\[0\]\['rotations'\] must be rotation matrices"),
    ("reflection", _bad("rotations", lambda t: -t["rotations"]), ValueError, r"targets\[0\]\['rotations'\] must be rotation matrices"),
    ("translations shape", _bad("translations", lambda t: t["translations"][:, :2]), ValueError,
     r"targets\[0\]\['translations'\] must have shape \(2, 3\), instead got \(2, 2\)"),
    ("translations NaN", _bad("translations", lambda t: t["translations"] * float("nan")), ValueError,
     r"targets\[0\]\['translations'\] must be finite, instead got 6 NaN/inf entries"),
    ("behind camera", _bad("translations", lambda t: t["translations"] * torch.tensor([1.0, 1.0, -1.0])), ValueError,
     r"targets\[0\]\['translations'\] must place objects in front of the camera"),
    ("label out of set", _bad("labels", torch.tensor([1, 3])), ValueError,
     r"targets\[0\]\['labels'\] must be in \[1, 2\] \(the object set's labels\), instead got values in \[1, 3\]"),
    ("background label", _bad("labels", torch.tensor([0, 1])), ValueError, r"targets\[0\]\['labels'\] must be in \[1, 2\]"),
    ("label dtype", _bad("labels", torch.tensor([1, 2], dtype=torch.int32)), TypeError,
     r"targets\[0\]\['labels'\] must be of int64 type, instead got torch.int32"),
    ("labels count", _bad("labels", torch.tensor([1])), ValueError, r"targets\[0\]\['labels'\] must have shape \(2\), instead got \(1,\)"),
    ("degenerate box", _bad("boxes", lambda t: t["boxes"] * torch.tensor([1.0, 1.0, 0.0, 1.0])), ValueError,
     r"targets\[0\]\['boxes'\] must have positive width and height"),
    ("box NaN", _bad("boxes", lambda t: t["boxes"] * float("inf")), ValueError, r"targets\[0\]\['boxes'\] must be finite"),
    ("box dtype", _bad("boxes", lambda t: t["boxes"].long()), TypeError, r"targets\[0\]\['boxes'\] must be of floating-point type"),
    ("no rotations", lambda o: {k: v for k, v in scene(o, 0).items() if k != "rotations"}, ValueError,
     r"training a pose model needs them\), missing \['rotations'\]"),
]


class TestCheckPoseTargets:
    def test_valid(self, objects):
        check_pose_targets([scene(objects, 0), empty_scene()], objects, training=True, num_images=2)
        check_pose_targets([{"intrinsics": camera()}], objects, training=False, num_images=1)

    @pytest.mark.parametrize("name, make, error, match", BAD_TARGETS, ids=[b[0] for b in BAD_TARGETS])
    def test_bad(self, objects, name, make, error, match):
        with pytest.raises(error, match=match):
            check_pose_targets([make(objects)], objects, training=True, num_images=1)

    def test_inference_needs_intrinsics(self, objects):
        with pytest.raises(ValueError, match=r"inference needs them\), missing \['intrinsics'\].*intrinsics=K"):
            check_pose_targets([{}], objects, training=False, num_images=1)

    def test_count_and_type(self, objects):
        with pytest.raises(ValueError, match="targets must have one entry per image \\(2\\), instead got 1"):
            check_pose_targets([scene(objects, 0)], objects, training=True, num_images=2)
        with pytest.raises(TypeError, match="targets must be a list of dicts, instead got dict"):
            check_pose_targets(scene(objects, 0), objects, training=True, num_images=1)
        with pytest.raises(TypeError, match=r"targets\[0\] must be a dict, instead got Tensor"):
            check_pose_targets([torch.zeros(1)], objects, training=True, num_images=1)
