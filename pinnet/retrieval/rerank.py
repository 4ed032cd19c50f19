"""Re-ranking a shortlist with the paper distance, directly on compressed candidates.

The query stays full precision and is projected once into the codec's coded space; the
candidates are de-quantised there (a gather for PQ, a cast for fp16 / int8), and

    D_ij^2 = ||y_i - y^_j||^2 + residual_i - w * err_j^2

(residual: what a PCA drops from the query, 0 otherwise; err: the stored quantisation error,
0 without error correction; w: ``error_weight``) goes through one batched matmul and top-s selection
(:func:`~pinnet.retrieval.distance.batched_scan_distances`). With fp32 / fp16 / int8 and no
projection this is the paper distance on the de-quantised descriptors.
"""

from __future__ import annotations

import numpy as np

from pinnet.retrieval.compression import KeyframeCodec
from pinnet.retrieval.distance import PAPER_S, BatchDistances, Precision, batched_scan_distances

__all__ = ["QueryProjection", "project_query", "rerank"]


class QueryProjection:
    """A query's descriptors in a codec's coded space, computed once per query."""

    def __init__(self, codec: KeyframeCodec, descriptors: np.ndarray) -> None:
        self.y, self.residual = codec.project(descriptors)


def project_query(codec: KeyframeCodec, descriptors: np.ndarray) -> QueryProjection:
    return QueryProjection(codec, descriptors)


def rerank(codec: KeyframeCodec, query: QueryProjection, codes: np.ndarray, counts: np.ndarray,
           s: int = PAPER_S, batch: int = 32, precision: Precision = "float32",
           error_weight: float = 1.0) -> BatchDistances:
    """Paper distances from one query to C stored keyframes: codes (C, K, descriptor_bytes),
    counts (C,). Candidates go through the matmul ``batch`` at a time (C * m * K * 4 bytes).
    ``error_weight`` scales the stored quantisation error subtracted from squared distances
    (1 = the unbiased correction for true matches, see DatabaseConfig)."""
    parts = []
    for c0 in range(0, max(len(codes), 1), batch):
        y, err2 = codec.decode_coded(codes[c0:c0 + batch])
        parts.append(batched_scan_distances(query.y, y, counts[c0:c0 + batch], s, query.residual,
                                            None if err2 is None else -error_weight * err2, precision))
    if len(parts) == 1:
        return parts[0]
    return BatchDistances(*(np.concatenate([getattr(p, f) for p in parts])
                            for f in ("distance", "pairs", "pair_distances", "num_pairs")))
