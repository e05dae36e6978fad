import math

import numpy as np
import pytest
import torch

from torchvision_pose.engine.baselines import box_only_copy, pose_errors_on_gt_boxes
from torchvision_pose.ops import PoseCoder


class _OneItem(torch.utils.data.Dataset):
    def __init__(self, target):
        self.target = target

    def __len__(self):
        return 1

    def __getitem__(self, i):
        return torch.rand(3, 96, 128), self.target


def test_box_only_copy_gives_the_box_only_pose():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))
    from _posercnn_testing import camera, tiny_model

    model = tiny_model().eval()
    baseline = box_only_copy(model)
    assert baseline.roi_heads.pose_predictor is not model.roi_heads.pose_predictor
    boxes = torch.tensor([[20.0, 15.0, 70.0, 60.0]])
    labels = torch.tensor([1])
    K = camera()
    out = baseline.predict_poses([torch.rand(3, 96, 128)], [boxes], [labels], K)[0]
    coder = PoseCoder()
    rot, trans = coder.box_only_code(1)
    R, t = coder.decode(rot, trans, boxes, K, model.objects.ref_sizes[labels - 1])
    torch.testing.assert_close(out["rotations"], R, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["translations"], t, atol=1e-5, rtol=0)
    # the ground truth being that very pose, the box-only errors on GT boxes are zero
    target = {"boxes": boxes, "labels": labels, "rotations": R, "translations": t, "intrinsics": K}
    baseline.train()
    errors = pose_errors_on_gt_boxes(baseline, _OneItem(target), torch.device("cpu"))
    assert errors["num_instances"] == 1
    assert errors["median_rotation_error_deg"] < 0.05 and errors["median_translation_error_m"] < 1e-4
    assert baseline.training  # left in the mode it came in
    # A split without objects: NaN medians, no instance (torch.cat of nothing raised before).
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
             "rotations": torch.zeros(0, 3, 3), "translations": torch.zeros(0, 3), "intrinsics": K}
    errors = pose_errors_on_gt_boxes(baseline, _OneItem(empty), torch.device("cpu"))
    assert errors["num_instances"] == 0 and errors["per_class"] == {} and errors["by_box_size"] == []
    assert math.isnan(errors["median_rotation_error_deg"]) and math.isnan(errors["median_translation_error_m"])


class _Items(torch.utils.data.Dataset):
    def __init__(self, targets):
        self.targets = targets

    def __len__(self):
        return len(self.targets)

    def __getitem__(self, i):
        return torch.zeros(3, 8, 8), self.targets[i]


def _random_targets(n_images, per_image, labels, seed=0, spread=0.3):
    """Targets with rotations near a fixed rotation (so a mean exists) and boxes around the
    projected centres, all float32 like a dataset's."""
    from scipy.spatial.transform import Rotation

    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
    base = Rotation.from_rotvec([0.3, -0.8, 0.5])
    out = []
    for i in range(n_images):
        rv = (torch.randn(per_image, 3, generator=g) * spread).numpy()
        R = torch.from_numpy((base * Rotation.from_rotvec(rv)).as_matrix()).float()
        t = torch.cat([torch.rand(per_image, 2, generator=g) * 0.2 - 0.1, 0.5 + torch.rand(per_image, 1, generator=g)], 1)
        uv = (t @ K.T)[:, :2] / t[:, 2:]
        half = 10.0 + 20.0 * torch.rand(per_image, 2, generator=g)
        boxes = torch.cat([uv - half, uv + half], 1)
        lab = torch.tensor([labels[(i * per_image + j) % len(labels)] for j in range(per_image)])
        out.append({"boxes": boxes, "labels": lab, "rotations": R, "translations": t, "intrinsics": K})
    return out


@pytest.mark.parametrize("parameterization", ["roi", "direct"])
@pytest.mark.parametrize("rotation_repr", ["quat", "6d"])
def test_fit_constant_pose_codes_against_scipy_and_numpy(rotation_repr, parameterization):
    from scipy.spatial.transform import Rotation

    from torchvision_pose.engine.baselines import fit_constant_pose_codes
    from torchvision_pose.objects import ObjectSet
    from torchvision_pose.ops import quaternion_to_matrix, rotation_6d_to_matrix

    objects = ObjectSet.from_points([torch.rand(100, 3) * 0.1, torch.rand(100, 3) * 0.2, torch.rand(100, 3) * 0.1],
                                    names=["a", "b", "c"], num_points=16)
    targets = _random_targets(6, 3, labels=[1, 2])  # class 3 never appears
    coder = PoseCoder(rotation_repr, parameterization)
    rot, trans = fit_constant_pose_codes(_Items(targets), objects, coder)
    assert rot.shape == (4, coder.rotation_dim) and trans.shape == (4, 3) and rot.dtype == torch.float64
    box_rot, box_trans = coder.box_only_code(1, dtype=torch.float64)
    for k in (0, 3):  # background and the unseen class keep the box-only code
        torch.testing.assert_close(rot[k], box_rot[0])
        torch.testing.assert_close(trans[k], box_trans[0])
    to_matrix = quaternion_to_matrix if rotation_repr == "quat" else rotation_6d_to_matrix
    for k in (1, 2):
        codes_r, codes_t = [], []
        for t in targets:
            sel = t["labels"] == k
            r, tr = coder.encode(t["rotations"][sel].double(), t["translations"][sel].double(), t["boxes"][sel].double(),
                                 t["intrinsics"].double(), objects.ref_sizes[t["labels"][sel] - 1].double())
            codes_r.append(r)
            codes_t.append(tr)
        codes_r, codes_t = torch.cat(codes_r), torch.cat(codes_t)
        # numpy's median of an odd count is the middle value, as torch's
        assert codes_t.shape[0] % 2 == 1
        np.testing.assert_allclose(trans[k].numpy(), np.median(codes_t.numpy(), axis=0), atol=1e-12)
        # SciPy's Rotation.mean is the chordal L2 mean too
        expected = Rotation.from_matrix(to_matrix(codes_r).numpy()).mean().as_matrix()
        np.testing.assert_allclose(to_matrix(rot[k : k + 1])[0].numpy(), expected, atol=1e-9)


