"""Tests of torchvision_pose.metrics.auc: the YCB-Video AUC, accuracies and BOP recalls."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchvision_pose.metrics import (
    BOP_MSPD_THRESHOLDS,
    BOP_MSSD_THRESHOLDS,
    BOP_VSD_TAUS,
    BOP_VSD_THRESHOLDS,
    accuracy_curve,
    add_accuracy,
    bop_average_recall,
    bop_matches,
    bop_recalls,
    class_average,
    per_class,
    projection_accuracy,
    rete_accuracy,
    threshold_accuracy,
    ycbv_auc,
)


def matlab_vocap_auc(D: np.ndarray, max_distance: float = 0.1) -> float:
    """A line-by-line reading of the YCB-Video toolbox (plot_accuracy_keyframe.m + VOCap), with
    MATLAB's 1-based loops kept as loops, as an independent reference."""
    D = D.astype(np.float64).copy()
    D[D > max_distance] = np.inf
    d = np.sort(D)
    n = d.size
    accuracy = np.cumsum(np.ones(n)) / n
    index = np.isfinite(d)
    rec, prec = d[index], accuracy[index]
    mrec = [0.0] + list(rec) + [0.1]
    mpre = [0.0] + list(prec) + [prec[-1]]
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    ap = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            ap += (mrec[i] - mrec[i - 1]) * mpre[i]
    return ap * 10 * 100


class TestYcbvAuc:
    def test_hand_computed(self):
        # Steps of 0.02 m at accuracies 1/4, 2/4, 3/4, 1, then flat at 1 up to 0.1 m.
        assert ycbv_auc([0.02, 0.04, 0.06, 0.08]) == pytest.approx(100 * 0.02 * (0.25 + 0.5 + 0.75 + 1 + 1) / 0.1)

    def test_perfect_and_failed(self):
        assert ycbv_auc(torch.zeros(7)) == 100.0
        assert ycbv_auc([math.inf] * 3) == 0.0
        assert ycbv_auc([0.2, 0.5]) == 0.0  # above 0.1 m counts as failure

    def test_failures_count_in_the_denominator(self):
        assert ycbv_auc([0.0, 0.0, math.inf, 0.15]) == pytest.approx(50.0)

    def test_ties_count_with_the_first_of_the_run(self):
        # n errors all equal to 0.01: the toolbox gives (0.01 * 1/n + 0.09 * 1) / 0.1, not 90.
        for n in (1, 4, 10):
            assert ycbv_auc([0.01] * n) == pytest.approx(90.0 + 10.0 / n)

    def test_known_distribution_against_hand_integration(self):
        # Errors uniform on [0, 0.2]: the accuracy curve is F(x) = x / 0.2, whose area over
        # [0, 0.1] divided by 0.1 is 0.25. The toolbox's right-endpoint rule adds d_m / (0.1 n).
        n = 20000
        d = (np.arange(n) + 0.5) / n * 0.2
        m = int((d <= 0.1).sum())
        exact_step_area = 100 / n * np.sum(1 - d[:m] / 0.1)
        assert ycbv_auc(d) == pytest.approx(exact_step_area + 100 * d[m - 1] / (0.1 * n), rel=1e-12)
        assert ycbv_auc(d) == pytest.approx(25.0, abs=0.01)

    def test_differs_from_the_ten_threshold_average(self):
        d = np.random.default_rng(0).exponential(0.02, size=5000)
        ten = np.mean([np.mean(d < k / 100) for k in range(1, 11)]) * 100
        assert abs(ycbv_auc(d) - ten) > 3.0  # several points apart on a typical distribution

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_matches_the_toolbox_transliteration(self, seed):
        rng = np.random.default_rng(seed)
        d = np.concatenate([rng.exponential(0.03, 300), [np.inf] * 20, rng.choice([0.01, 0.05], 30)])
        rng.shuffle(d)
        assert ycbv_auc(d) == pytest.approx(matlab_vocap_auc(d), rel=1e-12, abs=1e-12)

    def test_max_threshold(self):
        assert ycbv_auc([0.1, 0.3], max_threshold=0.5) == pytest.approx(100 * (0.1 * 0.5 + 0.2 * 1.0 + 0.2 * 1.0) / 0.5)

    def test_empty_is_nan_with_a_warning(self):
        with pytest.warns(RuntimeWarning, match="empty"):
            assert math.isnan(ycbv_auc([]))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="must not hold NaN"):
            ycbv_auc([0.1, float("nan")])
        with pytest.raises(ValueError, match="non-negative"):
            ycbv_auc([-0.1])
        with pytest.raises(ValueError, match=r"errors must have shape \(N,\)"):
            ycbv_auc(np.zeros((2, 2)))
        for bad in (0, True, float("inf"), float("nan"), "0.1"):  # True read as 1 m before
            with pytest.raises(ValueError, match=r"max_threshold must be a finite number > 0, instead got"):
                ycbv_auc([0.1], max_threshold=bad)

    def test_thresholds_and_limits_of_the_accuracies_are_checked(self):
        with pytest.raises(ValueError, match=r"thresholds must not hold NaN, instead got NaN at index 6 of 7"):
            accuracy_curve([0.01], [0.0] * 6 + [float("nan")])  # NaN compared as 100 % before
        with pytest.raises(ValueError, match=r"factor must be a finite number > 0, instead got -0.1"):
            add_accuracy([0.01], [0.1], factor=-0.1)
        with pytest.raises(ValueError, match=r"factor must be a finite number > 0, instead got -1"):
            add_accuracy([], [], factor=-1)  # as the other accuracies, also without errors
        with pytest.raises(ValueError, match=r"max_degrees must be a finite number > 0, instead got True"):
            rete_accuracy([1.0], [0.01], max_degrees=True)
        with pytest.raises(ValueError, match=r"max_pixels must be a finite number > 0, instead got 0"):
            projection_accuracy([1.0], max_pixels=0)


