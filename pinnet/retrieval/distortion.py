"""How much a compression setting distorts the paper distance, on synthetic descriptors.

F1-max on real data needs the trained network; until then this measures, for each setting,
against fp32 with every keypoint (what the describer emits):

* ``spearman``: rank correlation of d(P, Q) over all (query, database) pairs;
* ``top1_agree``: fraction of revisit queries whose best match is the same as with fp32;
* ``f1max``: F1-max of top-1 place recognition on the synthetic world (queries are revisits
  of stored places, positives, and views of new places, negatives); ``f1max - f1max(fp32)``
  is the synthetic stand-in for the downstream acceptance criterion (within 0.005).

The query is capped to the same ``max_keypoints`` and kept fp32 (it is compared with the
de-quantised database side, as :class:`~pinnet.retrieval.database.DescriptorDatabase` does).
Codecs are fitted on scans of places that are neither stored nor queried.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pinnet.description import Description
from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec
from pinnet.retrieval.distance import PAPER_S, batched_scan_distances
from pinnet.retrieval.rerank import QueryProjection, rerank
from pinnet.retrieval.synthetic import SyntheticWorld

__all__ = ["DistortionRow", "f1_max_top1", "distance_matrix", "compressed_distance_matrix",
           "measure_distortion", "distortion_report"]


@dataclass(frozen=True)
class DistortionRow:
    name: str
    bytes_per_keyframe: int
    spearman: float
    top1_agree: float
    f1max: float
    f1max_delta: float   # f1max - f1max of the fp32 reference


def f1_max_top1(distance: np.ndarray, correct: np.ndarray, positive: np.ndarray) -> float:
    """F1-max of top-1 predictions: distance (q,) of each query's best match, correct (q,) whether
    that match is a true revisit, positive (q,) whether the query has one. Exact threshold sweep."""
    order = np.argsort(distance, kind="stable")
    tp = np.cumsum(correct[order])
    fp = np.cumsum(~correct[order])
    npos = max(int(positive.sum()), 1)
    p, r = tp / np.maximum(tp + fp, 1), tp / npos
    f1 = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    return float(f1.max()) if len(f1) else 0.0


def _padded(rows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n_max = max(len(r) for r in rows)
    out = np.zeros((len(rows), n_max) + rows[0].shape[1:], rows[0].dtype)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out, np.array([len(r) for r in rows])


def distance_matrix(queries: list[np.ndarray], database: list[np.ndarray], s: int = PAPER_S) -> np.ndarray:
    """(q, n) exact paper distances between fp32 descriptor sets."""
    g, counts = _padded(database)
    return np.stack([batched_scan_distances(q, g, counts, s).distance for q in queries])


def compressed_distance_matrix(codec: KeyframeCodec, queries: list[np.ndarray],
                               database: list[Description], s: int = PAPER_S,
                               error_weight: float = 1.0) -> np.ndarray:
    """(q, n) distances as the database computes them: stored side encoded by ``codec``,
    queries capped and full precision (:func:`~pinnet.retrieval.rerank.rerank`)."""
    codes, counts = _padded([codec.encode(d).descriptors for d in database])
    return np.stack([rerank(codec, QueryProjection(codec, q), codes, counts, s, error_weight=error_weight).distance
                     for q in queries])


def _rank(x: np.ndarray) -> np.ndarray:
    r = np.empty(len(x), np.float64)
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def measure_distortion(database: list[Description], queries: list[Description], truth: np.ndarray,
                       settings: Mapping[str, CompressionConfig | KeyframeCodec], fit_sample: np.ndarray | None = None,
                       s: int = PAPER_S, error_weight: float = 1.0) -> tuple[DistortionRow, list[DistortionRow]]:
    """Distortion of any keyframes (synthetic or a real describer's output): ``truth[q]`` is the
    database index of query q's true revisit, or -1 for a query without one. Settings are
    configs (fitted here on ``fit_sample`` descriptors when they need it) or fitted codecs."""
    truth = np.asarray(truth)
    positive = truth >= 0
    dim = database[0].descriptors.shape[1]
    k_max = max(len(d) for d in database)

    def row(name: str, dmat: np.ndarray, nbytes: int, ref: np.ndarray | None, ref_f1: float) -> DistortionRow:
        best = dmat.argmin(1)
        f1 = f1_max_top1(dmat[np.arange(len(best)), best], best == truth, positive)
        if ref is None:
            return DistortionRow(name, nbytes, 1.0, 1.0, f1, 0.0)
        rho = float(np.corrcoef(_rank(dmat.ravel()), _rank(ref.ravel()))[0, 1])
        agree = float((best == ref.argmin(1))[positive].mean()) if positive.any() else 1.0
        return DistortionRow(name, nbytes, rho, agree, f1, f1 - ref_f1)

    ref = distance_matrix([q.descriptors for q in queries], [d.descriptors for d in database], s)
    fp32_bytes = CompressionConfig(None, "fp32", keypoints="fp32", scores="fp32").bytes_per_keyframe(dim, k_max)
    ref_row = row("fp32, all keypoints", ref, fp32_bytes, None, 0.0)
    rows = []
    for name, setting in settings.items():
        if isinstance(setting, KeyframeCodec):
            codec, cfg = setting, setting.config
        else:
            cfg = setting
            if cfg.needs_fit and fit_sample is None:
                raise ValueError(f"setting {name!r} needs fitting: pass fit_sample")
            codec = KeyframeCodec.fit(cfg, fit_sample) if cfg.needs_fit else KeyframeCodec(cfg, dim)
        qs = [codec.cap(q).descriptors for q in queries]
        dmat = compressed_distance_matrix(codec, qs, database, s, error_weight)
        rows.append(row(name, dmat, cfg.bytes_per_keyframe(dim, k_max), ref, ref_row.f1max))
    return ref_row, rows


def distortion_report(world: SyntheticWorld, settings: Mapping[str, CompressionConfig | KeyframeCodec], *,
                      stored: int = 100, revisits: int = 50, new_places: int = 50, fit_scans: int = 40,
                      s: int = PAPER_S, error_weight: float = 1.0) -> tuple[DistortionRow, list[DistortionRow]]:
    """:func:`measure_distortion` on the synthetic world: ``stored`` places, ``revisits`` of them
    queried with another view, plus ``new_places`` queries without a match; codecs that need
    fitting are fitted on scans of ``fit_scans`` other places."""
    database = [world.scan(p, 0) for p in range(stored)]
    queries = [world.scan(p, 1) for p in range(revisits)] + [world.scan(stored + p, 1) for p in range(new_places)]
    truth = np.where(np.arange(len(queries)) < revisits, np.arange(len(queries)), -1)
    needs_fit = any(not isinstance(v, KeyframeCodec) and v.needs_fit for v in settings.values())
    fit_sample = (np.concatenate([world.scan(10_000_000 + p, 0).descriptors for p in range(fit_scans)])
                  if needs_fit and fit_scans > 0 else None)
    return measure_distortion(database, queries, truth, settings, fit_sample, s, error_weight)
