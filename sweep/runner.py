"""The campaign engine: submit the pending units of a spec to dask.distributed and commit them to the store.

:func:`run_campaign` is the whole job (embedded LocalCluster by default, ``scheduler=ADDRESS`` for an
existing cluster, or an existing ``client``). :class:`Campaign` is the reusable core, for drivers that
bring their own client and loop (the HTTP service): ``prepare()`` takes the lock, writes or checks the
template and scans the status; ``run(client)`` (synchronous client) or ``await arun(client)``
(asynchronous client) drives a bounded submission window over ``as_completed``; ``close()`` releases the
lock. Both drivers accept ``stop`` (a ``threading.Event``, ``asyncio.Event`` or a callable: stop
submitting, let the units in flight finish) and ``on_unit`` (called with a :class:`UnitResult` per
finished unit).

Failure policy: a unit that raises is retried ``run.retries`` times by distributed; a unit whose workers
keep dying is given up by distributed after ``distributed.scheduler.allowed-failures`` deaths
(``KilledWorker``). Either way the driver commits its points as ``status = failed`` and the campaign goes
on; ``sweep resume --retry-failed`` tries them again.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sweep import store as st_store
from sweep.errors import ClusterError, InputError, StoreError
from sweep.plan import DONE, FAILED, PENDING, Plan, Unit, make_plan, pending_units, with_mirrors
from sweep.spec import CampaignSpec, check_size, load_spec, parse_spec
from sweep.storage import location
from workers import status as st

__all__ = ["UnitResult", "CampaignResult", "Campaign", "run_campaign", "run_unit", "make_local_cluster",
           "BLAS_ENV"]

BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
PROGRESS_INTERVAL = 2.0  # seconds between updates of the progress file


# ---------------------------------------------------------------- the task
def run_unit(store: str, unit: Unit, params: dict[str, Any], run_id: str | None) -> dict[str, Any]:
    """The dask task: compute one unit and commit it into its region (or, for a unit with ``copy_of``, copy its
    committed mirror's arrays: sweep.plan.with_mirrors). Returns a small summary."""
    from workers.unit import compute_unit

    if unit.copy_of is not None:  # nothing to compute: the read counts as part of the write
        t0 = time.perf_counter()
        out = st_store.read_unit(store, unit.copy_of)
        compute, cpu = 0.0, 0.0
    else:
        cpu0 = time.thread_time()
        out = compute_unit(params["omega"], params["c1"], unit.h, unit.gamma, unit.branch, **params["solver"])
        compute, cpu = float(out["compute_seconds"]), time.thread_time() - cpu0
        t0 = time.perf_counter()
    st_store.write_unit(store, unit, out, run_id)
    for mirror in unit.mirrors:  # the units at -h: the same arrays, bit for bit (sweep.plan.Plan.mirror)
        st_store.write_unit(store, mirror, out, run_id)
    values, counts = np.unique(out["status"], return_counts=True)
    return {"compute_seconds": compute, "write_seconds": time.perf_counter() - t0, "cpu_seconds": cpu,
            "statuses": {int(v): int(c) for v, c in zip(values, counts)}}


@dataclass
class UnitResult:
    unit: Unit
    points: int
    failed: bool
    compute_seconds: float = 0.0
    write_seconds: float = 0.0
    statuses: dict[int, int] = field(default_factory=dict)
    error: str | None = None
    cpu_seconds: float = 0.0  # CPU time of the compute (less than compute_seconds when the machine is shared)
    mirror_of: str | None = None  # its values are those of this unit (its mirror), committed with it or copied
    mirrored: list[UnitResult] = field(default_factory=list)  # the results of ``unit.mirrors``, committed with it


@dataclass
class CampaignResult:
    store: str
    spec_hash: str
    units_total: int
    units_already_done: int
    units_computed: int = 0
    units_failed: int = 0
    points_computed: int = 0
    compute_seconds: float = 0.0  # sum of the units' own compute times
    write_seconds: float = 0.0  # sum of the units' store write times
    cpu_seconds: float = 0.0  # sum of the units' compute CPU times
    wall_seconds: float = 0.0  # first submission to last completion
    threads: int = 0
    interrupted: bool = False
    stopped: bool = False
    torn_units: int = 0
    units_lost: int = 0  # cancelled futures (scheduler lost, or cancelled from outside): left pending
    units_mirrored: int = 0  # of units_computed: committed as the mirror at -h of a unit computed at +h
    units: list[UnitResult] = field(default_factory=list)

    @property
    def points_per_second(self) -> float:
        return self.points_computed / self.wall_seconds if self.wall_seconds > 0 else float("nan")

    @property
    def overhead(self) -> float:
        """(wall x threads - sum of compute) / sum of compute: scheduler, store and idle time."""
        if self.compute_seconds <= 0:
            return float("nan")
        return (self.wall_seconds * self.threads - self.compute_seconds) / self.compute_seconds


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stopped(stop) -> bool:
    if stop is None:
        return False
    if callable(stop) and not hasattr(stop, "is_set"):
        return bool(stop())
    return bool(stop.is_set())


class Campaign:
    """One campaign on one store: prepare (lock, template, scan), run on a client, close."""

    def __init__(self, spec: CampaignSpec, *, retry_failed: bool = False, progress: bool = True,
                 say: Callable[[str], None] | None = _say, break_lock: bool = False, extend: bool = False):
        self.spec = spec
        self.extend = extend  # grow the atlas in the store to this spec first (sweep.extend), under the lock
        self.plan: Plan = make_plan(spec)
        self.path = st_store.store_path(spec.run.store)  # a Path (local store) or a URL string
        self.loc = location(self.path)
        self.retry_failed = retry_failed
        self.progress = progress
        self.say = say or (lambda msg: None)
        self.lock = st_store.StoreLock(self.path, break_lock=break_lock)
        self.pending: list[Unit] = []
        self.result: CampaignResult | None = None
        self._params_common = {
            "omega": spec.axes["omega"],
            "solver": {"cells": spec.lattice.cells, "c2": spec.lattice.c2, "boundary": spec.lattice.boundary,
                       "method": spec.solver.method, "tol": spec.solver.tol, "max_iter": spec.solver.max_iter,
                       "spectrum": spec.solver.spectrum, "audit_fraction": spec.solver.audit_fraction,
                       "verdict": spec.verdict.model_dump(mode="json")},
        }
        self._bar = None
        self._last_progress = 0.0
        self._progress_doc: dict[str, Any] = {}

    # ---- preparing and closing (driver side, blocking I/O)
    def prepare(self) -> Campaign:
        est = check_size(self.spec)
        self.say(f"plan: {est}")
        created_dir = not self.loc.remote and not self.loc.exists()
        self.lock.acquire()
        try:
            if self.lock.notice:
                self.say(self.lock.notice)
            removed = st_store.remove_partials(self.path)
            if removed:
                self.say(f"removed {removed} partial chunk file(s) left by killed writers")
            if self.extend:
                from sweep.extend import relayout

                relayout(self.path, self.spec, self.say)
            created = st_store.create_or_open(self.spec, self.path, self.plan)
            scan = st_store.scan(self.plan, self.path)
            for unit in scan.torn:
                st_store.uncommit(self.path, unit)
            if scan.torn:
                self.say(f"found {len(scan.torn)} torn status chunk(s); their units will be recomputed")
            self.pending = with_mirrors(self.plan, pending_units(self.plan, scan.states,
                                                                 retry_failed=self.retry_failed), scan.states)
            n_pending = sum(u.commits for u in self.pending)
            n_mirrors = n_pending - len(self.pending)
            n_copies = sum(u.copy_of is not None for u in self.pending)
            done = scan.count(DONE) + (scan.count(FAILED) if not self.retry_failed else 0)
            self.result = CampaignResult(str(self.path), self.plan.hash, self.plan.n_units, done,
                                         torn_units=len(scan.torn))
            n_failed = scan.count(FAILED)
            what = "created" if created else "reopened"
            extra = f", {n_failed} failed (retry with --retry-failed)" if n_failed and not self.retry_failed else ""
            parts = [f"{n_mirrors} of them at -h, as the mirror of a unit at +h"] if n_mirrors else []
            if n_copies:
                parts.append(f"{n_copies} copied from their committed mirror at the other sign of h")
            mirrored = f" ({', '.join(parts)})" if parts else ""
            self.say(f"store: {what} {os.fspath(self.path)}: {done} of {self.plan.n_units} units done{extra}, "
                     f"{n_pending} to compute{mirrored}")
            if self.pending:  # a run that computes something is recorded for `sweep status`
                self._progress_doc = st_store.read_progress(self.path)
                self._progress_doc.setdefault("runs", []).append(
                    {"run_id": self.lock.run_id, "started": time.time(), "updated": time.time(), "units": 0,
                     "points": 0, "state": "running", "pid": os.getpid()})
                st_store.write_progress(self.path, self._progress_doc)
        except BaseException:
            self.lock.release()
            if created_dir and not any(name != st_store.LOCK_NAME for name in self.loc.entries()):
                self.loc.path.rmdir()
            raise
        return self

    def close(self, state: str = "finished") -> None:
        if not self.lock.held:
            return
        try:
            self._close_bar()
            runs = self._progress_doc.get("runs")
            if runs and runs[-1].get("run_id") == self.lock.run_id and self.result is not None:
                runs[-1]["state"] = state
                self._write_progress(time.time())
            r = self.result
            if r is not None and (r.units_computed or r.units_failed or r.torn_units):
                st_store.mark_updated(self.path)
        finally:
            self.lock.release()

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    # ---- the unit-driver interface: what a driver (``run``, ``arun``, the service's ``drive``) calls
    #
    #   prepare()                      lock, template, resume scan -> ``pending``
    #   window(threads)                how many units to keep in flight
    #   task_args(unit)                the arguments of ``client.submit`` (task function first), key plan.key(unit)
    #   is_stale_run(exc)              the task ran for another run (a reused key): it committed nothing
    #   resubmit_key(unit, seen)       a fresh key for one resubmission of such a unit, or None
    #   finish_unit(unit, status, value, exc, on_unit)   record a finished/errored task (writes failed points)
    #   close(state)                   progress record, lock released
    def task_args(self, unit: Unit) -> tuple:
        params = dict(self._params_common, c1=self.spec.axes["c1"][unit.c1_start:unit.c1_stop])
        # an absolute path (workers elsewhere do not share the driver's working directory), or the URL
        return (run_unit, self.loc.for_workers(), unit, params, self.lock.run_id)

    def is_stale_run(self, error: BaseException | None) -> bool:
        """A result of a task that ran for another run (a reused key): nothing was committed."""
        return isinstance(error, st_store.StaleRunError) or (
            isinstance(error, StoreError) and "no longer holds the lock" in str(error)
            and self.lock.run_id not in str(error))

    def resubmit_key(self, unit: Unit, resubmitted: set) -> str | None:
        """The fresh key for one resubmission of a unit whose result came from another run's task, or None."""
        if unit.index in resubmitted:
            return None
        resubmitted.add(unit.index)
        self.say(f"unit {unit.name}: its task key was still held by a task of an earlier run; "
                 f"resubmitted under a fresh key")
        return self.plan.key(unit) + "-r1"

    def window(self, threads: int) -> int:
        return self.spec.run.window or 2 * max(threads, 1) + 2

    def _start(self, threads: int) -> None:
        self.result.threads = threads
        if self.progress and self.pending:
            from tqdm.auto import tqdm

            total = sum(self.plan.points(u) * u.commits for u in self.pending)
            self._bar = tqdm(total=total, unit="pt", desc="points", file=sys.stderr,
                             smoothing=0.1, mininterval=0.5)

    def finish_unit(self, unit: Unit, status: str, value: Any, error: BaseException | None,
                    on_unit: Callable | None) -> UnitResult:
        """Record a finished or errored task of ``unit`` (and of the mirrors its task commits: their results
        are in the returned result's ``mirrored``; ``on_unit`` is called for each, the unit's own first)."""
        points = self.plan.points(unit)
        if status != "finished" and self.is_stale_run(error):
            # the task ran for an earlier run that lost the lock (a reused key): it committed nothing and
            # the unit stays pending for the next run; never commit it as failed
            self.say(f"unit {unit.name}: its task belonged to a run that no longer holds the lock; "
                     f"not committed, it stays pending (`sweep resume` computes it)")
            self.result.units_lost += unit.commits
            res = UnitResult(unit, 0, False, error=str(error).splitlines()[0])
            if on_unit is not None:
                on_unit(res)
            return res
        if status == "finished":
            res = UnitResult(unit, points, False, value["compute_seconds"], value["write_seconds"], value["statuses"],
                             cpu_seconds=value.get("cpu_seconds", 0.0),
                             mirror_of=unit.copy_of.name if unit.copy_of is not None else None)
            res.mirrored = [UnitResult(m, self.plan.points(m), False, statuses=dict(value["statuses"]),
                                       mirror_of=unit.name) for m in unit.mirrors]
        else:
            name = type(error).__name__ if error is not None else status
            msg = f"{name}: {error}" if error is not None else status
            msg = msg.splitlines()[0] if msg else name
            also = "".join(f" (and its mirror {m.name} at h={m.h:g})" for m in unit.mirrors)
            self.say(f"unit {unit.name} (branch={unit.branch}, gamma={unit.gamma:g}, h={unit.h:g}, "
                     f"c1[{unit.c1_start}:{unit.c1_stop}]){also} failed: {msg[:300]}; its points are marked failed")
            for u in (unit, *unit.mirrors):
                try:
                    st_store.write_failed(self.path, u, self.lock.run_id)
                except Exception as exc:  # the store itself failed: nothing more to do than tell
                    self.say(f"could not mark unit {u.name} failed: {exc}")
            res = UnitResult(unit, points, True, statuses={st.FAILED: points}, error=msg)
            res.mirrored = [UnitResult(m, self.plan.points(m), True, statuses={st.FAILED: self.plan.points(m)},
                                       error=msg, mirror_of=unit.name) for m in unit.mirrors]
        results = [res, *res.mirrored]
        for r in results:
            self._record(r)
        now = time.time()
        if now - self._last_progress > PROGRESS_INTERVAL:
            self._write_progress(now)
        if on_unit is not None:
            for r in results:
                on_unit(r)
        return res

    def _record(self, res: UnitResult) -> None:
        r = self.result
        if res.failed:
            r.units_failed += 1
        else:
            r.units_computed += 1
        r.units_mirrored += res.mirror_of is not None
        r.points_computed += res.points
        r.compute_seconds += res.compute_seconds
        r.write_seconds += res.write_seconds
        r.cpu_seconds += res.cpu_seconds
        r.units.append(res)
        if self._bar is not None:
            self._bar.update(res.points)

    def _write_progress(self, now: float) -> None:
        self._last_progress = now
        if not self._progress_doc.get("runs"):
            return
        run = self._progress_doc["runs"][-1]
        run.update(updated=now, units=self.result.units_computed + self.result.units_failed,
                   points=self.result.points_computed, seconds=self.result.wall_seconds or (now - run["started"]))
        try:
            st_store.write_progress(self.path, self._progress_doc)
        except OSError:
            pass

    # ---- the synchronous driver
    def run(self, client, *, stop=None, on_unit: Callable | None = None) -> CampaignResult:
        from distributed import as_completed

        threads = sum(client.nthreads().values())
        self._start(threads)
        todo = list(self.pending)
        todo.reverse()  # pop() from the end: plan order
        window = self.window(threads)
        retries = self.spec.run.retries
        futures: dict[Any, Unit] = {}
        inflight: dict[Any, Any] = {}
        t0 = time.perf_counter()

        resubmitted: set = set()

        def submit_one(ac, unit=None, key=None):
            unit = unit or todo.pop()
            fut = client.submit(*self.task_args(unit), key=key or self.plan.key(unit), retries=retries,
                                pure=False)
            futures[fut.key] = unit
            inflight[fut.key] = fut
            ac.add(fut)

        ac = as_completed([], with_results=False)
        try:
            while todo and len(futures) < window and not _stopped(stop):
                submit_one(ac)
            for fut in ac:
                unit = futures.pop(fut.key)
                inflight.pop(fut.key, None)
                if fut.status == "finished":
                    self.finish_unit(unit, "finished", fut.result(), None, on_unit)
                elif fut.status == "error":
                    exc = _exception(fut)
                    key = self.resubmit_key(unit, resubmitted) if self.is_stale_run(exc) else None
                    if key is not None and not _stopped(stop):
                        fut.release()
                        submit_one(ac, unit, key)
                        continue
                    self.finish_unit(unit, "error", None, exc, on_unit)
                else:  # cancelled: not a failure of the unit; it stays pending for the next run
                    self.result.units_lost += unit.commits
                fut.release()
                self.result.wall_seconds = time.perf_counter() - t0
                if _stopped(stop):
                    self.result.stopped = True
                    continue
                while todo and len(futures) < window:
                    submit_one(ac)
        except KeyboardInterrupt:
            self.result.interrupted = True
            try:
                client.cancel(list(inflight.values()))
            except Exception:
                pass
            raise
        finally:
            self.result.wall_seconds = time.perf_counter() - t0
            self.result.stopped = self.result.stopped or bool(todo)
        return self.result

    # ---- the asynchronous driver (a Client(asynchronous=True) on the caller's event loop)
    async def arun(self, client, *, stop=None, on_unit: Callable | None = None) -> CampaignResult:
        from distributed import as_completed

        nthreads = client.nthreads()  # scheduler_info() of an asynchronous client lists no workers
        if asyncio.iscoroutine(nthreads) or isinstance(nthreads, asyncio.Future):
            nthreads = await nthreads
        threads = sum(nthreads.values())
        self._start(threads)
        todo = list(reversed(self.pending))
        window = self.window(threads)
        futures: dict[Any, Unit] = {}
        t0 = time.perf_counter()
        ac = as_completed([], with_results=False)

        resubmitted: set = set()

        def submit_one(unit=None, key=None):
            unit = unit or todo.pop()
            fut = client.submit(*self.task_args(unit), key=key or self.plan.key(unit),
                                retries=self.spec.run.retries, pure=False)
            futures[fut.key] = unit
            ac.add(fut)

        try:
            while todo and len(futures) < window and not _stopped(stop):
                submit_one()
            async for fut in ac:
                unit = futures.pop(fut.key)
                if fut.status == "finished":
                    value = await fut
                    await asyncio.to_thread(self.finish_unit, unit, "finished", value, None, on_unit)
                elif fut.status == "error":
                    exc = await fut.exception()
                    key = self.resubmit_key(unit, resubmitted) if self.is_stale_run(exc) else None
                    if key is not None and not _stopped(stop):
                        fut.release()
                        submit_one(unit, key)
                        continue
                    await asyncio.to_thread(self.finish_unit, unit, "error", None, exc, on_unit)
                else:  # cancelled: stays pending
                    self.result.units_lost += unit.commits
                fut.release()
                if _stopped(stop):
                    self.result.stopped = True
                    continue
                while todo and len(futures) < window:
                    submit_one()
        finally:
            self.result.wall_seconds = time.perf_counter() - t0
            self.result.stopped = self.result.stopped or bool(todo)
        return self.result


def _exception(fut) -> BaseException | None:
    try:
        return fut.exception(timeout=10)
    except Exception as exc:  # cancelled futures raise here
        return exc


# ---------------------------------------------------------------- clusters
def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS says, else the CPU count)."""
    return (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()) or 1


def make_local_cluster(workers: int | None = None, *, dashboard_address: str | None = ":8787"):
    """An embedded LocalCluster: processes, one thread each, one worker per core, BLAS threads 1."""
    import logging

    from distributed import LocalCluster

    for k, v in BLAS_ENV.items():
        os.environ.setdefault(k, v)
    n = workers or usable_cores()
    # Ctrl-C in a terminal reaches the whole process group: the worker processes ignore SIGINT (inherited
    # at spawn; Python keeps an ignored SIGINT ignored), so that only the driver stops, and stops them.
    import signal
    import threading

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=dashboard_address,
                            silence_logs=logging.ERROR, env=dict(BLAS_ENV))
    except Exception as exc:
        raise ClusterError(f"could not start a local dask cluster of {n} workers: {exc}") from exc
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)


def _connect(scheduler: str, timeout: float = 20.0, tls_config: dict[str, Any] | None = None):
    """A Client of a running scheduler; a ClusterError of one line if it cannot be reached.

    ``tls_config``: dask config keys (dotted, from :func:`sweep.deploy.load_tls_config`) for the client's
    ``Security``; otherwise the dask config (``DASK_CONFIG``) decides, as for ``dask worker``.
    """
    import dask
    from distributed import Client
    from distributed.security import Security

    security = None
    try:
        with dask.config.set(tls_config or {}):
            security = Security()
        return Client(scheduler, timeout=timeout, security=security)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"could not reach the dask scheduler at {scheduler!r} within {timeout:g} s: "
                           f"{_one_line(exc)}") from None
    except (TypeError, ValueError) as exc:  # distributed's way of saying "tls:// without certificates"
        hint = ""
        if scheduler.startswith("tls://") and not (security and (security.tls_client_cert or security.tls_ca_file)):
            hint = ("; a tls:// scheduler needs certificates: DASK_CONFIG pointing at a folder like deploy/tls, "
                    "or --tls-config FILE")
        raise ClusterError(f"could not connect to the dask scheduler at {scheduler!r}: {_one_line(exc)}{hint}") \
            from None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:300]


def _resolve(spec_or_path) -> CampaignSpec:
    if isinstance(spec_or_path, CampaignSpec | dict):
        return parse_spec(spec_or_path)
    return load_spec(spec_or_path)


def run_campaign(spec_or_path, *, workers: int | None = None, scheduler: str | None = None, progress: bool = True,
                 client=None, stop=None, on_unit: Callable | None = None, retry_failed: bool = False,
                 dashboard_address: str | None = ":8787", say: Callable[[str], None] | None = _say,
                 cluster_config: dict[str, Any] | str | os.PathLike | None = None,
                 tls_config: dict[str, Any] | str | os.PathLike | None = None,
                 break_lock: bool = False, extend: bool = False) -> CampaignResult:
    """Create or continue the atlas of a spec and compute every pending unit. Returns the campaign's figures.

    ``client``: an existing (synchronous) distributed Client; ``scheduler``: the address of a running
    scheduler (``tls_config``: a dask TLS config file or its dotted keys); ``cluster_config``: a deploy
    config (:mod:`sweep.deploy`, e.g. ``deploy/slurm/cluster.yaml``) whose cluster is started here and
    closed at the end; otherwise an embedded LocalCluster of ``workers`` processes (default: one per
    core). ``break_lock``: replace a lock held by a run on another host (see :class:`sweep.store.StoreLock`).
    ``extend``: the store may hold the atlas of a spec that ``spec`` grows: grow it first (:mod:`sweep.extend`).
    Ctrl-C stops cleanly: the units in flight are cancelled, the lock released; resume continues.
    """
    from sweep import deploy

    spec = _resolve(spec_or_path)
    given = [name for name, v in (("--workers", workers), ("--scheduler", scheduler), ("--cluster", cluster_config))
             if v is not None]
    if len(given) > 1:
        raise InputError(f"give only one of `--workers` (embedded cluster), `--scheduler` (existing cluster) or "
                         f"`--cluster` (a deploy config), not {' and '.join(given)}")
    if tls_config is not None and scheduler is None:
        raise InputError("`--tls-config` applies to `--scheduler tls://...` only")
    if cluster_config is not None and not isinstance(cluster_config, dict):
        cluster_config = deploy.load_cluster_config(cluster_config)
    if tls_config is not None and not isinstance(tls_config, dict):
        tls_config = deploy.load_tls_config(tls_config)
    cluster = own_client = None
    if client is None and scheduler is not None:  # a scheduler that refuses us: fail before the store is touched
        own_client = client = _connect(scheduler, tls_config=tls_config)
    try:
        campaign = Campaign(spec, retry_failed=retry_failed, progress=progress, say=say,
                            break_lock=break_lock, extend=extend).prepare()
    except BaseException:
        if own_client is not None:
            with contextlib.suppress(Exception):
                own_client.close(timeout=10)
        raise
    state = "finished"
    try:
        if not campaign.pending:
            campaign.say("nothing to compute: the atlas is complete")
            return campaign.result
        if client is None:
            if cluster_config is not None:
                from distributed import Client

                cluster = deploy.start_cluster(cluster_config)
                campaign.say(f"cluster: {cluster_config['kind']} ({type(cluster).__name__}), scheduler "
                             f"{cluster.scheduler_address}")
                own_client = client = Client(cluster)
            else:
                from distributed import Client

                cluster = make_local_cluster(workers, dashboard_address=dashboard_address)
                own_client = client = Client(cluster)
        _check_workers_see_store(client, campaign.path)
        off = cluster is not None and dashboard_address is None
        campaign.say(f"dashboard: {'off' if off else _dashboard(client)}")
        result = campaign.run(client, stop=stop, on_unit=on_unit)
        if result.units_lost:
            campaign.say(f"{result.units_lost} unit(s) were cancelled on the cluster (or ran for an earlier run) "
                         f"and stay pending; "
                         f"`sweep resume {os.fspath(campaign.path)}` computes them")
        if result.stopped or result.units_lost:
            state = "stopped"
        _summary(campaign)
        return result
    except KeyboardInterrupt:
        state = "interrupted"
        campaign._close_bar()
        campaign.say(f"interrupted; continue with `sweep resume {os.fspath(campaign.path)}`")
        raise
    except BaseException:
        state = "error"
        raise
    finally:
        campaign.close(state)
        if own_client is not None:
            try:
                own_client.close(timeout=10)
            except Exception:
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=10)
            except Exception:
                pass


def _check_workers_see_store(client, path) -> None:
    """Every worker must reach the store: at the driver's absolute path (a shared filesystem), or its URL."""
    loc = location(path)
    target = loc.for_workers()
    try:
        if loc.remote:
            seen = client.run(st_store.reachable, target)
        else:
            seen = client.run(os.path.exists, os.path.join(target, "zarr.json"))
    except Exception:  # no workers yet, or they do not answer: the units will tell
        return
    blind = sorted(addr for addr, ok in seen.items() if not ok)
    if blind and loc.remote:
        raise ClusterError(f"{len(blind)} of {len(seen)} workers cannot read the store {target!r} (e.g. {blind[0]}); "
                           f"every worker needs the fsspec package of its protocol (s3fs for s3://) and the "
                           f"credentials and endpoint in its environment (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, "
                           f"AWS_ENDPOINT_URL)")
    if blind:
        raise ClusterError(f"{len(blind)} of {len(seen)} workers cannot see the store at {target!r} "
                           f"(e.g. {blind[0]}); the store must be on a filesystem shared by the driver and the workers")


