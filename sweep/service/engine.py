"""The service's side of the campaign engine: an asynchronous unit driver and the atlas read-outs.

:func:`drive` runs one campaign on an asynchronous ``distributed.Client`` on the caller's event loop.
It reuses the engine's pieces as they are: :class:`sweep.runner.Campaign` for the lock, the template, the
resume scan and the per-unit bookkeeping (its unit-driver interface: ``prepare``, ``window``, ``task_args``,
``finish_unit``, ``close``), the same task function (:func:`sweep.runner.run_unit`) with the same arguments
and the same deterministic keys (:meth:`sweep.plan.Plan.key`), so a service campaign and ``sweep run`` of
the same spec write the same atlas. What it adds is what a long-running service needs and ``Campaign.arun`` does not do:

- a unit whose future is *cancelled* (the client lost the scheduler, or the service cancelled it) is
  not committed as failed: it stays pending and the next run computes it;
- ``stop`` (a cancel): no more submissions, the units in flight finish, bounded by ``cancel_timeout``
  seconds, after which they are cancelled (and stay pending);
- ``abort`` (the scheduler is lost, or the service shuts down): return at once, commit nothing more.

Only a task that raised (after ``run.retries``) or kept killing workers commits its points as failed,
exactly as in the CLI runner.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sweep import store as st_store
from sweep.plan import DONE, FAILED, Plan, make_plan
from sweep.runner import Campaign, UnitResult
from sweep.spec import CampaignSpec

__all__ = ["RunOutcome", "drive", "atlas_counts", "read_counts", "summary_rows"]

log = logging.getLogger("sweep.service")


@dataclass
class RunOutcome:
    kind: str  # "complete" | "stopped" (cancel) | "lost" (scheduler lost or service stopping)
    message: str = ""
    units_computed: int = 0
    units_left: int = 0


def atlas_counts(plan: Plan, states: np.ndarray) -> dict[str, int]:
    """Units and points by state, from the per-unit states of a scan (the atlas is the truth)."""
    points = np.zeros(plan.unit_shape, dtype=np.int64)
    for unit in plan.units():
        points[unit.index] = plan.points(unit)
    done = (states == DONE) | (states == FAILED)
    return {"units_total": plan.n_units, "units_done": int(done.sum()), "units_failed": int((states == FAILED).sum()),
            "points_total": plan.n_points, "points_done": int(points[done].sum()),
            "points_failed": int(points[states == FAILED].sum())}


def read_counts(spec: CampaignSpec, path: Path) -> dict[str, int] | None:
    """The counts of an existing atlas (read-only: status chunks only), or None if there is none yet."""
    plan = make_plan(spec)
    if not (path / "zarr.json").exists():
        return None
    try:
        return atlas_counts(plan, st_store.scan(plan, path).states)
    except Exception:  # an interrupted template
        return None


async def drive(spec: CampaignSpec, path: Path, client, *, stop: asyncio.Event, abort: asyncio.Event,
                cancel_timeout: float, retry_failed: bool = False,
                on_prepared: Callable[[dict[str, int]], None] | None = None,
                on_unit: Callable[[UnitResult, dict[str, Any]], Any] | None = None) -> RunOutcome:
    """Compute the pending units of ``spec`` into the atlas at ``path`` on the asynchronous ``client``.

    ``on_unit(result, counts)`` is called after each committed unit, in order; it may be a coroutine
    function (awaited before the next unit is handled)."""
    campaign = Campaign(spec.with_store(os.fspath(path)), retry_failed=retry_failed, progress=False,
                        say=lambda msg: log.info("%s: %s", path.name, msg), extend=True)  # grows=: docs/extend.md
    # transient errors (no file descriptor left for a moment, ...) are retried here; the dispatcher retries a
    # run that still ends in one, and fails a campaign only for an error of the atlas itself
    await asyncio.to_thread(st_store.retry_transient, campaign.prepare)
    state = "finished"
    try:
        counts = await asyncio.to_thread(st_store.retry_transient, lambda: atlas_counts(
            campaign.plan, st_store.scan(campaign.plan, campaign.path).states))
        if retry_failed:  # the failed units will be computed again: not done
            counts["units_done"] -= counts["units_failed"]
            counts["points_done"] -= counts["points_failed"]
            counts["units_failed"] = counts["points_failed"] = 0
        if on_prepared is not None:
            on_prepared(counts)
        if not campaign.pending:
            return RunOutcome("complete")
        await _check_workers_see_store(client, campaign.path)
        try:
            outcome = await _drive_units(campaign, client, stop, abort, cancel_timeout, counts, on_unit)
        except Exception as exc:
            if not (abort.is_set() or getattr(client, "status", "running") != "running"):
                raise
            # the client went away under us (submit or nthreads on a closed client): not the campaign's fault
            outcome = RunOutcome("lost", f"the dask client was lost ({type(exc).__name__}: {exc})"[:300])
        state = {"complete": "finished", "stopped": "stopped"}.get(outcome.kind, "interrupted")
        return outcome
    except BaseException:
        state = "error"
        raise
    finally:
        await asyncio.shield(asyncio.to_thread(campaign.close, state))


async def _check_workers_see_store(client, path: Path) -> None:
    """Every worker must reach the store at the service's absolute path (as ``run_campaign`` checks)."""
    from sweep.errors import ClusterError

    target = os.path.join(os.path.abspath(path), "zarr.json")
    try:
        seen = await asyncio.wait_for(client.run(os.path.exists, target), 30)
    except Exception:  # no workers yet, or they do not answer: the units will tell
        return
    blind = sorted(addr for addr, ok in seen.items() if not ok)
    if blind:
        raise ClusterError(f"{len(blind)} of {len(seen)} workers cannot see the store at {os.path.abspath(path)!r} "
                           f"(e.g. {blind[0]}); put the atlases on a filesystem they share (`sweep serve --atlas-dir`)")


