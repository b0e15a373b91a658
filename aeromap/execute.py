"""Where per-image and per-window work runs: a local process pool by default, Dask on request.

Every executor has one method that matters, :meth:`Executor.map`: ``fn`` over ``items`` with
the results yielded **in input order**, each as soon as it and all before it are done, and at
most ``max_in_flight`` tasks submitted but not yet yielded, so a caller can stream results to
disk while memory stays bounded however many items there are::

    with make_executor(scheduler, workers) as ex:
        for tile in ex.map(render_window, windows, progress=tick):
            writer.write(tile)

``fn`` must be a top-level (picklable) function and the items and results picklable; an
exception raised by ``fn`` reaches the caller with its own type and message.

:func:`make_executor` picks the executor from two options (the CLI's ``--scheduler`` and
``--workers``):

=========================  ============  =================================================
``scheduler``              ``workers``   executor
=========================  ============  =================================================
``None`` or ``"local"``    N or None     :class:`ProcessExecutor`, N (default: all cores)
                                         processes; N = 1 is :class:`SerialExecutor`
``"serial"``               None or 1     :class:`SerialExecutor`: in this process
``"dask"``                 N or None     :class:`DaskExecutor` on a ``LocalCluster`` of N
                                         (default: all cores) processes, one task each
an address                 None          :class:`DaskExecutor` connected to a running
(``tcp://host:8786``)                    Dask scheduler, whose workers do the work
=========================  ============  =================================================

So ``--scheduler tcp://host:8786`` is ``make_executor("tcp://host:8786")`` and
``--workers N`` on a Dask cluster of one's own is ``make_executor("dask", N)``.

Worker processes are started with ``forkserver``, not ``fork``: once a numba ``parallel=True``
kernel has run in a process (OpenMP threads), a forked child is killed by libgomp ("fork()
called from a process already using GNU OpenMP, this is unsafe"), and GDAL, OpenCV and the
progress bars keep threads too. The fork server imports :data:`PRELOAD` once, so each worker
starts without re-importing numpy, numba, OpenCV and GDAL. numba kernels compiled with
``cache=True`` are still loaded (or, with a cold cache, compiled) once in every process.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import enum
import itertools
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

from aeromap.errors import InputError

T = TypeVar("T")
R = TypeVar("R")

#: Seconds to wait for a Dask scheduler to answer before giving up on its address.
CONNECT_TIMEOUT = 10.0

#: Seconds the local pool's workers get to end their tasks when a run stops on an error or Ctrl-C.
ABANDON_GRACE_S = 2.0

#: Modules the process pool's fork server imports once, so that its workers inherit them.
PRELOAD = ("numpy", "numba", "cv2", "rasterio")

#: ``host:port`` or ``scheme://…``: a scheduler address rather than a :class:`Scheduler` name.
_ADDRESS = re.compile(r"\w+://.*|[\w.\-\[\]:]+:\d+")


class Scheduler(str, enum.Enum):
    """Where the work runs (besides these names, a Dask scheduler address is accepted)."""

    SERIAL = "serial"   # in this process, one item at a time
    LOCAL = "local"     # a pool of local processes
    DASK = "dask"       # a Dask LocalCluster of our own


class Executor(abc.ABC):
    """Runs a function over many items in parallel; subclasses say where."""

    @property
    @abc.abstractmethod
    def workers(self) -> int:
        """Number of tasks that run at the same time."""

    @abc.abstractmethod
    def describe(self) -> str:
        """One line for reports and logs, e.g. ``"dask tcp://10.0.0.5:8786 (8 workers)"``."""

    @abc.abstractmethod
    def _submit(self, fn: Callable[[T], R], item: T) -> Any:
        """Start ``fn(item)``; return a future (anything with ``result()``)."""

    def _cancel(self, futures: Sequence[Any]) -> None:
        """Drop tasks whose results will not be asked for."""
        for future in futures:
            future.cancel()

    def rest(self) -> None:
        """Let the workers' memory go while this process works alone for a long while (the
        SfM's mapping): a local pool's processes stop, and the next task starts new ones; Dask's
        workers stay (they may be other machines', and hold the cluster's state)."""

    def map(self, fn: Callable[[T], R], items: Iterable[T], *,
            progress: Callable[[int, int], None] | None = None,
            max_in_flight: int | None = None) -> Iterator[R]:
        """``fn(item)`` for each item, yielded in input order.

        At most ``max_in_flight`` (default: twice :attr:`workers`) tasks are submitted and not
        yet yielded; items are taken from ``items`` only as they are submitted (an iterable
        without ``len`` is read into a list first, for the total). ``progress(done, total)`` is
        called before each result is yielded. Abandoning the iterator cancels pending tasks.
        """
        items = items if isinstance(items, Sized) else list(items)
        total = len(items)
        ahead = max_in_flight or 2 * max(self.workers, 1)
        if ahead < 1:
            raise ValueError(f"max_in_flight must be at least 1, not {max_in_flight}")
        source = iter(items)
        window: deque = deque()

        def refill() -> None:
            window.extend(self._submit(fn, item) for item in itertools.islice(source, ahead - len(window)))

        try:
            refill()
            done = 0
            while window:
                result = window.popleft().result()
                refill()           # keep the workers busy while the caller handles this result
                done += 1
                if progress:
                    progress(done, total)
                yield result
                del result         # not kept alive while waiting for the next one
        finally:
            if window:
                self._cancel(list(window))

    def close(self, abandon: bool = False) -> None:
        """Release the workers (idempotent). ``abandon``: stop the tasks running now rather than
        wait for them (after an error or Ctrl-C nobody waits for their results)."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(abandon=exc_type is not None)

    def __repr__(self) -> str:
        return f"<{type(self).__name__}: {self.describe()}>"


