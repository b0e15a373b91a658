"""Executors: the same results in input order everywhere, a bounded window, errors and addresses."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from aeromap.errors import InputError
from aeromap.execute import DaskExecutor, ProcessExecutor, Scheduler, SerialExecutor, make_executor

# ------------------------------------------------------------------ task functions (top level: they pickle)


def reduce_item(seed: int) -> tuple[int, int, np.ndarray]:
    """Item, process and a seeded random array's reductions (bit-for-bit reproducible)."""
    a = np.random.default_rng(seed).standard_normal((300, 200))
    return seed, os.getpid(), np.concatenate([a.sum(axis=0), np.sort(a, axis=None)[::997], [a.std()]])


#: tasks of :func:`sleepy`; the first ones take the longest
SLEEPY_ITEMS = 10
SLEEP = 0.03


def sleepy(i: int) -> tuple[int, float, float]:
    """The item, and when (wall clock) its task started and ended."""
    start = time.time()
    time.sleep(SLEEP * (SLEEPY_ITEMS - i))
    return i, start, time.time()


def most_at_once(spans: list[tuple[float, float]]) -> int:
    """The largest number of the (start, end) spans that were running at one moment."""
    return max(sum(s <= t < e for s, e in spans) for t, _ in spans)


def identity(i: int) -> int:
    return i


def fresh(_) -> bytes:
    return os.urandom(16)


class Rejected(Exception):
    """An exception type of our own, to see that it arrives as itself."""


def fail_on_three(i: int) -> int:
    if i == 3:
        raise Rejected(f"item {i} is not wanted")
    return i


class Counted:
    """A sized iterable that counts the items taken from it (= the tasks submitted)."""

    def __init__(self, items):
        self.items = list(items)
        self.taken = 0

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        for item in self.items:
            self.taken += 1
            yield item


# ------------------------------------------------------------------ executors (started once per module)


@pytest.fixture(scope="module")
def process_executor():
    with ProcessExecutor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def dask_executor():
    with DaskExecutor(workers=2) as ex:
        yield ex


@pytest.fixture(params=["serial", "process", "dask"])
def executor(request):
    if request.param == "serial":
        return SerialExecutor()
    return request.getfixturevalue(f"{request.param}_executor")


# ------------------------------------------------------------------ tests


def test_every_executor_gives_the_same_results_in_input_order(executor):
    items = list(range(20))
    expected = [reduce_item(i) for i in items]
    calls = []
    got = list(executor.map(reduce_item, items, progress=lambda done, total: calls.append((done, total))))
    assert [g[0] for g in got] == items
    for (_, _, values), (_, _, truth) in zip(got, expected):
        assert values.dtype == truth.dtype and values.tobytes() == truth.tobytes()
    assert calls == [(k, 20) for k in range(1, 21)]
    pids = {g[1] for g in got}
    if isinstance(executor, SerialExecutor):
        assert pids == {os.getpid()}
    else:
        assert executor.workers == 2 and os.getpid() not in pids


def test_uneven_durations_still_come_in_input_order_with_a_bounded_window(executor):
    items = Counted(range(SLEEPY_ITEMS))
    got, in_flight = [], []
    progress = lambda done, total: in_flight.append(items.taken - done)   # noqa: E731
    for result in executor.map(sleepy, items, progress=progress, max_in_flight=3):
        got.append(result)
        # submitted, not yet yielded: the window is full (workers kept busy) but never more
        assert items.taken - len(got) == min(3, SLEEPY_ITEMS - len(got))
    assert [i for i, _, _ in got] == list(range(SLEEPY_ITEMS))
    assert in_flight == [min(3, SLEEPY_ITEMS - k) for k in range(1, SLEEPY_ITEMS + 1)]
    # the serial executor runs one task at a time, the others two (their workers)
    assert most_at_once([(s, e) for _, s, e in got]) == (1 if isinstance(executor, SerialExecutor) else 2)


def test_the_window_defaults_to_twice_the_workers(executor):
    items = Counted(range(12))
    for k, result in enumerate(executor.map(identity, items), 1):
        assert result == k - 1
        assert items.taken - k == min(2 * executor.workers, 12 - k)
    assert list(executor.map(identity, [])) == []


