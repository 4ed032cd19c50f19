"""Compact keyframe encodings: saliency cap, then keypoints / descriptors / scores quantised.

Bytes per keyframe (K keypoints, D = 256), without the shared, once-per-fleet codebooks:

    keypoints   fp32 12 B | fp16 6 B | int16 6 B + 24 B header (per-axis offset, step)
    scores      fp32  4 B | fp16 2 B | uint8 1 B +  8 B header (offset, step)
    descriptor  fp32 4D | fp16 2D | int8_vector D + 2 (fp16 scale) | int8_dim D (fitted scales)
                | pq M * bits / 8 (faiss ProductQuantizer, optional OPQ rotation, fitted)
                -- each after an optional PCA to ``pca_dim`` (fitted), which replaces D;
                + 1 B quantisation error per descriptor for PQ / PCA (``error_correction``)

    setting (K x descriptor, int16 keypoints)     per keypoint    per keyframe
    512 x fp32, fp32 kp + scores (network out)    1024+12+4       532,480 B  (520 KiB)
    512 x int8_vector, fp16 scores                 258+6+2        136,216 B
    256 x int8_vector, fp16 scores                 258+6+2         68,120 B
     64 x int8_vector, fp16 scores                 258+6+2         17,048 B  over, and too few
                                                                  pairs: s = 256 of 64 x 64
    256 x PCA-48 int8_vector, fp16 scores           50+6+2         14,872 B  only if low-rank
    256 x PQ 32x8, fp16 scores                      32+6+2         10,264 B
    384 x PQ 32x8, fp16 scores                      32+6+2         15,384 B
    384 x PQ 32x8 + error byte, uint8 scores     32+1+6+1         15,392 B  <- default
    256 x PQ 64x8 (4-d sub-vectors)                 64+6+2         18,456 B  over

16 KB leaves ~40 bytes per keypoint at a useful K. Only a fitted quantiser gets a 256-d
descriptor that small: PQ (1 bit per dimension, no assumption on the spectrum) or PCA + int8
(only for low-rank descriptors). Measured on :mod:`pinnet.retrieval.synthetic` (F1-max of
top-1 place recognition against fp32 with all 512 keypoints; 60 stored scans, 30 revisit +
30 new-place queries; the bench prints the current table):

    256 x fp32 (the cap alone)                    -0.09      <- keypoints matter most
    384 x OPQ 32x8 + error byte  (15,768 B fp16)  -0.016
    320 x OPQ 32x8 + error byte  (13,144 B)       -0.035
    256 x OPQ 32x8 + error byte                   -0.14 (10 OPQ iterations; -0.24 without OPQ)
    192 x PQ 64x8 + error byte   (14,040 B)       -0.34
    512 x PQ 16x8 + error byte   (12,824 B)       -1.0   (16 B per 256-d vector is too coarse)
    256 x PQ 32x8 without the error byte          -1.0   (see KeyframeCodec.decode_coded)

So the default spends the budget on keypoints (384, the largest K that fits) with the
cheapest usable descriptor: OPQ + PQ 32 x 8 bit (relative reconstruction error
|x - x^| / |x| 0.33-0.37 for 50-10 OPQ iterations, against 0.47 for plain PQ, same bytes) plus
one byte of stored error, which re-ranking subtracts. Scores are uint8 (they only rank and
weight keypoints): the 384 B saved leave ~1 KB for the message envelope under 16 KiB (600 B
under 16,000 B). With the shipped PinNet weights on a held-out sequence it does (+0.002, bench/wire_size.py,
docs/BENCHMARKS.md); the synthetic model is pessimistic: its
descriptors need ~128 of 256 dimensions for 93 % of the variance, learned ones are usually
lower-rank, where PQ and PCA both do better.

Codebooks (OPQ rotation 256 x 256 and PQ 32 x 256 x 8 floats: 512 KiB) are fitted once on
training descriptors and shipped with the weights; every robot and the server must use the
same one (:meth:`KeyframeCodec.state`).

Keypoints as int16 with a per-keyframe per-axis offset/step, not fp16: fp16 has a 6.25 cm step
between 64 and 128 m (10-bit mantissa), int16 over a 160 m extent has 2.4 mm (error <= 1.2 mm)
for the same 6 bytes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from pinnet.description import Description
from pinnet.retrieval.threads import faiss_threads

__all__ = [
    "DescriptorScheme",
    "KeypointScheme",
    "ScoreScheme",
    "CompressionConfig",
    "EncodedDescription",
    "KeyframeCodec",
]

DescriptorScheme = Literal["fp32", "fp16", "int8_vector", "int8_dim", "pq"]
KeypointScheme = Literal["fp32", "fp16", "int16"]
ScoreScheme = Literal["fp32", "fp16", "uint8"]
PQRotation = Literal["none", "opq"]

_KP_BYTES = {"fp32": 12, "fp16": 6, "int16": 6}
_KP_HEADER = {"fp32": 0, "fp16": 0, "int16": 24}
_SCORE_BYTES = {"fp32": 4, "fp16": 2, "uint8": 1}
_SCORE_HEADER = {"fp32": 0, "fp16": 0, "uint8": 8}
HEADER_FLOATS = 8  # keypoint offset (3), keypoint step (3), score offset, score step


@dataclass(frozen=True)
class CompressionConfig:
    max_keypoints: int | None = 384       # saliency cap (Description.top); None keeps all
    descriptors: DescriptorScheme = "pq"
    pq_subquantizers: int = 32            # M; must divide the (PCA) dimension
    pq_bits: int = 8
    pq_rotation: PQRotation = "opq"       # learned rotation before PQ (faiss OPQMatrix)
    opq_iterations: int = 25
    error_correction: bool = True         # +1 byte: |x - x^| per descriptor, see decode_coded
    pca_dim: int | None = None
    keypoints: KeypointScheme = "int16"
    scores: ScoreScheme = "uint8"         # only ranks / weights keypoints: 256 levels suffice

    def __post_init__(self) -> None:
        if self.descriptors not in ("fp32", "fp16", "int8_vector", "int8_dim", "pq"):
            raise ValueError(f"unknown descriptor scheme {self.descriptors!r}")
        if self.keypoints not in _KP_BYTES or self.scores not in _SCORE_BYTES:
            raise ValueError(f"unknown keypoint/score scheme {self.keypoints!r}/{self.scores!r}")
        if self.max_keypoints is not None and self.max_keypoints < 1:
            raise ValueError("max_keypoints must be >= 1 or None")
        if self.pq_rotation not in ("none", "opq"):
            raise ValueError(f"unknown pq_rotation {self.pq_rotation!r}")

    @property
    def lossy(self) -> bool:
        """Whether de-quantised descriptors carry an error worth correcting (PQ or PCA)."""
        return self.descriptors == "pq" or self.pca_dim is not None

    @property
    def corrects_error(self) -> bool:
        return self.error_correction and self.lossy

    @property
    def needs_fit(self) -> bool:
        return self.descriptors in ("int8_dim", "pq") or self.pca_dim is not None

    def coded_dim(self, dim: int) -> int:
        return dim if self.pca_dim is None else self.pca_dim

    def descriptor_bytes(self, dim: int) -> int:
        d = self.coded_dim(dim)
        return int(self.corrects_error) + {
            "fp32": 4 * d,
            "fp16": 2 * d,
            "int8_vector": d + 2,
            "int8_dim": d,
            "pq": (self.pq_subquantizers * self.pq_bits + 7) // 8,
        }[self.descriptors]

    def keypoint_bytes(self) -> int:
        return _KP_BYTES[self.keypoints]

    def score_bytes(self) -> int:
        return _SCORE_BYTES[self.scores]

    def header_bytes(self) -> int:
        return _KP_HEADER[self.keypoints] + _SCORE_HEADER[self.scores]

    def bytes_per_keyframe(self, dim: int, num_keypoints: int) -> int:
        """Wire bytes of one keyframe with ``num_keypoints`` keypoints before the cap."""
        k = num_keypoints if self.max_keypoints is None else min(num_keypoints, self.max_keypoints)
        per = self.keypoint_bytes() + self.descriptor_bytes(dim) + self.score_bytes()
        return k * per + self.header_bytes()

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class EncodedDescription:
    """One keyframe as stored / sent: every per-keypoint field is raw bytes, row i = keypoint i."""

    keypoints: np.ndarray    # (K, keypoint_bytes) uint8
    descriptors: np.ndarray  # (K, descriptor_bytes) uint8
    scores: np.ndarray       # (K, score_bytes) uint8
    header: np.ndarray       # (HEADER_FLOATS,) float32
    header_bytes: int = 0    # how many header bytes the schemes actually need on the wire

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def nbytes(self) -> int:
        return int(self.keypoints.nbytes + self.descriptors.nbytes + self.scores.nbytes) + self.header_bytes


def _bytes(a: np.ndarray) -> np.ndarray:
    """(n, ...) array -> (n, bytes per row) uint8 view."""
    a = np.ascontiguousarray(a)
    # explicit row width: reshape(n, -1) is ambiguous (and refused) for n = 0
    return a.view(np.uint8).reshape(a.shape[0], a.itemsize * int(np.prod(a.shape[1:])))


class KeyframeCodec:
    """Encodes / decodes whole keyframes; the fitted state is plain arrays (see :meth:`state`).

    Descriptor path: ``y = (x - mean) @ projection.T`` (PCA and/or OPQ rotation; rows of
    ``projection`` are orthonormal, so ``x^ = y^ @ projection + mean`` inverts it), then the
    scalar or product quantiser on y.
    """

    def __init__(self, config: CompressionConfig, dim: int, *, mean: np.ndarray | None = None,
                 projection: np.ndarray | None = None, dim_scale: np.ndarray | None = None,
                 pq_centroids: np.ndarray | None = None) -> None:
        self.config = config
        self.dim = int(dim)
        self.mean = None if mean is None else np.ascontiguousarray(mean, np.float32)
        self.projection = None if projection is None else np.ascontiguousarray(projection, np.float32)
        self.dim_scale = None if dim_scale is None else np.ascontiguousarray(dim_scale, np.float32)
        self._pq = None
        self.pq_centroids: np.ndarray | None = None
        d = config.coded_dim(self.dim)
        if config.descriptors == "pq" and d % config.pq_subquantizers:
            raise ValueError(f"pq_subquantizers={config.pq_subquantizers} must divide dimension {d}")
        if pq_centroids is not None:
            self._set_pq(np.asarray(pq_centroids, np.float32))
        self._check_state()

    # ---- fitting ----------------------------------------------------------------------------

    @property
    def _wants_projection(self) -> bool:
        cfg = self.config
        return cfg.pca_dim is not None or (cfg.descriptors == "pq" and cfg.pq_rotation == "opq")

    @classmethod
    def fit(cls, config: CompressionConfig, sample: np.ndarray, seed: int = 0) -> "KeyframeCodec":
        """Fit PCA / OPQ / int8 scales / PQ on a sample of descriptors (n, D).

        PQ wants n >= 40 * 2**pq_bits (10k for 8 bits). Codecs that need no fitting are
        returned as they are.
        """
        faiss = _faiss()
        x = np.ascontiguousarray(sample, np.float32)
        codec = cls(config, x.shape[1])
        if config.pca_dim is not None:
            mean = x.mean(0)
            lam, vec = np.linalg.eigh(np.cov(x - mean, rowvar=False))  # principal axes, ascending
            codec.mean = mean.astype(np.float32)
            codec.projection = np.ascontiguousarray(vec[:, np.argsort(lam)[::-1][: config.pca_dim]].T, np.float32)
        if config.descriptors == "pq" and config.pq_rotation == "opq":
            y = codec._project(x)
            # OPQ: measured on the synthetic 256-d descriptors, PQ 32x8 relative error
            # |x - x^| / |x| 0.47 -> 0.33 (50 iterations) / 0.37 (10), same bytes
            opq = faiss.OPQMatrix(y.shape[1], config.pq_subquantizers)
            opq.niter = config.opq_iterations
            opq.verbose = False
            opq.train(y)
            rot = faiss.vector_to_array(opq.A).reshape(y.shape[1], y.shape[1])  # y' = y @ rot.T
            if codec.projection is None:
                codec.mean, codec.projection = np.zeros(codec.dim, np.float32), rot.astype(np.float32)
            else:
                codec.projection = np.ascontiguousarray(rot @ codec.projection, np.float32)
        y = codec._project(x)
        if config.descriptors == "int8_dim":
            # 99.9th percentile, not max: one outlier must not cost the other vectors resolution
            codec.dim_scale = np.maximum(np.quantile(np.abs(y), 0.999, axis=0), 1e-8).astype(np.float32) / 127
        if config.descriptors == "pq":
            pq = faiss.ProductQuantizer(y.shape[1], config.pq_subquantizers, config.pq_bits)
            pq.cp.seed = seed
            pq.verbose = False
            pq.train(y)
            codec._set_pq(faiss.vector_to_array(pq.centroids).reshape(
                config.pq_subquantizers, 1 << config.pq_bits, -1))
        codec._check_state()
        return codec

    @classmethod
    def fit_descriptions(cls, config: CompressionConfig, training: "list[Description]", seed: int = 0,
                         sample: int | None = 65_536) -> "KeyframeCodec":
        """:meth:`fit` on the descriptors of training keyframes, each capped by saliency like a
        stored one, at most ``sample`` of them drawn at random (faiss's k-means would
        subsample to 256 per centroid anyway)."""
        capped = [d.top(config.max_keypoints or len(d)) for d in training if len(d)]
        if not capped:
            raise ValueError("no training keyframes")
        x = np.concatenate([d.descriptors for d in capped])
        if sample is not None and len(x) > sample:
            x = x[np.random.default_rng(seed).choice(len(x), sample, replace=False)]
        return cls.fit(config, x, seed)

    def _set_pq(self, centroids: np.ndarray) -> None:
        faiss = _faiss()
        cfg = self.config
        d = cfg.coded_dim(self.dim)
        want = (cfg.pq_subquantizers, 1 << cfg.pq_bits, d // cfg.pq_subquantizers)
        if centroids.shape != want:
            raise ValueError(f"pq centroids have shape {centroids.shape}, expected {want}")
        pq = faiss.ProductQuantizer(d, cfg.pq_subquantizers, cfg.pq_bits)
        faiss.copy_array_to_vector(np.ascontiguousarray(centroids).ravel(), pq.centroids)
        self._pq, self.pq_centroids = pq, np.ascontiguousarray(centroids)
        self._pq_offsets = np.arange(cfg.pq_subquantizers, dtype=np.intp) * (1 << cfg.pq_bits)

    @property
    def fitted(self) -> bool:
        cfg = self.config
        return ((not self._wants_projection or self.projection is not None)
                and (cfg.descriptors != "int8_dim" or self.dim_scale is not None)
                and (cfg.descriptors != "pq" or self._pq is not None))

    def _check_state(self) -> None:
        d = self.config.coded_dim(self.dim)
        if self.projection is not None and (self.projection.shape != (d, self.dim) or self.mean is None
                                            or self.mean.shape != (self.dim,)):
            raise ValueError(f"projection {self.projection.shape} / mean do not match ({d}, {self.dim})")
        if self.dim_scale is not None and self.dim_scale.shape != (d,):
            raise ValueError("int8_dim scales do not match the configuration")

    def _require_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError(f"descriptor scheme {self.config.descriptors!r} (pca_dim={self.config.pca_dim}, "
                               f"pq_rotation={self.config.pq_rotation!r}) needs a fitted codec: "
                               "KeyframeCodec.fit(config, sample_descriptors)")

    def state(self) -> dict[str, np.ndarray]:
        """The fitted arrays (to save / ship); rebuild with ``KeyframeCodec(config, dim, **state)``."""
        out = {"mean": self.mean, "projection": self.projection, "dim_scale": self.dim_scale,
               "pq_centroids": self.pq_centroids}
        return {k: v for k, v in out.items() if v is not None}

    # ---- descriptors ------------------------------------------------------------------------

    def _project(self, x: np.ndarray) -> np.ndarray:
        if self.projection is None:
            return np.ascontiguousarray(x, np.float32)
        return _matmul(x - self.mean, self.projection.T)

    def _unproject(self, y: np.ndarray) -> np.ndarray:
        return y if self.projection is None else _matmul(y, self.projection) + self.mean

    def _quantise(self, y: np.ndarray) -> np.ndarray:
        scheme = self.config.descriptors
        if scheme == "fp32":
            return _bytes(y)
        if scheme == "fp16":
            return _bytes(y.astype(np.float16))
        if scheme == "int8_vector":
            # the scale is rounded to fp16 first, so decode uses exactly the scale that encoded
            scale = (np.abs(y).max(1) / 127).astype(np.float16)
            safe = np.maximum(scale.astype(np.float32), np.float32(1e-12))
            q = np.clip(np.rint(y / safe[:, None]), -127, 127).astype(np.int8)
            return np.concatenate([_bytes(q), _bytes(scale[:, None])], axis=1)
        if scheme == "int8_dim":
            return _bytes(np.clip(np.rint(y / self.dim_scale), -127, 127).astype(np.int8))
        if len(y) <= _SMALL_BATCH:
            with faiss_threads(1):
                return self._pq.compute_codes(y)
        return self._pq.compute_codes(y)

    def _dequantise(self, c: np.ndarray) -> np.ndarray:
        d = self.config.coded_dim(self.dim)
        scheme = self.config.descriptors
        if scheme == "fp32":
            return c.view(np.float32)
        if scheme == "fp16":
            return c.view(np.float16).astype(np.float32)
        if scheme == "int8_vector":
            scale = np.ascontiguousarray(c[:, d:]).view(np.float16).astype(np.float32)
            return c[:, :d].view(np.int8).astype(np.float32) * scale
        if scheme == "int8_dim":
            return c.view(np.int8).astype(np.float32) * self.dim_scale
        if self.config.pq_bits == 8:
            # byte codes index the centroids directly: one np.take over the flattened table
            # (0.5 ms for 16 x 384 codes, against 4.4 ms for the equivalent fancy indexing)
            m = self.config.pq_subquantizers
            flat = self.pq_centroids.reshape(m * 256, -1)
            return flat.take(c.astype(np.intp) + self._pq_offsets, axis=0).reshape(len(c), d)
        return self._pq.decode(np.ascontiguousarray(c))

    def encode_descriptors(self, x: np.ndarray) -> np.ndarray:
        """(n, D) float -> (n, descriptor_bytes) uint8."""
        self._require_fitted()
        x = np.asarray(x, np.float32).reshape(-1, self.dim)
        codes = self._quantise(self._project(x))
        if not self.config.corrects_error:
            return codes
        err = np.linalg.norm(x - self._unproject(self._dequantise(codes)), axis=1)
        return np.concatenate([codes, np.clip(np.rint(err * _ERR_LEVELS), 0, 255).astype(np.uint8)[:, None]], 1)

    def project(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Full-precision descriptors (..., D) into the coded space: y (..., d') and, when the
        projection drops dimensions (PCA), the squared norm of what it drops (...,), else None.

        Re-ranking happens in the coded space: ``||q - x^||^2 = ||y_q - y^||^2 + residual_q``
        exactly (orthonormal projection), so the query is rotated once instead of every
        candidate descriptor being un-rotated (a 256 x 256 matmul per stored descriptor).
        """
        self._require_fitted()
        x = np.asarray(x, np.float32)
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.dim)
        y = self._project(flat)
        res = None
        if self.projection is not None and self.projection.shape[0] < self.dim:
            res = np.maximum(((flat - self.mean) ** 2).sum(1) - (y**2).sum(1), 0.0).astype(np.float32)
            res = res.reshape(lead)
        return y.reshape(*lead, -1), res

    def decode_coded(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(..., descriptor_bytes) uint8 -> reconstructions in the coded space (..., d') float32
        (not renormalised) and their squared errors ``|x - x^|^2`` (...,) when the codes carry
        them (``error_correction``), else None.

        Re-rank with ``||q - x^||^2 - err^2``: a PQ / PCA reconstruction is the centroid of its
        cell, so its error is nearly orthogonal to it and ``||q - x^||^2`` of a true match
        (q ~ x) is inflated by ~err^2, while a vector that quantises badly looks far from its
        match. Measured on the synthetic descriptors (K = 256, PQ 32x8, 60 stored scans):
        synthetic F1-max 0.00 with the plain asymmetric distance, 0.03 with renormalised
        reconstructions, 0.76 with the correction (0.86 with OPQ; fp32 at K = 256: 0.91).
        """
        self._require_fitted()
        lead = codes.shape[:-1]
        c = np.ascontiguousarray(codes).reshape(-1, codes.shape[-1])
        err2 = None
        if self.config.corrects_error:
            err2 = ((c[:, -1].astype(np.float32) / _ERR_LEVELS) ** 2).reshape(lead)
            c = np.ascontiguousarray(c[:, :-1])
        y = np.ascontiguousarray(self._dequantise(c), np.float32)
        return y.reshape(*lead, self.config.coded_dim(self.dim)), err2

    def unproject(self, y: np.ndarray) -> np.ndarray:
        """Coded space (..., d') -> descriptor space (..., D); affine, so it commutes with means."""
        return np.ascontiguousarray(self._unproject(np.asarray(y, np.float32)), np.float32)

    def decode_descriptors(self, codes: np.ndarray) -> np.ndarray:
        """(..., descriptor_bytes) uint8 -> (..., D) float32, L2-normalised as Description promises."""
        y, _ = self.decode_coded(codes)
        x = self.unproject(y)
        return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)

    # ---- keypoints and scores ---------------------------------------------------------------

    def _encode_keypoints(self, kp: np.ndarray, header: np.ndarray) -> np.ndarray:
        scheme = self.config.keypoints
        if scheme == "fp32":
            return _bytes(kp.astype(np.float32))
        if scheme == "fp16":
            return _bytes(kp.astype(np.float16))
        lo, hi = (kp.min(0), kp.max(0)) if len(kp) else (np.zeros(3), np.zeros(3))
        offset = ((lo + hi) / 2).astype(np.float32)
        step = np.maximum((hi - lo) / 2 / 32767, 1e-9).astype(np.float32)
        header[:3], header[3:6] = offset, step
        return _bytes(np.clip(np.rint((kp - offset) / step), -32767, 32767).astype(np.int16))

    def decode_keypoints(self, raw: np.ndarray, header: np.ndarray) -> np.ndarray:
        """(..., K, keypoint_bytes) uint8 + (..., HEADER_FLOATS) -> (..., K, 3) float32."""
        raw = np.ascontiguousarray(raw)
        scheme = self.config.keypoints
        if scheme == "fp32":
            return raw.view(np.float32).reshape(*raw.shape[:-1], 3)
        if scheme == "fp16":
            return raw.view(np.float16).astype(np.float32).reshape(*raw.shape[:-1], 3)
        q = raw.view(np.int16).astype(np.float32).reshape(*raw.shape[:-1], 3)
        return q * header[..., None, 3:6] + header[..., None, :3]

    def _encode_scores(self, s: np.ndarray, header: np.ndarray) -> np.ndarray:
        scheme = self.config.scores
        if scheme == "fp32":
            return _bytes(s.astype(np.float32)[:, None])
        if scheme == "fp16":
            return _bytes(s.astype(np.float16)[:, None])
        lo, hi = (float(s.min()), float(s.max())) if len(s) else (0.0, 0.0)
        step = max((hi - lo) / 255, 1e-12)
        header[6], header[7] = lo, step
        return np.clip(np.rint((s - lo) / step), 0, 255).astype(np.uint8)[:, None]

    def decode_scores(self, raw: np.ndarray, header: np.ndarray) -> np.ndarray:
        """(..., K, score_bytes) uint8 + (..., HEADER_FLOATS) -> (..., K) float32."""
        raw = np.ascontiguousarray(raw)
        scheme = self.config.scores
        if scheme == "fp32":
            return raw.view(np.float32)[..., 0]
        if scheme == "fp16":
            return raw.view(np.float16)[..., 0].astype(np.float32)
        return raw[..., 0].astype(np.float32) * header[..., 7:8] + header[..., 6:7]

    # ---- whole keyframes --------------------------------------------------------------------

    def cap(self, description: Description) -> Description:
        """The ``max_keypoints`` most salient keypoints (Description.top)."""
        k = self.config.max_keypoints
        return description if k is None else description.top(k)

    def encode(self, description: Description) -> EncodedDescription:
        """Cap by saliency, then quantise; normals / covariances are not kept."""
        if description.descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptor dimension {description.descriptors.shape[1]} != codec's {self.dim}")
        d = self.cap(description)
        header = np.zeros(HEADER_FLOATS, np.float32)
        kp = self._encode_keypoints(np.asarray(d.keypoints, np.float32), header)
        sc = self._encode_scores(np.asarray(d.scores, np.float32), header)
        return EncodedDescription(kp, self.encode_descriptors(d.descriptors), sc, header,
                                  self.config.header_bytes())

    def decode(self, encoded: EncodedDescription) -> Description:
        return Description(self.decode_keypoints(encoded.keypoints, encoded.header),
                           self.decode_descriptors(encoded.descriptors),
                           self.decode_scores(encoded.scores, encoded.header))


_ERR_LEVELS = 127.5  # |x - x^| in [0, 2] for unit vectors, 1 byte: step 1/127.5 ~ 0.008


# Small batches (one keyframe) encode with one faiss thread: 2.4 ms against 7.6 ms with two
# on the shared machine (pinnet.retrieval.threads).
_SMALL_BATCH = 4096


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float32 a @ b through torch: 2.0 ms against numpy's 7.7 ms for 384 x 256 x 256 on the
    shared machine (torch honours the per-query thread setting, OpenBLAS does not)."""
    import torch

    return (torch.from_numpy(np.asarray(a, np.float32)) @ torch.from_numpy(np.asarray(b, np.float32))).numpy()


def _faiss():  # noqa: ANN202 - imported lazily: importing this module must stay cheap
    import faiss

    return faiss
