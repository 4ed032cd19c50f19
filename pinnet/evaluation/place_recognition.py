"""Place-recognition (loop-closure detection) metrics: precision-recall curve, F1-max, AP.

Protocol (the paper's Sec. IV-B, DESIGN.md "Metrics")
-----------------------------------------------------
Each query frame ``i`` reports at most one prediction: its best match ``j`` and a distance
``d`` (lower = more similar). Ground truth is the translation distance between GT poses.

* Searchable set of query ``i``: by default the frames ``j < i - exclude`` (``exclude=50``),
  the same rule the detector uses. Any other rule (multi-robot: other robots' frames) is given
  as a *searchable* mask or function, see :func:`previous_frames`, :func:`other_robots`.
* Positive query: some searchable frame lies strictly closer than ``radius`` (5 m) to it
  ("less than 5 m" in the paper).
* At threshold ``tau`` a prediction with ``d <= tau`` is a *detection*.
  TP = detection whose match lies closer than ``radius``; FP = any other detection (including
  a wrong match on a positive query); FN = positive query that is not a TP at ``tau``.
* precision = TP / (TP + FP); recall = TP / (number of positive queries).
* The curve is evaluated at every distinct finite distance of a prediction, so it is exact
  (no threshold grid). F1-max = max over thresholds of 2PR / (P + R).
  AP = sum_k (R_k - R_{k-1}) * P_k with R_0 = 0: the step-wise (non-interpolated) area, the
  same estimator as scikit-learn's ``average_precision_score``.
* Every frame is a query (the paper: "for each point cloud ..."); a frame missing from the
  results counts as "no prediction", so a tool that skips frames cannot inflate recall. Pass
  ``query_set`` to evaluate a subset (e.g. keyframes, or one robot's frames).

How this relates to common KITTI loop-closure evaluations
---------------------------------------------------------
LoGG3D-Net-style scripts (also used for OverlapTransformer/SC numbers by several papers) do
the same top-1, threshold-sweep evaluation but differ in details that change the numbers:

* they call a detection a TP when the match is within 3 m, and an FP only when it is further
  than 20 m; matches between 3 and 20 m are ignored. Here: one radius, no ignore band.
* they count an FN only for a revisit query with *no* detection, so a revisit query with a
  wrong detection lowers precision but not recall (recall = TP / (TP + FN) with that FN).
  Here a positive query that is not a TP is always an FN: recall = TP / #positives, which is
  lower or equal.
* they exclude recent frames by time (30 s) and sweep a fixed grid of thresholds
  (``np.linspace``) with ``d < tau``; here frames are excluded by count, and the sweep uses
  every distinct distance with ``d <= tau`` (a fine grid converges to the same curve).
* OverlapNet/OverlapTransformer's own KITTI scripts, as far as we know, label revisits by
  ground-truth scan overlap rather than distance and use scikit-learn's PR curve (whose AP
  estimator is the one used here, but whose recall has only the detected queries' labels).

Use ``radius=3`` and the matching exclusion to approach those numbers; the ignore band and
their recall definition are deliberately not reproduced.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Union

import numpy as np

from pinnet.evaluation._se3 import positions_from_poses

if TYPE_CHECKING:
    from pinnet.evaluation.results_io import LoopResult

__all__ = [
    "SearchableFn",
    "Searchable",
    "previous_frames",
    "other_robots",
    "same_robot",
    "all_of",
    "any_of",
    "positions_from_poses",
    "revisit_positives",
    "PRCurve",
    "precision_recall_curve",
    "evaluate_loop_results",
    "f1_max",
    "average_precision",
]

# fn(query_indices (q,), num_frames) -> bool mask (q, num_frames): which frames query may match.
SearchableFn = Callable[[np.ndarray, int], np.ndarray]
# ... or a precomputed (num_frames, num_frames) boolean array, row = query.
Searchable = Union[SearchableFn, np.ndarray]

DEFAULT_RADIUS_M = 5.0
DEFAULT_EXCLUDE = 50
# Bound the (chunk, num_frames) temporaries to ~4M elements (~32 MB of float64).
_CHUNK_ELEMENTS = 4_000_000


def previous_frames(exclude: int = DEFAULT_EXCLUDE) -> SearchableFn:
    """Frames ``j < i - exclude`` (the single-sequence detector's rule)."""
    if exclude < 0:
        raise ValueError(f"exclude must be >= 0, got {exclude}")

    def mask(queries: np.ndarray, num_frames: int) -> np.ndarray:
        return np.arange(num_frames)[None, :] < (queries[:, None] - exclude)

    return mask


def other_robots(robot_ids: Sequence[object] | np.ndarray) -> SearchableFn:
    """Frames recorded by a different robot (frames of all robots concatenated, one id each)."""
    ids = _robot_codes(robot_ids)

    def mask(queries: np.ndarray, num_frames: int) -> np.ndarray:
        _check_len(ids, num_frames)
        return ids[None, :] != ids[queries][:, None]

    return mask


def same_robot(robot_ids: Sequence[object] | np.ndarray) -> SearchableFn:
    """Frames recorded by the same robot (combine with :func:`previous_frames` via :func:`all_of`)."""
    ids = _robot_codes(robot_ids)

    def mask(queries: np.ndarray, num_frames: int) -> np.ndarray:
        _check_len(ids, num_frames)
        return ids[None, :] == ids[queries][:, None]

    return mask


def all_of(*rules: Searchable) -> SearchableFn:
    """Frames allowed by every rule (logical AND)."""
    if not rules:
        raise ValueError("all_of needs at least one rule")

    def mask(queries: np.ndarray, num_frames: int) -> np.ndarray:
        out = _mask_rows(rules[0], queries, num_frames).copy()
        for rule in rules[1:]:
            out &= _mask_rows(rule, queries, num_frames)
        return out

    return mask


def any_of(*rules: Searchable) -> SearchableFn:
    """Frames allowed by at least one rule (logical OR)."""
    if not rules:
        raise ValueError("any_of needs at least one rule")

    def mask(queries: np.ndarray, num_frames: int) -> np.ndarray:
        out = _mask_rows(rules[0], queries, num_frames).copy()
        for rule in rules[1:]:
            out |= _mask_rows(rule, queries, num_frames)
        return out

    return mask


def _robot_codes(robot_ids: Sequence[object] | np.ndarray) -> np.ndarray:
    # Map arbitrary labels (strings, ints) to integer codes so masks are plain comparisons.
    _, codes = np.unique(np.asarray(robot_ids), return_inverse=True)
    return codes.reshape(-1)


def _check_len(ids: np.ndarray, num_frames: int) -> None:
    if len(ids) != num_frames:
        raise ValueError(f"robot_ids has {len(ids)} entries but there are {num_frames} frames")


def _mask_rows(rule: Searchable, queries: np.ndarray, num_frames: int) -> np.ndarray:
    if callable(rule):
        m = np.asarray(rule(queries, num_frames), dtype=bool)
    else:
        full = np.asarray(rule, dtype=bool)
        if full.shape != (num_frames, num_frames):
            raise ValueError(f"searchable mask must be ({num_frames}, {num_frames}), got {full.shape}")
        m = full[queries]
    if m.shape != (len(queries), num_frames):
        raise ValueError(f"searchable rule returned shape {m.shape}, expected {(len(queries), num_frames)}")
    return m


def _chunk_step(n_cols: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, n_cols))


