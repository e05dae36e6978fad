import contextlib
import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from torchvision_pose.objects import ObjectSet, box_corners
from torchvision_pose.visualization import draw_pose_axes, draw_pose_boxes, draw_pose_contours, draw_poses
from torchvision_pose.visualization.draw import BOX_EDGES

H, W = 240, 320
K_NP = np.array([[300.0, 0.0, 159.5], [0.0, 310.0, 121.3], [0.0, 0.0, 1.0]])
K = torch.from_numpy(K_NP)
RVEC = np.array([0.4, -0.6, 0.3])
TVEC = np.array([0.01, -0.02, 0.6])
HALF = np.array([0.05, 0.04, 0.03])
RED, GREEN, BLUE, MAGENTA = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 0, 255)

YCBV = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "ycbv_sample"


def _pose(rvec=RVEC, tvec=TVEC):
    R = torch.from_numpy(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0])[None]
    return R, torch.tensor(np.asarray(tvec, dtype=np.float64))[None]


def _corners(half=HALF):
    h = torch.from_numpy(np.asarray(half, dtype=np.float64))
    return box_corners(torch.stack([-h, h]))[None]


def _project_cv2(points, rvec=RVEC, tvec=TVEC):
    uv, _ = cv2.projectPoints(np.asarray(points, dtype=np.float64), np.asarray(rvec, dtype=np.float64),
                              np.asarray(tvec, dtype=np.float64), K_NP, None)
    return uv.reshape(-1, 2)


def _blank(kind="tensor", value=0):
    if kind == "tensor":
        return torch.full((3, H, W), value, dtype=torch.uint8)
    return np.full((H, W, 3), value, dtype=np.uint8)


def _hwc(img):
    return img.permute(1, 2, 0).numpy() if isinstance(img, torch.Tensor) else img


def _drawn(before, after):
    return (_hwc(before) != _hwc(after)).any(axis=2)


def _has_color(img, color):
    return bool((_hwc(img) == np.array(color, dtype=np.uint8)).all(axis=2).any())


def _cube_mesh(half=HALF):
    return trimesh.creation.box(extents=2 * np.asarray(half))


@contextlib.contextmanager
def _no_warnings():
    # Points at or behind the camera plane must be clipped, not divided by z <= 0.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


