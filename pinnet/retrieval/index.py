"""The key index: an exact 8-bit scan while it is fast enough, HNSW beyond.

Rows are faiss ids (keys are added in row order), so no IndexIDMap is needed.

* **Kind, measured** (100k whitened 256-d keys of the synthetic world, one query, one thread;
  "recall" = planted revisit in the top 16):

      IndexFlatL2                   6.6 ms   recall 0.92 (exact)
      IndexScalarQuantizer 8-bit    1.8 ms   recall 0.91 (fixed range [-1, 1], no training)
      IndexHNSWFlat M=32 efS 64     0.8 ms   recall 0.17;  efS 256: 1.8 ms, 0.41;  1024: 6.0 ms, 0.76
      IndexIVFFlat 1024 nprobe 128  0.8 ms   recall 0.68;  256 lists, nprobe 128: 2.6 ms, 0.83

  Whitened keys spread their information over all 256 dimensions (that is what makes them
  discriminative), which is the worst case for graph and cell based ANN: HNSW needs an
  efSearch that costs as much as the exact scan to get close to its recall. So the default
  ``"sq8"`` flat scan (256 B per key, exact up to 8-bit rounding of unit vectors, incremental,
  supports IDSelector and removal) serves up to ``hnsw_min_rows`` (1M, ~18 ms per query);
  beyond, the keys move once into IndexHNSWFlat. On real keys with cluster structure HNSW
  does far better (APIS.md section 4: recall@8 0.98 at efSearch 64): re-measure, then lower
  the threshold if it holds there.
* **Removal.** HNSW cannot delete, so removal is a tombstone in the database and dead rows
  are filtered out of results; :class:`~pinnet.retrieval.database.DescriptorDatabase`
  compacts (rebuilds this index from the live keys) when tombstones pass a fraction.
* **Filtering.** ``"overfetch"`` asks faiss for more than k and drops ineligible rows,
  growing the request 4x until k survive (no per-query O(N) work, but a restrictive filter
  costs repeated searches); ``"selector"`` hands faiss an ``IDSelectorBitmap`` of eligible
  rows (one O(N / 8) bitmap per query; exact k under any filter; the scan skips ineligible
  rows). ``"auto"`` (default) takes the selector when the caller's estimate of the eligible
  fraction is below ``selector_below``. Measured at 100k keys, 8-bit flat scan, overfetch /
  selector: no filter 1.91 / 2.13 ms, same-robot window 1.94 / 2.36 ms, other robots only
  (30 % eligible) 3.93 / 2.95 ms; with HNSW 0.56 / 0.44, 0.58 / 0.70, 1.54 / 0.57 ms, and there
  the two disagree (61 % same shortlist) because over-fetching an approximate graph loses the
  rows a selector keeps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

__all__ = ["IndexConfig", "KeyIndex"]

FilterMode = Literal["auto", "overfetch", "selector"]
FlatCodec = Literal["sq8", "fp32"]


@dataclass(frozen=True)
class IndexConfig:
    flat: FlatCodec = "sq8"          # storage of the exact scan
    hnsw_min_rows: int = 1_000_000   # switch to IndexHNSWFlat at this many rows
    hnsw_m: int = 32
    ef_construction: int = 40
    ef_search: int = 256             # raised to the requested k when that is larger
    filter_mode: FilterMode = "auto"
    selector_below: float = 0.5      # "auto": IDSelector when the eligible fraction is below this
    overfetch: float = 2.0           # first request = k * overfetch + 8

    def __post_init__(self) -> None:
        if self.filter_mode not in ("auto", "overfetch", "selector"):
            raise ValueError(f"unknown filter_mode {self.filter_mode!r}")
        if self.flat not in ("sq8", "fp32"):
            raise ValueError(f"unknown flat codec {self.flat!r}")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _faiss():  # noqa: ANN202 - imported lazily: importing pinnet.retrieval must stay cheap
    import faiss

    return faiss


class KeyIndex:
    def __init__(self, dim: int, config: IndexConfig | None = None) -> None:
        self.dim = int(dim)
        self.config = config or IndexConfig()
        self._index = self._empty("flat")

    # ---- construction -----------------------------------------------------------------------

    def _empty(self, kind: str):  # noqa: ANN202
        faiss = _faiss()
        if kind == "flat" and self.config.flat == "fp32":
            return faiss.IndexFlatL2(self.dim)
        if kind == "flat":
            # keys are unit vectors: every component lies in [-1, 1], so a fixed uniform range
            # needs no training and never clips (step 2/255)
            idx = faiss.IndexScalarQuantizer(self.dim, faiss.ScalarQuantizer.QT_8bit_uniform, faiss.METRIC_L2)
            idx.train(np.stack([np.full(self.dim, -1.0, np.float32), np.full(self.dim, 1.0, np.float32)]))
            return idx
        idx = faiss.IndexHNSWFlat(self.dim, self.config.hnsw_m)
        idx.hnsw.efConstruction = self.config.ef_construction
        idx.hnsw.efSearch = self.config.ef_search
        return idx

    @property
    def kind(self) -> str:
        return "hnsw" if isinstance(self._index, _faiss().IndexHNSW) else "flat"

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def add(self, keys: np.ndarray) -> None:
        """Append keys (n, dim) as the next n rows."""
        x = np.ascontiguousarray(keys, np.float32).reshape(-1, self.dim)
        if self.kind == "flat" and len(self) + len(x) >= self.config.hnsw_min_rows:
            self.rebuild(np.concatenate([self.keys(), x]))
            return
        self._index.add(x)

    def rebuild(self, keys: np.ndarray) -> None:
        """Replace the contents by ``keys`` (rows 0..n-1), choosing flat or HNSW by size."""
        x = np.ascontiguousarray(keys, np.float32).reshape(-1, self.dim)
        self._index = self._empty("hnsw" if len(x) >= self.config.hnsw_min_rows else "flat")
        if len(x):
            self._index.add(x)

    def keys(self) -> np.ndarray:
        """All stored keys (n, dim) as the index holds them (8-bit rounded for "sq8"; re-adding
        them reproduces the same codes)."""
        n = len(self)
        return self._index.reconstruct_n(0, n) if n else np.zeros((0, self.dim), np.float32)

    # ---- search -----------------------------------------------------------------------------

    def _search(self, q: np.ndarray, k: int, sel=None) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
        faiss = _faiss()
        if self.kind == "hnsw":
            params = faiss.SearchParametersHNSW()
            params.efSearch = max(self.config.ef_search, k)
        else:
            params = faiss.SearchParameters()
        if sel is not None:
            params.sel = sel
        dist, rows = self._index.search(q, k, params=params)
        keep = rows[0] >= 0
        return rows[0][keep], dist[0][keep]

    def search(self, key: np.ndarray, k: int, eligible: Callable[[np.ndarray], np.ndarray],
               eligible_all: Callable[[], np.ndarray] | None = None, mode: FilterMode | None = None,
               eligible_fraction: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest eligible rows and their squared L2 key distances, nearest first.

        ``eligible(rows) -> bool mask`` filters candidate rows; ``eligible_all() -> (n,) mask``
        is used by the selector mode (defaults to ``eligible(arange(n))``);
        ``eligible_fraction`` is the caller's estimate, used by ``mode="auto"``.
        """
        n = len(self)
        if n == 0 or k <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        q = np.ascontiguousarray(key, np.float32).reshape(1, self.dim)
        mode = mode or self.config.filter_mode
        if mode == "auto":
            low = eligible_fraction is not None and eligible_fraction < self.config.selector_below
            mode = "selector" if low else "overfetch"
        if mode == "selector":
            mask = eligible_all() if eligible_all is not None else eligible(np.arange(n))
            if not mask.any():
                return np.zeros(0, np.int64), np.zeros(0, np.float32)
            bits = np.packbits(mask.astype(np.uint8), bitorder="little")
            sel = _faiss().IDSelectorBitmap(n, _faiss().swig_ptr(bits))
            rows, dist = self._search(q, min(k, n), sel)  # bits stays alive until here
            return rows.astype(np.int64), dist
        want = min(n, int(k * self.config.overfetch) + 8)
        while True:
            rows, dist = self._search(q, want)
            ok = eligible(rows)
            if ok.sum() >= k or want >= n:
                return rows[ok][:k].astype(np.int64), dist[ok][:k]
            want = min(n, want * 4)

    # ---- persistence ------------------------------------------------------------------------

    def serialize(self) -> np.ndarray:
        return _faiss().serialize_index(self._index)

    @classmethod
    def deserialize(cls, blob: np.ndarray, dim: int, config: IndexConfig) -> "KeyIndex":
        faiss = _faiss()
        out = cls(dim, config)
        index = faiss.deserialize_index(np.ascontiguousarray(blob, np.uint8))
        kinds = (faiss.IndexFlatL2, faiss.IndexScalarQuantizer, faiss.IndexHNSWFlat)
        if index.d != dim or not isinstance(index, kinds):
            raise ValueError(f"stored index is {type(index).__name__} of dim {index.d}, expected dim {dim}")
        if isinstance(index, faiss.IndexHNSW):
            index.hnsw.efSearch = config.ef_search
        out._index = index
        return out

    def nbytes(self) -> int:
        """Approximate memory: stored keys, plus the HNSW neighbour lists (int32 links)."""
        n = len(self)
        if self.kind == "hnsw":
            return n * self.dim * 4 + int(self._index.hnsw.neighbors.size()) * 4
        return n * (self.dim if isinstance(self._index, _faiss().IndexScalarQuantizer) else 4 * self.dim)
