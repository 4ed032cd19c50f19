"""The keyframe descriptor database: global-key ANN shortlist, then the paper's d(P, Q).

    db = DescriptorDatabase.fitted(256, training_keyframes)    # fits PQ + key whitening
    db.add(key_id, "robot_a", frame_index, description)
    best = db.query(description, robot="robot_a", frame_index=i, top=1)
    # -> [Candidate(key_id, robot, frame_index, distance, correspondences (s, 2), ...)]

Query pipeline (per query, one thread of control, not thread-safe):

1. cap the query to the codec's ``max_keypoints`` by saliency (the stored side was capped the
   same way), global key from its fp32 descriptors;
2. shortlist ``k_shortlist`` eligible rows from the key index (an exact 8-bit scan, ~2 ms at
   100k keys; HNSW from 1M, see :mod:`pinnet.retrieval.index` for why not earlier);
3. re-rank the shortlist with d(P, Q) on the compressed candidates (batched matmul, top-s);
4. return the ``top`` best, nearest first, with their s correspondences as (query keypoint
   index in the description as given, stored keypoint index; see :meth:`description`).

Eligibility ("filters"): a row is eligible when it is alive (not removed) and
* ``other_robots_only``: its robot differs from the query's; else
* same robot as the query: its frame index is ``< frame_index - exclude`` (default window
  50, the ``detect-loops`` rule); other robots' frames are always eligible.

Removal is a tombstone: the row stays in the HNSW graph (which cannot delete) and is filtered
out; once tombstones exceed ``compact_dead_fraction`` of the rows (and ``compact_min_dead``),
the store is compacted and the index rebuilt from the live keys (:meth:`compact`; the flat
scan rebuilds in well under a second at 100k, an HNSW graph at 1M would take minutes, so a
server that large may prefer calling it when idle and setting the fraction to 1).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from pinnet.description import Description
from pinnet.retrieval.compression import CompressionConfig, EncodedDescription, KeyframeCodec
from pinnet.retrieval.distance import PAPER_S, Precision
from pinnet.retrieval.global_key import GlobalKeyConfig, GlobalKeyModel, pool, weighted_mean
from pinnet.retrieval.index import IndexConfig, KeyIndex
from pinnet.retrieval.rerank import QueryProjection, rerank
from pinnet.retrieval.store import KeyframeStore, RowLayout
from pinnet.retrieval.threads import compute_threads

__all__ = ["DatabaseConfig", "Candidate", "DescriptorDatabase", "top_indices"]


@dataclass(frozen=True)
class DatabaseConfig:
    s: int = PAPER_S                  # pairs averaged in d(P, Q)
    exclude_window: int = 50          # same-robot frames j >= i - window are not eligible
    k_shortlist: int = 16             # rows re-ranked per query
    rerank_batch: int = 32            # candidates per batched matmul
    query_threads: int | None = 1     # torch / faiss threads inside query(); None: process default
    # bf16 re-rank matmul: 18 ms against 29 ms for 16 candidates x 384 x 384 (AVX512-BF16 CPU),
    # d(P, Q) moves by <= 4e-4 -- a hundredth of what PQ codes move it. "float32" for exactness.
    rerank_precision: Precision = "bfloat16"
    # scale w of the stored quantisation error subtracted in re-ranking (KeyframeCodec.decode_coded).
    # w = 1 makes true-match pairs unbiased (their ADC distance is inflated by ~err^2).
    # Measured on the synthetic world (K = 384, 60 stored scans, F1-max; fp32 with all 512
    # keypoints: 1.0): PQ 32x8 w = 0.5 / 0.75 / 1 / 1.25 / 1.5 -> 0.28 / 0.64 / 0.88 / 0.98 /
    # 1.00, OPQ w = 1 / 1.5 / 2 / 3 -> 0.98 / 1.00 / 1.00 / 1.00; but with coarse 4-bit codes
    # w = 1.5 drives true matches' d to 0 (clamped), and in the database bench (planted
    # revisits among 1k / 20k) w = 1 and 1.5 both re-rank the planted match first whenever it
    # is shortlisted; so the principled 1 is the default. A query-time knob (no re-encoding):
    # tune it on real descriptors.
    error_correction_weight: float = 1.0
    compact_dead_fraction: float = 0.25
    compact_min_dead: int = 64
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    global_key: GlobalKeyConfig = field(default_factory=GlobalKeyConfig)
    index: IndexConfig = field(default_factory=IndexConfig)

    def __post_init__(self) -> None:
        if self.s < 1 or self.k_shortlist < 1 or self.exclude_window < 0 or self.rerank_batch < 1:
            raise ValueError("s, k_shortlist, rerank_batch must be >= 1 and exclude_window >= 0")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> "DatabaseConfig":
        nested = {"compression": CompressionConfig, "global_key": GlobalKeyConfig, "index": IndexConfig}
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DatabaseConfig fields {sorted(unknown)}")
        kw = {k: (nested[k](**v) if k in nested else v) for k, v in d.items()}  # type: ignore[arg-type]
        return cls(**kw)


@dataclass(frozen=True)
class Candidate:
    key_id: int
    robot: str
    frame_index: int
    distance: float                  # d(P, Q), the paper's inter-scan distance
    key_distance: float              # squared L2 distance of the global keys (shortlist stage)
    correspondences: np.ndarray      # (s, 2) int64: (query keypoint index, stored keypoint index)
    pair_distances: np.ndarray       # (s,) float32, ascending


def top_indices(description: Description, k: int | None) -> np.ndarray:
    """Indices (ascending) of the keypoints ``Description.top(k)`` keeps; the same rule."""
    n = len(description)
    if k is None or n <= k:
        return np.arange(n)
    return np.sort(np.argsort(-description.scores, kind="stable")[:k])


class _Meta:
    """Per-row metadata as growable numpy columns."""

    def __init__(self) -> None:
        self.n = 0
        self.key_id = np.zeros(1024, np.int64)
        self.robot = np.zeros(1024, np.int32)
        self.frame = np.zeros(1024, np.int64)
        self.alive = np.zeros(1024, bool)

    def _grow(self, need: int) -> None:
        cap = len(self.key_id)
        if need <= cap:
            return
        cap = max(need, cap * 2)
        for name in ("key_id", "robot", "frame", "alive"):
            old = getattr(self, name)
            new = np.zeros(cap, old.dtype)
            new[: self.n] = old[: self.n]
            setattr(self, name, new)

    def extend(self, key_id: np.ndarray, robot: np.ndarray, frame: np.ndarray) -> None:
        n0, k = self.n, len(key_id)
        self._grow(n0 + k)
        self.key_id[n0:n0 + k], self.robot[n0:n0 + k], self.frame[n0:n0 + k] = key_id, robot, frame
        self.alive[n0:n0 + k] = True
        self.n += k

    def columns(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name)[: self.n].copy() for name in ("key_id", "robot", "frame", "alive")}

    @classmethod
    def from_columns(cls, cols: Mapping[str, np.ndarray]) -> "_Meta":
        m = cls()
        m.extend(cols["key_id"], cols["robot"], cols["frame"])
        m.alive[: m.n] = cols["alive"]
        return m


class DescriptorDatabase:
    def __init__(self, dim: int, config: DatabaseConfig | None = None, codec: KeyframeCodec | None = None,
                 key_model: GlobalKeyModel | None = None) -> None:
        self.config = cfg = config or DatabaseConfig()
        codec = codec or KeyframeCodec(cfg.compression, dim)
        key_model = key_model or GlobalKeyModel(cfg.global_key, dim)
        if codec.config != cfg.compression or codec.dim != dim:
            raise ValueError("codec configuration / dimension differ from the database's")
        if key_model.config != cfg.global_key or key_model.descriptor_dim != dim:
            raise ValueError("key model configuration / dimension differ from the database's")
        if not codec.fitted or not key_model.fitted:
            raise ValueError("this configuration needs fitting (PQ / OPQ / PCA codec, key whitening): use "
                             "DescriptorDatabase.fitted(dim, training_keyframes) or pass fitted models")
        self.dim = int(dim)
        self.codec = codec
        self.key_model = key_model
        k = cfg.compression.max_keypoints
        if k is None:
            raise ValueError("the database needs compression.max_keypoints (the padded row width)")
        self._store = KeyframeStore(RowLayout(k, cfg.compression.keypoint_bytes(),
                                              cfg.compression.descriptor_bytes(dim), cfg.compression.score_bytes()))
        self._index = KeyIndex(key_model.dim_out, cfg.index)
        self._meta = _Meta()
        self._rows: dict[int, int] = {}
        self._robots: list[str] = []
        self._robot_code: dict[str, int] = {}
        self._robot_alive = np.zeros(0, np.int64)  # live rows per robot code

    @classmethod
    def fitted(cls, dim: int, training: Sequence[Description], config: DatabaseConfig | None = None,
               seed: int = 0, codec_sample: int | None = 65_536) -> "DescriptorDatabase":
        """An empty database with its codec and key whitening fitted on training keyframes
        (capped like stored ones). Use scans that are representative and, for PQ, enough of
        them: >= 40 * 2**pq_bits descriptors (10k) and a few times the key dimension in
        keyframes (~1000 for 256-d). The codec sees at most ``codec_sample`` random
        descriptors (faiss's k-means would subsample to 256 per centroid anyway)."""
        cfg = config or DatabaseConfig()
        capped = [d.top(cfg.compression.max_keypoints or len(d)) for d in training if len(d)]
        if not capped:
            raise ValueError("no training keyframes")
        codec = KeyframeCodec.fit_descriptions(cfg.compression, capped, seed, codec_sample) \
            if cfg.compression.needs_fit else KeyframeCodec(cfg.compression, dim)
        k = max(len(d) for d in capped)
        desc = np.zeros((len(capped), k, dim), np.float32)
        scores = np.zeros((len(capped), k), np.float32)
        for i, d in enumerate(capped):
            desc[i, :len(d)], scores[i, :len(d)] = d.descriptors, d.scores
        counts = np.array([len(d) for d in capped])
        return cls(dim, cfg, codec, GlobalKeyModel.fit(cfg.global_key, desc, scores, counts))

    # ---- size and membership ----------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, key_id: object) -> bool:
        return isinstance(key_id, (int, np.integer)) and int(key_id) in self._rows

    @property
    def robots(self) -> list[str]:
        return list(self._robots)

    @property
    def index_kind(self) -> str:
        return self._index.kind

    @property
    def dead_rows(self) -> int:
        return self._meta.n - len(self._rows)

    def nbytes(self) -> dict[str, int]:
        """Approximate resident bytes: local store, key index, metadata."""
        meta = self._meta.n * (8 + 4 + 8 + 1) + len(self._rows) * 100  # + dict entries
        return {"store": self._store.nbytes(), "index": self._index.nbytes(), "meta": meta}

    # ---- adding and removing ----------------------------------------------------------------

    def _codes_of(self, robots: Sequence[str]) -> tuple[np.ndarray, list[str]]:
        """Robot codes for names, and the names that are new (registered by the caller once the
        add has succeeded, so a refused add leaves no trace)."""
        new: dict[str, int] = {}
        out = np.empty(len(robots), np.int32)
        for i, r in enumerate(robots):
            if not isinstance(r, str) or not r:
                raise ValueError(f"robot must be a non-empty str, got {r!r}")
            code = self._robot_code.get(r)
            if code is None:
                code = new.setdefault(r, len(self._robots) + len(new))
            out[i] = code
        return out, list(new)

    def _check_new_ids(self, key_ids: np.ndarray) -> None:
        if len(np.unique(key_ids)) != len(key_ids):
            raise ValueError("duplicate key ids in one batch")
        for k in key_ids.tolist():
            if k in self._rows:
                raise ValueError(f"key id {k} is already in the database")

    def add(self, key_id: int, robot: str, frame_index: int, description: Description) -> None:
        """Cap, compress and store one keyframe. ``key_id`` must be new."""
        if len(description) == 0:
            raise ValueError("a keyframe without keypoints cannot be matched")
        if description.descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptor dimension {description.descriptors.shape[1]} != {self.dim}")
        # the key from the full-precision descriptors: measured on the small synthetic world
        # (PQ 16x8, 1000 stored), recall@1 of the key 0.98 against 0.90 from PQ reconstructions
        with compute_threads(self.config.query_threads):  # one keyframe: small kernels, see threads.py
            key = self.key_model.key(self.codec.cap(description))
            self.add_encoded(key_id, robot, frame_index, self.codec.encode(description), key)

    def add_encoded(self, key_id: int, robot: str, frame_index: int, encoded: EncodedDescription,
                    global_key: np.ndarray | None = None) -> None:
        """Store one keyframe already encoded by this database's codec (the wire form).

        ``global_key``: the sender's key (``key_model.key`` of its capped fp32 descriptors), or
        None to compute it from the de-quantised descriptors (slightly worse for PQ)."""
        lay = self._store.layout
        k = len(encoded)
        fields_ = {
            "keypoints": np.zeros((1, lay.max_keypoints, lay.keypoint_bytes), np.uint8),
            "descriptors": np.zeros((1, lay.max_keypoints, lay.descriptor_bytes), np.uint8),
            "scores": np.zeros((1, lay.max_keypoints, lay.score_bytes), np.uint8),
            "header": np.asarray(encoded.header, np.float32)[None],
            "count": np.array([k], np.int32),
        }
        if k > lay.max_keypoints or k == 0:
            raise ValueError(f"encoded keyframe has {k} keypoints, expected 1..{lay.max_keypoints}")
        for name in ("keypoints", "descriptors", "scores"):
            arr = getattr(encoded, name)
            if arr.shape[1] != fields_[name].shape[2]:
                raise ValueError(f"encoded {name} rows are {arr.shape[1]} bytes, expected {fields_[name].shape[2]}")
            fields_[name][0, :k] = arr
        self.add_encoded_batch(np.array([key_id]), robot, np.array([frame_index]), fields_,
                               None if global_key is None else np.asarray(global_key)[None])

    def add_encoded_batch(self, key_ids: np.ndarray, robots: str | Sequence[str], frame_indices: np.ndarray,
                          fields: Mapping[str, np.ndarray], global_keys: np.ndarray | None = None) -> None:
        """Bulk add of n encoded keyframes, as padded arrays (the layout of
        :meth:`KeyframeStore.append_many`: keypoints (n, K, kb), descriptors (n, K, db),
        scores (n, K, sb), header (n, 8), count (n,)). Keys are computed here unless given
        (they must then come from this database's ``key_model``)."""
        ids = np.asarray(key_ids, np.int64).reshape(-1)
        n = len(ids)
        frames = np.asarray(frame_indices, np.int64).reshape(-1)
        names = [robots] * n if isinstance(robots, str) else list(robots)
        if len(frames) != n or len(names) != n:
            raise ValueError("key_ids, robots and frame_indices must have the same length")
        self._check_new_ids(ids)
        codes, new_robots = self._codes_of(names)
        keys = self._keys_of(fields) if global_keys is None else np.asarray(global_keys, np.float32)
        if keys.shape != (n, self._index.dim):
            raise ValueError(f"global keys have shape {keys.shape}, expected {(n, self._index.dim)}")
        row0 = self._meta.n
        self._store.append_many({k: np.asarray(fields[k]) for k in
                                 ("keypoints", "descriptors", "scores", "header", "count")})  # validates
        for r in new_robots:
            self._robot_code[r] = len(self._robots)
            self._robots.append(r)
        self._robot_alive = np.concatenate([self._robot_alive, np.zeros(len(new_robots), np.int64)])
        np.add.at(self._robot_alive, codes, 1)
        self._meta.extend(ids, codes, frames)
        with compute_threads(self.config.query_threads if n < 256 else None):  # bulk HNSW adds use all cores
            self._index.add(keys)
        for i, k in enumerate(ids.tolist()):
            self._rows[k] = row0 + i

    def _keys_of(self, fields: Mapping[str, np.ndarray], chunk: int = 128) -> np.ndarray:
        """Global keys of encoded keyframes, pooled in the coded space then un-projected once
        per keyframe (pooling is linear; un-projecting every descriptor would be a D x D matmul
        per descriptor)."""
        cfg = self.config.global_key
        out = []
        for c0 in range(0, len(fields["count"]), chunk):
            sl = slice(c0, c0 + chunk)
            y, _ = self.codec.decode_coded(np.asarray(fields["descriptors"][sl]))
            scores = self.codec.decode_scores(np.asarray(fields["scores"][sl]), np.asarray(fields["header"][sl]))
            counts = np.asarray(fields["count"][sl])
            if cfg.pooling == "mean":
                pooled = self.codec.unproject(weighted_mean(y, scores, counts, cfg))
                if cfg.power != 1.0:
                    pooled = np.sign(pooled) * np.abs(pooled) ** cfg.power
            else:  # max pooling is not linear: un-project every descriptor
                pooled = pool(self.codec.unproject(y), scores, counts, cfg)
            out.append(self.key_model.keys_from_pooled(pooled))
        return np.concatenate(out) if out else np.zeros((0, self._index.dim), np.float32)

    def remove(self, key_id: int) -> None:
        """Forget a keyframe; it is never returned again. KeyError when absent."""
        row = self._rows.pop(int(key_id))
        self._meta.alive[row] = False
        self._robot_alive[self._meta.robot[row]] -= 1
        dead = self.dead_rows
        if dead >= self.config.compact_min_dead and dead > self.config.compact_dead_fraction * self._meta.n:
            self.compact()

    def compact(self) -> None:
        """Drop tombstoned rows from the store and rebuild the key index from the live keys."""
        m = self._meta
        keep = np.flatnonzero(m.alive[: m.n])
        keys = self._index.keys()[keep]
        cols = {k: v[keep] for k, v in m.columns().items()}
        self._store = self._store.compacted(keep)
        self._meta = _Meta.from_columns(cols)
        self._index.rebuild(keys)
        self._rows = {int(k): i for i, k in enumerate(cols["key_id"].tolist())}

    # ---- reading back -----------------------------------------------------------------------

    def info(self, key_id: int) -> tuple[str, int]:
        row = self._rows[int(key_id)]
        return self._robots[self._meta.robot[row]], int(self._meta.frame[row])

    def encoded(self, key_id: int) -> EncodedDescription:
        enc = self._store.encoded(self._rows[int(key_id)])
        return replace(enc, header_bytes=self.config.compression.header_bytes())

    def description(self, key_id: int) -> Description:
        """The stored (capped, de-quantised) keyframe; correspondences index its rows."""
        return self.codec.decode(self.encoded(key_id))

    # ---- query ------------------------------------------------------------------------------

    def _eligibility(self, robot: str | None, frame_index: int | None, window: int, other_only: bool):
        """-> (eligible(rows) -> mask, eligible_all() -> mask, lower bound of the eligible fraction)."""
        m = self._meta
        code = -1 if robot is None else self._robot_code.get(robot, -1)
        alive = max(len(self._rows), 1)
        filtered = code >= 0 and (other_only or frame_index is not None)
        fraction = 1.0 - self._robot_alive[code] / alive if filtered else 1.0

        def eligible(rows: np.ndarray) -> np.ndarray:
            ok = m.alive[rows].copy()
            if code >= 0:
                same = m.robot[rows] == code
                if other_only:
                    ok &= ~same
                elif frame_index is not None:
                    ok &= ~same | (m.frame[rows] < frame_index - window)
            return ok

        return eligible, lambda: eligible(np.arange(m.n)), fraction

    def query(self, description: Description, *, robot: str | None = None, frame_index: int | None = None,
              k_shortlist: int | None = None, top: int = 1, exclude: int | None = None,
              other_robots_only: bool = False, max_distance: float | None = None,
              timings: dict[str, float] | None = None) -> list[Candidate]:
        """The ``top`` eligible keyframes nearest to ``description`` by d(P, Q), nearest first.

        ``robot`` / ``frame_index`` identify the querying keyframe for the filters (module
        docstring); ``exclude`` overrides the configured window; ``max_distance`` keeps only
        candidates with d <= it (the loop-closure threshold). ``timings``, when given, receives
        the seconds spent in "key", "shortlist", "rerank".
        """
        with compute_threads(self.config.query_threads):
            return self._query(description, robot, frame_index, k_shortlist, top, exclude, other_robots_only,
                               max_distance, timings)

    def _query(self, description: Description, robot: str | None, frame_index: int | None,
               k_shortlist: int | None, top: int, exclude: int | None, other_robots_only: bool,
               max_distance: float | None, timings: dict[str, float] | None) -> list[Candidate]:
        if other_robots_only and robot is None:
            raise ValueError("other_robots_only needs the querying robot")
        if description.descriptors.shape[1] != self.dim:
            raise ValueError(f"descriptor dimension {description.descriptors.shape[1]} != {self.dim}")
        t0 = time.perf_counter()
        keep = top_indices(description, self.config.compression.max_keypoints)
        desc, scores = description.descriptors[keep], description.scores[keep]
        if len(self._rows) == 0 or len(keep) == 0 or top < 1:
            return []
        key = self.key_model.keys(desc[None], scores[None])[0]
        t1 = time.perf_counter()
        window = self.config.exclude_window if exclude is None else int(exclude)
        eligible, eligible_all, fraction = self._eligibility(robot, frame_index, window, other_robots_only)
        k = max(k_shortlist or self.config.k_shortlist, top)
        rows, key_d = self._index.search(key, k, eligible, eligible_all, eligible_fraction=fraction)
        t2 = time.perf_counter()
        result: list[Candidate] = []
        if len(rows):
            g = self._store.gather(rows)
            qp = QueryProjection(self.codec, desc)
            out = rerank(self.codec, qp, g["descriptors"], g["count"], self.config.s, self.config.rerank_batch,
                         self.config.rerank_precision, self.config.error_correction_weight)
            order = np.argsort(out.distance, kind="stable")[:top]
            for i in order:
                d = float(out.distance[i])
                if max_distance is not None and not d <= max_distance:
                    break
                row, n_pairs = int(rows[i]), int(out.num_pairs[i])
                pairs = out.pairs[i, :n_pairs].copy()
                pairs[:, 0] = keep[pairs[:, 0]]
                result.append(Candidate(int(self._meta.key_id[row]), self._robots[self._meta.robot[row]],
                                        int(self._meta.frame[row]), d, float(key_d[i]), pairs,
                                        out.pair_distances[i, :n_pairs].copy()))
        t3 = time.perf_counter()
        if timings is not None:
            timings.update(key=t1 - t0, shortlist=t2 - t1, rerank=t3 - t2)
        return result

    # ---- persistence ------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write everything (config, codec, metadata, store, index) to one .npz file."""
        from pinnet.retrieval.persistence import save_database

        save_database(self, Path(path))

    @classmethod
    def load(cls, path: str | Path) -> "DescriptorDatabase":
        """Read a file written by :meth:`save`; DatabaseFormatError if corrupt or foreign."""
        from pinnet.retrieval.persistence import load_database

        return load_database(Path(path))
