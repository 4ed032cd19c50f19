"""A compact global key per keyframe, pooled from its local descriptors, to shortlist candidates.

The key only has to put the true revisit into a short list; the paper's local distance
d(P, Q) re-ranks that list. It is describer-agnostic (any (K, D) descriptors, any scores):

    w_i  = saliency weight: scores min-max scaled to [weight_floor, 1] (scale-free, so logits
           and probabilities both work), or 1
    v    = sum_i w_i f_i / sum_i w_i                      (weighted mean pooling, linear)
    key  = l2normalise(W (v - mu))                         (PCA whitening, fitted)

Why whitening: unrelated places share frequent local structures, so raw mean keys are all
close to one common direction and their differences are dominated by a few high-variance
directions. Whitening (fitted on pooled keys of training keyframes, regularised by
``whiten_eps * lambda_max``) equalises them. Measured on :mod:`pinnet.retrieval.synthetic`
(256-d, K = 384, true revisit among 2000 distractors, recall of the true match in the top
1 / 16 / 64 by key distance):

    weighted mean                       0.18 / 0.37 / 0.56
    unweighted mean + whitening (256)   0.96 / 1.00 / 1.00
    weighted mean + whitening (256)     0.98 / 1.00 / 1.00   <- default
    weighted mean + whitening to 128    0.68 / 0.96 / 0.99
    VLAD (4 words) + whitening to 256   0.62 / 0.93 / 0.97   (8 words: worse; 512-d: 0.88 / 0.99)

On a small 32-d world signed power normalisation (0.5) cost a little after whitening, so
``power`` defaults to 1 (off); ``pooling="mean_max"`` (appends the per-dimension max, 2 D
dims) did not beat the mean either.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from pinnet.description import Description

__all__ = [
    "GlobalKeyConfig",
    "GlobalKeyModel",
    "pooled_dim",
    "saliency_weights",
    "weighted_mean",
    "pool",
]


@dataclass(frozen=True)
class GlobalKeyConfig:
    pooling: Literal["mean", "mean_max"] = "mean"
    score_weighted: bool = True
    weight_floor: float = 0.25   # weight of the least salient keypoint (1 = unweighted)
    power: float = 1.0           # signed power normalisation of the pooled vector; 1 = off
    whiten: bool = True          # needs GlobalKeyModel.fit on training keyframes
    whiten_dim: int | None = None  # key dimension after whitening; None = pooled dimension
    whiten_eps: float = 0.01     # regulariser, relative to the largest eigenvalue

    def __post_init__(self) -> None:
        if self.pooling not in ("mean", "mean_max"):
            raise ValueError(f"unknown pooling {self.pooling!r}")
        if not 0.0 <= self.weight_floor <= 1.0 or self.power <= 0 or self.whiten_eps < 0:
            raise ValueError("weight_floor must be in [0, 1], power > 0, whiten_eps >= 0")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def pooled_dim(descriptor_dim: int, config: GlobalKeyConfig) -> int:
    return descriptor_dim * (2 if config.pooling == "mean_max" else 1)


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def _valid(b: int, k: int, counts: np.ndarray | None) -> np.ndarray:
    return np.ones((b, k), bool) if counts is None else np.arange(k)[None, :] < np.asarray(counts)[:, None]


def saliency_weights(scores: np.ndarray | None, valid: np.ndarray, config: GlobalKeyConfig) -> np.ndarray:
    """(B, K) pooling weights; 0 on padding."""
    if config.score_weighted and scores is not None:
        s = np.where(valid, np.asarray(scores, np.float32), np.nan)
        with np.errstate(invalid="ignore"):
            lo, hi = np.nanmin(s, 1, keepdims=True), np.nanmax(s, 1, keepdims=True)
        span = np.where(hi > lo, hi - lo, 1.0)
        w = config.weight_floor + (1 - config.weight_floor) * np.nan_to_num((s - lo) / span, nan=1.0)
    else:
        w = np.ones(valid.shape, np.float32)
    return np.where(valid, w, 0.0).astype(np.float32)


def weighted_mean(descriptors: np.ndarray, scores: np.ndarray | None, counts: np.ndarray | None,
                  config: GlobalKeyConfig) -> np.ndarray:
    """The saliency-weighted mean (B, D) of (B, K, D) descriptors. Linear in the descriptors,
    so it can be taken in a codec's coded space and un-projected once per keyframe."""
    x = np.asarray(descriptors, np.float32)
    w = saliency_weights(scores, _valid(x.shape[0], x.shape[1], counts), config)
    return np.einsum("bk,bkd->bd", w, x) / np.maximum(w.sum(1, keepdims=True), 1e-12)


