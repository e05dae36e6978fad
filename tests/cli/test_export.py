import json
import sys
import zipfile
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))
import tiny  # noqa: E402

from torchvision_pose.cli import main  # noqa: E402
from torchvision_pose.engine.builders import load_trained_model  # noqa: E402
from torchvision_pose.engine.evaluate import open_eval_dataset  # noqa: E402
from torchvision_pose.engine.export import OUTPUT_NAMES, PoseExportModule, compare_outputs  # noqa: E402


def _eager_and_inputs(tmp_path_factory):
    run = tiny.tiny_run(tmp_path_factory)
    model, objects, _ = load_trained_model(run)
    ds = open_eval_dataset("synthetic", tiny.data_dir(tmp_path_factory), "test", objects)
    # The export is traced on test image 0; it is checked here on other images.
    return run, PoseExportModule(model).eval(), [ds[i] for i in (1, 2, 3)]


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "--format onnx" in out


def test_method_script_fails_naming_the_python_call(tmp_path, tmp_path_factory, capsys):
    # As docs/export.md says: these models script, but the scripted program cannot be saved.
    run = tiny.tiny_run(tmp_path_factory)
    path = tmp_path / "model.pt"
    with tiny.one_thread():
        assert main(["export", "--checkpoint", str(run), "--output", str(path), "--method", "script"]) == 1
    assert "torch.jit.script cannot export the model (saving): Could not export Python function call" in (
        capsys.readouterr().err)
    assert not path.exists()


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:FutureWarning")
def test_torchscript_gives_the_eager_detections_and_poses(tmp_path, tmp_path_factory, capsys):
    run, eager, samples = _eager_and_inputs(tmp_path_factory)
    path = tmp_path / "model.pt"
    with tiny.one_thread():
        assert main(["export", "--checkpoint", str(run), "--output", str(path)]) == 0
    captured = capsys.readouterr()
    assert "matches eager mode on the example" in captured.out
    # Scripting is tried first and fails at saving (the pose decoding and loss stay Python calls,
    # docs/export.md); the note says at which stage and where in the source.
    assert "exported torchscript (trace)" in captured.out
    assert "note: torch.jit.script cannot export the model (saving): Could not export Python function" in (
        captured.err)
    assert 'File "' in captured.err and '.py", line' in captured.err
    assert "exported with torch.jit.trace instead, for images of 96x72 pixels" in captured.err
    with zipfile.ZipFile(path) as z:
        meta = json.loads(z.read(next(n for n in z.namelist() if n.endswith("extra/tvpose.json"))))
    assert meta["outputs"] == list(OUTPUT_NAMES) and meta["label_names"][0] == "bracket"
    exported = torch.jit.load(str(path))
    with torch.no_grad(), tiny.one_thread():
        for image, target in samples:
            expected = eager(image, target["intrinsics"])
            actual = exported(image, target["intrinsics"])
            assert expected[0].shape[0] > 0  # detections to compare
            diffs = compare_outputs(expected, actual)
            assert max(diffs.values()) < 1e-4, diffs
            assert torch.equal(expected[1], actual[1])  # labels


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:FutureWarning")
def test_a_traced_export_refuses_images_of_another_size(tmp_path, tmp_path_factory):
    # The tracer may record the resize's size-dependent values as constants: another size would
    # give wrong boxes and poses silently, so the program refuses it.
    from torchvision_pose.engine.export import export_model

    run, eager, samples = _eager_and_inputs(tmp_path_factory)
    model, objects, _ = load_trained_model(run)
    image, target = samples[0]
    with tiny.one_thread():
        export_model(model, objects, tmp_path / "m.pt", (image, target["intrinsics"]), method="trace")
        exported = torch.jit.load(str(tmp_path / "m.pt"))
        with pytest.raises(torch.jit.Error, match=r"takes images of 96x72 pixels .*instead got 80x72"):
            exported(image[:, :, :80].contiguous(), target["intrinsics"])
        other = samples[1][0]  # the same size, other content: computed by the graph
        assert max(compare_outputs(eager(other, target["intrinsics"]), exported(other, target["intrinsics"]))
                   .values()) < 1e-4


class _ReadsKAsNumbers(torch.nn.Module):
    """A pose model that reads the camera as Python numbers: a trace records them as constants."""

    def forward(self, images, intrinsics):
        fx = float(intrinsics[0][0, 0])
        zero = images[0].mean() * 0
        return [{"boxes": torch.tensor([[1.0, 1.0, 9.0, 9.0]]) + zero, "labels": torch.ones(1, dtype=torch.int64),
                 "scores": torch.ones(1) + zero, "rotations": torch.eye(3)[None] + zero,
                 "quaternions": torch.tensor([[1.0, 0.0, 0.0, 0.0]]) + zero,
                 "translations": torch.tensor([[0.0, 0.0, fx / 1000]]) + zero}]


