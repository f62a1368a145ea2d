"""The SceneFun3D instance AP (eval/ap.py) on hand-computed cases."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ovaf_app.eval.ap import IOU_THRESHOLDS, Description, average_precision


def _mask(n: int, idx) -> np.ndarray:
    m = np.zeros(n, bool)
    m[np.asarray(list(idx), np.int64)] = True
    return m


def _gt(n: int, *instances, excluded=()) -> np.ndarray:
    g = np.zeros(n, np.int64)
    g[list(excluded)] = 255
    for k, idx in enumerate(instances):
        g[list(idx)] = k + 1
    return g


def test_thresholds_are_the_benchmarks():
    assert len(IOU_THRESHOLDS) == 9 and IOU_THRESHOLDS[0] == 0.5 and IOU_THRESHOLDS[-1] == pytest.approx(0.9)


def test_perfect_answer_scores_100_everywhere():
    n = 40
    d = Description(_gt(n, range(10)), [_mask(n, range(10))], [0.5])
    r = average_precision([d])
    assert r["AP"] == 100.0 and r["AP50"] == 100.0 and r["AP25"] == 100.0


def test_pooled_precision_recall_over_descriptions():
    # D1: instance 0..9; A exact (conf .9), B elsewhere (.8). D2: instance 0..9; C = 0..3, IoU 0.4 (.7).
    n = 40
    d1 = Description(_gt(n, range(10)), [_mask(n, range(10)), _mask(n, range(20, 30))], [0.9, 0.8])
    d2 = Description(_gt(n, range(10)), [_mask(n, range(4))], [0.7])
    r = average_precision([d1, d2])
    # IoU 0.5: examples TP .9, FP .8, FP .7 and one missed instance -> (p, r) at .7/.8/.9 = (1/3, 1/2), (1/2, 1/2),
    # (1, 1/2), closed by (1, 0); recall-midpoint weights 0, 0, 1/4, 1/4 -> AP 1/2.
    assert r["AP50"] == pytest.approx(50.0)
    assert r["AP"] == pytest.approx(50.0)  # A is exact and C never reaches 0.5: the same at every threshold
    # IoU 0.25: C matches -> (2/3, 1), (1/2, 1/2), (1, 1/2), (1, 0); weights 1/4 each -> (2/3 + 1/2 + 1 + 1) / 4.
    assert r["AP25"] == pytest.approx(100 * (2 / 3 + 1 / 2 + 1 + 1) / 4)


def test_excluded_points_are_removed_from_masks_and_ground_truth():
    n = 40
    gt = _gt(n, range(10), excluded=range(10, 20))
    # Over all points IoU would be 10/20 (not > 0.5); without the excluded points it is 1.
    d = Description(gt, [_mask(n, range(20)), _mask(n, range(10, 20))], [0.6, 0.95])
    r = average_precision([d])
    assert r["AP50"] == 100.0  # the second mask lies only on excluded points: dropped, not a false positive
    r_kept = average_precision([Description(_gt(n, range(10)), [_mask(n, range(20))], [0.6])])
    assert r_kept["AP50"] == 0.0 and r_kept["AP25"] == 100.0


def test_duplicate_match_is_a_false_positive_at_the_lower_confidence():
    n = 40
    d = Description(_gt(n, range(10)), [_mask(n, range(10)), _mask(n, range(9))], [0.6, 0.9])
    r = average_precision([d])
    # 0.5: the instance takes the first mask and keeps the higher confidence .9; FP at .6: precision 1 at recall 1.
    assert r["AP50"] == 100.0
    # 0.9: the second mask (IoU 0.9, not > 0.9) is a plain FP at .9 before the TP at .6:
    # (p, r) = (1/2, 1) at .6, (0, 0) at .9, closed (1, 0); weights 1/2, 1/2, 0 -> 1/4.
    assert r["AP_per_threshold"]["0.90"] == pytest.approx(25.0)


def test_one_mask_over_two_instances_matches_only_the_first():
    n = 40
    d = Description(_gt(n, range(10), range(10, 20)), [_mask(n, range(20))], [0.5])
    r = average_precision([d])
    assert r["AP25"] == pytest.approx(50.0)  # IoU 0.5 with each: instance 1 takes it, instance 2 is missed
    assert r["AP50"] == 0.0                  # 0.5 is not > 0.5


def test_no_prediction_or_no_instance():
    n = 20
    assert average_precision([Description(_gt(n, range(5)))])["AP50"] == 0.0
    r = average_precision([Description(_gt(n), [_mask(n, range(5))], [1.0])])
    assert math.isnan(r["AP50"]) and math.isnan(r["AP"])
    # A description without instances still adds its predictions as false positives to the pool.
    both = average_precision([Description(_gt(n, range(5)), [_mask(n, range(5))], [0.5]),
                              Description(_gt(n), [_mask(n, range(5))], [0.9])])
    # (1/2, 1) at .5, (0, 0) at .9, closed (1, 0): 1/4.
    assert both["AP50"] == pytest.approx(25.0)
