import json
import math
import os
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from torchvision_pose.cli import main
from torchvision_pose.render import demo_meshes, generate_bop_dataset

W, H = 160, 120
K = [[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]]
NUM = 4
SETTINGS = dict(num_images=NUM, K=K, width=W, height=H, seed=3, objects_per_image=(2, 4), progress=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    result = generate_bop_dataset(out, demo_meshes(), **SETTINGS)
    return out, result


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and not p.name.startswith("tvpose_synth_")}


def _json(path):
    return json.loads(Path(path).read_text())


def _project(vertices_mm, R, t_mm):
    uv, _ = cv2.projectPoints(vertices_mm, cv2.Rodrigues(R)[0], t_mm, np.asarray(K), None)
    return uv.reshape(-1, 2)


class TestLayout:
    def test_files_complete(self, dataset):
        root, result = dataset
        assert result.num_rendered == NUM and result.num_skipped == 0
        assert result.backend in ("gl", "raycast")
        cam = _json(root / "camera.json")
        assert cam == {"cx": 79.5, "cy": 59.5, "depth_scale": 0.1, "fx": 200.0, "fy": 200.0, "height": H, "width": W}
        info = _json(root / "models" / "models_info.json")
        assert sorted(info, key=int) == [str(i) for i in range(1, 7)]
        for obj_id, entry in info.items():
            assert (root / "models" / f"obj_{int(obj_id):06d}.ply").is_file()
            assert {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"} <= set(entry)
            assert 100 < entry["diameter"] < 200  # millimetres
        assert info["6"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
        assert "symmetries_continuous" not in info["1"]

        scene = root / "train_pbr" / "000000"
        gt, cams, ginfo = (_json(scene / f"{n}.json") for n in ("scene_gt", "scene_camera", "scene_gt_info"))
        assert sorted(gt, key=int) == sorted(cams, key=int) == sorted(ginfo, key=int) == [str(i) for i in range(NUM)]
        assert not (scene / ".tvpose_parts").exists()
        for im in gt:
            assert len(gt[im]) == len(ginfo[im]) and 1 <= len(gt[im]) <= 4
            assert cams[im]["cam_K"] == sum(K, []) and cams[im]["depth_scale"] == 0.1
            assert len(cams[im]["cam_R_w2c"]) == 9 and len(cams[im]["cam_t_w2c"]) == 3
            rgb = cv2.imread(str(scene / "rgb" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
            assert depth.shape == (H, W) and depth.dtype == np.uint16 and depth.max() > 0
            for k, (g, inf) in enumerate(zip(gt[im], ginfo[im])):
                assert set(g) == {"cam_R_m2c", "cam_t_m2c", "obj_id"} and 1 <= g["obj_id"] <= 6
                R = np.asarray(g["cam_R_m2c"]).reshape(3, 3)
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
                assert set(inf) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}
                mask = cv2.imread(str(scene / "mask" / f"{int(im):06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                visib = cv2.imread(str(scene / "mask_visib" / f"{int(im):06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert mask.shape == visib.shape == (H, W) and set(np.unique(mask)) <= {0, 255}
                assert not (visib & ~mask).any()  # visible part of the silhouette
                assert inf["px_count_visib"] == int((visib > 0).sum())
                assert inf["px_count_valid"] == int((mask > 0).sum())  # synthetic depth is dense
                assert inf["px_count_all"] >= int((mask > 0).sum())
                assert inf["visib_fract"] == pytest.approx(inf["px_count_visib"] / max(inf["px_count_all"], 1))

    def test_some_occlusion_and_visibility(self, dataset):
        root, _ = dataset
        ginfo = _json(root / "train_pbr" / "000000" / "scene_gt_info.json")
        fr = [i["visib_fract"] for im in ginfo.values() for i in im]
        assert max(fr) == 1.0 and np.mean(fr) > 0.5

    def test_object_set(self, dataset):
        _, result = dataset
        assert result.objects.names[-1] == "can" and bool(result.objects.symmetric[-1])
        assert result.objects.obj_ids.tolist() == list(range(1, 7))


class TestGroundTruthProjects:
    def test_poses_project_onto_masks(self, dataset):
        root, _ = dataset
        scene = root / "train_pbr" / "000000"
        gt = _json(scene / "scene_gt.json")
        ginfo = _json(scene / "scene_gt_info.json")
        depth_scale = _json(scene / "scene_camera.json")["0"]["depth_scale"]
        models = {i: trimesh.load(root / "models" / f"obj_{i:06d}.ply", process=False) for i in range(1, 7)}
        checked = 0
        for im, gts in gt.items():
            depth = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED) * depth_scale
            for k, g in enumerate(gts):
                R = np.asarray(g["cam_R_m2c"]).reshape(3, 3)
                t = np.asarray(g["cam_t_m2c"])
                v = np.asarray(models[g["obj_id"]].vertices, np.float64)
                uv = _project(v, R, t)
                mask = cv2.imread(str(scene / "mask" / f"{int(im):06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                visib = cv2.imread(str(scene / "mask_visib" / f"{int(im):06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                # every silhouette pixel lies in the projected hull of the model (1 px slack)
                hull = np.zeros((H, W), np.uint8)
                cv2.fillConvexPoly(hull, np.round(cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)).astype(np.int32), 1)
                hull = cv2.dilate(hull, np.ones((3, 3), np.uint8)) > 0
                assert not (mask & ~hull).any()
                # bbox_obj (BOP: x, y, w = x_max - x_min) is the projection's ceil/floor box, +-1 px,
                # clipped neither to the image nor by occlusion
                x, y, w, h = ginfo[im][k]["bbox_obj"]
                expected = [math.ceil(uv[:, 0].min()), math.ceil(uv[:, 1].min()),
                            math.floor(uv[:, 0].max()), math.floor(uv[:, 1].max())]
                if ginfo[im][k]["px_count_visib"] > 0:
                    np.testing.assert_allclose([x, y, x + w, y + h], expected, atol=1)
                # where the object is visible, the depth image is the model's depth there
                Xc = v @ R.T + t
                if visib.any():
                    d = depth[visib]
                    assert d.min() >= Xc[:, 2].min() - 1.0 and d.max() <= Xc[:, 2].max() + 1.0
                checked += 1
        assert checked >= NUM * 2


class TestDeterminismAndResume:
    def test_workers_do_not_change_output(self, dataset, tmp_path):
        root, _ = dataset
        other = tmp_path / "ds2"
        r = generate_bop_dataset(other, demo_meshes(), workers=2, **SETTINGS)
        assert r.num_rendered == NUM
        assert _files(other) == _files(root)

    def test_resume_skips_finished(self, dataset, tmp_path):
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        scene = copy / "train_pbr" / "000000"
        # an interrupted run: image 3 never finished
        for name in ("scene_gt", "scene_camera", "scene_gt_info"):
            d = _json(scene / f"{name}.json")
            del d["3"]
            (scene / f"{name}.json").write_text(json.dumps(d))
        (scene / "rgb" / "000003.png").unlink()
        r = generate_bop_dataset(copy, demo_meshes(), **SETTINGS)
        assert (r.num_rendered, r.num_skipped) == (1, NUM - 1)
        assert _files(copy) == _files(root)
        # asking for more images adds only the new ones
        r = generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": NUM + 1})
        assert (r.num_rendered, r.num_skipped) == (1, NUM)
        # fresh regeneration
        r = generate_bop_dataset(copy, demo_meshes(), resume=False, **SETTINGS)
        assert (r.num_rendered, r.num_skipped) == (NUM, 0)
        assert len(_json(scene / "scene_gt.json")) == NUM

    def test_the_manifest_records_the_resolved_backend_and_a_resume_with_another_warns(self, tmp_path, require_gl):
        # "auto" picks GL where a context opens and ray casting elsewhere: a split resumed on
        # another machine would mix the two unnoticed.
        out = tmp_path / "ds"
        kw = {**SETTINGS, "num_images": 2}
        r = generate_bop_dataset(out, demo_meshes(), backend="raycast", **{**kw, "num_images": 1})
        manifest = out / "tvpose_synth_train_pbr.json"
        assert r.backend == "raycast" and _json(manifest)["rendered_with"] == ["raycast"]
        with pytest.warns(RuntimeWarning, match=r"the 'train_pbr' split's 1 earlier images were rendered with "
                                                r"raycast, the 1 new ones with gl: masks and depth may differ"):
            r = generate_bop_dataset(out, demo_meshes(), backend="gl", **kw)
        assert (r.backend, r.num_rendered) == ("gl", 1) and _json(manifest)["rendered_with"] == ["gl", "raycast"]
        # Complete: nothing rendered; the result names what the manifest holds, one backend or the
        # requested one for a mix.
        assert generate_bop_dataset(out, demo_meshes(), **kw).backend == "auto"
        r = generate_bop_dataset(tmp_path / "one", demo_meshes(), backend="raycast", **kw)
        assert generate_bop_dataset(tmp_path / "one", demo_meshes(), **kw).backend == "raycast"
        # The same backend again: no warning, the record unchanged.
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            generate_bop_dataset(tmp_path / "one", demo_meshes(), backend="raycast", **{**kw, "num_images": 3})
        assert _json(tmp_path / "one" / "tvpose_synth_train_pbr.json")["rendered_with"] == ["raycast"]

    def test_a_render_stopped_halfway_records_its_renderer(self, tmp_path, monkeypatch):
        # Its finished images are kept for the resume: which renderer drew them must be kept too.
        from torchvision_pose.render import synth

        real, calls = synth._save_record, []

        def crash_on_the_second(split_dir, rec):
            calls.append(rec)
            if len(calls) == 2:
                raise OSError(28, "No space left on device")
            real(split_dir, rec)

        monkeypatch.setattr(synth, "_save_record", crash_on_the_second)
        with pytest.raises(OSError, match="No space left"):
            generate_bop_dataset(tmp_path / "ds", demo_meshes(), backend="raycast", **{**SETTINGS, "num_images": 3})
        assert _json(tmp_path / "ds" / "tvpose_synth_train_pbr.json")["rendered_with"] == ["raycast"]

    def test_a_complete_split_is_resumed_without_writing_anything(self, dataset, tmp_path):
        # Every rank of a training run checks its data this way; a read-only copy must do.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        stamps = {p: p.stat().st_mtime_ns for p in copy.rglob("*")}
        for p in [*copy.rglob("*"), copy]:
            os.utime(p, ns=(1, 1))
        r = generate_bop_dataset(copy, demo_meshes(), **SETTINGS)
        assert (r.num_rendered, r.num_skipped) == (0, NUM)
        assert sorted(copy.rglob("*")) == sorted(stamps)  # no file added
        # None rewritten, and no folder's entries changed: not even a write probe made and removed
        # (which a read-only mount refuses; this test runs as any user, so it cannot make one).
        assert all(p.stat().st_mtime_ns == 1 for p in [*copy.rglob("*"), copy])

    def test_a_regeneration_removes_scene_folders_only(self, dataset, tmp_path):
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        (copy / "train_pbr" / "0_notes.txt").write_text("a user's file beside the scenes")
        r = generate_bop_dataset(copy, demo_meshes(), resume=False, **{**SETTINGS, "num_images": 1})
        assert r.num_rendered == 1 and (copy / "train_pbr" / "0_notes.txt").is_file()

    def test_a_regeneration_that_cannot_remove_the_old_scenes_stops(self, dataset, tmp_path, monkeypatch):
        # Old images left in place would be taken as finished under the new settings.
        from torchvision_pose.render import synth

        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)

        def refused(path, ignore_errors=False, **kwargs):  # as a folder without write permission does
            if not ignore_errors:
                raise PermissionError(13, "Permission denied", str(path))

        monkeypatch.setattr(synth.shutil, "rmtree", refused)
        before = _files(copy)
        with pytest.raises(PermissionError, match="Permission denied"):
            generate_bop_dataset(copy, demo_meshes(), resume=False, **{**SETTINGS, "seed": 4})
        assert _files(copy) == before  # stopped before anything was rendered over the old images

    def test_resume_with_fewer_images_than_the_split_holds_is_refused(self, dataset, tmp_path):
        # Asked for fewer images than are there, resuming would keep them all: a training run
        # given --synthetic-images 2 would train on NUM images while recording 2.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        with pytest.raises(ValueError, match=rf"holds {NUM} images in its 'train_pbr' split, more than num_images=2"):
            generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": 2})
        assert _files(copy) == _files(root)
        r = generate_bop_dataset(copy, demo_meshes(), resume=False, **{**SETTINGS, "num_images": 2})
        assert r.num_rendered == 2

    def test_resume_with_other_settings_fails(self, dataset, tmp_path):
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        with pytest.raises(ValueError, match="seed differ"):
            generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "seed": 4})

    def test_a_split_from_another_generator_version_is_reused_only_when_complete(self, dataset, tmp_path):
        # An older generator drew other images for the same seed: a complete split is reused as it
        # is (a training run's data stays the data its checkpoints saw), with a warning and its own
        # format kept; rendering the missing images of an incomplete one would mix two draws.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        manifest = copy / "tvpose_synth_train_pbr.json"
        manifest.write_text(json.dumps({**_json(manifest), "format": 1}))
        with pytest.warns(UserWarning, match=r"reusing the complete 'train_pbr' split written by format 1"):
            r = generate_bop_dataset(copy, demo_meshes(), **SETTINGS)
        assert (r.num_rendered, r.num_skipped) == (0, NUM)
        assert _files(copy) == _files(root) and _json(manifest)["format"] == 1
        with pytest.raises(ValueError, match=r"written by another version of the generator \(format 1, this one "
                                             rf"writes 2\) and lacks 1 of the {NUM + 1} images asked for"):
            generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": NUM + 1})
        assert _files(copy) == _files(root)
        r = generate_bop_dataset(copy, demo_meshes(), resume=False, **SETTINGS)
        assert r.num_rendered == NUM and _json(manifest)["format"] == 2

    def test_a_split_of_another_camera_or_object_set_is_refused(self, dataset, tmp_path):
        # The splits of one dataset share camera.json and models/: a second split rendered with
        # another camera would replace them under the first one (whose images then fail to load).
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        camera = (copy / "camera.json").read_bytes()
        small = {**SETTINGS, "num_images": 1, "split": "val", "width": 96, "height": 64}
        with pytest.raises(ValueError, match=r"holds a 'train_pbr' split rendered with another camera or object set "
                                             r"\(width 160 there, 96 here, height 120 there, 64 here\)"):
            generate_bop_dataset(copy, demo_meshes(), **small)
        with pytest.raises(ValueError, match=r"\(other objects \(ids, names or meshes\)\)"):
            generate_bop_dataset(copy, demo_meshes()[:2], **{**SETTINGS, "num_images": 1, "split": "val"})
        assert (copy / "camera.json").read_bytes() == camera and not (copy / "val").exists()
        # the same camera and objects: a second split is welcome, and the first one still loads
        r = generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": 1, "split": "val", "seed": 5})
        assert r.num_rendered == 1 and (copy / "camera.json").read_bytes() == camera

    def test_a_split_that_would_repeat_another_splits_images_is_refused(self, dataset, tmp_path):
        # Image n is drawn from (seed, n) alone: a val split with the train split's seed would be
        # its first images again, validation leaking into training.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        with pytest.raises(ValueError, match=r"holds a 'train_pbr' split drawn with seed 3 and the same sampler, "
                                             r"options and objects: split 'val' would repeat its images"):
            generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": 1, "split": "val"})
        assert not (copy / "val").exists()
        r = generate_bop_dataset(copy, demo_meshes(), **{**SETTINGS, "num_images": 1, "split": "val",
                                                        "objects_per_image": (1, 1)})
        assert r.num_rendered == 1  # other draws: welcome

    def test_regenerating_removes_the_old_image_files(self, dataset, tmp_path):
        # png and jpg of one image id side by side: a reader taking the png would pair the old
        # image with the new annotations.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        generate_bop_dataset(copy, demo_meshes(), resume=False, **{**SETTINGS, "image_format": "jpg"})
        rgb = sorted(p.name for p in (copy / "train_pbr" / "000000" / "rgb").iterdir())
        assert rgb == [f"{i:06d}.jpg" for i in range(NUM)]

    def test_regenerating_with_other_objects_replaces_models_and_scene_folders(self, dataset, tmp_path):
        # The "settings differ" error says resume=False regenerates: it does, also when the objects
        # changed (models/ is rewritten, the old objects' files go) and with fewer scenes (a scene
        # folder the new split does not reach would be left without its annotations).
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        kw = {**SETTINGS, "num_images": 2, "images_per_scene": 1}
        generate_bop_dataset(copy, demo_meshes(), resume=False, **kw)
        assert sorted(p.name for p in (copy / "train_pbr").iterdir()) == ["000000", "000001"]
        with pytest.raises(ValueError, match=r"generated with other settings \(objects differ\)"):
            generate_bop_dataset(copy, demo_meshes(["can", "mug"]), **kw)
        r = generate_bop_dataset(copy, demo_meshes(["can", "mug"]), resume=False, **{**kw, "num_images": 1})
        assert r.num_rendered == 1
        assert sorted(p.name for p in (copy / "train_pbr").iterdir()) == ["000000"]
        assert sorted(_json(copy / "models" / "models_info.json"), key=int) == ["1", "2"]
        assert sorted(p.name for p in (copy / "models").glob("obj_*.ply")) == ["obj_000001.ply", "obj_000002.ply"]
        assert sorted(p.name for p in (copy / "models").glob("obj_*.png")) == ["obj_000001.png", "obj_000002.png"]

    def test_regenerating_checks_everything_before_it_removes_anything(self, dataset, tmp_path):
        # A sibling split of another camera refuses the regeneration: the split is left as it was.
        root, _ = dataset
        copy = tmp_path / "ds"
        shutil.copytree(root, copy)
        before = _files(copy)
        manifest = _json(copy / "tvpose_synth_train_pbr.json")
        (copy / "tvpose_synth_test.json").write_text(json.dumps({**manifest, "split": "test", "width": W * 2}))
        with pytest.raises(ValueError, match=r"holds a 'test' split rendered with another camera"):
            generate_bop_dataset(copy, demo_meshes(), resume=False, **SETTINGS)
        assert _files(copy) == before
        # A foreign models/ (no manifest of this split) is refused before anything is written too.
        other = tmp_path / "other"
        (other / "models").mkdir(parents=True)
        shutil.copy(copy / "models" / "models_info.json", other / "models" / "models_info.json")
        with pytest.raises(ValueError, match=r"describes other objects \(obj_ids \[1, 2, 3, 4, 5, 6\]\) than the "
                                             r"ones given \(obj_ids \[1\]\)"):
            generate_bop_dataset(other, demo_meshes(["can"]), resume=False, **SETTINGS)
        assert sorted(p.name for p in other.iterdir()) == ["models"]
        info = _json(other / "models" / "models_info.json")
        info["2"]["diameter"] *= 10  # the same ids, another size: a mesh in cm read as mm, say
        (other / "models" / "models_info.json").write_text(json.dumps(info))
        with pytest.raises(ValueError, match=r"describes other objects: obj_id 2 has diameter [0-9.]+ mm there, "
                                             r"[0-9.]+ mm given"):
            generate_bop_dataset(other, demo_meshes(), resume=False, **SETTINGS)

    def test_depth_beyond_the_png_range_warns_only_where_it_drops_object_pixels(self):
        from torchvision_pose.render.synth import _depth_png_units

        depth = np.array([[0.5, 7.0], [0.0, 6.0]], np.float32)  # 7 m: beyond 6553.5 mm at depth_scale 0.1
        table_only = np.array([[1, 0], [0, 0]], np.int32)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            units = _depth_png_units(depth, table_only, 0.1)
        np.testing.assert_array_equal(units, [[5000, 0], [0, 60000]])
        with pytest.warns(RuntimeWarning, match=r"the depth of 1 object pixels is beyond the depth PNG's range "
                                                r"\(6553.50 mm at depth_scale 0.1\)"):
            units = _depth_png_units(depth, np.array([[1, 2], [0, 0]], np.int32), 0.1)
        assert units[0, 1] == 0

    def test_seed_changes_output(self, dataset, tmp_path):
        root, _ = dataset
        r = generate_bop_dataset(tmp_path / "s", demo_meshes(), **{**SETTINGS, "num_images": 1, "seed": 99})
        a = (root / "train_pbr/000000/rgb/000000.png").read_bytes()
        assert (r.split_dir / "000000/rgb/000000.png").read_bytes() != a


class TestOtherInputs:
    def test_mesh_folder_roundtrip_and_raycast(self, dataset, tmp_path):
        # the written BOP models folder is itself a valid input (mm, with models_info symmetries)
        root, _ = dataset
        r = generate_bop_dataset(tmp_path / "b", root / "models", unit="mm", backend="raycast", sampler="full",
                                 **{**SETTINGS, "num_images": 2})
        assert r.backend == "raycast"
        info = _json(tmp_path / "b" / "models" / "models_info.json")
        ref = _json(root / "models" / "models_info.json")
        assert sorted(info) == sorted(ref)
        for k in ref:
            assert info[k]["diameter"] == pytest.approx(ref[k]["diameter"], rel=1e-6)
            assert info[k].get("symmetries_continuous") == ref[k].get("symmetries_continuous")
        assert bool(r.objects.symmetric[-1]) and r.objects.names[0] == "obj_000001"
        gt = _json(r.split_dir / "000000" / "scene_gt.json")
        assert len(gt) == 2

    def test_background_dir(self, tmp_path):
        bg = tmp_path / "bg"
        bg.mkdir()
        cv2.imwrite(str(bg / "a.png"), np.full((40, 60, 3), (10, 200, 30), np.uint8))
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), background_dir=bg, sampler="full",
                                 **{**SETTINGS, "num_images": 1, "objects_per_image": (1, 1)})
        rgb = cv2.imread(str(r.split_dir / "000000" / "rgb" / "000000.png"))
        np.testing.assert_array_equal(rgb[0, 0], [10, 200, 30])  # BGR on disk, as written


    def test_a_resume_whose_background_folder_changed_is_refused(self, tmp_path):
        # Image n picks the i-th file of the folder's sorted list: with an image added, the images
        # still to draw would choose among other files than the finished ones did.
        bg = tmp_path / "bg"
        bg.mkdir()
        cv2.imwrite(str(bg / "a.png"), np.full((40, 60, 3), (10, 200, 30), np.uint8))
        kw = {**SETTINGS, "num_images": 1, "objects_per_image": (1, 1), "sampler": "full", "background_dir": bg}
        generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **kw)
        manifest = tmp_path / "d" / "tvpose_synth_train_pbr.json"
        assert _json(manifest)["backgrounds"]["images"] == 1
        cv2.imwrite(str(bg / "b.png"), np.full((40, 60, 3), (200, 10, 30), np.uint8))
        with pytest.raises(ValueError, match=r"generated with other settings \(backgrounds \(1 images there, 2 "
                                             r"here\) differ\)"):
            generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 2})
        (bg / "b.png").unlink()  # the same folder again: the resume goes on
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 2})
        assert (r.num_rendered, r.num_skipped) == (1, 1)
        # A manifest written before the folder's images were recorded is resumed as before.
        old = _json(manifest)
        del old["backgrounds"]
        manifest.write_text(json.dumps(old))
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 3})
        assert (r.num_rendered, r.num_skipped) == (1, 2)

    def test_a_resume_whose_objects_look_or_rest_otherwise_is_refused(self, tmp_path):
        # The geometry's digest is the same, but the images still to draw would show another
        # texture or stand the object otherwise than the finished ones.
        from PIL import Image

        kw = {**SETTINGS, "num_images": 1, "objects_per_image": (1, 1)}
        generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **kw)
        manifest = tmp_path / "d" / "tvpose_synth_train_pbr.json"
        recorded = _json(manifest)["appearance"]
        assert len(recorded) == 1 and len(next(iter(recorded.values()))) == 16  # obj_id -> digest
        repainted = demo_meshes(["can"])
        image = np.asarray(repainted[0].visual.material.image.convert("RGB")).copy()
        image[0, 0] = 255 - image[0, 0]  # one texel
        repainted[0].visual.material.image = Image.fromarray(image)
        with pytest.raises(ValueError, match=r"generated with other settings \(appearance of obj_ids 1 differ\)"):
            generate_bop_dataset(tmp_path / "d", repainted, **{**kw, "num_images": 2})
        tilted = demo_meshes(["can"])
        tilted[0].metadata["rest_rotations"] = np.asarray(tilted[0].metadata.get("rest_rotations", np.eye(3)[None]))[
            :, :, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])  # another proper rotation: columns swapped, one negated
        with pytest.raises(ValueError, match=r"\(rest_rotations of obj_ids 1 differ\)"):
            generate_bop_dataset(tmp_path / "d", tilted, **{**kw, "num_images": 2})
        # Another split of the same dataset shares models/ (textures, not rest rotations): refused
        # for a repainted object, not for one stood otherwise.
        with pytest.raises(ValueError, match="other textures or colours of obj_ids 1"):
            generate_bop_dataset(tmp_path / "d", repainted, **{**kw, "split": "val", "seed": 5})
        # The same objects: the resume goes on; a manifest from before the record resumes as before.
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 2})
        assert (r.num_rendered, r.num_skipped) == (1, 1)
        old = _json(manifest)
        del old["appearance"]
        manifest.write_text(json.dumps(old))
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 3})
        assert (r.num_rendered, r.num_skipped) == (1, 2)
        assert "appearance" in _json(manifest)  # rewritten by the resume
        manifest.write_text(json.dumps(old))  # another split beside an old manifest: nothing to compare
        r = generate_bop_dataset(tmp_path / "d", repainted, **{**kw, "split": "val", "seed": 5})
        assert r.num_rendered == 1
        other = tmp_path / "e"
        generate_bop_dataset(other, demo_meshes(["can"]), **kw)
        assert generate_bop_dataset(other, tilted, **{**kw, "split": "val", "seed": 6}).num_rendered == 1


