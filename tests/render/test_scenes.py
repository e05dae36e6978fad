import math

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from torchvision_pose.render.backgrounds import ImageFolder, procedural_texture
from torchvision_pose.render.scenes import (
    SceneObject,
    random_rotation,
    rest_rotations,
    sample_full_scene,
    sample_tabletop_scene,
)

W, H = 160, 120


def _same(a, b):
    for name in ("object_indices", "R_m2c", "t_m2c", "background", "R_w2c", "t_w2c"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.light.direction_c, b.light.direction_c)
    if a.plane is not None:
        np.testing.assert_array_equal(a.plane.texture, b.plane.texture)


def _inside(points, hull_points):
    eq = ConvexHull(hull_points).equations  # outward half-spaces n . x + d <= 0
    return (points @ eq[:, :3].T + eq[:, 3] < -1e-9).all(1)


def _overlap(hull_a, hull_b):
    """Whether any vertex of one convex hull lies inside the other."""
    return bool(_inside(hull_a, hull_b).any() or _inside(hull_b, hull_a).any())


class TestRandomRotation:
    def test_is_rotation(self):
        rng = np.random.default_rng(0)
        for _ in range(20):
            R = random_rotation(rng)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)

    def test_uniform(self):
        # uniform on SO(3): E[R] = 0 and the angle has density (1 - cos a) / pi, mean pi/2 + 2/pi
        rng = np.random.default_rng(1)
        Rs = np.stack([random_rotation(rng) for _ in range(3000)])
        assert np.abs(Rs.mean(0)).max() < 0.05
        angles = np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1))
        assert angles.mean() == pytest.approx(math.pi / 2 + 2 / math.pi, abs=0.05)


class TestRestRotations:
    def test_box_rests_on_a_face(self):
        box = trimesh.creation.box((0.1, 0.06, 0.03))
        R, w = rest_rotations(box)
        assert w.sum() == pytest.approx(1.0) and len(R) >= 2
        for Ri in R:
            v = box.vertices @ Ri.T
            # four corners on the lowest plane: a face, not an edge
            assert (np.abs(v[:, 2] - v[:, 2].min()) < 1e-9).sum() == 4
        # the largest face is the most likely
        assert np.abs(R[np.argmax(w)] @ [0, 0, 1]).argmax() == 2

    def test_a_centre_of_mass_outside_the_hull_does_not_hang(self):
        # trimesh redraws the centre of mass until it is inside the hull: one outside (faces wound
        # inconsistently) never returned. The hull's is used, with a warning naming the mesh.
        box = trimesh.creation.box((0.1, 0.06, 0.03))
        box.metadata["name"] = "flipped"
        box.center_mass = [0.2, 0.0, 0.0]
        with pytest.warns(RuntimeWarning, match=r"mesh 'flipped': its centre of mass \[0.2, 0.0, 0.0\] lies outside "
                                                r"its convex hull"):
            R, w = rest_rotations(box)
        reference, w_ref = rest_rotations(trimesh.creation.box((0.1, 0.06, 0.03)))
        np.testing.assert_allclose(R, reference, atol=1e-9)
        np.testing.assert_allclose(w, w_ref, atol=1e-9)

    def test_metadata_wins(self, demo):
        meshes, _ = demo
        R, w = rest_rotations(meshes[0])
        np.testing.assert_array_equal(R, np.eye(3)[None])
        np.testing.assert_array_equal(w, [1.0])


