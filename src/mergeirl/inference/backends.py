"""Where independent pieces of work run: in this process, on threads, or on a Dask cluster.

:func:`map_blocks` calls ``fn(i)`` for ``i`` in ``range(start, n)`` and yields ``(i, fn(i))``
strictly in index order, whatever order the pieces finish in, so a caller that folds the
results as they come gets the same numbers on every backend:

* in-process, one after another (``workers`` None or 1, ``scheduler`` None, ``threads`` 1);
* in-process on ``threads`` threads (useful when ``fn`` releases the GIL, as compiled numba
  kernels with ``nogil=True`` do);
* ``workers=N``: a ``dask.distributed.LocalCluster(n_workers=N, threads_per_worker=1,
  processes=True)`` started for the call and closed after it;
* ``scheduler=ADDRESS``: an existing Dask cluster (``Client(ADDRESS)``).

``fn`` must be picklable for Dask: a module-level function, or ``functools.partial`` of one
with numpy arrays and plain values.  A bounded number of pieces is in flight at a time, so
memory does not grow with ``n``.  A progress bar (tqdm, to stderr) shows the rate and the
time left; ``sizes`` gives each piece's weight in the bar's ``unit`` (e.g. samples).

:class:`SideProcess` is another kind of help: one spawned process that runs a whole fit (the
thesis's model, say) while this process fits another, for the stages that fit several
models one after another on a machine whose second core those fits leave idle.
"""

from __future__ import annotations

import os
import sys
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

from mergeirl.errors import InputError

T = TypeVar("T")


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def backend_name(workers: int | None, scheduler: str | None, threads: int = 1) -> str:
    """A short label of where the work runs (for summaries)."""
    if scheduler:
        return f"dask:{scheduler}"
    if workers is not None and workers > 1:
        return f"dask-local:{workers}"
    return f"threads:{threads}" if threads > 1 else "in-process"


def _bar(progress: bool | str, desc: str, unit: str, total: float, initial: float) -> Any:
    from tqdm.auto import tqdm

    label = progress if isinstance(progress, str) else desc
    return tqdm(total=total, initial=initial, desc=label or None, unit=unit, unit_scale=True,
                disable=not progress, file=sys.stderr, dynamic_ncols=True, smoothing=0.1)


def _ordered(submit: Callable[[int], Future], start: int, n: int, in_flight: int,
             ) -> Iterator[tuple[int, Any]]:
    """Keep ``in_flight`` pieces submitted; yield results in index order."""
    queue: deque[tuple[int, Future]] = deque()
    nxt = start
    try:
        while queue or nxt < n:
            while nxt < n and len(queue) < in_flight:
                queue.append((nxt, submit(nxt)))
                nxt += 1
            i, fut = queue.popleft()
            yield i, fut.result()
    finally:
        for _, fut in queue:
            fut.cancel()


def _dask_client(workers: int | None, scheduler: str | None) -> tuple[Any, Any]:
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask[distributed] is a dependency
        raise InputError(f"--workers/--scheduler need dask.distributed ({exc})") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="30s"), None
        except OSError as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    cluster = LocalCluster(n_workers=int(workers or 1), threads_per_worker=1, processes=True,
                           dashboard_address=None)
    return Client(cluster), cluster


def map_blocks(fn: Callable[[int], T], n: int, *, workers: int | None = None,
               scheduler: str | None = None, threads: int = 1, progress: bool | str = True,
               desc: str = "", unit: str = "it", sizes: Sequence[float] | None = None,
               start: int = 0, in_flight: int | None = None, initial: float = 0.0
               ) -> Iterator[tuple[int, T]]:
    """Yield ``(i, fn(i))`` for ``i = start, ..., n - 1``, in that order (see module doc).

    ``workers``: number of local Dask worker processes (None or 1: in-process);
    ``scheduler``: address of a running Dask scheduler (takes precedence); ``threads``: threads
    for the in-process backend; ``progress``: show a bar (a string is its label);
    ``sizes[i]``: weight of piece i in the bar (default 1); ``in_flight``: pieces submitted
    ahead (default twice the parallelism); ``initial``: work already done before this call,
    shown in the bar (a resumed run).  Errors raised by ``fn`` are raised here.
    Closing the iterator early (break, exception, Ctrl-C) cancels what is still pending and
    shuts the backend down.
    """
    if n < start:
        raise ValueError(f"map_blocks: n ({n}) < start ({start})")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if threads < 1:
        raise ValueError(f"map_blocks: threads must be at least 1, got {threads}")
    weight = (lambda i: float(sizes[i])) if sizes is not None else (lambda i: 1.0)
    total = initial + sum(weight(i) for i in range(n))
    done = initial + sum(weight(i) for i in range(start))
    bar = _bar(progress, desc, unit, total, done)
    use_dask = bool(scheduler) or (workers is not None and workers > 1)
    try:
        if use_dask:
            client, cluster = _dask_client(workers, scheduler)
            try:
                par = max(1, sum(client.nthreads().values()))
                submit = lambda i: client.submit(fn, i, pure=False)  # noqa: E731
                for i, r in _ordered(submit, start, n, in_flight or 2 * par):
                    bar.update(weight(i))
                    yield i, r
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
        elif threads > 1:
            pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="mergeirl")
            try:
                for i, r in _ordered(lambda i: pool.submit(fn, i), start, n,
                                     in_flight or 2 * threads):
                    bar.update(weight(i))
                    yield i, r
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        else:
            for i in range(start, n):
                r = fn(i)
                bar.update(weight(i))
                yield i, r
    finally:
        bar.close()


