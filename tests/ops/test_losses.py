import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

import torchvision_pose.ops.losses as losses_module
from torchvision_pose.ops import corner_reprojection_loss, point_matching_loss, symmetric_point_matching_loss

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
F64 = torch.float64


def random_poses(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())
    t = torch.rand(n, 3, generator=g, dtype=F64) * torch.tensor([0.4, 0.4, 1.0], dtype=F64) + torch.tensor(
        [-0.2, -0.2, 0.5], dtype=F64
    )
    return R, t


def random_points(n, p, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 0.1 * (torch.rand(n, p, 3, generator=g, dtype=F64) - 0.5)


def rot_z(angle):
    return torch.from_numpy(Rotation.from_euler("z", angle).as_matrix())


def box_corners(n, half=(0.05, 0.04, 0.03)):
    c = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)], dtype=F64)
    return (c * torch.tensor(half, dtype=F64)).expand(n, 8, 3).clone()


def make_K(fx=500.0, fy=500.0, cx=320.0, cy=240.0):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=F64)


def smooth_l1(x, beta):
    x = abs(x)
    return 0.5 * x * x / beta if x < beta else x - 0.5 * beta


def four_fold_points(n, seed=0):
    """Points invariant under quarter turns about the model z axis, with the symmetry list."""
    base = random_points(n, 6, seed)
    points = torch.cat([base @ rot_z(k * math.pi / 2).T for k in range(4)], dim=1)
    sym = torch.eye(4, dtype=F64).repeat(n, 4, 1, 1)
    for k in range(4):
        sym[:, k, :3, :3] = rot_z(k * math.pi / 2)
    return points, sym


def ring_points(n, num_angles=12):
    """A point set symmetric under rotations about z by multiples of 2 pi / num_angles."""
    angles = torch.arange(num_angles, dtype=F64) * 2 * math.pi / num_angles
    rings = [
        torch.stack([r * torch.cos(angles + phase), r * torch.sin(angles + phase), torch.full_like(angles, z)], dim=-1)
        for r, z, phase in ((0.05, -0.03, 0.0), (0.03, 0.0, 0.1), (0.04, 0.04, 0.2))
    ]
    return torch.cat(rings).expand(n, -1, 3).clone()


def empty_inputs():
    R = torch.zeros(0, 3, 3, dtype=F64, requires_grad=True)
    t = torch.zeros(0, 3, dtype=F64, requires_grad=True)
    return R, t, torch.zeros(0, 3, 3, dtype=F64), torch.zeros(0, 3, dtype=F64)


