"""Smoke test of ``benchmarks/accuracy.py``: a tiny ablation completes, writes its files, and a
second invocation resumes (finds the finished runs and trains nothing).

No accuracy is asserted (a few iterations learn nothing); only that every reported number is
there and finite where it must be, and the plan / target logic on hand-made tables.
"""

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "accuracy.py"


def _load_module():
    spec = importlib.util.spec_from_file_location("accuracy_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _argv(tmp, *extra, budget="smoke", variants=("direct", "roi_nl")):
    return ["--budget", budget, "--variants", *variants, "--seeds", "0",
            "--work", str(tmp / "work"), "--output", str(tmp / "out"), *extra]


def _run(tmp, *extra):
    """The script as a user runs it, in a new interpreter."""
    # The timeout only guards against a hang: the smoke run takes well under a minute.
    return subprocess.run([sys.executable, str(SCRIPT), *_argv(tmp, *extra)], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture
def run_main(capsys):
    """``main(argv)`` of the script in this process, returned as a ``CompletedProcess``: the code the command
    line runs, without a new interpreter's imports (about 9 s a call on 2 cores). The subnormal mode it sets is
    reset by the autouse fixture of tests/conftest.py."""

    def call(argv):
        capsys.readouterr()
        rng = torch.get_rng_state()  # training seeds torch's global generator: later tests get theirs back
        try:
            code = _load_module().main(argv)
        except SystemExit as exc:  # argparse's refusals
            code = exc.code
        finally:
            torch.set_rng_state(rng)
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(argv, code, out, err)

    return call


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("accuracy")
    proc = _run(tmp)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return tmp, json.loads((tmp / "out" / "accuracy_smoke.json").read_text()), proc


@pytest.mark.slow
def test_smoke_run_writes_every_number(smoke):
    tmp, doc, proc = smoke
    assert doc["complete"] and doc["finished_runs"] == [[0, "direct"], [0, "roi_nl"]]
    assert [r["variant"] for r in doc["runs"]] == ["roi_nl", "direct"]  # run order: the full model first
    assert set(doc["table"]) == {"box-only", "box-only (zero code)", "direct", "roi_nl"}
    assert doc["git"]["commit"] is None or len(doc["git"]["commit"]) == 40
    for run in doc["runs"]:
        for part in ("metrics", "box_only", "box_only_zero"):
            m = run[part]
            for key in ("auc_add", "auc_adds", "add_or_adds_0.1d", "5cm5deg", "gt_median_rotation_error_deg",
                        "gt_median_rotation_error_sym_deg"):
                assert isinstance(m[key], float) and math.isfinite(m[key]), (part, key, m[key])
            assert 0 <= m["auc_adds"] <= 100 and len(m["curves"]["adds"]) == 101
            assert m["gt_median_rotation_error_sym_deg"] <= m["gt_median_rotation_error_deg"] + 1e-9
            # on detections: None (not inf) when most instances are missed, else never above the plain one
            plain, sym = m.get("median_rotation_error_deg"), m["median_rotation_error_sym_deg"]
            assert (sym is None) == (plain is None) and (sym is None or sym <= plain + 1e-9), (part, plain, sym)
            assert m["gt_per_object"] and all(v["num_instances"] > 0 for v in m["gt_per_object"].values())
            thirds = m["gt_by_box_size"]  # every GT box once, in thirds of size, smallest first
            assert len(thirds) == 3
            edges = [t[k] for t in thirds for k in ("min_box_px", "max_box_px")]
            assert edges == sorted(edges)
            assert sum(t["num_instances"] for t in thirds) == sum(
                v["num_instances"] for v in m["gt_per_object"].values())
        assert [s["name"] for s in run["stages"]] == ["detector", "pose"]
        assert run["metrics"]["train_minutes"] > 0
        fit = run["metrics"]["train_gt_median_rotation_error_deg"]
        assert isinstance(fit, float) and 0 <= fit <= 180
    # the direct run trained direct codes: its fitted constant codes are another parameterization's
    by_variant = {r["variant"]: r for r in doc["runs"]}
    direct, full = by_variant["direct"], by_variant["roi_nl"]
    assert direct["overrides"]["pose_parameterization"] == "direct"
    assert direct["constant_codes"] != full["constant_codes"]
    md = (tmp / "out" / "accuracy_smoke.md").read_text()
    assert md.startswith("# Accuracy: the ablation on a synthetic suite") and "| roi_nl | 1 |" in md
    assert "Median rotation error (deg) per object" in md and set(doc["per_object"]) == set(doc["table"])
    assert "by box size" in md and set(doc["by_box_size"]) == {"direct", "roi_nl"}  # the learned variants
    assert doc["by_box_size"]["roi_nl"][0]["rot"]["mean"] == pytest.approx(
        full["metrics"]["gt_by_box_size"][0]["median_rotation_error_deg"])
    assert (tmp / "out" / "accuracy_smoke_curves.png").stat().st_size > 1000
    assert "seed 0 roi_nl" in proc.stdout and "seed 0 direct" in proc.stdout


@pytest.mark.slow
def test_second_invocation_resumes(smoke, run_main):
    tmp, doc, _ = smoke
    proc = run_main(_argv(tmp))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "seed 0 roi_nl" not in proc.stdout and "seed 0 direct" not in proc.stdout  # nothing retrained
    again = json.loads((tmp / "out" / "accuracy_smoke.json").read_text())
    assert again["runs"] == doc["runs"]
    # A result from before the diagnostics (train images; test GT boxes symmetry-aware and per object)
    # gets them on resume, without retraining.
    result = tmp / "work" / "tabletop" / "smoke" / "seed0" / "direct" / "result.json"
    full = json.loads(result.read_text())
    old = json.loads(result.read_text())
    old["metrics"].pop("train_gt_median_rotation_error_deg")
    for part in ("metrics", "box_only", "box_only_zero"):
        for key in ("gt_median_rotation_error_sym_deg", "gt_per_object", "median_rotation_error_sym_deg"):
            old[part].pop(key)
    result.write_text(json.dumps(old))
    proc = run_main(_argv(tmp))
    assert proc.returncode == 0 and "seed 0 direct" not in proc.stdout, proc.stderr[-3000:]
    back = json.loads(result.read_text())
    assert [f["metrics"] for f in back["filled_in"]] == [[  # what was added, and nothing the run had is redone
        "train_gt_median_rotation_error_deg", "gt_median_rotation_error_sym_deg", "gt_per_object",
        "median_rotation_error_sym_deg"]]
    assert len(back["filled_in"][0]["code"]["commit"] or "x" * 40) == 40
    for part in ("metrics", "box_only", "box_only_zero"):
        assert back[part].keys() == full[part].keys()
        for key in ("train_gt_median_rotation_error_deg", "gt_median_rotation_error_sym_deg",
                    "median_rotation_error_sym_deg"):
            assert back[part].get(key) == pytest.approx(full[part].get(key)), (part, key)
        assert back[part]["gt_per_object"].keys() == full[part]["gt_per_object"].keys()
        for name, errors in full[part]["gt_per_object"].items():
            assert back[part]["gt_per_object"][name] == pytest.approx(errors), (part, name)
    # A run from before the box-size breakdown gets it, and only it, from its checkpoint.
    for part in ("metrics", "box_only", "box_only_zero"):
        old[part] = {k: v for k, v in full[part].items() if k != "gt_by_box_size"}
    result.write_text(json.dumps(old))
    proc = run_main(_argv(tmp))
    assert proc.returncode == 0 and "seed 0 direct" not in proc.stdout, proc.stderr[-3000:]
    back = json.loads(result.read_text())
    assert back["filled_in"][-1]["metrics"] == ["gt_by_box_size"]
    for part in ("metrics", "box_only", "box_only_zero"):
        assert back[part].keys() == full[part].keys()
        assert [t["num_instances"] for t in back[part]["gt_by_box_size"]] == [
            t["num_instances"] for t in full[part]["gt_by_box_size"]]
        for b, f in zip(back[part]["gt_by_box_size"], full[part]["gt_by_box_size"]):
            assert b == pytest.approx(f), part


@pytest.mark.slow
def test_a_run_of_other_settings_is_refused_not_mixed_in(smoke, run_main):
    # Each result.json records its code state and the settings it was trained with; a budget
    # edited since must not report the old run's numbers under the new settings.
    tmp, doc, _ = smoke
    assert all(len(r["code"]["commit"] or "x" * 40) == 40 for r in doc["runs"])
    md = (tmp / "out" / "accuracy_smoke.md").read_text()
    assert "(this report); runs trained at `" in md and "(2 runs)" in md
    result = tmp / "work" / "tabletop" / "smoke" / "seed0" / "roi_nl" / "result.json"
    saved = result.read_text()
    try:
        edited = json.loads(saved)
        edited["settings"]["stages"][0]["iterations"] += 1
        edited["settings"]["data"]["train_images"] += 1
        result.write_text(json.dumps(edited))
        proc = run_main(_argv(tmp))
        assert proc.returncode == 2  # refused by name, not a traceback
        assert ("this run was trained with other settings than budget 'smoke' gives now (data train_images, "
                "iterations differ)") in proc.stderr
        # An option TrainConfig gained since the run (absent from its record) counts as its default.
        edited = json.loads(saved)
        edited["settings"]["stages"][0].pop("amp_dtype")
        result.write_text(json.dumps(edited))
        assert run_main(_argv(tmp)).returncode == 0
        # A run from before any of this was recorded resumes, and the report says its commit is unknown.
        legacy = json.loads(saved)
        legacy.pop("settings"), legacy.pop("code")
        result.write_text(json.dumps(legacy))
        proc = run_main(_argv(tmp))
        assert proc.returncode == 0, proc.stderr[-2000:]
        md = (tmp / "out" / "accuracy_smoke.md").read_text()
        assert "an unrecorded commit (run from before commits were recorded) (1 run)" in md
    finally:
        result.write_text(saved)


@pytest.mark.slow
def test_runs_from_an_earlier_report_are_reported_without_training_them(smoke, tmp_path, run_main):
    _, doc, _ = smoke
    report = tmp_path / "earlier.json"  # the first report (the module's other tests rewrite its file)
    report.write_text(json.dumps(doc))
    proc = run_main(_argv(tmp_path, "--runs-from", str(report)))  # an empty work folder: only the report has them
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "tabletop/smoke seed 0" not in proc.stdout  # nothing trained
    assert not (tmp_path / "work" / "tabletop" / "smoke" / "data_seed0").exists()  # nor any data drawn
    assert f"seed 0 roi_nl: taken from {report}" in proc.stdout
    again = json.loads((tmp_path / "out" / "accuracy_smoke.json").read_text())
    assert [r.pop("imported_from") for r in again["runs"]] == [str(report)] * 2  # marked, outside the project
    assert again["complete"] and again["runs"] == doc["runs"] and again["table"] == doc["table"]
    md = (tmp_path / "out" / "accuracy_smoke.md").read_text()
    assert f"not trained by this invocation: seed 0 roi_nl (`{report}`), seed 0 direct (`{report}`)." in md
    # The work folder's own run is kept; a run outside the plan is not taken.
    proc = run_main(_argv(tmp_path, "--runs-from", str(report), "--variants", "roi_nl"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "seed 0 roi_nl: the work folder has it already, kept" in proc.stdout
    assert "seed 0 direct: not in this plan, not taken" in proc.stdout
    # An imported run from before the box-size breakdown has no checkpoint to get it from: reported without.
    older = json.loads(json.dumps(doc))
    direct = next(r for r in older["runs"] if r["variant"] == "direct")
    direct["metrics"].pop("gt_by_box_size")
    report.write_text(json.dumps(older))
    proc = run_main(_argv(tmp_path / "older", "--runs-from", str(report)))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "tabletop/smoke seed 0" not in proc.stdout
    by_size = json.loads((tmp_path / "older" / "out" / "accuracy_smoke.json").read_text())["by_box_size"]
    assert set(by_size) == {"roi_nl"} and by_size["roi_nl"][0]["runs"] == 1


@pytest.mark.slow
def test_runs_from_a_file_of_other_settings_is_refused(smoke, tmp_path, run_main):
    _, doc, _ = smoke
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**doc, "budget": "cpu"}))
    proc = run_main(_argv(tmp_path, "--runs-from", str(other)))
    assert proc.returncode == 2 and f"--runs-from {other}: its budget is 'cpu', expected 'smoke'" in proc.stderr
    # A run whose recorded settings are not the budget's now is refused as a resumed one is, and
    # none of the file's runs is written.
    edited = json.loads(json.dumps(doc))
    edited["runs"][1]["settings"]["data"]["train_images"] += 1
    other.write_text(json.dumps(edited))
    proc = run_main(_argv(tmp_path, "--runs-from", str(other)))
    assert proc.returncode == 2
    assert (f"--runs-from {other}: seed 0 direct was trained with other settings than budget 'smoke' gives now "
            "(data train_images differ)") in proc.stderr
    assert not (tmp_path / "work" / "tabletop" / "smoke" / "seed0" / "roi_nl").exists()
    # An unfinished run here is not replaced by an imported one.
    unfinished = tmp_path / "fresh" / "work" / "tabletop" / "smoke" / "seed0" / "direct" / "pose"
    unfinished.mkdir(parents=True)
    (unfinished / "checkpoint.pt").write_bytes(b"")
    other.write_text(json.dumps(doc))
    proc = run_main(_argv(tmp_path / "fresh", "--runs-from", str(other)))
    assert proc.returncode == 2 and "seed 0 direct has an unfinished run in" in proc.stderr
    shutil.rmtree(unfinished.parent)
    # A run from before the diagnostics cannot get them without its checkpoints, nor one without
    # settings be checked; nothing of such a file is written.
    old = json.loads(json.dumps(doc))
    old["runs"][1]["metrics"].pop("train_gt_median_rotation_error_deg")
    other.write_text(json.dumps(old))
    proc = run_main(_argv(tmp_path / "fresh", "--runs-from", str(other)))
    assert proc.returncode == 2
    assert "seed 0 direct lacks train_gt_median_rotation_error_deg" in proc.stderr
    assert not (tmp_path / "fresh" / "work" / "tabletop" / "smoke" / "seed0" / "roi_nl").exists()
    old["runs"][1]["metrics"] = doc["runs"][1]["metrics"]
    old["runs"][1].pop("settings")
    other.write_text(json.dumps(old))
    proc = run_main(_argv(tmp_path / "fresh", "--runs-from", str(other)))
    assert proc.returncode == 2 and "seed 0 direct records no settings" in proc.stderr
    # The same run in two files: which to report is not guessed.
    other.write_text(json.dumps(doc))
    proc = run_main(_argv(tmp_path / "fresh", "--runs-from", str(other), str(other)))
    assert proc.returncode == 2 and f"seed 0 roi_nl is in {other} and in {other}; give one of them" in proc.stderr


def test_runs_from_continuing_budgets_need_none_of_the_runs_they_continue(tmp_path):
    # A budget that continues a detector or a run of another budget needs that budget's files to
    # train, not to report an imported run: the work folder may hold nothing else.
    acc = _load_module()
    for budget in ("smoke-long-continued", "smoke-long-finetune"):
        configs = acc._stage_configs("tabletop", budget, 0, "roi_nl", tmp_path / "w", "cpu", check_files=False)
        run = {"seed": 0, "variant": "roi_nl", "settings": acc._run_settings("tabletop", budget, configs),
               "metrics": {acc.TRAIN_FIT: 20.0, acc.GT_SYM: 30.0, acc.DET_SYM: 40.0}}
        report = tmp_path / f"{budget}.json"
        report.write_text(json.dumps({"suite": "tabletop", "budget": budget, "runs": [run]}))
        work = tmp_path / budget
        assert acc.import_runs([report], "tabletop", budget, [(0, "roi_nl")], work) == [
            f"seed 0 roi_nl: taken from {report}"]
        result = acc.run_one("tabletop", budget, 0, "roi_nl", work, "cpu", {"commit": None, "dirty": False})
        assert result["imported_from"] == str(report) and result["metrics"] == run["metrics"]
        with pytest.raises(FileNotFoundError):  # training there would still need them
            acc._stage_configs("tabletop", budget, 0, "roi_nl", work, "cpu")


def test_results_files_of_each_suite_and_budget_have_their_own_name():
    stem = _load_module()._stem
    assert stem("tabletop", "cpu") == "accuracy" and stem("tabletop", "smoke-long") == "accuracy_smoke"
    assert stem("tabletop", "cpu-long-det3x") == "accuracy_cpu_long_det3x"
    # another suite never writes over the tabletop suite's files
    assert stem("ycbv", "cpu") == "accuracy_ycbv" and stem("ycbv", "cpu-long") == "accuracy_ycbv_cpu_long"
    assert stem("full", "gpu-short") == "accuracy_full_gpu_short" and stem("full", "smoke") == "accuracy_full_smoke"


def test_plan_runs_the_comparison_with_every_seed_and_extras_once():
    acc = _load_module()
    plan = acc.planned_runs([0, 1], list(acc.VARIANTS))
    assert plan == [(0, "roi_nl"), (0, "roi"), (0, "direct"), (0, "roi_nl_sym"), (0, "roi_nl_6d"),
                    (0, "roi_nl_scaled"), (0, "roi_nl_wide"), (0, "roi_nl_7x7"), (0, "roi_nl_7x7_all"),
                    (0, "roi_7x7"), (0, "roi_nl_7x7_6d"), (0, "roi_nl_7x7_roi_prior"), (1, "roi_nl"), (1, "roi"),
                    (1, "direct"), (1, "roi_nl_scaled"), (1, "roi_nl_7x7"), (1, "roi_nl_7x7_all"), (1, "roi_7x7")]
    assert acc.planned_runs([3], ["direct"]) == [(3, "direct")]


def _row(mean, std, n, values=()):
    return {"mean": mean, "std": std, "n": n, "values": list(values)}


def _per_object_result(variant, seed, can_raw, can_sym, mug):
    def objects(scale):
        return {"can": {"median_rotation_error_deg": can_raw * scale, "median_rotation_error_sym_deg": can_sym * scale,
                        "num_instances": 5, "symmetric": True},
                "mug": {"median_rotation_error_deg": mug * scale, "median_rotation_error_sym_deg": mug * scale,
                        "num_instances": 7, "symmetric": False}}
    return {"variant": variant, "seed": seed, "metrics": {"gt_per_object": objects(1.0)},
            "box_only": {"gt_per_object": objects(3.0)}, "box_only_zero": {"gt_per_object": objects(4.0)}}


def test_per_object_table_averages_seeds_and_shows_symmetry_aware_errors_of_symmetric_objects():
    acc = _load_module()
    results = [_per_object_result("roi_nl", 0, 80.0, 10.0, 20.0), _per_object_result("roi_nl", 1, 90.0, 14.0, 30.0),
               _per_object_result("roi", 0, 70.0, 8.0, 40.0),
               {"variant": "direct", "seed": 0, "metrics": {}}]  # a result from before the diagnostic
    table = acc.per_object(results)
    assert list(table) == ["box-only", "box-only (zero code)", "roi_nl", "roi"]  # floors from the full model only
    assert table["roi_nl"]["can"]["rot"]["mean"] == pytest.approx(85.0)
    assert table["roi_nl"]["can"]["sym"]["std"] == pytest.approx(2.0 ** 0.5 * 2.0)
    assert table["box-only"]["mug"]["rot"]["mean"] == pytest.approx(75.0)
    lines = acc._per_object_lines(table)
    assert "| variant | can | mug |" in lines and "(can)" in lines[1]
    assert "| roi_nl | 85.0 / 12.0 | 25.0 |" in lines and "| roi | 70.0 / 8.0 | 40.0 |" in lines
    assert acc._per_object_lines(acc.per_object(results[-1:])) == []


def test_target_checks_say_met_or_missed_by_how_much():
    acc = _load_module()
    table = {
        "box-only": {"auc_add": _row(20.0, 1.0, 2)},
        "roi_nl": {"median_rotation_error_deg": _row(12.5, 1.0, 2), "auc_add": _row(55.0, 2.0, 2),
                   "auc_adds": _row(86.0, 1.0, 2)},
        "roi": {"auc_add": _row(50.0, 1.5, 2)},
        "direct": {"auc_add": _row(47.0, 2.5, 2)},
    }
    lines = acc.target_checks(table)
    assert "12.5 deg — missed by 2.5 deg" in lines[0] and "symmetry-aware" not in lines[0]
    table["roi_nl"][acc.DET_SYM] = _row(9.5, 1.0, 2)
    assert "12.5 deg — missed by 2.5 deg (symmetry-aware" in acc.target_checks(table)[0]
    assert "9.5 deg, met)" in acc.target_checks(table)[0]
    assert "55.0 vs 20.0 + 30 — met" in lines[1]
    assert "86.0 — met" in lines[2]
    assert "+3.0 points, spread 2.5 — met" in lines[3]
    assert "+5.0 points" in lines[4]
    table["direct"]["auc_add"] = _row(49.0, 2.5, 2)
    assert "+1.0 points, spread 2.5 — missed" in acc.target_checks(table)[3]
    table["direct"]["auc_add"] = _row(49.0, None, 1)
    assert "needs two seeds of each" in acc.target_checks(table)[3]
    assert len(acc.target_checks(table)) == 5  # no scaled variant run: no line for it
    table["roi_nl_scaled"] = {"auc_add": _row(53.0, 1.0, 2), "median_rotation_error_deg": _row(11.0, 1.0, 2)}
    table["roi"]["median_rotation_error_deg"] = _row(14.0, 1.0, 2)
    scaled = acc.target_checks(table)[5]
    assert "+3.0 points against roi" in scaled and "-2.0 against the unscaled roi_nl" in scaled
    assert "11.0 deg vs roi's 14.0" in scaled
    assert len(acc.target_checks(table)) == 6  # no wide variant run: no line for it
    # the wide head runs with the first seed only: compared with the full model at that seed
    table["roi_nl"] = {**table["roi_nl"], "seeds": 2, "median_rotation_error_deg": _row(12.5, 1.0, 2, [11.5, 13.5]),
                       "auc_add": _row(55.0, 2.0, 2, [53.0, 57.0])}
    table["roi_nl_wide"] = {"seeds": 1, "auc_add": _row(58.0, None, 1, [58.0]),
                            "median_rotation_error_deg": _row(9.0, None, 1, [9.0]), acc.TRAIN_FIT: _row(7.0, None, 1, [7.0])}
    wide = acc.target_checks(table)[6]
    assert "same 1 seed(s)" in wide and "median rotation error 9.0 deg vs 11.5 deg" in wide
    assert "ADD AUC 58.0 vs 53.0" in wide
    assert "on training images" not in wide  # roi_nl has no fit diagnostic in this table
    table["roi_nl"][acc.TRAIN_FIT] = _row(10.0, 1.0, 2, [9.0, 11.0])
    assert "on training images 7.0 deg vs 9.0 deg" in acc.target_checks(table)[6]
    assert len(acc.target_checks(table)) == 7  # no 7x7 variant run: no line for it
    # the 7x7 head likewise, after the wide one, with ADD-S where both have it
    table["roi_nl"]["auc_adds"] = _row(75.0, 1.0, 2, [74.0, 76.0])
    table["roi_nl_7x7"] = {"seeds": 1, "auc_add": _row(50.0, None, 1, [50.0]), "auc_adds": _row(73.0, None, 1, [73.0]),
                           "median_rotation_error_deg": _row(14.0, None, 1, [14.0])}
    small = acc.target_checks(table)[7]
    assert small.startswith("- the 7x7 pooled pose head (not in the paper) against roi_nl on the same 1 seed(s)")
    assert "median rotation error 14.0 deg vs 11.5 deg" in small and "ADD AUC 50.0 vs 53.0" in small
    assert "ADD-S AUC 73.0 vs 74.0" in small and "on training images" not in small


def test_without_full_model_runs_a_stand_in_gives_the_floor_and_meets_the_targets():
    acc = _load_module()
    # roi_nl_7x7 stands in for roi_nl (absent): the box-only floors come from its runs
    results = [_per_object_result("roi", 0, 70.0, 8.0, 40.0), _per_object_result("roi_nl_7x7", 0, 60.0, 9.0, 20.0)]
    table = acc.per_object(results)
    assert list(table) == ["box-only", "box-only (zero code)", "roi", "roi_nl_7x7"]
    assert table["box-only"]["mug"]["rot"]["mean"] == pytest.approx(60.0)  # 3x roi_nl_7x7's 20, not roi's 40
    assert acc.full_model_of(["roi", "roi_nl_7x7", "roi_nl_wide"]) == "roi_nl_7x7"
    assert acc.full_model_of(["roi_nl_wide", "roi_nl"]) == "roi_nl" and acc.full_model_of(["roi", "direct"]) is None
    lines = acc.target_checks({"box-only": {"auc_add": _row(20.0, None, 1)},
                               "roi_nl_7x7": {"seeds": 1, "median_rotation_error_deg": _row(17.7, None, 1, [17.7]),
                                              "auc_add": _row(52.9, None, 1, [52.9])}})
    assert lines[0].startswith("- roi_nl_7x7 (standing in for the full model, which has no runs here) median "
                               "rotation error <= 10 deg: 17.7 deg — missed by 7.7 deg")
    assert "52.9 vs 20.0 + 30 — met" in lines[1]
    assert len(lines) == 2  # and no comparison of the 7x7 head with itself
    # its pair without the non-local block gives the block's effect on the 7x7 head
    lines = acc.target_checks({"box-only": {"auc_add": _row(20.0, None, 1)},
                               "roi_nl_7x7": {"seeds": 1, "median_rotation_error_deg": _row(17.7, None, 1, [17.7]),
                                              "auc_add": _row(52.9, None, 1, [52.9])},
                               "roi_7x7": {"seeds": 1, "median_rotation_error_deg": _row(19.0, None, 1, [19.0]),
                                           "auc_add": _row(50.4, None, 1, [50.4])}})
    assert lines[2] == ("- non-local block effect on the 7x7 head (not in the paper) on ADD AUC: +2.5 points "
                        "(roi_nl_7x7 52.9, roi_7x7 50.4); median rotation error 17.7 deg vs 19.0")


def test_a_stages_curve_holds_its_periodic_evaluations(tmp_path):
    acc = _load_module()
    rows = ["step,tag,value", "10,train/loss,0.5", "20,val/auc_add,40.0", "20,val/auc_adds,70.0",
            "20,val/median_rotation_error_deg,30.0", "20,val/median_translation_error_m,0.04", "20,val/auc_proj,1.0",
            "40,val/auc_add,50.0", "40,val/median_translation_error_m,0.03"]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    assert acc._val_curve(tmp_path) == [
        {"step": 20, "auc_add": 40.0, "auc_adds": 70.0, "median_rotation_error_deg": 30.0,
         "median_translation_error_m": 0.04},
        {"step": 40, "auc_add": 50.0, "median_translation_error_m": 0.03},  # what was logged: no matches, no medians
    ]
    assert acc._val_curve(tmp_path / "none") == []


def test_a_variant_adds_its_model_kwargs_to_the_budgets(tmp_path):
    acc = _load_module()
    configs = acc._stage_configs("tabletop", "smoke", 0, "roi_nl_scaled", tmp_path, "cpu")
    budget = acc.BUDGETS["smoke"]["base"]["model_kwargs"]
    for cfg in configs:
        assert cfg.model_kwargs == {**budget, "non_local_scale": True}
        assert cfg.builder_kwargs()["non_local_scale"] is True and cfg.non_local
    plain = acc._stage_configs("tabletop", "smoke", 0, "roi_nl", tmp_path, "cpu")
    assert plain[-1].model_kwargs == budget
    # With a shared detector only the pose stage widens: the detector is the full model's, shared.
    detector, pose = acc._stage_configs("tabletop", "cpu-long", 0, "roi_nl_wide", tmp_path, "cpu")
    shared = acc.BUDGETS["cpu-long"]["base"]["model_kwargs"]
    assert detector.model_kwargs == shared and detector.output.endswith("shared_detector")
    assert pose.model_kwargs == {**shared, "pose_head_channels": 256, "pose_representation_size": 1024}
    detector, pose = acc._stage_configs("tabletop", "cpu-long", 0, "roi_nl_7x7", tmp_path, "cpu")
    assert detector.model_kwargs == shared
    assert pose.model_kwargs == {**shared, "pose_roi_output_size": 7}
    assert pose.builder_kwargs()["pose_roi_output_size"] == 7
    detector, pose = acc._stage_configs("tabletop", "cpu-long", 0, "roi_nl_7x7_all", tmp_path, "cpu")
    assert detector.model_kwargs == shared
    assert pose.model_kwargs == {**shared, "pose_roi_output_size": 7, "pose_roi_all_levels": True}


@pytest.mark.slow
def test_shared_detector_budget_trains_one_detector_and_pose_branches_on_cached_features(tmp_path, run_main):
    # smoke-long has cpu-long's schedule: one detector per seed, then each variant's pose branch
    # from its detector weights on cached features, evaluated every 2 steps.
    proc = run_main(_argv(tmp_path, budget="smoke-long", variants=("roi", "roi_nl")))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    from torchvision_pose.engine.checkpoint import load_checkpoint

    seed_dir = tmp_path / "work" / "tabletop" / "smoke-long" / "seed0"
    assert sorted(p.name for p in seed_dir.iterdir()) == ["roi", "roi_nl", "shared_detector"]
    assert proc.stderr.count("feature cache: 16 items (2 per image)") == 2
    detector = torch.load(seed_dir / "shared_detector" / "detector_weights.pt", weights_only=True)
    assert detector and not any(k.startswith("roi_heads.pose_") for k in detector)
    for variant in ("roi", "roi_nl"):
        ck = load_checkpoint(seed_dir / variant / "pose" / "checkpoint.pt")
        assert ck["config"]["init"].endswith("shared_detector/detector_weights.pt")
        assert ck["config"]["feature_cache"] == 2 and ck["config"]["non_local"] == (variant == "roi_nl")
        for k, v in detector.items():
            assert torch.equal(ck["model"][k], v), (variant, k)
    doc = json.loads((tmp_path / "out" / "accuracy_smoke.json").read_text())
    for run in doc["runs"]:
        shared, pose = run["stages"]
        assert shared["name"] == "shared_detector" and shared["shared"] and shared["mean_step_time_s"] > 0
        assert [p["step"] for p in pose["curve"]] == [2, 4]
    assert "runs once per seed" in (tmp_path / "out" / "accuracy_smoke.md").read_text()

    # A detector_continues budget starts its shared detector from smoke-long's, on smoke-long's
    # data, and counts that detector's iterations in the training time.
    proc = run_main(_argv(tmp_path, budget="smoke-long-continued", variants=("roi",)))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    cont_dir = tmp_path / "work" / "tabletop" / "smoke-long-continued"
    assert not (cont_dir / "data_seed0").exists()
    ck = load_checkpoint(cont_dir / "seed0" / "shared_detector" / "checkpoint.pt")
    assert ck["config"]["init"] == str(seed_dir / "shared_detector" / "detector_weights.pt")
    assert ck["config"]["data"] == str(tmp_path / "work" / "tabletop" / "smoke-long" / "data_seed0")
    run = json.loads((tmp_path / "out" / "accuracy_smoke.json").read_text())["runs"][0]
    prior, shared, pose = run["stages"]
    assert prior["name"] == "shared_detector of smoke-long" and prior["iterations"] == 6
    assert shared["iterations"] == 2 and pose["iterations"] == 2
    minutes = sum(s["mean_step_time_s"] * s["iterations"] for s in run["stages"]) / 60
    assert run["metrics"]["train_minutes"] == pytest.approx(minutes)
    assert "starts from budget `smoke-long`'s trained detector" in (tmp_path / "out" / "accuracy_smoke.md").read_text()

    # A continues_runs budget trains each variant's finished smoke-long run further, from its last
    # checkpoint on its data, with the whole model trainable, and counts the continued stages too.
    proc = run_main(_argv(tmp_path, budget="smoke-long-finetune", variants=("roi",)))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ft_dir = tmp_path / "work" / "tabletop" / "smoke-long-finetune" / "seed0"
    assert sorted(p.name for p in ft_dir.iterdir()) == ["roi"]
    ck = load_checkpoint(ft_dir / "roi" / "finetune" / "checkpoint.pt")
    assert ck["config"]["init"] == str(seed_dir / "roi" / "pose" / "checkpoint.pt")
    assert ck["config"]["data"] == str(tmp_path / "work" / "tabletop" / "smoke-long" / "data_seed0")
    assert ck["config"]["trainable"] == "all" and ck["config"]["feature_cache"] == 0 and ck["step"] == 2
    start = load_checkpoint(seed_dir / "roi" / "pose" / "checkpoint.pt")["model"]
    moved = [k for k, v in ck["model"].items()
             if torch.is_tensor(v) and v.is_floating_point() and not torch.equal(v, start[k])]
    assert any(k.startswith("backbone.") for k in moved) and any(k.startswith("roi_heads.pose_") for k in moved)
    run = json.loads((tmp_path / "out" / "accuracy_smoke.json").read_text())["runs"][0]
    assert [s["name"] for s in run["stages"]] == ["shared_detector of smoke-long", "pose of smoke-long", "finetune"]
    minutes = sum(s["mean_step_time_s"] * s["iterations"] for s in run["stages"]) / 60
    assert run["metrics"]["train_minutes"] == pytest.approx(minutes)
    report = (tmp_path / "out" / "accuracy_smoke.md").read_text()
    assert "continues from its finished run of budget `smoke-long`" in report


def test_a_budget_continuing_runs_needs_them_finished_and_the_same_data_and_model(tmp_path, monkeypatch):
    acc = _load_module()
    # smoke-long's run is planned but not finished: its stages can be configured, this one not.
    acc._stage_configs("tabletop", "smoke-long", 0, "roi", tmp_path, "cpu")
    with pytest.raises(FileNotFoundError, match=r"budget 'smoke-long-finetune' continues the runs of budget "
                                                r"'smoke-long', whose run of seed 0, variant 'roi' has not finished"
                                                r".*--budget smoke-long --seeds 0 --variants roi` first"):
        acc._stage_configs("tabletop", "smoke-long-finetune", 0, "roi", tmp_path, "cpu")
    base = {**acc.BUDGETS["smoke-long-finetune"]["base"], "batch_size": 1}
    monkeypatch.setitem(acc.BUDGETS, "smoke-long-finetune", {**acc.BUDGETS["smoke-long-finetune"], "base": base})
    with pytest.raises(ValueError, match="train_images, test_images, image_size, base must be the same"):
        acc._stage_configs("tabletop", "smoke-long-finetune", 0, "roi", tmp_path, "cpu")
    # The det3x pair: one stage each, the same but for what trains and the feature cache.
    ft, more = (acc.BUDGETS[f"cpu-long-det3x-{b}"]["stages"] for b in ("finetune", "more"))
    assert len(ft) == len(more) == 1 and ft[0]["trainable"] == "all" and more[0]["trainable"] == "pose"
    assert {k: v for k, v in ft[0].items() if k not in ("name", "trainable")} == {
        k: v for k, v in more[0].items() if k not in ("name", "trainable", "feature_cache")}
    # The long control: det3x-more's stage but for its length, rate, evaluations and checkpoints.
    (long,) = acc.BUDGETS["cpu-long-det3x-long"]["stages"]
    changed = ("name", "iterations", "lr", "eval_every", "checkpoint_every")
    assert (long["iterations"], long["lr"], long["eval_every"], long["checkpoint_every"]) == (12000, 1e-3, 2000, 1000)
    assert {k: v for k, v in long.items() if k not in changed} == {
        k: v for k, v in more[0].items() if k not in changed}


def test_a_continuing_budget_needs_the_continued_detector_and_the_same_data(tmp_path, monkeypatch):
    acc = _load_module()
    with pytest.raises(FileNotFoundError, match=r"budget 'smoke-long-continued' continues the detector of budget "
                                                r"'smoke-long'.*seed 3.*--budget smoke-long --seeds 3"):
        acc._stage_configs("tabletop", "smoke-long-continued", 3, "roi", tmp_path, "cpu")
    monkeypatch.setitem(acc.BUDGETS, "smoke-long-continued",
                        {**acc.BUDGETS["smoke-long-continued"], "train_images": 9})
    with pytest.raises(ValueError, match="train_images, test_images, image_size must be the same"):
        acc._stage_configs("tabletop", "smoke-long-continued", 0, "roi", tmp_path, "cpu")


def test_the_more_data_budget_has_det3x_longs_iterations_on_four_times_the_images(tmp_path):
    acc = _load_module()
    data4x, long = acc.BUDGETS["cpu-long-data4x"], acc.BUDGETS["cpu-long"]
    chain = [acc.BUDGETS[b]["stages"] for b in ("cpu-long", "cpu-long-det3x", "cpu-long-det3x-long")]
    detector_iterations = chain[0][0]["iterations"] + chain[1][0]["iterations"]
    pose_iterations = chain[1][1]["iterations"] + chain[2][0]["iterations"]
    detector, pose = data4x["stages"]
    assert (detector["iterations"], pose["iterations"]) == (detector_iterations, pose_iterations) == (1800, 14700)
    assert data4x["train_images"] == 4 * long["train_images"]
    assert all(data4x[k] == long[k] for k in ("test_images", "image_size", "base"))
    # The stages are cpu-long's but for their lengths, evaluations and checkpoints.
    changed = ("iterations", "eval_every", "checkpoint_every")
    for new, old in zip(data4x["stages"], long["stages"]):
        assert {k: v for k, v in new.items() if k not in changed} == {k: v for k, v in old.items() if k not in changed}
    assert pose["iterations"] % pose["eval_every"] == 0 and pose["checkpoint_every"] == 1000
    # Its own data and detector: none of cpu-long's files are read.
    det_cfg, pose_cfg = acc._stage_configs("tabletop", "cpu-long-data4x", 0, "roi_nl_7x7", tmp_path, "cpu",
                                           check_files=False)
    root = tmp_path / "tabletop" / "cpu-long-data4x"
    assert Path(det_cfg.data) == Path(pose_cfg.data) == root / "data_seed0"
    assert det_cfg.synthetic_images == pose_cfg.synthetic_images == 4800 and det_cfg.init is None
    assert Path(pose_cfg.init) == root / "seed0" / "shared_detector" / acc.DETECTOR_WEIGHTS


def test_the_more_data_continuation_doubles_its_pose_stage_as_det3x_long_did(tmp_path):
    acc = _load_module()
    data4x, cont = acc.BUDGETS["cpu-long-data4x"], acc.BUDGETS["cpu-long-data4x-long"]
    assert cont["continues_runs"] == "cpu-long-data4x"
    assert all(cont[k] == data4x[k] for k in acc.CONTINUED_RUN_KEYS)
    (stage,), (det3x_long,) = cont["stages"], acc.BUDGETS["cpu-long-det3x-long"]["stages"]
    pose = data4x["stages"][1]
    assert (stage["iterations"], stage["eval_every"]) == (pose["iterations"], pose["eval_every"]) == (14700, 2100)
    # det3x-long's stage but for its length and evaluations.
    changed = ("iterations", "eval_every")
    assert {k: v for k, v in stage.items() if k not in changed} == {
        k: v for k, v in det3x_long.items() if k not in changed}
    # It starts from each data4x run's last checkpoint, on that run's data.
    (cfg,) = acc._stage_configs("tabletop", "cpu-long-data4x-long", 1, "roi_nl_7x7", tmp_path, "cpu", check_files=False)
    root = tmp_path / "tabletop" / "cpu-long-data4x"
    assert Path(cfg.init) == root / "seed1" / "roi_nl_7x7" / "pose" / "checkpoint.pt"
    assert Path(cfg.data) == root / "data_seed1" and cfg.synthetic_images == 4800
    assert (cfg.iterations, cfg.lr, cfg.trainable, cfg.feature_cache) == (14700, 1e-3, "pose", 1)
    with pytest.raises(FileNotFoundError, match=r"continues the runs of budget 'cpu-long-data4x', whose run of seed 1"):
        acc._stage_configs("tabletop", "cpu-long-data4x-long", 1, "roi_nl_7x7", tmp_path, "cpu")


def test_the_third_pose_stage_continues_the_continued_runs(tmp_path):
    # A continuation of a continuation: from data4x-long's last checkpoint (its "long" stage), on
    # data4x's data, the same stage again but for its name.
    acc = _load_module()
    longer, cont = acc.BUDGETS["cpu-long-data4x-longer"], acc.BUDGETS["cpu-long-data4x-long"]
    assert longer["continues_runs"] == "cpu-long-data4x-long"
    assert all(longer[k] == acc.BUDGETS["cpu-long-data4x"][k] for k in acc.CONTINUED_RUN_KEYS)
    (stage,), (previous,) = longer["stages"], cont["stages"]
    assert stage["name"] == "longer" and {k: v for k, v in stage.items() if k != "name"} == {
        k: v for k, v in previous.items() if k != "name"}
    (cfg,) = acc._stage_configs("tabletop", "cpu-long-data4x-longer", 1, "roi_nl_7x7", tmp_path, "cpu",
                                check_files=False)
    root = tmp_path / "tabletop"
    assert Path(cfg.init) == root / "cpu-long-data4x-long" / "seed1" / "roi_nl_7x7" / "long" / "checkpoint.pt"
    assert Path(cfg.data) == root / "cpu-long-data4x" / "data_seed1"
    assert Path(cfg.output) == root / "cpu-long-data4x-longer" / "seed1" / "roi_nl_7x7" / "longer"
    # The first unfinished run of the chain is named, with the command that trains it.
    with pytest.raises(FileNotFoundError, match=r"continues the runs of budget 'cpu-long-data4x', whose run "):
        acc._stage_configs("tabletop", "cpu-long-data4x-longer", 1, "roi_nl_7x7", tmp_path, "cpu")
    first = root / "cpu-long-data4x" / "seed1" / "roi_nl_7x7"
    first.mkdir(parents=True)
    (first / "result.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=r"continues the runs of budget 'cpu-long-data4x-long', whose run .*"
                                                r"--budget cpu-long-data4x-long --seeds 1 --variants roi_nl_7x7"):
        acc._stage_configs("tabletop", "cpu-long-data4x-longer", 1, "roi_nl_7x7", tmp_path, "cpu")