class TestAccuracies:
    def test_accuracy_curve(self):
        np.testing.assert_allclose(
            accuracy_curve([0.01, 0.03, math.inf, 0.03], [0.0, 0.01, 0.03, 1.0]), [0, 25, 75, 75]
        )

    def test_threshold_accuracy_is_strict(self):
        assert threshold_accuracy([0.5, 1.0, 2.0], 1.0) == pytest.approx(100 / 3)
        assert threshold_accuracy([0.5, 1.0], torch.tensor([0.4, 1.1])) == 50.0

    def test_add_accuracy(self):
        assert add_accuracy([0.009, 0.011, math.inf], [0.1, 0.1, 0.1]) == pytest.approx(100 / 3)
        assert add_accuracy([0.02], [0.1], factor=0.25) == 100.0

    def test_rete(self):
        assert rete_accuracy([4.9, 5.0, 1.0], [0.01, 0.01, 0.0499]) == pytest.approx(200 / 3)
        with pytest.raises(ValueError, match="same shape"):
            rete_accuracy([1.0], [1.0, 2.0])

    def test_projection(self):
        assert projection_accuracy([4.99, 5.0, math.inf, 0.0]) == 50.0

    def test_per_class_then_average(self):
        labels = [1, 1, 1, 2]
        errors = [0.001, 0.001, math.inf, 0.05]
        diam = [0.1, 0.1, 0.1, 0.2]
        per = per_class(add_accuracy, labels, errors, diam)
        assert per == {1: pytest.approx(200 / 3), 2: 0.0}
        assert class_average(per) == pytest.approx(100 / 3)
        with pytest.raises(ValueError, match="values\\[0\\] must have 4 entries"):
            per_class(add_accuracy, labels, errors[:2], diam)

    def test_empty(self):
        for fn, args in ((threshold_accuracy, ([], 1.0)), (add_accuracy, ([], [])), (projection_accuracy, ([],))):
            with pytest.warns(RuntimeWarning):
                assert math.isnan(fn(*args))
        with pytest.warns(RuntimeWarning):
            assert math.isnan(class_average({}))