class TestPointMatchingLoss:
    def test_smoke(self):
        R, t = random_poses(4)
        loss = point_matching_loss(R, t, R, t, random_points(4, 10))
        assert loss.shape == ()

    @pytest.mark.parametrize("n", [1, 3, 8])
    @pytest.mark.parametrize("device", DEVICES)
    def test_batch(self, n, device):
        R, t = (x.to(device) for x in random_poses(n))
        R2, t2 = (x.to(device) for x in random_poses(n, seed=1))
        pts = random_points(n, 5).to(device)
        per_roi = point_matching_loss(R, t, R2, t2, pts, reduction="none")
        assert per_roi.shape == (n,)
        torch.testing.assert_close(point_matching_loss(R, t, R2, t2, pts), per_roi.mean())
        torch.testing.assert_close(point_matching_loss(R, t, R2, t2, pts, reduction="sum"), per_roi.sum())

    def test_identity_is_zero(self):
        R, t = random_poses(5)
        assert point_matching_loss(R, t, R, t, random_points(5, 20)).item() == 0.0

    @pytest.mark.parametrize("offset", [0.1, 0.002])
    def test_translation_offset_analytic(self, offset):
        # A translation offset d along x gives smooth_l1(d) on one coordinate of three, for every point.
        R, t = random_poses(3)
        loss = point_matching_loss(
            R, t + torch.tensor([offset, 0.0, 0.0], dtype=F64), R, t, random_points(3, 7), beta=0.01
        )
        torch.testing.assert_close(loss, torch.tensor(smooth_l1(offset, 0.01) / 3, dtype=F64))

    def test_rotation_analytic(self):
        # A half turn about z moves (x, y, z) to (-x, -y, z): differences 2|x|, 2|y|, 0.
        R, t = torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64)
        points = torch.tensor([[[0.1, 0.2, 0.3]]], dtype=F64)
        loss = point_matching_loss(rot_z(math.pi)[None], t, R, t, points, beta=0.01)
        torch.testing.assert_close(loss, torch.tensor((smooth_l1(0.2, 0.01) + smooth_l1(0.4, 0.01)) / 3, dtype=F64))

    def test_empty_is_zero_with_grad(self):
        R, t, R_gt, t_gt = empty_inputs()
        loss = point_matching_loss(R, t, R_gt, t_gt, torch.zeros(0, 5, 3, dtype=F64))
        assert loss.item() == 0.0
        loss.backward()
        assert R.grad.shape == (0, 3, 3)
        assert point_matching_loss(R, t, R_gt, t_gt, torch.zeros(0, 5, 3, dtype=F64), reduction="none").shape == (0,)

    def test_gradcheck(self):
        R, t = random_poses(3)
        R_gt, t_gt = random_poses(3, seed=1)
        pts = random_points(3, 4)
        assert gradcheck(
            lambda R, t: point_matching_loss(R, t, R_gt, t_gt, pts, reduction="none"),
            (R.requires_grad_(), t.requires_grad_()),
        )

    def test_bad_inputs(self):
        R, t = random_poses(2)
        pts = random_points(2, 3)
        with pytest.raises(ValueError, match="t_gt must have shape"):
            point_matching_loss(R, t, R, t[:1], pts)
        with pytest.raises(ValueError, match="points must have shape"):
            point_matching_loss(R, t, R, t, pts[:, :, :2])
        with pytest.raises(ValueError, match="points must hold at least one point"):
            point_matching_loss(R, t, R, t, pts[:, :0])
        with pytest.raises(ValueError, match="beta must be a non-negative number"):
            point_matching_loss(R, t, R, t, pts, beta=-1.0)
        with pytest.raises(ValueError, match="reduction must be one of"):
            point_matching_loss(R, t, R, t, pts, reduction="max")
        with pytest.raises(TypeError, match="points must have the same dtype as R_pred"):
            point_matching_loss(R, t, R, t, pts.float())
        with pytest.raises(TypeError, match="R_gt must be of floating-point type"):
            point_matching_loss(R, t, R.long(), t, pts)