async def _drive_units(campaign: Campaign, client, stop: asyncio.Event, abort: asyncio.Event, cancel_timeout: float,
                       counts: dict[str, int], on_unit) -> RunOutcome:
    plan = campaign.plan
    threads = sum((await client.nthreads()).values())
    window = campaign.window(threads)
    retries = campaign.spec.run.retries
    todo = list(reversed(campaign.pending))  # pop() from the end: plan order
    inflight: dict[str, tuple[Any, Any]] = {}
    finished: asyncio.Queue = asyncio.Queue()
    trackers: set[asyncio.Task] = set()
    lost = forced = False
    deadline = None
    computed = uncommitted = 0

    async def track(fut, unit) -> None:
        try:
            exc = await fut.exception()
        except Exception as e:  # the connection went away while waiting
            exc = e
        status, value = fut.status, None
        if status == "finished":
            try:
                value = await fut
            except Exception as e:
                status, exc = "lost", e
        await finished.put((fut, unit, status, value, exc))

    resubmitted: set = set()

    def submit_one(unit=None, key=None) -> None:
        unit = todo.pop() if unit is None else unit
        fut = client.submit(*campaign.task_args(unit), key=key or plan.key(unit), retries=retries, pure=False)
        inflight[fut.key] = (fut, unit)
        task = asyncio.ensure_future(track(fut, unit))
        trackers.add(task)
        task.add_done_callback(trackers.discard)

    try:
        while True:
            if abort.is_set():
                break
            if not (stop.is_set() or lost):
                while todo and len(inflight) < window:
                    submit_one()
            if not inflight:
                break
            if stop.is_set() and deadline is None:
                deadline = time.monotonic() + cancel_timeout
            try:
                fut, unit, status, value, exc = await asyncio.wait_for(finished.get(), 0.25)
            except TimeoutError:
                if deadline is not None and not forced and time.monotonic() > deadline:
                    forced = True
                    log.info("%s: cancel timeout: cancelling %d unit(s) in flight", campaign.path.name, len(inflight))
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(client.cancel([f for f, _ in inflight.values()]), 10)
                continue
            inflight.pop(fut.key, None)
            if status == "error" and campaign.is_stale_run(exc) and not (stop.is_set() or lost or abort.is_set()):
                # the key was still held by a task of an earlier run (a reused deterministic key): that task
                # committed nothing; run the unit once more under a fresh key, as the CLI runner does
                key = campaign.resubmit_key(unit, resubmitted)
                if key is not None:
                    with contextlib.suppress(Exception):
                        fut.release()
                    submit_one(unit, key)
                    continue
            if status == "error" and campaign.is_stale_run(exc):
                # records it, commits nothing
                await asyncio.to_thread(campaign.finish_unit, unit, status, value, exc, None)
                uncommitted += unit.commits
            elif status in ("finished", "error"):
                first = await asyncio.to_thread(campaign.finish_unit, unit, status, value, exc, None)
                for res in (first, *first.mirrored):  # a unit at -h committed by the task of its mirror at +h
                    computed += 1
                    counts["units_done"] += 1
                    counts["points_done"] += res.points
                    if res.failed:
                        counts["units_failed"] += 1
                        counts["points_failed"] += res.points
                    if on_unit is not None:
                        done = on_unit(res, dict(counts))
                        if inspect.isawaitable(done):
                            await done
            else:  # cancelled: not committed, it stays pending
                uncommitted += unit.commits
                if not (forced or abort.is_set()):
                    lost = True  # cancelled by someone else than us: the client lost the scheduler
                    log.warning("%s: unit %s came back %s (%s); the campaign goes back to the queue",
                                campaign.path.name, unit.name, status, exc)
            with contextlib.suppress(Exception):
                fut.release()
    finally:
        if inflight:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.cancel([f for f, _ in inflight.values()]), 5)
        for task in list(trackers):
            task.cancel()
    left = sum(u.commits for u in todo) + sum(u.commits for _, u in inflight.values()) + uncommitted
    if abort.is_set() or lost:
        return RunOutcome("lost", "the dask scheduler was lost" if lost else "aborted", computed, left)
    if stop.is_set() and left:
        return RunOutcome("stopped", "cancelled", computed, left)
    if left:  # a unit whose task belonged to an earlier run was not committed: queue again, it stays pending
        return RunOutcome("lost", f"{left} unit(s) not committed", computed, left)
    return RunOutcome("complete", "", computed, 0)


