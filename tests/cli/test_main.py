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