class _Deferred:
    """A "future" that runs its call when its result is asked for."""

    __slots__ = ("call",)

    def __init__(self, fn: Callable, item: Any):
        self.call = (fn, item)

    def result(self) -> Any:
        fn, item = self.call
        return fn(item)

    def cancel(self) -> None:
        pass


class SerialExecutor(Executor):
    """Everything in this process, one item at a time, when its result is asked for
    (for tests, debugging and ``--workers 1``)."""

    @property
    def workers(self) -> int:
        return 1

    def describe(self) -> str:
        return "serial (1 worker)"

    def _submit(self, fn, item):
        return _Deferred(fn, item)


def _thread_env(threads: int) -> dict[str, str]:
    """Environment limiting numba, OpenCV and BLAS to ``threads`` threads (read on import)."""
    names = ("NUMBA_NUM_THREADS", "OPENCV_FOR_THREADS_NUM", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
             "MKL_NUM_THREADS")
    return dict.fromkeys(names, str(threads))


def _share_threads(threads: int) -> None:
    """Process initializer: this worker's share of the cores for numba, OpenCV and BLAS, so that
    N workers running parallel kernels do not start N × cores threads. Ctrl-C is left to the
    main process, which lets the running tasks end and cancels the rest."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = _thread_env(threads)
    if "numba" in sys.modules:                      # preloaded by the fork server: its thread pool
        import numba  # size is fixed (changing the variable now makes
        env.pop("NUMBA_NUM_THREADS")                # numba refuse to launch), only the share is set
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    os.environ.update(env)                          # for libraries not imported yet
    if "cv2" in sys.modules:
        cv2 = sys.modules["cv2"]
        cv2.setNumThreads(threads)
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)   # aeromap names bad files itself


class ProcessExecutor(Executor):
    """A pool of local worker processes (:class:`concurrent.futures.ProcessPoolExecutor`),
    started from a fork server that has imported ``preload``.

    The processes start on the first task and each gets ``cores // workers`` threads for its
    numba and OpenCV kernels. There is one fork server per process: ``preload`` takes effect
    only for the first pool that starts it.
    """

    def __init__(self, workers: int | None = None, *, preload: Sequence[str] = PRELOAD):
        cores = os.cpu_count() or 1
        self._workers = cores if workers is None else workers
        if self._workers < 1:
            raise InputError(f"workers must be at least 1, not {workers}")
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(list(preload))
        self._threads = max(1, cores // self._workers)
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self._workers, mp_context=self._context, initializer=_share_threads,
                                   initargs=(self._threads,))

    @property
    def workers(self) -> int:
        return self._workers

    def describe(self) -> str:
        return f"local process pool ({_count(self._workers)})"

    def _submit(self, fn, item):
        return self._pool.submit(fn, item)

    def rest(self) -> None:
        self._pool.shutdown(wait=True)
        self._pool = self._new_pool()

    def close(self, abandon: bool = False) -> None:
        if not abandon:
            self._pool.shutdown(wait=True, cancel_futures=True)
            return
        # The pool has no public way to stop running tasks before Python 3.14: its processes
        # get ABANDON_GRACE_S to finish what they run, then are killed.
        processes = list((self._pool._processes or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + ABANDON_GRACE_S
        for process in processes:
            process.join(max(0.0, deadline - time.monotonic()))
        for process in processes:
            if process.is_alive():
                process.kill()
                process.join()


def trim_heap() -> None:
    """Give this process's freed C heap back to the system (glibc's ``malloc_trim``; elsewhere
    nothing). COLMAP frees a large block's reconstruction, but its pages stay with the process
    (2.4 GB after 2,000 photos) while the mosaic's workers need memory."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _ctrl_c_left_to_this_process() -> Iterator[None]:
    """Start processes that ignore Ctrl-C (the ignoring is inherited): the terminal sends SIGINT
    to every process of the group, and only this one should answer it, closing the others."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


class DaskExecutor(Executor):
    """Tasks on Dask distributed workers: those of the scheduler at ``address``, or of a
    ``LocalCluster`` of ``workers`` processes that this executor starts and, on :meth:`close`,
    stops. Each of those runs one task at a time, its numba and OpenCV kernels on
    ``cores // workers`` threads.

    An address where no Dask scheduler answers within ``timeout`` seconds, or that is not an
    address at all, is an :class:`~aeromap.errors.InputError`.
    """

    def __init__(self, address: str | None = None, *, workers: int | None = None,
                 timeout: float = CONNECT_TIMEOUT):
        from distributed import Client, LocalCluster  # only paid for when asked for

        self._cluster = None
        if address is None:
            n = (os.cpu_count() or 1) if workers is None else workers
            if n < 1:
                raise InputError(f"workers must be at least 1, not {workers}")
            # no dashboard; its HTTP server (health, metrics) on a free port, not a taken 8787
            with _ctrl_c_left_to_this_process():
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                             dashboard_address=None,
                                             scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                             env=_thread_env(max(1, (os.cpu_count() or 1) // n)))
            self._client = Client(self._cluster, set_as_default=False)
            return
        if workers is not None:
            raise InputError(f"{address}: a Dask scheduler brings its own workers; "
                             f"give either the address or a number of workers")
        try:
            self._client = Client(address, timeout=timeout, set_as_default=False)
        except OSError as exc:          # refused, unreachable, unknown host: retried until timeout
            raise InputError(f"{address}: no Dask scheduler answered within {timeout:g} s") from exc
        except ValueError as exc:
            raise InputError(f"{address}: not a Dask scheduler address ({exc})") from exc
        except Exception as exc:        # something else listens there (a web server: MemoryError)
            raise InputError(f"{address}: does not answer like a Dask scheduler "
                             f"({type(exc).__name__})") from exc

    @property
    def address(self) -> str:
        """The scheduler's address."""
        return self._client.scheduler.address

    @property
    def workers(self) -> int:
        return sum(self._client.nthreads().values())

    def describe(self) -> str:
        return f"dask {self.address} ({_count(self.workers)})"

    def _submit(self, fn, item):
        return self._client.submit(fn, item, pure=False)

    def _cancel(self, futures) -> None:
        self._client.cancel(futures)

    def close(self, abandon: bool = False) -> None:
        self._client.close()            # its tasks are released: the scheduler drops them
        if self._cluster is not None:
            self._cluster.close()