# ---------------------------------------------------------------- read-outs
def summary_rows(path: Path, tol: float | None = None) -> list[dict[str, Any]]:
    """The rows of ``sweep show --json``: per (branch, gamma, h), the numbers of :func:`sweep.queries.summary`.

    The same definitions (:mod:`sweep.queries`: stable is the verdict ``stable`` at the atlas's tolerance, or
    status ok and ``max_re_lambda <= tol`` for another ``tol``; the verdict counts; the largest growth rate
    over (c1, omega) among the points with a state, the first one on ties), computed here with numpy on the
    arrays they need, each read once, whole, without dask (the xarray path reads ``status`` three times and
    ``max_re_lambda`` twice through a dask graph of one task per chunk: its cost grows with the units, about
    7 ms per (branch, gamma, h) row). ``sweep show`` keeps the xarray path; the service's tests check that
    the two agree row for row."""
    import xarray as xr

    from sweep.plan import DIMS
    from sweep.queries import atlas_tolerance
    from sweep.storage import location
    from workers import status as st
    from workers import verdict as vd

    ds = xr.open_zarr(location(path).zarr_store(read_only=True), consolidated=True, chunks=None)
    has_verdict = "verdict" in ds.data_vars
    use_verdict = has_verdict and (tol is None or tol == atlas_tolerance(ds))
    tol = atlas_tolerance(ds) if tol is None else tol
    status = ds["status"].transpose(*DIMS).values
    lam = ds["max_re_lambda"].transpose(*DIMS).values
    nb, ng, nh, nc, no = status.shape
    status, lam = status.reshape(nb, ng, nh, nc * no), lam.reshape(nb, ng, nh, nc * no)
    verdict = ds["verdict"].transpose(*DIMS).values.reshape(nb, ng, nh, nc * no) if has_verdict else None
    ok = status == st.OK
    states = ok.sum(-1)
    computed = (status != st.NOT_COMPUTED).sum(-1)
    failed = (status == st.FAILED).sum(-1)
    if use_verdict:
        stable = (ok & (verdict == vd.STABLE)).sum(-1)
    else:
        with np.errstate(invalid="ignore"):
            stable = (ok & (lam <= tol)).sum(-1)
    counts = {name: ((verdict == vd.FLAGS[name]).sum(-1) if has_verdict else None)
              for name in ("unstable", "finite_size", "unresolved")}
    lam_ok = np.where(ok, lam, np.nan)
    valid = ~np.isnan(lam_ok).all(-1)
    idx = np.where(np.isnan(lam_ok), -np.inf, lam_ok).argmax(-1)
    best = np.take_along_axis(lam_ok, idx[..., None], -1)[..., 0]
    c1, omega = ds["c1"].values, ds["omega"].values
    coords = [ds[d].values for d in ("branch", "gamma", "h")]

    def num(x) -> float | None:
        x = float(x)
        return None if x != x else x

    rows = []
    for i in np.ndindex(nb, ng, nh):
        has = bool(valid[i])
        rows.append({"branch": int(coords[0][i[0]]), "gamma": float(coords[1][i[1]]), "h": float(coords[2][i[2]]),
                     "points": int(nc * no), "computed": int(computed[i]), "states": int(states[i]),
                     "failed": int(failed[i]),
                     "stable_fraction": float(stable[i] / states[i]) if states[i] else None,
                     **{k: (None if v is None else int(v[i])) for k, v in counts.items()},
                     "max_re_lambda": num(best[i]) if has else None,
                     "omega_at": float(omega[idx[i] % no]) if has else None,
                     "c1_at": float(c1[idx[i] // no]) if has else None})
    return rows
