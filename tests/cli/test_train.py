import errno
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))
import tiny  # noqa: E402

from torchvision_pose.cli import main  # noqa: E402
from torchvision_pose.engine import checkpoint as ckpt_mod  # noqa: E402
from torchvision_pose.engine.checkpoint import load_checkpoint  # noqa: E402
from torchvision_pose.engine.run_log import read_metrics_csv  # noqa: E402


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "tvpose train --dataset synthetic" in out and "torchrun" in out


def test_tiny_run_writes_the_run_folder(tmp_path_factory):
    run = tiny.tiny_run(tmp_path_factory)
    assert {"config.yaml", "checkpoint.pt", "metrics.csv", "tensorboard", "eval", "summary.json"} <= {
        p.name for p in run.iterdir()}
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == tiny.ITERATIONS and ckpt["builder"] == "posercnn_resnet18_fpn"
    assert ckpt["config"] == yaml.safe_load((run / "config.yaml").read_text())
    assert ckpt["objects"]["names"][:2] == ["bracket", "house"]
    assert {"optimizer", "scheduler", "rng"} <= set(ckpt)
    rows = read_metrics_csv(run / "metrics.csv")
    assert [r["step"] for r in rows if r["tag"] == "train/loss_pose"] == list(range(1, tiny.ITERATIONS + 1))
    assert any(r["tag"] == "val/auc_adds" for r in rows)
    assert json.loads((run / "eval" / "metrics.json").read_text())["num_images"] == 4
    assert (run / "eval" / "add_curves.png").stat().st_size > 0


def test_yaml_keys_are_the_flags_and_flags_win(tmp_path, tmp_path_factory, capsys):
    from torchvision_pose.cli import build_parser
    from torchvision_pose.cli.train import config_from_args

    run = tiny.tiny_run(tmp_path_factory)
    options = yaml.safe_load((run / "config.yaml").read_text())
    del options["batch_size"]
    options.update({"batch-size": 1, "lr": 0.5})
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(options))
    args = build_parser().parse_args(["train", "--config", str(path), "--lr", "0.02"])
    cfg = config_from_args(args)
    assert (cfg.batch_size, cfg.lr, cfg.model_kwargs["fpn_out_channels"]) == (1, 0.02, 32)
    path.write_text("batch_sise: 2\n")
    assert main(["train", "--config", str(path)]) == 1
    assert "unknown option 'batch_sise'" in capsys.readouterr().err


def test_sigkilled_run_resumes_to_the_same_weights(tmp_path, tmp_path_factory):
    reference = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    out = tmp_path / "killed"
    args = tiny.train_args(out, tiny.data_dir(tmp_path_factory))
    proc = subprocess.Popen([sys.executable, "-m", "torchvision_pose", *args], stderr=subprocess.PIPE, text=True,
                            env=tiny.subprocess_env())
    for line in proc.stderr:
        if "checkpoint saved" in line and "(step 2)" in line:
            proc.send_signal(signal.SIGKILL)
            break
    proc.stderr.close()
    assert proc.wait(timeout=120) == -signal.SIGKILL
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2

    with tiny.one_thread():
        assert main(["train", "--output", str(out), "--resume"]) == 0
    resumed = load_checkpoint(out / "checkpoint.pt")
    assert resumed["step"] == reference["step"]
    for key, value in reference["model"].items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(resumed["model"][key], value), key
    rows = read_metrics_csv(out / "metrics.csv")
    steps = [r["step"] for r in rows if r["tag"] == "train/loss"]
    assert steps == list(range(1, tiny.ITERATIONS + 1))  # no step logged twice
    # the run folder records the run, not the resume: its config.yaml repeats the run from the start
    recorded = yaml.safe_load((out / "config.yaml").read_text())
    assert recorded["resume"] is None and resumed["config"] == recorded
    # step times cover both parts of the run (2 steps before the kill, 4 after: none is warm-up)
    summary = json.loads((out / "summary.json").read_text())
    assert resumed["step_time"]["steps"] == tiny.ITERATIONS
    assert summary["mean_step_time_s"] == pytest.approx(resumed["step_time"]["mean_s"])
    assert summary["mean_step_time_s"] > 0
    # resuming the finished run trains nothing and keeps the run's step time
    with tiny.one_thread():
        assert main(["train", "--output", str(out), "--resume"]) == 0
    assert json.loads((out / "summary.json").read_text())["mean_step_time_s"] == summary["mean_step_time_s"]