def pool(descriptors: np.ndarray, scores: np.ndarray | None, counts: np.ndarray | None,
         config: GlobalKeyConfig) -> np.ndarray:
    """Pooled, not yet whitened vectors (B, pooled_dim) of (B, K, D) padded descriptors."""
    x = np.asarray(descriptors, np.float32)
    parts = [weighted_mean(x, scores, counts, config)]
    if config.pooling == "mean_max":
        valid = _valid(x.shape[0], x.shape[1], counts)
        mx = np.where(valid[..., None], x, -np.inf).max(1)
        parts = [_unit(parts[0]), _unit(np.where(np.isfinite(mx), mx, 0.0))]
    out = np.concatenate(parts, axis=1)
    if config.power != 1.0:
        out = np.sign(out) * np.abs(out) ** config.power
    return np.ascontiguousarray(out, np.float32)


class GlobalKeyModel:
    """Pooling plus the fitted whitening; ``keys(...)`` gives unit keys of ``dim_out`` dims."""

    def __init__(self, config: GlobalKeyConfig, descriptor_dim: int, *, mean: np.ndarray | None = None,
                 projection: np.ndarray | None = None) -> None:
        self.config = config
        self.descriptor_dim = int(descriptor_dim)
        self.mean = None if mean is None else np.ascontiguousarray(mean, np.float32)
        self.projection = None if projection is None else np.ascontiguousarray(projection, np.float32)
        p = pooled_dim(self.descriptor_dim, config)
        if self.projection is not None and (self.projection.shape != (self.dim_out, p) or self.mean is None
                                            or self.mean.shape != (p,)):
            raise ValueError(f"whitening state {self.projection.shape} does not match ({self.dim_out}, {p})")

    @property
    def dim_out(self) -> int:
        p = pooled_dim(self.descriptor_dim, self.config)
        return p if not self.config.whiten else min(self.config.whiten_dim or p, p)

    @property
    def fitted(self) -> bool:
        return not self.config.whiten or self.projection is not None

    @classmethod
    def fit(cls, config: GlobalKeyConfig, descriptors: np.ndarray, scores: np.ndarray | None,
            counts: np.ndarray | None = None) -> "GlobalKeyModel":
        """Fit the whitening on training keyframes: descriptors (n, K, D) padded, n >~ 4 D."""
        model = cls(config, np.asarray(descriptors).shape[2])
        if config.whiten:
            model.fit_pooled(pool(descriptors, scores, counts, config))
        return model

    def fit_pooled(self, pooled: np.ndarray) -> None:
        x = np.asarray(pooled, np.float64)
        if len(x) < 2:
            raise ValueError("whitening needs at least 2 training keyframes (a few times the key dimension)")
        mu = x.mean(0)
        # eigh of the (P, P) covariance rather than an SVD of the (n, P) data: same axes, and
        # ~100x cheaper for n >> P (an SVD of 300 x 64 took 0.6 s in the test suite when
        # OpenBLAS threads had to wait for torch's / faiss's spinning OpenMP threads)
        lam, vec = np.linalg.eigh(np.cov(x - mu, rowvar=False, bias=True))
        order = np.argsort(lam)[::-1]
        lam, basis = np.maximum(lam[order], 0.0), vec[:, order].T
        g = self.dim_out
        basis = basis[:g]
        scale = 1.0 / np.sqrt(lam[:g] + self.config.whiten_eps * lam[0] + 1e-12)
        self.mean, self.projection = mu.astype(np.float32), (basis * scale[:, None]).astype(np.float32)

    def _require_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("global key whitening is not fitted: GlobalKeyModel.fit(config, training keyframes)")

    def keys_from_pooled(self, pooled: np.ndarray) -> np.ndarray:
        """(B, pooled_dim) from :func:`pool` -> (B, dim_out) unit keys."""
        self._require_fitted()
        x = np.asarray(pooled, np.float32)
        if self.config.whiten:
            x = (x - self.mean) @ self.projection.T
        return _unit(x)

    def keys(self, descriptors: np.ndarray, scores: np.ndarray | None, counts: np.ndarray | None = None) -> np.ndarray:
        """Keys of B keyframes: descriptors (B, K, D) padded, scores (B, K), counts (B,)."""
        return self.keys_from_pooled(pool(descriptors, scores, counts, self.config))

    def key(self, description: Description) -> np.ndarray:
        return self.keys(description.descriptors[None], description.scores[None])[0]

    def state(self) -> dict[str, np.ndarray]:
        out = {"mean": self.mean, "projection": self.projection}
        return {k: v for k, v in out.items() if v is not None}
