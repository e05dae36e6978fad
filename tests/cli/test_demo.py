import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))
import tiny  # noqa: E402

from torchvision_pose.cli import main  # noqa: E402
from torchvision_pose.engine.checkpoint import load_checkpoint  # noqa: E402


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "tvpose demo --quick --output" in out


@pytest.mark.slow
def test_quick_demo_writes_the_report(tmp_path, capsys, monkeypatch):
    from torchvision_pose.engine import evaluate as evaluate_module

    seen = []  # the objects the demo's three evaluations score with
    real = evaluate_module.evaluate_model

    def spy(model, dataset, objects, **kwargs):
        seen.append((int(objects.symmetries.shape[1]), int(model.objects.symmetries.shape[1])))
        return real(model, dataset, objects, **kwargs)

    monkeypatch.setattr(evaluate_module, "evaluate_model", spy)
    out = tmp_path / "demo"
    with tiny.one_thread():
        assert main(["demo", "--quick", "--output", str(out), "--no-progress"]) == 0
    # The dataset's symmetries at the BOP toolkit's sampling, as `tvpose eval` uses, not the model's.
    assert len(seen) == 3 and all(used > own for used, own in seen), seen
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.md'}" in printed
    assert {"report.md", "metrics.json", "metrics.md", "add_curves.png", "adds_curves.png", "overlays",
            "checkpoint.pt", "data", "runs", "summary.json"} <= {p.name for p in out.iterdir()}
    report = (out / "report.md").read_text()
    assert "| detector | all | 6 |" in report and "| pose | pose | 4 |" in report
    assert "![ADD-S accuracy curves](adds_curves.png)" in report and "overlays/test_000.png" in report
    assert len(list((out / "overlays").glob("*.png"))) == 2
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_images"] == 4
    # the pose stage started from the detector stage and trained only the pose head
    detector = load_checkpoint(out / "runs" / "detector" / "checkpoint.pt")
    pose = load_checkpoint(out / "checkpoint.pt")
    assert pose["config"]["trainable"] == "pose" and pose["config"]["init"].endswith("detector/checkpoint.pt")
    key = "backbone.body.conv1.weight"
    assert (pose["model"][key] == detector["model"][key]).all()
    head = next(k for k in pose["model"] if k.startswith("roi_heads.pose_predictor") and k.endswith("weight"))
    assert not (pose["model"][head] == detector["model"][head]).all()
    # the learned pose is reported beside the box-only baseline, on detections and on GT boxes
    assert "## Learned pose against the box-only baselines" in report
    assert "| metric | learned pose head | box-only | fitted constant |" in report
    assert "median rotation error on ground-truth boxes:" in printed and "(box-only baseline" in printed
    assert "fitted constant code" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["gt_boxes"]) == {"learned", "box_only", "fitted_constant"}
    counts = {name: errors["num_instances"] for name, errors in summary["gt_boxes"].items()}
    assert len(set(counts.values())) == 1 and counts["learned"] > 0
    assert "median_rotation_error_deg" in summary["box_only_overall"]
    assert "median_rotation_error_deg" in summary["fitted_constant_overall"]
    assert (out / "fitted_constant" / "metrics.json").exists() and (out / "box_only" / "metrics.json").exists()
