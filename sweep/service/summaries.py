"""Atlas summaries (`GET /campaigns/{id}/summary`) computed in a process of their own, off the event loop.

A summary reads the atlas's ``status``, ``max_re_lambda`` and ``verdict`` (one chunk file per unit and
variable) and builds one JSON row per (branch, gamma, h) (:func:`sweep.service.engine.summary_rows`).
In a thread of the service that work held the GIL long enough to stall the event loop (zarr's per-chunk
Python, ``json.dumps`` in one C call): during the first summary of a 51,200-point atlas, requests waited
in stretches of 100-500 ms (``tests/test_service_security_summary.py``, docs/service.md "Security"). Here
it runs in one worker process (spawned on first use, at the service's nice value for its workers, and told
to die with the service), so the loop only receives the finished bytes. One summary at a time, as
before; the caller (:func:`sweep.service.app.create_app`) caches the bytes per atlas version and shares
a computation between concurrent callers. A worker process that dies (killed, out of memory) is
replaced at the next summary; the summary it was computing fails once.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

__all__ = ["SummaryProcess", "summary_json", "BrokenProcessPool"]


def summary_json(store: str, tol: float | None) -> tuple[bytes, float]:
    """The summary rows of the atlas at ``store`` as JSON bytes, and the seconds it took."""
    from sweep.service.engine import summary_rows

    t0 = time.perf_counter()
    body = json.dumps(summary_rows(Path(store), tol), allow_nan=False).encode()
    return body, time.perf_counter() - t0


def _init(parent: int, nice: int, env: dict[str, str]) -> None:
    """The worker process's start: die with the service (Linux), a lower priority, one BLAS thread."""
    os.environ.update(env)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, 15, 0, 0, 0)  # PR_SET_PDEATHSIG, SIGTERM
        if os.getppid() != parent:
            os._exit(1)
    if nice:
        with contextlib.suppress(OSError):
            os.nice(nice)  # the same session (autogroup) as the service: the nice value ranks it below


class SummaryProcess:
    """One worker process for summaries (see the module docstring)."""

    def __init__(self, nice: int = 10):
        self.nice = nice
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def _executor(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None:
            from sweep.runner import BLAS_ENV

            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_init,
                initargs=(os.getpid(), self.nice, dict(BLAS_ENV)))
        return self._pool

    async def compute(self, store: Path, tol: float | None) -> tuple[bytes, float]:
        """:func:`summary_json` in the worker process (a new one if the last one died)."""
        pool = self._executor()
        try:
            # submitted from a thread: the first submission starts the process (a fork and exec of the service)
            future = await asyncio.to_thread(pool.submit, summary_json, os.fspath(store), tol)
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            if self._pool is pool:
                self._pool = None
                pool.shutdown(wait=False, cancel_futures=True)
            raise

    def close(self) -> None:
        """Stop the worker process now (a summary under way is abandoned)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list(getattr(pool, "_processes", {}).values())  # the executor has no public way to stop them
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            with contextlib.suppress(Exception):
                p.terminate()
        for p in processes:
            with contextlib.suppress(Exception):
                p.join(5)