class _Sized:
    """An iterator with a length: see :func:`sized`."""

    def __init__(self, items: Iterable, length: int):
        self._items, self._length = iter(items), length

    def __iter__(self) -> Iterator:
        return self._items

    def __len__(self) -> int:
        return self._length


def sized(items: Iterable[T], length: int) -> Iterable[T]:
    """``items`` (a generator, say) with a known ``length``, so that :meth:`Executor.map` takes
    each only as it submits it (instead of reading them all first to count them)."""
    return _Sized(items, length)


def _count(workers: int) -> str:
    return f"{workers} worker{'s' if workers != 1 else ''}"


def make_executor(scheduler: str | Scheduler | None = None, workers: int | None = None) -> Executor:
    """The executor for the CLI's ``--scheduler`` and ``--workers``; see the module docstring.

    ``scheduler`` is a :class:`Scheduler` name or a Dask scheduler address; anything else, or
    ``workers`` given with ``"serial"`` or with an address, is an
    :class:`~aeromap.errors.InputError`.
    """
    if workers is not None and workers < 1:
        raise InputError(f"workers must be at least 1, not {workers}")
    if scheduler is None:
        scheduler = Scheduler.LOCAL
    try:
        kind = Scheduler(scheduler)
    except ValueError:
        if not _ADDRESS.fullmatch(str(scheduler)):
            names = ", ".join(s.value for s in Scheduler)
            raise InputError(f"unknown scheduler {scheduler!r}: expected {names} "
                             f"or a Dask scheduler address such as tcp://host:8786") from None
        return DaskExecutor(str(scheduler), workers=workers)
    if kind is Scheduler.SERIAL:
        if workers not in (None, 1):
            raise InputError(f"the serial scheduler runs one task at a time, not {workers}")
        return SerialExecutor()
    if kind is Scheduler.DASK:
        return DaskExecutor(workers=workers)
    return SerialExecutor() if workers == 1 else ProcessExecutor(workers)
