"""map_threads and threads_for: order, errors, progress and cancel of the per-scan thread pool."""

import threading
import time

import pytest

from btf_core.errors import BTFCancelled, BTFValueError
from btf_core.util import map_threads, threads_for


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_results_keep_the_order_of_the_items(threads):
    # Later items finish first; the results still come back in the items' order.
    def slow(x):
        time.sleep(0.1 * (4 - x))
        return x * 10

    finished = []
    assert map_threads(slow, range(4), threads=threads, done=finished.append) == [0, 10, 20, 30]
    assert sorted(finished) == [0, 1, 2, 3]
    if threads > 1:
        assert finished != [0, 1, 2, 3]  # reported as they finish


def test_work_runs_side_by_side_and_done_on_the_calling_thread():
    seen, callers = set(), []
    barrier = threading.Barrier(3, timeout=10)

    def work(x):
        barrier.wait()  # only returns if all three run at once
        seen.add(threading.get_ident())
        return x

    assert map_threads(work, range(3), threads=3, done=lambda i: callers.append(threading.get_ident())) == [0, 1, 2]
    assert len(seen) == 3
    assert set(callers) == {threading.get_ident()}


def test_the_first_failing_item_in_order_is_raised():
    def work(x):
        if x == 1:
            time.sleep(0.1)
            raise BTFValueError("item 1")
        if x == 2:
            raise BTFValueError("item 2")
        return x

    with pytest.raises(BTFValueError, match="item 1"):
        map_threads(work, range(3), threads=3)
    with pytest.raises(BTFValueError, match="item 1"):
        map_threads(work, range(3), threads=1)


def test_a_cancel_from_done_stops_the_items_not_started():
    started = []

    def work(x):
        started.append(x)
        time.sleep(0.05)
        return x

    def done(i):
        raise BTFCancelled("cancelled")

    with pytest.raises(BTFCancelled):
        map_threads(work, range(10), threads=2, done=done)
    assert len(started) < 10


def test_threads_for_memory():
    assert threads_for(3, 0) == 3
    assert threads_for(3, 1) == 3  # a byte each fits anywhere
    assert threads_for(3, 1e18) == 1  # an exabyte each: one at a time
