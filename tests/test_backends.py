"""map_blocks: results in index order on every backend, errors raised, early stop cleans up."""

from __future__ import annotations

import functools
import math
import operator
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mergeirl.errors import InputError
from mergeirl.inference.backends import (
    SideProcess,
    available_cores,
    backend_name,
    map_blocks,
    side_process,
)


def slow_square(i: int, *, delays: tuple[float, ...]) -> int:
    """Module-level (picklable); later items finish first when delays decrease."""
    time.sleep(delays[i % len(delays)])
    return i * i


def test_in_process_order_and_start() -> None:
    out = list(map_blocks(lambda i: i * i, 6, progress=False))
    assert out == [(i, i * i) for i in range(6)]
    assert list(map_blocks(lambda i: -i, 5, start=3, progress=False)) == [(3, -3), (4, -4)]
    assert list(map_blocks(lambda i: i, 0, progress=False)) == []


def test_threads_yield_in_index_order() -> None:
    fn = functools.partial(slow_square, delays=(0.05, 0.0, 0.03, 0.0))
    out = list(map_blocks(fn, 12, threads=3, progress=False))
    assert out == [(i, i * i) for i in range(12)]


def test_errors_are_raised_and_early_stop_bounds_work() -> None:
    def boom(i: int) -> int:
        if i == 2:
            raise ValueError("piece 2 failed")
        return i

    with pytest.raises(ValueError, match="piece 2"):
        list(map_blocks(boom, 5, threads=2, progress=False))
    calls: list[int] = []
    lock = threading.Lock()

    def record(i: int) -> int:
        with lock:
            calls.append(i)
        return i

    it = map_blocks(record, 1000, threads=2, in_flight=4, progress=False)
    assert next(it) == (0, 0)
    it.close()  # cancels what is pending, shuts the pool down
    assert len(calls) <= 6


def test_progress_bar_and_argument_checks(capsys: pytest.CaptureFixture[str]) -> None:
    out = list(map_blocks(lambda i: i, 3, progress="counting", unit="sample", sizes=[10, 10, 5]))
    assert [r for _, r in out] == [0, 1, 2]
    err = capsys.readouterr().err
    assert "counting" in err and "sample" in err  # tqdm writes to stderr
    with pytest.raises(InputError):
        list(map_blocks(lambda i: i, 3, workers=0, progress=False))
    with pytest.raises(ValueError):
        list(map_blocks(lambda i: i, 3, threads=0, progress=False))
    assert backend_name(None, None, 1) == "in-process"
    assert backend_name(3, None) == "dask-local:3"
    assert backend_name(None, "tcp://h:1") == "dask:tcp://h:1"
    assert available_cores() >= 1


def test_dask_scheduler_address_keeps_order() -> None:
    """--scheduler ADDRESS: an existing cluster; results in order although they finish out of it."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        fn = functools.partial(slow_square, delays=(0.2, 0.0, 0.1))
        out = list(map_blocks(fn, 7, scheduler=cluster.scheduler_address, progress=False))
    assert out == [(i, i * i) for i in range(7)]
    assert np.array_equal([r for _, r in out], np.arange(7) ** 2)


def test_side_process_runs_calls_elsewhere_and_raises_their_errors(monkeypatch) -> None:
    monkeypatch.delenv("MERGEIRL_JAX_CACHE", raising=False)
    with SideProcess() as side:
        pid = side.submit(os.getpid)
        big = side.submit(math.factorial, 30)
        bad = side.submit(operator.truediv, 1, 0)
        cache = side.submit(os.getenv, "MERGEIRL_JAX_CACHE")
        assert pid.result(timeout=60) != os.getpid()
        assert big.result() == math.factorial(30)
        with pytest.raises(ZeroDivisionError):
            bad.result()
        # the worker's JAX cache is a folder of this process's, removed on leaving
        folder = cache.result()
        assert folder and Path(folder).is_dir()
    assert not Path(folder).exists()
    # a Dask LocalCluster leaves OPENBLAS_NUM_THREADS=1 and the like in this process's
    # environment: the worker starts with the values this process started with
    from mergeirl.inference import backends

    monkeypatch.setattr(backends, "_THREAD_ENV", {"OPENBLAS_NUM_THREADS": None})
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    with SideProcess() as side:
        assert side.submit(os.getenv, "OPENBLAS_NUM_THREADS").result(timeout=60) is None
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert side_process(False) is None


def test_a_side_process_never_runs_the_callers_main_module(tmp_path) -> None:
    """A script without a ``__main__`` guard that starts a side process runs once."""
    import subprocess
    import sys

    marker = tmp_path / "ran"
    script = tmp_path / "unguarded.py"
    script.write_text(
        "import os\n"
        "from mergeirl.inference.backends import SideProcess\n"
        f"with open({str(marker)!r}, 'a') as f:\n"
        "    f.write('x')\n"
        "with SideProcess() as side:\n"
        "    assert side.submit(os.getpid).result() != os.getpid()\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert marker.read_text() == "x"


def test_leaving_by_an_error_stops_the_side_process() -> None:
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="stop"):
        with SideProcess() as side:
            side.submit(time.sleep, 120)
            raise RuntimeError("stop")
    assert time.perf_counter() - t0 < 60  # terminated, not waited for