class TestTabletop:
    def test_deterministic(self, demo, K_small):
        _, objects = demo
        a = sample_tabletop_scene(np.random.default_rng(5), objects, K_small, W, H, num_objects=4)
        b = sample_tabletop_scene(np.random.default_rng(5), objects, K_small, W, H, num_objects=4)
        _same(a, b)
        c = sample_tabletop_scene(np.random.default_rng(6), objects, K_small, W, H, num_objects=4)
        assert not np.array_equal(a.t_m2c, c.t_m2c) or not np.array_equal(a.object_indices, c.object_indices)

    def test_every_object_centre_is_in_view_and_in_front(self, demo, K_small):
        # Crowded scenes of small objects: where no camera in max_tries sees every centre, the
        # objects out of view are dropped, not kept outside the image (or behind the camera).
        from torchvision_pose.render.scenes import _project

        _, objects = demo
        for seed in range(200):
            s = sample_tabletop_scene(np.random.default_rng(seed), objects, K_small, W, H, num_objects=8,
                                      object_scale=(0.4, 0.5))
            c = np.stack([R @ objects[i].centre + t for i, R, t in zip(s.object_indices, s.R_m2c, s.t_m2c)])
            uv = _project(K_small, c)
            assert (c[:, 2] > 0).all(), seed
            assert ((uv >= 0) & (uv <= [W - 1, H - 1])).all(), (seed, uv)

    def test_objects_too_large_for_any_camera_are_a_clear_error(self, K_small):
        box = SceneObject.from_mesh(trimesh.creation.box((0.1, 0.1, 0.1)))
        with pytest.raises(ValueError, match=r"no camera of 5 \(max_tries\) sees any of the"):
            for seed in range(100):  # most seeds at this scale: no camera sees a centre
                sample_tabletop_scene(np.random.default_rng(seed), [box], K_small, W, H, num_objects=3,
                                      object_scale=(3.0, 3.0), max_tries=5)

    def test_objects_rest_on_plane(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(0)
        max_tilt = 15.0
        for _ in range(15):
            s = sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=5, max_tilt_deg=max_tilt)
            assert 1 <= len(s.object_indices) <= 5
            hulls = []
            for i, R, t in zip(s.object_indices, s.R_m2c, s.t_m2c):
                R_m2w = s.R_w2c.T @ R
                t_w = s.R_w2c.T @ (t - s.t_w2c)
                # "up" (model +z for the demo objects' rest pose) within the tilt of the normal
                up = R_m2w @ [0.0, 0.0, 1.0]
                assert math.degrees(math.acos(np.clip(up[2], -1, 1))) <= max_tilt + 1e-9
                hull = objects[i].hull @ R_m2w.T + t_w
                assert hull[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # touches, does not sink
                hulls.append(hull)
            for a in range(len(hulls)):
                for b in range(a + 1, len(hulls)):
                    assert not _overlap(hulls[a], hulls[b])
            # the plane frame is the world frame
            np.testing.assert_array_equal(s.plane.R_p2c, s.R_w2c)

    def test_camera_elevation(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(1)
        elevations = []
        for _ in range(40):
            s = sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=2, elevation_deg=(20, 70))
            optical_axis_w = s.R_w2c[2]  # camera z in world coordinates
            elevations.append(math.degrees(math.asin(-optical_axis_w[2])))
            centre_w = -s.R_w2c.T @ s.t_w2c
            assert centre_w[2] > 0  # above the table
        assert 20 - 1e-6 <= min(elevations) and max(elevations) <= 70 + 1e-6
        assert max(elevations) - min(elevations) > 25  # the range is used

    def test_a_camera_straight_above_the_table_is_a_rotation(self, demo, K_small):
        # At 90 deg the optical axis is the world's up axis, which the look-at frame crosses with.
        _, objects = demo
        rng = np.random.default_rng(2)
        for _ in range(5):
            s = sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=2, elevation_deg=(90, 90))
            assert np.isfinite(s.R_w2c).all() and np.isfinite(s.t_w2c).all()
            np.testing.assert_allclose(s.R_w2c @ s.R_w2c.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(s.R_w2c) == pytest.approx(1.0)
            np.testing.assert_allclose(s.R_w2c[2], [0.0, 0.0, -1.0], atol=1e-12)  # looking down
            assert np.isfinite(s.R_m2c).all()

    def test_objects_in_view_and_vary(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(2)
        seen = set()
        for _ in range(20):
            s = sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=3)
            seen |= set(s.object_indices.tolist())
            c = np.stack([R @ objects[i].centre + t for i, R, t in zip(s.object_indices, s.R_m2c, s.t_m2c)])
            uv = c @ K_small.T
            uv = uv[:, :2] / uv[:, 2:]
            assert (c[:, 2] > 0).all()
            assert ((uv >= -0.5) & (uv <= [W - 0.5, H - 0.5])).all()
        assert seen == set(range(len(objects)))

    def test_bad_arguments(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(0)
        with pytest.raises(ValueError, match="elevation_deg"):
            sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=1, elevation_deg=(70, 20))
        with pytest.raises(ValueError, match="num_objects"):
            sample_tabletop_scene(rng, objects, K_small, W, H, num_objects=0)
        with pytest.raises(ValueError, match="K must have shape"):
            sample_tabletop_scene(rng, objects, np.eye(2), W, H, num_objects=1)

    @pytest.mark.parametrize("sampler", ["tabletop", "full"])
    def test_bad_camera(self, demo, K_small, sampler):
        # The renderer's intrinsics checks, so that no scene is sampled that it would refuse to draw.
        _, objects = demo
        sample = sample_tabletop_scene if sampler == "tabletop" else sample_full_scene
        rng = np.random.default_rng(0)
        K_shear = K_small.copy()
        K_shear[1, 0] = 0.5
        K_last = K_small.copy()
        K_last[2] = [0.0, 0.0, 2.0]
        K_nan = K_small.copy()
        K_nan[0, 2] = np.nan
        K_neg = K_small.copy()
        K_neg[1, 1] = -K_neg[1, 1]
        for K, message in ((K_shear, "upper triangular"), (K_last, r"last row \[0, 0, 1\]"), (K_nan, "finite"),
                           (K_neg, "positive focal lengths")):
            with pytest.raises(ValueError, match=f"^K must .*{message}"):
                sample(rng, objects, K, W, H, num_objects=1)
        # A view with negative strides (a flipped array) is read like any other array.
        K_flipped = np.ascontiguousarray(K_small[::-1])[::-1]
        assert K_flipped.strides[0] < 0
        sample(rng, objects, K_flipped, W, H, num_objects=1)
        for width, height, name, value in ((0, H, "width", "0"), (W, 240.5, "height", "240.5"),
                                           (True, H, "width", "True")):
            with pytest.raises(ValueError, match=f"^{name} must be a positive int, instead got {value}$"):
                sample(rng, objects, K_small, width, height, num_objects=1)


class TestFull:
    def test_rotations_spread(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(3)
        Rs = []
        for _ in range(150):
            s = sample_full_scene(rng, objects, K_small, W, H, num_objects=2)
            Rs.extend(s.R_m2c)
            np.testing.assert_array_equal(s.R_w2c, np.eye(3))
            assert s.plane is None
        Rs = np.stack(Rs)
        assert np.abs(Rs.mean(0)).max() < 0.08
        # every model axis points everywhere: e.g. model z has both signs of camera z often
        assert 0.35 < (Rs[:, 2, 2] > 0).mean() < 0.65

    def test_no_intersections(self, demo, K_small):
        _, objects = demo
        rng = np.random.default_rng(4)
        for _ in range(10):
            s = sample_full_scene(rng, objects, K_small, W, H, num_objects=4)
            hulls = [objects[i].hull @ R.T + t for i, R, t in zip(s.object_indices, s.R_m2c, s.t_m2c)]
            for a in range(len(hulls)):
                for b in range(a + 1, len(hulls)):
                    assert not _overlap(hulls[a], hulls[b])
            assert min(h[:, 2].min() for h in hulls) > 0.05

    @pytest.mark.parametrize("margin", [0.3, -0.2])
    def test_object_centres_keep_the_margin_or_may_leave_the_image_by_a_negative_one(self, demo, K_small, margin):
        _, objects = demo
        rng = np.random.default_rng(5)
        uv = []
        for _ in range(60):
            s = sample_full_scene(rng, objects, K_small, W, H, num_objects=2, margin=margin)
            for i, R, t in zip(s.object_indices, s.R_m2c, s.t_m2c):
                c = R @ objects[i].centre + t
                uv.append((K_small @ c)[:2] / c[2])
        u, v = np.asarray(uv).T
        assert u.min() >= margin * W - 1e-6 and u.max() <= (1 - margin) * (W - 1) + 1e-6
        assert v.min() >= margin * H - 1e-6 and v.max() <= (1 - margin) * (H - 1) + 1e-6
        if margin < 0:  # some of them outside the image: objects cut by its border
            assert ((u < 0) | (u > W - 1) | (v < 0) | (v > H - 1)).mean() > 0.1

    @pytest.mark.parametrize("margin", [0.5, -0.5, float("nan")])
    def test_a_margin_leaving_no_room_is_refused(self, demo, K_small, margin):
        _, objects = demo
        with pytest.raises(ValueError, match=r"margin must be in \(-0.5, 0.5\), instead got"):
            sample_full_scene(np.random.default_rng(0), objects, K_small, W, H, num_objects=1, margin=margin)

    def test_deterministic(self, demo, K_small):
        _, objects = demo
        _same(sample_full_scene(np.random.default_rng(9), objects, K_small, W, H, num_objects=3),
              sample_full_scene(np.random.default_rng(9), objects, K_small, W, H, num_objects=3))


class TestBackgrounds:
    def test_procedural(self):
        a = procedural_texture(np.random.default_rng(0), 30, 40)
        assert a.shape == (30, 40, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, procedural_texture(np.random.default_rng(0), 30, 40))
        kinds = {procedural_texture(np.random.default_rng(s), 30, 40).std() for s in range(10)}
        assert len(kinds) > 5

    def test_image_folder(self, tmp_path, demo, K_small):
        for i in range(2):
            cv2.imwrite(str(tmp_path / f"bg{i}.png"), np.full((50, 70, 3), 40 * (i + 1), np.uint8))
        (tmp_path / "notes.txt").write_text("not an image")
        bgs = ImageFolder(tmp_path)
        assert len(bgs) == 2
        img = bgs.sample(np.random.default_rng(0), H, W)
        assert img.shape == (H, W, 3) and img.std() == 0
        _, objects = demo
        s = sample_tabletop_scene(np.random.default_rng(0), objects, K_small, W, H, num_objects=1, backgrounds=bgs)
        assert s.background.std() == 0 and s.plane.texture.std() == 0

    def test_image_folder_errors(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not a folder"):
            ImageFolder(tmp_path / "missing")
        with pytest.raises(ValueError, match="holds no images"):
            ImageFolder(tmp_path)
