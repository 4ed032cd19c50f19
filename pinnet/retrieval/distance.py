"""The paper's inter-scan distance (Sec. III-D, Eq. 4), exact and batched over candidates.

    D_ij = ||f_i - g_j||_2,   d(P, Q) = mean of the s smallest entries of D   (s = 256)

The s entries are taken over the whole (m, n) matrix, not per row: one query keypoint may
appear in several pairs. Their index pairs are the initial correspondences that registration
reuses (SVD on the matched keypoints), so they are returned with the distance.

When m * n < s the mean is over all m * n entries (a scan with very few keypoints is still
comparable; the alternative, an infinite distance, would silently drop it).

Implementation: ``||f||^2 + ||g||^2 - 2 f.g`` as one batched matmul of augmented vectors over
all candidates (norms are not assumed to be 1: de-quantised descriptors are only
approximately unit), then the s smallest squared distances per candidate
(:func:`smallest_entries`, exact), and a square root of the s selected entries only. Padded
candidate rows (candidates with fewer keypoints than the widest one) get a huge squared
distance and are never selected while real pairs remain.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

__all__ = ["PAPER_S", "Precision", "BatchDistances", "scan_distance", "batched_scan_distances", "smallest_entries"]

PAPER_S = 256  # Sec. IV-A: "We set s = 256"


@dataclass(frozen=True)
class BatchDistances:
    """Result of :func:`batched_scan_distances` for C candidates."""

    distance: np.ndarray        # (C,) float32, d(P, Q_c); +inf for a candidate with no keypoints
    pairs: np.ndarray           # (C, s, 2) int64 (query row, candidate row), ascending distance
    pair_distances: np.ndarray  # (C, s) float32 ascending; +inf where fewer than s pairs exist
    num_pairs: np.ndarray       # (C,) int64, min(s, m * n_c)


def _as_tensor(a: np.ndarray | torch.Tensor) -> torch.Tensor:
    t = a if isinstance(a, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(a))
    return t.to(torch.float32)


def smallest_entries(d2: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest entries of each (m, n) matrix in d2 (C, m, n), ascending, with their flat
    indices: exactly ``torch.topk(d2.reshape(C, -1), k, largest=False)`` (up to tie order).

    Prefilter: every row minimum is an entry, so the k-th smallest row minimum bounds the
    k-th smallest entry from above; only entries at or below that bound (typically a few k,
    against m * n = 147k at K = 384) go through topk. Measured single-threaded, C = 16,
    m = n = 384: 3-4 ms against ~10 ms for topk over all entries.
    """
    c, m, n = d2.shape
    flat = d2.reshape(c, m * n)
    axis = 2 if m >= k else 1 if n >= k else 0
    if axis == 0 or m * n <= 8 * k:
        return torch.topk(flat, k, dim=1, largest=False, sorted=True)
    tau = torch.kthvalue(d2.amin(dim=axis), k, dim=1).values          # (C,)
    cand, col = (flat <= tau[:, None]).nonzero(as_tuple=True)           # row-major: grouped by candidate
    cnt = torch.bincount(cand, minlength=c)                              # (a bool .sum(1) costs 6 ms here)
    width = int(cnt.max())
    if width > (m * n) // 4:                                             # bound too loose: plain topk
        return torch.topk(flat, k, dim=1, largest=False, sorted=True)
    start = torch.cumsum(cnt, 0) - cnt
    pos = torch.arange(len(cand)) - start[cand]
    buf_v = torch.full((c, width), float("inf"))
    buf_i = torch.zeros((c, width), dtype=torch.long)
    buf_v[cand, pos] = flat[cand, col]
    buf_i[cand, pos] = col
    v, j = torch.topk(buf_v, k, dim=1, largest=False, sorted=True)
    return v, torch.gather(buf_i, 1, j)


Precision = Literal["float32", "bfloat16"]
_PAD = 1e30  # squared distance of a padded candidate row: larger than any real one, finite


