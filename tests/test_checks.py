import numpy as np
import pytest
import torch

from torchvision_pose import _checks
from torchvision_pose.datasets import BOPDataset
from torchvision_pose.engine.evaluate import evaluate_checkpoint
from torchvision_pose.metrics import PoseEvaluator, evaluate, vsd
from torchvision_pose.objects import ObjectSet


class TestCheckShape:
    def test_pass_and_fail(self):
        _checks.check_shape(torch.zeros(2, 3, 3), ("N", 3, 3), "R")
        _checks.check_shape(torch.zeros(5, 2, 3, 3), ("*", 3, 3), "R")
        with pytest.raises(ValueError, match=r"R must have shape \(N, 3, 3\), instead got \(2, 3\)"):
            _checks.check_shape(torch.zeros(2, 3), ("N", 3, 3), "R")
        with pytest.raises(TypeError, match="R must be a torch.Tensor, instead got list"):
            _checks.check_shape([1, 2], ("N",), "R")


class TestCheckIntrinsics:
    def test_ok(self):
        K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        _checks.check_intrinsics(K)
        _checks.check_intrinsics(K.expand(4, 3, 3))

    @pytest.mark.parametrize(
        "K, match",
        [
            (torch.eye(4), r"must have shape \(\*, 3, 3\)"),
            (torch.tensor([[0.0, 0, 320], [0, 500, 240], [0, 0, 1]]), "positive focal lengths"),
            (torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 1, 1]]), "last row"),
            (torch.tensor([[500.0, 0, float("nan")], [0, 500, 240], [0, 0, 1]]), "finite"),
            (torch.tensor([[500, 0, 320], [0, 500, 240], [0, 0, 1]]), "floating-point"),
        ],
    )
    def test_bad(self, K, match):
        with pytest.raises((ValueError, TypeError), match=match):
            _checks.check_intrinsics(K)


class TestCheckRotations:
    def test_ok_and_bad(self):
        _checks.check_rotations(torch.eye(3).expand(2, 3, 3))
        with pytest.raises(ValueError, match="entry 1 is off"):
            _checks.check_rotations(torch.stack([torch.eye(3), 2 * torch.eye(3)]))
        with pytest.raises(ValueError, match="rotation matrices"):
            _checks.check_rotations(torch.diag(torch.tensor([1.0, 1.0, -1.0]))[None])  # reflection


class TestCheckBoxes:
    def test_degenerate(self):
        _checks.check_boxes(torch.tensor([[0.0, 0, 10, 10]]))
        with pytest.raises(ValueError, match=r"positive width and height.*index 1"):
            _checks.check_boxes(torch.tensor([[0.0, 0, 10, 10], [5.0, 5, 5, 9]]))


def test_batched_intrinsics_error_names_the_bad_entry():
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    bad = K.clone()
    bad[2, 2] = 2.0
    with pytest.raises(ValueError, match=r"K\[1\] must have last row \[0, 0, 1\], instead got \[0.0, 0.0, 2.0\]"):
        _checks.check_intrinsics(torch.stack([K, bad, K]))
    lower, flat = K.clone(), K.clone()
    lower[1, 0], flat[1, 1] = 3.0, -7.0
    with pytest.raises(ValueError, match=r"K\[2\] must be upper triangular, instead got K\[1, 0\] = 3.0"):
        _checks.check_intrinsics(torch.stack([K, K, lower]))
    with pytest.raises(ValueError, match=r"K\[1\] must have positive focal lengths .*instead got fx=500.0, fy=-7.0"):
        _checks.check_intrinsics(torch.stack([K, flat]))
    with pytest.raises(ValueError, match=r"^K must have positive focal lengths .*instead got fx=500.0, fy=-7.0"):
        _checks.check_intrinsics(flat)


def test_check_device():
    x = torch.zeros(3, 3)
    assert _checks.check_device(x, torch.device("cpu"), "K") is x
    with pytest.raises(ValueError, match="intrinsics must be on the images' device cpu, instead got meta"):
        _checks.check_device(x.to("meta"), torch.device("cpu"), "intrinsics")


def test_empty_intrinsics_batch():
    assert _checks.check_intrinsics(torch.zeros(0, 3, 3)).shape == (0, 3, 3)


def test_half_precision_rotations():
    _checks.check_rotations(torch.eye(3, dtype=torch.bfloat16).expand(2, 3, 3))



def test_is_integer_and_is_real_number():
    assert _checks.is_integer(3) and _checks.is_integer(np.int64(3)) and not _checks.is_integer(True)
    assert not _checks.is_integer(3.0) and not _checks.is_integer("3")
    assert _checks.is_real_number(np.float32(0.5)) and not _checks.is_real_number(False)


def _objects():
    return ObjectSet.from_points([np.random.default_rng(0).random((8, 3))], num_points=8)


@pytest.mark.parametrize("call, match", [
    # bool is an int subclass: each of these took True as 1 before.
    (lambda: PoseEvaluator(_objects(), image_width=True), r"image_width must be a positive integer, instead got True"),
    (lambda: evaluate(None, [], _objects(), batch_size=True),
     r"batch_size must be a positive integer, instead got True"),
    (lambda: BOPDataset(".", "test", min_visib_fract=True),
     r"min_visib_fract must be a number in \[0, 1\], instead got True"),
    (lambda: evaluate_checkpoint("model.pt", "out", score_threshold=True),
     r"score_threshold must be a number in \[0, 1\], instead got True"),
])
def test_number_arguments_refuse_bools(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_vsd_delta_must_be_finite():
    d = torch.ones(1, 4, 4, dtype=torch.float64)
    K = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]], dtype=torch.float64)[None]
    for delta in (float("inf"), True, -0.1):
        with pytest.raises(ValueError, match=rf"delta must be a non-negative number, instead got {delta}"):
            vsd(d, d, d, K, delta=delta, taus=[0.05])
