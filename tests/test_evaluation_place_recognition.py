"""Place-recognition metrics on hand-built cases whose PR curves are derived by hand."""

from __future__ import annotations

import numpy as np
import pytest

import pinnet.evaluation.place_recognition as pr
from pinnet.evaluation import (
    LoopResult,
    all_of,
    average_precision,
    evaluate_loop_results,
    f1_max,
    other_robots,
    precision_recall_curve,
    previous_frames,
    revisit_positives,
)


def _poses(xyz: np.ndarray) -> np.ndarray:
    P = np.tile(np.eye(4), (len(xyz), 1, 1))
    P[:, :3, 3] = xyz
    return P


def _line_world(extra: list[tuple[float, float]]) -> np.ndarray:
    """Frames 0..59 every 10 m along x (each a distinct place), then the given query frames.

    With exclude=50, query 60+ searches frames < 10+, so placing it near frame k < 10 makes it
    a positive; frames 0..59 themselves have no revisits (all > 5 m from searchable frames).
    """
    base = [(10.0 * j, 0.0) for j in range(60)]
    xy = np.array(base + extra, dtype=np.float64)
    return _poses(np.column_stack([xy, np.zeros(len(xy))]))


# Queries 60..63 revisit frames 0..3 (0.5 m away).
HALF_RIGHT = _line_world([(0.5, 0.0), (10.5, 0.0), (20.5, 0.0), (30.5, 0.0)])


def test_perfect_detector_scores_one():
    curve = precision_recall_curve([60, 61, 62, 63], [0, 1, 2, 3], [0.1, 0.2, 0.3, 0.4], HALF_RIGHT)
    assert curve.num_positives == 4
    assert curve.f1max == pytest.approx(1.0)
    assert curve.ap == pytest.approx(1.0)
    assert curve.recall_at_precision(1.0) == pytest.approx(1.0)


