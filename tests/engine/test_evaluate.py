import torch

from torchvision_pose.engine.evaluate import dataset_objects_differences, scalar_metrics
from torchvision_pose.objects import ObjectSet


def _objs(scale=1.0, ids=(1, 2)):
    g = torch.Generator().manual_seed(0)
    return ObjectSet.from_points([torch.rand(60, 3, generator=g) * 0.1 * scale for _ in ids],
                                 names=[f"o{i}" for i in ids], num_points=16, obj_ids=list(ids))


def test_same_objects_have_no_differences():
    assert dataset_objects_differences(_objs(), _objs()) == []


def test_unknown_ids_and_other_sizes_are_named():
    diffs = dataset_objects_differences(_objs(ids=(1, 2)), _objs(scale=10.0, ids=(1, 2, 3)))
    assert diffs[0].startswith("the dataset has object ids [3] that the model does not know")
    assert "object 1 (o1) has a diameter of" in diffs[1] and "m in the dataset" in diffs[1]


def test_scalar_metrics_keeps_finite_numbers():
    assert scalar_metrics({"overall": {"a": 1.0, "b": float("nan"), "c": float("inf"), "d": 2}}) == {"a": 1.0, "d": 2.0}


def _turns(steps, axis=(0.0, 0.0, 1.0)):
    from torchvision_pose.objects import continuous_symmetries

    return [torch.from_numpy(T) for T in continuous_symmetries(axis, [0, 0, 0], steps)]


def test_with_dataset_symmetries_takes_the_datasets_by_object_id():
    from torchvision_pose.engine.evaluate import with_dataset_symmetries

    model = ObjectSet.from_points([torch.rand(60, 3) * 0.1 for _ in range(3)], names=["a", "b", "c"],
                                  num_points=16, obj_ids=[1, 2, 3], symmetric=[True, False, True],
                                  symmetries=[_turns(36), None, _turns(4)])
    # The dataset knows objects 3 and 1 (in another order) at BOP's density, and not object 2.
    data = ObjectSet.from_points([torch.rand(60, 3) * 0.1 for _ in range(2)], names=["c", "a"], num_points=16,
                                 obj_ids=[3, 1], symmetries=[_turns(8, (1.0, 0.0, 0.0)), _turns(315)])
    out = with_dataset_symmetries(model, data)
    assert out.num_symmetries.tolist() == [315, 1, 8]
    torch.testing.assert_close(out.symmetries[0, :315], data.symmetries[1, :315])
    torch.testing.assert_close(out.symmetries[2, :8], data.symmetries[0, :8])
    assert out.symmetric.tolist() == [True, False, True]  # the model's ADD-S flags
    torch.testing.assert_close(out.points, model.points)
    assert model.num_symmetries.tolist() == [36, 1, 4]  # a copy: the model's set is unchanged


def test_with_symmetries_checks_shapes_and_adds_the_identity():
    objs = _objs()
    out = objs.with_symmetries([_turns(4)[1:], None])
    assert out.num_symmetries.tolist() == [4, 1]
    torch.testing.assert_close(out.symmetries[0, 0], torch.eye(4))
    import pytest

    with pytest.raises(ValueError, match=r"symmetries\[0\]\[0\] must have shape \(4, 4\), instead got \(3, 3\)"):
        objs.with_symmetries([[torch.eye(3)], None])
    with pytest.raises(ValueError, match=r"symmetries must have one entry per object \(2\), instead got 1"):
        objs.with_symmetries([None])
