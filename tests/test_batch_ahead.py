"""pinnet.batch.ahead: the next frames' work runs while the current one is used -- in order,
concurrently, with errors handed to their own item, and never far ahead of the consumer."""

from __future__ import annotations

import threading

import pytest

from pinnet.batch.ahead import ahead


def test_results_come_in_the_order_of_the_items_whatever_finishes_first():
    slow_first = threading.Event()

    def fn(k: int) -> int:
        if k == 0:
            slow_first.wait(5.0)       # item 0 finishes only after item 1 has
        else:
            slow_first.set()
        return k * k

    assert [(k, f.result()) for k, f in ahead(range(5), fn, workers=2)] == [(k, k * k) for k in range(5)]


def test_workers_run_at_once_and_one_worker_runs_in_the_callers_thread():
    barrier = threading.Barrier(2, timeout=5.0)   # broken (an error) unless two calls overlap
    assert [f.result() for _, f in ahead(range(4), lambda k: barrier.wait() >= 0, workers=2)] == [True] * 4
    caller = threading.get_ident()
    assert {f.result() for _, f in ahead(range(3), lambda k: threading.get_ident(), workers=1)} == {caller}


@pytest.mark.parametrize("workers", [1, 2])
def test_an_error_is_raised_at_its_own_item_and_later_items_still_come(workers):
    def fn(k: int) -> int:
        if k == 1:
            raise ValueError("corrupt scan 1")
        return k

    got = []
    for k, f in ahead(range(4), fn, workers):
        try:
            got.append(f.result())
        except ValueError as exc:
            got.append(str(exc))
    assert got == [0, "corrupt scan 1", 2, 3]


def test_work_starts_at_most_workers_plus_one_items_ahead_of_the_consumer():
    started: list[int] = []
    lock = threading.Lock()

    def fn(k: int) -> int:
        with lock:
            started.append(k)
        return k

    for k, f in ahead(range(20), fn, workers=2):
        f.result()
        with lock:
            assert max(started) <= k + 2
    assert sorted(started) == list(range(20))


def test_a_consumer_that_stops_early_leaves_the_rest_unstarted():
    started: list[int] = []
    gen = ahead(range(100), started.append, workers=2)
    next(gen)
    gen.close()
    assert len(started) <= 3