class TestEdgeCases:
    @pytest.mark.filterwarnings("ignore:invalid value encountered in divide:RuntimeWarning")  # trimesh, a sheet
    def test_a_flat_mesh_renders_with_the_full_sampler_and_is_refused_on_a_table(self, tmp_path):
        # trimesh's stable-pose search never returns for a mesh without volume (its centre of
        # mass is NaN): the full sampler needs no resting poses; the tabletop one says why not.
        import faulthandler

        faulthandler.dump_traceback_later(60, exit=True)  # a hang fails the run instead of blocking it
        try:
            sheet = trimesh.Trimesh([[-.05, -.03, 0], [.05, -.03, 0], [.05, .03, 0], [-.05, .03, 0]],
                                    [[0, 1, 2], [0, 2, 3]])
            meshes = [trimesh.creation.box((0.09, 0.06, 0.03)), sheet]
            kw = {**SETTINGS, "num_images": 1, "objects_per_image": (2, 2), "backend": "raycast"}
            assert generate_bop_dataset(tmp_path / "full", meshes, sampler="full", **kw).num_rendered == 1
            with pytest.raises(ValueError, match=r"mesh 'obj_000002' has no volume, so no resting pose on a table"):
                generate_bop_dataset(tmp_path / "table", meshes, sampler="tabletop", **kw)
        finally:
            faulthandler.cancel_dump_traceback_later()

    def test_a_texture_without_one_uv_per_vertex_is_used_without_texture_and_said_so(self, tmp_path):
        can = demo_meshes(["can"])[0]
        can.visual.uv = can.visual.uv[:-1]
        with pytest.warns(RuntimeWarning, match=r"mesh 'can' has a texture image but \d+ texture coordinates for "
                                                r"its \d+ vertices: it is used without its texture"):
            generate_bop_dataset(tmp_path / "d", [can], **{**SETTINGS, "num_images": 1, "objects_per_image": (1, 1)})
        assert not (tmp_path / "d" / "models" / "obj_000001.png").exists()
        assert "TextureFile" not in (tmp_path / "d" / "models" / "obj_000001.ply").read_bytes()[:400].decode("latin1")

    def test_the_files_are_flushed_before_the_scene_files_list_them(self, tmp_path, monkeypatch):
        import torchvision_pose.render.synth as synth

        events = []
        merge = synth._merge_scene
        monkeypatch.setattr(synth.os, "sync", lambda: events.append("sync"), raising=False)
        monkeypatch.setattr(synth, "_merge_scene", lambda d: (events.append("merge"), merge(d)))
        generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**SETTINGS, "num_images": 2})
        assert events and events[0] == "sync" and "merge" in events

    def test_a_draw_that_fails_names_its_image(self, tmp_path, monkeypatch):
        # Image n is drawn from (seed, n) alone, so a draw that fails fails on every resume too.
        import torchvision_pose.render.synth as synth

        calls = []
        full = synth.SAMPLERS["full"]

        def fails_on_image_1(*args, **kwargs):
            calls.append(1)
            if len(calls) == 3:  # image 0's check before writing, image 0, image 1
                raise ValueError("no spot for the objects")
            return full(*args, **kwargs)

        monkeypatch.setitem(synth.SAMPLERS, "full", fails_on_image_1)
        with pytest.raises(ValueError, match=r"image 1 \(scene 0, im_id 1\) of seed 3 cannot be drawn: no spot"):
            generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), sampler="full", **{**SETTINGS, "num_images": 2})

    def test_a_sampler_taking_any_options_gets_them_unchecked_and_its_errors_keep_their_cause(self, tmp_path,
                                                                                             monkeypatch):
        import torchvision_pose.render.synth as synth

        full, seen = synth.SAMPLERS["full"], []

        def flexible(*args, **options):  # a user's sampler in SAMPLERS, checking its options itself
            label = options.pop("label")
            if not isinstance(label, str):
                raise TypeError(f"label must be a str, instead got {label!r}")
            seen.append(label)
            return full(*args, **options)

        monkeypatch.setitem(synth.SAMPLERS, "full", flexible)
        kw = {**SETTINGS, "num_images": 1, "sampler": "full"}
        generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **kw, sampler_options={"label": "x"})
        assert seen and set(seen) == {"x"}
        with pytest.raises(ValueError, match="cannot draw image 0 .*label must be a str") as e:
            generate_bop_dataset(tmp_path / "e", demo_meshes(["can"]), **kw, sampler_options={"label": 3})
        assert isinstance(e.value.__cause__, TypeError)  # TVPOSE_TRACEBACK shows where it came from

    def test_sampler_options_as_tuples_and_numpy_numbers_resume(self, tmp_path):
        kw = {**SETTINGS, "num_images": 1, "sampler_options": {"elevation_deg": (30.0, 60.0),
                                                                 "max_tilt_deg": np.int64(5)}}
        assert generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **kw).num_rendered == 1
        r = generate_bop_dataset(tmp_path / "d", demo_meshes(["can"]), **{**kw, "num_images": 2})
        assert (r.num_rendered, r.num_skipped) == (1, 1)
        with pytest.raises(ValueError, match=r"sampler_options must be a mapping of option names to JSON values "
                                             r"\(numbers, strings, lists\), instead got .*object"):
            generate_bop_dataset(tmp_path / "e", demo_meshes(["can"]), **{**kw, "sampler_options": {"x": object()}})
        assert not (tmp_path / "e").exists()

    def test_depth_beyond_the_png_range_is_no_measurement_in_the_gt_info_too(self, tmp_path):
        # depth_scale 0.01: the PNG holds at most 655 mm, the objects are farther: the depth files
        # are 0 there, and BOP's calc_gt_info (which reads them) finds no valid pixel.
        kw = {**SETTINGS, "num_images": 1, "depth_scale": 0.01}
        with pytest.warns(RuntimeWarning, match=r"beyond the depth PNG's range \(655.35 mm at depth_scale 0.01\)"):
            r = generate_bop_dataset(tmp_path / "d", demo_meshes(), **kw)
        depth = cv2.imread(str(r.split_dir / "000000" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
        info = _json(r.split_dir / "000000" / "scene_gt_info.json")["0"]
        for k, inst in enumerate(info):
            mask = cv2.imread(str(r.split_dir / "000000" / "mask" / f"000000_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            assert inst["px_count_valid"] == int((depth[mask] > 0).sum())

    def test_a_skewed_camera_is_refused(self, tmp_path):
        # BOP's camera.json has no skew and its renderers ignore K[0, 1].
        K_skew = np.array(K, dtype=np.float64)
        K_skew[0, 1] = 20.0
        with pytest.raises(ValueError, match=r"K must have no skew \(K\[0, 1\] = 0\) for a BOP dataset"):
            generate_bop_dataset(tmp_path / "x", demo_meshes(["can"]), **{**SETTINGS, "K": K_skew})


class TestBadInput:
    def test_unit_missing_for_folder(self, tmp_path, dataset):
        root, _ = dataset
        with pytest.raises(ValueError, match="unit is required"):
            generate_bop_dataset(tmp_path / "x", root / "models", **SETTINGS)

    def test_implausible_unit(self, tmp_path, dataset):
        root, _ = dataset
        with pytest.raises(ValueError, match="is the unit right"):
            generate_bop_dataset(tmp_path / "x", root / "models", unit="m", **SETTINGS)
        assert not (tmp_path / "x").exists()

    def test_empty_mesh_folder(self, tmp_path):
        (tmp_path / "empty").mkdir()
        with pytest.raises(ValueError, match="holds no mesh files"):
            generate_bop_dataset(tmp_path / "x", tmp_path / "empty", unit="mm", **SETTINGS)
        with pytest.raises(FileNotFoundError, match="not a folder"):
            generate_bop_dataset(tmp_path / "x", tmp_path / "missing", unit="mm", **SETTINGS)

    def test_unwritable_output(self, tmp_path):
        blocker = tmp_path / "file.txt"
        blocker.write_text("a file, not a folder")
        with pytest.raises(PermissionError, match="out_dir: cannot write"):
            generate_bop_dataset(blocker / "ds", demo_meshes(["can"]), **SETTINGS)

    @pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits")
    def test_read_only_output(self, tmp_path):
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(PermissionError, match="out_dir: cannot write"):
            generate_bop_dataset(ro / "ds", demo_meshes(["can"]), **SETTINGS)

    def test_foreign_split(self, tmp_path):
        (tmp_path / "train_pbr" / "000000").mkdir(parents=True)
        with pytest.raises(FileExistsError, match="not written by tvpose synth"):
            generate_bop_dataset(tmp_path, demo_meshes(["can"]), **SETTINGS)

    @pytest.mark.parametrize(
        "change, match",
        [
            ({"objects_per_image": (0, 2)}, "objects_per_image"),
            ({"K": np.eye(2)}, "K must be"),
            ({"width": 0}, "width must be"),
            ({"num_images": -1}, "num_images"),
            ({"sampler": "space"}, "sampler must be"),
            ({"backend": "vulkan"}, "backend must be"),
            ({"split": "../x"}, "split must be"),
            ({"seed": -1}, r"seed must be an integer >= 0 .*instead got -1"),
            ({"seed": 1.5}, r"seed must be an integer >= 0 .*instead got 1.5"),
            ({"visib_delta": 15}, r"visib_delta must be in \(0, 0.1\] metres \(BOP's tolerance of 15 mm is 0.015\), "
                                  r"instead got 15"),
            ({"visib_delta": -0.01}, r"visib_delta must be in \(0, 0.1\] metres"),
            ({"depth_scale": float("inf")}, r"depth_scale must be a finite number > 0 .*instead got inf"),
            ({"depth_scale": 10.0}, r"depth_scale must be at most 7.5 \(mm per unit: half of visib_delta, 15 mm\).*"
                                    r"instead got 10.0"),
            ({"sampler_options": {"elevation": 30}},
             r"sampler_options: the 'tabletop' sampler takes \['elevation_deg', .*\], instead got \['elevation'\]"),
            ({"sampler_options": {"max_tries": 0}},
             r"the 'tabletop' sampler cannot draw image 0 with these settings \(sampler_options \{'max_tries': 0\}\): "
             r"max_tries must be an integer >= 1, instead got 0"),
            ({"sampler_options": {"elevation_deg": [50, 40]}}, r"cannot draw image 0 .*elevation_deg must be"),
        ],
    )
    def test_bad_settings(self, tmp_path, change, match):
        with pytest.raises(ValueError, match=match):
            generate_bop_dataset(tmp_path / "x", demo_meshes(["can"]), **{**SETTINGS, **change})
        assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())  # nothing written

    def test_bad_objects(self, tmp_path):
        with pytest.raises(TypeError, match="objects must be"):
            generate_bop_dataset(tmp_path / "x", 42, **SETTINGS)
        with pytest.raises(TypeError, match=r"objects\[0\] must be a trimesh"):
            generate_bop_dataset(tmp_path / "x", ["mesh.ply"], **SETTINGS)


class TestCLI:
    def test_end_to_end(self, tmp_path, capsys):
        out = tmp_path / "cli"
        rc = main(["synth", str(out), "--demo-objects", "--num-images", "2", "--width", "160", "--height", "120",
                   "--objects-per-image", "1", "2", "--sampler", "full", "--seed", "1", "--no-progress"])
        assert rc == 0
        assert "2 images (2 rendered, 0 already there)" in capsys.readouterr().out
        cam = _json(out / "camera.json")
        assert (cam["fx"], cam["cx"], cam["cy"]) == (150.0, 79.5, 59.5)
        assert len(_json(out / "train_pbr" / "000000" / "scene_gt.json")) == 2
        # again: resumes, nothing to do
        assert main(["synth", str(out), "--demo-objects", "--num-images", "2", "--width", "160", "--height", "120",
                     "--objects-per-image", "1", "2", "--sampler", "full", "--seed", "1", "--no-progress"]) == 0
        assert "(0 rendered, 2 already there)" in capsys.readouterr().out

    def test_help_has_example(self, capsys):
        with pytest.raises(SystemExit) as e:
            main(["synth", "--help"])
        assert e.value.code == 0
        assert "tvpose synth data/demo_bop --demo-objects" in capsys.readouterr().out

    def test_errors_are_one_line(self, tmp_path, capsys):
        assert main(["synth", str(tmp_path / "o"), "--meshes", str(tmp_path), "--num-images", "1"]) == 1
        assert capsys.readouterr().err == ("tvpose synth: error: --unit is required with --meshes (mm for BOP "
                                           "models, or cm, m)\n")
        (tmp_path / "empty").mkdir()
        assert main(["synth", str(tmp_path / "o"), "--meshes", str(tmp_path / "empty"), "--unit", "mm",
                     "--num-images", "1"]) == 1
        err = capsys.readouterr().err
        assert err.startswith("tvpose synth: error: ") and "holds no mesh files" in err and "Traceback" not in err
        with pytest.raises(SystemExit):
            main(["synth", str(tmp_path / "o"), "--num-images", "1"])  # no object source


class TestReadBackWithBOPDataset:
    """The generated dataset read by torchvision_pose.datasets.BOPDataset (metres, xyxy boxes)."""

    def test_poses_project_onto_masks(self, dataset):
        bop = pytest.importorskip("torchvision_pose.datasets.bop")
        root, _ = dataset
        ds = bop.BOPDataset(root, "train_pbr", box="full", load_masks=True, load_depth=True)
        assert len(ds) == NUM and len(ds.objects) == 6
        models = {i: np.asarray(trimesh.load(root / "models" / f"obj_{i:06d}.ply", process=False).vertices) / 1000.0
                  for i in range(1, 7)}
        gt = _json(root / "train_pbr" / "000000" / "scene_gt.json")
        checked = 0
        for i in range(len(ds)):
            image, target = ds[i]
            assert image.shape == (3, H, W)
            Kt = target["intrinsics"].double().numpy()
            np.testing.assert_allclose(Kt, K, atol=1e-4)
            im = str(target["image_id"])
            for k in range(len(target["labels"])):
                obj_id = int(target["obj_ids"][k])
                assert int(target["labels"][k]) == ds.obj_id_to_label[obj_id]
                R = target["rotations"][k].double().numpy()
                t = target["translations"][k].double().numpy()
                # metres: the JSON's millimetres / 1000
                ref = next(g for g in gt[im] if g["obj_id"] == obj_id and
                           np.allclose(np.asarray(g["cam_R_m2c"]).reshape(3, 3), R, atol=1e-5))
                np.testing.assert_allclose(t, np.asarray(ref["cam_t_m2c"]) / 1000.0, rtol=1e-5)
                uv = _project(models[obj_id], R, t)
                # the amodal box (pixel edges) is the projection's pixel-centre box +- 0.5 px
                x1, y1, x2, y2 = target["boxes"][k].tolist()
                expected = [math.ceil(uv[:, 0].min()) - 0.5, math.ceil(uv[:, 1].min()) - 0.5,
                            math.floor(uv[:, 0].max()) + 0.5, math.floor(uv[:, 1].max()) + 0.5]
                np.testing.assert_allclose([x1, y1, x2, y2], expected, atol=1.0)
                # the visible mask lies on the projected model, at the model's depth
                mask = target["masks"][k].numpy() > 0
                hull = np.zeros((H, W), np.uint8)
                cv2.fillConvexPoly(hull, np.round(cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)).astype(np.int32), 1)
                assert not (mask & ~(cv2.dilate(hull, np.ones((3, 3), np.uint8)) > 0)).any()
                z = (models[obj_id] @ R.T + t)[:, 2]
                d = target["depth"].numpy()[mask]
                assert d.min() >= z.min() - 1e-3 and d.max() <= z.max() + 1e-3
                checked += 1
        assert checked >= NUM


def test_interrupted_records_are_merged_or_redone(dataset, tmp_path):
    # a crash leaves per-image records not yet merged into the scene files, one of them empty
    root, _ = dataset
    copy = tmp_path / "ds"
    shutil.copytree(root, copy)
    scene = copy / "train_pbr" / "000000"
    tables = {n: _json(scene / f"{n}.json") for n in ("scene_gt", "scene_camera", "scene_gt_info")}
    parts = scene / ".tvpose_parts"
    parts.mkdir()
    for im in ("2", "3"):
        rec = {n: tables[n].pop(im) for n in tables}
        (parts / f"{int(im):06d}.json").write_text(json.dumps({**rec, "im_id": int(im), "scene_id": 0}))
    (parts / "000003.json").write_text("")  # torn write
    for n, t in tables.items():
        (scene / f"{n}.json").write_text(json.dumps(t))
    r = generate_bop_dataset(copy, demo_meshes(), **SETTINGS)
    assert (r.num_rendered, r.num_skipped) == (1, NUM - 1)
    assert _files(copy) == _files(root)
