import subprocess
import sys

import pytest

import torchvision_pose
from torchvision_pose.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"tvpose {torchvision_pose.__version__}"


def test_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "torchvision_pose", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"tvpose {torchvision_pose.__version__}"


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    assert "usage: tvpose" in capsys.readouterr().out


@pytest.mark.parametrize("argv, option, given", [
    (["eval", "--checkpoint", "c.pt", "--output", "e", "--max-images", "0"], "--max-images", "0"),
    (["eval", "--checkpoint", "c.pt", "--output", "e", "--max-images", "-3"], "--max-images", "-3"),
    (["synth", "out", "--demo-objects", "--num-images", "2", "--width", "0"], "--width", "0"),
    (["synth", "out", "--demo-objects", "--num-images", "two"], "--num-images", "'two'"),
    (["predict", "--checkpoint", "c.pt", "--images", "x", "--output", "p", "--batch-size", "0"], "--batch-size", "0"),
    (["eval", "--checkpoint", "c.pt", "--output", "e", "--batch-size", "0"], "--batch-size", "0"),
    (["export", "--checkpoint", "c.pt", "--output", "m.pt", "--image-size", "0", "0"], "--image-size", "0"),
    (["eval", "--checkpoint", "c.pt", "--output", "e", "--workers", "-1"], "--workers", "-1"),
    (["demo", "--workers", "-2"], "--workers", "-2"),
])
def test_counts_and_sizes_must_be_positive(argv, option, given, capsys):
    # a usage error naming the option and the value, before anything runs (no empty report, no
    # error about an intrinsic matrix derived from a zero width, no batch of every image)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    kind = "non-negative" if option == "--workers" else "positive"
    assert f"argument {option}: must be a {kind} integer, instead got {given}" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["demo", "eval", "export", "predict", "synth", "train"])
def test_each_command_module_runs_as_tvpose_command(command):
    out = subprocess.run([sys.executable, "-m", f"torchvision_pose.cli.{command}", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith(f"usage: tvpose {command}")


@pytest.mark.parametrize("variable", [None, "0", "1"])
def test_tvpose_traceback_shows_what_raised_the_one_line_error(variable, tmp_path, monkeypatch, capsys):
    # A bug can raise the same ValueError as bad input; TVPOSE_TRACEBACK=1 re-raises it with its traceback.
    if variable is None:
        monkeypatch.delenv("TVPOSE_TRACEBACK", raising=False)
    else:
        monkeypatch.setenv("TVPOSE_TRACEBACK", variable)
    (tmp_path / "empty").mkdir()
    argv = ["synth", str(tmp_path / "out"), "--meshes", str(tmp_path / "empty"), "--unit", "mm", "--num-images", "1"]
    if variable == "1":
        with pytest.raises(ValueError, match="holds no mesh files") as e:
            main(argv)
        assert e.traceback[-1].path.name != "_args.py"  # raised where it happened, not in the reporter
        return
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("tvpose synth: error: ") and "holds no mesh files" in err