class TestDrawPoseBoxes:
    def test_edges_join_corners_differing_in_one_bit(self):
        assert len(BOX_EDGES) == 12 and len(set(BOX_EDGES)) == 12
        for i, j in BOX_EDGES:
            assert bin(i ^ j).count("1") == 1

    @pytest.mark.parametrize("seed", range(8))
    def test_corners_land_on_cv2_projection(self, seed):
        g = np.random.default_rng(seed)
        rvec, tvec = g.normal(size=3), np.array([*g.uniform(-0.05, 0.05, 2), g.uniform(0.4, 0.9)])
        R, t = _pose(rvec, tvec)
        out = _hwc(draw_pose_boxes(_blank(), R, t, K, _corners(), colors=RED, width=1))
        uv = _project_cv2(_corners()[0].numpy(), rvec, tvec)
        assert ((uv >= 0) & (uv < [W - 0.5, H - 0.5])).all()
        for u, v in uv:
            # OpenCV's pixel centres: pixel (i, j) holds the points within half a pixel of (i, j).
            assert tuple(out[int(np.floor(v + 0.5)), int(np.floor(u + 0.5))]) == RED, (u, v)

    def test_edge_midpoints_are_drawn(self):
        # The midpoint of a 3D edge projects onto the drawn 2D segment (projection keeps lines).
        R, t = _pose()
        c = _corners()[0].numpy()
        out = _hwc(draw_pose_boxes(_blank(), R, t, K, _corners(), colors=RED, width=1))
        mids = _project_cv2(np.stack([(c[i] + c[j]) / 2 for i, j in BOX_EDGES]))
        for u, v in mids:
            i, j = int(round(u)), int(round(v))
            assert (out[j - 1:j + 2, i - 1:i + 2] == RED).all(axis=2).any(), (u, v)

    @pytest.mark.parametrize("kind", ["tensor", "numpy"])
    def test_returns_new_image_of_same_type(self, kind):
        img = _blank(kind, 7)
        ref = img.clone() if kind == "tensor" else img.copy()
        out = draw_pose_boxes(img, *_pose(), K, _corners())
        assert type(out) is type(img) and out.shape == img.shape and out.dtype == img.dtype
        assert out is not img
        if kind == "tensor":
            assert torch.equal(img, ref)
        else:
            np.testing.assert_array_equal(img, ref)
        assert _drawn(img, out).any()

    def test_float32_numpy_poses(self):
        R, t = _pose()
        a = draw_pose_boxes(_blank(), R, t, K, _corners())
        b = draw_pose_boxes(_blank(), R.float().numpy(), t.float().numpy(), K.float().numpy(), _corners().float())
        assert (_drawn(a, b)).sum() < 5  # float32 rounding may move a pixel or two

    def test_colors_per_box(self):
        R, t = _pose()
        t2 = t + torch.tensor([[0.15, 0.0, 0.0]], dtype=torch.float64)
        out = draw_pose_boxes(_blank(), torch.cat([R, R]), torch.cat([t, t2]), K, _corners().repeat(2, 1, 1),
                              colors=["red", (0, 0, 255)])
        assert _has_color(out, RED) and _has_color(out, BLUE)

    def test_labels_are_written(self):
        R, t = _pose()
        plain = draw_pose_boxes(_blank(), R, t, K, _corners(), colors=RED)
        labelled = draw_pose_boxes(_blank(), R, t, K, _corners(), colors=RED, labels=["cube"])
        assert _drawn(plain, labelled).sum() > 20

    def test_behind_camera_draws_nothing(self):
        R, _ = _pose()
        img = _blank()
        with _no_warnings():
            out = draw_pose_boxes(img, R, torch.tensor([[0.0, 0.0, -0.6]], dtype=torch.float64), K, _corners(),
                                  labels=["behind"])
        assert not _drawn(img, out).any()

    def test_straddling_camera_plane_draws_front_part(self):
        R = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 0.01]], dtype=torch.float64)  # box from z = -2 cm to 4 cm
        with _no_warnings():
            out = draw_pose_boxes(_blank(), R, t, K, _corners(), colors=RED, labels=["near"])
        # The far face (z = 4 cm) is in front of the camera and projects to a large rectangle.
        u, v = _project_cv2(np.array([[0.05, 0.0, 0.04]]), rvec=np.zeros(3), tvec=[0, 0, 0.01])[0]
        assert u > W  # off the image: only clipped parts of the edges are visible
        assert _has_color(out, RED)

    def test_empty(self):
        img = _blank(value=3)
        out = draw_pose_boxes(img, torch.zeros(0, 3, 3), torch.zeros(0, 3), K, torch.zeros(0, 8, 3))
        assert torch.equal(out, img) and out is not img

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_keeps_device(self):
        out = draw_pose_boxes(_blank().cuda(), *_pose(), K, _corners())
        assert out.is_cuda


class TestDrawPoseAxes:
    @pytest.mark.parametrize("seed", range(4))
    def test_axis_ends_have_axis_colours(self, seed):
        g = np.random.default_rng(seed)
        rvec = g.normal(size=3)
        R, t = _pose(rvec)
        L = 0.08
        out = _hwc(draw_pose_axes(_blank(), R, t, K, L, width=1))
        ends = _project_cv2(L * np.eye(3), rvec)
        for (u, v), color in zip(ends, (RED, GREEN, BLUE)):
            assert tuple(out[int(np.floor(v + 0.5)), int(np.floor(u + 0.5))]) == color, (u, v)

    def test_convention_pixel_centre_and_rgb(self):
        # The model origin at (u, v) = (100, 50) exactly is pixel column 100, row 50 (OpenCV's
        # pixel-centre convention), and the x axis is red in channel 0 of an RGB array.
        z = 0.5
        t = torch.tensor([[(100 - K_NP[0, 2]) * z / K_NP[0, 0], (50 - K_NP[1, 2]) * z / K_NP[1, 1], z]])
        out = draw_pose_axes(_blank("numpy"), torch.eye(3, dtype=torch.float64)[None], t.double(), K,
                             torch.tensor([0.05]), width=1)
        assert tuple(out[50, 110]) == RED  # 0.05 m * 300 px/m / 0.5 m = 30 px of x axis
        assert tuple(out[50, 99]) == (0, 0, 0)

    def test_per_object_lengths(self):
        R, t = _pose()
        t2 = t + torch.tensor([[0.0, 0.12, 0.0]], dtype=torch.float64)
        out = draw_pose_axes(_blank(), torch.cat([R, R]), torch.cat([t, t2]), K, torch.tensor([0.02, 0.08]))
        assert _has_color(out, RED) and _has_color(out, GREEN) and _has_color(out, BLUE)

    def test_behind_camera_draws_nothing(self):
        img = _blank()
        with _no_warnings():
            out = draw_pose_axes(img, torch.eye(3)[None], torch.tensor([[0.0, 0.0, -1.0]]), K, 0.1)
        assert not _drawn(img, out).any()

    @pytest.mark.parametrize("length", [0.0, -0.1, float("nan")])
    def test_bad_length(self, length):
        with pytest.raises(ValueError, match="length"):
            draw_pose_axes(_blank(), *_pose(), K, length)

    def test_length_count(self):
        with pytest.raises(ValueError, match="length must have one entry per pose"):
            draw_pose_axes(_blank(), *_pose(), K, torch.tensor([0.1, 0.2]))