def _dashboard(client) -> str:
    try:
        if "dashboard" not in client.scheduler_info().get("services", {}):
            return "off"
        return client.dashboard_link
    except Exception:
        return "not available"


def _summary(campaign: Campaign) -> None:
    campaign._close_bar()
    r = campaign.result
    rate = f"{r.points_per_second:,.0f} points/s" if r.wall_seconds > 0 else ""
    where = "at -h" if all(u.unit.h < 0 for u in r.units if u.mirror_of) else "of a unit at the other sign of h"
    mirrored = f" ({r.units_mirrored} as mirrors {where})" if r.units_mirrored else ""
    campaign.say(f"done: {r.units_computed} units computed{mirrored}, {r.units_failed} failed, "
                 f"{r.points_computed:,} points in {r.wall_seconds:.1f} s ({rate}); atlas: {os.fspath(campaign.path)}")


def resume_campaign(store: str | os.PathLike, **kw) -> CampaignResult:
    """Continue an atlas from the spec stored in it."""
    path = st_store.store_path(store)
    if not location(path).exists("zarr.json"):
        raise StoreError(f"no atlas at {os.fspath(path)!r}")
    spec = st_store.read_spec(path)
    return run_campaign(spec, **kw)


__all__ += ["resume_campaign", "PENDING"]


