import json

import cv2
import numpy as np
import pytest
import torch

from torchvision_pose.engine.predict import InputImage, detections_to_json, iter_images, parse_intrinsics
from torchvision_pose.objects import ObjectSet

K = [[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]]


class TestParseIntrinsics:
    def test_numbers(self):
        assert parse_intrinsics("500,510,320,240").K.tolist() == K
        assert parse_intrinsics("500 0 320 0 510 240 0 0 1").K.tolist() == K
        assert parse_intrinsics("[500, 0, 320, 0, 510, 240, 0, 0, 1]").K.tolist() == K

    @pytest.mark.parametrize("content", [K, sum(K, []), {"K": K}, {"cam_K": sum(K, [])},
                                         {"fx": 500, "fy": 510, "cx": 320, "cy": 240, "width": 640}])
    def test_json_files(self, tmp_path, content):
        path = tmp_path / "camera.json"
        path.write_text(json.dumps(content))
        assert parse_intrinsics(str(path)).K.tolist() == K

    def test_scene_camera_json_is_per_image(self, tmp_path):
        path = tmp_path / "scene_camera.json"
        path.write_text(json.dumps({"3": {"cam_K": sum(K, []), "depth_scale": 1.0}, "4": {"cam_K": sum(K, [])}}))
        intr = parse_intrinsics(str(path))
        img = torch.zeros(3, 2, 2, dtype=torch.uint8)
        assert intr.for_image(InputImage("000003", img, im_id=3)).tolist() == K
        with pytest.raises(ValueError, match=r"has no intrinsics for image 9 .*covers 2 image ids in \[3, 4\]"):
            intr.for_image(InputImage("000009", img, im_id=9))
        with pytest.raises(ValueError, match="has no numeric name"):
            intr.for_image(InputImage("photo", img))

    def test_a_scenes_camera_file_refuses_another_scenes_images(self, tmp_path):
        # Image ids repeat across BOP scenes: scene 6's image 3 must not get scene 5's K.
        path = tmp_path / "000005" / "scene_camera.json"
        path.parent.mkdir()
        path.write_text(json.dumps({"3": {"cam_K": sum(K, [])}}))
        intr = parse_intrinsics(str(path))
        img = torch.zeros(3, 2, 2, dtype=torch.uint8)
        assert intr.scene_id == 5
        assert intr.for_image(InputImage("000005_000003", img, im_id=3, scene_id=5)).tolist() == K
        assert intr.for_image(InputImage("000003", img, im_id=3)).tolist() == K  # outside a scene folder
        with pytest.raises(ValueError, match=r"is scene 5's camera file, but the image 000006_000003 is in scene 6"):
            intr.for_image(InputImage("000006_000003", img, im_id=3, scene_id=6))

    @pytest.mark.parametrize("spec, message", [
        ("1,2,3", "must be a 3x3 matrix"),
        ("a,b,c,d", "must be 9 numbers"),
        ("0,0,1,1", "positive focal lengths"),
        ("missing/camera.json", "does not exist"),
    ])
    def test_bad_values(self, spec, message):
        with pytest.raises((ValueError, FileNotFoundError), match=message):
            parse_intrinsics(spec)

    def test_json_without_intrinsics(self, tmp_path):
        path = tmp_path / "c.json"
        path.write_text(json.dumps({"width": 640}))
        with pytest.raises(ValueError, match="found no intrinsics"):
            parse_intrinsics(str(path))


def _write_images(folder, n=3):
    folder.mkdir(parents=True)
    for i in range(n):
        img = np.zeros((4, 6, 3), np.uint8)
        img[..., 2] = 10 * i  # BGR on disk: red channel
        cv2.imwrite(str(folder / f"{i:06d}.png"), img)


def test_scene_ids_come_from_the_paths_as_given_symlinks_not_resolved(tmp_path, monkeypatch):
    # A scene folder linked under another name (test/000001 -> /mnt/bop/test/000048) is scene 1
    # for its images and for its camera file alike; a relative path from inside it has its id too.
    real = tmp_path / "mnt" / "000048"
    _write_images(real / "rgb", n=1)
    (real / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": sum(K, [])}}))
    (tmp_path / "test").mkdir()
    (tmp_path / "test" / "000001").symlink_to(real, target_is_directory=True)
    linked = tmp_path / "test" / "000001"
    intr = parse_intrinsics(str(linked / "scene_camera.json"))
    (item,) = iter_images(str(linked / "rgb"))
    assert (intr.scene_id, item.scene_id) == (1, 1)
    assert intr.for_image(item).tolist() == K
    monkeypatch.chdir(real)  # (the working directory is the resolved one: no link name to keep)
    (item,) = iter_images("rgb")
    assert (item.scene_id, item.im_id) == (48, 0)


def test_iter_images_folder_glob_and_bop_ids(tmp_path):
    _write_images(tmp_path / "000007" / "rgb")
    items = list(iter_images(str(tmp_path / "000007" / "rgb")))
    assert [(i.name, i.im_id, i.scene_id) for i in items] == [(f"000007_{k:06d}", k, 7) for k in range(3)]
    assert items[2].image.shape == (3, 4, 6) and int(items[2].image[0, 0, 0]) == 20  # RGB order
    globbed = list(iter_images(str(tmp_path / "*" / "rgb" / "00000[02].png")))
    assert [i.im_id for i in globbed] == [0, 2]
    assert [i.im_id for i in iter_images(str(tmp_path / "000007" / "rgb"), stride=2)] == [0, 2]


def test_iter_images_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list(iter_images(str(tmp_path / "nope")))
    with pytest.raises(FileNotFoundError, match="holds no image"):
        list(iter_images(str(tmp_path)))
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read the image"):
        list(iter_images(str(tmp_path / "broken.png")))


def test_detections_to_json_sorted_and_thresholded():
    objs = ObjectSet.from_points([torch.rand(50, 3) * 0.1 for _ in range(2)], names=["a", "b"], num_points=8,
                                 obj_ids=[5, 9])
    pred = {"labels": torch.tensor([1, 2, 2]), "scores": torch.tensor([0.2, 0.9, 0.6]),
            "boxes": torch.tensor([[0.0, 0, 1, 1]] * 3), "rotations": torch.eye(3).expand(3, 3, 3),
            "quaternions": torch.tensor([[1.0, 0, 0, 0]] * 3), "translations": torch.tensor([[0.0, 0, 0.5]] * 3)}
    dets = detections_to_json(pred, objs, score_threshold=0.5)
    assert [(d["label"], d["obj_id"], round(d["score"], 2)) for d in dets] == [("b", 9, 0.9), ("b", 9, 0.6)]
    assert dets[0]["t_m2c"] == [0.0, 0.0, 0.5] and dets[0]["quaternion_wxyz"] == [1.0, 0.0, 0.0, 0.0]
