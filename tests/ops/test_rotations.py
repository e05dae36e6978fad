import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import rotation_matrix_to_quaternion
from scipy.spatial.transform import Rotation
from torch.autograd import gradcheck

from torchvision_pose.ops import (
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
    rotation_angle,
)

C45 = math.cos(math.pi / 4)


def random_rotations(n, seed=0):
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def xyzw_to_wxyz(q):
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


class TestQuaternionToMatrix:
    def test_smoke(self):
        assert quaternion_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0])).shape == (3, 3)

    @pytest.mark.parametrize("shape", [(4,), (1, 4), (5, 4), (2, 3, 4), (0, 4)])
    def test_batch(self, shape):
        assert quaternion_to_matrix(torch.randn(shape)).shape == shape[:-1] + (3, 3)

    def test_matches_scipy(self):
        rot = Rotation.random(100, random_state=1)
        q = torch.from_numpy(xyzw_to_wxyz(rot.as_quat()))
        torch.testing.assert_close(quaternion_to_matrix(q), torch.from_numpy(rot.as_matrix()))

    def test_normalizes_raw_vectors(self):
        q = torch.randn(20, 4, dtype=torch.float64)
        R = quaternion_to_matrix(q)
        torch.testing.assert_close(R, quaternion_to_matrix(3.5 * q))
        torch.testing.assert_close(R, quaternion_to_matrix(-q))
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R))

    def test_convention_wxyz(self):
        # 90 degrees about +z is (cos 45, 0, 0, sin 45) in wxyz.
        R = quaternion_to_matrix(torch.tensor([C45, 0.0, 0.0, C45], dtype=torch.float64))
        Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        torch.testing.assert_close(R, Rz)
        # Counter-example: the same rotation in xyzw order, read as wxyz, is a different rotation.
        R_xyzw = quaternion_to_matrix(torch.tensor([0.0, 0.0, C45, C45], dtype=torch.float64))
        assert not torch.allclose(R_xyzw, Rz)

    def test_gradcheck(self):
        q = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
        assert gradcheck(quaternion_to_matrix, (q,))

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="quaternion must have shape"):
            quaternion_to_matrix(torch.zeros(3, 3))
        with pytest.raises(TypeError, match="quaternion must be of floating-point type"):
            quaternion_to_matrix(torch.zeros(2, 4, dtype=torch.long))


class TestMatrixToQuaternion:
    def test_smoke(self):
        torch.testing.assert_close(matrix_to_quaternion(torch.eye(3)), torch.tensor([1.0, 0.0, 0.0, 0.0]))

    @pytest.mark.parametrize("shape", [(3, 3), (1, 3, 3), (2, 5, 3, 3), (0, 3, 3)])
    def test_batch(self, shape):
        R = random_rotations(max(1, math.prod(shape[:-2]))).reshape(-1, 3, 3)[: math.prod(shape[:-2])]
        assert matrix_to_quaternion(R.reshape(shape)).shape == shape[:-2] + (4,)

    def test_matches_scipy_with_nonnegative_w(self):
        rot = Rotation.random(500, random_state=2)
        q = matrix_to_quaternion(torch.from_numpy(rot.as_matrix()))
        q_ref = xyzw_to_wxyz(rot.as_quat())
        q_ref = q_ref * np.where(q_ref[:, :1] < 0, -1.0, 1.0)
        np.testing.assert_allclose(q.numpy(), q_ref, atol=1e-12)
        assert (q[:, 0] >= 0).all()

    def test_a_matrix_a_little_off_a_rotation_gives_a_unit_quaternion(self):
        # Within the input check's 1e-3 (rotations read from text files): unit norm, and near the
        # rotation the matrix was perturbed from.
        R = torch.from_numpy(Rotation.random(50, random_state=4).as_matrix())
        noisy = R + 5e-4 * torch.from_numpy(np.random.default_rng(0).standard_normal((50, 3, 3)))
        assert bool((rotation_matrix_to_quaternion(noisy).norm(dim=-1) - 1).abs().max() > 1e-5)  # Kornia's
        q = matrix_to_quaternion(noisy)
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(50, dtype=torch.float64), atol=1e-12, rtol=0)
        angle = rotation_angle(quaternion_to_matrix(q), R)
        assert float(angle.max()) < 2e-3

    def test_convention_nonnegative_w(self):
        # Kornia returns w < 0 for 170 degrees about (1, 2, -3) / sqrt(14); the sign is flipped here.
        rvec = np.radians(170.0) * np.array([1.0, 2.0, -3.0]) / math.sqrt(14.0)
        R = torch.from_numpy(Rotation.from_rotvec(rvec).as_matrix())
        assert rotation_matrix_to_quaternion(R)[0] < 0  # the counter-example: Kornia's own sign
        q = matrix_to_quaternion(R)
        assert q[0] > 0
        torch.testing.assert_close(
            q, torch.from_numpy(xyzw_to_wxyz(Rotation.from_rotvec(rvec).as_quat())) * torch.sign(q[0])
        )

    def test_convention_wxyz(self):
        Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        q = matrix_to_quaternion(Rz)
        torch.testing.assert_close(q, torch.tensor([C45, 0.0, 0.0, C45], dtype=torch.float64))
        assert not torch.allclose(q, torch.tensor([0.0, 0.0, C45, C45], dtype=torch.float64))  # not xyzw

    def test_round_trip(self):
        R = random_rotations(200, seed=3)
        torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-14, rtol=0)

    def test_gradcheck(self):
        R = random_rotations(4, seed=4).requires_grad_()
        assert gradcheck(matrix_to_quaternion, (R,))


