"""Tests of torchvision_pose.metrics.bop_results: the BOP results CSV."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchvision_pose.metrics import (
    BOP_RESULTS_HEADER,
    PoseEvaluator,
    bop_results_to_predictions,
    predictions_to_bop_results,
    read_bop_results,
    write_bop_results,
)
from torchvision_pose.objects import ObjectSet


def estimates(n: int = 5, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    out = []
    for i in range(n):
        out.append(
            {
                "scene_id": 48 + i // 3,
                "im_id": i // 3 + 1,
                "obj_id": int(rng.integers(1, 22)),
                "score": float(rng.uniform()),
                "R": torch.from_numpy(R[i]),
                "t": torch.from_numpy(rng.normal(size=3) * 0.1 + [0, 0, 0.9]),
                "time": 0.25 if i < 3 else 0.5,
            }
        )
    return out


def test_round_trip(tmp_path):
    ests = estimates()
    path = tmp_path / "mine_ycbv-test.csv"
    assert write_bop_results(path, ests) == 5
    back = read_bop_results(path)
    assert len(back) == 5
    for a, b in zip(ests, back):
        for k in ("scene_id", "im_id", "obj_id", "score", "time"):
            assert a[k] == b[k], k
        assert torch.equal(a["R"], b["R"])  # shortest repr round-trips float64 exactly
        torch.testing.assert_close(b["t"], a["t"], rtol=1e-15, atol=0)


def test_format_is_bop19(tmp_path):
    path = tmp_path / "r.csv"
    est = {"scene_id": 1, "im_id": 2, "obj_id": 3, "score": 0.5, "R": np.eye(3), "t": [0.001, -0.002, 0.75]}
    write_bop_results(path, [est])
    lines = path.read_text().splitlines()
    assert lines[0] == BOP_RESULTS_HEADER == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert fields[:4] == ["1", "2", "3", "0.5"]
    assert [float(x) for x in fields[4].split()] == [1, 0, 0, 0, 1, 0, 0, 0, 1]  # row-major
    assert [float(x) for x in fields[5].split()] == [1.0, -2.0, 750.0]  # millimetres
    assert fields[6] == "-1.0"  # no time given


def test_rotation_is_row_major(tmp_path):
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    path = tmp_path / "r.csv"
    write_bop_results(path, [{"scene_id": 1, "im_id": 1, "obj_id": 1, "score": 1.0, "R": R, "t": [0, 0, 1.0]}])
    assert path.read_text().splitlines()[1].split(",")[4] == "0.0 -1.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0"


def test_reads_the_toolkit_files_without_header(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("1,5,2,0.8,1 0 0 0 1 0 0 0 1,10 20 900,0.3\n\n2,5,2,0.7,1 0 0 0 1 0 0 0 1,0 0 1000,-1\n")
    rows = read_bop_results(path)
    assert [r["scene_id"] for r in rows] == [1, 2]
    torch.testing.assert_close(rows[0]["t"], torch.tensor([0.01, 0.02, 0.9], dtype=torch.float64))


def test_malformed_files(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text(BOP_RESULTS_HEADER + "\n1,5,2,0.8,1 0 0 0 1 0 0 0 1,10 20 900\n")
    with pytest.raises(ValueError, match=r"r.csv:2: a line must have 7 comma-separated fields, instead got 6"):
        read_bop_results(path)
    path.write_text("1,5,2,0.8,1 0 0 0 1 0 0 0,10 20 900,1\n")
    with pytest.raises(ValueError, match="R must have 9 values and t 3 values, instead got 8 and 3"):
        read_bop_results(path)
    path.write_text("1,5,two,0.8,1 0 0 0 1 0 0 0 1,10 20 900,1\n")
    with pytest.raises(ValueError, match="r.csv:1: malformed number"):
        read_bop_results(path)
    path.write_text("1,5,2,0.8,1 0 0 0 nan 0 0 0 1,10 20 inf,1\n")  # float() reads both
    with pytest.raises(ValueError, match=r"r.csv:1: R and t must be finite, instead got 1 0 0 0 nan 0 0 0 1; "
                                         r"10 20 inf"):
        read_bop_results(path)
    with pytest.raises(FileNotFoundError):
        read_bop_results(tmp_path / "missing.csv")


def test_bad_estimates(tmp_path):
    path = tmp_path / "r.csv"
    ests = estimates(3)
    ests[1]["time"] = 9.0  # same image as estimate 0
    with pytest.raises(ValueError, match=r"results\[1\]\['time'\] must equal the time"):
        write_bop_results(path, ests)
    for bad in (float("nan"), float("inf"), -0.5):
        with pytest.raises(ValueError, match=r"results\[0\]\['time'\] must be a finite number of seconds >= 0 or -1"):
            write_bop_results(path, [dict(estimates(1)[0], time=bad)])
    with pytest.raises(ValueError, match=r"results\[0\]\['R'\] must have shape \(3, 3\)"):
        write_bop_results(path, [dict(estimates(1)[0], R=np.eye(2))])
    with pytest.raises(ValueError, match=r"results\[0\]\['R'\] must be rotation matrices .*entry 0 is off by 7"):
        write_bop_results(path, [dict(estimates(1)[0], R=2 * np.eye(3))])  # BOP would score it
    many = estimates(3)
    many[2] = dict(many[2], R=-np.eye(3))  # a reflection, in the last row: the error names that row
    with pytest.raises(ValueError, match=r"results\[2\]\['R'\] must be rotation matrices"):
        write_bop_results(path, many)
    assert not path.exists()  # nothing written
    with pytest.raises(ValueError, match=r"missing \['obj_id'\]"):
        write_bop_results(path, [{k: v for k, v in estimates(1)[0].items() if k != "obj_id"}])
    with pytest.raises(ValueError, match="scene_id'\\] must be a non-negative integer"):
        write_bop_results(path, [dict(estimates(1)[0], scene_id=-1)])


def test_millimetre_translations_warn(tmp_path):
    est = dict(estimates(1)[0])
    est["t"] = est["t"] * 1000
    with pytest.warns(UserWarning, match="given in millimetres"):
        write_bop_results(tmp_path / "r.csv", [est])


def test_predictions_round_trip_through_the_csv_into_the_evaluator(tmp_path):
    rng = np.random.default_rng(0)
    objs = ObjectSet.from_points(
        [rng.uniform(-0.05, 0.05, size=(200, 3)), rng.uniform(-0.03, 0.03, size=(200, 3))],
        names=["a", "b"],
        num_points=64,
        obj_ids=[2, 9],
    )
    K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    R = torch.from_numpy(Rotation.random(2, random_state=1).as_matrix())
    t = torch.tensor([[0.05, 0.0, 0.8], [-0.05, 0.02, 1.1]], dtype=torch.float64)
    pred = {"labels": torch.tensor([1, 2]), "scores": torch.tensor([0.9, 0.6]), "rotations": R, "translations": t}
    rows = predictions_to_bop_results(pred, objs, scene_id=48, im_id=7, time=0.2)
    assert [r["obj_id"] for r in rows] == [2, 9]
    write_bop_results(tmp_path / "r.csv", rows)
    back = bop_results_to_predictions(read_bop_results(tmp_path / "r.csv"), objs)
    assert list(back) == [(48, 7)]
    assert back[(48, 7)]["labels"].tolist() == [1, 2]
    ev = PoseEvaluator(objs)
    ev.update(back[(48, 7)], {"labels": torch.tensor([1, 2]), "rotations": R, "translations": t, "intrinsics": K})
    assert ev.compute()["overall"]["auc_add"] == pytest.approx(100.0, abs=1e-9)
    with pytest.raises(ValueError, match=r"obj_id'\] must be one of \[2, 9\], instead got 3"):
        bop_results_to_predictions([dict(rows[0], obj_id=3)], objs)