# ---------------------------------------------------------------- units that commit into a group of the store
class GroupRun:
    """The driver of units that commit into a group of an atlas's store (boundary panels, validation units).

    The same engine as the atlas's units: the store lock, whose run id every task checks before it commits;
    deterministic task keys (``key(unit)`` and the run id's first 8 digits); every pending unit submitted at
    once, in its order as the priority (a resumed run is predictable); results taken as they complete. A task
    is called as ``task(store, unit, options, run_id)`` and commits its own region of the group. Made by
    :func:`group_run` (a context manager: connects to ``scheduler`` before the store is touched, takes the
    lock; releases it and closes the client and cluster it made). :meth:`drive` is the synchronous loop;
    :func:`adrive_group` the same for an asynchronous client (the service).
    """

    def __init__(self, path, *, workers: int | None, client, dashboard_address: str | None,
                 say: Callable[[str], None]):
        self.path = path
        self.loc = location(path)
        self.workers = workers
        self.client = client
        self.dashboard_address = dashboard_address
        self.say = say
        self.lock = st_store.StoreLock(path)
        self.own_client = self.cluster = None
        self.threads = 0
        self.wall_seconds = 0.0
        self.interrupted = False

    def _client(self):
        if self.client is None:  # an embedded cluster, started only when there is something to run
            from distributed import Client

            self.cluster = make_local_cluster(self.workers, dashboard_address=self.dashboard_address)
            self.own_client = self.client = Client(self.cluster)
        return self.client

    def drive(self, task: Callable, pending: list, options: dict[str, Any], key: Callable[[Any], str], *,
              on_finished: Callable[[Any, Any], None], on_failed: Callable[[Any, BaseException | None, str], None],
              stop=None) -> None:
        """Run ``task`` for every unit of ``pending``: ``on_finished(unit, value)`` or ``on_failed(unit, exc,
        status)`` per unit as it completes. ``stop``: as for :func:`run_campaign` (the units in flight are left
        to the cluster). Ctrl-C cancels the submitted tasks."""
        from distributed import as_completed

        if not pending:
            return
        client = self._client()
        self.threads = sum(client.nthreads().values())
        run_id = self.lock.run_id
        store = self.loc.for_workers()
        t0 = time.perf_counter()
        futures, submitted = {}, []
        for i, unit in enumerate(pending):
            fut = client.submit(task, store, unit, options, run_id, key=f"{key(unit)}-{run_id[:8]}", pure=False,
                                priority=len(pending) - i)
            futures[fut.key] = unit
            submitted.append(fut)
        try:
            for fut in as_completed(submitted):
                unit = futures[fut.key]
                if fut.status == "finished":
                    on_finished(unit, fut.result())
                else:
                    on_failed(unit, _exception(fut), fut.status)
                fut.release()
                if _stopped(stop):
                    break
        except KeyboardInterrupt:
            self.interrupted = True
            with contextlib.suppress(Exception):
                client.cancel(submitted)
            raise
        finally:
            self.wall_seconds = time.perf_counter() - t0