def test_constant_code_copy_predicts_the_codes():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))
    from _posercnn_testing import camera, tiny_model

    from torchvision_pose.engine.baselines import constant_code_copy

    model = tiny_model().eval()
    n = model.objects.num_classes
    rot = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n)
    rot[1] = torch.tensor([0.0, 0.0, 1.0, 0.0])  # 180 degrees about y for label 1
    trans = torch.zeros(n, 3)
    trans[1] = torch.tensor([0.1, -0.2, 0.3])
    baseline = constant_code_copy(model, rot, trans)
    boxes = torch.tensor([[20.0, 15.0, 70.0, 60.0]])
    labels = torch.tensor([1])
    out = baseline.predict_poses([torch.rand(3, 96, 128)], [boxes], [labels], camera())[0]
    R, t = PoseCoder().decode(rot[1:2], trans[1:2], boxes, camera(), model.objects.ref_sizes[labels - 1])
    torch.testing.assert_close(out["rotations"], R, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["translations"], t, atol=1e-5, rtol=0)
    assert model.roi_heads.pose_predictor is not baseline.roi_heads.pose_predictor
    with pytest.raises(ValueError, match=r"rot_codes must have shape \(K, 4\)"):
        constant_code_copy(model, torch.ones(n, 6), trans)
    with pytest.raises(ValueError, match=rf"one row per label, len\(objects\) \+ 1 = {n}, instead got 2"):
        constant_code_copy(model, rot[:2], trans[:2])


class _FixedPoses(torch.nn.Module):
    """A stand-in model whose ``predict_poses`` returns given rotations, one tensor per image."""

    def __init__(self, objects, rotations):
        super().__init__()
        self.objects = objects
        self.rotations = list(rotations)

    def predict_poses(self, images, boxes, labels, intrinsics):
        i = self.calls = getattr(self, "calls", -1) + 1
        return [{"rotations": self.rotations[i].float(), "translations": torch.zeros(boxes[0].shape[0], 3)}]


