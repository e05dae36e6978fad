import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))
import tiny  # noqa: E402

from torchvision_pose.cli import main  # noqa: E402
from torchvision_pose.engine.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "tvpose eval --checkpoint" in out


def test_eval_writes_json_markdown_and_curves(tmp_path, tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    out = tmp_path / "eval"
    with tiny.one_thread():
        assert main(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--output", str(out),
                     "--max-images", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"results: {out}/metrics.md" in printed and "evaluated 3 images" in printed
    assert {"metrics.json", "metrics.md", "add_curves.png", "adds_curves.png", "eval_info.json"} <= {
        p.name for p in out.iterdir()}
    result = json.loads((out / "metrics.json").read_text())
    assert result["num_images"] == 3 and "auc_adds" in result["overall"]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["split"] == "test" and info["dataset"] == "synthetic" and info["step"] == tiny.ITERATIONS
    assert (out / "metrics.md").read_text().startswith("| class | instances |")


def test_corrupt_checkpoint_is_a_clear_error(tmp_path, tmp_path_factory, capsys):
    good = (tiny.tiny_run(tmp_path_factory) / "checkpoint.pt").read_bytes()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(good[: len(good) // 3])
    assert main(["eval", "--checkpoint", str(bad), "--output", str(tmp_path / "e")]) == 1
    assert f"checkpoint {bad} is corrupt or truncated" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(tmp_path / "missing.pt"), "--output", str(tmp_path / "e")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_checkpoint_of_other_objects_says_what_differs(tmp_path, tmp_path_factory, capsys):
    ckpt = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    # The same objects in another unit (e.g. meshes in mm read as cm): 10x the diameters.
    ckpt["objects"] = dict(ckpt["objects"], diameters=ckpt["objects"]["diameters"] * 10)
    ckpt["model"]["roi_heads.objects.diameters"] = ckpt["objects"]["diameters"]
    other = save_checkpoint(ckpt, tmp_path / "other.pt")
    assert main(["eval", "--checkpoint", str(other), "--output", str(tmp_path / "e")]) == 1
    err = capsys.readouterr().err
    assert "the model's objects do not match the dataset" in err
    assert "object 1 (bracket) has a diameter of" in err


def test_missing_dataset_folder(tmp_path, tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    assert main(["eval", "--checkpoint", str(run), "--data", str(tmp_path / "nowhere"), "--output",
                 str(tmp_path / "e")]) == 1
    assert f"dataset folder {tmp_path / 'nowhere'} does not exist" in capsys.readouterr().err


def test_another_architecture_in_the_checkpoint_is_refused(tmp_path, tmp_path_factory, capsys):
    ckpt = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    ckpt["model"] = {k: (torch.zeros(1) if k.endswith("fpn.inner_blocks.0.0.weight") else v)
                     for k, v in ckpt["model"].items()}
    path = save_checkpoint(ckpt, tmp_path / "shapes.pt")
    assert main(["eval", "--checkpoint", str(path), "--output", str(tmp_path / "e")]) == 1
    assert "do not fit the model: 1 entries of another shape (e.g. ['backbone.fpn.inner_blocks.0.0.weight (1,)" in (
        capsys.readouterr().err)


def test_eval_uses_the_datasets_symmetries_at_bops_sampling(tmp_path, tmp_path_factory, monkeypatch):
    # The model samples the can's continuous symmetry at 36 angles for its loss; the BOP toolkit
    # evaluates at 315 (max_sym_disc_step 0.01), and so must tvpose eval.
    from torchvision_pose.objects import BOP_CONTINUOUS_STEPS

    seen = tiny.spy_on_evaluator_objects(monkeypatch)
    run = tiny.tiny_run(tmp_path_factory)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    can = ckpt["objects"]["names"].index("can")
    assert int(ckpt["objects"]["num_symmetries"][can]) == 36
    with tiny.one_thread():
        assert main(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--output", str(tmp_path / "e"),
                     "--max-images", "1"]) == 0
    assert BOP_CONTINUOUS_STEPS == 315 and int(seen[0].num_symmetries[can]) == 315
    assert int(seen[0].num_symmetries[ckpt["objects"]["names"].index("bracket")]) == 1


def test_score_threshold_lowers_the_checkpoints(tmp_path, tmp_path_factory, capsys):
    # A checkpoint whose model keeps no detection (box_score_thresh 1.0): eval keeps that by
    # default, and --score-threshold lowers it.
    ckpt = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    ckpt["builder_kwargs"] = dict(ckpt["builder_kwargs"], box_score_thresh=1.0)
    path = save_checkpoint(ckpt, tmp_path / "strict.pt")
    with tiny.one_thread():
        assert main(["eval", "--checkpoint", str(path), "--output", str(tmp_path / "a"), "--max-images", "2"]) == 0
        assert "(0 detected)" in capsys.readouterr().out
        assert main(["eval", "--checkpoint", str(path), "--output", str(tmp_path / "b"), "--max-images", "2",
                     "--score-threshold", "0"]) == 0
    assert "(0 detected)" not in capsys.readouterr().out
    assert json.loads((tmp_path / "a" / "eval_info.json").read_text())["score_threshold"] == 1.0
    assert json.loads((tmp_path / "b" / "eval_info.json").read_text())["score_threshold"] == 0.0
    with pytest.raises(SystemExit) as e:  # refused by the argument parser, before the checkpoint is read
        main(["eval", "--checkpoint", str(path), "--output", str(tmp_path / "c"), "--score-threshold", "2"])
    assert e.value.code == 2
    assert "argument --score-threshold: must be a number in [0, 1], instead got 2.0" in capsys.readouterr().err