@contextlib.contextmanager
def group_run(path, *, workers: int | None = None, scheduler: str | None = None, client=None,
              dashboard_address: str | None = ":0", say: Callable[[str], None] | None = _say):
    """A :class:`GroupRun` on the store at ``path``, holding its lock for the ``with`` block."""
    run = GroupRun(path, workers=workers, client=client, dashboard_address=dashboard_address,
                   say=say or (lambda msg: None))
    if client is None and scheduler is not None:  # a scheduler that refuses us: fail before the store is touched
        run.own_client = run.client = _connect(scheduler)
    try:
        run.lock.acquire()
        if run.lock.notice:
            run.say(run.lock.notice)
        yield run
    finally:
        run.lock.release()
        if run.own_client is not None:
            with contextlib.suppress(Exception):
                run.own_client.close(timeout=10)
        if run.cluster is not None:
            with contextlib.suppress(Exception):
                run.cluster.close(timeout=10)


async def adrive_group(client, store: str, run_id: str, task: Callable, pending: list, options: dict[str, Any],
                       key: Callable[[Any], str], on_result: Callable | None = None) -> dict[str, int]:
    """:meth:`GroupRun.drive` on an asynchronous dask ``client`` (the caller holds the store lock of ``run_id``).

    ``await on_result(unit, value, exc)`` per completed unit (``exc`` None on success). A unit whose future was
    cancelled (the client lost the scheduler) is not the unit's fault: it is counted as ``cancelled``, not
    handed to ``on_result``, and stays pending. Returns the counts ``done``, ``failed``, ``cancelled``."""
    out = {"done": 0, "failed": 0, "cancelled": 0}
    futures = [client.submit(task, store, u, options, run_id, key=f"{key(u)}-{run_id[:8]}", pure=False,
                             priority=len(pending) - i) for i, u in enumerate(pending)]

    async def one(fut, unit):
        try:
            return unit, await fut, None
        except Exception as exc:  # noqa: BLE001 - the unit's failure is data for the caller
            return unit, None, exc

    try:
        for next_done in asyncio.as_completed([one(f, u) for f, u in zip(futures, pending)]):
            unit, value, exc = await next_done
            if exc is not None and (isinstance(exc, asyncio.CancelledError) or "cancelled" in str(exc).lower()):
                out["cancelled"] += 1
                continue
            out["failed" if exc is not None else "done"] += 1
            if on_result is not None:
                await on_result(unit, value, exc)
    finally:
        with contextlib.suppress(Exception):
            await client.cancel([f for f in futures if not f.done()])
        for f in futures:
            with contextlib.suppress(Exception):
                f.release()
    return out