def test_detector_right_on_half_gives_hand_derived_f1max_and_ap():
    # Sorted by distance: TP (0.1), FP (0.2), TP (0.3), FP (0.4); 4 positive queries.
    #   tau=0.1: TP1 FP0 -> P=1,   R=1/4, F1=0.4
    #   tau=0.2: TP1 FP1 -> P=1/2, R=1/4, F1=1/3
    #   tau=0.3: TP2 FP1 -> P=2/3, R=1/2, F1=4/7
    #   tau=0.4: TP2 FP2 -> P=1/2, R=1/2, F1=1/2
    # F1max = 4/7; AP = 1/4*1 + 0*1/2 + 1/4*2/3 + 0*1/2 = 5/12.
    curve = precision_recall_curve([60, 61, 62, 63], [0, 5, 2, 7], [0.1, 0.2, 0.3, 0.4], HALF_RIGHT)
    np.testing.assert_allclose(curve.thresholds, [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(curve.recall, [0.25, 0.25, 0.5, 0.5])
    np.testing.assert_array_equal(curve.true_positives, [1, 1, 2, 2])
    np.testing.assert_array_equal(curve.false_positives, [0, 1, 1, 2])
    assert curve.f1max == pytest.approx(4 / 7)
    assert curve.f1max_threshold == pytest.approx(0.3)
    assert curve.ap == pytest.approx(5 / 12)
    assert curve.recall_at_precision(1.0) == pytest.approx(0.25)


def test_queries_without_revisit_count_as_false_positives_but_not_in_recall():
    # Query 64 is far from everything (no positive) yet reports a match at the smallest
    # distance: an FP. Query 65 revisits frame 4 but reports nothing: an FN at every tau.
    poses = _line_world([(0.5, 0.0), (10.5, 0.0), (20.5, 0.0), (30.5, 0.0), (0.0, 1000.0), (40.5, 0.0)])
    q = [60, 61, 62, 63, 64, 65]
    m = [0, 5, 2, 7, 3, -1]
    d = [0.1, 0.2, 0.3, 0.4, 0.05, np.inf]
    # 5 positives (60..63, 65). Thresholds 0.05, 0.1, 0.2, 0.3, 0.4:
    #   TP 0 1 1 2 2, FP 1 1 2 2 3 -> P 0, 1/2, 1/3, 1/2, 2/5 ; R 0, 1/5, 1/5, 2/5, 2/5
    #   F1 0, 2/7, 1/4, 4/9, 2/5 -> F1max 4/9 ; AP = 1/5*1/2 + 1/5*1/2 = 1/5
    curve = precision_recall_curve(q, m, d, poses)
    assert curve.num_positives == 5
    np.testing.assert_allclose(curve.precision, [0.0, 0.5, 1 / 3, 0.5, 0.4])
    np.testing.assert_allclose(curve.recall, [0.0, 0.2, 0.2, 0.4, 0.4])
    assert curve.f1max == pytest.approx(4 / 9)
    assert curve.ap == pytest.approx(0.2)


def test_frame_missing_from_results_counts_as_undetected_positive():
    poses = _line_world([(0.5, 0.0), (10.5, 0.0), (20.5, 0.0), (30.5, 0.0), (40.5, 0.0)])
    with_null = precision_recall_curve([60, 61, 62, 63, 64], [0, 1, 2, 3, -1], [0.1, 0.2, 0.3, 0.4, np.inf], poses)
    omitted = precision_recall_curve([60, 61, 62, 63], [0, 1, 2, 3], [0.1, 0.2, 0.3, 0.4], poses)
    assert with_null.num_positives == omitted.num_positives == 5
    assert omitted.f1max == pytest.approx(with_null.f1max)
    assert omitted.recall[-1] == pytest.approx(0.8)
    # Restricting the evaluated queries drops 64 from the denominator.
    subset = precision_recall_curve([60, 61, 62, 63], [0, 1, 2, 3], [0.1, 0.2, 0.3, 0.4], poses,
                                    query_set=np.arange(64))
    assert subset.num_positives == 4 and subset.f1max == pytest.approx(1.0)


def test_tied_distances_form_one_threshold():
    curve = precision_recall_curve([60, 61], [0, 5], [0.2, 0.2], HALF_RIGHT, query_set=[60, 61])
    np.testing.assert_allclose(curve.thresholds, [0.2])
    np.testing.assert_array_equal(curve.true_positives, [1])
    np.testing.assert_array_equal(curve.false_positives, [1])


def test_revisit_radius_is_strict():
    poses = _line_world([(5.0, 0.0), (4.999, 0.0)])  # exactly 5 m and just inside from frame 0
    np.testing.assert_array_equal(revisit_positives(poses, [60, 61]), [False, True])


def test_match_outside_exclusion_window_is_rejected():
    # Query 60 may only search frames < 10; frame 55 means the detector used another rule.
    with pytest.raises(ValueError, match="outside its searchable set"):
        precision_recall_curve([60], [55], [0.1], HALF_RIGHT)
    curve = precision_recall_curve([60], [55], [0.1], HALF_RIGHT, check_searchable=False)
    assert curve.false_positives[-1] == 1


def test_no_detections_gives_zero_and_no_positives_gives_nan():
    none = precision_recall_curve([60], [-1], [np.inf], HALF_RIGHT)
    assert none.f1max == 0.0 and none.ap == 0.0
    far = _line_world([(0.0, 1000.0)])
    no_pos = precision_recall_curve([60], [0], [0.1], far)
    assert no_pos.num_positives == 0 and np.isnan(no_pos.f1max) and np.isnan(no_pos.ap)


def test_chunked_positives_match_unchunked(monkeypatch):
    rng = np.random.default_rng(3)
    poses = _poses(rng.uniform(0, 60, size=(300, 3)) * [1, 1, 0])
    full = revisit_positives(poses)
    monkeypatch.setattr(pr, "_CHUNK_ELEMENTS", 1000)  # forces ~100 chunks
    np.testing.assert_array_equal(revisit_positives(poses), full)
    assert full.any() and not full.all()


def _two_robots() -> tuple[np.ndarray, np.ndarray]:
    # Robot A: frames 0..9 every 10 m. Robot B: frames 10..19; 10..14 revisit A's 0..4
    # (0.5 m aside), 15..19 explore new ground.
    a = [(10.0 * k, 0.0) for k in range(10)]
    b = [(10.0 * k, 0.5) for k in range(5)] + [(10.0 * k, 500.0) for k in range(5)]
    xy = np.array(a + b)
    return _poses(np.column_stack([xy, np.zeros(20)])), np.array(["a"] * 10 + ["b"] * 10)


def test_multi_robot_positives_come_from_other_robots_frames():
    poses, robots = _two_robots()
    rule = other_robots(robots)
    q = np.arange(10, 20)
    np.testing.assert_array_equal(revisit_positives(poses, q, searchable=rule), [True] * 5 + [False] * 5)
    # B's queries: 10..14 right, 15 wrongly matched to A's frame 0.
    curve = precision_recall_curve([10, 11, 12, 13, 14, 15], [0, 1, 2, 3, 4, 0],
                                   [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], poses, searchable=rule, query_set=q)
    assert curve.num_positives == 5
    assert curve.f1max == pytest.approx(1.0) and curve.ap == pytest.approx(1.0)
    assert curve.precision[-1] == pytest.approx(5 / 6)
    # A match to the robot's own frame is outside the searchable set.
    with pytest.raises(ValueError, match="outside its searchable set"):
        precision_recall_curve([15], [12], [0.1], poses, searchable=rule, query_set=q)


def test_causal_multi_robot_rule_combines_masks():
    poses, robots = _two_robots()
    rule = all_of(other_robots(robots), previous_frames(0))  # other robots' frames, received earlier
    positives = revisit_positives(poses, searchable=rule)
    # A's frames come first, so only B's revisits are positives.
    np.testing.assert_array_equal(np.flatnonzero(positives), [10, 11, 12, 13, 14])
    mask = rule(np.arange(20), 20)
    positives_from_array = revisit_positives(poses, searchable=mask)
    np.testing.assert_array_equal(positives_from_array, positives)


def test_loop_results_and_array_api_agree():
    results = [LoopResult(60, 0, 0.1), LoopResult(61, 5, 0.2), LoopResult(62, 2, 0.3), LoopResult(63, None, np.inf)]
    curve = evaluate_loop_results(results, HALF_RIGHT)
    ref = precision_recall_curve([60, 61, 62, 63], [0, 5, 2, -1], [0.1, 0.2, 0.3, np.inf], HALF_RIGHT)
    np.testing.assert_allclose(curve.precision, ref.precision)
    np.testing.assert_allclose(curve.recall, ref.recall)
    assert curve.summary()["num_predictions"] == 3


def test_f1_max_and_ap_functions_on_raw_curves():
    assert f1_max(np.array([1.0, 0.5]), np.array([0.5, 1.0])) == pytest.approx(2 / 3)
    assert average_precision(np.array([1.0, 0.5]), np.array([0.5, 1.0])) == pytest.approx(0.75)
    assert f1_max(np.array([]), np.array([])) == 0.0