class TestDrawPoseContours:
    def _hull_boundary(self):
        uv = _project_cv2(_corners()[0].numpy())
        ref = np.zeros((H, W), np.uint8)
        hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
        cv2.fillPoly(ref, [hull], 1, cv2.LINE_8, 4)
        return ref, ref & ~cv2.erode(ref, np.ones((3, 3), np.uint8)) & 1

    def _distance_to(self, mask):
        return cv2.distanceTransform((mask == 0).astype(np.uint8), cv2.DIST_L2, 5)

    def test_mesh_cube_outline_is_hull_boundary(self):
        R, t = _pose()
        img = _blank()
        out = draw_pose_contours(img, R, t, K, [_cube_mesh()], colors=GREEN, width=1)
        drawn = _drawn(img, out)
        ref, boundary = self._hull_boundary()
        assert drawn.sum() > 100
        assert self._distance_to(boundary)[drawn].max() <= 1.5
        assert (self._distance_to(drawn.astype(np.uint8))[boundary > 0] <= 1.0).mean() >= 0.95
        assert (_hwc(out)[drawn] == GREEN).all()

    def test_mesh_fill(self):
        R, t = _pose()
        img = _blank(value=100)
        out = _hwc(draw_pose_contours(img, R, t, K, [_cube_mesh()], colors=(200, 0, 50), fill=True, alpha=0.5))
        ref, _ = self._hull_boundary()
        inner = cv2.erode(ref, np.ones((7, 7), np.uint8)).astype(bool)
        assert (out[inner] == (150, 50, 75)).all()
        assert (out[cv2.dilate(ref, np.ones((7, 7), np.uint8)) == 0] == 100).all()

    def test_points_outline_near_hull_boundary(self):
        R, t = _pose()
        pts = trimesh.sample.sample_surface(_cube_mesh(), 3000, seed=0)[0]
        img = _blank()
        out = draw_pose_contours(img, R, t, K, torch.from_numpy(np.asarray(pts))[None], colors=GREEN, width=1)
        drawn = _drawn(img, out)
        _, boundary = self._hull_boundary()
        assert self._distance_to(boundary)[drawn].max() <= 3.0
        assert (self._distance_to(drawn.astype(np.uint8))[boundary > 0] <= 3.0).mean() >= 0.9

    def test_mesh_forms_are_equivalent(self):
        R, t = _pose()
        mesh = _cube_mesh()
        a = draw_pose_contours(_blank(), R, t, K, [mesh])
        b = draw_pose_contours(_blank(), R, t, K, [(torch.from_numpy(mesh.vertices), torch.from_numpy(mesh.faces))])
        assert torch.equal(a, b)

    def test_mesh_hole_is_kept(self):
        # A torus seen along its axis: the hole stays unfilled and gets its own outline.
        torus = trimesh.creation.torus(major_radius=0.05, minor_radius=0.015)
        R = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
        img = _blank()
        out = _hwc(draw_pose_contours(img, R, t, K, [torus], colors=GREEN, fill=True, alpha=1.0, width=1))
        u0, v0 = int(round(K_NP[0, 2])), int(round(K_NP[1, 2]))
        assert tuple(out[v0, u0]) == (0, 0, 0)
        ring = int(round(0.05 * K_NP[0, 0] / 0.5))
        assert tuple(out[v0, u0 + ring]) == GREEN

    def test_behind_camera_draws_nothing(self):
        img = _blank()
        R, _ = _pose()
        t = torch.tensor([[0.0, 0.0, -0.6]], dtype=torch.float64)
        pts = torch.rand(1, 200, 3, dtype=torch.float64) * 0.1
        with _no_warnings():
            a = draw_pose_contours(img, R, t, K, [_cube_mesh()], fill=True)
            b = draw_pose_contours(img, R, t, K, pts, fill=True)
        assert not _drawn(img, a).any() and not _drawn(img, b).any()

    def test_straddling_camera_plane_does_not_crash(self):
        R = torch.eye(3, dtype=torch.float64)[None]
        t = torch.tensor([[0.0, 0.0, 0.005]], dtype=torch.float64)
        pts = torch.from_numpy(trimesh.sample.sample_surface(_cube_mesh(), 500, seed=0)[0])[None]
        with _no_warnings():
            draw_pose_contours(_blank(), R, t, K, [_cube_mesh()], fill=True)
            draw_pose_contours(_blank(), R, t, K, pts, fill=True)

    def test_bad_models(self):
        R, t = _pose()
        mesh = _cube_mesh()
        with pytest.raises(TypeError, match=r"models\[0\] faces must be of integer type"):
            draw_pose_contours(_blank(), R, t, K, [(mesh.vertices, mesh.faces.astype(np.float64))])
        with pytest.raises(ValueError, match=r"models\[0\] faces must index the 8 vertices"):
            draw_pose_contours(_blank(), R, t, K, [(mesh.vertices, mesh.faces + 5)])
        with pytest.raises(ValueError, match="models must have one entry per pose"):
            draw_pose_contours(_blank(), R, t, K, [mesh, mesh])
        with pytest.raises(TypeError, match=r"models\[0\] must be a mesh"):
            draw_pose_contours(_blank(), R, t, K, ["cube.obj"])
        with pytest.raises(ValueError, match="alpha"):
            draw_pose_contours(_blank(), R, t, K, [mesh], alpha=1.5)