__all__ += ["GroupRun", "group_run", "adrive_group"]


# ---------------------------------------------------------------- boundary tracing: a second kind of unit
def run_boundary_unit(store: str, panel, options: dict[str, Any], run_id: str | None) -> dict[str, Any]:
    """The dask task of a :class:`sweep.plan.PanelUnit`: trace one panel's boundaries and commit its group."""
    from sweep import boundaries as bnd

    cpu0 = time.thread_time()
    t0 = time.perf_counter()
    table, result = bnd.trace_unit(store, panel, options)
    st_store.write_boundary_panel(store, panel, table, bnd.options_hash(options), run_id)
    return {"panel": panel.name, "curves": len(result.curves), "points": int(table.sizes.get("point", 0)),
            "evaluations": result.evaluations, "unresolved_edges": result.unresolved_edges,
            "compute_seconds": result.seconds, "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.thread_time() - cpu0}


@dataclass
class BoundaryResult:
    store: str
    panels_total: int
    panels_already_done: int
    panels_traced: int = 0
    panels_failed: int = 0
    panels_skipped: int = 0  # panels of the atlas whose units are not all committed yet
    compute_seconds: float = 0.0
    cpu_seconds: float = 0.0
    wall_seconds: float = 0.0
    threads: int = 0
    summaries: list[dict[str, Any]] = field(default_factory=list)


def run_boundaries(store: str | os.PathLike, *, finite_size: bool = False, existence: bool = True, refine: int = 1,
                   retrace: bool = False, workers: int | None = None, scheduler: str | None = None, client=None,
                   say: Callable[[str], None] | None = _say, dashboard_address: str | None = ":0",
                   stop=None) -> BoundaryResult:
    """Trace the boundaries of every complete panel of an atlas as dask tasks, then write the ``boundaries`` table.

    The same engine as the units: the store lock, deterministic task keys, a commit per panel (its group's
    commit attribute), so a killed tracing resumes with the panels not yet committed and gives the same
    curves. ``retrace``: trace every panel again. ``stop``: as for :func:`run_campaign`.
    """
    from sweep import boundaries as bnd
    from sweep.plan import panel_key, panel_units, traceable_panels

    say = say or (lambda msg: None)
    if refine < 0:
        raise InputError(f"`--refine` must be 0 or more (got {refine}).")
    path = st_store.store_path(store)
    loc = location(path)
    if not loc.exists("zarr.json"):
        raise StoreError(f"no atlas at {os.fspath(path)!r}")
    spec = st_store.read_spec(path)
    plan = make_plan(spec)
    options = bnd.options_doc(finite_size=finite_size, existence=existence, refine=refine)
    ohash = bnd.options_hash(options)
    with group_run(path, workers=workers, scheduler=scheduler, client=client, dashboard_address=dashboard_address,
                   say=say) as run:
        panels = panel_units(plan)
        ready = traceable_panels(plan, st_store.scan(plan, path).states)
        done = set() if retrace else st_store.boundary_panels_done(path, ohash)
        pending = [p for p in ready if p.name not in done]
        result = BoundaryResult(os.fspath(path), len(panels), len(ready) - len(pending),
                                panels_skipped=len(panels) - len(ready))
        if result.panels_skipped:
            say(f"{result.panels_skipped} of {len(panels)} panels are not complete in the atlas; not traced "
                f"(`sweep resume {os.fspath(path)}` first)")
        say(f"boundaries: {result.panels_already_done} of {len(ready)} panels traced, {len(pending)} to trace")

        def finished(p, s) -> None:
            result.panels_traced += 1
            result.compute_seconds += s["compute_seconds"]
            result.cpu_seconds += s["cpu_seconds"]
            result.summaries.append(s)
            say(f"panel {p.name} (branch={p.branch}, gamma={p.gamma:g}, h={p.h:g}): {s['curves']} curves, "
                f"{s['points']} points, {s['evaluations']} spectra, {s['compute_seconds']:.1f} s")

        def failed(p, exc, status) -> None:
            result.panels_failed += 1
            say(f"panel {p.name} failed: {_one_line(exc or status)}; it stays untraced")

        try:
            run.drive(run_boundary_unit, pending, options, lambda p: panel_key(plan, p, ohash), on_finished=finished,
                      on_failed=failed, stop=stop)
        finally:
            result.threads, result.wall_seconds = run.threads, run.wall_seconds
        traced = st_store.boundary_panels_done(path, ohash)
        tables = [st_store.read_boundary_panel(path, p.name) for p in panels if p.name in traced]
        if tables:
            table = bnd.combine(tables, {"sweep_spec_hash": plan.hash, "options": json.dumps(options),
                                         "options_hash": ohash})
            st_store.write_boundaries(path, table)
            say(f"boundaries: {int(table.sizes['curve'])} curves, {int(table.sizes['point'])} points in "
                f"{len(tables)} panels; xarray.open_zarr({os.fspath(path)!r}, group='boundaries')")
        return result


__all__ += ["run_boundary_unit", "run_boundaries", "BoundaryResult"]


# ---------------------------------------------------------------- validation in the chain: a third kind of unit
def run_validation_unit(store: str, unit, options: dict[str, Any], run_id: str | None) -> dict[str, Any]:
    """The dask task of a :class:`sweep.plan.ValidationUnit`: run the point in the chain, commit its region."""
    from sweep import validation as val

    result = val.compute_unit(unit, options)
    st_store.write_validation_unit(store, unit, val.unit_arrays(result), run_id)
    return {"unit": unit.name, "chain_verdict": int(result["chain_verdict"]),
            "compute_seconds": float(result["compute_seconds"]), "cpu_seconds": float(result["cpu_seconds"])}


@dataclass
class ValidationResult:
    store: str
    options_hash: str
    units_total: int
    units_already_done: int
    units_computed: int = 0
    units_failed: int = 0
    compute_seconds: float = 0.0
    cpu_seconds: float = 0.0
    wall_seconds: float = 0.0
    threads: int = 0
    interrupted: bool = False


def run_validation(store: str | os.PathLike, *, size: int, seed: int = 0, eps=(0.02,), T: float = 100.0,
                   amplitude: float = 1e-3, series: int = 201, replace: bool = False, retry_failed: bool = False,
                   workers: int | None = None, scheduler: str | None = None, client=None,
                   say: Callable[[str], None] | None = _say, dashboard_address: str | None = ":0",
                   stop=None) -> ValidationResult:
    """Sample the atlas by (branch, verdict), run every (sample, eps) in the Klein–Gordon chain as dask tasks.

    The same engine as the units: the store lock, deterministic task keys, a commit per unit (its
    ``chain_verdict`` chunk, written last), so a killed validation resumes with the units not yet committed and
    gives the same table. Another sample or criterion on a validated atlas is refused, naming the options that
    differ, unless ``replace``. ``retry_failed``: run the units committed as failed again.
    """
    from sweep import validation as val
    from sweep.plan import validation_key

    say = say or (lambda msg: None)
    checked = val.check_options(size=size, seed=seed, eps=eps, T=T, amplitude=amplitude, series=series)
    path = st_store.store_path(store)
    ds, options, existing = validation_setup(path, checked, replace=replace)
    ohash = val.options_hash(options)
    with group_run(path, workers=workers, scheduler=scheduler, client=client, dashboard_address=dashboard_address,
                   say=say) as run:
        removed = st_store.remove_partials(path)
        if removed:
            say(f"removed {removed} partial chunk file(s) left by killed writers")
        if validation_template_needed(existing, ohash):
            st_store.create_validation(path, val.template(ds, options))
            say(f"validation: created group {st_store.VALIDATION_GROUP!r} ({ohash})")
        units, pending, (n, k) = validation_pending(path, retry_failed=retry_failed)
        result = ValidationResult(os.fspath(path), ohash, len(units), len(units) - len(pending))
        say(f"validation: {n} sample points x {k} eps = {len(units)} units; {result.units_already_done} done, "
            f"{len(pending)} to run (T = {checked['T']:g}, eps = {', '.join(f'{e:g}' for e in checked['eps'])})")

        def finished(u, s) -> None:
            result.units_computed += 1
            result.compute_seconds += s["compute_seconds"]
            result.cpu_seconds += s["cpu_seconds"]

        def failed(u, exc, status) -> None:
            say(f"validation unit {u.name} (branch={u.branch}, omega={u.omega:g}, c1={u.c1:g}, "
                f"eps={u.eps:g}) failed: {_one_line(exc or status)}; committed as failed")
            if not isinstance(exc, st_store.StaleRunError):
                st_store.write_validation_unit(path, u, val.failed_arrays(options["series"]), run.lock.run_id)
            result.units_failed += 1

        try:
            run.drive(run_validation_unit, pending, options, lambda u: validation_key(ohash, u),
                      on_finished=finished, on_failed=failed, stop=stop)
        finally:
            result.threads, result.wall_seconds, result.interrupted = run.threads, run.wall_seconds, run.interrupted
        if pending:
            say(f"validation: {result.units_computed} units run, {result.units_failed} failed in "
                f"{result.wall_seconds:.1f} s on {result.threads} threads; "
                f"xarray.open_zarr({os.fspath(path)!r}, group={st_store.VALIDATION_GROUP!r})")
        return result


def validation_setup(path, checked: dict[str, Any], *, replace: bool = False):
    """The checks of a validation before the store is locked: the atlas, its verdict, an existing validation of
    other options (refused naming them unless ``replace``). Returns (the atlas dataset, the options document,
    the existing group's attributes or None). :class:`InputError` naming the field otherwise."""
    from sweep import validation as val

    loc = location(path)
    if not loc.exists("zarr.json"):
        raise InputError(f"`store`: no atlas at {os.fspath(path)!r}")
    attrs = st_store.read_attrs(path)
    if "sweep_spec" not in attrs:
        raise InputError(f"`store`: {os.fspath(path)!r} is not a sweep atlas")
    ds = st_store.open_dataset(path)
    if "verdict" not in ds.data_vars:
        raise InputError(f"`store`: the atlas {os.fspath(path)!r} has no `verdict` variable (written before the "
                         f"verdict existed); the sample is stratified by it")
    if val.committed_points(ds) == 0:
        raise InputError(f"`store`: the atlas {os.fspath(path)!r} has no point with a state and a verdict yet")
    options = val.options_doc(checked, attrs)
    ohash = val.options_hash(options)
    existing = st_store.validation_attrs(path)
    complete = existing is not None and existing.get(val.TEMPLATE_ATTR) == "complete"
    if complete and existing.get("options_hash") != ohash and not replace:
        diffs = val.options_diff(json.loads(existing.get("options", "{}")), options)
        raise InputError(f"`store`: {os.fspath(path)!r} holds a validation with other options "
                         f"({'; '.join(diffs[:4])}); rerun with the same options to continue it, "
                         f"or `--replace` to start another")
    return ds, options, existing


def validation_template_needed(existing: dict[str, Any] | None, ohash: str) -> bool:
    """Whether the group's template must be (re)written: none yet, cut short, or of other options."""
    from sweep.validation import TEMPLATE_ATTR

    return existing is None or existing.get(TEMPLATE_ATTR) != "complete" or existing.get("options_hash") != ohash


def validation_pending(path, *, retry_failed: bool = False) -> tuple[list, list, tuple[int, int]]:
    """Every :class:`sweep.plan.ValidationUnit` of the group at ``path`` (sample-major), those to run, and the
    group's (samples, eps) shape."""
    from sweep import validation as val
    from sweep.plan import ValidationUnit

    table = st_store.open_validation(path, ["branch", "gamma", "h", "c1", "omega"])
    states = st_store.validation_states(path)
    n, k = states.shape
    units = [ValidationUnit((i, j), int(table["branch"].values[i]), float(table["gamma"].values[i]),
                            float(table["h"].values[i]), float(table["c1"].values[i]),
                            float(table["omega"].values[i]), float(table["eps"].values[j]))
             for i, j in np.ndindex(n, k)]
    todo = states == 0
    if retry_failed:
        todo |= states == val.wv.FAILED
    return units, [u for u in units if todo[u.index]], (n, k)


__all__ += ["validation_setup", "validation_template_needed", "validation_pending"]


__all__ += ["run_validation_unit", "run_validation", "ValidationResult"]
