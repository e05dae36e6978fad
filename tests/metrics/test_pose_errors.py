"""Tests of torchvision_pose.metrics.pose_errors against closed forms and BOP-style numpy references."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from torchvision_pose.metrics import (
    add,
    add_or_adds,
    adds,
    mspd,
    mssd,
    projection_error,
    rotation_error,
    translation_error,
    vsd,
)

K_NP = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
K = torch.from_numpy(K_NP)


def random_poses(n: int, seed: int, depth: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())
    rng = np.random.default_rng(seed)
    t = torch.from_numpy(rng.normal(size=(n, 3)) * 0.05 + [0.0, 0.0, depth])
    return R, t


def perturb(R: torch.Tensor, t: torch.Tensor, seed: int, rot: float = 0.2, trans: float = 0.02):
    rng = np.random.default_rng(seed + 1000)
    dR = torch.from_numpy(Rotation.from_rotvec(rng.normal(size=(len(R), 3)) * rot).as_matrix())
    return dR @ R, t + torch.from_numpy(rng.normal(size=t.shape) * trans)


def object_points(p: int = 300, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform(-0.05, 0.05, size=(p, 3)) * [1.0, 0.6, 1.4])


def ring(radius: float = 0.04, count: int = 36, heights=(-0.02, 0.0, 0.03)) -> torch.Tensor:
    # Points on circles about the z axis: invariant under rotations about z by 360/count degrees.
    a = np.arange(count) * 2 * np.pi / count
    pts = [np.stack([radius * np.cos(a), radius * np.sin(a), np.full(count, h)], -1) for h in heights]
    return torch.from_numpy(np.concatenate(pts))


def rot_z(deg: float) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_euler("z", deg, degrees=True).as_matrix())


# ----------------------------------------------------------------------- BOP-style numpy references


def ref_transform(pts, R, t):
    return pts @ R.T + t


def ref_add(Re, te, Rg, tg, pts):
    return np.linalg.norm(ref_transform(pts, Re, te) - ref_transform(pts, Rg, tg), axis=1).mean()


def ref_adi(Re, te, Rg, tg, pts):
    # BOP's adi and the YCB-Video toolbox: KD-tree of the estimated points, queried by the GT points.
    d, _ = cKDTree(ref_transform(pts, Re, te)).query(ref_transform(pts, Rg, tg), k=1)
    return d.mean()


def ref_project(pts, R, t, K):
    uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K, None)
    return uv.reshape(-1, 2)


def ref_proj(Re, te, Rg, tg, K, pts):
    return np.linalg.norm(ref_project(pts, Re, te, K) - ref_project(pts, Rg, tg, K), axis=1).mean()


def ref_mssd(Re, te, Rg, tg, pts, syms):
    pe = ref_transform(pts, Re, te)
    return min(np.linalg.norm(pe - ref_transform(pts, Rg @ S[:3, :3], Rg @ S[:3, 3] + tg), axis=1).max() for S in syms)


def ref_mspd(Re, te, Rg, tg, K, pts, syms):
    pe = ref_project(pts, Re, te, K)
    return min(np.linalg.norm(pe - ref_project(pts, Rg @ S[:3, :3], Rg @ S[:3, 3] + tg, K), axis=1).max() for S in syms)


def z_symmetries(count: int) -> torch.Tensor:
    out = torch.eye(4, dtype=torch.float64).repeat(count, 1, 1)
    for i in range(count):
        out[i, :3, :3] = rot_z(360.0 * i / count)
    return out


# --------------------------------------------------------------------------------------------- ADD


class TestAdd:
    def test_smoke(self):
        R, t = random_poses(4, 0)
        e = add(R, t, R, t, object_points())
        assert e.shape == (4,) and e.dtype == torch.float64

    def test_identity_pose_is_zero(self):
        R, t = random_poses(5, 1)
        assert torch.equal(add(R, t, R, t, object_points()), torch.zeros(5, dtype=torch.float64))

    @pytest.mark.parametrize("d", [0.0, 0.003, 0.02, 0.5])
    def test_pure_translation_gives_its_length(self, d):
        R, t = random_poses(6, 2)
        direction = torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1)
        e = add(R, t + d * direction, R, t, object_points())
        torch.testing.assert_close(e, torch.full((6,), d, dtype=torch.float64), rtol=0, atol=1e-12)

    def test_rotation_of_a_ring_about_its_axis(self):
        # Every ring point moves along a chord 2 r sin(theta / 2).
        r, theta = 0.04, 30.0
        R = rot_z(theta)[None]
        t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        e = add(R, t, torch.eye(3, dtype=torch.float64)[None], t, ring(r))
        assert e.item() == pytest.approx(2 * r * math.sin(math.radians(theta) / 2), abs=1e-12)

    def test_against_reference(self):
        pts = object_points()
        Rg, tg = random_poses(8, 3)
        Re, te = perturb(Rg, tg, 3)
        e = add(Re, te, Rg, tg, pts)
        ref = [ref_add(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), pts.numpy()) for i in range(8)]
        np.testing.assert_allclose(e.numpy(), ref, rtol=1e-12, atol=1e-15)

    @pytest.mark.parametrize("n", [1, 2, 7])
    def test_batched_equals_one_at_a_time(self, n):
        pts = object_points()
        Rg, tg = random_poses(n, 4)
        Re, te = perturb(Rg, tg, 4)
        batched = add(Re, te, Rg, tg, pts)
        single = torch.cat([add(Re[i : i + 1], te[i : i + 1], Rg[i : i + 1], tg[i : i + 1], pts) for i in range(n)])
        torch.testing.assert_close(batched, single, rtol=0, atol=1e-15)

    def test_per_instance_points(self):
        Rg, tg = random_poses(3, 5)
        Re, te = perturb(Rg, tg, 5)
        pts = torch.stack([object_points(seed=i) for i in range(3)])
        e = add(Re, te, Rg, tg, pts)
        for i in range(3):
            assert e[i].item() == pytest.approx(
                add(Re[i : i + 1], te[i : i + 1], Rg[i : i + 1], tg[i : i + 1], pts[i]).item()
            )

    def test_keeps_float32(self):
        R, t = random_poses(2, 6)
        e = add(R.float(), t.float(), R.float(), (t + 0.01).float(), object_points().float())
        assert e.dtype == torch.float32

    def test_empty_batch_gives_empty_result(self):
        e = add(
            torch.zeros(0, 3, 3), torch.zeros(0, 3), torch.zeros(0, 3, 3), torch.zeros(0, 3), object_points().float()
        )
        assert e.shape == (0,)


# ------------------------------------------------------------------------------------------- ADD-S


class TestAddS:
    @pytest.mark.parametrize("method", ["kdtree", "cdist"])
    def test_identity_pose_is_zero(self, method):
        R, t = random_poses(3, 7)
        e = adds(R, t, R, t, object_points(), method=method)
        torch.testing.assert_close(e, torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-12)

    @pytest.mark.parametrize("method", ["kdtree", "cdist"])
    def test_symmetric_object_rotated_about_its_axis(self, method):
        # A 30 degree turn maps the 36-fold ring onto itself: ADD-S ~ 0 while ADD is the chord.
        Rg = torch.eye(3, dtype=torch.float64)[None]
        Re = rot_z(30.0)[None]
        t = torch.tensor([[0.02, -0.01, 0.8]], dtype=torch.float64)
        pts = ring(0.04)
        assert adds(Re, t, Rg, t, pts, method=method).item() == pytest.approx(0.0, abs=1e-12)
        assert add(Re, t, Rg, t, pts).item() == pytest.approx(2 * 0.04 * math.sin(math.radians(15.0)), abs=1e-12)

    @pytest.mark.parametrize("method", ["kdtree", "cdist"])
    def test_against_reference(self, method):
        pts = object_points(400)
        Rg, tg = random_poses(10, 8)
        Re, te = perturb(Rg, tg, 8)
        e = adds(Re, te, Rg, tg, pts, method=method)
        ref = [ref_adi(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), pts.numpy()) for i in range(10)]
        np.testing.assert_allclose(e.numpy(), ref, rtol=1e-9, atol=1e-12)

    def test_never_above_add(self):
        pts = object_points()
        Rg, tg = random_poses(20, 9)
        Re, te = perturb(Rg, tg, 9, rot=1.0)
        assert bool((adds(Re, te, Rg, tg, pts) <= add(Re, te, Rg, tg, pts) + 1e-12).all())

    def test_batched_equals_one_at_a_time(self):
        pts = object_points()
        Rg, tg = random_poses(6, 10)
        Re, te = perturb(Rg, tg, 10)
        batched = adds(Re, te, Rg, tg, pts)
        single = torch.cat([adds(Re[i : i + 1], te[i : i + 1], Rg[i : i + 1], tg[i : i + 1], pts) for i in range(6)])
        torch.testing.assert_close(batched, single, rtol=0, atol=1e-15)

    @pytest.mark.parametrize("method", ["kdtree", "cdist"])
    def test_per_instance_and_expanded_points(self, method):
        Rg, tg = random_poses(3, 11)
        Re, te = perturb(Rg, tg, 11)
        distinct = torch.stack([object_points(seed=i) for i in range(3)])
        e = adds(Re, te, Rg, tg, distinct, method=method)
        for i in range(3):
            ref = ref_adi(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), distinct[i].numpy())
            assert e[i].item() == pytest.approx(ref, rel=1e-9)
        shared = object_points()
        torch.testing.assert_close(
            adds(Re, te, Rg, tg, shared.expand(3, -1, -1), method=method), adds(Re, te, Rg, tg, shared, method=method)
        )

    def test_methods_agree(self):
        pts = object_points(200)
        Rg, tg = random_poses(12, 12)
        Re, te = perturb(Rg, tg, 12, rot=2.0, trans=0.2)
        torch.testing.assert_close(
            adds(Re, te, Rg, tg, pts, method="kdtree"), adds(Re, te, Rg, tg, pts, method="cdist"), rtol=1e-9, atol=1e-12
        )

    def test_bad_method(self):
        R, t = random_poses(1, 0)
        with pytest.raises(ValueError, match="method must be one of"):
            adds(R, t, R, t, object_points(), method="faiss")

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
    def test_cuda_matches_cpu(self):
        pts = object_points()
        Rg, tg = random_poses(5, 13)
        Re, te = perturb(Rg, tg, 13)
        cpu = adds(Re, te, Rg, tg, pts)
        cuda = adds(Re.cuda(), te.cuda(), Rg.cuda(), tg.cuda(), pts.cuda())
        assert cuda.device.type == "cuda"
        torch.testing.assert_close(cuda.cpu(), cpu, rtol=1e-9, atol=1e-12)


class TestAddOrAdds:
    def test_picks_by_flag(self):
        Rg = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
        Re = rot_z(30.0).expand(2, 3, 3)
        t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(2, 3)
        e = add_or_adds(Re, t, Rg, t, ring(), torch.tensor([True, False]))
        assert e[0].item() == pytest.approx(0.0, abs=1e-12)
        assert e[1].item() == pytest.approx(add(Re[:1], t[:1], Rg[:1], t[:1], ring()).item())

    def test_single_bool(self):
        R, t = random_poses(3, 14)
        Re, te = perturb(R, t, 14)
        torch.testing.assert_close(
            add_or_adds(Re, te, R, t, object_points(), True), adds(Re, te, R, t, object_points())
        )
        torch.testing.assert_close(
            add_or_adds(Re, te, R, t, object_points(), False), add(Re, te, R, t, object_points())
        )

    def test_flag_must_be_bool_with_n_rows(self):
        R, t = random_poses(2, 0)
        with pytest.raises(TypeError, match="symmetric must be of type torch.bool"):
            add_or_adds(R, t, R, t, object_points(), torch.tensor([1, 0]))
        with pytest.raises(ValueError, match="symmetric must have N = 2 rows"):
            add_or_adds(R, t, R, t, object_points(), torch.tensor([True]))


# ------------------------------------------------------------------------ rotation / translation


class TestRotationError:
    @pytest.mark.parametrize("deg", [0.0, 1.0, 30.0, 90.0, 135.0, 180.0])
    def test_known_angle_about_random_axes(self, deg):
        Rg, _ = random_poses(5, 15)
        axes = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        dR = torch.from_numpy(Rotation.from_rotvec((axes * math.radians(deg)).numpy()).as_matrix())
        e = rotation_error(dR @ Rg, Rg)
        np.testing.assert_allclose(e.numpy(), deg, atol=1e-5)

    def test_symmetric_in_its_arguments(self):
        Ra, _ = random_poses(4, 16)
        Rb, _ = random_poses(4, 17)
        torch.testing.assert_close(rotation_error(Ra, Rb), rotation_error(Rb, Ra))

    def test_clipping_keeps_identical_rotations_finite(self):
        # tr(R R^T) rounds to slightly above 3 for some R: the clip keeps arccos defined.
        R, _ = random_poses(200, 18)
        e = rotation_error(R, R.clone())
        assert bool(torch.isfinite(e).all()) and float(e.max()) < 1e-5

    def test_matrices_with_rounding_drift_as_the_references_compute_them(self):
        # BOP's and the YCB-Video toolbox's re: arccos((tr(R_est inv(R_gt)) - 1) / 2). For matrices
        # stored with drift (a scale of 1 - 1e-5, within check_rotations' tolerance) a matrix is
        # 0 degrees from itself; tr(R_est R_gt^T) would give about 0.3 degrees.
        R, _ = random_poses(6, 40)
        drift = R * (1 - 1e-5)
        np.testing.assert_allclose(rotation_error(drift, drift.clone()).numpy(), 0.0, atol=1e-5)
        Re, _ = random_poses(6, 41)
        Re = Re * (1 + 3e-5)
        ref = [np.degrees(np.arccos(np.clip((np.trace(a @ np.linalg.inv(b)) - 1) / 2, -1, 1)))
               for a, b in zip(Re.numpy(), drift.numpy())]
        np.testing.assert_allclose(rotation_error(Re, drift).numpy(), ref, atol=1e-7)
        # with symmetries, the inverse of each R_gt S_R
        syms = self._symmetries(3, 42)
        ref_sym = [min(np.degrees(np.arccos(np.clip((np.trace(a @ np.linalg.inv(b @ S[:3, :3])) - 1) / 2, -1, 1)))
                       for S in syms.numpy()) for a, b in zip(Re.numpy(), drift.numpy())]
        np.testing.assert_allclose(rotation_error(Re, drift, syms).numpy(), ref_sym, atol=1e-7)

    def test_symmetries_that_are_no_rigid_transforms_or_lack_the_identity_are_refused(self):
        Re, _ = random_poses(2, 43)
        Rg, _ = random_poses(2, 44)
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
        # BOP's models_info lists only the non-trivial transforms: the flip alone would score a
        # perfect estimate against the flipped pose.
        with pytest.raises(ValueError, match=r"symmetries must include the identity among the transforms of each "
                                             r"object: BOP's models_info.json lists only the non-trivial"):
            rotation_error(Re, Rg, flip[None])
        with pytest.raises(ValueError, match=r"\(set 1\)"):
            rotation_error(Re, Rg, torch.stack([torch.stack([torch.eye(4, dtype=torch.float64), flip]),
                                                torch.stack([flip, flip])]))
        zeros = torch.stack([torch.eye(4, dtype=torch.float64), torch.zeros(4, 4, dtype=torch.float64)])
        with pytest.raises(ValueError, match=r"the rotation blocks of symmetries must be rotation matrices .*instead "
                                             r"symmetries\[1\] is off by 1$"):
            mssd(Re, torch.zeros(2, 3, dtype=torch.float64), Rg, torch.zeros(2, 3, dtype=torch.float64),
                 object_points(), zeros)
        # Per-instance sets (N, S, 4, 4) are named by instance and transform, not by a flat index.
        sets = torch.stack([torch.stack([torch.eye(4, dtype=torch.float64), flip]), zeros])
        with pytest.raises(ValueError, match=r"instead symmetries\[1, 1\] is off by 1$"):
            rotation_error(Re, Rg, sets)
        bad_row = torch.stack([torch.eye(4, dtype=torch.float64), flip.clone()])
        bad_row[1, 3, 0] = 0.5
        with pytest.raises(ValueError, match=r"last row \[0, 0, 0, 1\], instead symmetries\[1\] has "
                                             r"\[0.5, 0.0, 0.0, 1.0\]"):
            rotation_error(Re, Rg, bad_row)
        per_instance = torch.stack([torch.stack([torch.eye(4, dtype=torch.float64), flip]), bad_row])  # (N, S, 4, 4)
        with pytest.raises(ValueError, match=r"instead symmetries\[1, 1\] has \[0.5, 0.0, 0.0, 1.0\]"):
            rotation_error(Re, Rg, per_instance)  # the instance and the transform, not a flat index

    def test_against_scipy(self):
        Ra, _ = random_poses(6, 19)
        Rb, _ = random_poses(6, 20)
        rel = Rotation.from_matrix(Ra.numpy()) * Rotation.from_matrix(Rb.numpy()).inv()
        np.testing.assert_allclose(rotation_error(Ra, Rb).numpy(), np.degrees(rel.magnitude()), atol=1e-6)


    @staticmethod
    def _symmetries(n_sym: int, seed: int, rows: int | None = None) -> torch.Tensor:
        # Arbitrary rotations (with translations, which must not matter) beside the identity.
        shape = (n_sym - 1,) if rows is None else (rows, n_sym - 1)
        rng = np.random.default_rng(seed)
        S = np.tile(np.eye(4), (*shape, 1, 1))
        S[..., :3, :3] = Rotation.random(int(np.prod(shape)), random_state=seed).as_matrix().reshape(*shape, 3, 3)
        S[..., :3, 3] = rng.normal(size=(*shape, 3))
        eye = np.broadcast_to(np.eye(4), (*shape[:-1], 1, 4, 4))
        return torch.from_numpy(np.concatenate([eye, S], axis=-3))

    def test_with_symmetries_against_scipy(self):
        # The reference: scipy's angle of R_est (R_gt S_R)^T for every S, the smallest, in a loop.
        Re, _ = random_poses(7, 21)
        Rg, _ = random_poses(7, 22)
        syms = self._symmetries(5, 23)
        ref = [
            min(
                np.degrees((Rotation.from_matrix(Re[i].numpy()) * Rotation.from_matrix(Rg[i].numpy() @ S[:3, :3].numpy())
                            .inv()).magnitude())
                for S in syms
            )
            for i in range(7)
        ]
        np.testing.assert_allclose(rotation_error(Re, Rg, syms).numpy(), ref, atol=1e-6)

    def test_per_instance_symmetries(self):
        Re, _ = random_poses(4, 24)
        Rg, _ = random_poses(4, 25)
        syms = self._symmetries(3, 26, rows=4)
        e = rotation_error(Re, Rg, syms)
        for i in range(4):
            torch.testing.assert_close(e[i : i + 1], rotation_error(Re[i : i + 1], Rg[i : i + 1], syms[i]))

    @pytest.mark.parametrize("per_instance", [False, True])
    def test_chunked_equals_one_chunk(self, monkeypatch, per_instance):
        import torchvision_pose.metrics.pose_errors as pe

        Re, _ = random_poses(9, 32)
        Rg, _ = random_poses(9, 33)
        syms = self._symmetries(4, 34, rows=9 if per_instance else None)
        whole = rotation_error(Re, Rg, syms)
        monkeypatch.setattr(pe, "_CHUNK_ELEMENTS", 4 * 9 * 2)  # two rows a chunk, the last one alone
        torch.testing.assert_close(rotation_error(Re, Rg, syms), whole, rtol=0, atol=0)

    def test_identity_only_is_the_plain_angle_and_never_exceeded(self):
        Re, _ = random_poses(6, 27)
        Rg, _ = random_poses(6, 28)
        plain = rotation_error(Re, Rg)
        torch.testing.assert_close(rotation_error(Re, Rg, torch.eye(4, dtype=torch.float64)[None]), plain)
        assert bool((rotation_error(Re, Rg, self._symmetries(8, 29)) <= plain + 1e-9).all())

    @pytest.mark.parametrize("deg", [0.0, 20.0, 45.0, 137.0])
    def test_turn_about_a_sampled_continuous_symmetry(self, deg):
        # A can sampled in 36 steps of 10 degrees about z: a turn about z leaves its distance to the
        # nearest step, whatever the ground truth; about x it stays (no symmetry there).
        turns = torch.eye(4, dtype=torch.float64).repeat(36, 1, 1)
        turns[:, :3, :3] = torch.from_numpy(Rotation.from_euler("z", np.arange(36)[:, None] * 10.0, degrees=True).as_matrix())
        Rg, _ = random_poses(3, 30)
        e = rotation_error(Rg @ rot_z(deg), Rg, turns)
        np.testing.assert_allclose(e.numpy(), min(deg % 10.0, 10.0 - deg % 10.0), atol=1e-5)
        Rx = torch.from_numpy(Rotation.from_euler("x", deg, degrees=True).as_matrix())
        np.testing.assert_allclose(rotation_error(Rg @ Rx, Rg, turns).numpy(), deg, atol=1e-5)

    def test_keeps_float32_and_checks_symmetries(self):
        Re, _ = random_poses(2, 31)
        e = rotation_error(Re.float(), Re.float(), torch.eye(4)[None])
        assert e.dtype == torch.float32
        with pytest.raises(ValueError, match=r"symmetries must have shape \(S, 4, 4\) or \(N, S, 4, 4\)"):
            rotation_error(Re, Re, torch.eye(3, dtype=torch.float64))
        with pytest.raises(ValueError, match="symmetries must have N = 2 rows"):
            rotation_error(Re, Re, torch.eye(4, dtype=torch.float64).expand(3, 1, 4, 4))


class TestTranslationError:
    def test_three_four_five(self):
        e = translation_error(torch.tensor([[3.0, 4.0, 10.0]]), torch.tensor([[0.0, 0.0, 10.0]]))
        assert e.item() == pytest.approx(5.0)

    def test_rows_must_match(self):
        # the reference named is the function's own first argument
        with pytest.raises(ValueError, match=r"t_gt must have N = 2 rows \(as t_est\), instead got 3"):
            translation_error(torch.zeros(2, 3), torch.zeros(3, 3))


# ------------------------------------------------------------------------------- image errors


class TestProjectionError:
    def test_lateral_shift_of_a_flat_object(self):
        # Model points in the plane z = 0 all sit at depth t_z: a shift dx moves each by fx dx / t_z.
        pts = object_points()
        pts[:, 2] = 0
        R = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 0.8]], dtype=torch.float64)
        e = projection_error(R, t + torch.tensor([0.004, 0.0, 0.0], dtype=torch.float64), R, t, pts, K)
        assert e.item() == pytest.approx(K_NP[0, 0] * 0.004 / 0.8, rel=1e-12)

    def test_against_opencv(self):
        pts = object_points()
        Rg, tg = random_poses(5, 21)
        Re, te = perturb(Rg, tg, 21)
        e = projection_error(Re, te, Rg, tg, pts, K)
        ref = [
            ref_proj(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), K_NP, pts.numpy()) for i in range(5)
        ]
        np.testing.assert_allclose(e.numpy(), ref, rtol=1e-9)

    def test_per_instance_intrinsics(self):
        pts = object_points()
        Rg, tg = random_poses(1, 22)
        Re, te = perturb(Rg, tg, 22)
        Rg, tg, Re, te = (x.expand(2, *x.shape[1:]) for x in (Rg, tg, Re, te))  # one pose, two cameras
        K2 = torch.stack([K, K * torch.tensor([[2.0, 1, 2], [1, 2, 2], [1, 1, 1]], dtype=torch.float64)])
        e = projection_error(Re, te, Rg, tg, pts, K2)
        assert e[0].item() == pytest.approx(projection_error(Re[:1], te[:1], Rg[:1], tg[:1], pts, K).item())
        assert e[1].item() == pytest.approx(2 * e[0].item(), rel=1e-9)  # doubled focal lengths

    def test_point_on_the_camera_plane_is_infinite(self):
        pts = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], dtype=torch.float64)
        R = torch.eye(3, dtype=torch.float64)[None]
        e = projection_error(
            R, torch.zeros(1, 3, dtype=torch.float64), R, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), pts, K
        )
        assert math.isinf(e.item())

    @pytest.mark.parametrize("fn", ["projection_error", "mspd"])
    def test_estimate_behind_the_camera_is_infinite(self, fn):
        # Turned half a turn about the optical axis and put behind the camera, the estimate's
        # points divide by negative depths and land next to the true projections (BOP's plain
        # perspective divide gives 2-7 px here); a pose behind the camera is as wrong as can be.
        pts = object_points()
        R_gt = torch.eye(3, dtype=torch.float64)[None]
        t_gt = torch.tensor([[0.0, 0.0, 0.9]], dtype=torch.float64)
        R_est = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))[None]
        t_est = -t_gt
        mirrored = ref_proj(R_est[0].numpy(), t_est[0].numpy(), R_gt[0].numpy(), t_gt[0].numpy(), K_NP, pts.numpy())
        assert mirrored < 10.0  # what the plain divide would report
        e = projection_error(R_est, t_est, R_gt, t_gt, pts, K) if fn == "projection_error" else (
            mspd(R_est, t_est, R_gt, t_gt, pts, K))
        assert math.isinf(e.item())

    def test_one_point_behind_the_camera_is_infinite(self):
        # An object straddling the camera plane has no defined projection either.
        pts = torch.tensor([[0.0, 0.0, -0.5], [0.01, 0.0, 0.0]], dtype=torch.float64)
        R = torch.eye(3, dtype=torch.float64)[None]
        t_gt = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        e = projection_error(R, torch.tensor([[0.0, 0.0, 0.4]], dtype=torch.float64), R, t_gt, pts, K)
        assert math.isinf(e.item())


# -------------------------------------------------------------------------------------- MSSD/MSPD


class TestMSSD:
    def test_identity_is_zero_and_translation_is_its_length(self):
        R, t = random_poses(3, 23)
        pts = object_points()
        torch.testing.assert_close(mssd(R, t, R, t, pts), torch.zeros(3, dtype=torch.float64))
        e = mssd(R, t + torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64), R, t, pts)
        np.testing.assert_allclose(e.numpy(), 0.03, atol=1e-12)

    def test_against_reference_with_symmetries(self):
        # Also checks the convex-hull shortcut (P > 64), which must be exact.
        pts = object_points(500)
        syms = z_symmetries(4)
        Rg, tg = random_poses(6, 24)
        Re, te = perturb(Rg, tg, 24, rot=1.0)
        e = mssd(Re, te, Rg, tg, pts, syms)
        ref = [
            ref_mssd(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), pts.numpy(), syms.numpy())
            for i in range(6)
        ]
        np.testing.assert_allclose(e.numpy(), ref, rtol=1e-12)

    def test_symmetry_turn_gives_zero(self):
        Rg = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        syms = z_symmetries(36)
        assert mssd(rot_z(30.0)[None], t, Rg, t, ring(), syms).item() == pytest.approx(0.0, abs=1e-12)
        assert mssd(rot_z(30.0)[None], t, Rg, t, ring()).item() > 0.02

    def test_symmetry_with_offset(self):
        # A half turn about an axis through (0.01, 0, 0): the transform carries a translation.
        S = torch.eye(4, dtype=torch.float64)
        S[:3, :3] = rot_z(180.0)
        S[:3, 3] = torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64)
        syms = torch.stack([torch.eye(4, dtype=torch.float64), S])
        pts = object_points(100)
        Rg, tg = random_poses(2, 25)
        Re, te = Rg @ S[:3, :3], (Rg @ S[:3, 3:]).squeeze(-1) + tg  # the estimate is the symmetric pose
        torch.testing.assert_close(
            mssd(Re, te, Rg, tg, pts, syms), torch.zeros(2, dtype=torch.float64), rtol=0, atol=1e-12
        )

    def test_per_instance_symmetries(self):
        pts = object_points(80)
        Rg, tg = random_poses(2, 26)
        Re, te = perturb(Rg, tg, 26)
        syms = torch.stack([z_symmetries(2), torch.eye(4, dtype=torch.float64).expand(2, 4, 4)])
        e = mssd(Re, te, Rg, tg, pts, syms)
        assert e[0].item() == pytest.approx(mssd(Re[:1], te[:1], Rg[:1], tg[:1], pts, z_symmetries(2)).item())
        assert e[1].item() == pytest.approx(mssd(Re[1:], te[1:], Rg[1:], tg[1:], pts).item())


class TestMSPD:
    def test_against_reference_with_symmetries(self):
        pts = object_points(150)
        syms = z_symmetries(2)
        Rg, tg = random_poses(5, 27)
        Re, te = perturb(Rg, tg, 27)
        e = mspd(Re, te, Rg, tg, pts, K, syms)
        ref = [
            ref_mspd(Re[i].numpy(), te[i].numpy(), Rg[i].numpy(), tg[i].numpy(), K_NP, pts.numpy(), syms.numpy())
            for i in range(5)
        ]
        np.testing.assert_allclose(e.numpy(), ref, rtol=1e-9)

    def test_lateral_shift_of_a_flat_object(self):
        pts = object_points()
        pts[:, 2] = 0
        R = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
        e = mspd(R, t + torch.tensor([0.0, 0.002, 0.0], dtype=torch.float64), R, t, pts, K)
        assert e.item() == pytest.approx(K_NP[1, 1] * 0.002 / 0.5, rel=1e-12)

    def test_symmetry_turn_gives_zero(self):
        Rg = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        assert mspd(rot_z(90.0)[None], t, Rg, t, ring(), K, z_symmetries(36)).item() == pytest.approx(0.0, abs=1e-9)


# ----------------------------------------------------------------------------------------------- VSD


class TestVSD:
    K_small = torch.tensor([[100.0, 0.0, 4.5], [0.0, 100.0, 4.5], [0.0, 0.0, 1.0]], dtype=torch.float64)

    def square(self, x0: int, x1: int, depth: float) -> torch.Tensor:
        d = torch.zeros(10, 10, dtype=torch.float64)
        d[2:8, x0:x1] = depth
        return d

    def test_identical_is_zero(self):
        d = self.square(2, 8, 1.0)[None]
        assert vsd(d, d, d, self.K_small, delta=0.015, taus=[0.02, 0.1]).tolist() == [[0.0, 0.0]]

    def test_disjoint_is_one_and_empty_union_is_one(self):
        gt, est = self.square(0, 4, 1.0)[None], self.square(6, 10, 1.0)[None]
        assert vsd(est, gt, gt, self.K_small, delta=0.015, taus=[0.05]).item() == 1.0
        z = torch.zeros(1, 10, 10, dtype=torch.float64)
        assert vsd(z, z, z, self.K_small, delta=0.015, taus=[0.05]).item() == 1.0

    def test_partial_overlap_by_hand(self):
        # GT covers columns 2..7 (36 px), the estimate 4..9 (36 px): 24 px overlap, union 48 px.
        gt, est = self.square(2, 8, 1.0)[None], self.square(4, 10, 1.0)[None]
        e = vsd(est, gt, gt, self.K_small, delta=0.015, taus=[0.05])
        assert e.item() == pytest.approx((48 - 24) / 48)

    def test_depth_offset_against_tau_normalised_by_diameter(self):
        # Same silhouette, estimate 3 cm behind the GT; the test depth is missing (visible by bop19).
        gt = self.square(2, 8, 1.0)[None]
        est = self.square(2, 8, 1.03)[None]
        test = torch.zeros_like(gt)
        e = vsd(
            est,
            gt,
            test,
            self.K_small,
            delta=0.015,
            taus=[0.2, 0.4],
            diameters=torch.tensor([0.1], dtype=torch.float64),
        )
        # |dist_gt - dist_est| / 0.1 is about 0.3 (a little more off-axis): wrong at tau 0.2, right at 0.4.
        assert e.tolist() == [[1.0, 0.0]]

    def test_an_estimate_in_the_occluded_part_counts_only_where_the_gt_is_visible(self):
        # An occluder hides the right half (columns 5-7) of the GT square; the estimate, 5 cm too
        # far, covers columns 4-7. Hidden pixels count for neither pose, except that V_est takes
        # every GT-visible pixel the estimate covers (column 4): union = the 18 GT-visible pixels
        # (columns 2-4), intersection = column 4's 6, whose 5 cm offset fails tau 0.02 but not 0.1.
        gt = self.square(2, 8, 1.0)[None]
        est = self.square(4, 8, 1.05)[None]
        test = gt.clone()
        test[0, 2:8, 5:8] = 0.5  # occluder
        e = vsd(est, gt, test, self.K_small, delta=0.015, taus=[0.02, 0.1])
        np.testing.assert_allclose(e.numpy(), [[(6 + 12) / 18, 12 / 18]], atol=1e-12)

    @staticmethod
    def _vsd_reference(d_est, d_gt, d_test, K, delta, taus, diameter):
        # BOP's vsd with the step cost and bop19 visibility, written out in numpy per image.
        h, w = d_gt.shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        ray = np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1)
        D_est, D_gt, D_test = d_est * ray, d_gt * ray, d_test * ray
        vis_gt = ((D_gt - D_test <= delta) | (D_test == 0)) & (D_gt > 0)
        vis_est = ((D_est - D_test <= delta) | (D_test == 0)) & (D_est > 0)
        vis_est |= vis_gt & (D_est > 0)
        inter, union = vis_gt & vis_est, vis_gt | vis_est
        if union.sum() == 0:
            return [1.0] * len(taus)
        dists = np.abs(D_gt[inter] - D_est[inter]) / diameter
        return [((dists >= tau).sum() + union.sum() - inter.sum()) / union.sum() for tau in taus]

    def test_random_scenes_with_occluders_and_missing_depth_against_bop(self):
        rng = np.random.default_rng(7)
        K = np.array([[120.0, 0.0, 15.5], [0.0, 125.0, 11.5], [0.0, 0.0, 1.0]])
        n, h, w = 12, 24, 32
        blobs = lambda: rng.random((n, h, w)) < 0.5  # noqa: E731
        d_gt = np.where(blobs(), rng.uniform(0.9, 1.1, (n, h, w)), 0.0)
        d_est = np.where(blobs(), d_gt + rng.normal(0, 0.02, (n, h, w)) + rng.uniform(0.0, 0.05), 0.0)
        d_est = np.where(d_est > 0, np.maximum(d_est, 0.5), 0.0)
        d_test = d_gt + rng.normal(0, 0.005, (n, h, w)) * (d_gt > 0)
        d_test = np.where(rng.random((n, h, w)) < 0.3, rng.uniform(0.6, 0.95, (n, h, w)), d_test)  # occluders
        d_test = np.where(d_test == 0, rng.uniform(1.0, 1.5, (n, h, w)), d_test)  # the background
        d_test[rng.random((n, h, w)) < 0.1] = 0.0  # missing measurements
        diam = rng.uniform(0.1, 0.3, n)
        taus = [0.05, 0.1, 0.2, 0.5]
        e = vsd(*(torch.from_numpy(a) for a in (d_est, d_gt, d_test, K)), delta=0.015, taus=taus,
                diameters=torch.from_numpy(diam))
        ref = [self._vsd_reference(d_est[i], d_gt[i], d_test[i], K, 0.015, taus, diam[i]) for i in range(n)]
        np.testing.assert_allclose(e.numpy(), ref, atol=1e-12)
        assert 0.05 < float(e.min()) and float(e.max()) < 0.95  # neither trivially 0 nor 1

    def test_shapes_are_checked(self):
        d = torch.zeros(1, 4, 4, dtype=torch.float64)
        with pytest.raises(ValueError, match="depth_gt must have shape"):
            vsd(d, torch.zeros(1, 4, 5, dtype=torch.float64), d, self.K_small, delta=0.01, taus=[0.1])
        with pytest.raises(ValueError, match="taus must be a non-empty"):
            vsd(d, d, d, self.K_small, delta=0.01, taus=[])
        with pytest.raises(ValueError, match=r"K must have N = 1 rows \(as depth_est\), instead got 3"):
            vsd(d, d, d, self.K_small.expand(3, 3, 3), delta=0.01, taus=[0.1])

    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_non_finite_diameters_and_taus_are_refused(self, bad):
        # a NaN diameter made every normalised distance compare false: a perfect score
        d = torch.zeros(1, 4, 4, dtype=torch.float64)
        with pytest.raises(ValueError, match="diameters must be finite, instead got 1 NaN/inf"):
            vsd(d, d, d, self.K_small, delta=0.01, taus=[0.1], diameters=torch.tensor([bad], dtype=torch.float64))
        with pytest.raises(ValueError, match="taus must be finite"):
            vsd(d, d, d, self.K_small, delta=0.01, taus=[0.1, bad])


# --------------------------------------------------------------------------- batched vs one at a time


@pytest.mark.parametrize(
    "fn",
    [
        lambda Re, te, Rg, tg, pts: add(Re, te, Rg, tg, pts),
        lambda Re, te, Rg, tg, pts: adds(Re, te, Rg, tg, pts),
        lambda Re, te, Rg, tg, pts: add_or_adds(Re, te, Rg, tg, pts, True),
        lambda Re, te, Rg, tg, pts: rotation_error(Re, Rg),
        lambda Re, te, Rg, tg, pts: translation_error(te, tg),
        lambda Re, te, Rg, tg, pts: projection_error(Re, te, Rg, tg, pts, K),
        lambda Re, te, Rg, tg, pts: mssd(Re, te, Rg, tg, pts, z_symmetries(3)),
        lambda Re, te, Rg, tg, pts: mspd(Re, te, Rg, tg, pts, K, z_symmetries(3)),
    ],
    ids=["add", "adds", "add_or_adds", "rotation_error", "translation_error", "projection_error", "mssd", "mspd"],
)
def test_batched_equals_one_at_a_time(fn):
    pts = object_points(120)
    Rg, tg = random_poses(5, 40)
    Re, te = perturb(Rg, tg, 40, rot=0.5)
    batched = fn(Re, te, Rg, tg, pts)
    single = torch.cat([fn(Re[i : i + 1], te[i : i + 1], Rg[i : i + 1], tg[i : i + 1], pts) for i in range(5)])
    assert batched.shape == (5,)
    torch.testing.assert_close(batched, single, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------ bad input


class TestBadInput:
    def test_not_a_rotation(self):
        R, t = random_poses(2, 30)
        bad = R.clone()
        bad[1] *= 1.1
        with pytest.raises(ValueError, match=r"R_est must be rotation matrices.*entry 1"):
            add(bad, t, R, t, object_points())
        reflect = R.clone()
        reflect[0, :, 0] *= -1  # det = -1
        with pytest.raises(ValueError, match="R_gt must be rotation matrices"):
            adds(R, t, reflect, t, object_points())

    def test_mismatched_n(self):
        R, t = random_poses(3, 31)
        with pytest.raises(ValueError, match="R_gt must have N = 3 rows"):
            add(R, t, R[:2], t[:2], object_points())
        with pytest.raises(ValueError, match="t_est must have N = 3 rows"):
            mssd(R, t[:1], R, t, object_points())
        with pytest.raises(ValueError, match="points must have N = 3 rows"):
            add(R, t, R, t, object_points().expand(2, -1, -1))

    def test_bad_shapes_and_types(self):
        R, t = random_poses(2, 32)
        with pytest.raises(ValueError, match=r"points must have shape \(P, 3\)"):
            add(R, t, R, t, torch.zeros(10, 2, dtype=torch.float64))
        with pytest.raises(ValueError, match="at least one point"):
            add(R, t, R, t, torch.zeros(0, 3, dtype=torch.float64))
        with pytest.raises(TypeError, match="t_est must be of floating-point type"):
            add(R, t.long(), R, t, object_points())
        with pytest.raises(TypeError, match="points must be a torch.Tensor"):
            add(R, t, R, t, object_points().numpy())
        with pytest.raises(ValueError, match="t_gt must be finite"):
            add(R, t, R, t * float("nan"), object_points())
        with pytest.raises(ValueError, match="K must have last row"):
            projection_error(R, t, R, t, object_points(), torch.ones(3, 3, dtype=torch.float64))

    def test_millimetre_points_with_metre_translations_warn(self):
        R, t = random_poses(4, 33)  # about 1 m away
        with pytest.warns(UserWarning, match="points look like millimetres"):
            add(R, t, R, t, object_points() * 1000)

    def test_metre_points_with_millimetre_translations_warn(self):
        R, t = random_poses(4, 34)
        with pytest.warns(UserWarning, match="points look like metres"):
            adds(R, t * 1000, R, t * 1000, object_points())

    @pytest.mark.parametrize("scale", [1.0, 1000.0])
    def test_consistent_units_do_not_warn(self, scale):
        R, t = random_poses(4, 35)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            add(R, t * scale, R, t * scale, object_points() * scale)
            # a zero translation gives no depth to compare against: no check, no warning
            add(R, torch.zeros_like(t), R, torch.zeros_like(t), object_points())

    def test_empty_batches(self):
        R0, t0 = torch.zeros(0, 3, 3, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64)
        pts = object_points()
        for fn in (add, adds):
            assert fn(R0, t0, R0, t0, pts).shape == (0,)
        assert rotation_error(R0, R0).shape == (0,)
        assert projection_error(R0, t0, R0, t0, pts, K).shape == (0,)
        assert mssd(R0, t0, R0, t0, pts).shape == (0,)
        assert mspd(R0, t0, R0, t0, pts, K).shape == (0,)
        assert add_or_adds(R0, t0, R0, t0, pts, torch.zeros(0, dtype=torch.bool)).shape == (0,)
        # per-row points of no rows (an image without detections: objects.points[labels - 1]),
        # stored or an expanded view, with every search method
        for rows in (pts.unsqueeze(0)[:0], pts.expand(0, -1, -1)):
            for method in ("kdtree", "cdist"):
                assert adds(R0, t0, R0, t0, rows, method=method).shape == (0,)
            assert add(R0, t0, R0, t0, rows).shape == (0,)
            assert mssd(R0, t0, R0, t0, rows).shape == (0,)
