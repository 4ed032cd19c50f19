"""Readers and writers for the batch tools' JSON Lines results (DESIGN.md "Contracts").

Loop detection (``pinnet detect-loops``), one line per query frame::

    {"query": i, "match": j | null, "distance": d, "T": [16 floats, row-major] | null}

``T`` is match-from-query. ``distance`` may be ``null`` when ``match`` is ``null`` (it is then
read as +inf: never a detection at any threshold). ``T`` may be absent for methods that do not
estimate a pose (Scan Context, global-descriptor methods).

Registration (``pinnet register-pairs``)::

    {"source": i, "target": j, "T": [16 floats], ...}

with ``T`` target-from-source; any further keys are kept in :attr:`PairResult.extra`.

Every reader raises :class:`ValueError` naming ``file:line`` and the offending field, because
a silently skipped or mis-parsed line would shift every metric computed from the file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pinnet.datasets import read_kitti_poses  # re-exported: one pose-file parser in the project

__all__ = [
    "LoopResult",
    "PairResult",
    "read_loop_results",
    "write_loop_results",
    "read_pair_results",
    "write_pair_results",
    "loop_results_to_arrays",
    "pair_results_to_arrays",
    "read_kitti_poses",
]

# A rigid transform's last row must be (0, 0, 0, 1); a wrong one usually means a 3x4 KITTI
# row was padded incorrectly or the matrix was written column-major.
_LAST_ROW_TOL = 1e-6


@dataclass(frozen=True)
class LoopResult:
    """One loop-detection answer: the best match for ``query`` (or none)."""

    query: int
    match: int | None
    distance: float  # lower = more similar; +inf when there is no match
    T: np.ndarray | None = None  # (4, 4) match-from-query


@dataclass(frozen=True)
class PairResult:
    """One registration answer: ``T`` (4, 4) is target-from-source."""

    source: int
    target: int
    T: np.ndarray
    extra: Mapping[str, Any] = field(default_factory=dict)


def _iter_json_objects(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    with path.open("r", encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue  # tolerate blank lines (e.g. a trailing newline pair)
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(
                    f"{path}:{lineno}: invalid JSON ({exc.msg} at column {exc.colno})"
                ) from None
            if not isinstance(obj, dict):
                raise ValueError(
                    f"{path}:{lineno}: expected a JSON object, got {type(obj).__name__}"
                )
            yield lineno, obj


def _index(obj: Mapping[str, Any], key: str, where: str, *, nullable: bool = False) -> int | None:
    if key not in obj:
        raise ValueError(f"{where}: missing field {key!r}")
    value = obj[key]
    if value is None and nullable:
        return None
    # bool is an int subclass in Python; "match": true is certainly a bug upstream.
    if isinstance(value, bool) or not isinstance(value, int):
        kind = "an integer or null" if nullable else "an integer"
        raise ValueError(f"{where}: field {key!r} must be {kind}, got {value!r}")
    if value < 0:
        raise ValueError(f"{where}: field {key!r} must be >= 0, got {value}")
    return value


def _transform(obj: Mapping[str, Any], where: str, *, required: bool) -> np.ndarray | None:
    if "T" not in obj:
        if required:
            raise ValueError(f"{where}: missing field 'T'")
        return None
    value = obj["T"]
    if value is None:
        if required:
            raise ValueError(f"{where}: field 'T' must be a list of 16 numbers, got null")
        return None
    if not isinstance(value, list) or len(value) != 16:
        size = len(value) if isinstance(value, list) else type(value).__name__
        raise ValueError(f"{where}: field 'T' must be a list of 16 numbers (row-major 4x4), got {size}")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise ValueError(f"{where}: field 'T' must contain only numbers")
    T = np.asarray(value, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: field 'T' contains NaN or infinity")
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > _LAST_ROW_TOL:
        raise ValueError(f"{where}: field 'T' last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def _distance(obj: Mapping[str, Any], where: str, has_match: bool) -> float:
    if "distance" not in obj:
        raise ValueError(f"{where}: missing field 'distance'")
    value = obj["distance"]
    if value is None:
        if has_match:
            raise ValueError(f"{where}: field 'distance' is null but 'match' is set")
        return math.inf
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: field 'distance' must be a number or null, got {value!r}")
    d = float(value)
    if math.isnan(d):
        raise ValueError(f"{where}: field 'distance' is NaN")
    return d


def read_loop_results(path: str | Path) -> list[LoopResult]:
    """Read a ``detect-loops`` JSON Lines file; one :class:`LoopResult` per line, file order."""
    path = Path(path)
    results: list[LoopResult] = []
    first_line: dict[int, int] = {}
    for lineno, obj in _iter_json_objects(path):
        where = f"{path}:{lineno}"
        query = _index(obj, "query", where)
        assert query is not None
        match = _index(obj, "match", where, nullable=True)
        distance = _distance(obj, where, match is not None)
        T = _transform(obj, where, required=False)
        if query in first_line:
            raise ValueError(f"{where}: query {query} already given on line {first_line[query]}")
        first_line[query] = lineno
        results.append(LoopResult(query=query, match=match, distance=distance, T=T))
    return results


def read_pair_results(path: str | Path) -> list[PairResult]:
    """Read a ``register-pairs`` JSON Lines file; one :class:`PairResult` per line."""
    path = Path(path)
    results: list[PairResult] = []
    for lineno, obj in _iter_json_objects(path):
        where = f"{path}:{lineno}"
        source = _index(obj, "source", where)
        target = _index(obj, "target", where)
        T = _transform(obj, where, required=True)
        assert source is not None and target is not None and T is not None
        extra = {k: v for k, v in obj.items() if k not in ("source", "target", "T")}
        results.append(PairResult(source=source, target=target, T=T, extra=extra))
    return results


def _json_transform(T: np.ndarray | None) -> list[float] | None:
    if T is None:
        return None
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T must be 4x4, got shape {T.shape}")
    return [float(v) for v in T.reshape(-1)]


def write_loop_results(path: str | Path, results: Iterable[LoopResult]) -> Path:
    """Write results in the ``detect-loops`` contract (non-finite distances become ``null``)."""
    path = Path(path)
    with path.open("w", encoding="utf-8") as fh:
        for r in results:
            d = float(r.distance)
            line = {
                "query": int(r.query),
                "match": None if r.match is None else int(r.match),
                # strict JSON has no Infinity; null means "no usable distance"
                "distance": d if math.isfinite(d) else None,
                "T": _json_transform(r.T),
            }
            fh.write(json.dumps(line, allow_nan=False) + "\n")
    return path


def write_pair_results(path: str | Path, results: Iterable[PairResult]) -> Path:
    """Write results in the ``register-pairs`` contract (extra keys follow the fixed ones)."""
    path = Path(path)
    with path.open("w", encoding="utf-8") as fh:
        for r in results:
            clash = {"source", "target", "T"} & set(r.extra)
            if clash:
                raise ValueError(f"extra fields may not redefine {sorted(clash)}")
            line: dict[str, Any] = {
                "source": int(r.source), "target": int(r.target), "T": _json_transform(r.T)
            }
            line.update(r.extra)
            fh.write(json.dumps(line, allow_nan=False) + "\n")
    return path


def loop_results_to_arrays(results: Iterable[LoopResult]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(queries, matches, distances)`` arrays; a missing match is ``-1`` with distance +inf."""
    rs = list(results)
    queries = np.fromiter((r.query for r in rs), dtype=np.int64, count=len(rs))
    matches = np.fromiter((-1 if r.match is None else r.match for r in rs), dtype=np.int64, count=len(rs))
    distances = np.fromiter(
        (math.inf if r.match is None else r.distance for r in rs), dtype=np.float64, count=len(rs)
    )
    return queries, matches, distances


def pair_results_to_arrays(results: Iterable[PairResult]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(sources, targets, T)`` with ``T`` of shape (K, 4, 4) target-from-source."""
    rs = list(results)
    sources = np.fromiter((r.source for r in rs), dtype=np.int64, count=len(rs))
    targets = np.fromiter((r.target for r in rs), dtype=np.int64, count=len(rs))
    T = np.stack([r.T for r in rs]) if rs else np.zeros((0, 4, 4))
    return sources, targets, T


