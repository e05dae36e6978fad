"""Tests of torchvision_pose.metrics.evaluator: matching, aggregates, outputs and bad input."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchvision_pose.metrics import METRIC_NAMES, PoseEvaluator, evaluate
from torchvision_pose.objects import ObjectSet

K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def rot_z(deg: float) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_euler("z", deg, degrees=True).as_matrix())


@pytest.fixture(scope="module")
def objects() -> ObjectSet:
    rng = np.random.default_rng(0)
    box = rng.uniform(-1, 1, size=(400, 3)) * [0.05, 0.03, 0.02]
    a = np.arange(36) * 2 * np.pi / 36
    can = np.concatenate(
        [np.stack([0.03 * np.cos(a), 0.03 * np.sin(a), np.full(36, h)], -1) for h in (-0.05, 0.0, 0.05)]
    )
    bar = rng.uniform(-1, 1, size=(300, 3)) * [0.1, 0.01, 0.01]
    z_turns = []
    for k in range(1, 36):
        T = np.eye(4)
        T[:3, :3] = rot_z(10.0 * k).numpy()
        z_turns.append(T)
    return ObjectSet.from_points(
        [box, can, bar],
        names=["box", "can", "bar"],
        num_points=108,
        symmetric=[False, True, False],
        symmetries=[None, z_turns, None],
        obj_ids=[1, 5, 7],
    )


def pose(seed: int, depth: float = 0.8) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    rng = np.random.default_rng(seed)
    return R, torch.from_numpy(np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), depth]))


def box_of(t: torch.Tensor, half: float = 30.0) -> torch.Tensor:
    u = 600.0 * t[0] / t[2] + 320.0
    v = 600.0 * t[1] / t[2] + 240.0
    return torch.stack([u - half, v - half, u + half, v + half])


def target(labels, poses, **extra) -> dict:
    R = torch.stack([p[0] for p in poses]) if poses else torch.zeros(0, 3, 3, dtype=torch.float64)
    t = torch.stack([p[1] for p in poses]) if poses else torch.zeros(0, 3, dtype=torch.float64)
    out = {"labels": torch.tensor(labels, dtype=torch.long), "rotations": R, "translations": t, "intrinsics": K}
    out["boxes"] = torch.stack([box_of(p[1]) for p in poses]) if poses else torch.zeros(0, 4, dtype=torch.float64)
    out.update(extra)
    return out


def prediction(labels, poses, scores=None, boxes=True) -> dict:
    n = len(labels)
    out = {
        "labels": torch.tensor(labels, dtype=torch.long),
        "scores": torch.tensor(scores if scores is not None else [0.9] * n, dtype=torch.float64),
        "rotations": torch.stack([p[0] for p in poses]) if poses else torch.zeros(0, 3, 3, dtype=torch.float64),
        "translations": torch.stack([p[1] for p in poses]) if poses else torch.zeros(0, 3, dtype=torch.float64),
    }
    if boxes and poses:
        out["boxes"] = torch.stack([box_of(p[1]) for p in poses])
    return out


def shifted(p, d=(0.01, 0.0, 0.0)):
    return p[0], p[1] + torch.tensor(d, dtype=torch.float64)


def scene(n_images: int = 4):
    # Every image shows the three objects once.
    images = []
    for i in range(n_images):
        poses = [pose(10 * i + k) for k in range(3)]
        images.append(([1, 2, 3], poses))
    return images


class TestPerfectAndPerturbed:
    def test_ground_truth_as_predictions_scores_100(self, objects):
        ev = PoseEvaluator(objects)
        for labels, poses in scene():
            ev.update(prediction(labels, poses), target(labels, poses))
        res = ev.compute()
        assert res["num_instances"] == 12 and res["num_matched"] == 12 and res["num_images"] == 4
        for k, v in res["overall"].items():
            if k.startswith("median"):
                assert v == pytest.approx(0.0, abs=1e-6)
            elif k in ("bop_ar_vsd", "bop_ar"):
                assert math.isnan(v)  # no renderer
            else:
                assert v == pytest.approx(100.0, abs=1e-6), k
        assert set(res["per_class"]) == {"box", "can", "bar"}
        assert set(res["overall"]) == set(METRIC_NAMES)

    def test_translation_of_one_centimetre(self, objects):
        ev = PoseEvaluator(objects)
        for labels, poses in scene():
            ev.update(prediction(labels, [shifted(p) for p in poses]), target(labels, poses))
        res = ev.compute()
        n = 12
        inst = ev.instance_errors()
        np.testing.assert_allclose(inst["add"], 0.01, atol=1e-9)
        np.testing.assert_allclose(inst["translation_m"], 0.01, atol=1e-12)
        np.testing.assert_allclose(inst["rotation_deg"], 0.0, atol=1e-4)
        # all ADD = 0.01: (0.01 * 1/n + 0.09) / 0.1, the toolbox's tie rule
        assert res["overall"]["auc_add"] == pytest.approx(90.0 + 10.0 / n, abs=1e-6)
        assert res["overall"]["auc_adds"] >= res["overall"]["auc_add"] - 1e-9
        assert res["overall"]["5cm5deg"] == 100.0
        # ADD < 0.1 d: 1 cm is below a tenth of every diameter here (box ~0.12 m, bar ~0.2 m)
        d = objects.diameters.tolist()
        assert min(d) > 0.1 and res["per_class"]["box"]["add_0.1d"] == res["per_class"]["bar"]["add_0.1d"] == 100.0
        # BOP MSSD: 1 cm shift = 0.01 / d of the diameter
        for k, name in enumerate(["box", "can", "bar"]):
            expected = 100 * np.mean([0.01 / d[k] < th for th in np.arange(0.05, 0.51, 0.05)])
            assert res["per_class"][name]["bop_ar_mssd"] == pytest.approx(expected)

    def test_add_accuracy_threshold_is_a_tenth_of_the_diameter(self, objects):
        # Shifts just either side of 0.1 d (ADD = the shift): the one below passes, the one above fails.
        d_box = float(objects.diameters[0])
        ev = PoseEvaluator(objects)
        for k, factor in enumerate((1 - 1e-4, 1 + 1e-4)):
            p = pose(60 + k)
            ev.update(prediction([1], [shifted(p, (0.1 * d_box * factor, 0.0, 0.0))]), target([1], [p]))
        np.testing.assert_allclose(ev.instance_errors()["add"], [0.1 * d_box * (1 - 1e-4), 0.1 * d_box * (1 + 1e-4)],
                                   rtol=1e-6)
        assert ev.compute()["per_class"]["box"]["add_0.1d"] == 50.0

    def test_symmetric_turn_is_free_for_adds_and_mssd_only(self, objects):
        ev = PoseEvaluator(objects)
        p = pose(3)
        turned = (p[0] @ rot_z(30.0), p[1])  # a turn about the can's own axis
        ev.update(prediction([2], [turned]), target([2], [p]))
        row = ev.compute()["per_class"]["can"]
        assert row["auc_adds"] == pytest.approx(100.0, abs=1e-6)
        assert row["auc_add_or_adds"] == pytest.approx(100.0, abs=1e-6)
        assert row["add_0.1d"] == 0.0  # ADD is the 30 degree chord, 1.6 cm > 0.1 d
        assert row["add_or_adds_0.1d"] == 100.0
        assert row["bop_ar_mssd"] == pytest.approx(100.0)
        assert row["median_rotation_error_deg"] == pytest.approx(30.0, abs=1e-5)
        # a 10 deg step of the can; the float32 symmetries resolve angles near 0 to ~0.03 deg (arccos)
        assert row["median_rotation_error_sym_deg"] == pytest.approx(0.0, abs=0.05)

    @pytest.mark.parametrize("method", ["kdtree", "cdist"])
    def test_instance_errors_equal_the_public_functions(self, objects, method, monkeypatch):
        # The evaluator's one-pass kernel must agree with add, adds, projection_error, mssd, mspd,
        # with either ADD-S search (cdist is the GPU's default); cdist's (rows, P, P) distances in
        # sub-chunks of two rows here (its chunk is sized for P * P values a row, not P * 3).
        import torchvision_pose.metrics.pose_errors as pe
        from torchvision_pose.metrics import add, adds, mspd, mssd, projection_error, rotation_error

        if method == "cdist":
            monkeypatch.setattr(pe, "_CHUNK_ELEMENTS", 2 * 108 * 108)
        ev = PoseEvaluator(objects, adds_method=method)
        gts = [pose(20 + i) for i in range(4)]
        ests = [
            (torch.from_numpy(Rotation.from_rotvec([0.1 * i, 0.05, 0.0]).as_matrix()) @ p[0], p[1] + 0.01 * i)
            for i, p in enumerate(gts)
        ]
        ev.update(prediction([2, 2, 1, 3], ests[:2] + ests[2:]), target([2, 2, 1, 3], gts))
        inst = ev.instance_errors()
        for j, c in enumerate([2, 2, 1, 3]):
            args = (
                ests[j][0][None],
                ests[j][1][None],
                gts[j][0][None],
                gts[j][1][None],
                objects.points[c - 1].double(),
            )
            S = int(objects.num_symmetries[c - 1])
            syms = objects.symmetries[c - 1, :S].double()
            assert inst["add"][j] == pytest.approx(add(*args).item(), rel=1e-9, abs=1e-15)
            assert inst["adds"][j] == pytest.approx(adds(*args).item(), rel=1e-9, abs=1e-15)
            assert inst["projection_px"][j] == pytest.approx(projection_error(*args, K).item(), rel=1e-9)
            assert inst["mssd"][j] == pytest.approx(mssd(*args, syms).item(), rel=1e-9)
            assert inst["mspd"][j] == pytest.approx(mspd(*args, K, syms).item(), rel=1e-9)
            assert inst["rotation_deg"][j] == pytest.approx(rotation_error(args[0], args[2]).item(), rel=1e-9)
            sym = rotation_error(args[0], args[2], syms).item()
            assert inst["rotation_sym_deg"][j] == pytest.approx(sym, rel=1e-9)
            assert (inst["rotation_sym_deg"][j] < inst["rotation_deg"][j]) == (S > 1 and sym < inst["rotation_deg"][j])

    def test_estimate_behind_the_camera_has_infinite_image_errors(self, objects):
        # Half a turn about the optical axis and mirrored behind the camera: the plain perspective
        # divide would put it next to the truth; the evaluator's kernel must agree with the public
        # functions that call it undefined.
        R_gt, t_gt = torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64)
        R_est = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        ev = PoseEvaluator(objects)
        ev.update(prediction([1], [(R_est, -t_gt)], boxes=False), target([1], [(R_gt, t_gt)]))
        inst = ev.instance_errors()
        assert bool(inst["matched"][0])
        assert math.isinf(inst["projection_px"][0]) and math.isinf(inst["mspd"][0])
        assert inst["add"][0] == pytest.approx(1.8, abs=0.1)  # the 3D errors stay finite

class TestMatching:
    def test_missing_detection_is_a_failure(self, objects):
        ev = PoseEvaluator(objects)
        imgs = scene(2)
        ev.update(prediction(*imgs[0]), target(*imgs[0]))
        labels, poses = imgs[1]
        ev.update(prediction(labels[:2], poses[:2]), target(labels, poses))  # the bar is missed
        res = ev.compute()
        assert res["num_instances"] == 6 and res["num_matched"] == 5
        assert res["per_class"]["bar"]["auc_add"] == pytest.approx(50.0)
        assert res["per_class"]["bar"]["add_or_adds_0.1d"] == 50.0
        assert res["overall"]["auc_add"] == pytest.approx(100 * 5 / 6)
        assert res["overall"]["add_or_adds_0.1d"] == pytest.approx((100 + 100 + 50) / 3)  # per class, then mean
        assert res["per_class"]["bar"]["bop_ar_mssd"] == pytest.approx(50.0)
        inst = ev.instance_errors()
        missed = ~inst["matched"]
        assert missed.sum() == 1 and all(np.isinf(inst[k][missed]).all() for k in ("add", "adds", "mssd", "mspd"))

    def test_image_without_any_detection(self, objects):
        ev = PoseEvaluator(objects)
        labels, poses = scene(1)[0]
        ev.update(prediction([], []), target(labels, poses))
        res = ev.compute()
        assert res["num_matched"] == 0
        assert res["overall"]["auc_add"] == 0.0 and res["overall"]["bop_ar_mspd"] == 0.0

    def test_highest_score_wins_among_duplicates(self, objects):
        p = pose(4)
        bad = shifted(p, (0.05, 0.0, 0.0))
        for matching in ("score", "bop"):
            ev = PoseEvaluator(objects, matching=matching)
            ev.update(prediction([1, 1], [p, bad], scores=[0.4, 0.8]), target([1], [p]))
            inst = ev.instance_errors()
            assert inst["add"][0] == pytest.approx(0.05), matching  # the 0.8 detection, though worse
            # BOP uses only the top-1 estimate as well
            assert ev.compute()["overall"]["bop_ar_mssd"] == pytest.approx(
                100 * np.mean([0.05 / float(objects.diameters[0]) < th for th in np.arange(0.05, 0.51, 0.05)])
            )

    def test_wrong_class_detection_does_not_match(self, objects):
        p = pose(5)
        ev = PoseEvaluator(objects)
        ev.update(prediction([3], [p]), target([1], [p]))  # perfect pose, wrong label
        res = ev.compute()
        assert res["num_matched"] == 0 and res["overall"]["auc_add"] == 0.0
        assert set(res["per_class"]) == {"box"}  # the detection's class has no instance: not listed

    @pytest.mark.parametrize("matching", ["score", "bop"])
    def test_two_instances_of_a_class(self, objects, matching):
        # Two boxes; detections come in the "wrong" order and with different scores.
        p1, p2 = pose(6), pose(7, depth=1.2)
        ev = PoseEvaluator(objects, matching=matching)
        ev.update(
            prediction([1, 1, 1], [p2, p1, shifted(p1, (0.2, 0, 0))], scores=[0.9, 0.8, 0.1]), target([1, 1], [p1, p2])
        )
        inst = ev.instance_errors()
        np.testing.assert_allclose(inst["add"], 0.0, atol=1e-12)  # each paired with its own pose
        assert ev.compute()["overall"]["bop_ar_mssd"] == 100.0

    def test_score_matching_pairs_by_box_overlap(self, objects):
        # The high-score detection overlaps GT 0 but its pose is nearer GT 1's: "score" follows the
        # boxes, "bop" the poses.
        p0, p1 = pose(8), pose(9)
        p0 = (p0[0], torch.tensor([-0.1, 0.0, 0.8], dtype=torch.float64))
        p1 = (p1[0], torch.tensor([0.1, 0.0, 0.8], dtype=torch.float64))
        det = {
            "labels": torch.tensor([1]),
            "scores": torch.tensor([0.9], dtype=torch.float64),
            "rotations": p1[0][None],
            "translations": p1[1][None],
            "boxes": box_of(p0[1])[None],
        }
        tgt = target([1, 1], [p0, p1])
        by_box = PoseEvaluator(objects, matching="score")
        by_box.update(det, tgt)
        by_pose = PoseEvaluator(objects, matching="bop")
        by_pose.update(det, tgt)
        assert by_box.instance_errors()["matched"].tolist() == [True, False]
        assert by_pose.instance_errors()["matched"].tolist() == [False, True]


class TestOutputs:
    def test_write_json_markdown_and_plots(self, objects, tmp_path):
        ev = PoseEvaluator(objects)
        for labels, poses in scene(3):
            ev.update(prediction(labels, [shifted(p, (0.0, 0.004, 0.0)) for p in poses]), target(labels, poses))
        paths = ev.write(tmp_path / "eval")
        with open(paths["json"]) as f:
            data = json.load(f)
        assert data["overall"]["bop_ar_vsd"] is None  # nan -> null
        assert data["per_class"]["box"]["num_instances"] == 3
        md = open(paths["markdown"]).read()
        assert md.startswith("| class | instances | auc_add |") and "| **all** | 9 |" in md
        for key in ("add_curves", "adds_curves"):
            with open(paths[key], "rb") as f:
                assert f.read(8) == b"\x89PNG\r\n\x1a\n"

    def test_evaluate_with_a_predictor_and_with_predictions(self, objects, tmp_path):
        data = [(torch.zeros(3, 480, 640), target(labels, poses)) for labels, poses in scene(3)]

        preds = [prediction(labels, poses) for labels, poses in scene(3)]
        calls: list[int] = []

        def predictor(images, Ks):
            assert len(images) == len(Ks) and all(Kk.shape == (3, 3) for Kk in Ks)
            first = sum(calls)
            calls.append(len(images))
            return preds[first : first + len(images)]

        res = evaluate(predictor, data, objects, batch_size=2, out_dir=tmp_path)
        assert calls == [2, 1] and res["overall"]["auc_add"] == pytest.approx(100.0)
        assert (tmp_path / "metrics.json").exists()
        assert evaluate(preds, data, objects)["overall"]["auc_adds"] == pytest.approx(100.0)
        with pytest.raises(ValueError, match="ran out after 2 predictions"):
            evaluate(preds[:2], data, objects)
        with pytest.raises(ValueError, match="more predictions than the dataset"):
            evaluate(preds, data[:2], objects)

    def test_evaluate_with_predictions_keyed_by_scene_and_image(self, objects):
        # bop_results_to_predictions' dict, in any order: each image finds its own estimates; an
        # image without an entry has none (its instances fail); an entry for no image is warned about.
        data = [(torch.zeros(3, 480, 640), target(labels, poses, scene_id=2, image_id=10 + i))
                for i, (labels, poses) in enumerate(scene(3))]
        in_order = [prediction(labels, poses) for labels, poses in scene(3)]
        keyed = {(2, 12): in_order[2], (2, 10): in_order[0], (2, 11): in_order[1]}
        reference = evaluate(in_order, data, objects)["overall"]
        assert evaluate(keyed, data, objects)["overall"] == reference
        del keyed[(2, 11)]
        res = evaluate(keyed, data, objects)["overall"]
        assert res["auc_add"] == pytest.approx(100.0 * 2 / 3)
        with pytest.warns(UserWarning, match=r"1 of the 3 predicted images are not in the dataset \(e.g. \(scene_id, "
                                             r"image_id\) \[\(3, 10\)\]\)"):
            evaluate({**keyed, (3, 10): in_order[1]}, data, objects)
        with pytest.raises(ValueError, match=r"need both in every target, instead target 0 has no 'scene_id'"):
            evaluate(keyed, [(torch.zeros(3, 480, 640), target(*scene(1)[0], image_id=10))], objects)

    def test_image_size_scales_mspd(self, objects):
        # The same pixel error counts twice as much on a 320-wide image as on a 640-wide one.
        p = pose(11)
        off = shifted(p, (0.0, 0.0107, 0.0))  # about 8 px MSPD at 600 px focal length and 0.8 m
        res = []
        for size in ((480, 640), (240, 320)):
            ev = PoseEvaluator(objects)
            ev.update(prediction([1], [off]), target([1], [p], image_size=size))
            res.append(ev.compute()["overall"]["bop_ar_mspd"])
        mspd = float(ev.instance_errors()["mspd"][0])
        ths = np.arange(5, 51, 5)
        assert res[0] == pytest.approx(100 * np.mean(mspd < ths))
        assert res[1] == pytest.approx(100 * np.mean(2 * mspd < ths))

    def test_vsd_with_a_toy_renderer(self, objects):
        # A renderer that draws a 40 x 40 px square at the object's depth.
        def render_depth(label, R, t, K_, size):
            H, W = size
            d = torch.zeros(H, W, dtype=torch.float64)
            u = int(round(float(K_[0, 0] * t[0] / t[2] + K_[0, 2])))
            v = int(round(float(K_[1, 1] * t[1] / t[2] + K_[1, 2])))
            d[max(v - 20, 0) : v + 20, max(u - 20, 0) : u + 20] = float(t[2])
            return d

        p = pose(12)
        depth = render_depth(1, p[0], p[1], K, (480, 640))
        ev = PoseEvaluator(objects, render_depth=render_depth)
        ev.update(prediction([1], [p]), target([1], [p], depth=depth))
        res = ev.compute()["overall"]
        assert res["bop_ar_vsd"] == 100.0 and res["bop_ar"] == pytest.approx(100.0)
        ev = PoseEvaluator(objects, render_depth=render_depth)
        ev.update(prediction([1], [shifted(p, (0.2, 0.0, 0.0))]), target([1], [p], depth=depth))
        assert ev.compute()["overall"]["bop_ar_vsd"] == 0.0
        with pytest.raises(ValueError, match="VSD needs the observed depth"):
            ev.update(prediction([1], [p]), target([1], [p]))


class TestBadInput:
    def test_predictions_in_other_units_than_the_targets_warn_once(self, objects):
        ev = PoseEvaluator(objects)
        labels, poses = scene(1)[0]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ev.update(prediction(labels, [shifted(p) for p in poses]), target(labels, poses))
        in_mm = [(R, 1000.0 * t) for R, t in poses]
        with pytest.warns(UserWarning, match=r"\['translations'\] are 1e\+03 times as far from the camera as the "
                                             r"targets'.*different units \(millimetres and metres\)\?"):
            ev.update(prediction(labels, in_mm), target(labels, poses, image_id=1))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # once per evaluator
            ev.update(prediction(labels, in_mm), target(labels, poses, image_id=2))
        nan_box = prediction(labels, poses)
        nan_box["boxes"][0, 0] = float("nan")
        with pytest.raises(ValueError, match=r"\['boxes'\] must be finite"):
            ev.update(nan_box, target(labels, poses, image_id=3))

    @pytest.mark.parametrize("option", ["auc_max_threshold", "vsd_delta"])
    def test_thresholds_are_checked_at_construction(self, objects, option):
        for bad in (True, -0.015, float("nan")):  # a negative vsd_delta failed only in compute()
            with pytest.raises(ValueError, match=rf"{option} must be a finite number > 0, instead got"):
                PoseEvaluator(objects, **{option: bad})

    def test_missing_key(self, objects):
        ev = PoseEvaluator(objects)
        t = target([1], [pose(0)])
        del t["intrinsics"]
        with pytest.raises(ValueError, match=r"targets\[0\] must have the key 'intrinsics'"):
            ev.update(prediction([1], [pose(0)]), t)
        p = prediction([1], [pose(0)])
        del p["scores"]
        with pytest.raises(ValueError, match=r"predictions\[0\] must have the key 'scores'"):
            ev.update(p, target([1], [pose(0)]))

    def test_labels_outside_the_object_set(self, objects):
        with pytest.raises(ValueError, match=r"labels'\] must be in \[1, 3\]"):
            PoseEvaluator(objects).update(prediction([4], [pose(0)]), target([1], [pose(0)]))

    def test_not_a_rotation(self, objects):
        p = prediction([1], [pose(0)])
        p["rotations"] = p["rotations"] * 2
        with pytest.raises(ValueError, match=r"predictions\[0\]\['rotations'\] must be rotation matrices"):
            PoseEvaluator(objects).update(p, target([1], [pose(0)]))

    def test_mismatched_rows(self, objects):
        t = target([1, 2], [pose(0), pose(1)])
        t["translations"] = t["translations"][:1]
        with pytest.raises(ValueError, match=r"targets\[0\]\['translations'\] must have 2 rows"):
            PoseEvaluator(objects).update(prediction([1], [pose(0)]), t)
        with pytest.raises(ValueError, match="one entry per image each"):
            PoseEvaluator(objects).update([prediction([1], [pose(0)])], [])
        with pytest.raises(TypeError, match="both be dicts"):
            PoseEvaluator(objects).update(prediction([1], [pose(0)]), [target([1], [pose(0)])])

    def test_image_added_twice(self, objects):
        ev = PoseEvaluator(objects)
        ev.update(prediction([1], [pose(0)]), target([1], [pose(0)], scene_id=48, image_id=1))
        with pytest.raises(ValueError, match="scene_id=48, image_id=1\\) was already added"):
            ev.update(prediction([1], [pose(0)]), target([1], [pose(0)], scene_id=48, image_id=1))

    def test_millimetre_translations_warn(self, objects):
        p = pose(0)
        mm = (p[0], p[1] * 1000)
        with pytest.warns(UserWarning, match="translations look like millimetres"):
            PoseEvaluator(objects).update(prediction([1], [mm]), target([1], [mm]))

    def test_bad_options(self, objects):
        with pytest.raises(ValueError, match="matching must be one of"):
            PoseEvaluator(objects, matching="hungarian")
        with pytest.raises(TypeError, match="objects must be an ObjectSet"):
            PoseEvaluator(None)

    def test_nothing_added_gives_nan(self, objects):
        with pytest.warns(RuntimeWarning, match="no ground-truth instance"):
            res = PoseEvaluator(objects).compute()
        assert res["num_instances"] == 0 and all(math.isnan(v) for v in res["overall"].values())

    def test_detections_on_an_image_without_objects_are_ignored(self, objects):
        ev = PoseEvaluator(objects)
        labels, poses = scene(1)[0]
        ev.update(prediction(labels, poses), target(labels, poses))
        ev.update(prediction([1, 2], [pose(1), pose(2)]), target([], []))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = ev.compute()
        assert res["num_instances"] == 3 and res["overall"]["auc_add"] == pytest.approx(100.0)
