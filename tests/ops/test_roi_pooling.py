"""Tests of torchvision_pose/ops/roi_pooling.py: AllLevelsRoIAlign."""

import warnings

import pytest
import torch
from torch.autograd import gradcheck
from torchvision.ops import MultiScaleRoIAlign

from torchvision_pose.ops import AllLevelsRoIAlign

# Levels of a 64x96 (height x width) image: strides 4, 8, 16 as an FPN's "0", "1", "2".
IMAGE = (64, 96)
STRIDES = {"0": 4, "1": 8, "2": 16}


def linear_levels(coeffs, batch=1, channels=2, dtype=torch.float64):
    """Each level ``l`` holds ``a u + b v + c`` of the image coordinates ``(u, v)`` of its cells
    (cell ``(i, j)`` of a stride-``s`` level sits at ``u = j s``, ``v = i s`` with aligned=False's
    scaling); ``coeffs[name][n]`` is ``(a, b, c)`` of image ``n``, the same for every channel up to
    a channel offset."""
    levels = {}
    for name, stride in STRIDES.items():
        h, w = IMAGE[0] // stride, IMAGE[1] // stride
        v = torch.arange(h, dtype=dtype)[:, None] * stride
        u = torch.arange(w, dtype=dtype)[None, :] * stride
        maps = []
        for n in range(batch):
            a, b, c = coeffs[name][n]
            maps.append(torch.stack([a * u + b * v + c + 10.0 * k for k in range(channels)]))
        levels[name] = torch.stack(maps)
    return levels


def bin_centres(box, size):
    """Closed form of RoIAlign (aligned=False) on a linear map: the map's value at each bin's centre,
    in image coordinates ``x1 + (j + 1/2) w / S``."""
    x1, y1, x2, y2 = box
    u = x1 + (torch.arange(size, dtype=torch.float64) + 0.5) * (x2 - x1) / size
    v = y1 + (torch.arange(size, dtype=torch.float64) + 0.5) * (y2 - y1) / size
    return u[None, :], v[:, None]