def test_a_resting_pool_lets_its_processes_go_and_starts_new_ones():
    """While the mapping runs alone, the pool's processes (and their memory) are gone; the next
    tasks run in new ones, with the same results."""
    with ProcessExecutor(2) as executor:
        before = list(executor.map(reduce_item, range(6)))
        processes = list(executor._pool._processes.values())
        executor.rest()
        assert processes and not any(p.is_alive() for p in processes)
        after = list(executor.map(reduce_item, range(6)))
    assert {pid for _, pid, _ in after}.isdisjoint({pid for _, pid, _ in before})
    assert all(a[2].tobytes() == b[2].tobytes() for a, b in zip(after, before))


#: In a process of its own (a test process's heap has free blocks of earlier tests to reuse):
#: 400 MB of small blocks written and freed behind one still held (``litter``), then ``{release}``;
#: prints the resident MB at the start, once they are freed and after ``{release}``.
HEAP_SCRIPT = """
import ctypes, os, sys
from aeromap.execute import trim_heap
from aeromap.project import Project
def resident():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
def litter():
    blocks = [libc.malloc(4000) for _ in range(100_000)]
    for address in blocks:
        ctypes.memset(address, 1, 4000)
    for address in blocks[:-1]:
        libc.free(address)
    return resident()
start = resident()
{release}
print(start, freed, resident())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim is Linux's")
@pytest.mark.parametrize("release", ["freed = litter()\ntrim_heap()",
                                     "with Project(sys.argv[1]).stage('litter'):\n    freed = litter()"],
                         ids=["trim_heap", "end of a stage"])
def test_trimming_the_heap_gives_freed_memory_back(release, tmp_path):
    """Small blocks freed behind one still held stay with the process, as COLMAP's and the DTM
    fit's do, until the heap is trimmed: by hand, or when a project's stage ends."""
    run = subprocess.run([sys.executable, "-c", HEAP_SCRIPT.format(release=release), str(tmp_path / "project")],
                         capture_output=True, text=True, check=True)
    start, freed, trimmed = map(float, run.stdout.split())
    assert freed - start > 300 and trimmed - start < 100


def test_equal_items_run_once_each(executor):
    """Tasks are not taken for pure functions (Dask would run equal calls once)."""
    assert len(set(executor.map(fresh, [0] * 6))) == 6


def test_an_error_in_a_task_reaches_the_caller_as_itself(executor):
    got = []
    with pytest.raises(Rejected, match="item 3 is not wanted"):
        for result in executor.map(fail_on_three, range(8)):
            got.append(result)
    assert got == [0, 1, 2]
    assert list(executor.map(identity, range(4))) == [0, 1, 2, 3]     # still usable


def test_make_executor_maps_the_options(dask_executor):
    assert Scheduler("dask") is Scheduler.DASK
    with make_executor() as ex:
        assert isinstance(ex, ProcessExecutor) and ex.workers == os.cpu_count()
    with make_executor("local", 2) as ex:
        assert isinstance(ex, ProcessExecutor) and ex.describe() == "local process pool (2 workers)"
    for args in [("serial",), (None, 1), (Scheduler.LOCAL, 1)]:
        with make_executor(*args) as ex:
            assert isinstance(ex, SerialExecutor) and ex.describe() == "serial (1 worker)"
    address = dask_executor.address
    with make_executor(address) as ex:                  # a running scheduler, by its address
        assert isinstance(ex, DaskExecutor) and ex.workers == 2
        assert ex.describe() == f"dask {address} (2 workers)"
        assert list(ex.map(identity, range(5))) == [0, 1, 2, 3, 4]
    assert dask_executor.workers == 2                   # still running: only the client closed
    for args in [(address, 2), ("serial", 3), (None, 0)]:
        with pytest.raises(InputError):
            make_executor(*args)


def test_an_unreachable_scheduler_is_an_input_error_soon():
    with socket.socket() as s:                          # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    with pytest.raises(InputError, match=re.escape(f"{address}: no Dask scheduler answered within 1 s")):
        DaskExecutor(address, timeout=1)


@pytest.mark.parametrize("bad", ["foo://host:8786", "tcp://", "no-such-scheduler"])
def test_a_malformed_scheduler_is_an_input_error_at_once(bad, monkeypatch):
    import distributed

    def no_connection(*args, **kwargs):
        raise AssertionError("a malformed address must be refused before connecting")

    monkeypatch.setattr(distributed, "Client", no_connection)
    with pytest.raises(InputError, match=re.escape(bad)):
        make_executor(bad)
