import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

from torchvision_pose.ops import (
    DEPTH_PRIORS,
    PoseCoder,
    decode_pose,
    decode_pose_direct,
    encode_pose,
    encode_pose_direct,
    roi_rotation,
)

REPRS = ["quat", "6d"]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

CAMERAS = {
    "standard": (600.0, 600.0, 320.0, 240.0, 0.0),
    "wide_fov": (150.0, 150.0, 320.0, 240.0, 0.0),
    "non_square_skew": (800.0, 650.0, 300.5, 250.25, 3.0),
}


def make_K(fx=600.0, fy=600.0, cx=320.0, cy=240.0, skew=0.0, dtype=torch.float64):
    return torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def random_scene(n, K, seed=0, width=640, height=480):
    """Random boxes (some at the image border), rotations (scipy) and translations in front of
    the camera on rays through random pixels of each box, in float64."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([width, height], dtype=torch.float64)
    size = 10.0 + 290.0 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    boxes = torch.cat([centre - size / 2, centre + size / 2], dim=1)
    border = torch.tensor(
        [[0.0, 0.0, 50.0, 40.0], [590.0, 440.0, 640.0, 480.0], [0.0, 200.0, 30.0, 480.0], [-20.0, -10.0, 640.0, 480.0]],
        dtype=torch.float64,
    )
    boxes = torch.cat([boxes, border])
    m = len(boxes)
    R = torch.from_numpy(Rotation.random(m, random_state=seed).as_matrix())
    frac = torch.rand(m, 2, generator=g, dtype=torch.float64)
    pixel = boxes[:, :2] + frac * (boxes[:, 2:] - boxes[:, :2])
    ray = torch.linalg.solve(K, torch.cat([pixel, torch.ones(m, 1, dtype=torch.float64)], 1).T).T
    depth = 0.2 + 2.8 * torch.rand(m, 1, generator=g, dtype=torch.float64)
    t = ray / ray[:, 2:] * depth
    ref_size = 0.05 + 0.2 * torch.rand(m, generator=g, dtype=torch.float64)
    return R, t, boxes, ref_size


class TestPoseCoder:
    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_smoke(self, rotation_repr):
        coder = PoseCoder(rotation_repr)
        K = make_K()
        R, t, boxes, s = random_scene(3, K)
        rot, trans = coder.encode(R, t, boxes, K, s)
        assert rot.shape == (len(boxes), coder.rotation_dim)
        assert trans.shape == (len(boxes), 3)
        assert coder.rotation_dim == {"quat": 4, "6d": 6}[rotation_repr]
        assert repr(coder) == f"PoseCoder(rotation_repr={rotation_repr!r}, parameterization='roi')"

    @pytest.mark.parametrize("n", [0, 1, 7])
    @pytest.mark.parametrize("rotation_repr", REPRS)
    @pytest.mark.parametrize("device", DEVICES)
    def test_batch(self, n, rotation_repr, device):
        coder, K = PoseCoder(rotation_repr), make_K()
        R, t, boxes, s = (x[:n].to(device) for x in random_scene(n, K))
        rot, trans = coder.encode(R, t, boxes, K.to(device), s)
        assert rot.shape == (n, coder.rotation_dim) and trans.shape == (n, 3)
        R2, t2 = coder.decode(rot, trans, boxes, K.to(device), s)
        assert R2.shape == (n, 3, 3) and t2.shape == (n, 3)
        assert R2.device == R.device

    @pytest.mark.parametrize("camera", sorted(CAMERAS))
    @pytest.mark.parametrize("rotation_repr", REPRS)
    @pytest.mark.parametrize("depth_prior", DEPTH_PRIORS)
    def test_round_trip_float64(self, camera, rotation_repr, depth_prior):
        coder, K = PoseCoder(rotation_repr, depth_prior=depth_prior), make_K(*CAMERAS[camera])
        R, t, boxes, s = random_scene(200, K, seed=1)
        R2, t2 = coder.decode(*coder.encode(R, t, boxes, K, s), boxes, K, s)
        torch.testing.assert_close(R2, R, atol=1e-9, rtol=0)
        torch.testing.assert_close(t2, t, atol=1e-9, rtol=0)
        # And code -> pose -> code.
        rot, trans = coder.encode(R, t, boxes, K, s)
        rot2, trans2 = coder.encode(R2, t2, boxes, K, s)
        torch.testing.assert_close(rot2, rot, atol=1e-9, rtol=0)
        torch.testing.assert_close(trans2, trans, atol=1e-9, rtol=0)

    def test_round_trip_float32(self):
        coder, K = PoseCoder(), make_K(dtype=torch.float32)
        R, t, boxes, s = (x.float() for x in random_scene(100, K.double(), seed=2))
        rot, trans = coder.encode(R, t, boxes, K, s)
        assert rot.dtype == trans.dtype == torch.float32
        R2, t2 = coder.decode(rot, trans, boxes, K, s)
        torch.testing.assert_close(R2, R, atol=1e-5, rtol=0)
        torch.testing.assert_close(t2, t, atol=1e-5, rtol=1e-5)

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_half_precision(self, dtype, rotation_repr):
        coder, K64 = PoseCoder(rotation_repr), make_K()
        R, t, boxes, s = random_scene(20, K64, seed=2)
        K, R, t, boxes, s = (x.to(dtype) for x in (K64, R, t, boxes, s))
        rot, trans = coder.encode(R, t, boxes, K, s)  # validated at the dtype's precision
        assert rot.dtype == trans.dtype == dtype
        R2, t2 = coder.decode(rot, trans, boxes, K, s)
        assert R2.dtype == t2.dtype == dtype
        torch.testing.assert_close(t2.double(), t.double(), atol=0.05, rtol=0.05)

    @pytest.mark.parametrize("parameterization", ["roi", "direct"])
    def test_float16_stays_finite_where_its_range_ends(self, parameterization):
        # Computed in float32 and rounded once: exp(12) > 65504 and fx fy / (r_w r_h) of a 2 px box
        # at fx = 600 overflowed float16 step by step (an inf depth, then 0 * inf = NaN).
        h = torch.float16
        coder = PoseCoder(parameterization=parameterization)
        K = make_K(dtype=h)
        boxes = torch.tensor([[300.0, 200.0, 340.0, 240.0], [319.0, 239.0, 321.0, 241.0]], dtype=h)
        s = torch.tensor([0.1, 0.1], dtype=h)
        rot = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, dtype=h)
        for delta_z in (12.0, 100.0, -100.0):
            _, t = coder.decode(rot, torch.tensor([[0.1, 0.0, delta_z]] * 2, dtype=h), boxes, K, s)
            assert t.dtype == h and bool(torch.isfinite(t).all()), (delta_z, t)
        # The tiny box's prior (30 m here) and its round trip.
        t = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 30.0]], dtype=h)
        R = torch.eye(3, dtype=h).expand(2, 3, 3)
        rot, trans = coder.encode(R, t, boxes, K, s)
        assert bool(torch.isfinite(trans).all())
        _, t2 = coder.decode(rot, trans, boxes, K, s)
        torch.testing.assert_close(t2.float(), t.float(), atol=0.05, rtol=0.01)

    def test_a_large_float16_6d_code_is_valid(self):
        # |a1| |a2| = 67600 > 65504: the parallel-columns check overflowed and refused it.
        K = make_K(dtype=torch.float16)
        box = torch.tensor([[300.0, 220.0, 340.0, 260.0]], dtype=torch.float16)  # centred: R_roi = I
        code = torch.tensor([[260.0, 0.0, 0.0, 0.0, 260.0, 0.0]], dtype=torch.float16)
        R, _ = decode_pose(code, torch.zeros(1, 3, dtype=torch.float16), box, K,
                           torch.tensor([0.1], dtype=torch.float16), rotation_repr="6d")
        torch.testing.assert_close(R[0].float(), torch.eye(3), atol=1e-3, rtol=0)

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_vectorised_10k(self, rotation_repr):
        coder, K = PoseCoder(rotation_repr), make_K()
        R, t, boxes, s = random_scene(10_000, K, seed=3)
        R2, t2 = coder.decode(*coder.encode(R, t, boxes, K, s), boxes, K, s)
        torch.testing.assert_close(t2, t, atol=1e-9, rtol=0)

    @pytest.mark.parametrize("scale", [0.25, 0.5, 1.7, 3.0])
    @pytest.mark.parametrize("rotation_repr", REPRS)
    @pytest.mark.parametrize("depth_prior", DEPTH_PRIORS)
    def test_resize_invariance(self, scale, rotation_repr, depth_prior):
        coder, K = PoseCoder(rotation_repr, depth_prior=depth_prior), make_K(*CAMERAS["standard"])
        R, t, boxes, s = random_scene(50, K, seed=4)
        K_s = K.clone()
        K_s[:2] *= scale  # fx, skew, cx, fy, cy
        rot, trans = coder.encode(R, t, boxes, K, s)
        rot_s, trans_s = coder.encode(R, t, boxes * scale, K_s, s)
        torch.testing.assert_close(rot_s, rot, atol=1e-12, rtol=0)
        torch.testing.assert_close(trans_s, trans, atol=1e-12, rtol=0)

    def test_shared_vs_per_roi_K(self):
        coder, K = PoseCoder(), make_K(*CAMERAS["non_square_skew"])
        R, t, boxes, s = random_scene(20, K, seed=5)
        K_n = K.expand(len(boxes), 3, 3).clone()
        for a, b in zip(coder.encode(R, t, boxes, K, s), coder.encode(R, t, boxes, K_n, s), strict=True):
            torch.testing.assert_close(a, b)
        rot, trans = coder.encode(R, t, boxes, K, s)
        for a, b in zip(coder.decode(rot, trans, boxes, K, s), coder.decode(rot, trans, boxes, K_n, s), strict=True):
            torch.testing.assert_close(a, b)

    def test_per_roi_K_differs_per_roi(self):
        # Each RoI uses its own camera: the same pose and box under two cameras.
        coder = PoseCoder()
        K1, K2 = make_K(*CAMERAS["standard"]), make_K(*CAMERAS["wide_fov"])
        R, t, boxes, s = random_scene(1, K1, seed=6)
        rot, trans = coder.encode(R[:2], t[:2], boxes[:2], torch.stack([K1, K2]), s[:2])
        rot1, trans1 = coder.encode(R[:2], t[:2], boxes[:2], K1, s[:2])
        rot2, trans2 = coder.encode(R[:2], t[:2], boxes[:2], K2, s[:2])
        torch.testing.assert_close(torch.stack([rot1[0], rot2[1]]), rot)
        torch.testing.assert_close(torch.stack([trans1[0], trans2[1]]), trans)
        assert not torch.allclose(trans1[1], trans2[1])

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_box_only_code(self, rotation_repr):
        coder, K = PoseCoder(rotation_repr), make_K(*CAMERAS["non_square_skew"])
        _, _, boxes, s = random_scene(10, K, seed=7)
        rot, trans = coder.box_only_code(len(boxes), dtype=torch.float64)
        assert torch.equal(trans, torch.zeros_like(trans))
        R, t = coder.decode(rot, trans, boxes, K, s)
        R_roi = roi_rotation(K, boxes)
        torch.testing.assert_close(R, R_roi)
        # The centre lies on the RoI ray at the prior depth s_ref sqrt(fx fy / (r_w r_h)).
        rw, rh = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
        z_prior = s * torch.sqrt(K[0, 0] * K[1, 1] / (rw * rh))
        torch.testing.assert_close(t, R_roi[:, :, 2] * z_prior[:, None])
        # ... and it projects onto the box centre.
        uv = (K @ t.T).T
        torch.testing.assert_close(uv[:, :2] / uv[:, 2:], (boxes[:, :2] + boxes[:, 2:]) / 2)
        assert coder.box_only_code(0)[0].shape == (0, coder.rotation_dim)

    def test_analytic_translation_code(self):
        # Box centred on the principal point (R_roi = I), object 0.1 m right of the ray.
        K = make_K(fx=500.0, fy=400.0)
        boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]], dtype=torch.float64)  # 100 x 100
        s = torch.tensor([0.2], dtype=torch.float64)
        t = torch.tensor([[0.1, -0.05, 0.8]], dtype=torch.float64)
        _, trans = encode_pose(torch.eye(3, dtype=torch.float64)[None], t, boxes, K, s)
        z_prior = 0.2 * math.sqrt(500.0 * 400.0 / (100.0 * 100.0))
        expected = [5.0 * 0.1 / 0.8, 4.0 * -0.05 / 0.8, math.log(0.8 / z_prior)]
        torch.testing.assert_close(trans[0], torch.tensor(expected, dtype=torch.float64))

    @pytest.mark.parametrize("parameterization", ["roi", "direct"])
    def test_depth_code_is_clipped_before_exp(self, parameterization):
        # A diverging head's depth code: decoded at the clamp +-log(1e6), finite and non-zero,
        # instead of exp(100) = inf (and 0 * inf = NaN) or exp(-800) = 0; inside it nothing changes.
        K = make_K(fx=500.0, fy=400.0)
        boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0]], dtype=torch.float64)  # centred: R_roi = I
        s = torch.tensor([0.2], dtype=torch.float64)
        z_unit = 0.2 * math.sqrt(500.0 * 400.0 / (100.0 * 100.0)) if parameterization == "roi" else 1.0
        coder = PoseCoder(parameterization=parameterization)
        rot = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        for delta_z, z in ((100.0, z_unit * 1e6), (13.0, z_unit * math.exp(13.0)), (-13.0, z_unit * math.exp(-13.0)),
                           (-800.0, z_unit * 1e-6)):
            trans = torch.tensor([[0.0, 0.0, delta_z]], dtype=torch.float64, requires_grad=True)
            _, t = coder.decode(rot, trans, boxes, K, s)
            torch.testing.assert_close(t.detach(), torch.tensor([[0.0, 0.0, z]], dtype=torch.float64))
            t[0, 2].backward()
            # d z / d delta_z = z inside the clamp, no gradient beyond it
            assert trans.grad[0, 2].item() == pytest.approx(0.0 if abs(delta_z) > 14 else z, rel=1e-12)

    def test_analytic_translation_code_off_axis(self):
        # Off-axis RoI: the code is computed in the RoI camera, so a centre on the RoI ray has
        # delta_x = delta_y = 0 and delta_z = log(|t| / z_prior) (z_roi is the distance).
        K = make_K(*CAMERAS["wide_fov"])
        boxes = torch.tensor([[560.0, 400.0, 640.0, 480.0]], dtype=torch.float64)
        ray = torch.linalg.solve(K, torch.tensor([600.0, 440.0, 1.0], dtype=torch.float64))
        t = (ray / ray.norm() * 1.3)[None]
        s = torch.tensor([0.1], dtype=torch.float64)
        _, trans = encode_pose(torch.eye(3, dtype=torch.float64)[None], t, boxes, K, s)
        z_prior = 0.1 * 150.0 / 80.0
        torch.testing.assert_close(trans[0], torch.tensor([0.0, 0.0, math.log(1.3 / z_prior)], dtype=torch.float64))
        # Counter-example: the image-camera depth t_z would give a different delta_z.
        assert abs(trans[0, 2].item() - math.log(t[0, 2].item() / z_prior)) > 0.1

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_convention_rotation_relative_to_roi(self, rotation_repr):
        # The rotation code is of R_m2roi = R_roi^T R_m2c: an object turned with the RoI camera
        # (R_m2c = R_roi) has the identity code, while R_m2c = I (egocentric identity) does not.
        coder, K = PoseCoder(rotation_repr), make_K()
        boxes = torch.tensor([[500.0, 50.0, 600.0, 150.0]], dtype=torch.float64)
        t = torch.tensor([[0.3, -0.2, 1.0]], dtype=torch.float64)
        s = torch.tensor([0.1], dtype=torch.float64)
        identity = coder.box_only_code(1, dtype=torch.float64)[0]
        rot, _ = coder.encode(roi_rotation(K, boxes), t, boxes, K, s)
        torch.testing.assert_close(rot, identity)
        rot_ego, _ = coder.encode(torch.eye(3, dtype=torch.float64)[None], t, boxes, K, s)
        assert not torch.allclose(rot_ego, identity, atol=1e-3)

    def test_convention_quaternion_nonnegative_w(self):
        K = make_K()
        R, t, boxes, s = random_scene(300, K, seed=8)
        rot, _ = encode_pose(R, t, boxes, K, s)
        assert (rot[:, 0] >= 0).all()
        torch.testing.assert_close(rot.norm(dim=-1), torch.ones(len(rot), dtype=rot.dtype))

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_decode_raw_outputs_in_so3(self, rotation_repr):
        coder, K = PoseCoder(rotation_repr), make_K()
        _, _, boxes, s = random_scene(30, K, seed=9)
        g = torch.Generator().manual_seed(0)
        rot = torch.randn(len(boxes), coder.rotation_dim, generator=g, dtype=torch.float64)
        trans = torch.randn(len(boxes), 3, generator=g, dtype=torch.float64)
        R, _ = coder.decode(rot, trans, boxes, K, s)
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R))
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(len(R), dtype=R.dtype))

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_gradcheck_decode(self, rotation_repr):
        coder, K = PoseCoder(rotation_repr), make_K(*CAMERAS["non_square_skew"])
        R, t, boxes, s = random_scene(3, K, seed=10)
        rot, trans = coder.encode(R, t, boxes, K, s)
        rot = (rot + 0.1 * torch.randn_like(rot)).requires_grad_()
        intrinsics = torch.tensor(CAMERAS["non_square_skew"][:4], dtype=torch.float64, requires_grad=True)

        def fn(rot, trans, boxes, intrinsics, s):
            fx, fy, cx, cy = intrinsics
            zero = intrinsics.new_zeros(())
            K = torch.stack(
                [torch.stack([fx, zero + 3.0, cx]), torch.stack([zero, fy, cy]), intrinsics.new_tensor([0.0, 0.0, 1.0])]
            )
            return coder.decode(rot, trans, boxes, K, s, validate=False)

        inputs = (rot, trans.requires_grad_(), boxes.requires_grad_(), intrinsics, s.requires_grad_())
        assert gradcheck(fn, inputs)

    def test_gradcheck_encode(self):
        coder, K = PoseCoder("6d"), make_K()
        R, t, boxes, s = random_scene(3, K, seed=11)
        assert gradcheck(
            lambda t, b, s: coder.encode(R, t, b, K, s, validate=False),
            (t.requires_grad_(), boxes.requires_grad_(), s.requires_grad_()),
        )

    def test_functions_match_class(self):
        K = make_K()
        R, t, boxes, s = random_scene(5, K, seed=12)
        rot, trans = encode_pose(R, t, boxes, K, s, rotation_repr="6d")
        rot_c, trans_c = PoseCoder("6d").encode(R, t, boxes, K, s)
        assert torch.equal(rot, rot_c) and torch.equal(trans, trans_c)
        R2, t2 = decode_pose(rot, trans, boxes, K, s, rotation_repr="6d")
        R3, t3 = PoseCoder("6d").decode(rot, trans, boxes, K, s)
        assert torch.equal(R2, R3) and torch.equal(t2, t3)

    def test_validate_false_skips_checks(self):
        K = make_K()
        R, t, boxes, s = random_scene(2, K, seed=13)
        rot, trans = encode_pose(2.0 * R, t, boxes, K, s, validate=False)  # not rotations
        assert torch.isfinite(rot).all()

    def test_bad_inputs_encode(self):
        coder, K = PoseCoder(), make_K()
        R, t, boxes, s = random_scene(2, K, seed=14)
        with pytest.raises(ValueError, match="R_m2c must be rotation matrices"):
            coder.encode(R * 1.1, t, boxes, K, s)
        with pytest.raises(ValueError, match="R_m2c must be rotation matrices"):
            coder.encode(-R, t, boxes, K, s)  # det = -1
        with pytest.raises(ValueError, match="t_m2c must have shape"):
            coder.encode(R, t[:, :2], boxes, K, s)
        with pytest.raises(ValueError, match="t_m2c and boxes must have the same number"):
            coder.encode(R, t[:-1], boxes, K, s)
        with pytest.raises(ValueError, match="t_m2c must place the object in front"):
            coder.encode(R, -t, boxes, K, s)
        # At a wide field of view a point behind the image plane (z < 0) can still be in front of
        # the RoI camera of a box at the image's edge (z_roi > 0): refused too, as the direct codes do.
        wide = make_K(*CAMERAS["wide_fov"])
        edge = torch.tensor([[600.0, 230.0, 640.0, 250.0]], dtype=torch.float64)  # the ray ~62 deg off the axis
        behind = torch.tensor([[1.0, 0.0, -0.1]], dtype=torch.float64)
        with pytest.raises(ValueError, match=r"t_m2c must place the object in front of the camera \(z > 0, and along "
                                             r"the RoI ray\), instead got t_m2c = \[1.0, 0.0, -0.1\]"):
            coder.encode(R[:1], behind, edge, wide, s[:1])
        with pytest.raises(ValueError, match="t_m2c must be finite"):
            coder.encode(R, t.clone().fill_(float("nan")), boxes, K, s)
        with pytest.raises(ValueError, match="K must have positive focal lengths"):
            coder.encode(R, t, boxes, make_K(fx=0.0), s)
        with pytest.raises(ValueError, match="K must have last row"):
            coder.encode(R, t, boxes, torch.ones(3, 3, dtype=torch.float64), s)
        with pytest.raises(ValueError, match="boxes must have positive width"):
            coder.encode(R, t, boxes[:, [2, 1, 0, 3]], K, s)
        with pytest.raises(ValueError, match="ref_size must be positive"):
            coder.encode(R, t, boxes, K, -s)
        with pytest.raises(ValueError, match="ref_size must have shape"):
            coder.encode(R, t, boxes, K, s[:, None])
        with pytest.raises(TypeError, match="t_m2c must have the same dtype as K"):
            coder.encode(R, t.float(), boxes, K, s)
        with pytest.raises(TypeError, match="R_m2c must be a torch.Tensor"):
            coder.encode(R.numpy(), t, boxes, K, s)

    def test_bad_inputs_decode(self):
        coder, K = PoseCoder(), make_K()
        R, t, boxes, s = random_scene(2, K, seed=15)
        rot, trans = coder.encode(R, t, boxes, K, s)
        with pytest.raises(ValueError, match="rot_code must have shape \\(N, 4\\)"):
            coder.decode(torch.zeros(len(rot), 6, dtype=rot.dtype), trans, boxes, K, s)
        with pytest.raises(ValueError, match="rot_code must be a non-zero quaternion"):
            coder.decode(torch.zeros_like(rot), trans, boxes, K, s)
        with pytest.raises(ValueError, match="rot_code must be two linearly independent columns"):
            PoseCoder("6d").decode(torch.ones(len(rot), 6, dtype=rot.dtype), trans, boxes, K, s)
        with pytest.raises(ValueError, match="trans_code must be finite"):
            coder.decode(rot, trans * float("inf"), boxes, K, s)
        with pytest.raises(ValueError, match="rot_code and boxes must have the same number"):
            coder.decode(rot[:1], trans, boxes, K, s)
        with pytest.raises(ValueError, match="K must have shape"):
            coder.decode(rot, trans, boxes, K.expand(5, 3, 3), s)
        with pytest.raises(TypeError, match="trans_code must be of floating-point type"):
            coder.decode(rot, trans.long(), boxes, K, s)

    def test_bad_rotation_repr(self):
        with pytest.raises(ValueError, match="rotation_repr must be one of"):
            PoseCoder("euler")
        with pytest.raises(ValueError, match="rotation_repr must be one of"):
            encode_pose(
                torch.eye(3)[None],
                torch.ones(1, 3),
                torch.ones(1, 4),
                torch.eye(3),
                torch.ones(1),
                rotation_repr="xyzw",
            )
        with pytest.raises(ValueError, match="num_rois must be a non-negative int"):
            PoseCoder().box_only_code(-1)


class TestDepthPrior:
    """The two depth priors against a projected sphere (numpy) and the closed form of the off-axis
    stretch: a ball of radius r at distance D on a ray at angle theta images to an ellipse whose
    area is 1 / cos^3 theta times the on-axis one."""

    @staticmethod
    def _sphere_codes(K, pixels, depth_prior, radius=0.05, distance=1.0):
        # A Fibonacci sphere: the box of its projected points is the silhouette's to ~0.01 px.
        n = 40_000
        i = np.arange(n) + 0.5
        polar, azimuth = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
        ball = radius * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], 1)
        centres, boxes = [], []
        for u, v in pixels:
            ray = np.linalg.solve(K.numpy(), [u, v, 1.0])
            centre = distance * ray / np.linalg.norm(ray)
            uv, _ = cv2.projectPoints(ball + centre, np.zeros(3), np.zeros(3), K.numpy(), None)
            uv = uv[:, 0]
            centres.append(centre)
            boxes.append([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        n_px = len(pixels)
        _, trans = encode_pose(torch.eye(3, dtype=torch.float64).expand(n_px, 3, 3), torch.tensor(np.array(centres)),
                               torch.tensor(boxes, dtype=torch.float64), K,
                               torch.full((n_px,), 0.1, dtype=torch.float64), depth_prior=depth_prior)
        return trans[:, 2]

    def test_the_image_prior_reads_an_off_axis_object_nearer_and_the_roi_prior_does_not(self):
        K = make_K()
        # On the axis, along the x axis (the ellipse's axes along the box's) and on a diagonal.
        pixels = [(320.0, 240.0), (620.0, 240.0), (620.0, 440.0), (20.0, 40.0)]
        image = self._sphere_codes(K, pixels, "image")
        roi = self._sphere_codes(K, pixels, "roi")
        cos = np.array([1 / np.linalg.norm(np.linalg.solve(K.numpy(), [u, v, 1.0])) for u, v in pixels])
        bias = -1.5 * np.log(cos)  # 0, 0.167, 0.231, 0.231
        np.testing.assert_allclose((image - image[0]).numpy(), bias, atol=0.01)
        assert bias[1] > 0.15
        # The RoI prior gives one depth code wherever the ball is (the diagonal's box is a little
        # larger than the ellipse's area implies: the ellipse is turned in it).
        np.testing.assert_allclose((roi - roi[0]).numpy(), 0.0, atol=0.01)
        torch.testing.assert_close(roi[0], image[0], atol=1e-12, rtol=0)  # on the axis they agree

    @pytest.mark.parametrize("camera", sorted(CAMERAS))
    def test_the_priors_differ_by_the_closed_form_factor(self, camera):
        # The same pose and box: z_prior(roi) / z_prior(image) = 1 / cos^3/2 theta, theta the angle
        # of the ray through the box centre to the optical axis (skew included).
        K = make_K(*CAMERAS[camera])
        R, t, boxes, s = random_scene(50, K, seed=11)
        _, image = encode_pose(R, t, boxes, K, s)
        _, roi = encode_pose(R, t, boxes, K, s, depth_prior="roi")
        centres = torch.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2,
                               torch.ones(len(boxes), dtype=torch.float64)], 1)
        rays = np.linalg.solve(K.numpy(), centres.numpy().T).T
        cos = 1 / np.linalg.norm(rays, axis=1)
        np.testing.assert_allclose((image[:, 2] - roi[:, 2]).numpy(), -1.5 * np.log(cos), rtol=0, atol=1e-12)
        torch.testing.assert_close(roi[:, :2], image[:, :2], atol=1e-15, rtol=0)  # the offsets do not change

    def test_box_only_code_decodes_to_the_roi_prior_depth(self):
        K = make_K()
        box = torch.tensor([[570.0, 390.0, 670.0, 490.0]], dtype=torch.float64)  # centred on (620, 440)
        coder = PoseCoder(depth_prior="roi")
        _, t = coder.decode(*coder.box_only_code(1, dtype=torch.float64), box, K,
                            torch.tensor([0.1], dtype=torch.float64))
        ray = np.array([0.5, 1 / 3, 1.0])
        expected_distance = 0.1 * 600 / 100 * np.dot(ray, ray) ** 0.75
        assert torch.linalg.vector_norm(t).item() == pytest.approx(expected_distance, rel=1e-12)

    def test_bad_depth_prior(self):
        with pytest.raises(ValueError, match=r"depth_prior must be one of \('image', 'roi'\), instead got 'area'"):
            PoseCoder(depth_prior="area")
        with pytest.raises(ValueError, match=r"depth_prior must be one of"):
            decode_pose(torch.ones(1, 4), torch.zeros(1, 3), torch.tensor([[0.0, 0, 10, 10]]), torch.eye(3),
                        torch.ones(1), depth_prior=None)
        with pytest.raises(ValueError, match=r"depth_prior='roi' applies to the 'roi' parameterization; the direct "
                                             r"codes have no depth prior"):
            PoseCoder(parameterization="direct", depth_prior="roi")
        assert repr(PoseCoder(depth_prior="roi")) == ("PoseCoder(rotation_repr='quat', parameterization='roi', "
                                                      "depth_prior='roi')")


# --- the direct (egocentric, image-plane) parameterization of the ablation ---


def _box_centre_size(boxes):
    return (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]


class TestEncodeDirect:
    def test_translation_code_matches_cv2_project_points(self):
        K = make_K(610.0, 590.0, 318.5, 243.25)
        R, t, boxes, _ = random_scene(40, K, seed=3)
        _, trans = encode_pose_direct(R, t, boxes, K)
        uv, _ = cv2.projectPoints(t.numpy(), np.zeros(3), np.zeros(3), K.numpy(), None)
        uv = torch.from_numpy(uv.reshape(-1, 2))
        bx, by, bw, bh = _box_centre_size(boxes)
        torch.testing.assert_close(trans[:, 0], (uv[:, 0] - bx) / bw, rtol=0, atol=1e-9)
        torch.testing.assert_close(trans[:, 1], (uv[:, 1] - by) / bh, rtol=0, atol=1e-9)
        torch.testing.assert_close(trans[:, 2], torch.log(t[:, 2]), rtol=0, atol=1e-12)

    def test_skewed_camera_closed_form(self):
        K = make_K(*CAMERAS["non_square_skew"])
        R, t, boxes, _ = random_scene(20, K, seed=4)
        _, trans = encode_pose_direct(R, t, boxes, K)
        Kn, tn = K.numpy(), t.numpy()
        p = tn @ Kn.T
        u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        bx, by, bw, bh = (x.numpy() for x in _box_centre_size(boxes))
        np.testing.assert_allclose(trans[:, 0].numpy(), (u - bx) / bw, atol=1e-9, rtol=0)
        np.testing.assert_allclose(trans[:, 1].numpy(), (v - by) / bh, atol=1e-9, rtol=0)

    def test_rotation_code_is_the_egocentric_rotation(self):
        K = make_K()
        R, t, boxes, _ = random_scene(30, K, seed=5)
        rot, _ = encode_pose_direct(R, t, boxes, K, rotation_repr="quat")
        q = Rotation.from_matrix(R.numpy()).as_quat(scalar_first=True)
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
        np.testing.assert_allclose(rot.numpy(), q, atol=1e-9, rtol=0)
        rot6, _ = encode_pose_direct(R, t, boxes, K, rotation_repr="6d")
        torch.testing.assert_close(rot6, torch.cat([R[:, :, 0], R[:, :, 1]], dim=1), rtol=0, atol=1e-12)

    def test_agrees_with_roi_codes_on_the_optical_axis(self):
        # A box centred on the principal point has R_roi = I: the rotation codes coincide, the
        # image-plane offsets are the RoI camera's (delta_x, delta_y), and the depth codes differ by
        # log(z_prior) exactly.
        K = make_K(600.0, 600.0, 320.0, 240.0)
        boxes = torch.tensor([[270.0, 190.0, 370.0, 290.0], [220.0, 200.0, 420.0, 280.0]], dtype=torch.float64)
        R = torch.from_numpy(Rotation.random(2, random_state=1).as_matrix())
        t = torch.tensor([[0.02, -0.01, 0.7], [-0.05, 0.03, 1.3]], dtype=torch.float64)
        ref = torch.tensor([0.1, 0.08], dtype=torch.float64)
        rot_d, trans_d = encode_pose_direct(R, t, boxes, K)
        rot_r, trans_r = encode_pose(R, t, boxes, K, ref)
        torch.testing.assert_close(rot_d, rot_r, rtol=0, atol=1e-12)
        torch.testing.assert_close(trans_d[:, :2], trans_r[:, :2], rtol=0, atol=1e-12)
        _, _, bw, bh = _box_centre_size(boxes)
        z_prior = ref * torch.sqrt(600.0 * 600.0 / (bw * bh))
        torch.testing.assert_close(trans_d[:, 2] - trans_r[:, 2], torch.log(z_prior), rtol=0, atol=1e-12)

    def test_differs_from_roi_codes_off_axis(self):
        # Off the optical axis the same pose has another rotation code (the RoI camera is turned).
        K = make_K()
        boxes = torch.tensor([[0.0, 0.0, 100.0, 100.0]], dtype=torch.float64)
        t = torch.tensor([[-0.5, -0.37, 1.0]], dtype=torch.float64)
        rot_d, _ = encode_pose_direct(torch.eye(3, dtype=torch.float64)[None], t, boxes, K)
        rot_r, _ = encode_pose(torch.eye(3, dtype=torch.float64)[None], t, boxes, K, torch.tensor([0.1]).double())
        assert (rot_d - rot_r).abs().max() > 0.1


class TestDecodeDirect:
    @pytest.mark.parametrize("camera", sorted(CAMERAS))
    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_round_trip_float64(self, camera, rotation_repr):
        K = make_K(*CAMERAS[camera])
        R, t, boxes, ref = random_scene(50, K, seed=7)
        coder = PoseCoder(rotation_repr, parameterization="direct")
        rot, trans = coder.encode(R, t, boxes, K, ref)
        R2, t2 = coder.decode(rot, trans, boxes, K, ref)
        torch.testing.assert_close(R2, R, rtol=0, atol=1e-9)
        torch.testing.assert_close(t2, t, rtol=0, atol=1e-9)

    def test_per_roi_intrinsics(self):
        Ks = torch.stack([make_K(*c) for c in CAMERAS.values()])
        R, t, boxes, _ = random_scene(0, Ks[0], seed=2)  # the 4 border boxes
        boxes, R, t = boxes[:3], R[:3], t[:3]
        rot, trans = encode_pose_direct(R, t, boxes, Ks)
        R2, t2 = decode_pose_direct(rot, trans, boxes, Ks)
        torch.testing.assert_close(t2, t, rtol=0, atol=1e-9)
        torch.testing.assert_close(R2, R, rtol=0, atol=1e-9)

    def test_box_only_code(self):
        K = make_K(500.0, 520.0, 300.0, 250.0)
        boxes = torch.tensor([[10.0, 20.0, 110.0, 60.0]], dtype=torch.float64)
        coder = PoseCoder(parameterization="direct")
        R, t = coder.decode(*coder.box_only_code(1, dtype=torch.float64), boxes, K, torch.ones(1, dtype=torch.float64))
        torch.testing.assert_close(R[0], torch.eye(3, dtype=torch.float64))
        # On the ray through the box centre (60, 40), 1 m away.
        expected = torch.tensor([(60.0 - 300.0) / 500.0, (40.0 - 250.0) / 520.0, 1.0], dtype=torch.float64)
        torch.testing.assert_close(t[0], expected, rtol=0, atol=1e-12)

    def test_raw_quaternion_is_normalized(self):
        K = make_K(dtype=torch.float32)
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]])
        R, _ = decode_pose_direct(torch.tensor([[2.0, 0.0, 0.0, 0.0]]), torch.zeros(1, 3), boxes, K)
        torch.testing.assert_close(R[0], torch.eye(3))

    @pytest.mark.parametrize("rotation_repr", REPRS)
    def test_gradcheck(self, rotation_repr):
        K = make_K()
        R, t, boxes, _ = random_scene(3, K, seed=11)
        rot, trans = encode_pose_direct(R, t, boxes, K, rotation_repr=rotation_repr)
        rot = (rot + 0.05).requires_grad_()
        trans = trans.clone().requires_grad_()
        boxes = boxes.clone().requires_grad_()

        def fn(r, tr, b):
            return decode_pose_direct(r, tr, b, K, rotation_repr=rotation_repr, validate=False)

        assert gradcheck(fn, (rot, trans, boxes))


class TestDirectBadInput:
    def test_unknown_parameterization(self):
        with pytest.raises(ValueError, match=r"parameterization must be one of \('roi', 'direct'\), instead got 'ego'"):
            PoseCoder(parameterization="ego")

    def test_behind_camera(self):
        K = make_K(dtype=torch.float32)
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]])
        with pytest.raises(ValueError, match=r"t_m2c must place the object in front of the camera \(z > 0\)"):
            encode_pose_direct(torch.eye(3)[None], torch.tensor([[0.0, 0.0, -1.0]]), boxes, K)

    @pytest.mark.parametrize(
        "code, what",
        [([1e-13, 0.0, 0.0, 1e-13], "a non-zero quaternion"), ([1e-13, 0, 0, 0, 1e-13, 0], "two linearly independent")],
    )
    def test_code_below_the_normalization_floor(self, code, what):
        # normalize() floors norms at 1e-12: a float64 code below it would decode to a matrix that
        # is no rotation (det 0.96 for this quaternion, 1e-4 for this 6D code); it must be refused.
        K = make_K()
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]], dtype=torch.float64)
        rot = torch.tensor([code], dtype=torch.float64)
        coder = PoseCoder("quat" if len(code) == 4 else "6d")
        trans, size = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0.1], dtype=torch.float64)
        with pytest.raises(ValueError, match=f"rot_code must be {what}"):
            coder.decode(rot, trans, boxes, K, size)
        R, _ = coder.decode(rot * 1e3, trans, boxes, K, size)
        assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)  # just above the floor: a rotation

    def test_small_float32_codes_decode(self):
        # Only the 1e-12 floor of the normalizations limits a code's size, not float32's epsilon.
        K = make_K(dtype=torch.float32)
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]])
        code = torch.tensor([[1.0, 0.2, 0.0, 0.0, 0.9, 0.3]])
        coder = PoseCoder("6d")
        R, _ = coder.decode(code, torch.zeros(1, 3), boxes, K, torch.tensor([0.1]))
        R_small, _ = coder.decode(code * 1e-8, torch.zeros(1, 3), boxes, K, torch.tensor([0.1]))
        torch.testing.assert_close(R_small, R)

    def test_zero_quaternion(self):
        K = make_K(dtype=torch.float32)
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]])
        with pytest.raises(ValueError, match="rot_code must be a non-zero quaternion"):
            decode_pose_direct(torch.zeros(1, 4), torch.zeros(1, 3), boxes, K)

    def test_wrong_code_width(self):
        K = make_K(dtype=torch.float32)
        boxes = torch.tensor([[100.0, 100.0, 200.0, 180.0]])
        with pytest.raises(ValueError, match=r"rot_code must have shape \(N, 6\) for rotation_repr='6d'"):
            decode_pose_direct(torch.ones(1, 4), torch.zeros(1, 3), boxes, K, rotation_repr="6d")
