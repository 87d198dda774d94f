"""Helpers of the service tests: a real `sweep serve` in a subprocess, tokens, tiny specs, a reference atlas.

Not a test module itself (it holds no tests); the ``test_`` prefix keeps it with the files it serves.
"""

from __future__ import annotations

import contextlib
import copy
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from sweep.runner import BLAS_ENV  # noqa: E402  (one definition: the runner's)
from sweep.service.client import IdempotentRetry  # the product's transport: a GET resent once on a new connection
from tests.conftest import reference_atlas  # noqa: F401  (re-exported for the service tests)
from tests.ports import PortReservation, refused_port, uvicorn_port

TINY = {
    "lattice": {"cells": 10, "c2": 1.0, "boundary": "paper"},
    "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": 6}, "c1": {"start": 0.15, "stop": 0.75, "num": 4},
             "h": [0.05], "gamma": [0.04], "branch": "both"},
    "solver": {"method": "phase-locked", "tol": 1e-10, "max_iter": 30},
    "run": {"c1_per_unit": 2},
}


def tiny_spec(cells: int = 10, **grid) -> dict:
    """A tiny spec; ``cells`` (8-12) or a grid override make distinct specs (distinct atlases)."""
    d = copy.deepcopy(TINY)
    d["lattice"]["cells"] = cells
    d["grid"].update(grid)
    return d


def child_env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWEEP_")}
    env.update(BLAS_ENV, PYTHONWARNINGS="ignore", **extra)
    return env


def sweep(*args: str, timeout: float = 300, cwd=None, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sweep.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env or child_env())


def add_token(state: Path, user: str, admin: bool = False) -> str:
    r = sweep("serve", "token", "add", user, "--state", os.fspath(state), *(["--admin"] if admin else []))
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Signal a process we started with start_new_session=True, and everything in its session."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def stop_process(proc: subprocess.Popen, timeout: float = 20) -> None:
    if proc.poll() is None:
        kill_group(proc, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
    kill_group(proc, signal.SIGKILL)  # workers left in the session, if any
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


class Service:
    """`sweep serve` on 127.0.0.1 in its own session; logs in ``state/test-serve.log``.

    ``env``: extra environment variables; ``wrapper``: run ``python WRAPPER serve ...`` instead of ``python -m
    sweep.cli serve ...`` (the wrapper must end by running ``sweep.cli.main`` with the arguments it was given)."""

    def __init__(self, state: Path, *args: str, port: int | None = None, env: dict[str, str] | None = None,
                 wrapper: Path | None = None):
        self.env, self.wrapper = env or {}, wrapper
        self.state = Path(state)
        self.state.mkdir(parents=True, exist_ok=True)
        self.args = args
        self.fixed_port = port  # None: the service binds port 0 and the port it got is read from its log
        self.port = port
        self.url = f"http://127.0.0.1:{port}" if port else ""
        self.proc: subprocess.Popen | None = None
        self.log_path = self.state / "test-serve.log"

    def start(self, *, connected: bool = True, timeout: float = 90) -> Service:
        log = open(self.log_path, "a")
        offset = log.tell()
        port = self.fixed_port or 0
        entry = [os.fspath(self.wrapper)] if self.wrapper else ["-m", "sweep.cli"]
        self.proc = subprocess.Popen([sys.executable, *entry, "serve", "--state", os.fspath(self.state),
                                      "--port", str(port), *self.args], stdout=log, stderr=subprocess.STDOUT,
                                     env=child_env(**self.env), start_new_session=True)
        log.close()
        if not self.fixed_port:
            self.port, self.url = None, ""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise AssertionError(f"sweep serve exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            if not self.url:  # uvicorn logs the port it bound: "Uvicorn running on http://127.0.0.1:PORT"
                self.port = uvicorn_port(self.log()[offset:])
                if self.port is None:
                    time.sleep(0.2)
                    continue
                self.url = f"http://127.0.0.1:{self.port}"
            try:
                r = httpx.get(self.url + "/v1/health", timeout=2)
                if r.status_code == 200 and (r.json()["scheduler"]["connected"] or not connected):
                    return self
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.2)
        raise AssertionError(f"sweep serve did not come up in {timeout} s:\n{self.log()[-3000:]}")

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def client(self, token: str | None = None, **kw) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        kw.setdefault("transport", IdempotentRetry())
        return httpx.Client(base_url=self.url + "/v1", headers=headers, timeout=kw.pop("timeout", 30), **kw)

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc)
        # the embedded cluster has sessions of its own and dies with the service; make sure, so that a
        # failed test leaves no process behind
        import psutil

        marker = str(self.state / "cluster")
        for p in psutil.process_iter(["cmdline"]):
            if any(marker in arg for arg in p.info["cmdline"] or ()):
                with contextlib.suppress(psutil.Error):
                    p.kill()

    def kill9(self) -> None:
        """SIGKILL the service (its session; the embedded cluster's processes must follow on their own)."""
        kill_group(self.proc)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)


