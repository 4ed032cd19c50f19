"""Keyframe retrieval: a descriptor database with a sublinear shortlist and the paper's
inter-scan distance for re-ranking, and compact keyframe encodings.

Submodules, one job each:
``distance`` (d(P, Q), exact and batched), ``global_key`` (pooled per-keyframe key),
``compression`` (saliency cap + fp16 / int8 / PQ codecs, bytes per keyframe), ``rerank``
(d(P, Q) on compressed candidates), ``index`` (faiss flat / HNSW key index with filters),
``store`` (block storage of encoded keyframes), ``database`` (``DescriptorDatabase``),
``persistence`` (one-file save / load), ``synthetic`` (clustered descriptors with planted
revisits), ``distortion`` (how much compression moves d(P, Q)).

Names below resolve lazily (PEP 562): ``import pinnet.retrieval`` imports neither torch nor
faiss.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pinnet._lazy import lazy_exports

_EXPORTS = {
    "PAPER_S": "distance",
    "BatchDistances": "distance",
    "scan_distance": "distance",
    "batched_scan_distances": "distance",
    "GlobalKeyConfig": "global_key",
    "GlobalKeyModel": "global_key",
    "CompressionConfig": "compression",
    "EncodedDescription": "compression",
    "KeyframeCodec": "compression",
    "IndexConfig": "index",
    "KeyIndex": "index",
    "DatabaseConfig": "database",
    "Candidate": "database",
    "DescriptorDatabase": "database",
    "DatabaseFormatError": "persistence",
    "SyntheticConfig": "synthetic",
    "SyntheticWorld": "synthetic",
    "DistortionRow": "distortion",
    "distortion_report": "distortion",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .compression import CompressionConfig, EncodedDescription, KeyframeCodec
    from .database import Candidate, DatabaseConfig, DescriptorDatabase
    from .distance import PAPER_S, BatchDistances, batched_scan_distances, scan_distance
    from .distortion import DistortionRow, distortion_report
    from .global_key import GlobalKeyConfig, GlobalKeyModel
    from .index import IndexConfig, KeyIndex
    from .persistence import DatabaseFormatError
    from .synthetic import SyntheticConfig, SyntheticWorld


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