class TestSymmetricPointMatchingLoss:
    def test_smoke(self):
        points, sym = four_fold_points(2)
        R, t = random_poses(2)
        assert symmetric_point_matching_loss(R, t, R, t, points, sym).shape == ()
        assert symmetric_point_matching_loss(R, t, R, t, points).shape == ()

    @pytest.mark.parametrize("n", [1, 4])
    @pytest.mark.parametrize("device", DEVICES)
    def test_batch(self, n, device):
        points, sym = (x.to(device) for x in four_fold_points(n))
        R, t = (x.to(device) for x in random_poses(n))
        R2, t2 = (x.to(device) for x in random_poses(n, seed=3))
        assert symmetric_point_matching_loss(R, t, R2, t2, points, sym, reduction="none").shape == (n,)
        assert symmetric_point_matching_loss(R, t, R2, t2, points, reduction="none").shape == (n,)

    def test_identity_is_zero(self):
        points, sym = four_fold_points(3)
        R, t = random_poses(3)
        assert symmetric_point_matching_loss(R, t, R, t, points, sym).item() == 0.0
        assert symmetric_point_matching_loss(R, t, R, t, points).item() == 0.0

    @pytest.mark.parametrize("k", [1, 2, 3])
    def test_listed_symmetry_is_free(self, k):
        points, sym = four_fold_points(3)
        R_gt, t = random_poses(3)
        R_pred = R_gt @ rot_z(k * math.pi / 2)
        plain = point_matching_loss(R_pred, t, R_gt, t, points)
        assert plain > 1e-3
        assert symmetric_point_matching_loss(R_pred, t, R_gt, t, points, sym).item() < 1e-14

    def test_convention_symmetry_acts_in_model_frame(self):
        # T_gt S with S a model-frame transform (rotation and translation): x = R_gt (S_R p + S_t) + t_gt.
        R_gt, t_gt = random_poses(1)
        S = torch.eye(4, dtype=F64)
        S[:3, :3] = rot_z(math.pi)
        S[:3, 3] = torch.tensor([0.02, 0.0, 0.01], dtype=F64)
        sym = torch.stack([torch.eye(4, dtype=F64), S])[None]
        points = random_points(1, 10)
        R_pred, t_pred = R_gt @ S[:3, :3], (R_gt @ S[:3, 3] + t_gt)
        assert symmetric_point_matching_loss(R_pred, t_pred, R_gt, t_gt, points, sym).item() < 1e-14
        # Counter-example: composing in the camera frame, S T_gt, is not free.
        R_cam, t_cam = S[:3, :3] @ R_gt, (S[:3, :3] @ t_gt[0] + S[:3, 3])[None]
        assert symmetric_point_matching_loss(R_cam, t_cam, R_gt, t_gt, points, sym).item() > 1e-3

    def test_num_symmetries_masks_padding(self):
        points, sym = four_fold_points(2)
        R_gt, t = random_poses(2)
        R_pred = R_gt @ rot_z(math.pi / 2)
        counts = torch.tensor([1, 4])
        per_roi = symmetric_point_matching_loss(R_pred, t, R_gt, t, points, sym, counts, reduction="none")
        plain = point_matching_loss(R_pred, t, R_gt, t, points, reduction="none")
        torch.testing.assert_close(per_roi[0], plain[0])  # only the identity is valid
        assert per_roi[1].item() < 1e-14

    def test_nearest_point_for_rotation_about_symmetry_axis(self):
        points = ring_points(2, num_angles=12)
        R_gt, t = random_poses(2)
        R_pred = R_gt @ rot_z(2 * math.pi / 12)
        assert point_matching_loss(R_pred, t, R_gt, t, points) > 1e-3
        assert symmetric_point_matching_loss(R_pred, t, R_gt, t, points).item() < 1e-12
        # A rotation about another axis is penalised.
        R_off = R_gt @ torch.from_numpy(Rotation.from_euler("x", 0.5).as_matrix())
        assert symmetric_point_matching_loss(R_off, t, R_gt, t, points) > 1e-4

    def test_nearest_point_analytic(self):
        # Two gt points, pred set shifted by d along x: each gt point's nearest pred point is its
        # own shifted copy (spacing 1 m >> d), so the loss is smooth_l1(d) / 3.
        points = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=F64)
        R, t = torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64)
        loss = symmetric_point_matching_loss(R, t + torch.tensor([0.05, 0.0, 0.0], dtype=F64), R, t, points)
        torch.testing.assert_close(loss, torch.tensor(smooth_l1(0.05, 0.01) / 3, dtype=F64))

    def test_zero_count_rows_use_nearest_point(self):
        points = ring_points(3, num_angles=8)
        sym = torch.eye(4, dtype=F64).repeat(3, 2, 1, 1)
        R_gt, t = random_poses(3)
        R_pred = R_gt @ rot_z(2 * math.pi / 8)
        counts = torch.tensor([0, 1, 0])
        per_roi = symmetric_point_matching_loss(R_pred, t, R_gt, t, points, sym, counts, reduction="none")
        nearest = symmetric_point_matching_loss(R_pred, t, R_gt, t, points, reduction="none")
        plain = point_matching_loss(R_pred, t, R_gt, t, points, reduction="none")
        torch.testing.assert_close(per_roi, torch.stack([nearest[0], plain[1], nearest[2]]))
        # No listed transforms at all (S = 0): every row is nearest-point.
        none_listed = symmetric_point_matching_loss(
            R_pred, t, R_gt, t, points, sym[:, :0], torch.zeros(3, dtype=torch.long), reduction="none"
        )
        torch.testing.assert_close(none_listed, nearest)

    def test_sampled_continuous_symmetry_leaves_the_spin_between_samples(self):
        # What docs/conventions.md says: a continuous symmetry enters as its sampled turns
        # (continuous_symmetries, as ObjectSet lists them), so a spin onto a sample is free and one
        # halfway between two costs the plain loss of the remaining half step.
        from torchvision_pose.objects import continuous_symmetries

        steps = 36
        sym = torch.from_numpy(np.stack(continuous_symmetries([0, 0, 1], [0, 0, 0], steps)))[None]
        points = random_points(1, 64)
        R_gt, t = random_poses(1)
        on_sample = symmetric_point_matching_loss(R_gt @ rot_z(math.radians(30.0)), t, R_gt, t, points, sym)
        assert on_sample.item() < 1e-14
        between = symmetric_point_matching_loss(R_gt @ rot_z(math.radians(35.0)), t, R_gt, t, points, sym)
        half_step = point_matching_loss(R_gt @ rot_z(math.radians(180.0 / steps)), t, R_gt, t, points)
        torch.testing.assert_close(between, half_step, rtol=1e-9, atol=0.0)
        assert between.item() > 1e-6

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision(self, dtype):
        points = ring_points(2, num_angles=12)
        R_gt, t = random_poses(2)
        R_pred = R_gt @ rot_z(2 * math.pi / 12)
        loss = symmetric_point_matching_loss(*(x.to(dtype) for x in (R_pred, t, R_gt, t, points)))
        assert loss.dtype == dtype
        assert loss.item() < 1e-3

    def test_chunked_equals_unchunked(self, monkeypatch):
        points, sym = four_fold_points(3)
        R_gt, t_gt = random_poses(3)
        R, t = random_poses(3, seed=5)
        full = [
            symmetric_point_matching_loss(R, t, R_gt, t_gt, points, sym, reduction="none"),
            symmetric_point_matching_loss(R, t, R_gt, t_gt, points, reduction="none"),
        ]
        monkeypatch.setattr(losses_module, "_CHUNK_ELEMENTS", 50)
        chunked = [
            symmetric_point_matching_loss(R, t, R_gt, t_gt, points, sym, reduction="none"),
            symmetric_point_matching_loss(R, t, R_gt, t_gt, points, reduction="none"),
        ]
        for a, b in zip(full, chunked, strict=True):
            torch.testing.assert_close(a, b)

    def test_the_minimum_over_symmetries_and_its_gradient_match_a_full_sweep(self):
        # Reference: every symmetry's point-matching loss with autograd, then the minimum.
        points, sym = four_fold_points(3)
        R_gt, t_gt = random_poses(3)
        R, t = (x.clone().requires_grad_() for x in random_poses(3, seed=7))
        counts = torch.tensor([4, 2, 1])
        loss = symmetric_point_matching_loss(R, t, R_gt, t_gt, points, sym, counts, reduction="sum")
        dR, dt = torch.autograd.grad(loss, (R, t))
        R2, t2 = (x.detach().clone().requires_grad_() for x in (R, t))
        per_sym = torch.stack([point_matching_loss(R2, t2, R_gt @ sym[:, k, :3, :3],
                                                   (R_gt @ sym[:, k, :3, 3:]).squeeze(-1) + t_gt, points,
                                                   reduction="none") for k in range(4)], dim=1)
        per_sym = torch.where(torch.arange(4) < counts[:, None], per_sym, torch.full_like(per_sym, math.inf))
        reference = per_sym.amin(dim=1).sum()
        dR2, dt2 = torch.autograd.grad(reference, (R2, t2))
        torch.testing.assert_close(loss, reference, atol=1e-12, rtol=0)
        torch.testing.assert_close(dR, dR2, atol=1e-12, rtol=0)
        torch.testing.assert_close(dt, dt2, atol=1e-12, rtol=0)

    def test_backward_keeps_one_posed_copy_of_the_points_not_one_per_symmetry(self):
        # 72 symmetries (a sampled axis with a flip): what autograd saves stays O(N P), not O(N S P).
        n, num_points, num_sym = 4, 500, 72
        points = torch.rand(n, num_points, 3, dtype=F64) * 0.1
        turns = [torch.eye(4, dtype=F64)] + [torch.eye(4, dtype=F64) for _ in range(num_sym - 1)]
        for k in range(1, num_sym):
            turns[k][:3, :3] = rot_z(2 * math.pi * k / num_sym)
        sym = torch.stack(turns)[None].expand(n, -1, -1, -1)
        R_gt, t_gt = random_poses(n)
        R, t = (x.clone().requires_grad_() for x in random_poses(n, seed=8))
        saved = []

        def pack(x):
            saved.append(x.numel())
            return x

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
            symmetric_point_matching_loss(R, t, R_gt, t_gt, points, sym)
        assert max(saved) <= n * num_points * 3 and sum(saved) < 20 * n * num_points * 3, (max(saved), sum(saved))

    def test_empty_is_zero_with_grad(self):
        R, t, R_gt, t_gt = empty_inputs()
        pts = torch.zeros(0, 5, 3, dtype=F64)
        for kwargs in (
            {},
            {"symmetries": torch.zeros(0, 2, 4, 4, dtype=F64)},
            {"symmetries": torch.zeros(0, 2, 4, 4, dtype=F64), "num_symmetries": torch.zeros(0, dtype=torch.long)},
            {"symmetries": torch.zeros(0, 0, 4, 4, dtype=F64), "num_symmetries": torch.zeros(0, dtype=torch.long)},
        ):
            loss = symmetric_point_matching_loss(R, t, R_gt, t_gt, pts, **kwargs)
            assert loss.item() == 0.0
            loss.backward()
            assert R.grad.shape == (0, 3, 3)

    def test_gradcheck(self):
        points, sym = four_fold_points(2)
        R_gt, t_gt = random_poses(2)
        R, t = random_poses(2, seed=6)
        counts = torch.tensor([0, 4])
        for kwargs in ({"symmetries": sym}, {}, {"symmetries": sym, "num_symmetries": counts}):
            assert gradcheck(
                lambda R, t, kwargs=kwargs: symmetric_point_matching_loss(
                    R, t, R_gt, t_gt, points, reduction="none", **kwargs
                ),
                (R.clone().requires_grad_(), t.clone().requires_grad_()),
            )

    def test_bad_inputs(self):
        points, sym = four_fold_points(2)
        R, t = random_poses(2)
        with pytest.raises(ValueError, match="symmetries must have shape"):
            symmetric_point_matching_loss(R, t, R, t, points, sym[:, :, :3])
        with pytest.raises(ValueError, match="num_symmetries must be in"):
            symmetric_point_matching_loss(R, t, R, t, points, sym, torch.tensor([1, 5]))
        with pytest.raises(TypeError, match="num_symmetries must be of integer type"):
            symmetric_point_matching_loss(R, t, R, t, points, sym, torch.tensor([1.0, 2.0]))
        with pytest.raises(ValueError, match="num_symmetries must have shape"):
            symmetric_point_matching_loss(R, t, R, t, points, sym, torch.tensor([1]))
        with pytest.raises(ValueError, match="num_symmetries must be None"):
            symmetric_point_matching_loss(R, t, R, t, points, None, torch.tensor([1, 1]))
        with pytest.raises(ValueError, match="symmetries must hold at least one"):
            symmetric_point_matching_loss(R, t, R, t, points, sym[:, :0])
        with pytest.raises(TypeError, match="symmetries must have the same dtype"):
            symmetric_point_matching_loss(R, t, R, t, points, sym.float())


