"""YCBVideoDataset: against the real sample frames (skipped without ../shared/data) and on a tiny
synthetic folder in the original layout (bad inputs)."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import scipy.io
import torch

from torchvision_pose.datasets import YCBV_SYMMETRIC_OBJECTS, YCBVideoDataset, ycbv_objects
from torchvision_pose.objects import ObjectSet


@pytest.fixture(scope="module")
def real_objects(ycbv_sample):
    return ycbv_objects(os.path.join(ycbv_sample, "models"))


def _project(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    return P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def _label_agreement(P: np.ndarray, K: np.ndarray, label: np.ndarray, c: int) -> tuple[float, float]:
    """(visible fraction, fraction on the class's label) of the points P (camera frame).

    Points that project onto another object's label are hidden by it and are left out; the
    visible fraction is the share of points inside the image and not hidden that way.
    """
    H, W = label.shape
    ui = np.round(_project(P, K)).astype(int)
    inside = (ui[:, 0] >= 0) & (ui[:, 0] < W) & (ui[:, 1] >= 0) & (ui[:, 1] < H)
    lab = np.full(len(ui), -1)
    lab[inside] = label[ui[inside, 1], ui[inside, 0]]
    seen = inside & ((lab == c) | (lab == 0))
    return float(seen.mean()), float((lab[seen] == c).mean()) if seen.any() else 0.0


class TestRealSample:
    def test_objects(self, real_objects):
        objs = real_objects
        assert len(objs) == 21 and objs.names[0] == "002_master_chef_can" and objs.names[-1] == "061_foam_brick"
        assert objs.obj_ids.tolist() == list(range(1, 22))
        assert sorted(n for n, s in zip(objs.names, objs.symmetric.tolist()) if s) == sorted(YCBV_SYMMETRIC_OBJECTS)
        assert objs.points.shape == (21, 2620, 3)  # the smallest points.xyz has 2,620 points
        assert 0.05 < objs.diameters.min() and objs.diameters.max() < 0.5  # metres
        # BOP's ycbv models_info.json gives 172.063 mm for the master chef can (object 1).
        assert objs.diameters[0].item() == pytest.approx(0.172063, rel=0.01)

    def test_loader_equals_meta_files(self, ycbv_sample, real_objects):
        ds = YCBVideoDataset(ycbv_sample, objects=real_objects, load_depth=True, load_masks=True)
        assert len(ds) == 40 and ds.image_ids[0] == (0, 1) and ds.image_ids[-1] == (1, 20)
        for i in (0, 19, 20, 39):
            image, target = ds[i]
            video, frame = ds.image_ids[i]
            prefix = os.path.join(ycbv_sample, f"{video:04d}", f"{frame:06d}")
            meta = scipy.io.loadmat(prefix + "-meta.mat")
            assert image.shape == (3, 480, 640)
            rgb = cv2.imread(prefix + "-color.png")[..., ::-1]
            assert torch.equal((image * 255).round().to(torch.uint8).permute(1, 2, 0), torch.from_numpy(rgb.copy()))
            assert target["labels"].tolist() == meta["cls_indexes"].ravel().tolist()
            np.testing.assert_allclose(target["rotations"].numpy(), meta["poses"][:, :3].transpose(2, 0, 1), atol=1e-6)
            np.testing.assert_allclose(target["translations"].numpy(), meta["poses"][:, 3].T, rtol=1e-6)
            np.testing.assert_allclose(target["intrinsics"].numpy(), meta["intrinsic_matrix"], rtol=1e-6)
            raw = cv2.imread(prefix + "-depth.png", cv2.IMREAD_UNCHANGED)
            np.testing.assert_allclose(target["depth"].numpy(), raw / float(meta["factor_depth"].item()), rtol=1e-6)
            label = cv2.imread(prefix + "-label.png", cv2.IMREAD_UNCHANGED)
            for m, c in zip(target["masks"], target["labels"]):
                assert np.array_equal(m.numpy(), (label == int(c)).astype(np.uint8))
            assert (target["scene_id"], target["image_id"]) == (video, frame)

    def test_projected_points_land_in_label_mask(self, ycbv_sample, real_objects):
        ds = YCBVideoDataset(ycbv_sample, objects=real_objects, load_masks=True)
        checked = 0
        for i in range(0, len(ds), 3):
            _, target = ds[i]
            label = (target["masks"] * target["labels"][:, None, None]).amax(0).numpy()
            K = target["intrinsics"].double().numpy()
            for c, R, t in zip(target["labels"].tolist(), target["rotations"].double().numpy(),
                               target["translations"].double().numpy()):
                P = real_objects.points[c - 1].double().numpy() @ R.T + t
                visible, on_label = _label_agreement(P, K, label, c)
                if visible > 0.5:
                    assert on_label >= 0.9, (ds.image_ids[i], ds.classes[c - 1], on_label)
                    checked += 1
                    # Counter-check: 2 cm off, the same test fails (it has teeth).
                    _, off = _label_agreement(P + [0.02, 0.0, 0.0], K, label, c)
                    assert off < 0.9
        assert checked >= 40

    def test_label_boxes_match_box_files(self, ycbv_sample, real_objects):
        ds_label = YCBVideoDataset(ycbv_sample, objects=real_objects, box="label")
        ds_file = YCBVideoDataset(ycbv_sample, objects=real_objects, box="file")
        ious = []
        for i in range(0, len(ds_label), 2):
            a, b = ds_label[i][1], ds_file[i][1]
            assert a["labels"].tolist() == b["labels"].tolist()
            video, frame = ds_file.image_ids[i]
            with open(os.path.join(ycbv_sample, f"{video:04d}", f"{frame:06d}-box.txt")) as f:
                lines = [ln.split() for ln in f if ln.strip()]
            np.testing.assert_allclose(b["boxes"].numpy(), [[float(v) for v in ln[1:]] for ln in lines], atol=1e-4)
            for ba, bb in zip(a["boxes"], b["boxes"]):
                lt = torch.maximum(ba[:2], bb[:2])
                rb = torch.minimum(ba[2:], bb[2:])
                inter = (rb - lt).clamp(min=0).prod()
                area = lambda x: (x[2] - x[0]) * (x[3] - x[1])  # noqa: E731
                ious.append(float(inter / (area(ba) + area(bb) - inter)))
        ious = np.array(ious)
        # Label boxes are the visible extent, file boxes the projected model: equal up to occlusion.
        assert np.median(ious) > 0.97 and ious.min() > 0.75

    def test_data_subfolder_layout_and_image_sets(self, ycbv_sample, real_objects, tmp_path):
        os.makedirs(tmp_path / "data")
        for v in ("0000", "0001"):
            os.symlink(os.path.join(ycbv_sample, v), tmp_path / "data" / v)
        os.symlink(os.path.join(ycbv_sample, "models"), tmp_path / "models")
        os.makedirs(tmp_path / "image_sets")
        (tmp_path / "image_sets" / "keyframe.txt").write_text("0001/000005\ndata/0000/000002\n\n")
        ds = YCBVideoDataset(str(tmp_path), "image_sets/keyframe.txt", objects=real_objects)
        assert ds.image_ids == [(1, 5), (0, 2)]
        assert ds[0][1]["labels"].tolist() == [1, 2, 3, 5]
        ds = YCBVideoDataset(str(tmp_path), ["0000/000003"], objects=real_objects)
        assert ds.image_ids == [(0, 3)]


# ------------------------------------------------------------------------------ synthetic folder

SW, SH = 32, 24
SK = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])


def _write_frame(vdir, frame, cls, *, poses=None, K=SK, factor=10000.0, label_shape=(SH, SW), drop=()):
    prefix = os.path.join(vdir, f"{frame:06d}")
    cv2.imwrite(prefix + "-color.png", np.full((SH, SW, 3), 100, np.uint8))
    cv2.imwrite(prefix + "-depth.png", np.full((SH, SW), 5000, np.uint16))
    label = np.zeros(label_shape, np.uint8)
    for k, c in enumerate(cls):
        label[2 + 5 * k: 5 + 5 * k, 3 + 6 * k: 8 + 6 * k] = c
    cv2.imwrite(prefix + "-label.png", label)
    if poses is None:
        poses = np.stack([np.concatenate([np.eye(3), [[0.0], [0.0], [0.5]]], 1)] * len(cls), axis=2)
    meta = {"cls_indexes": np.array(cls, dtype=np.float64).reshape(-1, 1), "poses": poses,
            "intrinsic_matrix": K, "factor_depth": np.array([[factor]])}
    for key in drop:
        meta.pop(key)
    scipy.io.savemat(prefix + "-meta.mat", meta)
    with open(prefix + "-box.txt", "w") as f:
        for k, c in enumerate(cls):
            f.write(f"{['a_obj', 'b_obj', 'c_obj', 'd_obj'][c - 1]} {2.5 + 6 * k} 1.5 {7.5 + 6 * k} {4.5 + 5 * k}\n")


@pytest.fixture
def synthetic(tmp_path):
    root = tmp_path / "ycbv"
    for name in ("a_obj", "b_obj", "c_obj"):
        os.makedirs(root / "models" / name)
        pts = np.random.default_rng(len(name)).uniform(-0.03, 0.03, (50, 3))
        np.savetxt(root / "models" / name / "points.xyz", pts, fmt="%.6f")
    vdir = root / "data" / "0007"
    os.makedirs(vdir)
    _write_frame(str(vdir), 1, [1, 3])
    _write_frame(str(vdir), 2, [2])
    return str(root), str(vdir)


class TestSynthetic:
    def test_contents(self, synthetic):
        root, _ = synthetic
        ds = YCBVideoDataset(root, load_depth=True, load_masks=True)
        assert ds.classes == ["a_obj", "b_obj", "c_obj"] and len(ds) == 2
        image, target = ds[0]
        assert target["labels"].tolist() == [1, 3]
        assert target["boxes"].tolist() == [[2.5, 1.5, 7.5, 4.5], [8.5, 6.5, 13.5, 9.5]]
        assert target["depth"].allclose(torch.full((SH, SW), 0.5))
        assert target["masks"].shape == (2, SH, SW) and target["masks"].sum().item() == 30
        assert ds.objects.points.shape == (3, 50, 3) and not ds.objects.symmetric.any()

    def test_one_object_meta_is_squeezed_by_matlab(self, synthetic):
        root, vdir = synthetic
        _write_frame(vdir, 2, [2], poses=np.concatenate([np.eye(3), [[0.1], [0.0], [0.5]]], 1))
        _, target = YCBVideoDataset(root, ["0007/000002"])[0]
        assert target["translations"].tolist() == [[pytest.approx(0.1), 0.0, 0.5]]

    def test_invisible_object_dropped_with_label_boxes(self, synthetic):
        root, vdir = synthetic
        _write_frame(vdir, 2, [2])
        label = cv2.imread(os.path.join(vdir, "000002-label.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(os.path.join(vdir, "000002-label.png"), np.zeros_like(label))
        ds = YCBVideoDataset(root, ["0007/000002"])
        assert ds[0][1]["labels"].tolist() == []
        assert ds.report.filtered == {"no visible pixels": 1}
        assert YCBVideoDataset(root, ["0007/000002"], box="file")[0][1]["labels"].tolist() == [2]

    def test_missing_file(self, synthetic):
        root, vdir = synthetic
        os.remove(os.path.join(vdir, "000001-meta.mat"))
        with pytest.raises(FileNotFoundError, match=r"0007/000001-meta.mat: file not found"):
            YCBVideoDataset(root)
        with pytest.warns(RuntimeWarning, match="dropped 1"):
            ds = YCBVideoDataset(root, skip_invalid=True)
        assert ds.image_ids == [(7, 2)] and ds.report.invalid == {"missing file": 1}
        os.remove(os.path.join(vdir, "000002-depth.png"))
        YCBVideoDataset(root, ["0007/000002"])  # depth not needed
        with pytest.raises(FileNotFoundError, match=r"000002-depth.png: file not found"):
            YCBVideoDataset(root, ["0007/000002"], load_depth=True)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(drop=("poses",)), r"000001-meta.mat: missing field 'poses'"),
            (dict(poses=np.zeros((3, 4, 3))), r"field 'poses' must have shape \(3, 4, 2\)"),
            (dict(poses=np.stack([np.concatenate([2 * np.eye(3), np.ones((3, 1))], 1)] * 2, 2)),
             r"field 'poses'\[:, :3, 0\] is not a rotation"),
            (dict(K=np.zeros((3, 3))), r"intrinsic_matrix must have last row"),
            (dict(label_shape=(SH, SW + 1)), r"000001-label.png: label image is 33x24 but .* is 32x24"),
        ],
    )
    def test_bad_frame(self, synthetic, kwargs, match):
        root, vdir = synthetic
        _write_frame(vdir, 1, [1, 3], **kwargs)
        ds = YCBVideoDataset(root)
        with pytest.raises(ValueError, match=match):
            ds[0]
        ds = YCBVideoDataset(root, skip_invalid=True)
        with pytest.warns(RuntimeWarning, match="skipping item 0"):
            _, target = ds[0]
        assert target["image_id"] == 2 and ds.report.invalid == {"unreadable sample": 1}

    def test_class_index_outside_objects(self, synthetic):
        root, vdir = synthetic
        _write_frame(vdir, 1, [1, 4])
        with pytest.raises(ValueError, match=r"field 'cls_indexes' has class indices \[4\] that are not among the "
                                             r"objects' obj_ids \[1, 2, 3\]"):
            YCBVideoDataset(root)[0]

    def test_labels_follow_the_order_of_a_custom_object_set(self, synthetic):
        # A set of the same objects in another order (obj_ids are the class indices): labels are
        # positions in the set, obj_ids stay the class indices, file boxes are found by name.
        root, _ = synthetic
        objs = YCBVideoDataset(root).objects
        order = [2, 0, 1]  # c_obj, a_obj, b_obj
        custom = ObjectSet([objs.names[i] for i in order], objs.points[order], obj_ids=objs.obj_ids[order])
        for box in ("label", "file"):
            _, target = YCBVideoDataset(root, objects=custom, box=box)[0]  # classes 1 and 3
            assert target["obj_ids"].tolist() == [1, 3]
            assert target["labels"].tolist() == [2, 1]
            assert [custom.names[k - 1] for k in target["labels"].tolist()] == ["a_obj", "c_obj"]

    @pytest.mark.parametrize("where", ["rotation", "translation", "box"])
    def test_nan_in_a_pose_or_box_file_is_refused(self, synthetic, where):
        root, vdir = synthetic
        poses = np.stack([np.concatenate([np.eye(3), [[0.0], [0.0], [0.5]]], 1)] * 2, axis=2)
        if where == "rotation":
            poses[:, :3, 1] = np.nan  # max(nan, ...) compared as no error before
        elif where == "translation":
            poses[2, 3, 1] = np.nan
        _write_frame(vdir, 1, [1, 3], poses=poses)
        if where == "box":
            with open(os.path.join(vdir, "000001-box.txt"), "a") as f:
                f.write("b_obj nan 1 5 5\n")
        match = {"rotation": r"field 'poses'\[:, :3, 1\] is not a rotation matrix \(off by nan\)",
                 "translation": r"field 'poses'\[:, 3, 1\] \(a translation\) must be finite, instead got "
                                r"\[0.0, 0.0, nan\]",
                 "box": r"000001-box.txt: line 3 must be a finite box with x2 > x1 and y2 > y1, instead got 'b_obj nan"}
        with pytest.raises(ValueError, match=match[where]):
            YCBVideoDataset(root, box="file" if where == "box" else "label")[0]

    def test_a_transform_error_is_raised_not_skipped(self, synthetic):
        # skip_invalid skips unreadable files; a transform's error is the transform's (before, it
        # banned the frame for the rest of the run, a random transform's now and then).
        root, _ = synthetic

        def flaky(image, target):
            raise ValueError("this transform refuses the sample")

        ds = YCBVideoDataset(root, skip_invalid=True, transforms=flaky)
        with pytest.raises(ValueError, match="this transform refuses the sample"):
            ds[0]
        assert ds.report.invalid == {} and not ds._bad

    def test_a_colour_coded_label_image_is_refused(self, synthetic):
        # its first channel alone would merge or drop classes
        root, vdir = synthetic
        label = np.zeros((SH, SW, 3), np.uint8)
        label[2:5, 3:8] = (1, 0, 0)
        label[7:10, 9:14] = (1, 3, 0)
        cv2.imwrite(os.path.join(vdir, "000001-label.png"), label)
        with pytest.raises(ValueError, match=r"000001-label.png: a label/mask image must hold one value per pixel "
                                             r".*its colour channels differ, e.g. at row 2, column 3: BGR "
                                             r"\[1, 0, 0\]"):
            YCBVideoDataset(root)[0]
        grey = np.repeat(cv2.imread(os.path.join(vdir, "000002-label.png"), cv2.IMREAD_UNCHANGED)[..., None], 3, -1)
        cv2.imwrite(os.path.join(vdir, "000002-label.png"), grey)  # equal channels: read as one
        assert YCBVideoDataset(root, ["0007/000002"])[0][1]["labels"].tolist() == [2]

    def test_filtered_instances_are_counted_once_per_frame(self, synthetic):
        root, vdir = synthetic
        cv2.imwrite(os.path.join(vdir, "000002-label.png"), np.zeros((SH, SW), np.uint8))
        ds = YCBVideoDataset(root, ["0007/000002"])
        for _ in range(3):  # three epochs
            ds[0]
        assert ds.report.filtered == {"no visible pixels": 1}

    def test_depth_needs_factor(self, synthetic):
        root, vdir = synthetic
        _write_frame(vdir, 1, [1, 3], drop=("factor_depth",))
        YCBVideoDataset(root)[0]
        with pytest.raises(ValueError, match="missing field 'factor_depth'"):
            YCBVideoDataset(root, load_depth=True)[0]

    def test_box_file_without_the_class(self, synthetic):
        root, vdir = synthetic
        with open(os.path.join(vdir, "000001-box.txt"), "w") as f:
            f.write("a_obj 1 2 3 4\n")
        with pytest.raises(ValueError, match=r"000001-box.txt: no box for class 'c_obj'"):
            YCBVideoDataset(root, box="file")[0]
        with open(os.path.join(vdir, "000001-box.txt"), "w") as f:
            f.write("a_obj 1 2 3\n")
        with pytest.raises(ValueError, match=r"000001-box.txt: line 1 must be '<class> x1 y1 x2 y2'"):
            YCBVideoDataset(root, box="file")[0]

    def test_bad_image_set_and_options(self, synthetic):
        root, _ = synthetic
        match = r"image_set: line 2 must be 'VVVV/NNNNNN' or 'data_syn/NNNNNN', instead got '0007-000002'"
        with pytest.raises(ValueError, match=match):
            YCBVideoDataset(root, ["0007/000001", "0007-000002"])
        with pytest.raises(FileNotFoundError, match="keyframe.txt: image_set file not found"):
            YCBVideoDataset(root, "image_sets/keyframe.txt")
        with pytest.raises(ValueError, match="box must be 'label' or 'file'"):
            YCBVideoDataset(root, box="mask")

    def test_bad_models(self, synthetic):
        root, _ = synthetic
        with open(os.path.join(root, "models", "b_obj", "points.xyz"), "w") as f:
            f.write("0.1 0.2\n")
        with pytest.raises(ValueError, match=r"b_obj/points.xyz: expected lines of 3 numbers"):
            YCBVideoDataset(root)
        os.remove(os.path.join(root, "models", "b_obj", "points.xyz"))
        with pytest.raises(FileNotFoundError, match=r"b_obj/points.xyz: points file not found"):
            ycbv_objects(os.path.join(root, "models"))


# ------------------------------------------------------------------------------ data_syn


@pytest.fixture
def with_syn(synthetic):
    """The synthetic folder plus a flat ``data_syn/`` of two frames, without ``-box.txt`` files."""
    root, vdir = synthetic
    syn = os.path.join(root, "data_syn")
    os.makedirs(syn)
    _write_frame(syn, 5, [1, 2])
    _write_frame(syn, 12, [3], poses=np.concatenate([np.eye(3), [[0.1], [0.0], [0.5]]], 1))
    for frame in (5, 12):
        os.remove(os.path.join(syn, f"{frame:06d}-box.txt"))
    return root, syn


class TestDataSyn:
    def test_all_synthetic_frames(self, with_syn):
        root, _ = with_syn
        ds = YCBVideoDataset(root, "data_syn", load_depth=True, load_masks=True)
        assert YCBVideoDataset.SYN_SCENE_ID == -1
        assert ds.image_ids == [(-1, 5), (-1, 12)]
        image, target = ds[0]
        assert image.shape == (3, SH, SW)
        assert (target["scene_id"], target["image_id"]) == (-1, 5)
        assert target["labels"].tolist() == [1, 2]
        assert target["boxes"].tolist() == [[2.5, 1.5, 7.5, 4.5], [8.5, 6.5, 13.5, 9.5]]
        assert target["depth"].allclose(torch.full((SH, SW), 0.5))
        assert target["masks"].shape == (2, SH, SW) and target["masks"].sum().item() == 30
        _, target = ds[1]
        assert target["labels"].tolist() == [3] and target["image_id"] == 12
        assert target["translations"].tolist() == [[pytest.approx(0.1), 0.0, 0.5]]

    def test_none_reads_the_videos_only(self, with_syn):
        root, _ = with_syn
        assert YCBVideoDataset(root).image_ids == [(7, 1), (7, 2)]

    def test_synthetic_entries_mixed_with_video_frames(self, with_syn):
        root, _ = with_syn
        ds = YCBVideoDataset(root, ["data_syn/000012", "0007/000002", "data/0007/000001"])
        assert ds.image_ids == [(-1, 12), (7, 2), (7, 1)]
        assert ds[0][1]["labels"].tolist() == [3] and ds[0][1]["scene_id"] == -1
        assert ds[1][1]["labels"].tolist() == [2] and ds[1][1]["scene_id"] == 7
        os.makedirs(os.path.join(root, "image_sets"))
        with open(os.path.join(root, "image_sets", "mixed.txt"), "w") as f:
            f.write("data_syn/000005\n\n0007/000001\n")
        assert YCBVideoDataset(root, "image_sets/mixed.txt").image_ids == [(-1, 5), (7, 1)]

    def test_box_file_refused_for_synthetic_frames(self, with_syn):
        root, _ = with_syn
        match = (r"box must be 'label' for the frames of data_syn .*instead got box='file' "
                 r"\(image_set holds data_syn/000005\)")
        with pytest.raises(ValueError, match=match):
            YCBVideoDataset(root, "data_syn", box="file")
        with pytest.raises(ValueError, match=r"image_set holds data_syn/000012"):
            YCBVideoDataset(root, ["0007/000001", "data_syn/000012"], box="file", skip_invalid=True)
        # Video frames keep their box files.
        assert YCBVideoDataset(root, ["0007/000001"], box="file")[0][1]["boxes"].tolist()[0] == [2.5, 1.5, 7.5, 4.5]

    def test_missing_synthetic_files(self, with_syn):
        root, syn = with_syn
        os.remove(os.path.join(syn, "000012-meta.mat"))
        match = r"data_syn/000012-meta.mat: file not found \(frame data_syn/000012\)"
        with pytest.raises(FileNotFoundError, match=match):
            YCBVideoDataset(root, "data_syn")
        with pytest.warns(RuntimeWarning, match="dropped 1"):
            ds = YCBVideoDataset(root, "data_syn", skip_invalid=True)
        assert ds.image_ids == [(-1, 5)] and ds.report.invalid == {"missing file": 1}
        with pytest.raises(FileNotFoundError, match=r"data_syn/000099-color.png: file not found"):
            YCBVideoDataset(root, ["data_syn/000099"])
        for name in os.listdir(syn):
            os.remove(os.path.join(syn, name))
        with pytest.raises(FileNotFoundError, match=r"data_syn: no NNNNNN-color.png frames \(image_set='data_syn'\)"):
            YCBVideoDataset(root, "data_syn")
        os.rmdir(syn)
        with pytest.raises(FileNotFoundError, match=r"data_syn: folder not found \(image_set='data_syn'"):
            YCBVideoDataset(root, "data_syn")

    @pytest.mark.parametrize("entry", ["data_syn/abc", "data_syn/000005/x", "data/data_syn/000005", "data_syn"])
    def test_bad_synthetic_entries(self, with_syn, entry):
        root, _ = with_syn
        match = rf"image_set: line 1 must be 'VVVV/NNNNNN' or 'data_syn/NNNNNN', instead got '{entry}'"
        with pytest.raises(ValueError, match=match):
            YCBVideoDataset(root, [entry])

    def test_image_set_naming_a_folder(self, with_syn):
        root, _ = with_syn
        match = r"image_set must be a list file, 'data_syn' or a list of frames, instead got 'models', a folder"
        with pytest.raises(ValueError, match=match):
            YCBVideoDataset(root, "models")
