"""The ANN index over global keys: exact IndexFlatL2 while small, IndexHNSWFlat once large.

Rows are faiss ids (keys are added in row order), so no IndexIDMap is needed.

* **Switch.** Below ``hnsw_min_rows`` a flat scan is exact and about as fast as HNSW (one
  256-d query against 10k keys is ~1 ms); HNSW costs ~0.15 ms per added key and ~3x memory
  for the graph. At the threshold the flat keys are re-added into an HNSW graph once.
* **Removal.** HNSW cannot delete, so removal is a tombstone in the database and dead rows
  are filtered out of results; :class:`~pinnet.retrieval.database.DescriptorDatabase`
  compacts (rebuilds this index from the live keys) when tombstones pass a fraction.
* **Filtering.** Two strategies, measured in ``bench/retrieval_speed.py``:
  ``"overfetch"`` asks faiss for more than k and drops ineligible rows, growing the request
  4x until k survive (cost ~ k / eligible fraction, no per-query O(N) work);
  ``"selector"`` hands faiss an ``IDSelectorBitmap`` of eligible rows (one O(N / 8) bitmap per
  query, exact k even under restrictive filters, but HNSW still walks ineligible nodes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

__all__ = ["IndexConfig", "KeyIndex"]

FilterMode = Literal["overfetch", "selector"]


@dataclass(frozen=True)
class IndexConfig:
    hnsw_min_rows: int = 20_000
    hnsw_m: int = 32
    ef_construction: int = 40
    ef_search: int = 64          # raised to the requested k when that is larger
    filter_mode: FilterMode = "overfetch"
    overfetch: float = 2.0       # first request = k * overfetch + 8

    def __post_init__(self) -> None:
        if self.filter_mode not in ("overfetch", "selector"):
            raise ValueError(f"unknown filter_mode {self.filter_mode!r}")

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
        if kind == "flat":
            return faiss.IndexFlatL2(self.dim)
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
        """All stored keys (n, dim); both index kinds keep the raw vectors."""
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
               eligible_all: Callable[[], np.ndarray] | None = None,
               mode: FilterMode | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest eligible rows and their squared L2 key distances, nearest first.

        ``eligible(rows) -> bool mask`` filters candidate rows; ``eligible_all() -> (n,) mask``
        is used by the selector mode (defaults to ``eligible(arange(n))``).
        """
        n = len(self)
        if n == 0 or k <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        q = np.ascontiguousarray(key, np.float32).reshape(1, self.dim)
        mode = mode or self.config.filter_mode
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
        if index.d != dim or not isinstance(index, (faiss.IndexFlatL2, faiss.IndexHNSWFlat)):
            raise ValueError(f"stored index is {type(index).__name__} of dim {index.d}, expected dim {dim}")
        if isinstance(index, faiss.IndexHNSW):
            index.hnsw.efSearch = config.ef_search
        out._index = index
        return out

    def nbytes(self) -> int:
        """Approximate memory: raw keys, plus the HNSW neighbour lists (int32 links)."""
        n = len(self)
        extra = 0
        if self.kind == "hnsw":
            extra = int(self._index.hnsw.neighbors.size()) * 4
        return n * self.dim * 4 + extra
