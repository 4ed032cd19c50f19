"""Writing JSON Lines results safely: one flushed line per record into ``<out>.partial``,
renamed to ``<out>`` only when the run completes, so an interrupted run never leaves a file
that looks finished (the partial file keeps every line written so far)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

__all__ = ["JsonLinesWriter", "transform_list", "finite_or_none"]


def transform_list(T: np.ndarray | None) -> list[float] | None:
    """4x4 -> 16 floats, row-major (the contract's ``T``); None stays None."""
    if T is None:
        return None
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None
    return [float(v) for v in T.reshape(-1)]


def finite_or_none(x: float | None) -> float | None:
    """Strict JSON has no NaN / Infinity: those become null."""
    return None if x is None or not math.isfinite(float(x)) else float(x)


class JsonLinesWriter:
    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise ValueError(f"{self.path}: --out must be a file, not a folder")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._fh = self.partial.open("w", encoding="utf-8")
        self.lines = 0

    def write(self, record: dict[str, Any]) -> None:
        self._fh.write(json.dumps(record, allow_nan=False) + "\n")
        self._fh.flush()
        self.lines += 1

    def __enter__(self) -> "JsonLinesWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._fh.close()
        if exc_type is None:
            os.replace(self.partial, self.path)
