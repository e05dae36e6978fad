import json
import math

import numpy as np
import pytest
import torch
import trimesh

from torchvision_pose.objects import ObjectSet, box_corners, reference_size


def _box_points(sx, sy, sz, n=2000, seed=0):
    mesh = trimesh.creation.box(extents=(sx, sy, sz))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


class TestBoxCorners:
    def test_order(self):
        pts = torch.tensor([[-1.0, -2.0, -3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
        c = box_corners(pts)
        assert c.shape == (8, 3)
        torch.testing.assert_close(c[0], torch.tensor([-1.0, -2.0, -3.0]))
        torch.testing.assert_close(c[7], torch.tensor([1.0, 2.0, 3.0]))
        # bit 2 -> x, bit 1 -> y, bit 0 -> z
        torch.testing.assert_close(c[4], torch.tensor([1.0, -2.0, -3.0]))
        torch.testing.assert_close(c[1], torch.tensor([-1.0, -2.0, 3.0]))

    def test_batched(self):
        c = box_corners(torch.rand(5, 100, 3))
        assert c.shape == (5, 8, 3)


class TestReferenceSize:
    def test_sphere_closed_form(self):
        # Every orthographic view of a sphere of radius r has a 2r x 2r box: sqrt(area) = 2r.
        v = torch.randn(20000, 3, dtype=torch.float64)
        v = 0.07 * v / v.norm(dim=1, keepdim=True)
        assert float(reference_size(v)) == pytest.approx(0.14, rel=0.02)

    def test_scales_linearly(self):
        p = torch.from_numpy(_box_points(0.1, 0.05, 0.2))
        assert float(reference_size(3 * p)) == pytest.approx(3 * float(reference_size(p)), rel=1e-9)

    def test_deterministic(self):
        p = torch.rand(300, 3, dtype=torch.float64)
        torch.manual_seed(1)
        a = reference_size(p)
        torch.manual_seed(2)
        assert float(a) == float(reference_size(p))


class TestObjectSet:
    def test_from_points(self):
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3), _box_points(0.05, 0.05, 0.05)],
                                     names=["a", "b"], num_points=256)
        assert len(objs) == 2 and objs.num_classes == 3
        assert objs.points.shape == (2, 256, 3)
        # diameter of a box = its space diagonal (points on faces reach the corners closely)
        assert float(objs.diameters[0]) == pytest.approx(math.sqrt(0.01 + 0.04 + 0.09), rel=0.05)
        torch.testing.assert_close(objs.corners[0, 7], objs.points[0].amax(0))
        assert not bool(objs.symmetric.any())
        assert objs.obj_ids.tolist() == [1, 2]
        assert objs.label_of("b") == 2

    def test_units(self):
        mm = ObjectSet.from_points([_box_points(100, 200, 300)], names=["a"], unit="mm", num_points=64)
        m = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], names=["a"], unit="m", num_points=64)
        torch.testing.assert_close(mm.points, m.points, atol=1e-6, rtol=0)

    def test_implausible_unit(self):
        with pytest.raises(ValueError, match="unit right"):
            ObjectSet.from_points([_box_points(100, 200, 300)], names=["mug"], unit="m")
        with pytest.raises(ValueError, match="unit must be one of"):
            ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], unit="inch")

    def test_symmetries(self):
        flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3), _box_points(0.1, 0.1, 0.1)],
                                     names=["a", "b"], symmetries=[[flip], None], num_points=32)
        assert objs.symmetric.tolist() == [True, False]
        assert objs.num_symmetries.tolist() == [2, 1]
        torch.testing.assert_close(objs.symmetries[0, 0], torch.eye(4))
        torch.testing.assert_close(objs.symmetries[0, 1], torch.from_numpy(flip).float())
        torch.testing.assert_close(objs.symmetries[1, 1], torch.eye(4))  # padding

    def test_symmetries_must_be_rigid_with_the_identity_first(self):
        pts = [_box_points(0.1, 0.2, 0.3)]
        scaled = np.diag([2.0, 2.0, 1.0, 1.0])  # a scaling, no symmetry
        with pytest.raises(ValueError, match=r"the rotation blocks of symmetries must be rotation matrices"):
            ObjectSet.from_points(pts, symmetries=[[scaled]], num_points=32)
        flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))
        with pytest.raises(ValueError, match=r"symmetries\[0, 0\] must be the identity \(each object's transforms "
                                             r"start with it\)"):
            ObjectSet(["a"], torch.rand(1, 32, 3), symmetries=torch.stack([flip, torch.eye(4)])[None])

    def test_integer_symmetries_are_taken_as_float_and_an_empty_set_is_refused(self):
        flip = torch.diag(torch.tensor([-1, -1, 1, 1]))  # int64, as written by hand
        symmetries = torch.stack([torch.eye(4, dtype=torch.int64), flip])[None]
        objs = ObjectSet(["a"], torch.rand(1, 32, 3), symmetries=symmetries)
        assert objs.symmetries.dtype == torch.float32 and objs.num_symmetries.tolist() == [2]
        with pytest.raises(ValueError, match=r"symmetries must hold at least one transform \(the identity\) per set, "
                                             r"instead got shape \(1, 0, 4, 4\)"):
            ObjectSet(["a"], torch.rand(1, 32, 3), symmetries=torch.zeros(1, 0, 4, 4),
                      num_symmetries=torch.zeros(1, dtype=torch.long))

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: symmetries on another device than the CPU")
    def test_symmetries_on_the_gpu_are_checked_there(self):
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], names=["cup"], num_points=32)
        state = {k: v.cuda() if torch.is_tensor(v) else v for k, v in objs.to_dict().items()}
        assert ObjectSet.from_dict(state).names == ["cup"]

    def test_state_dict_round_trip(self, tmp_path):
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], names=["cup"], num_points=32)
        path = tmp_path / "o.pt"
        torch.save(objs.state_dict(), path)
        other = ObjectSet.from_points([_box_points(0.2, 0.2, 0.2)], names=["x"], num_points=32)
        other.load_state_dict(torch.load(path, weights_only=True))
        assert other.names == ["cup"]
        torch.testing.assert_close(other.points, objs.points)

    def test_dict_round_trip(self, tmp_path):
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], names=["cup"], num_points=32)
        path = tmp_path / "d.pt"
        torch.save(objs.to_dict(), path)
        back = ObjectSet.from_dict(torch.load(path, weights_only=True))
        assert back.names == ["cup"]
        for k in ("points", "diameters", "ref_sizes", "corners", "symmetries"):
            torch.testing.assert_close(getattr(back, k), getattr(objs, k))

    def test_check_labels(self):
        objs = ObjectSet.from_points([_box_points(0.1, 0.2, 0.3)], names=["a"], num_points=16)
        objs.check_labels(torch.tensor([1, 1]))
        with pytest.raises(ValueError, match=r"labels must be in \[1, 1\]"):
            objs.check_labels(torch.tensor([0, 2]))
        with pytest.raises(TypeError, match=r"labels must be of int64 \(or int32\) type, instead got torch.float32"):
            objs.check_labels(torch.tensor([1.0]))
        # bool and uint8 tensors index as masks (a label of 1 would select, not look up), and torch
        # indexes with no other integer type than int64 and int32
        for dtype in (torch.bool, torch.uint8, torch.int8, torch.int16):
            with pytest.raises(TypeError, match=rf"labels must be of int64 \(or int32\) type, instead got {dtype}"):
                objs.check_labels(torch.tensor([1], dtype=dtype))
        objs.check_labels(torch.tensor([1], dtype=torch.int32))

    def test_bad_points(self):
        with pytest.raises(ValueError, match=r"points\[0\] must have shape"):
            ObjectSet.from_points([np.zeros((4, 2))])
        with pytest.raises(ValueError, match="names must be unique"):
            ObjectSet(["a", "a"], torch.rand(2, 10, 3))

    def test_from_meshes(self, tmp_path):
        path = tmp_path / "box.ply"
        trimesh.creation.box(extents=(100.0, 50.0, 20.0)).export(path)
        objs = ObjectSet.from_meshes([path], unit="mm", num_points=128)
        assert objs.names == ["box"]
        assert float(objs.diameters[0]) == pytest.approx(math.sqrt(0.01 + 0.0025 + 0.0004), rel=1e-6)
        assert objs.points.abs().amax(dim=(0, 1)).tolist() == pytest.approx([0.05, 0.025, 0.01], abs=1e-6)
        with pytest.raises(FileNotFoundError, match="mesh file not found"):
            ObjectSet.from_meshes([tmp_path / "missing.ply"], unit="mm")

    def test_from_bop_models(self, tmp_path):
        trimesh.creation.box(extents=(100.0, 50.0, 20.0)).export(tmp_path / "obj_000003.ply")
        rot_z = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
        info = {"3": {"diameter": 114.0, "symmetries_discrete": [rot_z]},
                }
        (tmp_path / "models_info.json").write_text(json.dumps(info))
        objs = ObjectSet.from_bop_models(tmp_path, num_points=64)
        assert objs.obj_ids.tolist() == [3]
        assert objs.names == ["obj_000003"]
        assert float(objs.diameters[0]) == pytest.approx(0.114)
        assert bool(objs.symmetric[0]) and int(objs.num_symmetries[0]) == 2

    def test_from_bop_continuous(self, tmp_path):
        trimesh.creation.cylinder(radius=40.0, height=100.0).export(tmp_path / "obj_000001.ply")
        info = {"1": {"diameter": 128.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
        (tmp_path / "models_info.json").write_text(json.dumps(info))
        objs = ObjectSet.from_bop_models(tmp_path, num_points=64, continuous_steps=12)
        assert int(objs.num_symmetries[0]) == 12
        # every symmetry is a rotation about z
        S = objs.symmetries[0, :12]
        torch.testing.assert_close(S[:, 2, :3], torch.tensor([0.0, 0.0, 1.0]).expand(12, 3))

    def test_from_bop_bad(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="models_info.json"):
            ObjectSet.from_bop_models(tmp_path)
        (tmp_path / "models_info.json").write_text("{not json")
        with pytest.raises(ValueError, match="malformed JSON"):
            ObjectSet.from_bop_models(tmp_path)
        (tmp_path / "models_info.json").write_text(json.dumps({"1": {"diameter": 10.0}}))
        with pytest.raises(ValueError, match="obj_id 5 has no entry"):
            ObjectSet.from_bop_models(tmp_path, obj_ids=[5])


def test_constructor_copies_tensors():
    points = torch.rand(1, 16, 3) * 0.1
    d = {"names": ["a"], "points": points}
    objs = ObjectSet.from_dict(d)
    objs.points.add_(1.0)
    assert float(points.max()) <= 0.1


@pytest.mark.parametrize("axis", [[0, 0, 0], [0, float("nan"), 1], [0, 1]])
def test_a_continuous_symmetry_needs_a_real_axis(axis):
    # a zero axis normalised to NaN transforms, which reached the losses and ADD-S silently
    from torchvision_pose.objects import continuous_symmetries

    with pytest.raises(ValueError, match="axis must be 3 finite numbers, not all zero"):
        continuous_symmetries(axis, [0, 0, 0], 4)


def test_bop_symmetries_compose_discrete_and_continuous_as_the_toolkit():
    # A cylinder about z that may also be flipped end over end (180 deg about x): its group holds
    # the flipped turns, e.g. Rz(90) * flip, which joining the lists (identity, flip, turns) lacked.
    from scipy.spatial.transform import Rotation

    from torchvision_pose.objects import bop_symmetries

    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T = bop_symmetries([flip.ravel().tolist()], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}], 36)
    assert len(T) == 2 * 36 and np.allclose(T[0], np.eye(4))
    target = Rotation.from_euler("z", 90, degrees=True).as_matrix() @ flip[:3, :3]
    assert min(np.abs(t[:3, :3] - target).max() for t in T) < 1e-12
    # the BOP toolkit's composition, T_cont T_disc: turn (about the offset axis) after the flip
    off = np.array([0.01, 0.0, 0.0])
    T = bop_symmetries([flip.ravel().tolist()], [{"axis": [0, 0, 1], "offset": off.tolist()}], 4)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    turn[:3, 3] = off - turn[:3, :3] @ off
    assert any(np.allclose(t, turn @ flip) for t in T)
    # without continuous symmetries, the identity and the discrete ones as listed
    assert len(bop_symmetries([flip.ravel().tolist()], [], 36)) == 2
    with pytest.raises(ValueError, match=r"where: symmetries_discrete\[0\] must have 16 values, instead got 3"):
        bop_symmetries([[1, 0, 0]], [], 4, "where")


@pytest.mark.parametrize("ids", [[5, 9], np.array([5, 9]), torch.tensor([5, 9])])
def test_from_points_takes_obj_ids_as_a_list_an_array_or_a_tensor(ids):
    objs = ObjectSet.from_points([np.random.rand(50, 3) * 0.1, np.random.rand(50, 3) * 0.1], num_points=8,
                                 obj_ids=ids)
    assert objs.names == ["obj_000005", "obj_000009"] and objs.obj_ids.tolist() == [5, 9]