class TestAllLevelsRoIAlign:
    def test_smoke(self):
        pool = AllLevelsRoIAlign(["0", "1"], 7, 2)
        x = {"0": torch.rand(2, 8, 16, 24), "1": torch.rand(2, 8, 8, 12)}
        out = pool(x, [torch.tensor([[4.0, 4.0, 40.0, 30.0]]), torch.tensor([[0.0, 0.0, 20.0, 20.0]] * 3)],
                   [IMAGE, IMAGE])
        assert out.shape == (4, 8, 7, 7) and out.dtype == torch.float32
        assert pool.output_size == (7, 7) and pool.featmap_names == ["0", "1"]

    @pytest.mark.parametrize("fusion", ["max", "mean"])
    def test_closed_form_on_linear_levels(self, fusion):
        # Bilinear sampling of a linear map is exact and the samples' mean is the value at the bin
        # centre, so each level's pooled map is known in closed form; the fusion is then the max
        # (or mean) of those, per position. Two images with different maps check the batch index.
        # (Boxes at least 16 px, the coarsest stride: aligned=False widens a RoI to one cell.)
        coeffs = {"0": [(0.5, -0.2, 1.0), (-0.3, 0.1, 4.0)], "1": [(-0.4, 0.3, 8.0), (0.2, 0.2, -1.0)],
                  "2": [(0.1, 0.6, -3.0), (0.0, -0.5, 20.0)]}
        levels = linear_levels(coeffs, batch=2)
        boxes = [torch.tensor([[20.0, 10.0, 60.0, 40.0], [36.0, 18.0, 52.0, 38.0]], dtype=torch.float64),
                 torch.tensor([[24.0, 20.0, 56.0, 36.0]], dtype=torch.float64)]
        size = 5
        out = AllLevelsRoIAlign(list(STRIDES), size, 2, fusion=fusion)(levels, boxes, [IMAGE, IMAGE])
        k = 0
        for n, image_boxes in enumerate(boxes):
            for box in image_boxes.tolist():
                u, v = bin_centres(box, size)
                per_level = torch.stack([a * u + b * v + c for a, b, c in (coeffs[name][n] for name in STRIDES)])
                expected = per_level.amax(0) if fusion == "max" else per_level.mean(0)
                for ch in range(2):
                    torch.testing.assert_close(out[k, ch], expected + 10.0 * ch, rtol=0, atol=1e-9)
                k += 1

    @pytest.mark.parametrize("shapes", [[(30, 45), (64, 96)], [(64, 192)], [(60, 90), (32, 190)]],
                             ids=["largest_second", "wide", "tallest_first"])
    def test_one_level_is_torchvisions_multiscale_roi_align(self, shapes):
        # A drop-in: on one level there is nothing to fuse, so it is MultiScaleRoIAlign exactly,
        # with the scale taken from the largest image's height whichever image that is (a wide
        # image: from the height, not the width).
        torch.manual_seed(0)
        h, w = max(s[0] for s in shapes), max(s[1] for s in shapes)
        x = {"0": torch.rand(len(shapes), 4, (h + 3) // 4, (w + 3) // 4)}
        all_boxes = [torch.tensor([[4.0, 4.0, 40.0, 30.0], [10.0, 12.0, 90.0, 60.0]]),
                     torch.tensor([[0.0, 0.0, 8.0, 6.0]])]
        boxes = all_boxes[:len(shapes)]
        expected = MultiScaleRoIAlign(["0"], 7, 2)(x, boxes, shapes)
        torch.testing.assert_close(AllLevelsRoIAlign(["0"], 7, 2)(x, boxes, shapes), expected, rtol=0, atol=0)

    def test_boxes_keep_their_dtype_under_autocast(self):
        # bfloat16 features, float32 boxes: roi_align's autocast computes in float32 with the exact
        # boxes, as for MultiScaleRoIAlign (a cast of the boxes to bfloat16 would move x = 257.3 to 258).
        torch.manual_seed(3)
        x = {"0": torch.rand(1, 4, 80, 120).to(torch.bfloat16)}
        boxes = [torch.tensor([[257.3, 101.7, 301.9, 180.2]])]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = AllLevelsRoIAlign(["0"], 7, 2)(x, boxes, [(320, 480)])
            expected = MultiScaleRoIAlign(["0"], 7, 2)(x, boxes, [(320, 480)])
        torch.testing.assert_close(got, expected, rtol=0, atol=0)

    def test_scripted_matches_eager(self):
        torch.manual_seed(4)
        pool = AllLevelsRoIAlign(list(STRIDES), 5, 2, fusion="mean")
        x = {name: torch.rand(2, 3, IMAGE[0] // s, IMAGE[1] // s) for name, s in STRIDES.items()}
        boxes = [torch.tensor([[4.0, 4.0, 40.0, 30.0]]), torch.tensor([[10.0, 12.0, 90.0, 60.0], [0.0, 0.0, 9.0, 9.0]])]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # torch.jit.script's deprecation notice
            scripted = torch.jit.script(pool)
        torch.testing.assert_close(scripted(x, boxes, [IMAGE, IMAGE]), pool(x, boxes, [IMAGE, IMAGE]))
        # levels that x lacks are skipped, as MultiScaleRoIAlign skips them: the mean is over the others
        two = {"0": x["0"], "1": x["1"]}
        expected = AllLevelsRoIAlign(["0", "1"], 5, 2, fusion="mean")(two, boxes, [IMAGE, IMAGE])
        torch.testing.assert_close(scripted(two, boxes, [IMAGE, IMAGE]), expected)
        torch.testing.assert_close(pool(two, boxes, [IMAGE, IMAGE]), expected)

    def test_max_is_at_least_the_level_torchvision_picks(self):
        # MultiScaleRoIAlign reads each box from one of the levels, so the max over all of them can
        # only be larger, and equals it where the other levels are far below.
        torch.manual_seed(1)
        x = {name: torch.rand(1, 3, IMAGE[0] // s, IMAGE[1] // s) for name, s in STRIDES.items()}
        boxes = [torch.tensor([[4.0, 4.0, 20.0, 24.0], [2.0, 2.0, 90.0, 60.0]])]
        picked = MultiScaleRoIAlign(list(STRIDES), 7, 2)(x, boxes, [IMAGE])
        fused = AllLevelsRoIAlign(list(STRIDES), 7, 2)(x, boxes, [IMAGE])
        assert (fused >= picked - 1e-7).all() and (fused > picked + 1e-3).any()
        # the small box goes to the finest level: push the others down, and the two agree on it
        low = {name: (f if name == "0" else f - 100.0) for name, f in x.items()}
        torch.testing.assert_close(AllLevelsRoIAlign(list(STRIDES), 7, 2)(low, boxes[:1], [IMAGE])[0],
                                   MultiScaleRoIAlign(list(STRIDES), 7, 2)(low, [boxes[0][:1]], [IMAGE])[0])

    def test_no_boxes(self):
        x = {"0": torch.rand(2, 4, 16, 24, requires_grad=True), "1": torch.rand(2, 4, 8, 12)}
        out = AllLevelsRoIAlign(["0", "1"], 7, 2)(x, [torch.zeros(0, 4), torch.zeros(0, 4)], [IMAGE, IMAGE])
        assert out.shape == (0, 4, 7, 7) and out.dtype == torch.float32
        out.sum().backward()
        assert x["0"].grad is not None and (x["0"].grad == 0).all()

    @pytest.mark.parametrize("fusion", ["max", "mean"])
    def test_gradcheck(self, fusion):
        torch.manual_seed(2)
        x = {"0": torch.rand(1, 2, 8, 12, dtype=torch.float64, requires_grad=True),
             "1": torch.rand(1, 2, 4, 6, dtype=torch.float64, requires_grad=True)}
        boxes = [torch.tensor([[5.0, 3.0, 27.0, 21.0]], dtype=torch.float64)]
        pool = AllLevelsRoIAlign(["0", "1"], 3, 2, fusion=fusion)

        def fn(a, b):
            return pool({"0": a, "1": b}, boxes, [(32, 48)])

        assert gradcheck(fn, (x["0"], x["1"]))

    @pytest.mark.parametrize(
        ("kwargs", "message"),
        [
            (dict(featmap_names=[]), r"featmap_names must be a non-empty list of str, instead got \[\]"),
            (dict(featmap_names="0"), r"featmap_names must be a non-empty list of str, instead got '0'"),
            (dict(output_size=0), r"output_size must be a positive int or a pair of them, instead got 0"),
            (dict(output_size=(7, 7, 7)), r"output_size must be a positive int or a pair of them, instead got "
                                          r"\(7, 7, 7\)"),
            (dict(output_size=True), r"output_size must be a positive int or a pair of them, instead got True"),
            (dict(sampling_ratio=2.0), r"sampling_ratio must be an int, instead got 2.0"),
            (dict(fusion="sum"), r"fusion must be one of \('max', 'mean'\), instead got 'sum'"),
        ],
    )
    def test_refuses_bad_arguments(self, kwargs, message):
        args = {"featmap_names": ["0"], "output_size": 7, "sampling_ratio": 2, **kwargs}
        with pytest.raises(ValueError, match=message):
            AllLevelsRoIAlign(**args)

    def test_refuses_bad_input(self):
        pool = AllLevelsRoIAlign(["0", "1"], 7, 2)
        box = [torch.tensor([[0.0, 0.0, 8.0, 8.0]])]
        with pytest.raises(ValueError, match=r"x must hold at least one of the levels \['0', '1'\], instead got "
                                             r"keys \['2', 'pool'\]"):
            pool({"2": torch.rand(1, 4, 4, 6), "pool": torch.rand(1, 4, 2, 3)}, box, [IMAGE])
        with pytest.raises(ValueError, match=r"the levels must have the same channels, instead got 8 for level '1' "
                                             r"and 4 for the ones before it"):
            pool({"0": torch.rand(1, 4, 16, 24), "1": torch.rand(1, 8, 8, 12)}, box, [IMAGE])
        with pytest.raises(ValueError, match=r"one entry per image, instead got 1 and 2"):
            pool({"0": torch.rand(1, 4, 16, 24), "1": torch.rand(1, 4, 8, 12)}, box, [IMAGE, IMAGE])
        with pytest.raises(ValueError, match=r"image_shapes must hold one \(height, width\) per image, instead got "
                                             r"an empty list"):
            pool({"0": torch.rand(0, 4, 16, 24), "1": torch.rand(0, 4, 8, 12)}, [], [])

    def test_repr_names_the_settings(self):
        assert "fusion='mean'" in repr(AllLevelsRoIAlign(["0"], 7, 2, fusion="mean"))
