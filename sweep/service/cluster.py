"""The service's embedded dask cluster: a ``dask scheduler`` and a ``dask worker`` process of its own.

``sweep run`` embeds a LocalCluster, whose scheduler runs in a thread of the driver. The service does
not: its process serves HTTP, and a scheduler in it competes with the event loop for the GIL (every
task transition is pure Python). Measured with ``tests/benchmarks/bench_service.py``: the service
process took 12 % of the machine with the scheduler inside it and 5.5 % without, and the p99 of 100
concurrent polls fell accordingly. So the service starts the two processes itself:

- ``python -m distributed.cli.dask_scheduler`` on 127.0.0.1, a random port, no dashboard, its address
  read from a scheduler file in the state directory;
- ``python -m distributed.cli.dask_worker ADDRESS --nworkers N --nthreads 1`` (one worker process per
  core by default, BLAS threads 1), at nice ``worker_nice`` so that the API answers first.

The cluster admits only the service. Every connection to the scheduler, the workers and their nannies
is mutual TLS with a key and a self-signed certificate made in memory at start
(:meth:`distributed.security.Security.temporary`): the service's client presents them, and a client
without them (another local user who found the port) is refused at the handshake, so it cannot run
code on the workers. The two processes get the credentials in their environment (readable only by the
service's own account and root, unlike a command line), never in a file; :attr:`EmbeddedCluster.security`
is what a client passes to connect.

Both are in their own session (a Ctrl-C in the service's terminal reaches only the service, which then
stops them) and, on Linux, get SIGTERM from the kernel when the service dies, even by ``kill -9``
(``PR_SET_PDEATHSIG``, asked for by the child before it execs), so no orphan keeps computing. The
workers' session also gets the lower priority (its autogroup), or their nice value would rank nothing
against the service. If either dies, :meth:`alive` says so and the dispatcher starts a new pair (the
campaigns go back to the queue meanwhile, as for any lost scheduler).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sweep.errors import ClusterError
from sweep.runner import BLAS_ENV, usable_cores

__all__ = ["EmbeddedCluster"]

# Run in the child as ``python -c _LAUNCH PARENT_PID NICE MODULE ARGS...``: it asks the kernel for SIGTERM
# when the parent dies, lowers its priority, then execs the module. Done in the child's own interpreter,
# not in a ``preexec_fn`` (which is not safe in a process with threads, as the service is).
_LAUNCH = """
import ctypes, os, sys
parent, nice = int(sys.argv[1]), int(sys.argv[2])
if sys.platform.startswith("linux"):
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, 15, 0, 0, 0)  # PR_SET_PDEATHSIG, SIGTERM (kept across exec)
    except Exception:
        pass
    if os.getppid() != parent:  # the service died before the line above: do not start
        sys.exit(1)
if nice:
    os.nice(nice)
    # with autogroup scheduling (Linux), a new session is a scheduling group of its own and a nice value
    # only ranks a process within its group: lower the group too
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:
        pass
os.execv(sys.executable, [sys.executable, "-m", *sys.argv[3:]])
"""


def _tls_env(security) -> dict[str, str]:
    """The dask configuration (as ``DASK_*`` variables) that makes a child use ``security``'s credentials."""
    env = {"DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True",
           "DASK_DISTRIBUTED__COMM__TLS__CA_FILE": security.tls_ca_file,
           "DASK_DISTRIBUTED__COMM__DEFAULT_SCHEME": "tls",
           # their HTTP servers (plain HTTP, on even with --no-dashboard) answer only /health: the default
           # routes include the scheduler's /info pages, which fetch the workers' logs for anyone who asks
           "DASK_DISTRIBUTED__SCHEDULER__HTTP__ROUTES": '["distributed.http.health"]',
           "DASK_DISTRIBUTED__WORKER__HTTP__ROUTES": '["distributed.http.health"]'}
    for role in ("scheduler", "worker", "client"):
        env[f"DASK_DISTRIBUTED__COMM__TLS__{role.upper()}__CERT"] = getattr(security, f"tls_{role}_cert")
        env[f"DASK_DISTRIBUTED__COMM__TLS__{role.upper()}__KEY"] = getattr(security, f"tls_{role}_key")
    return env


class EmbeddedCluster:
    def __init__(self, directory: Path, workers: int | None = None, *, worker_nice: int = 10):
        from distributed.security import Security

        self.directory = Path(directory)
        self.n_workers = workers or usable_cores()
        self.worker_nice = worker_nice
        self.scheduler: subprocess.Popen | None = None
        self.workers: subprocess.Popen | None = None
        self.scheduler_address: str | None = None
        self.security = Security.temporary()  # made here, in memory; new for every cluster

    def _spawn(self, args: list[str], log_name: str, nice: int) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if not k.startswith("DASK_DISTRIBUTED__")}
        env.update(BLAS_ENV, PYTHONWARNINGS="ignore")
        env.update(_tls_env(self.security))
        with open(self.directory / log_name, "ab") as log:
            return subprocess.Popen([sys.executable, "-c", _LAUNCH, str(os.getpid()), str(nice), *args],
                                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True)

    async def start(self, timeout: float = 60.0) -> EmbeddedCluster:
        """Start the scheduler, wait for its address, start the workers (they register on their own).

        A coroutine on purpose: the processes are spawned from the event loop's thread, which lives as
        long as the service (``PR_SET_PDEATHSIG`` fires when the *thread* that forked a child exits)."""
        import asyncio

        self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(self.directory, 0o700)  # logs and the scheduler file: the service's account only
        sched_file = self.directory / "scheduler.json"
        sched_file.unlink(missing_ok=True)
        self.scheduler = self._spawn(["distributed.cli.dask_scheduler", "--protocol", "tls", "--host", "127.0.0.1",
                                      "--port", "0", "--no-dashboard", "--scheduler-file", os.fspath(sched_file)],
                                     "scheduler.log", 0)
        deadline = time.monotonic() + timeout
        while True:
            if self.scheduler.poll() is not None:
                raise ClusterError(f"the embedded dask scheduler exited with {self.scheduler.returncode} "
                                   f"(see {self.directory / 'scheduler.log'})")
            with contextlib.suppress(OSError, ValueError, KeyError):
                self.scheduler_address = json.loads(sched_file.read_text())["address"]
                break
            if time.monotonic() > deadline:
                self.close()
                raise ClusterError(f"the embedded dask scheduler did not start in {timeout:g} s")
            await asyncio.sleep(0.05)
        # --death-timeout also bounds how long a nanny waits for its worker process to start (spawn, imports,
        # the TLS handshake with the scheduler): on a loaded machine at nice 10 that took over 60 s
        self.workers = self._spawn(["distributed.cli.dask_worker", self.scheduler_address, "--nworkers",
                                    str(self.n_workers), "--nthreads", "1", "--no-dashboard", "--death-timeout", "180",
                                    "--protocol", "tls", "--host", "127.0.0.1",
                                    "--local-directory", os.fspath(self.directory / "workers")],
                                   "workers.log", self.worker_nice)
        return self

    def alive(self) -> bool:
        return all(p is not None and p.poll() is None for p in (self.scheduler, self.workers))

    def pids(self) -> list[int]:
        return [p.pid for p in (self.scheduler, self.workers) if p is not None]

    def close(self, timeout: float = 10.0) -> None:
        """Stop the workers, then the scheduler (SIGTERM, then SIGKILL of each session after ``timeout``)."""
        for proc in (self.workers, self.scheduler):
            if proc is None:
                continue
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.terminate()
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    pass
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)  # nannies and workers left in its session, if any
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
        self.workers = self.scheduler = None