def test_pose_errors_on_gt_boxes_symmetry_aware_and_per_class_against_scipy():
    from scipy.spatial.transform import Rotation

    from torchvision_pose.objects import ObjectSet, continuous_symmetries

    g = torch.Generator().manual_seed(3)
    objects = ObjectSet.from_points(
        [torch.rand(50, 3, generator=g) * 0.1, torch.rand(50, 3, generator=g) * 0.1], names=["box", "can"],
        num_points=16, symmetries=[None, continuous_symmetries([0, 0, 1], [0, 0, 0], 36)])
    gt = Rotation.random(6, random_state=1)
    # the can's predictions are its ground truth turned about its axis (by a symmetry step for one of
    # them, between steps for the other) and tilted; the box's, arbitrary turns
    turns = Rotation.from_euler("z", np.array([[50.0], [35.0], [20.0], [0.0], [90.0], [10.0]]), degrees=True)
    tilt = Rotation.from_euler("x", np.array([[0.0], [0.0], [8.0], [0.0], [0.0], [0.0]]), degrees=True)
    pred = gt * turns * tilt
    labels = torch.tensor([2, 2, 2, 1, 1, 1])
    K = torch.tensor([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
    targets = [{"boxes": torch.tensor([[10.0, 10.0, 50.0, 50.0]] * 3), "labels": labels[i : i + 3],
                "rotations": torch.from_numpy(gt[i : i + 3].as_matrix()).float(), "translations": torch.zeros(3, 3),
                "intrinsics": K} for i in (0, 3)]
    predictions = [torch.from_numpy(pred[i : i + 3].as_matrix()) for i in (0, 3)]
    errors = pose_errors_on_gt_boxes(_FixedPoses(objects, predictions), _Items(targets), torch.device("cpu"))

    raw = np.rad2deg((pred.inv() * gt).magnitude())
    steps = Rotation.from_euler("z", np.arange(36)[:, None] * 10.0, degrees=True)
    sym = np.array([np.rad2deg(min((pred[j].inv() * gt[j] * s).magnitude() for s in steps)) for j in range(3)])
    np.testing.assert_allclose(sym, [0.0, 5.0, 8.0], atol=1e-4)  # the closed forms: one step, half a step, the tilt
    tol = 1e-3  # float32 rotations in, as a dataset's

    # six instances: the median of the even count is the mean of the middle two, as PoseEvaluator's
    assert np.median(raw) != np.sort(raw)[2]
    assert errors["num_instances"] == 6
    assert errors["median_rotation_error_deg"] == pytest.approx(np.median(raw), abs=tol)
    assert errors["median_rotation_error_sym_deg"] == pytest.approx(np.median(np.r_[sym, raw[3:]]), abs=tol)
    can, box = errors["per_class"]["can"], errors["per_class"]["box"]
    assert can["num_instances"] == 3 and box["num_instances"] == 3 and can["symmetric"] and not box["symmetric"]
    assert can["median_rotation_error_deg"] == pytest.approx(np.median(raw[:3]), abs=tol)
    assert can["median_rotation_error_sym_deg"] == pytest.approx(5.0, abs=tol)
    # without symmetries the two errors agree
    assert box["median_rotation_error_sym_deg"] == pytest.approx(box["median_rotation_error_deg"], abs=1e-9)
    assert box["median_rotation_error_deg"] == pytest.approx(np.median(raw[3:]), abs=tol)


def test_pose_errors_on_gt_boxes_by_box_size_thirds_against_numpy():
    from scipy.spatial.transform import Rotation

    from torchvision_pose.objects import ObjectSet

    g = torch.Generator().manual_seed(5)
    objects = ObjectSet.from_points([torch.rand(50, 3, generator=g) * 0.1], names=["box"], num_points=16)
    gt, pred = Rotation.random(7, random_state=2), Rotation.random(7, random_state=3)
    # box sides w x h, in an order that is not their size order; sqrt(w * h) is the size
    wh = np.array([[40.0, 10.0], [90.0, 90.0], [12.0, 12.0], [30.0, 30.0], [64.0, 16.0], [50.0, 72.0], [8.0, 2.0]])
    boxes = np.c_[np.full((7, 2), 5.0), 5.0 + wh]
    t_gt = torch.rand(7, 3, generator=g, dtype=torch.float64)
    K = torch.tensor([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
    targets = [{"boxes": torch.from_numpy(boxes[a:b]).float(), "labels": torch.ones(b - a, dtype=torch.int64),
                "rotations": torch.from_numpy(gt[a:b].as_matrix()).float(), "translations": t_gt[a:b].float(),
                "intrinsics": K} for a, b in ((0, 4), (4, 7))]
    predictions = [torch.from_numpy(pred[a:b].as_matrix()) for a, b in ((0, 4), (4, 7))]
    parts = pose_errors_on_gt_boxes(_FixedPoses(objects, predictions), _Items(targets),
                                    torch.device("cpu"))["by_box_size"]

    size = np.sqrt(wh.prod(axis=1))
    raw = np.rad2deg((pred.inv() * gt).magnitude())
    dist = np.linalg.norm(t_gt.numpy(), axis=1)  # the stand-in predicts zero translations
    thirds = np.array_split(np.argsort(size, kind="stable"), 3)
    assert [p["num_instances"] for p in parts] == [3, 2, 2]
    for part, idx in zip(parts, thirds):
        assert part["min_box_px"] == pytest.approx(size[idx].min())
        assert part["max_box_px"] == pytest.approx(size[idx].max())
        assert part["median_rotation_error_deg"] == pytest.approx(np.median(raw[idx]), abs=1e-3)
        assert part["median_rotation_error_sym_deg"] == pytest.approx(part["median_rotation_error_deg"], abs=1e-9)
        assert part["median_translation_error_m"] == pytest.approx(np.median(dist[idx]), abs=1e-6)
    assert parts[0]["max_box_px"] < parts[1]["min_box_px"] and parts[1]["max_box_px"] < parts[2]["min_box_px"]

    # Equal sizes across a third's edge are split by dataset order: the first ones go to the smaller third.
    wh[[2, 3]] = [[20.0, 20.0], [20.0, 20.0]]  # sizes now 20, 90, 20, 20, 32, 60, 4: sorted 4, 20, 20 | 20, 32 | ...
    targets[0]["boxes"] = torch.from_numpy(np.c_[np.full((4, 2), 5.0), 5.0 + wh[:4]]).float()
    parts = pose_errors_on_gt_boxes(_FixedPoses(objects, predictions), _Items(targets),
                                    torch.device("cpu"))["by_box_size"]
    first, second = np.array([6, 0, 2]), np.array([3, 4])  # the box of index 3 is the third 20 in order
    assert parts[0]["max_box_px"] == pytest.approx(20.0) and parts[1]["min_box_px"] == pytest.approx(20.0)
    assert parts[0]["median_rotation_error_deg"] == pytest.approx(np.median(raw[first]), abs=1e-3)
    assert parts[1]["median_rotation_error_deg"] == pytest.approx(np.median(raw[second]), abs=1e-3)
