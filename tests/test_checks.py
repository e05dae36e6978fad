import pytest
import torch

from torchvision_pose import _checks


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