# The waits below are guards against a hang, never a measure of speed: under a background load of two busy
# processes the embedded workers (nice 10) took over 120 s for the first tiny campaign of a service in a fresh
# clone's run (11-77 s in reruns at that load).
HANG_GUARD = 600.0


def wait_state(client: httpx.Client, cid: str, states, timeout: float = HANG_GUARD) -> dict:
    states = {states} if isinstance(states, str) else set(states)
    t0 = time.monotonic()
    seq = 0
    while time.monotonic() - t0 < timeout:
        r = client.get(f"/campaigns/{cid}", params={"wait": 5, "after_seq": seq})
        r.raise_for_status()
        camp = r.json()
        if camp["state"] in states:
            return camp
        seq = camp["seq"]
    raise AssertionError(f"campaign {cid} not in {states} after {timeout} s (last: {camp['state']})")


def wait_units(client: httpx.Client, cid: str, n: int, timeout: float = HANG_GUARD) -> list[dict]:
    """Wait until ``n`` units of the campaign have committed (its ``unit`` events); returns them."""
    return wait_for(lambda: [e for e in events(client, cid) if e["type"] == "unit"], lambda units: len(units) >= n,
                    timeout, interval=0.1)


def events(client: httpx.Client, cid: str) -> list[dict]:
    out, after = [], 0
    while True:
        page = client.get(f"/campaigns/{cid}/events", params={"after": after, "limit": 1000}).json()
        out += page["events"]
        if not page["events"]:
            return out
        after = page["last_seq"]


def wait_for(get, predicate, timeout: float, interval: float = 0.2):
    """Call ``get()`` until ``predicate(value)`` holds; returns the value."""
    t0 = time.monotonic()
    while True:
        value = get()
        if predicate(value):
            return value
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s; last value: {value!r}")
        time.sleep(interval)


def assert_atlas_equal(path: str | Path, reference: dict[str, np.ndarray]) -> None:
    import xarray as xr

    ds = xr.open_zarr(os.fspath(path), consolidated=True)
    for name, ref in reference.items():
        np.testing.assert_array_equal(ds[name].values, ref, err_msg=f"variable {name}")


def committed_units(spec: dict, path: str | Path) -> set[str]:
    """Names of the units whose status chunk is committed (read-only scan of the atlas)."""
    from sweep import store as st_store
    from sweep.plan import PENDING, make_plan
    from sweep.spec import parse_spec

    plan = make_plan(parse_spec(spec))
    states = st_store.scan(plan, Path(path)).states
    return {plan.unit(i).name for i in zip(*np.nonzero(states != PENDING))}


@contextlib.contextmanager
def unreachable_scheduler(scheme: str = "tcp"):
    """A scheduler address where nothing answers while in the context (:func:`tests.ports.refused_port`)."""
    with refused_port() as port:
        yield f"{scheme}://127.0.0.1:{port}"