def _sq_dist_rows(pos: np.ndarray, rows: np.ndarray) -> np.ndarray:
    # Accumulate per axis: avoids a (chunk, N, 3) temporary and the cancellation of the
    # |a|^2 + |b|^2 - 2ab trick far from the origin.
    d2 = np.zeros((len(rows), len(pos)))
    for k in range(pos.shape[1]):
        diff = pos[rows, k][:, None] - pos[None, :, k]
        d2 += diff * diff
    return d2


def revisit_positives(
    poses: np.ndarray,
    queries: np.ndarray | None = None,
    *,
    searchable: Searchable | None = None,
    radius: float = DEFAULT_RADIUS_M,
) -> np.ndarray:
    """Bool per query: does a searchable frame lie closer than ``radius`` to it?

    ``queries`` defaults to every frame; ``searchable`` defaults to ``previous_frames(50)``.
    """
    pos = positions_from_poses(poses)
    n = len(pos)
    q = np.arange(n) if queries is None else _as_indices(queries, n, "queries")
    rule = previous_frames() if searchable is None else searchable
    out = np.zeros(len(q), dtype=bool)
    r2 = float(radius) ** 2
    step = _chunk_step(n)
    for s in range(0, len(q), step):
        rows = q[s : s + step]
        near = _sq_dist_rows(pos, rows) < r2
        out[s : s + step] = np.any(near & _mask_rows(rule, rows, n), axis=1)
    return out


