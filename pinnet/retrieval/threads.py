"""Thread counts for one query: small kernels are faster single-threaded on a shared machine.

Measured on the 2-core machine under others' load (load average 4-8): a re-rank matmul of
16 x 384 x 384 x 256 took 28 ms on one thread and 36 ms on two; faiss PQ encoding of one
keyframe 2.4 ms on one OpenMP thread and 7.6 ms on two; a torch sum over 37k floats took
8 ms with the two-thread pool (waiting for a busy core at every barrier) against microseconds
on one. Settings are process-wide, so they are changed only for the duration of a call and
restored after (not safe against other threads changing them at the same time).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["faiss_threads", "compute_threads"]


@contextmanager
def faiss_threads(n: int | None) -> Iterator[None]:
    """Run faiss with ``n`` OpenMP threads inside the block (None: leave as is)."""
    if n is None:
        yield
        return
    import faiss

    old = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(n)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(old)


@contextmanager
def compute_threads(n: int | None) -> Iterator[None]:
    """torch intra-op threads and faiss OpenMP threads set to ``n`` inside the block."""
    if n is None:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with faiss_threads(n):
            yield
    finally:
        torch.set_num_threads(old)