class TestRotation6d:
    def test_smoke(self):
        torch.testing.assert_close(rotation_6d_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])), torch.eye(3))

    @pytest.mark.parametrize("shape", [(6,), (1, 6), (4, 6), (2, 3, 6), (0, 6)])
    def test_batch(self, shape):
        R = rotation_6d_to_matrix(torch.randn(shape))
        assert R.shape == shape[:-1] + (3, 3)
        assert matrix_to_rotation_6d(R).shape == shape

    def test_round_trip(self):
        R = random_rotations(200, seed=5)
        torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-14, rtol=0)

    def test_gram_schmidt_of_raw_output(self):
        d6 = torch.randn(50, 6, dtype=torch.float64)
        R = rotation_6d_to_matrix(d6)
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R))
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(50, dtype=R.dtype))
        # The first column is the first vector, normalized; the second lies in the span of both.
        torch.testing.assert_close(R[:, :, 0], d6[:, :3] / d6[:, :3].norm(dim=-1, keepdim=True))
        assert ((R[:, :, 1] * d6[:, 3:]).sum(-1) > 0).all()

    def test_convention_columns(self):
        R = torch.from_numpy(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix())
        d6 = matrix_to_rotation_6d(R)
        torch.testing.assert_close(d6, torch.stack([R[0, 0], R[1, 0], R[2, 0], R[0, 1], R[1, 1], R[2, 1]]))
        # Counter-example: the first two rows (PyTorch3D's convention) are a different code.
        assert not torch.allclose(d6, R[:2].reshape(6))
        torch.testing.assert_close(rotation_6d_to_matrix(R[:, :2].T.reshape(6)), R)

    def test_gradcheck(self):
        d6 = torch.randn(5, 6, dtype=torch.float64, requires_grad=True)
        assert gradcheck(rotation_6d_to_matrix, (d6,))
        R = random_rotations(3, seed=6).requires_grad_()
        assert gradcheck(matrix_to_rotation_6d, (R,))

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="rotation_6d must have shape"):
            rotation_6d_to_matrix(torch.zeros(2, 4))
        with pytest.raises(ValueError, match="R must have shape"):
            matrix_to_rotation_6d(torch.zeros(2, 3))


class TestRotationAngle:
    def test_smoke(self):
        assert rotation_angle(torch.eye(3), torch.eye(3)).item() == 0.0

    @pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
    def test_batch(self, shape):
        n = math.prod(shape)
        R1 = random_rotations(n, seed=7).reshape(shape + (3, 3))
        R2 = random_rotations(n, seed=8).reshape(shape + (3, 3))
        assert rotation_angle(R1, R2).shape == shape

    def test_broadcast(self):
        R = random_rotations(4, seed=9)
        torch.testing.assert_close(
            rotation_angle(torch.eye(3, dtype=R.dtype), R), rotation_angle(R, torch.eye(3, dtype=R.dtype))
        )

    @pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 1.0, 2.5, math.pi - 1e-6, math.pi - 1e-9, math.pi])
    def test_analytic(self, angle):
        axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
        R1 = torch.from_numpy(Rotation.random(random_state=10).as_matrix())
        R2 = R1 @ torch.from_numpy(Rotation.from_rotvec(angle * axis).as_matrix())
        # Accurate to rounding near 0 and near pi, where acos((trace - 1) / 2) is not.
        torch.testing.assert_close(
            rotation_angle(R1, R2), torch.tensor(angle, dtype=torch.float64), atol=1e-14, rtol=1e-6
        )

    def test_matches_scipy(self):
        R1, R2 = random_rotations(300, seed=11), random_rotations(300, seed=12)
        ref = (Rotation.from_matrix(R1.numpy()).inv() * Rotation.from_matrix(R2.numpy())).magnitude()
        np.testing.assert_allclose(rotation_angle(R1, R2).numpy(), ref, atol=1e-12)

    @pytest.mark.parametrize("angle", [0.0, math.pi])
    def test_finite_gradient_at_0_and_pi(self, angle):
        R1 = torch.eye(3, dtype=torch.float64, requires_grad=True)
        R2 = torch.from_numpy(Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix())
        rotation_angle(R1, R2).backward()
        assert torch.isfinite(R1.grad).all()

    def test_gradcheck(self):
        R1, R2 = random_rotations(4, seed=13).requires_grad_(), random_rotations(4, seed=14)
        assert gradcheck(rotation_angle, (R1, R2))

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="R2 must have shape"):
            rotation_angle(torch.eye(3), torch.zeros(3))
        with pytest.raises(TypeError, match="R2 must have the same dtype as R1"):
            rotation_angle(torch.eye(3), torch.eye(3, dtype=torch.float64))
        with pytest.raises(TypeError, match=r"R2 must be on the same device as R1 \(cpu\), instead got meta"):
            rotation_angle(torch.eye(3), torch.eye(3, device="meta"))
        with pytest.raises(ValueError, match=r"R2 must have a shape broadcastable against R1's \(2, 3, 3\), instead "
                                             r"got \(3, 3, 3\)"):
            rotation_angle(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(3, 3, 3))