def test_synthetic_run_records_its_data_folder_and_a_resume_elsewhere_reads_it(tmp_path):
    # Without --data the images go to OUTPUT/data; the run records that folder, so its resume into
    # another --output reads those images instead of rendering them again into the new folder.
    run_a, run_b = tmp_path / "a", tmp_path / "b"
    args = tiny.train_args(run_a, tmp_path / "unused", iterations=2)
    i = args.index("--data")
    del args[i:i + 2]
    with tiny.one_thread():
        assert main(args) == 0
    data = run_a / "data"
    assert (data / "train").is_dir()
    assert yaml.safe_load((run_a / "config.yaml").read_text())["data"] == str(data.resolve())
    assert load_checkpoint(run_a / "checkpoint.pt")["config"]["data"] == str(data.resolve())
    rendered = sorted(p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file())
    with tiny.one_thread():
        assert main(["train", "--resume", str(run_a / "checkpoint.pt"), "--output", str(run_b)]) == 0
    assert (run_b / "checkpoint.pt").exists() and not (run_b / "data").exists()
    assert sorted(p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file()) == rendered  # read, not rewritten
    assert yaml.safe_load((run_b / "config.yaml").read_text())["data"] == str(data.resolve())

    # The run folder moved (its data inside it): the resume finds the data in the new folder
    # instead of rendering it again where the folder was.
    import shutil

    moved = tmp_path / "moved"
    shutil.move(run_a, moved)
    with tiny.one_thread():
        assert main(["train", "--resume", str(moved / "checkpoint.pt")]) == 0
    assert not run_a.exists()
    assert yaml.safe_load((moved / "config.yaml").read_text())["data"] == str((moved / "data").resolve())
    assert sorted(p.stat().st_mtime_ns for p in (moved / "data").rglob("*") if p.is_file()) == rendered


def test_resume_of_another_runs_checkpoint_into_a_run_folder_is_refused(tmp_path, tmp_path_factory, capsys):
    import shutil

    run = tiny.tiny_run(tmp_path_factory)
    other = tmp_path / "other"
    shutil.copytree(run, other)
    before = (other / "checkpoint.pt").read_bytes()
    assert main(["train", "--output", str(other), "--resume", str(run / "checkpoint.pt")]) == 1
    assert f"{other} already holds a training run" in capsys.readouterr().err
    assert (other / "checkpoint.pt").read_bytes() == before