class TestDrawPoses:
    @pytest.fixture
    def objects(self):
        pts = [trimesh.sample.sample_surface(_cube_mesh(), 800, seed=0)[0],
               trimesh.sample.sample_surface(_cube_mesh(HALF / 2), 800, seed=1)[0]]
        return ObjectSet.from_points(pts, names=["big", "small"], num_points=512)

    def _dicts(self):
        R, t = _pose()
        target = {"labels": torch.tensor([1]), "rotations": R.float(), "translations": t.float(),
                  "boxes": torch.tensor([[100.0, 80.0, 200.0, 160.0]])}
        R2, t2 = _pose(RVEC + 0.3, TVEC + [0.03, 0.02, 0.0])
        prediction = {"labels": torch.tensor([1, 2]), "scores": torch.tensor([0.9, 0.2]),
                      "rotations": torch.cat([R2, R2]).float(), "translations": torch.cat([t2, t2]).float(),
                      "boxes": torch.tensor([[110.0, 90.0, 210.0, 170.0]] * 2)}
        return prediction, target

    @pytest.mark.parametrize("kind", ["tensor", "numpy"])
    def test_prediction_and_target_colours(self, objects, kind):
        prediction, target = self._dicts()
        img = _blank(kind)
        out = draw_poses(img, prediction, objects, K, target=target)
        assert type(out) is type(img)
        assert _has_color(out, GREEN) and _has_color(out, MAGENTA)
        assert _has_color(out, RED) and _has_color(out, BLUE)  # the axes

    def test_each_part(self, objects):
        prediction, target = self._dicts()
        for show in (("box2d",), ("box",), ("axes",), ("contour",)):
            out = draw_poses(_blank(), prediction, objects, K, target=target, show=show)
            assert _drawn(_blank(), out).any(), show

    def test_numpy_dicts(self, objects):
        prediction, target = self._dicts()
        as_np = lambda d: {k: v.numpy() for k, v in d.items()}  # noqa: E731
        a = draw_poses(_blank(), prediction, objects, K, target=target)
        b = draw_poses(_blank(), as_np(prediction), objects, K.numpy(), target=as_np(target))
        assert torch.equal(a, b)
        # any integer labels draw (through numpy int64), uint8 ones too
        small = {**as_np(prediction), "labels": prediction["labels"].numpy().astype(np.uint8)}
        assert torch.equal(draw_poses(_blank(), small, objects, K.numpy(), target=as_np(target)), b)

    def test_score_threshold(self, objects):
        prediction, target = self._dicts()
        out = draw_poses(_blank(), prediction, objects, K, target=target, score_threshold=0.95, show=("box",))
        assert _has_color(out, GREEN) and not _has_color(out, MAGENTA)
        low = draw_poses(_blank(), prediction, objects, K, score_threshold=0.1, show=("box",))
        high = draw_poses(_blank(), prediction, objects, K, score_threshold=0.5, show=("box",))
        assert _drawn(high, low).any()  # the 0.2-score "small" is drawn only at the lower threshold

    def test_target_only_and_meshes(self, objects):
        _, target = self._dicts()
        by_list = draw_poses(_blank(), None, objects, K, target=target, meshes=[_cube_mesh(), None],
                             show=("contour",), width=1)
        by_name = draw_poses(_blank(), None, objects, K, target=target, meshes={"big": _cube_mesh()},
                             show=("contour",), width=1)
        assert torch.equal(by_list, by_name) and _has_color(by_list, GREEN)
        direct = draw_pose_contours(_blank(), target["rotations"], target["translations"], K, [_cube_mesh()],
                                    colors=GREEN, width=1)
        assert torch.equal(by_list, direct)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda_inputs(self, objects):
        prediction, target = self._dicts()
        cuda = lambda d: {k: v.cuda() for k, v in d.items()}  # noqa: E731
        out = draw_poses(_blank().cuda(), cuda(prediction), objects.cuda(), K.cuda(), target=cuda(target))
        assert out.is_cuda
        torch.testing.assert_close(out.cpu(), draw_poses(_blank(), prediction, objects, K, target=target))

    def test_bad_inputs(self, objects):
        prediction, target = self._dicts()
        with pytest.raises(ValueError, match=r"prediction must have the keys .* lacks \['scores'\]"):
            draw_poses(_blank(), {k: v for k, v in prediction.items() if k != "scores"}, objects, K)
        with pytest.raises(ValueError, match=r"target\['labels'\] must be in \[1, 2\]"):
            draw_poses(_blank(), None, objects, K, target=dict(target, labels=torch.tensor([3])))
        with pytest.raises(ValueError, match=r"prediction\['translations'\] must have one entry per label"):
            draw_poses(_blank(), dict(prediction, translations=prediction["translations"][:1]), objects, K)
        with pytest.raises(ValueError, match="show must hold only"):
            draw_poses(_blank(), prediction, objects, K, show=("mask",))
        with pytest.raises(ValueError, match="unknown keys"):
            draw_poses(_blank(), prediction, objects, K, meshes={"huge": _cube_mesh()})
        with pytest.raises(ValueError, match="meshes must have one entry per object"):
            draw_poses(_blank(), prediction, objects, K, meshes=[_cube_mesh()])
        with pytest.raises(TypeError, match="objects must be an ObjectSet"):
            draw_poses(_blank(), prediction, ["big"], K)
        with pytest.raises(ValueError, match="prediction_color"):
            draw_poses(_blank(), prediction, objects, K, prediction_color="no-such-colour")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_float_images_in_0_1_are_drawn_as_their_uint8_rounding(dtype):
    # as torchvision's draw_bounding_boxes, and what the datasets return: the same drawing as on
    # the uint8 image, given back in the input's dtype and range
    g = torch.Generator().manual_seed(0)
    image8 = torch.randint(0, 256, (3, H, W), dtype=torch.uint8, generator=g)
    drawn8 = draw_pose_boxes(image8, *_pose(), K, _corners())
    drawn = draw_pose_boxes(image8.to(dtype) / 255, *_pose(), K, _corners())
    assert drawn.dtype == dtype and float(drawn.min()) >= 0.0 and float(drawn.max()) <= 1.0
    assert torch.equal((drawn * 255).round().to(torch.uint8), drawn8)


