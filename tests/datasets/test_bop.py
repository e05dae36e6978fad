"""BOPDataset on a tiny BOP dataset written by bop_testdata.write_bop (fixture ``bopdata``)."""

from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

from torchvision_pose.datasets import BOPDataset, bop_bbox_to_xyxy, mask_to_box
from torchvision_pose.objects import ObjectSet


def _written(images, scene_id, im_id):
    return next(im for im in images if im.scene_id == scene_id and im.im_id == im_id)


def _copy(bop_dataset, tmp_path):
    root = str(tmp_path / "ds")
    shutil.copytree(bop_dataset[0], root)
    return root


def _edit_json(path, fn):
    with open(path) as f:
        data = json.load(f)
    fn(data)
    with open(path, "w") as f:
        json.dump(data, f)


class TestBoxConvention:
    def test_convention_pixel_edges(self):
        # A one-pixel object at (10, 20) has BOP bbox [10, 20, 0, 0] and covers [9.5, 10.5] x [19.5, 20.5].
        assert bop_bbox_to_xyxy(np.array([[10, 20, 0, 0]])).tolist() == [[9.5, 19.5, 10.5, 20.5]]

    def test_convention_counter_example_w_is_not_a_count(self):
        # bbox_visib = [x_min, y_min, x_max - x_min, y_max - y_min]: two columns 3 and 4 give w = 1,
        # and the box must end at the right edge of column 4 (4.5), not 3.5.
        m = np.zeros((8, 8), bool)
        m[2, 3:5] = True
        assert bop_bbox_to_xyxy(np.array([[3, 2, 1, 0]]))[0].tolist() == mask_to_box(m).tolist() == [2.5, 1.5, 4.5, 2.5]

    def test_boxes_are_mask_extents(self, bop_dataset, bop_objects):
        root, images = bop_dataset
        ds = BOPDataset(root, objects=bop_objects, load_masks=True)
        for (scene_id, im_id), (_, target) in zip(ds.image_ids, ds):
            for box, mask in zip(target["boxes"], target["masks"]):
                assert box.tolist() == mask_to_box(mask.numpy().astype(bool)).tolist()

    def test_full_box_of_truncated_object_extends_past_image(self, bop_dataset, bop_objects, bopdata):
        root, images = bop_dataset
        ds_full = BOPDataset(root, objects=bop_objects, box="full")
        ds_vis = BOPDataset(root, objects=bop_objects, box="visib")
        i = ds_full.image_ids.index((1, 1))
        full, vis = ds_full[i][1]["boxes"], ds_vis[i][1]["boxes"]
        inst = _written(images, 1, 1).instances[1]
        x, y, w, h = inst.bbox_obj
        assert full[1].tolist() == [x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5]
        assert full[1, 2] > bopdata.W - 0.5 and vis[1, 2] == bopdata.W - 0.5  # the visible part ends at the image edge

    def test_invalid_box_option(self, bop_dataset, bop_objects):
        with pytest.raises(ValueError, match="box must be 'visib' or 'full'"):
            BOPDataset(bop_dataset[0], objects=bop_objects, box="amodal")


