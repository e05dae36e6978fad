"""Smoke test of ``benchmarks/speed.py``: the ``--quick`` run completes and writes every section.

No timing is asserted (``STYLE.md``: timing never goes into a unit test); only that the script
runs, that the JSON has every section with finite numbers, and that the Markdown report exists.
"""

import importlib.util
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "speed.py"
SECTIONS = (
    "command", "git", "machine", "settings", "targets", "inference", "training", "builders", "denormals",
    "profile", "pose_coder", "pose_heads", "memory", "load_average", "analysis",
)
VARIANTS = ("fasterrcnn", "posercnn", "posercnn_no_nl")


def _load_module():
    spec = importlib.util.spec_from_file_location("speed_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _numbers(obj, path="result"):
    """Every int/float leaf of a JSON document, with its path."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float)):
        yield path, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")


@pytest.fixture(scope="module")
def quick_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("speed")
    # The timeout only guards against a hang: --quick takes well under a minute on an idle machine.
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--output", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, json.loads((out / "speed.json").read_text()), proc.stdout


@pytest.mark.slow
def test_every_section_is_written(quick_result):
    out, result, _ = quick_result
    missing = [s for s in SECTIONS if s not in result]
    assert not missing, f"speed.json lacks {missing}"
    assert (out / "speed.md").read_text().startswith("# Speed of the pose branch")
    assert sorted(p.name for p in out.iterdir()) == ["speed.json", "speed.md"]  # no partial or temporary file
    assert result["git"]["commit"] is None or len(result["git"]["commit"]) == 40
    assert isinstance(result["git"]["dirty"], bool)
    for key in ("cpu", "cpu_capability", "cores", "torch", "device", "torch_threads"):
        assert key in result["machine"]
    # the kernels' instruction set is named beside the CPU (a VM may call two CPUs "AMD EPYC")
    m = result["machine"]
    assert f"{m['cpu']} ({m['cpu_capability']}), {m['cores']} cores" in (out / "speed.md").read_text()
    assert set(result["targets"]) == {"inference_ratio_max", "training_ratio_max", "pose_coder_speedup_min"}


@pytest.mark.slow
def test_numbers_are_finite(quick_result):
    _, result, _ = quick_result
    bad = [(p, v) for p, v in _numbers(result) if not math.isfinite(v)]
    assert not bad, bad[:10]


@pytest.mark.slow
def test_every_measurement_has_all_models(quick_result):
    _, result, _ = quick_result
    assert result["inference"] and result["training"]
    for row in result["inference"] + result["training"]:
        assert set(row["wall_s"]) == set(VARIANTS)
        assert set(row["ratio"]) == {"posercnn", "posercnn_no_nl"}
    for row in result["inference"]:
        # The same detector gives the pose branch exactly the torchvision model's detections.
        assert row["detections_identical"]
        assert min(row["detections_per_image"]) > 0
        # The in-call timer saw the branch in every call: a share of the call, never all of it.
        for variant in ("posercnn", "posercnn_no_nl"):
            in_call = row["in_call"][variant]
            assert 0 < in_call["share"] < 1 and in_call["overhead"] > 1
            assert len(in_call["per_round"]) == len(row["wall_s"][variant]["all"])
            assert in_call["pose_ms_per_image"] < row["wall_ms_per_image"][variant]
    for backbone, den in result["denormals"].items():
        assert set(den["cpu_ms"]) == {"inference", "train"}, backbone
        assert all(set(d) == {"floored", "unfloored"} for d in den["cpu_ms"].values())
        assert den["rois"]["train"] == 64 * result["settings"]["train_batch"]  # at the cap
        assert set(den["floor_speedup"]) == {"inference", "train"}
        # the floor leaves no weight below 1e-30 (float32), whatever the plain softmax gives
        assert den["attention"]["train"]["floored_below_1e-30_share"] == 0.0
    assert all(row["loss_finite"] for row in result["training"])
    coder = result["pose_coder"]
    assert coder["equal_to_1e-6"] and max(coder["max_abs_diff_vs_loop"].values()) <= 1e-6
    kinds = {(m["kind"], m["variant"]) for m in result["memory"]}
    assert {("inference", v) for v in VARIANTS} <= kinds and {("training", v) for v in VARIANTS} <= kinds
    assert {("pose_coder", "posecoder"), ("pose_coder", "loop")} <= kinds
    for backbone in result["settings"]["backbones"]:
        parts = result["profile"][backbone]["inference"]["parts"]
        assert {"backbone", "pose_head.non_local", "pose_roi_pool"} <= set(parts)
    assert result["settings"]["pose_roi_output_size"] == 14
    heads = result["pose_heads"]["variants"]
    assert heads["7x7 RoIs (pose_roi_output_size=7)"]["resolution"] == 7
    assert heads["default (non-local 128 ch, convs 256 ch)"]["resolution"] == 14


@pytest.mark.slow
def test_table_is_printed_ratios_first(quick_result):
    _, _, stdout = quick_result
    header = next(line for line in stdout.splitlines() if line.startswith("what"))
    assert header.split()[1] == "ratio"


@pytest.mark.slow
def test_rewrite_report_keeps_the_numbers_and_names_both_commits(quick_result, tmp_path):
    out, result, _ = quick_result
    for name in ("speed.json", "speed.md"):
        (tmp_path / name).write_text((out / name).read_text())
    (tmp_path / "speed.md").unlink()
    returned = _load_module().main(["--rewrite-report", "--output", str(tmp_path)])  # main() as the command runs it
    rewritten = json.loads((tmp_path / "speed.json").read_text())
    assert rewritten == returned and {k: v for k, v in rewritten.items() if k != "report_git"} == result
    md = (tmp_path / "speed.md").read_text()
    assert "rewritten from `speed.json` at commit" in md
    assert md.replace(md.split("\n")[2], "") == (out / "speed.md").read_text().replace(
        (out / "speed.md").read_text().split("\n")[2], "")  # only the provenance paragraph differs


def test_rewrite_report_without_a_measurement_says_so(tmp_path):
    with pytest.raises(SystemExit) as exc:  # the interpreter prints the message and exits 1
        _load_module().main(["--rewrite-report", "--output", str(tmp_path)])
    assert f"--rewrite-report: no {tmp_path / 'speed.json'} (run the benchmark first)" == exc.value.code


def test_a_quick_run_never_writes_into_the_committed_results():
    speed = _load_module()
    results = SCRIPT.parent / "results"
    assert speed.output_folder(speed.parse_args([])) == results
    quick = speed.output_folder(speed.parse_args(["--quick"]))
    assert quick != results and quick.is_dir() and not any(quick.iterdir())
    quick.rmdir()
    assert speed.output_folder(speed.parse_args(["--quick", "--output", str(results)])) == results  # asked for


def test_pose_roi_output_size_reaches_every_pose_model_and_the_builder_check():
    # --pose-roi-output-size builds both pose variants (and the builder they are checked against)
    # with that pooler, so a 7x7 run times the 7x7 branch and still compares like with like.
    speed = _load_module()
    settings = speed.make_settings(speed.parse_args(["--quick", "--pose-roi-output-size", "7"]))
    assert settings["pose_roi_output_size"] == 7
    objects = speed.make_objects(settings)
    models = speed.build_models("resnet18", objects, settings)
    for name in ("posercnn", "posercnn_no_nl"):
        assert models[name].roi_heads.pose_roi_pool.output_size == (7, 7)
        assert models[name].roi_heads.pose_head.resolution == 7
    assert speed.builder_check("resnet18", objects, settings, models["posercnn"])["same_state_dict_shapes"]
    with pytest.raises(ValueError, match="--pose-roi-output-size must be >= 1, instead got 0"):
        speed.make_settings(speed.parse_args(["--pose-roi-output-size", "0"]))


@pytest.fixture
def speed_in_process():
    """The script's module, for calling ``main`` here; the torch threads it sets are restored (the
    denormal mode by the autouse fixture)."""
    import torch

    threads = torch.get_num_threads()
    yield _load_module()
    torch.set_num_threads(threads)


CLEAN = {"commit": "a" * 40, "dirty": False, "changed_files": 0}  # a clean checkout, whatever this one is


def _as_backbone(rows, backbone):
    return [{**row, "backbone": backbone} for row in rows]


@pytest.mark.slow
def test_an_interrupted_run_keeps_its_finished_parts_and_resume_measures_only_the_rest(
        quick_result, tmp_path, monkeypatch, capsys, speed_in_process):
    # Two backbones, stopped in the second: the measurements are the quick run's, faked (the
    # bookkeeping is under test, not the timing).
    _, quick, _ = quick_result
    speed = speed_in_process
    monkeypatch.setattr(speed, "_git", lambda exclude=(): dict(CLEAN))
    calls = []
    stop_in = {"mobilenet"}

    def fake(name, value, backbone=False):
        def measure(*args, **kwargs):  # a backbone's measurements take it first
            calls.append((name, args[0]) if backbone else name)
            if name == "bench_inference" and args[0] in stop_in:
                raise KeyboardInterrupt
            return _as_backbone(value, args[0]) if name in ("bench_inference", "bench_training") else value
        monkeypatch.setattr(speed, name, measure)

    fake("build_models", {"posercnn": None}, backbone=True)
    fake("builder_check", quick["builders"]["resnet18"], backbone=True)
    fake("bench_inference", quick["inference"], backbone=True)
    fake("bench_denormals", quick["denormals"]["resnet18"], backbone=True)
    fake("bench_profile", quick["profile"]["resnet18"], backbone=True)
    fake("bench_training", quick["training"], backbone=True)
    for name in ("bench_pose_coder", "bench_pose_heads", "bench_memory"):
        fake(name, quick[name.removeprefix("bench_")])
    argv = ["--quick", "--backbones", "resnet18,mobilenet", "--output", str(tmp_path)]
    with pytest.raises(KeyboardInterrupt):
        speed.main(argv)
    assert not (tmp_path / "speed.json").exists()
    partial = tmp_path / speed.PARTIAL
    assert f"{partial} keeps backbone resnet18: --resume continues" in capsys.readouterr().err
    state = json.loads(partial.read_text())
    assert state["done"] == ["backbone resnet18"] and state["result"]["inference"] == quick["inference"]
    assert state["result"]["training"] == quick["training"] and state["elapsed_s"] > 0
    # Without --resume the partial run is not overwritten.
    with pytest.raises(SystemExit, match="an interrupted run's measurements: --resume continues it"):
        speed.main(argv)

    # --resume measures only what is missing, and keeps what the first invocation recorded.
    calls.clear()
    stop_in.clear()
    result = speed.main([*argv, "--resume"])
    assert calls == [(name, "mobilenet") for name in ("build_models", "builder_check", "bench_inference",
                                                       "bench_denormals", "bench_profile", "bench_training")] + [
        "bench_pose_coder", "bench_pose_heads", "bench_memory"]
    assert result["resumed"] == [{"command": "python benchmarks/speed.py " + " ".join([*argv, "--resume"]),
                                  "kept": ["backbone resnet18"]}]
    assert result["inference"] == quick["inference"] + _as_backbone(quick["inference"], "mobilenet")
    assert result["training"] == quick["training"] + _as_backbone(quick["training"], "mobilenet")
    for key in ("pose_coder", "pose_heads", "memory"):
        assert result[key] == quick[key], key
    assert list(result["builders"]) == list(result["profile"]) == ["resnet18", "mobilenet"]
    assert result["load_average"]["start"] == tuple(state["loads"][0])
    assert result["load_average"]["cpu_pressure_start"] == state["cpu_pressure_start"]
    assert result["phase_s"]["inference"] >= round(state["phase_s"]["inference"], 1)
    assert result["elapsed_s"] >= state["elapsed_s"]
    assert json.loads((tmp_path / "speed.json").read_text()) == json.loads(json.dumps(result))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["speed.json", "speed.md"]  # the partial is gone
    md = (tmp_path / "speed.md").read_text()
    assert "continued with `--resume` 1 time(s), keeping backbone resnet18:" in md


def test_resume_continues_only_the_same_code_settings_and_machine(tmp_path, speed_in_process):
    speed = speed_in_process
    path = tmp_path / speed.PARTIAL
    argv = ["--quick", "--resume", "--output", str(tmp_path)]
    with pytest.raises(SystemExit, match=re.escape(f"--resume: no {path} (nothing to continue")):
        speed.main(argv)
    with pytest.raises(SystemExit, match="--resume with --quick needs --output"):
        speed.main(["--quick", "--resume"])
    settings = speed.make_settings(speed.parse_args(["--quick"]))
    settings["threads"] = 1  # as main records it
    machine = speed.machine_info("cpu")
    result = {"git": CLEAN, "settings": settings, "machine": machine}

    def resume(**changes):
        state = {"result": {**result, **changes}, "done": []}
        path.write_text(json.dumps(state))
        return speed._resume_state(path, settings, CLEAN, machine)

    assert resume() == {"result": json.loads(json.dumps(result)), "done": []}
    with pytest.raises(SystemExit, match=f"was measured at commit {'0' * 40}, this is {'a' * 40}"):
        resume(git={**CLEAN, "commit": "0" * 40})
    with pytest.raises(SystemExit, match="that run's checkout is dirty, so whether the code is the same cannot"):
        resume(git={**CLEAN, "dirty": True})
    with pytest.raises(SystemExit, match="that run's checkout is not a git checkout"):
        resume(git={**CLEAN, "commit": None})
    with pytest.raises(SystemExit, match=r"other settings \(num_objects: num_objects 5 there, 21 now\)"):
        resume(settings={**settings, "num_objects": 5})
    with pytest.raises(SystemExit, match=r"another machine or software \(cpu 'another CPU' there, "):
        resume(machine={**machine, "cpu": "another CPU"})
    with pytest.raises(SystemExit, match=r"torch '0.1' there, "):
        resume(machine={**machine, "torch": "0.1"})
    other = "AVX2" if machine["cpu_capability"] != "AVX2" else "AVX512"
    with pytest.raises(SystemExit, match=re.escape(f"cpu_capability {other!r} there, {machine['cpu_capability']!r} now")):
        resume(machine={**machine, "cpu_capability": other})