def bop_match_poses(errs: list[dict], threshold: float, n_top: int) -> list[int]:
    """The BOP toolkit's pose_matching.match_poses for a one-element error, as a reference."""
    errs_sorted = sorted(errs, key=lambda e: e["score"], reverse=True)[:n_top]
    gt_matched: list[int] = []
    for e in errs_sorted:
        best_gt, best_err = -1, threshold
        for gt_id, error in e["errors"].items():
            if gt_id not in gt_matched and error < best_err:
                best_gt, best_err = gt_id, error
        if best_gt >= 0:
            gt_matched.append(best_gt)
    return gt_matched


class TestBop:
    def test_thresholds(self):
        np.testing.assert_allclose(BOP_MSSD_THRESHOLDS, np.arange(1, 11) * 0.05)
        assert BOP_MSPD_THRESHOLDS == tuple(float(x) for x in range(5, 51, 5))
        assert len(BOP_VSD_TAUS) == len(BOP_VSD_THRESHOLDS) == 10

    def test_single_error_against_hand(self):
        # 0.12 of the diameter is below 8 of the 10 MSSD thresholds (0.15 .. 0.5).
        assert bop_average_recall([(np.ones(1), np.array([[0.12]]))], BOP_MSSD_THRESHOLDS) == pytest.approx(80.0)
        # 12 px (at 640 wide) is below 40, ..., 50 ... i.e. 15 .. 50: 8 of 10.
        assert bop_average_recall([(np.ones(1), np.array([[12.0]]))], BOP_MSPD_THRESHOLDS) == pytest.approx(80.0)

    def test_greedy_matching(self):
        # The best-scoring estimate takes its lowest-error GT; the second takes what is left.
        errors = np.array([[0.10, 0.05], [0.02, 0.30]])
        assert bop_matches(np.array([0.9, 0.8]), errors, 0.2).tolist() == [1, 0]
        # Below 0.04 only the second estimate's first GT qualifies.
        assert bop_matches(np.array([0.9, 0.8]), errors, 0.04).tolist() == [1, -1]

    def test_only_the_top_g_estimates_count(self):
        # One GT: a perfect low-score estimate does not rescue a bad high-score one (n_top = -1).
        scores, errors = np.array([0.9, 0.5, 0.4]), np.array([[0.9], [0.0], [0.0]])
        assert bop_matches(scores, errors, 0.5).tolist() == [-1]
        assert bop_recalls([(scores, errors)], [0.5]).tolist() == [0.0]

    def test_score_ties_keep_order(self):
        assert bop_matches(np.array([0.5, 0.5]), np.array([[0.1], [0.0]]), 0.5).tolist() == [0]

    def test_gt_without_estimates_are_targets(self):
        groups = [(np.ones(1), np.array([[0.0]])), (np.zeros(0), np.zeros((0, 2)))]
        assert bop_recalls(groups, [0.1]).tolist() == pytest.approx([100 / 3])

    @pytest.mark.parametrize("seed", [0, 1])
    def test_matches_the_toolkit_matching(self, seed):
        rng = np.random.default_rng(seed)
        groups, tp, targets = [], np.zeros(len(BOP_MSSD_THRESHOLDS)), 0
        for _ in range(40):
            E, G = int(rng.integers(0, 5)), int(rng.integers(1, 4))
            scores = rng.choice([0.2, 0.5, 0.9], size=E)
            errors = rng.uniform(0, 0.6, size=(E, G))
            groups.append((scores, errors))
            targets += G
            errs = [{"score": scores[e], "errors": dict(enumerate(errors[e]))} for e in range(E)]
            for k, th in enumerate(BOP_MSSD_THRESHOLDS):
                tp[k] += len(bop_match_poses(errs, th, G))
        np.testing.assert_allclose(bop_recalls(groups, BOP_MSSD_THRESHOLDS), 100 * tp / targets)

    def test_bad_groups(self):
        with pytest.raises(ValueError, match=r"errors must have shape \(2, G\)"):
            bop_recalls([(np.ones(2), np.ones((3, 1)))], [0.1])
        with pytest.raises(ValueError, match="thresholds must be a non-empty"):
            bop_recalls([], [])
        with pytest.warns(RuntimeWarning):
            assert np.isnan(bop_recalls([], [0.1])).all()