def test_resume_of_a_checkpoint_without_training_state_says_to_use_init(tmp_path, tmp_path_factory, capsys):
    # An inference checkpoint (weights, objects, config; no optimizer): a KeyError traceback before.
    ckpt = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    for key in ("optimizer", "scheduler"):
        ckpt.pop(key)
    path = tmp_path / "weights_only" / "model.pt"
    path.parent.mkdir()
    ckpt_mod.save_checkpoint(ckpt, path)
    assert main(["train", "--output", str(tmp_path / "new"), "--resume", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"{path}: holds no optimizer, scheduler to resume training from" in err and "with --init instead" in err


def test_resume_of_a_pretrained_backbones_run_needs_no_network(tmp_path, tmp_path_factory, monkeypatch):
    # The run started from ImageNet weights (their download stood in for here); resuming it on
    # an offline machine rebuilds that architecture and loads the checkpoint, downloading nothing.
    import torchvision.models._api

    from torchvision_pose.engine.builders import skip_weight_downloads

    out = tmp_path / "pretrained"
    args = [*tiny.train_args(out, tiny.data_dir(tmp_path_factory), iterations=2),
            "--weights-backbone", "ResNet18_Weights.IMAGENET1K_V1"]
    with tiny.one_thread(), skip_weight_downloads():
        assert main(args) == 0

    def refuse(*a, **k):
        raise AssertionError("resuming must not download weights")

    # WeightsEnum.get_state_dict calls the name torchvision.models._api imported, not torch.hub's.
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", refuse)
    with tiny.one_thread():
        assert main(["train", "--output", str(out), "--resume"]) == 0
        assert main(["eval", "--checkpoint", str(out), "--output", str(tmp_path / "e"), "--max-images", "1"]) == 0


def test_resume_of_a_checkpoint_file_without_output_continues_in_its_folder(tmp_path, tmp_path_factory,
                                                                             monkeypatch, capsys):
    # `--resume RUN/checkpoint.pt` alone continues that run, in its folder, not in ./runs/train.
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(tiny.tiny_run(tmp_path_factory), run)
    monkeypatch.chdir(tmp_path)
    with tiny.one_thread():
        assert main(["train", "--resume", str(run / "checkpoint.pt"), "--iterations", str(tiny.ITERATIONS)]) == 0
    assert not (tmp_path / "runs").exists()
    assert json.loads((run / "summary.json").read_text())["checkpoint"] == str(run / "checkpoint.pt")
    assert f"continuing in {run}, the folder of {run / 'checkpoint.pt'}" in capsys.readouterr().err


def test_resume_of_a_finished_checkpoint_into_a_new_folder_writes_the_checkpoint_it_reports(
        tmp_path, tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    out = tmp_path / "new"
    with tiny.one_thread():
        assert main(["train", "--output", str(out), "--resume", str(run / "checkpoint.pt")]) == 0
    assert f"checkpoint: {out / 'checkpoint.pt'}" in capsys.readouterr().out
    copied = load_checkpoint(out / "checkpoint.pt")
    assert copied["step"] == tiny.ITERATIONS and copied["config"]["output"] == str(out)
    original = load_checkpoint(run / "checkpoint.pt")
    assert all(torch.equal(copied["model"][k], v) for k, v in original["model"].items() if torch.is_tensor(v))


def test_resume_of_a_run_whose_final_evaluation_failed_evaluates_instead_of_reporting_old_metrics(
        tmp_path, tmp_path_factory, capsys):
    # The final step's checkpoint is saved before its evaluation; that evaluation failing (out of
    # memory, say) left it marked, with the previous evaluation's metrics (none here).
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny.tiny_run(tmp_path_factory), run)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert "evaluation_pending" not in ckpt and ckpt["metrics"]  # a finished run's: evaluated
    ckpt_mod.save_checkpoint({**ckpt, "metrics": {}, "evaluation_pending": True}, run / "checkpoint.pt")
    final_rows = [r for r in read_metrics_csv(run / "metrics.csv") if r["step"] == tiny.ITERATIONS]
    assert any(r["tag"].startswith("val/") for r in final_rows)  # logged before the (lost) second save
    with tiny.one_thread():
        assert main(["train", "--resume", str(run / "checkpoint.pt")]) == 0
    rows = [r for r in read_metrics_csv(run / "metrics.csv") if r["step"] == tiny.ITERATIONS]
    assert sorted(r["tag"] for r in rows) == sorted(r["tag"] for r in final_rows)  # once each, not twice
    summary = json.loads((run / "summary.json").read_text())
    assert summary["step"] == tiny.ITERATIONS and "auc_adds" in summary["metrics"]
    resumed = load_checkpoint(run / "checkpoint.pt")
    assert "evaluation_pending" not in resumed and resumed["metrics"] == summary["metrics"]
    assert resumed["losses"] == ckpt["losses"] == summary["losses"] and ckpt["losses"]  # kept, not emptied
    assert all(torch.equal(resumed["model"][k], v) for k, v in ckpt["model"].items() if torch.is_tensor(v))


def test_init_is_recorded_absolute_and_may_be_named_otherwise_on_resume(tmp_path, tmp_path_factory,
                                                                         monkeypatch):
    import shutil

    (tmp_path / "base").mkdir()
    shutil.copy(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt", tmp_path / "base" / "checkpoint.pt")
    monkeypatch.chdir(tmp_path)
    args = tiny.train_args(tmp_path / "r", tiny.data_dir(tmp_path_factory), iterations=1)
    with tiny.one_thread():
        assert main([*args, "--init", "base/checkpoint.pt"]) == 0
        recorded = yaml.safe_load((tmp_path / "r" / "config.yaml").read_text())
        assert recorded["init"] == str(tmp_path / "base" / "checkpoint.pt")  # `--config` works from anywhere
        assert main(["train", "--output", str(tmp_path / "r"), "--resume",
                     "--init", str(tmp_path / "base" / "checkpoint.pt")]) == 0


def test_resume_on_a_training_split_of_another_size_is_refused(tmp_path, tmp_path_factory, capsys):
    # --data may name the same data elsewhere; other data (here: a run that trained on 5 images,
    # resumed on the 8 of this folder) changes the data order and schedule.
    import shutil

    from torchvision_pose.engine.checkpoint import save_checkpoint

    run = tmp_path / "copy"
    shutil.copytree(tiny.tiny_run(tmp_path_factory), run)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["train_images"] == 8
    save_checkpoint({**ckpt, "train_images": 5}, run / "checkpoint.pt")
    (run / "config.yaml").write_text("# as it was\n")
    assert main(["train", "--output", str(run), "--resume"]) == 1
    err = capsys.readouterr().err
    assert "its run trained on 5 images of split 'train', the data" in err and "holds 8 there" in err
    assert (run / "config.yaml").read_text() == "# as it was\n"  # a refused resume changes nothing


def test_validation_uses_the_datasets_symmetries_at_bops_sampling(tmp_path, tmp_path_factory, monkeypatch):
    # As tvpose eval does: the val/ metrics of a run and tvpose eval on its checkpoint agree.
    seen = tiny.spy_on_evaluator_objects(monkeypatch)
    args = tiny.train_args(tmp_path / "r", tiny.data_dir(tmp_path_factory), iterations=1)
    with tiny.one_thread():
        assert main([*args, "--val-max-images", "1"]) == 0
    can = seen[0].names.index("can")
    assert int(seen[0].num_symmetries[can]) == 315
    assert int(load_checkpoint(tmp_path / "r" / "checkpoint.pt")["objects"]["num_symmetries"][can]) == 36


def test_resume_refuses_changed_options(tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    assert main(["train", "--output", str(run), "--resume", "--lr", "0.5"]) == 1
    assert "lr: 0.01 -> 0.5" in capsys.readouterr().err


def test_missing_dataset_and_checkpoint_paths(tmp_path, capsys):
    assert main(["train", "--dataset", "bop", "--data", str(tmp_path / "nope"), "--output", str(tmp_path / "r")]) == 1
    assert f"dataset folder {tmp_path / 'nope'} does not exist" in capsys.readouterr().err
    assert main(["train", "--output", str(tmp_path / "r"), "--resume"]) == 1
    assert "--resume: no checkpoint at" in capsys.readouterr().err


def test_init_from_another_architecture_says_what_differs(tmp_path, tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    args = tiny.train_args(tmp_path / "r", tiny.data_dir(tmp_path_factory), iterations=1)
    args[args.index("fpn_out_channels=32")] = "fpn_out_channels=16"
    assert main([*args, "--init", str(run / "checkpoint.pt"), "--no-non-local"]) == 1
    err = capsys.readouterr().err
    assert "builder argument fpn_out_channels=32 instead of 16" in err
    assert "builder argument non_local=True instead of False" in err


def test_disk_full_while_saving_keeps_the_previous_checkpoint(tmp_path, tmp_path_factory, monkeypatch, capsys):
    out = tmp_path / "r"
    data = tiny.data_dir(tmp_path_factory)  # the shared tiny run, saved before saving fails
    real_save = torch.save
    calls = {"n": 0}

    def flaky_save(obj, f, *a, **k):
        if isinstance(obj, dict) and obj.get("format") == "torchvision_pose.checkpoint":
            calls["n"] += 1
            if calls["n"] == 2:  # the second checkpoint (step 4) hits a full disk
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(ckpt_mod.torch, "save", flaky_save)
    args = tiny.train_args(out, data, iterations=4)
    with tiny.one_thread():
        assert main([*args, "--val-split", "none"]) == 1
    err = capsys.readouterr().err
    assert "no space left on the device; the previous checkpoint" in err and "is intact" in err
    monkeypatch.setattr(ckpt_mod.torch, "save", real_save)
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def test_resume_removes_what_a_killed_checkpoint_or_log_write_left(tmp_path, tmp_path_factory, capsys):
    # SIGKILL during a save leaves .checkpoint.pt.tmp-<pid> (a whole checkpoint's size); the next
    # start in that folder removes it, and nothing else that merely looks alike.
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(tiny.tiny_run(tmp_path_factory), run)
    stale = run / ".checkpoint.pt.tmp-4242"
    stale.write_bytes(b"half a checkpoint")
    stale_log = run / ".metrics.csv.tmp-4243"  # RunLog's rewrite of metrics.csv, killed the same way
    stale_log.write_text("step,tag,value\n")
    keep = run / ".checkpoint.pt.tmp-notes"
    keep.write_text("not ours")
    with tiny.one_thread():
        assert main(["train", "--output", str(run), "--resume"]) == 0
    assert not stale.exists() and not stale_log.exists() and keep.exists()
    err = capsys.readouterr().err
    assert f"removed {stale}, left by a checkpoint write that was interrupted" in err
    assert f"removed {stale_log}, left by a metrics.csv rewrite that was interrupted" in err


@pytest.mark.slow
def test_torchrun_two_gloo_processes_match_one_process(tmp_path, tmp_path_factory):
    single = read_metrics_csv(tiny.tiny_run(tmp_path_factory) / "metrics.csv")
    out = tmp_path / "ddp"
    args = tiny.train_args(out, tiny.data_dir(tmp_path_factory), iterations=3, batch_size=1)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "torchvision_pose", *args], capture_output=True, text=True, env=tiny.subprocess_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 process(es) on cpu (gloo)" in proc.stderr
    assert proc.stdout.count("trained 3 of 3 iterations") == 1  # rank 0 reports
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".pt") == ["checkpoint.pt"]
    assert proc.stderr.count("checkpoint saved") == 3  # step 2, step 3 before and after its evaluation; rank 0 only
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["step"] == 3 and len(ckpt["rng"]) == 2
    assert json.loads((out / "eval" / "metrics.json").read_text())["num_images"] == 4  # sharded, gathered
    ddp = read_metrics_csv(out / "metrics.csv")

    def losses(rows, step):
        return {r["tag"]: r["value"] for r in rows if r["step"] == step and r["tag"].startswith("train/loss")}

    for step in (1, 2, 3):
        a, b = losses(single, step), losses(ddp, step)
        assert a.keys() == b.keys()
        # Same images per step; per-rank batch-norm statistics and RoI sampling differ.
        assert b["train/loss"] == pytest.approx(a["train/loss"], rel=0.25), step
    first_a, first_b = losses(single, 1), losses(ddp, 1)
    for term in ("train/loss_classifier", "train/loss_objectness"):
        assert first_b[term] == pytest.approx(first_a[term], rel=0.05)


def test_pose_head_of_a_plain_torchvision_detector(tmp_path, tmp_path_factory):
    # A user's trained detector: a torchvision Faster R-CNN state_dict, without the pose branch.
    ckpt = load_checkpoint(tiny.tiny_run(tmp_path_factory) / "checkpoint.pt")
    detector = {k: v for k, v in ckpt["model"].items()
                if isinstance(v, torch.Tensor) and not k.startswith(("roi_heads.pose_", "roi_heads.objects."))}
    torch.save(detector, tmp_path / "detector.pth")
    out = tmp_path / "pose"
    args = tiny.train_args(out, tiny.data_dir(tmp_path_factory), iterations=1)
    with tiny.one_thread():
        assert main([*args, "--init", str(tmp_path / "detector.pth"), "--trainable", "pose", "--val-split", "none",
                     "--amp", "--workers", "1"]) == 0
    trained = load_checkpoint(out / "checkpoint.pt")["model"]
    # the detector is frozen, batch-norm statistics included
    assert all(torch.equal(trained[k], v) for k, v in detector.items())
    assert load_checkpoint(out / "checkpoint.pt")["config"]["amp"] is True  # bf16 autocast on the CPU


def test_a_new_run_does_not_replace_an_existing_one(tmp_path_factory, capsys):
    run = tiny.tiny_run(tmp_path_factory)
    before = (run / "checkpoint.pt").stat().st_mtime_ns
    assert main(tiny.train_args(run, tiny.data_dir(tmp_path_factory))) == 1
    err = capsys.readouterr().err
    assert "already holds a training run" in err and "continue it with --resume" in err
    assert (run / "checkpoint.pt").stat().st_mtime_ns == before


def test_relative_folders_are_recorded_absolute_so_eval_works_from_elsewhere(tmp_path, tmp_path_factory,
                                                                             monkeypatch, capsys):
    # A run started with relative --data and --output, evaluated from another working directory:
    # the checkpoint's folders must not depend on where the run was started.
    import shutil

    shutil.copytree(tiny.data_dir(tmp_path_factory), tmp_path / "data")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path)
    args = tiny.train_args(Path("runs/r"), Path("data"), iterations=1)
    with tiny.one_thread():
        assert main(args) == 0
    recorded = yaml.safe_load((tmp_path / "runs/r/config.yaml").read_text())
    assert recorded["data"] == str(tmp_path / "data") and recorded["output"] == str(tmp_path / "runs/r")
    monkeypatch.chdir(tmp_path / "elsewhere")
    capsys.readouterr()
    with tiny.one_thread():
        assert main(["eval", "--checkpoint", str(tmp_path / "runs/r"), "--output", "e", "--max-images", "1"]) == 0
    info = json.loads((tmp_path / "elsewhere/e/eval_info.json").read_text())
    assert info["data"] == str(tmp_path / "data") and info["num_images"] == 1