class TestContent:
    def test_units_and_poses(self, bop_dataset, bop_objects, bopdata):
        root, images = bop_dataset
        ds = BOPDataset(root, objects=bop_objects, box="full")
        image, target = ds[0]
        written = _written(images, *ds.image_ids[0])
        assert image.shape == (3, bopdata.H, bopdata.W) and image.dtype == torch.float32
        assert 0.0 <= image.min() and image.max() <= 1.0
        np.testing.assert_allclose(target["intrinsics"].numpy(), bopdata.K, rtol=1e-6)
        for i, inst in enumerate(written.instances):
            np.testing.assert_allclose(target["translations"][i].numpy(), inst.t_mm / 1000.0, rtol=1e-6)
            np.testing.assert_allclose(target["rotations"][i].numpy(), inst.R, atol=1e-6)
            assert target["visib_fract"][i].item() == pytest.approx(inst.visib_fract)
        assert target["scene_id"] == 1 and target["image_id"] == 0
        for key, dtype in (("boxes", torch.float32), ("labels", torch.int64), ("rotations", torch.float32),
                           ("translations", torch.float32), ("intrinsics", torch.float32), ("obj_ids", torch.int64)):
            assert target[key].dtype == dtype, key

    def test_projected_model_lies_in_full_box(self, bop_dataset, bop_objects):
        # The model (metres) under the loaded pose (metres) projects inside the amodal box.
        root, _ = bop_dataset
        ds = BOPDataset(root, objects=bop_objects, box="full")
        for _, target in ds:
            Kt = target["intrinsics"].double()
            for box, label, R, t in zip(target["boxes"], target["labels"], target["rotations"], target["translations"]):
                X = bop_objects.points[label - 1].double() @ R.double().T + t.double()
                uv = X[:, :2] / X[:, 2:] * Kt.diagonal()[:2] + Kt[:2, 2]
                assert (uv[:, 0] >= box[0] - 0.6).all() and (uv[:, 0] <= box[2] + 0.6).all()
                assert (uv[:, 1] >= box[1] - 0.6).all() and (uv[:, 1] <= box[3] + 0.6).all()

    def test_masks_and_depth_scale(self, bop_dataset, bop_objects, bopdata):
        root, images = bop_dataset
        ds = BOPDataset(root, objects=bop_objects, load_masks=True, load_depth=True)
        for (scene_id, im_id), (_, target) in zip(ds.image_ids, ds):
            written = _written(images, scene_id, im_id)
            visible = [inst for inst in written.instances if inst.mask_visib.any()]
            assert target["masks"].dtype == torch.uint8
            assert target["masks"].shape == (len(visible), bopdata.H, bopdata.W)
            assert set(target["masks"].unique().tolist()) <= {0, 1}
            for m, inst in zip(target["masks"], visible):
                assert np.array_equal(m.numpy().astype(bool), inst.mask_visib)
            expected = written.depth_raw.astype(np.float64) * bopdata.DEPTH_SCALE / 1000.0
            np.testing.assert_allclose(target["depth"].numpy(), expected, rtol=1e-6)
            assert target["depth"].dtype == torch.float32

    def test_gray_jpeg_images(self, tmp_path, bopdata):
        root = str(tmp_path / "gray")
        images = bopdata.write_bop(root, scenes={4: [[(1, (0.0, 0.0, 500.0))]]}, gray_scene=4)
        ds = BOPDataset(root)
        image, _ = ds[0]
        assert image.shape == (3, bopdata.H, bopdata.W)
        assert torch.equal(image[0], image[1]) and torch.equal(image[1], image[2])
        expected = images[0].rgb[..., 0].astype(np.float32) / 255
        assert np.abs(image[0].numpy() - expected).max() < 0.05  # JPEG at quality 100

    def test_default_objects_from_models(self, bop_dataset):
        ds = BOPDataset(bop_dataset[0])
        assert ds.objects.obj_ids.tolist() == [1, 2, 5]
        assert ds.objects.symmetric.tolist() == [False, False, True]
        assert ds.objects.diameters[0].item() == pytest.approx(np.linalg.norm([40, 30, 20]) / 1000, rel=1e-5)

    def test_index_is_not_shared_with_items(self, bop_dataset, bop_objects, bopdata):
        ds = BOPDataset(bop_dataset[0], objects=bop_objects)
        _, t = ds[0]
        t["boxes"] += 100
        t["translations"] *= 0
        _, t2 = ds[0]
        assert t2["boxes"].max() < bopdata.W and t2["translations"].abs().sum() > 0


class TestLabels:
    def test_obj_id_mapping(self, bop_dataset, bop_objects):
        ds = BOPDataset(bop_dataset[0], objects=bop_objects)
        assert ds.obj_id_to_label == {1: 1, 2: 2, 5: 3}
        assert ds.label_to_obj_id == {1: 1, 2: 2, 3: 5}
        for _, target in ds:
            mapped = [ds.label_to_obj_id[int(lab)] for lab in target["labels"]]
            assert mapped == target["obj_ids"].tolist()

    def test_obj_ids_subset_relabels_and_reports(self, bop_dataset):
        ds = BOPDataset(bop_dataset[0], obj_ids=[5], num_points=32)
        assert ds.obj_id_to_label == {5: 1} and len(ds.objects) == 1
        labels = torch.cat([t["labels"] for _, t in ds])
        assert labels.tolist() == [1, 1, 1]
        assert ds.report.filtered["obj_id not in obj_ids"] == 6

    def test_objects_order_defines_labels(self, bop_dataset):
        objs = ObjectSet.from_bop_models(os.path.join(bop_dataset[0], "models"), obj_ids=[5, 1, 2], num_points=32)
        ds = BOPDataset(bop_dataset[0], objects=objs)
        assert ds.obj_id_to_label == {5: 1, 1: 2, 2: 3}
        _, target = ds[0]
        assert target["obj_ids"].tolist() == [1, 2, 5] and target["labels"].tolist() == [2, 3, 1]

    def test_obj_ids_must_be_in_objects(self, bop_dataset, bop_objects):
        with pytest.raises(ValueError, match=r"obj_ids \[7\] are not in objects.obj_ids"):
            BOPDataset(bop_dataset[0], objects=bop_objects, obj_ids=[1, 7])


