"""Per-stage wall-clock times of a batch run, summarised as median / mean / p90 milliseconds."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

__all__ = ["StageTimer"]


class StageTimer:
    """``with timer("describe"): ...`` adds one sample to that stage. Safe from several threads
    (the batch tools time frames made side by side, ``pinnet.batch.ahead``)."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = defaultdict(list)
        self._lock = threading.Lock()

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, (time.perf_counter() - t0) * 1e3)

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            self.samples[stage].append(float(ms))

    def summary(self) -> dict[str, dict[str, float]]:
        """stage -> {"median", "mean", "p90", "total", "count"} in ms."""
        out = {}
        for stage, xs in self.samples.items():
            a = np.asarray(xs, np.float64)
            out[stage] = {"median": round(float(np.median(a)), 2), "mean": round(float(a.mean()), 2),
                          "p90": round(float(np.percentile(a, 90)), 2), "total": round(float(a.sum()), 1),
                          "count": int(len(a))}
        return out