def _as_indices(values: object, n: int, name: str, *, allow_missing: bool = False) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.mod(a, 1) == 0):
            raise ValueError(f"{name} must be integer frame indices")
    a = a.astype(np.int64)
    lo = -1 if allow_missing else 0
    bad = (a < lo) | (a >= n)
    if np.any(bad):
        raise ValueError(f"{name} has index {a[bad][0]} outside [0, {n}) for {n} frames")
    return a


@dataclass(frozen=True)
class PRCurve:
    """An exact precision-recall curve over distance thresholds (ascending).

    ``thresholds[k]`` is a distance tau; ``precision[k]``/``recall[k]`` are for detections
    ``d <= tau``. ``true_positives``/``false_positives`` are the counts behind them.
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    true_positives: np.ndarray
    false_positives: np.ndarray
    num_positives: int
    num_queries: int
    radius: float

    @property
    def f1(self) -> np.ndarray:
        denom = self.precision + self.recall
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(denom > 0, 2 * self.precision * self.recall / np.where(denom > 0, denom, 1), 0.0)

    @property
    def f1max(self) -> float:
        return f1_max(self.precision, self.recall)

    @property
    def f1max_index(self) -> int | None:
        """Index of the (first, i.e. strictest) threshold reaching F1-max; None if undefined."""
        return int(np.argmax(self.f1)) if len(self.thresholds) and self.num_positives else None

    @property
    def f1max_threshold(self) -> float:
        k = self.f1max_index
        return float("nan") if k is None else float(self.thresholds[k])

    @property
    def ap(self) -> float:
        return average_precision(self.precision, self.recall)

    def recall_at_precision(self, min_precision: float = 1.0) -> float:
        """Highest recall among thresholds whose precision is >= ``min_precision`` (0 if none)."""
        ok = self.precision >= min_precision
        return float(self.recall[ok].max()) if np.any(ok) else 0.0

    @property
    def num_predictions(self) -> int:
        """Predictions with a finite distance (detected at the loosest threshold)."""
        return int(self.true_positives[-1] + self.false_positives[-1]) if len(self.thresholds) else 0

    def summary(self) -> dict[str, float | int]:
        k = self.f1max_index
        return {
            "f1max": self.f1max,
            "ap": self.ap,
            "threshold_at_f1max": self.f1max_threshold,
            "precision_at_f1max": float("nan") if k is None else float(self.precision[k]),
            "recall_at_f1max": float("nan") if k is None else float(self.recall[k]),
            "recall_at_100_precision": self.recall_at_precision(1.0),
            "num_queries": self.num_queries,
            "num_positives": self.num_positives,
            "num_predictions": self.num_predictions,
            "radius_m": self.radius,
        }


def f1_max(precision: np.ndarray, recall: np.ndarray) -> float:
    """max_k 2 P_k R_k / (P_k + R_k); 0 for an empty curve; NaN if there are no positives."""
    p = np.asarray(precision, dtype=np.float64)
    r = np.asarray(recall, dtype=np.float64)
    if p.size == 0:
        return 0.0
    if np.all(np.isnan(r)):
        return float("nan")
    denom = p + r
    f1 = np.where(denom > 0, 2 * p * r / np.where(denom > 0, denom, 1), 0.0)
    return float(np.max(f1))


def average_precision(precision: np.ndarray, recall: np.ndarray) -> float:
    """Step-wise AP: sum_k (R_k - R_{k-1}) P_k, R_0 = 0, over a curve ordered by threshold."""
    p = np.asarray(precision, dtype=np.float64)
    r = np.asarray(recall, dtype=np.float64)
    if p.size == 0:
        return 0.0
    if np.all(np.isnan(r)):
        return float("nan")
    dr = np.diff(r, prepend=0.0)
    return float(np.sum(dr * p))


def precision_recall_curve(
    queries: np.ndarray,
    matches: np.ndarray,
    distances: np.ndarray,
    poses: np.ndarray,
    *,
    searchable: Searchable | None = None,
    radius: float = DEFAULT_RADIUS_M,
    query_set: np.ndarray | None = None,
    check_searchable: bool = True,
) -> PRCurve:
    """The exact precision-recall curve of top-1 loop predictions (protocol: module docstring).

    Args:
        queries: (Q,) query frame indices, unique.
        matches: (Q,) best-match frame per query, ``-1`` for none.
        distances: (Q,) distance of that match (lower = more similar); ignored where
            ``matches == -1``; +inf means "never detected".
        poses: GT poses (N, 4, 4) / (N, 3, 4) or positions (N, 3), all in one frame.
        searchable: which frames each query may match; default ``previous_frames(50)``.
        radius: revisit radius in metres (strict ``<``).
        query_set: frames evaluated as queries (default: all N). Frames in it without a
            result count as "no prediction"; a result for a frame outside it is an error.
        check_searchable: raise if a prediction matches a frame outside its searchable set;
            catches a detector run with a different ``--exclude`` than the evaluation, which
            would otherwise inflate precision with trivial neighbouring-frame matches.
    """
    pos = positions_from_poses(poses)
    n = len(pos)
    q = _as_indices(queries, n, "queries")
    m = _as_indices(matches, n, "matches", allow_missing=True)
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    if not (len(q) == len(m) == len(d)):
        raise ValueError(f"queries, matches, distances differ in length: {len(q)}, {len(m)}, {len(d)}")
    if len(np.unique(q)) != len(q):
        raise ValueError("queries must be unique (one prediction per query)")
    has = m >= 0
    if np.any(np.isnan(d[has])):
        raise ValueError(f"distance is NaN for query {q[has & np.isnan(d)][0]}")
    rule = previous_frames() if searchable is None else searchable

    qs = np.arange(n) if query_set is None else np.unique(_as_indices(query_set, n, "query_set"))
    outside = ~np.isin(q, qs)
    if np.any(outside):
        raise ValueError(f"result for query {q[outside][0]}, which is not in query_set")
    positives = revisit_positives(pos, qs, searchable=rule, radius=radius)

    if check_searchable and np.any(has):
        qh, mh = q[has], m[has]
        ok = np.empty(len(qh), dtype=bool)
        step = _chunk_step(n)
        for s in range(0, len(qh), step):
            rows = _mask_rows(rule, qh[s : s + step], n)
            ok[s : s + step] = rows[np.arange(len(rows)), mh[s : s + step]]
        if not np.all(ok):
            k = int(np.flatnonzero(~ok)[0])
            raise ValueError(
                f"query {qh[k]} matched frame {mh[k]}, which is outside its searchable set "
                "(detector run with a different exclusion rule?); pass check_searchable=False to allow"
            )

    # Predictions that can become detections at some finite threshold.
    det = has & np.isfinite(d)
    dq, dm, dd = q[det], m[det], d[det]
    gap = pos[dq] - pos[dm]
    is_tp = np.einsum("ij,ij->i", gap, gap) < float(radius) ** 2

    order = np.argsort(dd, kind="stable")
    dd, is_tp = dd[order], is_tp[order]
    thresholds = np.unique(dd)
    # Counts at tau include every tied prediction: take the last index of each tie group.
    last = np.searchsorted(dd, thresholds, side="right") - 1
    tp = np.cumsum(is_tp)[last] if len(dd) else np.zeros(0, dtype=np.int64)
    fp = np.cumsum(~is_tp)[last] if len(dd) else np.zeros(0, dtype=np.int64)
    num_pos = int(positives.sum())
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / num_pos if num_pos > 0 else np.full(len(tp), np.nan)
    return PRCurve(
        thresholds=thresholds,
        precision=precision.astype(np.float64),
        recall=np.asarray(recall, dtype=np.float64),
        true_positives=tp.astype(np.int64),
        false_positives=fp.astype(np.int64),
        num_positives=num_pos,
        num_queries=len(qs),
        radius=float(radius),
    )


def evaluate_loop_results(
    results: Sequence["LoopResult"],
    poses: np.ndarray,
    *,
    searchable: Searchable | None = None,
    radius: float = DEFAULT_RADIUS_M,
    query_set: np.ndarray | None = None,
    check_searchable: bool = True,
) -> PRCurve:
    """:func:`precision_recall_curve` for results read with :func:`read_loop_results`."""
    from pinnet.evaluation.results_io import loop_results_to_arrays

    q, m, d = loop_results_to_arrays(results)
    return precision_recall_curve(
        q, m, d, poses, searchable=searchable, radius=radius, query_set=query_set,
        check_searchable=check_searchable,
    )
