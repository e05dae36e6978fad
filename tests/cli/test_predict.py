import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))
import tiny  # noqa: E402

from torchvision_pose.cli import main  # noqa: E402
from torchvision_pose.metrics import read_bop_results  # noqa: E402


def _scene(tmp_path_factory) -> Path:
    return tiny.data_dir(tmp_path_factory) / "test" / "000000"


def _K_arg(scene: Path) -> str:
    K = json.loads((scene / "scene_camera.json").read_text())["0"]["cam_K"]
    return ",".join(str(v) for v in K)


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["predict", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "scene_camera.json" in out


def test_folder_with_one_camera(tmp_path, tmp_path_factory, capsys):
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    out = tmp_path / "pred"
    with tiny.one_thread():
        assert main(["predict", "--checkpoint", str(run), "--images", str(scene / "rgb"), "--intrinsics",
                     _K_arg(scene), "--score-threshold", "0", "--output", str(out)]) == 0
    assert "4 images" in capsys.readouterr().out
    files = sorted((out / "predictions").iterdir())
    assert [f.name for f in files] == [f"000000_{i:06d}.json" for i in range(4)]
    record = json.loads(files[0].read_text())
    assert record["im_id"] == 0 and record["scene_id"] == 0 and (record["width"], record["height"]) == (96, 72)
    det = record["detections"][0]
    assert {"label", "label_id", "obj_id", "score", "box", "R_m2c", "t_m2c", "quaternion_wxyz"} <= set(det)
    assert det["label"] in ("bracket", "house", "mug", "stairs", "cheese", "can")
    R = np.array(det["R_m2c"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and len(det["t_m2c"]) == 3
    scores = [d["score"] for d in record["detections"]]
    assert scores == sorted(scores, reverse=True)
    assert len(list((out / "overlays").glob("*.png"))) == 4


def test_glob_with_scene_camera_and_bop_csv(tmp_path, tmp_path_factory, capsys):
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    out = tmp_path / "pred"
    with tiny.one_thread():
        assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"),
                     "--images", str(scene / "rgb" / "00000[12].png"),
                     "--intrinsics", str(scene / "scene_camera.json"), "--score-threshold", "0.0", "--bop-csv",
                     "--no-overlays", "--output", str(out)]) == 0
    rows = read_bop_results(out / "results.csv")
    assert {r["im_id"] for r in rows} == {1, 2} and {r["scene_id"] for r in rows} == {0}
    n = sum(len(json.loads(p.read_text())["detections"]) for p in (out / "predictions").iterdir())
    assert len(rows) == n > 0
    assert not (out / "overlays").exists()
    # Again into the same folder: its old files would mix with the new ones, unless replaced.
    args = ["predict", "--checkpoint", str(run), "--images", str(scene / "rgb" / "000001.png"), "--intrinsics",
            str(scene / "scene_camera.json"), "--no-overlays", "--bop-csv", "--output", str(out)]
    assert main(args) == 1
    assert f"{out} holds the outputs of an earlier prediction (3 files" in capsys.readouterr().err
    with tiny.one_thread():
        assert main([*args, "--overwrite"]) == 0
    assert [p.name for p in (out / "predictions").iterdir()] == ["000000_000001.json"]
    assert {r["im_id"] for r in read_bop_results(out / "results.csv")} <= {1}


def test_a_run_that_fails_halfway_leaves_the_earlier_outputs_as_they_were(tmp_path, tmp_path_factory, capsys):
    # --overwrite replaces the earlier outputs only once the new ones are complete: here the second
    # image is refused (the same BOP id as the first) after the first was predicted.
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    out = tmp_path / "pred"
    common = ["predict", "--checkpoint", str(run), "--intrinsics", _K_arg(scene), "--score-threshold", "0.0",
              "--bop-csv", "--batch-size", "1", "--output", str(out)]
    with tiny.one_thread():
        assert main([*common, "--images", str(scene / "rgb" / "000002.png")]) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert {str(p) for p in before} >= {"predictions/000000_000002.json", "results.csv", "overlays/000000_000002.png"}
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(scene / "rgb" / "000001.png", tmp_path / folder / "000001.png")
    with tiny.one_thread():
        assert main([*common, "--images", str(tmp_path / "*" / "000001.png"), "--overwrite"]) == 1
    assert "would both be scene 0 image 1 of the BOP results" in capsys.readouterr().err
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing replaced, nothing of the failed run left
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # its temporary folder is gone
    with tiny.one_thread():
        assert main([*common, "--images", str(scene / "rgb" / "000001.png"), "--overwrite"]) == 0
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "overlays/000000_000001.png", "predictions/000000_000001.json", "results.csv"]