class TestInputChecks:
    @pytest.mark.parametrize(
        "image, error, match",
        [
            (torch.zeros(3, H, W, dtype=torch.int32), TypeError, "image must be of dtype torch.uint8 or a float dtype"),
            (torch.zeros(H, W, 3, dtype=torch.uint8), ValueError, r"image tensor must have shape \(3, H, W\)"),
            (np.zeros((3, H, W), np.uint8), ValueError, r"image array must have shape \(H, W, 3\)"),
            (np.zeros((H, W, 3), np.float32), TypeError, "image must be of dtype uint8"),
            ([[0]], TypeError, "image must be a torch.Tensor or a numpy.ndarray"),
        ],
    )
    def test_image(self, image, error, match):
        with pytest.raises(error, match=match):
            draw_pose_boxes(image, *_pose(), K, _corners())

    def test_poses_and_intrinsics(self):
        R, t = _pose()
        c = _corners()
        cases = [
            ((R[0], t, K, c), ValueError, r"R_m2c must have shape \(N, 3, 3\)"),
            ((2 * R, t, K, c), ValueError, "R_m2c must be rotation matrices"),
            ((R.int(), t, K, c), TypeError, "R_m2c must be of floating-point type"),
            ((R, t[0], K, c), ValueError, r"t_m2c must have shape \(N, 3\)"),
            ((R, torch.cat([t, t]), K, c), ValueError, "R_m2c and t_m2c must have the same number"),
            ((R, t * float("nan"), K, c), ValueError, "t_m2c must be finite"),
            ((R, t, K[:2], c), ValueError, r"K must have shape \(\*, 3, 3\)"),
            ((R, t, K[None].repeat(2, 1, 1), c), ValueError, r"K must have shape \(3, 3\)"),
            ((R, t, K * torch.tensor([0.0, 1, 1])[:, None], c), ValueError, "K must have"),
            ((R, t, K, c[:, :4]), ValueError, r"corners must have shape \(N, 8, 3\)"),
            ((R, t, K, c.repeat(2, 1, 1)), ValueError, "corners must have one entry per pose"),
            ((R, t, K, "corners"), TypeError, "corners must be a torch.Tensor"),
        ]
        for args, error, match in cases:
            with pytest.raises(error, match=match):
                draw_pose_boxes(_blank(), *args)

    def test_style_arguments(self):
        R, t = _pose()
        with pytest.raises(ValueError, match="colors must have at least one colour per object"):
            draw_pose_boxes(_blank(), torch.cat([R, R]), torch.cat([t, t]), K, _corners().repeat(2, 1, 1),
                            colors=["red"])
        with pytest.raises(ValueError, match="colors must be a colour name"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), colors="no-such-colour")
        with pytest.raises(ValueError, match="RGB tuple"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), colors=(300, 0, 0))
        with pytest.raises(ValueError, match="width must be at least 1"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), width=0)
        with pytest.raises(TypeError, match="width must be an int"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), width=1.5)
        with pytest.raises(ValueError, match="labels must have one entry per pose"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), labels=["a", "b"])
        with pytest.raises(TypeError, match="labels must be a sequence of strings"):
            draw_pose_boxes(_blank(), R, t, K, _corners(), labels="a")