class DaskProcesses:
    """A real `dask scheduler` and `dask worker` (2 x 1 thread) on a port of its own; restartable on it.

    The port is a :class:`tests.ports.PortReservation` held from here to :meth:`stop`: the scheduler listens
    on it in each of its lives, and in between it is nobody else's (connections are refused)."""

    def __init__(self, workdir: Path, nworkers: int = 2, env: dict[str, str] | None = None):
        self.env = dict(env or {})  # extra environment of the scheduler and workers (a unit gate's PYTHONPATH)
        self.reservation = PortReservation()
        self.port = self.reservation.port
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.workdir = Path(workdir)
        self.nworkers = nworkers
        self.procs: list[subprocess.Popen] = []

    def start(self) -> DaskProcesses:
        dask = Path(sys.executable).parent / "dask"
        log = open(self.workdir / "dask.log", "a")
        self.scheduler = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                           "--dashboard-address", "127.0.0.1:0", "--no-show"],
                                          env=child_env(**self.env), stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True)
        self.worker = subprocess.Popen([str(dask), "worker", self.address, "--nworkers", str(self.nworkers),
                                        "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
                                        "--memory-limit", "0"], env=child_env(**self.env), stdout=log,
                                       stderr=subprocess.STDOUT, start_new_session=True, cwd=self.workdir)
        log.close()
        self.procs += [self.scheduler, self.worker]
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(self.nworkers, timeout=90)
        return self

    def kill(self) -> None:
        """SIGKILL the scheduler, then the workers."""
        for proc in (self.scheduler, self.worker):
            kill_group(proc)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)

    def stop(self) -> None:
        for proc in self.procs:
            stop_process(proc, timeout=10)
        self.reservation.close()


def raw_socket(port: int, data: bytes = b"", timeout: float = 30) -> socket.socket:
    """A TCP connection to 127.0.0.1:``port`` that has sent ``data`` (raw bytes: the front door's tests)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    if data:
        s.sendall(data)
    return s


def read_all(s: socket.socket) -> bytes:
    """Everything ``s`` receives until the service closes it (a reset ends it too)."""
    out = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := s.recv(65536):
            out += chunk
    return out


@contextlib.contextmanager
def hammered(service, token: str, *, until=None, seconds: float = 60.0, connections: int = 24):
    """Keep a user's request bucket empty until ``until()`` holds (checked every 50 ms) or ``seconds`` have
    passed: ``connections`` clients ask ``/health`` with the user's token as fast as the service answers. A
    refusal is held a second, so the hammer asks about ``connections`` times a second: keep that well above
    the service's ``--rate-limit``, and another client of the user then mostly finds the bucket empty.
    Yields the hammer's refusals per connection."""
    stop = threading.Event()
    refused = [0] * connections

    def hammer(k: int) -> None:
        with httpx.Client(base_url=service.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as h:
            while not stop.is_set():
                with contextlib.suppress(httpx.HTTPError):
                    refused[k] += h.get("/v1/health").status_code == 429

    def watch() -> None:
        t0 = time.monotonic()
        while not stop.is_set() and time.monotonic() - t0 < seconds and not (until is not None and until()):
            time.sleep(0.05)
        stop.set()

    threads = [threading.Thread(target=hammer, args=(k,), daemon=True) for k in range(connections)]
    threads.append(threading.Thread(target=watch, daemon=True))
    for t in threads:
        t.start()
    try:
        yield refused
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)


@contextlib.contextmanager
def running_service(state: Path, *args: str, users=("alice",), timeout: float = 300, **kw):
    """A started :class:`Service` on ``state`` with a token per user (``service.alice``, ...), stopped after."""
    service = Service(state, *args, **kw)
    for user in users:
        setattr(service, user, add_token(state, user))
    try:
        service.start(timeout=timeout)
        yield service
    finally:
        service.stop()