class TestCornerReprojectionLoss:
    def setup_scene(self, n=3, seed=0):
        R, t = random_poses(n, seed)
        boxes = torch.tensor([[280.0, 200.0, 360.0, 280.0]], dtype=F64).repeat(n, 1)
        return R, t, box_corners(n), boxes, make_K()

    def test_smoke(self):
        R, t, corners, boxes, K = self.setup_scene()
        assert corner_reprojection_loss(R, t, R, t, corners, boxes, K).shape == ()

    @pytest.mark.parametrize("n", [1, 5])
    @pytest.mark.parametrize("device", DEVICES)
    def test_batch(self, n, device):
        R, t, corners, boxes, K = (x.to(device) for x in self.setup_scene(n))
        R2, t2 = (x.to(device) for x in random_poses(n, seed=9))
        assert corner_reprojection_loss(R, t, R2, t2, corners, boxes, K, reduction="none").shape == (n,)

    def test_identity_is_zero(self):
        R, t, corners, boxes, K = self.setup_scene()
        assert corner_reprojection_loss(R, t, R, t, corners, boxes, K).item() == 0.0

    @pytest.mark.parametrize("dx", [0.01, 0.0005])
    def test_analytic_translation(self, dx):
        # Identity rotation at depth 1 m, offset dx along x (no depth change): every corner shifts
        # by fx dx / z_c pixels in u (z_c = 1 +- 0.03), divided by r_w = 80; v does not move.
        R = torch.eye(3, dtype=F64)[None]
        t_gt = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
        corners = box_corners(1)
        boxes = torch.tensor([[280.0, 200.0, 360.0, 280.0]], dtype=F64)
        loss = corner_reprojection_loss(
            R, t_gt + torch.tensor([dx, 0.0, 0.0], dtype=F64), R, t_gt, corners, boxes, make_K(), beta=0.01
        )
        shifts = [500.0 * dx / (1.0 + z) / 80.0 for z in corners[0, :, 2].tolist()]
        expected = sum(smooth_l1(s, 0.01) for s in shifts) / 16
        torch.testing.assert_close(loss, torch.tensor(expected, dtype=F64))

    def test_normalized_by_roi_size(self):
        # Doubling the RoI height halves the normalized v differences; u is unchanged.
        R = torch.eye(3, dtype=F64)[None]
        t_gt = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
        t_pred = t_gt + torch.tensor([0.0, 0.01, 0.0], dtype=F64)
        box = torch.tensor([[280.0, 200.0, 360.0, 280.0]], dtype=F64)
        tall = torch.tensor([[280.0, 160.0, 360.0, 320.0]], dtype=F64)
        a = corner_reprojection_loss(R, t_pred, R, t_gt, box_corners(1), box, make_K(), beta=0.0)
        b = corner_reprojection_loss(R, t_pred, R, t_gt, box_corners(1), tall, make_K(), beta=0.0)
        torch.testing.assert_close(b, a / 2)

    def test_depth_guard_keeps_loss_finite(self):
        R, t, corners, boxes, K = self.setup_scene(2)
        t_bad = t.clone()
        t_bad[0, 2] = -0.5  # behind the camera
        t_bad[1, 2] = 0.0  # in the camera plane
        t_bad.requires_grad_()
        loss = corner_reprojection_loss(R, t_bad, R, t, corners, boxes, K)
        assert torch.isfinite(loss)
        loss.backward()
        assert torch.isfinite(t_bad.grad).all()

    def test_shared_vs_per_roi_K(self):
        R, t, corners, boxes, K = self.setup_scene(4)
        R2, t2 = random_poses(4, seed=10)
        a = corner_reprojection_loss(R, t, R2, t2, corners, boxes, K, reduction="none")
        b = corner_reprojection_loss(R, t, R2, t2, corners, boxes, K.expand(4, 3, 3).clone(), reduction="none")
        torch.testing.assert_close(a, b)

    def test_skew_is_used(self):
        # Kornia's project_points ignores K[0, 1]; the loss must not.
        R, t, corners, boxes, K = self.setup_scene(1)
        R2, t2 = random_poses(1, seed=11)
        K_skew = K.clone()
        K_skew[0, 1] = 50.0
        a = corner_reprojection_loss(R, t, R2, t2, corners, boxes, K)
        b = corner_reprojection_loss(R, t, R2, t2, corners, boxes, K_skew)
        assert not torch.allclose(a, b)

    def test_empty_is_zero_with_grad(self):
        R, t, R_gt, t_gt = empty_inputs()
        loss = corner_reprojection_loss(
            R, t, R_gt, t_gt, torch.zeros(0, 8, 3, dtype=F64), torch.zeros(0, 4, dtype=F64), make_K()
        )
        assert loss.item() == 0.0
        loss.backward()
        assert t.grad.shape == (0, 3)

    def test_gradcheck(self):
        R, t, corners, boxes, K = self.setup_scene(2)
        R2, t2 = random_poses(2, seed=12)
        assert gradcheck(
            lambda R, t: corner_reprojection_loss(R, t, R2, t2, corners, boxes, K, reduction="none"),
            (R.requires_grad_(), t.requires_grad_()),
        )

    def test_bad_inputs(self):
        R, t, corners, boxes, K = self.setup_scene(2)
        with pytest.raises(ValueError, match="corners must have shape"):
            corner_reprojection_loss(R, t, R, t, corners[:, :4], boxes, K)
        with pytest.raises(ValueError, match="boxes must have shape"):
            corner_reprojection_loss(R, t, R, t, corners, boxes[:1], K)
        with pytest.raises(ValueError, match="K must have shape"):
            corner_reprojection_loss(R, t, R, t, corners, boxes, K.expand(3, 3, 3))
        with pytest.raises(ValueError, match="min_depth_m must be a positive number"):
            corner_reprojection_loss(R, t, R, t, corners, boxes, K, min_depth_m=0.0)
        with pytest.raises(TypeError, match="K must have the same dtype as R_pred"):
            corner_reprojection_loss(R, t, R, t, corners, boxes, K.float())
        # Values: a flat box divides by zero width (an inf loss before), K must be a camera.
        flat = boxes.clone()
        flat[1, 2] = flat[1, 0]
        with pytest.raises(ValueError, match=r"boxes must have positive width and height .* at index 1"):
            corner_reprojection_loss(R, t, R, t, corners, flat, K)
        with pytest.raises(ValueError, match=r"K must have positive focal lengths"):
            corner_reprojection_loss(R, t, R, t, corners, boxes, torch.diag(torch.tensor([0.0, 500.0, 1.0], dtype=F64)))
        loss = corner_reprojection_loss(R, t, R, t, corners, flat, K, validate=False)  # the hot path's: unchecked
        assert not torch.isfinite(loss)