# ------------------------------------------------------------------------------------------
# a second process for a whole fit that can run while this process fits another


# BLAS / OpenMP thread counts change the float reductions of a fit's preparation (its NUTS
# chains hold BLAS to one thread themselves, nuts.CHAIN_BLAS_THREADS, and so does the
# structured model's prepare, structured.PREPARE_BLAS_THREADS; the thesis's prepare does
# not), so the worker must start with this process's: their values when the package was
# imported (a Dask LocalCluster sets them to 1 in this process's environment for its own
# workers, after this process's libraries read them)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_THREAD_ENV = {k: os.environ.get(k) for k in THREAD_VARS}


def _set_env(values: dict[str, str | None]) -> None:
    for key, value in values.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


class SideProcess:
    """One spawned worker process that runs whole calls (fits) while this process goes on.

    ``submit(fn, *args, **kwargs)`` returns a :class:`concurrent.futures.Future` whose
    ``result()`` waits for the call (errors raised by ``fn``, or the worker's death, are
    raised there); calls run one after another in submission order.  Nothing about a call's
    numbers depends on where it ran: a fit is seeded by its own options, and JAX's caches
    never carry numbers from one fit to the next.  ``fn`` must be importable from the
    package (the worker never imports the caller's ``__main__``, so a script without an
    ``if __name__ == "__main__"`` guard is safe); the worker starts with the BLAS thread
    settings this process started with (:data:`THREAD_VARS`).  As a context manager:
    leaving the block normally waits for the worker and closes it; leaving it by an exception (Ctrl-C
    included) terminates it.  The worker's JAX compilation cache is a folder of this
    object's, removed on exit (a spawned worker leaves without running ``atexit``), unless
    ``MERGEIRL_JAX_CACHE`` names one.
    """

    def __init__(self) -> None:
        import multiprocessing
        import tempfile
        import types
        from concurrent.futures import ProcessPoolExecutor

        self._cache = None if os.environ.get("MERGEIRL_JAX_CACHE") else \
            tempfile.mkdtemp(prefix="mergeirl-jax-side-")
        self._pool = ProcessPoolExecutor(max_workers=1, initializer=_side_init,
                                         initargs=(self._cache,),
                                         mp_context=multiprocessing.get_context("spawn"))
        # The worker starts with the first call.  Spawn would run the caller's main module
        # again in it (an unguarded script would start its own work there); the calls are
        # the package's, so the worker starts with a main module of its own.
        main = sys.modules.get("__main__")
        now = {k: os.environ.get(k) for k in THREAD_VARS}
        sys.modules["__main__"] = types.ModuleType("__main__")
        _set_env(_THREAD_ENV)
        try:
            self._pool.submit(int)
        finally:
            _set_env(now)
            if main is not None:
                sys.modules["__main__"] = main

    def submit(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> Future:
        return self._pool.submit(fn, *args, **kwargs)

    def close(self, *, terminate: bool = False) -> None:
        import shutil

        if terminate:
            stop = getattr(self._pool, "terminate_workers", None)  # Python 3.14
            if stop is not None:
                stop()
            else:
                for proc in list(getattr(self._pool, "_processes", {}).values()):
                    proc.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
        else:
            self._pool.shutdown(wait=True)
        if self._cache:
            shutil.rmtree(self._cache, ignore_errors=True)

    def __enter__(self) -> SideProcess:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self.close(terminate=exc_type is not None)


def _side_init(cache: str | None) -> None:
    if cache:
        os.environ["MERGEIRL_JAX_CACHE"] = cache


def side_process(enabled: bool = True) -> SideProcess | None:
    """A :class:`SideProcess` where ``enabled`` and this process may use two cores, else
    None (the caller then fits everything itself)."""
    return SideProcess() if enabled and available_cores() >= 2 else None