def test_a_trace_that_fixed_the_camera_is_refused(tmp_path):
    # The example's K gives the same output traced and eager; the second input's other K shows
    # the trace ignoring it, so the export fails and leaves no file.
    from torchvision_pose.engine.export import ExportError, export_model
    from torchvision_pose.objects import ObjectSet

    points = torch.rand(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    objects = ObjectSet.from_points([points], ["cube"])
    K = torch.tensor([[100.0, 0.0, 20.0], [0.0, 100.0, 15.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ExportError, match=r"does not reproduce eager mode on a second input \(the example mirrored, "
                                          r"another K\): largest differences \{'translations': 0\.02[45]"):
        export_model(_ReadsKAsNumbers(), objects, tmp_path / "m.pt", (torch.rand(3, 30, 40), K), method="trace")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match=r"^example K must have shape \(3, 3\), instead got \(1, 3, 3\)$"):
        export_model(_ReadsKAsNumbers(), objects, tmp_path / "m.pt", (torch.rand(3, 30, 40), K[None]), method="trace")
    with pytest.raises(ValueError, match=r"^example image must have shape \(3, H, W\), instead got "
                                         r"\(1, 3, 30, 40\)$"):
        export_model(_ReadsKAsNumbers(), objects, tmp_path / "m.pt", (torch.rand(1, 3, 30, 40), K), method="trace")


def test_a_run_on_real_data_not_on_disk_needs_an_example(tmp_path_factory):
    from torchvision_pose.engine.export import example_input

    _, objects, _ = load_trained_model(tiny.tiny_run(tmp_path_factory))
    with pytest.raises(ValueError, match=r"the run's bop data \(/nowhere\) is not on disk here; give --image"):
        example_input({"config": {"dataset": "bop", "data": "/nowhere", "synthetic_size": [320, 240]}}, objects)
    # --intrinsics alone would be ignored: the example would be another image with its own camera.
    with pytest.raises(ValueError, match=r"--intrinsics describes the camera of --image, instead got no --image"):
        example_input({"config": {"dataset": "synthetic", "synthetic_size": [64, 48]}}, objects,
                      intrinsics="100,100,32,24")
    with pytest.raises(ValueError, match=r"--image needs --intrinsics"):
        example_input({"config": {}}, objects, image="photo.png")


def test_onnx_gives_the_eager_detections_and_poses(tmp_path, tmp_path_factory):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    run, eager, samples = _eager_and_inputs(tmp_path_factory)
    path = tmp_path / "model.onnx"
    with tiny.one_thread():
        assert main(["export", "--checkpoint", str(run), "--format", "onnx", "--output", str(path)]) == 0
    assert json.loads(path.with_suffix(".json").read_text())["format"] == "onnx"
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad(), tiny.one_thread():
        for image, target in samples:
            expected = eager(image, target["intrinsics"])
            actual = session.run(None, {"image": image.numpy(), "K": target["intrinsics"].numpy()})
            diffs = compare_outputs(expected, tuple(torch.from_numpy(a) for a in actual))
            assert max(diffs.values()) < 1e-4, diffs


def test_export_errors(tmp_path, capsys):
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--output", str(tmp_path / "m.pt")]) == 1
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:FutureWarning")
def test_an_example_without_detections_is_said_to_check_no_poses(tmp_path, tmp_path_factory):
    from torchvision_pose.engine.export import export_model

    run, _, samples = _eager_and_inputs(tmp_path_factory)
    model, objects, _ = load_trained_model(run)
    model.roi_heads.score_thresh = 2.0  # no score reaches it: no detections on any image
    image, target = samples[0]
    with tiny.one_thread():
        result = export_model(model, objects, tmp_path / "m.pt", (image, target["intrinsics"]), method="trace")
    assert result.num_detections == 0 and result.verified
    assert any("the example gave no detections, so the check compared no poses" in n for n in result.notes)
    assert (tmp_path / "m.pt").exists() and not (tmp_path / ".m.pt.tmp").exists()


def test_example_input_falls_back_from_split_to_split_to_noise(tmp_path_factory):
    from torchvision_pose.engine.export import example_input

    run = tiny.tiny_run(tmp_path_factory)
    _, objects, _ = load_trained_model(run)
    data = str(tiny.data_dir(tmp_path_factory))
    test0, _ = open_eval_dataset("synthetic", data, "test", objects)[0]
    base = {"dataset": "synthetic", "data": data, "synthetic_size": [40, 30]}
    # the validation split's first image; a missing one falls back to the training split
    img, K = example_input({"config": {**base, "val_split": "test", "split": "nope"}}, objects)
    assert torch.equal(img, test0) and K.shape == (3, 3)
    img, _ = example_input({"config": {**base, "val_split": "nope", "split": "test"}}, objects)
    assert torch.equal(img, test0)
    # neither split there: noise of the run's synthetic size; image_size: noise, data or not
    img, _ = example_input({"config": {**base, "val_split": "nope", "split": "none_either"}}, objects)
    assert img.shape == (3, 30, 40)
    img, K = example_input({"config": {**base, "val_split": "test"}}, objects, image_size=(64, 48))
    assert img.shape == (3, 48, 64) and not torch.equal(img[:, :1, :1], test0[:, :1, :1])