class TestFiltering:
    def test_invisible_instances_are_dropped_and_counted(self, bop_dataset, bop_objects):
        ds = BOPDataset(bop_dataset[0], objects=bop_objects)
        assert ds.report.filtered == {"no visible pixels": 1}
        assert ds.report.num_images == 4 and ds.report.num_instances == 8
        _, target = ds[ds.image_ids.index((1, 2))]
        assert target["obj_ids"].tolist() == [2]

    def test_min_visib_fract(self, bop_dataset, bop_objects):
        root, images = bop_dataset
        ds = BOPDataset(root, objects=bop_objects, min_visib_fract=0.5)
        kept = torch.cat([t["visib_fract"] for _, t in ds])
        assert (kept >= 0.5).all()
        n_low = sum(1 for im in images for i in im.instances if 0 < i.visib_fract < 0.5)
        assert n_low == 2
        assert ds.report.filtered["visib_fract < min_visib_fract"] == n_low
        assert ds.report.num_instances == 8 - n_low

    def test_min_visib_fract_range(self, bop_dataset, bop_objects):
        with pytest.raises(ValueError, match="min_visib_fract"):
            BOPDataset(bop_dataset[0], objects=bop_objects, min_visib_fract=1.5)

    def test_targets_file(self, bop_dataset, bop_objects, tmp_path):
        root = _copy(bop_dataset, tmp_path)
        targets = [{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1},
                   {"scene_id": 1, "im_id": 0, "obj_id": 5, "inst_count": 1},
                   {"scene_id": 3, "im_id": 0, "obj_id": 1, "inst_count": 1}]
        with open(os.path.join(root, "test_targets_bop19.json"), "w") as f:
            json.dump(targets, f)
        ds = BOPDataset(root, objects=bop_objects, targets_file="test_targets_bop19.json")
        assert ds.image_ids == [(1, 0), (3, 0)]
        assert ds[0][1]["obj_ids"].tolist() == [2, 5]
        assert ds[1][1]["obj_ids"].tolist() == [1]
        assert ds.report.filtered["image not in targets_file"] == 2
        assert ds.report.filtered["object not in targets_file"] == 2

    def test_targets_file_naming_a_missing_image(self, bop_dataset, bop_objects, tmp_path):
        root = _copy(bop_dataset, tmp_path)
        path = os.path.join(root, "targets.json")
        with open(path, "w") as f:
            json.dump([{"scene_id": 1, "im_id": 9, "obj_id": 1, "inst_count": 1}], f)
        with pytest.raises(ValueError, match=r"scene_id 1 im_id 9 is not in .*scene_gt.json"):
            BOPDataset(root, objects=bop_objects, targets_file=path)
        with pytest.raises(ValueError, match=r"targets.json: target 0 field 'obj_id'"):
            with open(path, "w") as f:
                json.dump([{"scene_id": 1, "im_id": 0, "obj_id": "one"}], f)
            BOPDataset(root, objects=bop_objects, targets_file=path)