def test_docstring_examples():
    import doctest

    from torchvision_pose.visualization import draw

    result = doctest.testmod(draw, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.skipif(not YCBV.is_dir(), reason=f"real YCB-Video sample not found at {YCBV}")
class TestYCBVideo:
    def test_silhouettes_cover_segmentation(self):
        # The silhouette drawn from a mesh at the ground-truth pose must cover the object's
        # pixels in the dataset's label image (occluded parts make the silhouette larger).
        import scipy.io

        from torchvision_pose.objects import load_mesh

        classes = sorted(os.listdir(YCBV / "models"))
        meta = scipy.io.loadmat(YCBV / "0001" / "000001-meta.mat")
        ids = meta["cls_indexes"].ravel().astype(int)
        R = torch.from_numpy(np.ascontiguousarray(meta["poses"][:, :3, :].transpose(2, 0, 1)))
        t = torch.from_numpy(np.ascontiguousarray(meta["poses"][:, 3, :].T))
        Ky = torch.from_numpy(meta["intrinsic_matrix"].astype(np.float64))
        label = cv2.imread(str(YCBV / "0001" / "000001-label.png"), cv2.IMREAD_UNCHANGED)
        black = np.zeros((*label.shape, 3), np.uint8)
        for i, cls in enumerate(ids):
            mesh = load_mesh(YCBV / "models" / classes[cls - 1] / "textured_simple.obj")
            out = draw_pose_contours(black, R[i:i + 1], t[i:i + 1], Ky, [mesh], colors=(255, 255, 255),
                                     fill=True, alpha=1.0, width=1)
            drawn = out[..., 0] > 0
            gt = label == cls
            assert (drawn & gt).sum() / gt.sum() > 0.97, classes[cls - 1]
            assert (drawn & gt).sum() / (drawn | gt).sum() > 0.5, classes[cls - 1]