def test_two_images_of_one_name_or_bop_id_are_refused(tmp_path, tmp_path_factory, capsys):
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(scene / "rgb" / "000001.png", tmp_path / folder / "000001.png")
    args = ["predict", "--checkpoint", str(run), "--images", str(tmp_path / "*" / "000001.png"),
            "--intrinsics", _K_arg(scene), "--no-overlays"]
    with tiny.one_thread():
        # the JSON files are told apart by a suffix; the BOP CSV has no room for one
        assert main([*args, "--output", str(tmp_path / "o")]) == 0
        assert sorted(p.name for p in (tmp_path / "o" / "predictions").iterdir()) == ["000001.json", "000001_1.json"]
        assert main([*args, "--bop-csv", "--output", str(tmp_path / "csv")]) == 1
    err = capsys.readouterr().err
    assert "b/000001.png and" in err and "a/000001.png would both be scene 0 image 1 of the BOP results" in err


def test_video_file(tmp_path, tmp_path_factory):
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (96, 72))
    for i in range(3):
        writer.write(cv2.imread(str(scene / "rgb" / f"{i:06d}.png")))
    writer.release()
    out = tmp_path / "pred"
    with tiny.one_thread():
        assert main(["predict", "--checkpoint", str(run), "--images", str(video), "--intrinsics", _K_arg(scene),
                     "--stride", "2", "--score-threshold", "0", "--output", str(out)]) == 0
    assert sorted(p.stem for p in (out / "predictions").iterdir()) == ["frame_000000", "frame_000002"]


@pytest.mark.parametrize("flag, value, message", [
    ("--stride", "0", "argument --stride: must be a positive integer, instead got 0"),
    ("--max-images", "-1", "argument --max-images: must be a positive integer, instead got -1"),
    ("--score-threshold", "1.5", "argument --score-threshold: must be a number in [0, 1], instead got 1.5"),
    ("--score-threshold", "nan", "argument --score-threshold: must be a number in [0, 1], instead got nan"),
])
def test_bad_numbers_are_refused_naming_the_flag(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit) as e:
        main(["predict", "--checkpoint", "c.pt", "--images", "x", "--output", str(tmp_path), flag, value])
    assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("command", ["eval", "export"])
def test_eval_and_export_refuse_a_score_threshold_outside_0_1(tmp_path, capsys, command):
    with pytest.raises(SystemExit):
        main([command, "--checkpoint", "c.pt", "--output", str(tmp_path / "o"), "--score-threshold", "-0.1"])
    assert "argument --score-threshold: must be a number in [0, 1], instead got -0.1" in capsys.readouterr().err


def test_images_without_intrinsics(tmp_path, tmp_path_factory, capsys):
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    assert main(["predict", "--checkpoint", str(run), "--images", str(scene / "rgb"), "--output", str(tmp_path)]) == 1
    assert "the images have no intrinsics: give --intrinsics" in capsys.readouterr().err
    # a scene_camera.json that lacks some of the images
    images = tmp_path / "imgs"
    images.mkdir()
    shutil.copy(scene / "rgb" / "000000.png", images / "000007.png")
    assert main(["predict", "--checkpoint", str(run), "--images", str(images), "--intrinsics",
                 str(scene / "scene_camera.json"), "--output", str(tmp_path / "o")]) == 1
    assert "has no intrinsics for image 7" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(run), "--images", str(tmp_path / "none"), "--intrinsics", "1,1,1,1",
                 "--output", str(tmp_path / "o")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_a_principal_point_outside_the_image_warns_once(tmp_path, tmp_path_factory):
    # 640x480 intrinsics given for the 96x72 images: predictions run, with one warning (not one
    # per image) that names the principal point and the image size
    run, scene = tiny.tiny_run(tmp_path_factory), _scene(tmp_path_factory)
    outside = r"principal point \(cx, cy\) = \(320, 240\) lies outside the 96x72 image"
    with pytest.warns(RuntimeWarning, match=outside) as rec:
        with tiny.one_thread():
            assert main(["predict", "--checkpoint", str(run), "--images", str(scene / "rgb"), "--intrinsics",
                         "600,600,320,240", "--no-overlays", "--output", str(tmp_path / "p")]) == 0
    assert sum("principal point" in str(w.message) for w in rec) == 1