def _augmented(f: torch.Tensor, g: torch.Tensor, row_offset: torch.Tensor | None,
               col_offset: torch.Tensor | None, valid: torch.Tensor | None,
               dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """[-2 f, |f|^2 + row_offset, 1] and [g, 1, |g|^2 + col_offset], zero-padded to a multiple of
    16 columns: one matmul then gives every squared distance, norms and offsets included, with
    no extra (C, m, n) pass (measured: 16 x 384 x 384 x 256, the two broadcast adds of a
    separate norm term cost ~3 ms next to a ~17 ms fp32 matmul). The -2 sits on the query
    side so the C * n candidate rows are copied once, straight into ``dtype``."""
    m, d = f.shape
    c, n, _ = g.shape
    width = -(-(d + 2) // 16) * 16
    fa = torch.zeros((m, width), dtype=dtype)
    ga = torch.zeros((c, n, width), dtype=dtype)
    fa[:, :d] = f * -2.0
    fa[:, d] = (f * f).sum(1) + (0.0 if row_offset is None else row_offset)
    fa[:, d + 1] = 1.0
    gsq = (g * g).sum(2) + (0.0 if col_offset is None else col_offset)
    ga[:, :, :d] = g
    ga[:, :, d] = 1.0
    ga[:, :, d + 1] = gsq if valid is None else torch.where(valid, gsq, torch.full_like(gsq, _PAD))
    return fa, ga


def batched_scan_distances(
    query: np.ndarray | torch.Tensor,
    candidates: np.ndarray | torch.Tensor,
    counts: np.ndarray | None = None,
    s: int = PAPER_S,
    row_offset: np.ndarray | None = None,
    col_offset: np.ndarray | None = None,
    precision: Precision = "float32",
) -> BatchDistances:
    """d(P, Q_c) for one query (m, D) against C candidates (C, n, D).

    ``counts[c]`` is how many leading rows of ``candidates[c]`` are real keypoints (the rest is
    padding); ``None`` means all n rows are real. ``row_offset`` (m,) and ``col_offset``
    (C, n), when given, are added to the squared distances of that query / candidate row
    before the selection (clamped at 0 after): the dropped-dimension residual of the query
    and the quantisation-error correction of compressed candidates, see
    :meth:`~pinnet.retrieval.compression.KeyframeCodec.decode_coded`. Without them this is
    the exact paper distance. ``precision="bfloat16"`` runs the matmul in bf16 (fp32
    accumulation, ~0.4 % relative error on each squared distance; 2x faster on CPUs with
    AVX512-BF16) -- far below the error of PQ codes, not for exact comparisons.
    """
    f = _as_tensor(query)
    g = _as_tensor(candidates)
    if f.ndim != 2 or g.ndim != 3 or g.shape[2] != f.shape[1]:
        raise ValueError(f"query must be (m, D) and candidates (C, n, D); got {tuple(f.shape)}, "
                         f"{tuple(g.shape)}")
    m, n, c = f.shape[0], g.shape[1], g.shape[0]
    cnt = np.full(c, n, np.int64) if counts is None else np.asarray(counts, np.int64)
    k = min(s, m * n)
    if c == 0 or k == 0:
        return BatchDistances(np.full(c, np.inf, np.float32), np.zeros((c, 0, 2), np.int64),
                              np.zeros((c, 0), np.float32), np.zeros(c, np.int64))
    valid = None if (cnt >= n).all() else torch.from_numpy(np.arange(n)[None, :] < cnt[:, None])
    dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if precision not in dtypes:
        raise ValueError(f"unknown precision {precision!r}")
    fa, ga = _augmented(f, g, None if row_offset is None else _as_tensor(row_offset),
                        None if col_offset is None else _as_tensor(col_offset), valid, dtypes[precision])
    # (C, m, n) squared distances; selection in fp32 (measured: 4.2 ms against 5.7-9 ms on bf16,
    # while the bf16 matmul itself takes 6.6-7.5 ms against 17-18 ms in fp32)
    d2 = torch.matmul(fa, ga.transpose(1, 2)).to(torch.float32)
    vals, flat = smallest_entries(d2, k)
    num_pairs = np.minimum(k, m * cnt)
    dist = vals.clamp_min_(0.0).sqrt_().numpy()
    finite = np.arange(k)[None, :] < num_pairs[:, None]
    dist = np.where(finite, dist, np.inf).astype(np.float32)
    flat = flat.numpy()
    pairs = np.stack([flat // n, flat % n], axis=2)
    total = np.where(finite, dist, 0.0).sum(1, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(num_pairs > 0, total / np.maximum(num_pairs, 1), np.inf).astype(np.float32)
    return BatchDistances(mean, pairs, dist, num_pairs)


def scan_distance(f: np.ndarray, g: np.ndarray, s: int = PAPER_S) -> tuple[float, np.ndarray]:
    """d(P, Q) between descriptor sets f (m, D) and g (n, D), and its (s, 2) index pairs."""
    out = batched_scan_distances(f, np.asarray(g)[None], None, s)
    return float(out.distance[0]), out.pairs[0]
