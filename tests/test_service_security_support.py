"""Helpers of the security tests of the service: a `sweep serve` with extra environment variables or a wrapper,
and a dask scheduler with workers of its own (no nanny: nothing to time out while a loaded machine starts them).

Not a test module itself (it holds no tests); the ``test_`` prefix keeps it with the files it serves.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from tests.ports import scheduler_file_address
from tests.test_service_support import Service, child_env, kill_group, wait_for


class EnvService(Service):
    """`sweep serve` with extra environment variables, optionally run through ``python WRAPPER`` (see
    :class:`tests.test_service_support.Service`), given 300 s to come up (a loaded machine)."""

    def start(self, *, connected: bool = True, timeout: float = 300) -> Service:
        return super().start(connected=connected, timeout=timeout)


@contextlib.contextmanager
def dask_cluster(directory: Path, workers: int = 2, env: dict[str, str] | None = None) -> Iterator[str]:
    """A `dask scheduler` and ``workers`` single-threaded `dask worker --no-nanny` processes on 127.0.0.1.

    The scheduler binds port 0 and writes the address it got into its scheduler file. ``env``: extra environment
    of the workers (a unit gate's ``PYTHONPATH``)."""
    directory.mkdir(parents=True, exist_ok=True)
    dask = Path(sys.executable).parent / "dask"
    log = open(directory / "dask.log", "w")
    sched_file = directory / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file",
                               str(sched_file), "--dashboard-address", "127.0.0.1:0", "--no-show"], env=child_env(),
                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True)]
    try:
        address = wait_for(lambda: scheduler_file_address(sched_file) or procs[0].poll() is not None,
                           lambda got: got, 240)
        assert isinstance(address, str), f"the dask scheduler exited with {procs[0].returncode}"
    except BaseException:
        kill_group(procs[0], signal.SIGKILL)
        log.close()
        raise
    for _ in range(workers):
        procs.append(subprocess.Popen([str(dask), "worker", address, "--no-nanny", "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard", "--memory-limit", "0"],
                                      env=child_env(**(env or {})), stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True, cwd=directory))
    try:
        from distributed import Client

        with Client(address, timeout=120) as client:
            client.wait_for_workers(workers, timeout=240)
        yield address
    finally:
        for proc in reversed(procs):
            kill_group(proc, signal.SIGTERM)
        for proc in reversed(procs):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                kill_group(proc, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=10)
        log.close()