class TestBadInput:
    def test_missing_root_and_split(self, tmp_path, bop_dataset, bop_objects):
        with pytest.raises(FileNotFoundError, match="dataset root folder not found"):
            BOPDataset(str(tmp_path / "nope"), objects=bop_objects)
        match = r"train_pbr: split folder not found; folders in root: \['models', 'test'\]"
        with pytest.raises(FileNotFoundError, match=match):
            BOPDataset(bop_dataset[0], "train_pbr", objects=bop_objects)

    def test_missing_models(self, tmp_path, bop_dataset):
        root = _copy(bop_dataset, tmp_path)
        shutil.rmtree(os.path.join(root, "models"))
        with pytest.raises(FileNotFoundError, match="models_info.json"):
            BOPDataset(root)

    def test_missing_scene_file(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        os.remove(os.path.join(root, "test", "000003", "scene_gt_info.json"))
        with pytest.raises(FileNotFoundError, match=r"000003/scene_gt_info.json: file not found"):
            BOPDataset(root, objects=bop_objects)
        with pytest.warns(RuntimeWarning, match="skip_invalid=True dropped 1"):
            ds = BOPDataset(root, objects=bop_objects, skip_invalid=True)
        assert ds.report.invalid == {"missing scene file": 1} and len(ds) == 3
        assert "scene_gt_info.json" in ds.report.examples["missing scene file"][0]
        assert "dropped as invalid 1: missing scene file" in str(ds.report)

    def test_malformed_json(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        with open(os.path.join(root, "test", "000001", "scene_gt.json"), "w") as f:
            f.write('{"0": [{"obj_id": 1,')
        with pytest.raises(ValueError, match=r"000001/scene_gt.json: malformed JSON"):
            BOPDataset(root, objects=bop_objects)
        with pytest.warns(RuntimeWarning):
            ds = BOPDataset(root, objects=bop_objects, skip_invalid=True)
        assert ds.image_ids == [(3, 0)] and ds.report.invalid["malformed scene file"] == 1

    def test_a_transform_error_is_raised_not_skipped(self, bop_dataset, bop_objects):
        # skip_invalid skips unreadable files, not a transform's refusal (which banned the image
        # for the rest of the run before).
        def refuses(image, target):
            raise ValueError("this transform refuses the sample")

        ds = BOPDataset(bop_dataset[0], objects=bop_objects, skip_invalid=True, transforms=refuses)
        with pytest.raises(ValueError, match="this transform refuses the sample"):
            ds[0]
        assert not ds._bad and "unreadable sample" not in ds.report.invalid

    def test_obj_id_without_model(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        _edit_json(os.path.join(root, "test", "000003", "scene_gt.json"), lambda d: d["0"][0].update(obj_id=7))
        match = r"000003/scene_gt.json: image 0 instance 0 has obj_id 7, which has no model"
        with pytest.raises(ValueError, match=match):
            BOPDataset(root, objects=bop_objects)
        with pytest.warns(RuntimeWarning):
            ds = BOPDataset(root, objects=bop_objects, skip_invalid=True)
        assert ds.report.invalid == {"obj_id without model": 1}
        assert ds[ds.image_ids.index((3, 0))][1]["obj_ids"].tolist() == [5]

    def test_malformed_instance_fields(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        path = os.path.join(root, "test", "000003", "scene_gt.json")
        _edit_json(path, lambda d: d["0"][0].update(cam_t_m2c=[1.0, 2.0]))
        with pytest.raises(ValueError, match=r"instance 0 field 'cam_t_m2c' must be 3 finite numbers"):
            BOPDataset(root, objects=bop_objects)
        _edit_json(path, lambda d: d["0"][0].update(cam_t_m2c=[1.0, 2.0, 500.0], cam_R_m2c=[2, 0, 0, 0, 1, 0, 0, 0, 1]))
        with pytest.raises(ValueError, match=r"field 'cam_R_m2c' is not a rotation matrix"):
            BOPDataset(root, objects=bop_objects)
        info = os.path.join(root, "test", "000003", "scene_gt_info.json")
        _edit_json(path, lambda d: d["0"][0].update(cam_R_m2c=[1, 0, 0, 0, 1, 0, 0, 0, 1]))
        _edit_json(info, lambda d: d["0"][0].pop("visib_fract"))
        with pytest.raises(ValueError, match=r"scene_gt_info.json: image 0 instance 0 field 'visib_fract'"):
            BOPDataset(root, objects=bop_objects)
        _edit_json(info, lambda d: d["0"].pop())
        with pytest.raises(ValueError, match=r"scene_gt_info.json: image 0 must list one entry per instance"):
            BOPDataset(root, objects=bop_objects)

    def test_bad_camera_entry(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        path = os.path.join(root, "test", "000003", "scene_camera.json")
        _edit_json(path, lambda d: d["0"].update(cam_K=[1, 2, 3]))
        with pytest.raises(ValueError, match=r"scene_camera.json: image 0 field 'cam_K' must be 9 finite numbers"):
            BOPDataset(root, objects=bop_objects)
        _edit_json(path, lambda d: d["0"].update(cam_K=[0, 0, 40, 0, 150, 30, 0, 0, 1]))
        with pytest.raises(ValueError, match=r"scene_camera.json: image 0: cam_K must have positive focal lengths"):
            BOPDataset(root, objects=bop_objects)

    def test_depth_without_scale(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        _edit_json(os.path.join(root, "test", "000003", "scene_camera.json"), lambda d: d["0"].pop("depth_scale"))
        BOPDataset(root, objects=bop_objects)  # fine without depth
        match = r"scene_camera.json: image 0 field 'depth_scale' must be a positive number"
        with pytest.raises(ValueError, match=match):
            BOPDataset(root, objects=bop_objects, load_depth=True)
        with pytest.warns(RuntimeWarning):
            ds = BOPDataset(root, objects=bop_objects, load_depth=True, skip_invalid=True)
        assert ds.report.invalid == {"missing depth_scale": 1} and len(ds) == 3

    def test_missing_image_depth_and_mask_files(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        scene = os.path.join(root, "test", "000001")
        os.remove(os.path.join(scene, "rgb", "000001.png"))
        os.remove(os.path.join(scene, "depth", "000002.png"))
        os.remove(os.path.join(scene, "mask_visib", "000000_000001.png"))
        with pytest.raises(FileNotFoundError, match=r"000001/rgb: no image file for image 1"):
            BOPDataset(root, objects=bop_objects)
        with pytest.raises(FileNotFoundError, match=r"mask_visib/000000_000001.png: mask file not found"):
            BOPDataset(root, objects=bop_objects, load_masks=True, skip_invalid=False, obj_ids=[1, 2, 5],
                       targets_file=_targets(root, [(1, 0, 2)]))
        with pytest.warns(RuntimeWarning):
            ds = BOPDataset(root, objects=bop_objects, load_masks=True, load_depth=True, skip_invalid=True)
        assert ds.report.invalid == {"missing image file": 1, "missing depth file": 1, "missing mask file": 1}
        assert ds.image_ids == [(3, 0)]

    def test_image_size_disagrees_with_camera_json(self, tmp_path, bop_dataset, bop_objects, bopdata):
        W, H = bopdata.W, bopdata.H
        root = _copy(bop_dataset, tmp_path)
        path = os.path.join(root, "test", "000003", "rgb", "000000.png")
        cv2.imwrite(path, np.zeros((H, W + 2, 3), np.uint8))
        ds = BOPDataset(root, objects=bop_objects)
        i = ds.image_ids.index((3, 0))
        match = rf"000000.png: image is {W + 2}x{H} .*camera.json gives width={W}, height={H}"
        with pytest.raises(ValueError, match=match):
            ds[i]
        BOPDataset(root, objects=bop_objects, check_image_size=False)[i]  # the check can be turned off
        _edit_json(os.path.join(root, "camera.json"), lambda d: d.update(width=W + 2))
        ds = BOPDataset(root, objects=bop_objects, load_depth=True)
        match = rf"depth/000000.png: depth image is {W}x{H} but its colour image .* is {W + 2}x{H}"
        with pytest.raises(ValueError, match=match):
            ds[i]

    def test_unreadable_image_skipped_at_load(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        with open(os.path.join(root, "test", "000001", "rgb", "000000.png"), "wb") as f:
            f.write(b"not a png")
        ds = BOPDataset(root, objects=bop_objects)
        with pytest.raises(ValueError, match=r"rgb/000000.png: cannot decode image"):
            ds[0]
        ds = BOPDataset(root, objects=bop_objects, skip_invalid=True)
        with pytest.warns(RuntimeWarning, match="skipping item 0"):
            _, target = ds[0]
        assert (target["scene_id"], target["image_id"]) == (1, 1)
        assert ds.report.invalid == {"unreadable sample": 1}
        _, again = ds[0]  # known bad: no second warning, same replacement
        assert again["image_id"] == 1 and ds.report.invalid == {"unreadable sample": 1}

    def test_malformed_camera_json(self, tmp_path, bop_dataset, bop_objects):
        root = _copy(bop_dataset, tmp_path)
        _edit_json(os.path.join(root, "camera.json"), lambda d: d.update(width="96"))
        with pytest.raises(ValueError, match=r"camera.json: field 'width' must be a positive integer"):
            BOPDataset(root, objects=bop_objects)

    def test_index_out_of_range(self, bop_dataset, bop_objects):
        ds = BOPDataset(bop_dataset[0], objects=bop_objects)
        with pytest.raises(IndexError):
            ds[len(ds)]
        assert ds[-1][1]["scene_id"] == 3


def _targets(root, entries):
    path = os.path.join(root, "targets_tmp.json")
    with open(path, "w") as f:
        json.dump([{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": 1} for s, i, o in entries], f)
    return path


class TestReadsRenderedDatasets:
    """The project's own BOP writer (torchvision_pose.render) and this reader agree."""

    def test_boxes_masks_depth_of_a_rendered_split(self, tmp_path):
        try:
            from torchvision_pose.render import demo_meshes
            from torchvision_pose.render.synth import generate_bop_dataset
        except ImportError as e:
            pytest.skip(f"torchvision_pose.render is not importable here ({e})")
        K = [[150.0, 0, 47.5], [0, 150.0, 35.5], [0, 0, 1]]
        generate_bop_dataset(tmp_path, demo_meshes(), num_images=2, K=K, width=96, height=72,
                             backend="raycast", progress=False)
        ds = BOPDataset(tmp_path, "train_pbr", load_masks=True, load_depth=True, num_points=256)
        assert len(ds) == 2 and ds.report.num_instances >= 2
        for _, target in ds:
            for box, mask, t in zip(target["boxes"], target["masks"], target["translations"]):
                assert box.tolist() == mask_to_box(mask.numpy().astype(bool)).tolist()
                # Depth (metres) on the object is within its size of its centre's depth.
                depth = target["depth"][mask.bool()]
                assert (depth - t[2]).abs().median() < 0.1


# ------------------------------------------------------------------------------ multi-sensor layout


def _write_multi_sensor(base, write_bop, bopdata):
    """A two-sensor dataset: the per-scene files of two write_bop datasets (different poses and
    pixels), renamed ``<name>_cam1`` and ``<name>_cam2`` in one set of scene folders. Returns
    ``(root, {sensor: written images})``."""
    written = {"cam1": write_bop(str(base / "a"), seed=0), "cam2": write_bop(str(base / "b"), seed=1, gray_scene=3)}
    root = base / "ms"
    shutil.copytree(base / "a" / "models", root / "models")
    for sensor, src in (("cam1", base / "a"), ("cam2", base / "b")):
        for scene in os.listdir(src / "test"):
            for name in os.listdir(src / "test" / scene):  # files and folders: scene_gt.json, rgb, ...
                stem, ext = os.path.splitext(name)
                os.renames(src / "test" / scene / name, root / "test" / scene / f"{stem}_{sensor}{ext}")
    shutil.copy(base / "a" / "camera.json", root / "camera_cam1.json")
    # A camera.json of another sensor and size: it must not be used for cam1 or cam2.
    with open(root / "camera.json", "w") as f:
        json.dump({"width": bopdata.W + 5, "height": bopdata.H}, f)
    return str(root), written


@pytest.fixture(scope="module")
def multi_sensor(tmp_path_factory, bopdata):
    """``(root, {sensor: written images})`` of a two-sensor dataset (do not modify; copy it)."""
    return _write_multi_sensor(tmp_path_factory.mktemp("multi_sensor"), bopdata.write_bop, bopdata)


class TestSensor:
    def test_each_sensor_reads_its_own_files(self, multi_sensor, bop_objects, bopdata):
        root, written = multi_sensor
        first_R = {}
        for sensor, images in written.items():
            ds = BOPDataset(root, objects=bop_objects, sensor=sensor, load_masks=True, load_depth=True)
            assert ds.sensor == sensor and f"sensor={sensor!r}" in repr(ds)
            assert ds.image_ids == [(1, 0), (1, 1), (1, 2), (3, 0)]
            assert ds.report.num_instances == 8 and ds.report.filtered == {"no visible pixels": 1}
            for (scene_id, im_id), (image, target) in zip(ds.image_ids, ds):
                im = _written(images, scene_id, im_id)
                visible = [inst for inst in im.instances if inst.mask_visib.any()]
                np.testing.assert_allclose(target["rotations"].numpy(), np.stack([i.R for i in visible]), atol=1e-6)
                np.testing.assert_allclose(target["translations"].numpy(),
                                           np.stack([i.t_mm for i in visible]) / 1000.0, rtol=1e-6)
                assert np.array_equal(target["masks"].numpy().astype(bool), np.stack([i.mask_visib for i in visible]))
                np.testing.assert_allclose(target["depth"].numpy(),
                                           im.depth_raw * bopdata.DEPTH_SCALE / 1000.0, rtol=1e-6)
                if sensor == "cam2" and scene_id == 3:  # gray_cam2/: one channel, replicated
                    assert torch.equal(image[0], image[1]) and torch.equal(image[1], image[2])
                else:
                    assert torch.equal((image * 255).round().to(torch.uint8).permute(1, 2, 0),
                                       torch.from_numpy(im.rgb))
            first_R[sensor] = ds[0][1]["rotations"]
        # The two sensors' files differ, so each comparison above could only pass with its own files.
        assert not torch.allclose(first_R["cam1"], first_R["cam2"], atol=1e-3)

    def test_camera_file_of_the_sensor(self, multi_sensor, bop_objects):
        root, _ = multi_sensor
        ds = BOPDataset(root, objects=bop_objects, sensor="cam1")
        assert ds.camera_file == os.path.join(root, "camera_cam1.json") and ds.image_size == (96, 72)
        ds[0]
        ds = BOPDataset(root, objects=bop_objects, sensor="cam2")  # no camera_cam2.json; camera.json is not its
        assert ds.camera_file is None
        ds[0]
        ds = BOPDataset(root, objects=bop_objects, sensor="cam2", camera_file="camera.json")
        with pytest.raises(ValueError, match=r"image is 96x72 .*camera.json gives width=101"):
            ds[0]

    def test_unknown_sensor_lists_the_sensors(self, multi_sensor, bop_objects, bop_dataset):
        root, _ = multi_sensor
        match = (r"sensor must be one of the sensors of .*test/000001, \['cam1', 'cam2'\] \(from its "
                 r"scene_camera_<sensor>.json files\), instead got 'cam3'")
        with pytest.raises(ValueError, match=match):
            BOPDataset(root, objects=bop_objects, sensor="cam3")
        with pytest.raises(ValueError, match=match):  # a bad argument, not a broken scene
            BOPDataset(root, objects=bop_objects, sensor="cam3", skip_invalid=True)
        match = r"sensors of .*test/000001, \[\] .*pass sensor=None\), instead got 'cam1'"
        with pytest.raises(ValueError, match=match):
            BOPDataset(bop_dataset[0], objects=bop_objects, sensor="cam1")

    def test_no_sensor_on_a_multi_sensor_dataset(self, multi_sensor, bop_objects):
        root, _ = multi_sensor
        match = (r"000001/scene_camera.json: file not found \(the scene has per-sensor files for sensors "
                 r"\['cam1', 'cam2'\]; pass sensor=\)")
        with pytest.raises(FileNotFoundError, match=match):
            BOPDataset(root, objects=bop_objects)

    @pytest.mark.parametrize("sensor, error, match", [
        ("", ValueError, r"sensor must be a non-empty sensor name without path separators .*instead got ''"),
        ("cam1/../cam2", ValueError, r"without path separators .*instead got 'cam1/../cam2'"),
        ("cam1\\x", ValueError, r"without path separators"),
        (1, TypeError, r"sensor must be a str or None, instead got int"),
    ], ids=["empty", "slash", "backslash", "not_a_str"])
    def test_bad_sensor_argument(self, multi_sensor, bop_objects, sensor, error, match):
        with pytest.raises(error, match=match):
            BOPDataset(multi_sensor[0], objects=bop_objects, sensor=sensor)

    def test_scene_missing_the_sensor_files(self, multi_sensor, bop_objects, tmp_path):
        root = str(tmp_path / "ms")
        shutil.copytree(multi_sensor[0], root)
        os.remove(os.path.join(root, "test", "000003", "scene_gt_cam2.json"))
        shutil.rmtree(os.path.join(root, "test", "000001", "mask_visib_cam2"))
        with pytest.raises(FileNotFoundError, match=r"000003/scene_gt_cam2.json: file not found$"):
            BOPDataset(root, objects=bop_objects, sensor="cam2")
        with pytest.warns(RuntimeWarning):
            ds = BOPDataset(root, objects=bop_objects, sensor="cam2", skip_invalid=True)
        assert ds.image_ids == [(1, 0), (1, 1), (1, 2)] and ds.report.invalid == {"missing scene file": 1}
        with pytest.raises(FileNotFoundError, match=r"000001/mask_visib_cam2/000000_000000.png: mask file not found"):
            BOPDataset(root, objects=bop_objects, sensor="cam2", load_masks=True)
        assert len(BOPDataset(root, objects=bop_objects, sensor="cam1", load_masks=True)) == 4  # cam1 is whole
