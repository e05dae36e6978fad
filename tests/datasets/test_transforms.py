"""Pose-aware transforms: every geometric transform must move the image, the masks, the boxes and
the intrinsics with one and the same pixel map, so that a pixel keeps its ray."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from torchvision_pose.datasets import mask_to_box
from torchvision_pose.datasets import transforms as T

W, H = 64, 48
K = torch.tensor([[80.0, 0.0, 31.2], [0.0, 82.0, 23.9], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _project(K: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def _points(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([0.5, 0.4, 0.2], dtype=torch.float64)
    return X + torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64)


def _ramp_image():
    # Channels are linear in u and v, so any correct resampling reproduces them exactly where it
    # interpolates between valid pixels.
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return torch.stack([u / W, v / H, torch.full_like(u, 0.25)])


def _target(masks=True):
    mask = torch.zeros(2, H, W, dtype=torch.uint8)
    mask[0, 10:21, 12:31] = 1
    mask[1, 30:40, 40:50] = 1
    t = {
        "boxes": torch.tensor(np.stack([mask_to_box(m.numpy()) for m in mask]), dtype=torch.float64),
        "labels": torch.tensor([1, 2]),
        "rotations": torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone(),
        "translations": torch.tensor([[0.0, 0.0, 0.8], [0.1, 0.05, 0.9]], dtype=torch.float64),
        "intrinsics": K.clone(),
        "depth": torch.arange(H * W, dtype=torch.float64).reshape(H, W),
        "visib_fract": torch.tensor([1.0, 0.5]),
        "obj_ids": torch.tensor([3, 7]),
    }
    if masks:
        t["masks"] = mask
    return t


def _zoom_map(roi, size, context, keep_aspect):
    x1, y1, x2, y2 = roi
    cx, cy, rw, rh = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) * context, (y2 - y1) * context
    Ho, Wo = size
    if keep_aspect:
        rw, rh = max(rw, rh * Wo / Ho), max(rh, rw * Ho / Wo)
    ax, ay = Wo / rw, Ho / rh
    return ax, -ax * (cx - rw / 2) - 0.5, ay, -ay * (cy - rh / 2) - 0.5


# (transform, (a_x, b_x, a_y, b_y), output (H', W')): the map written out from its definition.
CASES = {
    "resize_half": (T.Resize((24, 32)), (0.5, -0.25, 0.5, -0.25), (24, 32)),
    "resize_up_anisotropic": (T.Resize((96, 160)), (2.5, 0.75, 2.0, 0.5), (96, 160)),
    "resize_scale": (T.Resize(scale=0.75), (0.75, -0.125, 0.75, -0.125), (36, 48)),
    "resize_scale_no_antialias": (T.Resize(scale=0.75, antialias=False), (0.75, -0.125, 0.75, -0.125), (36, 48)),
    "resize_short_side": (T.Resize(32), (42 / 64, 42 / 128 - 0.5, 32 / 48, 16 / 48 - 0.5), (32, 42)),
    "crop": (T.Crop(5, 7, 40, 30), (1.0, -5.0, 1.0, -7.0), (30, 40)),
    "crop_past_border": (T.Crop(-4, -3, 70, 52), (1.0, 4.0, 1.0, 3.0), (52, 70)),
    "pad": (T.Pad((3, 2, 1, 5)), (1.0, 3.0, 1.0, 2.0), (55, 68)),
    "zoom_fixed_roi": (T.Zoom((32, 32), roi=(10.3, 8.7, 30.1, 25.2), keep_aspect=False),
                       _zoom_map((10.3, 8.7, 30.1, 25.2), (32, 32), 1.0, False), (32, 32)),
    "zoom_on_instance": (T.Zoom((40, 30), instance=0, context=1.5),
                         _zoom_map((11.5, 9.5, 30.5, 20.5), (40, 30), 1.5, True), (40, 30)),
}


@pytest.mark.parametrize("name", list(CASES))
class TestGeometric:
    def test_projection_follows_pixel_map(self, name):
        transform, (ax, bx, ay, by), _ = CASES[name]
        _, out = transform(_ramp_image(), _target())
        X = _points()
        before, after = _project(K, X), _project(out["intrinsics"], X)
        expected = before * torch.tensor([ax, ay], dtype=torch.float64) + torch.tensor([bx, by], dtype=torch.float64)
        torch.testing.assert_close(after, expected, rtol=0, atol=1e-9)

    def test_ray_of_a_pixel_is_unchanged(self, name):
        transform, (ax, bx, ay, by), _ = CASES[name]
        _, out = transform(_ramp_image(), _target())
        q_out = torch.tensor([[0.0, 0.0, 1.0], [13.0, 7.0, 1.0], [21.5, 17.25, 1.0]], dtype=torch.float64)
        q_in = q_out.clone()
        q_in[:, 0] = (q_out[:, 0] - bx) / ax
        q_in[:, 1] = (q_out[:, 1] - by) / ay
        rays_out = torch.linalg.solve(out["intrinsics"], q_out.T).T
        rays_in = torch.linalg.solve(K, q_in.T).T
        torch.testing.assert_close(rays_out, rays_in, rtol=0, atol=1e-12)

    def test_image_resampled_with_the_same_map(self, name):
        transform, (ax, bx, ay, by), (Ho, Wo) = CASES[name]
        image, _ = transform(_ramp_image(), _target())
        assert image.shape == (3, Ho, Wo) and image.dtype == torch.float64
        v, u = torch.meshgrid(torch.arange(Ho, dtype=torch.float64), torch.arange(Wo, dtype=torch.float64),
                              indexing="ij")
        us, vs = (u - bx) / ax, (v - by) / ay
        # Where the filter support stays inside the image, a linear ramp is reproduced exactly.
        margin = 1.0 + max(1.0, 1 / ax, 1 / ay)
        inner = (us >= margin) & (us <= W - 1 - margin) & (vs >= margin) & (vs <= H - 1 - margin)
        assert inner.sum() > 50
        # Antialiasing at a non-integer factor uses a discretised triangle filter whose taps are
        # not exactly centred, which moves content by up to ~0.02 px; everything else is exact.
        aa = isinstance(transform, T.Resize) and transform.antialias and (ax < 1 or ay < 1)
        tol_px = 0.05 if aa and (1 / ax) % 1 else 1e-9
        torch.testing.assert_close(image[0][inner] * W, us[inner], rtol=0, atol=tol_px)
        torch.testing.assert_close(image[1][inner] * H, vs[inner], rtol=0, atol=tol_px)

    def test_boxes_masks_depth_consistent(self, name):
        transform, (ax, bx, ay, by), (Ho, Wo) = CASES[name]
        src = _target()
        _, out = transform(_ramp_image(), src)
        assert out["masks"].shape[1:] == (Ho, Wo) and out["masks"].dtype == torch.uint8
        assert out["depth"].shape == (Ho, Wo)
        # Depth is sampled, never blended: every value is an input value or 0 (outside).
        assert set(out["depth"].unique().tolist()) <= set(src["depth"].unique().tolist()) | {0.0}
        for box, mask, box_in in zip(out["boxes"], out["masks"], src["boxes"]):
            expected = torch.stack([ax * box_in[0] + bx, ay * box_in[1] + by, ax * box_in[2] + bx, ay * box_in[3] + by])
            clipped = expected.clone()
            clipped[0::2] = clipped[0::2].clamp(-0.5, Wo - 0.5)
            clipped[1::2] = clipped[1::2].clamp(-0.5, Ho - 0.5)
            torch.testing.assert_close(box, clipped if name.startswith(("crop", "zoom")) else expected)
            from_mask = torch.from_numpy(mask_to_box(mask.numpy()))
            # The mask's pixel extent equals the box up to nearest-pixel rounding at the output scale.
            tol = 0.0 if (ax, ay) in ((1.0, 1.0),) else 1.0
            assert (from_mask - box).abs().max() <= tol + 1e-9, (from_mask, box)
        n = len(out["labels"])
        torch.testing.assert_close(out["rotations"], src["rotations"][:n])
        torch.testing.assert_close(out["translations"], src["translations"][:n])

    def test_intrinsics_dtype_preserved(self, name):
        transform = CASES[name][0]
        target = _target()
        target["intrinsics"] = K.float()
        _, out = transform(torch.rand(3, H, W), target)
        assert out["intrinsics"].dtype == torch.float32 and out["boxes"].dtype == torch.float64


class TestResize:
    def test_convention_pixel_centres_not_corners(self):
        # Resizing by 2 maps pixel centre u to 2(u + 0.5) - 0.5 = 2u + 0.5, so cx' = 2 cx + 0.5;
        # the corner-aligned map (cx' = 2 cx) would shift every ray by half a pixel.
        _, out = T.Resize((2 * H, 2 * W))(torch.rand(3, H, W), {"intrinsics": K.clone()})
        assert out["intrinsics"][0, 2].item() == pytest.approx(2 * 31.2 + 0.5)
        assert out["intrinsics"][0, 2].item() != pytest.approx(2 * 31.2)
        assert out["intrinsics"][0, 0].item() == pytest.approx(160.0)

    def test_integer_upscale_maps_masks_exactly(self):
        target = _target()
        _, out = T.Resize((2 * H, 2 * W))(torch.rand(3, H, W), target)
        for box, mask in zip(out["boxes"], out["masks"]):
            assert box.tolist() == mask_to_box(mask.numpy()).tolist()

    @pytest.mark.parametrize("size, max_size, shape", [
        (40, 50, (48, 64)), (32, None, (48, 64)), (32, None, (64, 48)), (100, None, (333, 500)), (20, 30, (17, 101)),
    ])
    def test_output_size_is_torchvisions(self, size, max_size, shape):
        from torchvision.transforms import v2

        expected = v2.Resize(size, max_size=max_size)(torch.zeros(1, *shape)).shape[-2:]
        assert T.Resize(size, max_size=max_size).output_size(*shape) == tuple(expected)

    def test_max_size_is_refused_where_torchvision_refuses_it(self):
        with pytest.raises(ValueError, match=r"max_size must be an int larger than size=40, instead got 40"):
            T.Resize(40, max_size=40)
        with pytest.raises(ValueError, match=r"max_size applies to an int size \(the shorter side\)"):
            T.Resize((40, 50), max_size=60)
        with pytest.raises(ValueError, match=r"max_size applies to an int size .*with scale=0.5"):
            T.Resize(scale=0.5, max_size=60)

    def test_no_instances_and_bool_masks(self):
        # an image without objects is a valid sample: its (0, H, W) mask stack is resized too
        # (interpolate refuses empty stacks), as is a crop that dropped every instance
        target = {k: (v[:0] if k in ("boxes", "labels", "rotations", "translations", "visib_fract", "obj_ids",
                                     "masks") else v) for k, v in _target().items()}
        _, out = T.Resize((2 * H, 2 * W))(torch.rand(3, H, W), target)
        assert out["masks"].shape == (0, 2 * H, 2 * W) and out["masks"].dtype == torch.uint8
        assert out["boxes"].shape == (0, 4) and out["depth"].shape == (2 * H, 2 * W)
        _, out = T.Compose([T.Crop(0, 0, 8, 8), T.Resize((16, 16))])(torch.rand(3, H, W), _target())
        assert out["masks"].shape == (0, 16, 16) and out["labels"].numel() == 0
        # bool masks (which Crop and Zoom take) come back bool, on the same pixels as uint8 ones
        as_bool = {**_target(), "masks": _target()["masks"].bool()}
        _, a = T.Resize((2 * H, 2 * W))(torch.rand(3, H, W), as_bool)
        _, b = T.Resize((2 * H, 2 * W))(torch.rand(3, H, W), _target())
        assert a["masks"].dtype == torch.bool and torch.equal(a["masks"], b["masks"].bool())

    def test_a_mask_shrunk_away_keeps_its_instance(self):
        # A one-pixel mask at an even row and column, shrunk by 2: nearest-exact samples the pixel
        # centres 2i + 1 (odd) only.
        target = _target()
        target["masks"][1].zero_()
        target["masks"][1, 30, 40] = 1
        target["boxes"][1] = torch.tensor([39.5, 29.5, 40.5, 30.5], dtype=torch.float64)
        _, out = T.Resize(scale=0.5)(torch.rand(3, H, W), target)
        assert out["labels"].tolist() == [1, 2] and not out["masks"][1].any()
        assert out["boxes"][1].tolist() == [19.5, 14.5, 20.0, 15.0]

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="exactly one of size and scale"):
            T.Resize((10, 10), scale=2.0)
        with pytest.raises(ValueError, match=r"scale must be a finite number > 0, instead got -1.0"):
            T.Resize(scale=-1.0)
        with pytest.raises(TypeError, match="image must be a torch.Tensor"):
            T.Resize(scale=2.0)(np.zeros((3, 4, 4)), {})


class TestTargetChecks:
    @pytest.mark.parametrize("transform", [T.Resize(scale=0.5), T.Crop(0, 0, 20, 20), T.Pad(2), T.Zoom(16),
                                           T.HorizontalFlip(p=1.0, reflections={1: -torch.eye(3), 2: -torch.eye(3)})])
    @pytest.mark.parametrize("field, value, message", [
        ("masks", lambda t: t["masks"][:, :, :-1],
         r"target\['masks'\] must have shape \(N, 48, 64\) to match the image, instead got \(2, 48, 63\)"),
        ("depth", lambda t: t["depth"][:-1], r"target\['depth'\] must have shape \(48, 64\) to match the image"),
        ("labels", lambda t: t["labels"][:1], r"one entry per instance, instead got boxes 2, labels 1"),
        ("boxes", lambda t: t["boxes"][:, :3], r"target\['boxes'\] must be an \(N, 4\) tensor, instead got \(2, 3\)"),
        ("intrinsics", lambda t: t["intrinsics"][:2], r"target\['intrinsics'\] must be a \(3, 3\) tensor"),
    ])
    def test_fields_that_do_not_fit_the_image_are_refused(self, transform, field, value, message):
        # resampled or cut as they are, they would stop matching the image silently
        target = _target()
        target[field] = value(target)
        with pytest.raises(ValueError, match=message):
            transform(_ramp_image(), target)

    def test_a_crop_window_wholly_outside_the_image_is_zero(self):
        image, out = T.Crop(200, 100, 16, 12)(_ramp_image(), _target())
        assert image.shape == (3, 12, 16) and not image.any() and out["labels"].numel() == 0
        assert out["depth"].shape == (12, 16) and not out["depth"].any()

    @pytest.mark.parametrize("box", [[5.0, 5.0, 5.0, 9.0], [float("nan"), 1.0, 4.0, 4.0]])
    def test_zoom_on_an_empty_or_nan_box_is_refused(self, box):
        target = _target()
        target["boxes"][0] = torch.tensor(box, dtype=torch.float64)
        with pytest.raises(ValueError, match=r"Zoom: the box of instance 0, .* must be finite with x2 > x1"):
            T.Zoom(16, instance=0)(_ramp_image(), target)


class TestCrops:
    def test_random_crop_is_an_exact_window(self):
        torch.manual_seed(3)
        image, target = _ramp_image(), _target()
        out_img, out = T.RandomCrop((30, 40))(image, target)
        left = int(round(float(K[0, 2] - out["intrinsics"][0, 2])))
        top = int(round(float(K[1, 2] - out["intrinsics"][1, 2])))
        assert out["intrinsics"][0, 2].item() == pytest.approx(K[0, 2].item() - left, abs=1e-12)
        assert torch.equal(out_img, image[:, top:top + 30, left:left + 40])
        assert torch.equal(out["depth"], target["depth"][top:top + 30, left:left + 40])

    def test_random_crop_too_large(self):
        with pytest.raises(ValueError, match=r"larger than the image \(48, 64\); pass pad_if_needed=True"):
            T.RandomCrop((50, 50))(torch.rand(3, H, W), _target())
        out_img, _ = T.RandomCrop((50, 70), pad_if_needed=True)(torch.rand(3, H, W), _target())
        assert out_img.shape == (3, 50, 70)

    def test_a_cut_visible_box_becomes_the_box_of_what_is_left(self):
        # An L-shaped instance (a column on the left, a row along the bottom): cutting the column
        # away leaves the row, whose box is far smaller than the clamped box. A box that is not its
        # mask's box (an amodal one, as YCB-Video's box="file") is only clamped.
        mask = torch.zeros(2, H, W, dtype=torch.uint8)
        mask[0, 0:40, 0:8] = 1
        mask[0, 32:40, 0:50] = 1
        mask[1] = mask[0]
        boxes = torch.tensor(np.stack([mask_to_box(mask[0].numpy()), [-0.5, -0.5, 55.5, 45.5]]), dtype=torch.float64)
        target = {"boxes": boxes, "labels": torch.tensor([1, 2]), "masks": mask, "intrinsics": K.clone()}
        for cut in (T.Crop(16, 0, 48, 48), T.Zoom((48, 48), roi=(15.5, -0.5, 63.5, 47.5), context=1.0)):
            _, out = cut(torch.rand(3, H, W), {k: v.clone() for k, v in target.items()})
            visible = mask_to_box(out["masks"][0].numpy())
            assert out["boxes"][0].tolist() == pytest.approx(visible.tolist()), cut
            assert out["boxes"][0, 1].item() == pytest.approx(31.5)  # the row's top, not the column's
            assert out["boxes"][1].tolist() == pytest.approx([-0.5, -0.5, 39.5, 45.5]), cut  # clamped only

    def test_crop_drops_and_clips_instances(self):
        # Keeps instance 0 partly (clipped), loses instance 1 (entirely outside).
        _, out = T.Crop(20, 0, 20, 25)(torch.rand(3, H, W), _target())
        assert out["labels"].tolist() == [1] and out["obj_ids"].tolist() == [3]
        assert out["masks"].shape == (1, 25, 20)
        assert out["boxes"].tolist() == [[-0.5, 9.5, 10.5, 20.5]]
        assert out["rotations"].shape == (1, 3, 3) and out["translations"].shape == (1, 3)
        # 11 of the mask's 19 columns are left: the object is that much less visible.
        assert out["visib_fract"].tolist() == pytest.approx([11 / 19])

    def test_cuts_scale_visib_fract_by_the_share_of_the_mask_kept(self):
        # Instance 1 (visib_fract 0.5, a 10x10 mask at rows 30:40, cols 40:50) cut at column 45:
        # half of it is left. A zoom by 2 on the same window counts 4 output pixels per input pixel.
        crop = T.Crop(0, 0, 45, H)
        zoom = T.Zoom((2 * H, 90), roi=(-0.5, -0.5, 44.5, H - 0.5), context=1.0)
        for cut in (crop, zoom):
            _, out = cut(torch.rand(3, H, W), _target())
            assert out["visib_fract"].dtype == torch.float32
            assert out["visib_fract"].tolist() == pytest.approx([1.0, 0.25]), cut
        # Nothing cut off: unchanged; without masks there is nothing to measure: unchanged.
        _, out = T.Crop(0, 0, W, H)(torch.rand(3, H, W), _target())
        assert out["visib_fract"].tolist() == [1.0, 0.5]
        _, out = crop(torch.rand(3, H, W), _target(masks=False))
        assert out["visib_fract"].tolist() == [1.0, 0.5]
        # A resize and a pad cut nothing.
        for transform in (T.Resize(scale=0.5), T.Pad(3)):
            _, out = transform(torch.rand(3, H, W), _target())
            assert out["visib_fract"].tolist() == [1.0, 0.5], transform

    def test_crop_drops_instance_whose_mask_vanishes(self):
        target = _target()
        target["boxes"][1] = torch.tensor([5.5, 5.5, 9.5, 9.5], dtype=torch.float64)  # box inside, mask not
        _, out = T.Crop(0, 0, 32, 24)(torch.rand(3, H, W), target)
        assert out["labels"].tolist() == [1]

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="width must be a positive int"):
            T.Crop(0, 0, 0, 10)
        with pytest.raises(TypeError, match="left must be an int"):
            T.Crop(0.5, 0, 10, 10)
        with pytest.raises(ValueError, match="padding must be"):
            T.Pad((1, 2, -3, 0))
        with pytest.raises(ValueError, match="roi must be"):
            T.Zoom(32, roi=(10, 10, 5, 20))

    @pytest.mark.parametrize("make, match", [
        (lambda: T.RandomCrop(True), r"size must be a positive int or a \(height, width\) pair, instead got True"),
        (lambda: T.RandomCrop((True, 4)), r"size must be a positive int .*instead got \(True, 4\)"),
        (lambda: T.RandomCrop(2.5), r"size must be a positive int .*instead got 2.5"),
        (lambda: T.Resize(True), r"size must be a positive int .*instead got True"),
        (lambda: T.Resize(scale=math.inf), r"scale must be a finite number > 0, instead got inf"),
        (lambda: T.Crop(True, 0, 4, 4), r"left must be an int \(a pixel index\), instead got True"),
        (lambda: T.Pad(True), r"padding must be an int or \(left, top, right, bottom\) of ints >= 0, instead got True"),
        (lambda: T.Pad(2.0), r"padding must be .*instead got 2.0"),
        (lambda: T.Zoom(16, context=math.inf), r"context must be a finite number > 0, instead got inf"),
        (lambda: T.Zoom(16, context=math.nan), r"context must be a finite number > 0, instead got nan"),
        (lambda: T.Zoom(16, context=True), r"context must be a finite number > 0, instead got True"),
    ])
    def test_bools_and_non_finite_numbers_are_refused(self, make, match):
        # bool is an int subclass: Crop(True, ...) used to cut at pixel 1, Zoom(context=inf) at nan.
        with pytest.raises((TypeError, ValueError), match=match):
            make()

    def test_numpy_integers_are_ints(self):
        # Sizes computed with numpy (an image's shape // 2) are taken and stored as Python ints.
        assert T.RandomCrop(np.int64(8)).size == (8, 8) and type(T.RandomCrop(np.int64(8)).size[0]) is int
        assert T.Zoom((np.int32(8), 6)).size == (8, 6)
        assert T.Pad(np.int64(2)).padding == (2, 2, 2, 2)
        crop = T.Crop(np.int64(1), 0, np.int64(4), 4)
        image, out = crop(torch.rand(3, H, W), _target())
        assert image.shape == (3, 4, 4) and type(crop.left) is int
        assert T.Resize(np.int64(24)).output_size(H, W) == (24, 32)


class TestZoom:
    def test_zoom_maps_roi_to_output_edges(self):
        roi = (10.3, 8.7, 30.1, 25.2)
        _, out = T.Zoom((20, 40), roi=roi, keep_aspect=False)(torch.rand(3, H, W), {"intrinsics": K.clone(),
                                                                                    "boxes": torch.tensor([roi])})
        torch.testing.assert_close(out["boxes"], torch.tensor([[-0.5, -0.5, 39.5, 19.5]]))

    def test_keep_aspect_is_isotropic(self):
        _, out = T.Zoom(32, instance=1, context=1.2)(torch.rand(3, H, W), _target())
        Kz = out["intrinsics"]
        assert (Kz[0, 0] / K[0, 0]).item() == pytest.approx((Kz[1, 1] / K[1, 1]).item())

    def test_no_instance_zooms_whole_image(self):
        target = {"intrinsics": K.clone(), "boxes": torch.zeros(0, 4, dtype=torch.float64)}
        _, out = T.Zoom((24, 32))(torch.rand(3, H, W), target)
        torch.testing.assert_close(out["intrinsics"], T.affine_intrinsics(K, 0.5, -0.25, 0.5, -0.25))

    def test_zoom_on_real_frame_keeps_points_on_mask(self, ycbv_sample):
        from torchvision_pose.datasets import YCBVideoDataset, ycbv_objects

        objs = ycbv_objects(os.path.join(ycbv_sample, "models"), num_points=500)
        ds = YCBVideoDataset(ycbv_sample, ["0000/000001"], objects=objs, load_masks=True,
                             transforms=T.Zoom((128, 128), instance=0, context=1.1))
        _, target = ds[0]
        Kz = target["intrinsics"].double()
        R, t = target["rotations"][0].double(), target["translations"][0].double()
        uv = _project(Kz, objs.points[target["labels"][0] - 1].double() @ R.T + t).round().long()
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 128) & (uv[:, 1] >= 0) & (uv[:, 1] < 128)
        assert inside.float().mean() > 0.95
        on_mask = target["masks"][0][uv[inside, 1], uv[inside, 0]].float().mean()
        assert on_mask > 0.9  # 009_gelatin_box is fully visible in this frame


class TestHorizontalFlip:
    def test_refused_without_mirror_symmetries(self):
        with pytest.raises(ValueError, match="mirror image of each object, which is not a rigid pose"):
            T.HorizontalFlip()

    def test_refused_for_labels_without_symmetry(self):
        flip = T.HorizontalFlip(p=1.0, reflections={1: torch.diag(torch.tensor([1.0, -1.0, 1.0]))})
        with pytest.raises(ValueError, match=r"no mirror symmetry for labels \[2\]"):
            flip(torch.rand(3, H, W), _target())

    def test_reflection_must_be_a_mirror(self):
        with pytest.raises(ValueError, match="determinant -1"):
            T.HorizontalFlip(reflections={1: torch.eye(3)})

    def test_mirror_symmetric_object_gets_a_rigid_pose(self):
        M = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))  # the model's y = 0 plane
        flip = T.HorizontalFlip(p=1.0, reflections={1: M, 2: M})
        target = _target()
        target["rotations"] = torch.tensor([[[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]]] * 2,
                                           dtype=torch.float64)
        image = _ramp_image()
        out_img, out = flip(image, target)
        assert torch.equal(out_img, image.flip(-1)) and torch.equal(out["masks"], target["masks"].flip(-1))
        R2 = out["rotations"][0]
        torch.testing.assert_close(R2.T @ R2, torch.eye(3, dtype=torch.float64))
        assert torch.linalg.det(R2).item() == pytest.approx(1.0)
        Y = _points(50) - torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64)
        flipped = _project(out["intrinsics"], Y @ R2.T + out["translations"][0])
        original = _project(K, (Y @ M.T) @ target["rotations"][0].T + target["translations"][0])
        torch.testing.assert_close(flipped[:, 0], W - 1 - original[:, 0], rtol=0, atol=1e-9)
        torch.testing.assert_close(flipped[:, 1], original[:, 1], rtol=0, atol=1e-9)
        for box, mask in zip(out["boxes"], out["masks"]):
            assert box.tolist() == mask_to_box(mask.numpy()).tolist()


class TestPhotometric:
    @pytest.mark.parametrize("transform", [T.ColorJitter(0.3, 0.3, 0.3, 0.05), T.GaussianBlur(5, (0.5, 1.5)),
                                           T.GaussianNoise((0.01, 0.05))])
    def test_image_only(self, transform):
        torch.manual_seed(0)
        image, target = torch.rand(3, H, W), _target()
        out_img, out = transform(image, target)
        assert out is target and out_img.shape == image.shape
        assert 0.0 <= out_img.min() and out_img.max() <= 1.0 and not torch.equal(out_img, image)

    def test_random_background(self):
        torch.manual_seed(0)
        image, target = torch.rand(3, H, W), _target()
        fg = target["masks"].bool().any(0)
        out_img, out = T.RandomBackground()(image, target)
        assert torch.equal(out_img[:, fg], image[:, fg]) and (out_img[:, ~fg] != image[:, ~fg]).float().mean() > 0.99
        assert out.keys() == target.keys() and all(out[k] is target[k] for k in target if k != "depth")
        bg = torch.full((3, 10, 10), 0.25)
        out_img, _ = T.RandomBackground([bg])(image, target)
        torch.testing.assert_close(out_img[:, ~fg], torch.full_like(out_img[:, ~fg], 0.25))

    def test_random_background_zeroes_background_depth(self):
        image, target = torch.rand(3, H, W), _target()
        depth_in = target["depth"].clone()
        fg = target["masks"].bool().any(0)
        # Both regions start with measurements, so "unchanged" and "zeroed" are distinguishable.
        assert (depth_in[fg] != 0).all() and (depth_in[~fg] != 0).sum() > 0.9 * (~fg).sum()
        _, out = T.RandomBackground([torch.full((3, 4, 4), 0.5)])(image, target)
        assert out["depth"].shape == (H, W) and out["depth"].dtype == depth_in.dtype
        assert torch.equal(out["depth"][fg], depth_in[fg])
        assert torch.equal(out["depth"][~fg], torch.zeros_like(depth_in[~fg]))
        assert torch.equal(target["depth"], depth_in)  # the caller's target is not modified

    def test_random_background_depth_without_instances(self):
        target = {"masks": torch.zeros(0, H, W, dtype=torch.uint8), "depth": torch.full((H, W), 0.8)}
        out_img, out = T.RandomBackground([torch.full((3, 4, 4), 0.5)])(torch.rand(3, H, W), target)
        assert torch.equal(out["depth"], torch.zeros(H, W))
        torch.testing.assert_close(out_img, torch.full((3, H, W), 0.5))

    def test_random_background_without_depth(self):
        image, target = torch.rand(3, H, W), _target()
        del target["depth"]
        fg = target["masks"].bool().any(0)
        out_img, out = T.RandomBackground([torch.full((3, 4, 4), 0.25)])(image, target)
        assert out is target and "depth" not in out
        assert torch.equal(out_img[:, fg], image[:, fg])
        torch.testing.assert_close(out_img[:, ~fg], torch.full_like(out_img[:, ~fg], 0.25))

    def test_random_background_not_applied_keeps_depth(self):
        image, target = torch.rand(3, H, W), _target()
        out_img, out = T.RandomBackground(p=0.0)(image, target)
        assert out_img is image and out is target

    def test_random_background_depth_must_match_image(self):
        target = _target()
        target["depth"] = torch.ones(H, W + 1)
        match = rf"target\['depth'\] must be \({H}, {W}\) to match the image, instead got \({H}, {W + 1}\)"
        with pytest.raises(ValueError, match=match):
            T.RandomBackground()(torch.rand(3, H, W), target)
        target["depth"] = np.ones((H, W))
        with pytest.raises(TypeError, match=r"target\['depth'\] must be a torch.Tensor, instead got ndarray"):
            T.RandomBackground()(torch.rand(3, H, W), target)

    def test_random_background_needs_masks(self):
        with pytest.raises(ValueError, match=r"needs target\['masks'\] \(build the dataset with load_masks=True\)"):
            T.RandomBackground()(torch.rand(3, H, W), _target(masks=False))


class TestCompose:
    def test_maps_compose(self):
        t = T.Compose([T.Resize(scale=2.0), T.Crop(8, 4, 64, 48), T.RandomApply(T.GaussianNoise(0.0), p=1.0)])
        _, out = t(torch.rand(3, H, W), {"intrinsics": K.clone()})
        X = _points()
        expected = (_project(K, X) * 2 + 0.5) - torch.tensor([8.0, 4.0], dtype=torch.float64)
        torch.testing.assert_close(_project(out["intrinsics"], X), expected, rtol=0, atol=1e-9)
        assert "Resize(scale=2.0)" in repr(t)

    def test_rejects_non_callables(self):
        with pytest.raises(TypeError, match=r"transforms\[1\] must be callable"):
            T.Compose([T.Resize(scale=2.0), 3])
