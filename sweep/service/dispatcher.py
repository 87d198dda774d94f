"""The scheduler loop: the one thing in the service that changes campaign states.

HTTP handlers only record requests (a new campaign row in ``queued``, ``cancel_requested``,
``resubmit_requested``) and :meth:`Dispatcher.wake` the loop. The loop, on every wake and at least once a
second:

1. settles the runs that ended: all units committed -> ``succeeded`` (failed points do not fail a
   campaign); stopped by a cancel -> ``cancelled``; the scheduler was lost or the service is stopping ->
   back to ``queued`` (never ``failed``); a transient error (no file descriptor left, ...) -> back to
   ``queued``, retried after a growing delay; any other error -> ``succeeded`` if the atlas has every
   unit committed all the same, else ``failed`` with its message;
2. applies the requests: cancel of a queued campaign -> ``cancelled``, of a running one -> ``cancelling``
   (the run stops submitting and lets its units in flight finish, within the cancel timeout);
   resubmit of a terminal one -> ``queued`` (its run computes only what the atlas is missing);
3. starts queued campaigns while the scheduler is connected, up to the global cap on running
   campaigns and each user's cap, in fair-share order (:func:`fair_order`).

A second task keeps the dask client: it connects (to an embedded cluster of its own by default:
:class:`sweep.service.cluster.EmbeddedCluster`, started again if it dies), checks the
client's status and a heartbeat, and on a loss aborts the runs (their campaigns go back to the queue)
and reconnects with exponential backoff.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sweep import store as st_store
from sweep.service.config import ServiceConfig
from sweep.service.db import TERMINAL, Database
from sweep.service.engine import RunOutcome, atlas_counts, drive, read_counts
from sweep.service.guard import public_message
from sweep.spec import parse_spec

__all__ = ["Dispatcher", "fair_order"]

log = logging.getLogger("sweep.service")


def fair_order(queued: Iterable[dict[str, Any]], running_per_user: dict[str, int],
               user_max_running: int | None = None) -> list[dict[str, Any]]:
    """The order in which queued campaigns start: fair share across users, priority within a user.

    ``queued``: rows with ``owner``, ``priority``, ``number`` (submission order). Each step takes the user
    with the fewest running (and already picked) campaigns, ties going to the user whose next campaign
    was submitted first; within a user, the highest priority first, then the oldest. Users at
    ``user_max_running`` are skipped. A pure function (no I/O).
    """
    heads: dict[str, list[dict[str, Any]]] = {}
    for row in sorted(queued, key=lambda r: (-r["priority"], r["number"])):
        heads.setdefault(row["owner"], []).append(row)
    load = Counter(running_per_user)
    out = []
    while heads:
        eligible = [u for u in heads if user_max_running is None or load[u] < user_max_running]
        if not eligible:
            break
        user = min(eligible, key=lambda u: (load[u], heads[u][0]["number"]))
        out.append(heads[user].pop(0))
        load[user] += 1
        if not heads[user]:
            del heads[user]
    return out


@dataclass
class Run:
    task: asyncio.Task
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    abort: asyncio.Event = field(default_factory=asyncio.Event)
    reason: str = ""


class Holds(Counter):
    """Spec hashes held by the jobs that write into their atlas outside a campaign, counted per hash: ``add`` one
    hold, ``discard`` one; a hash is ``in`` it while any hold remains."""

    def add(self, key: str) -> None:
        self[key] += 1

    def discard(self, key: str) -> None:
        if self[key] <= 1:
            self.pop(key, None)
        else:
            self[key] -= 1


class Dispatcher:
    TRANSIENT_RETRIES = 8  # runs in a row that may end in a transient error before the campaign fails

    def __init__(self, config: ServiceConfig, db: Database):
        self.config = config
        self.db = db
        self.client = None
        self.cluster = None
        self.runs: dict[str, Run] = {}
        self.transient: dict[str, int] = {}  # campaign -> runs in a row that ended in a transient error
        self.not_before: dict[str, float] = {}  # campaign -> when it may start again (after a transient error)
        self.closing = False
        # spec hashes whose atlas is being traced or validated (routes_boundaries, routes_validation): not started;
        # counted, so that one of two overlapping holds ending (a refused second one) does not free the other
        self.tracing = Holds()
        self._wake = asyncio.Event()
        self._waiters: set[asyncio.Future] = set()
        self._tasks: list[asyncio.Task] = []
        self.health: dict[str, Any] = {"connected": False, "address": config.scheduler, "embedded":
                                       config.scheduler is None, "workers": 0, "threads": 0, "lost_since": None,
                                       "reconnects": 0, "last_error": None}

    # ---------------------------------------------------------------- wake-ups and change notices
    def wake(self) -> None:
        self._wake.set()

    def notify(self) -> None:
        """Tell long polls and event streams that something changed (call after a DB write)."""
        for fut in self._waiters:
            if not fut.done():
                fut.set_result(None)
        self._waiters.clear()

    async def wait_change(self, timeout: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._waiters.add(fut)
        try:
            await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            pass
        finally:
            self._waiters.discard(fut)

    def _set_state(self, cid: str, state: str, event: dict[str, Any] | None = None, **fields: Any) -> None:
        self.db.set_state(cid, state, event, **fields)
        log.info("campaign %s: %s%s", cid, state, f" ({event['reason']})" if event and event.get("reason") else "")
        self.notify()

    # ---------------------------------------------------------------- life cycle
    async def start(self) -> None:
        await asyncio.to_thread(self.replay_units)
        self.recover()
        self._tasks = [asyncio.create_task(self._keep_client(), name="sweep-client"),
                       asyncio.create_task(self._loop(), name="sweep-dispatcher")]

    def replay_units(self) -> None:
        """After a restart: a ``unit`` event for every unit the atlas has committed and the events lack.

        A worker commits a unit to the atlas before the service records its event; a service killed
        between the two (kill -9, a power cut) leaves units without events (the atlas is the truth: the
        counters are read from it). The replayed events carry ``"replayed": true``."""
        from sweep.plan import DONE, FAILED, make_plan

        rows = self.db.query("SELECT id, spec_json, store, units_done, units_failed, points_done, points_failed "
                             "FROM campaigns WHERE state IN ('running', 'cancelling')")
        for row in rows:
            store = Path(row["store"])
            if not (store / "zarr.json").exists():
                continue
            try:
                plan = make_plan(parse_spec(json.loads(row["spec_json"])))
                states = st_store.scan(plan, store).states
            except Exception as exc:  # an interrupted template: nothing was committed
                log.warning("campaign %s: could not scan its atlas for units without events: %s", row["id"], exc)
                continue
            seen = {r["unit"] for r in self.db.query(
                "SELECT json_extract(data, '$.unit') AS unit FROM events WHERE campaign_id = ? AND type = 'unit'",
                (row["id"],))}
            final = atlas_counts(plan, states)
            missing = [u for u in plan.units() if states[u.index] in (DONE, FAILED) and u.name not in seen]
            counts = {k: row[k] for k in ("units_done", "units_failed", "points_done", "points_failed")}
            for i, unit in enumerate(missing):
                failed = bool(states[unit.index] == FAILED)
                points = plan.points(unit)
                counts["units_done"] += 1
                counts["points_done"] += points
                if failed:
                    counts["units_failed"] += 1
                    counts["points_failed"] += points
                if i == len(missing) - 1:
                    counts = {k: final[k] for k in counts}  # the atlas is the truth
                self.db.update(row["id"], ("unit", {"unit": unit.name, "points": points, "failed": failed,
                                                    "replayed": True, **counts,
                                                    "units_total": final["units_total"],
                                                    "points_total": final["points_total"]}), **counts)
            if missing:
                log.info("campaign %s: replayed %d unit event(s) committed before the restart", row["id"],
                         len(missing))

    def recover(self) -> None:
        """After a restart: runs that were in progress go back to the queue (their atlases keep what they did)."""
        for row in self.db.query("SELECT id, state, cancel_requested FROM campaigns WHERE state IN "
                                 "('running', 'cancelling')"):
            if row["state"] == "cancelling" or row["cancel_requested"]:
                self._set_state(row["id"], "cancelled", {"reason": "cancel requested before the service restarted"},
                                cancel_requested=0)
            else:
                self._set_state(row["id"], "queued", {"reason": "the service restarted; resuming from the atlas"})

    async def stop(self) -> None:
        self.closing = True
        for run in self.runs.values():
            run.reason = "the service stopped"
            run.abort.set()
        if self.runs:
            await asyncio.wait([r.task for r in self.runs.values()], timeout=20)
        self.tick()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(BaseException):
                await task
        await self._drop_client()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self.cluster.close, 10)
            self.cluster = None

    # ---------------------------------------------------------------- the dask client
    async def _connect(self) -> None:
        from distributed import Client

        if self.config.scheduler is None:
            from sweep.service.cluster import EmbeddedCluster

            if self.cluster is not None and not self.cluster.alive():
                log.warning("the embedded dask cluster died (logs in %s); starting a new one",
                            self.cluster.directory)
                await asyncio.to_thread(self.cluster.close, 5)
                self.cluster = None
            if self.cluster is None:
                self.cluster = EmbeddedCluster(self.config.state_dir / "cluster", self.config.workers,
                                               worker_nice=self.config.worker_nice)
                await self.cluster.start()
        address = self.config.scheduler or self.cluster.scheduler_address
        self.health["address"] = address
        security = self.cluster.security if self.cluster is not None else None  # the embedded one's TLS
        self.client = await asyncio.wait_for(Client(address, asynchronous=True, timeout=10, set_as_default=False,
                                                    security=security), 15)
        if self.cluster is not None:  # our own workers: they come up with the scheduler
            await self.client.wait_for_workers(self.cluster.n_workers, timeout=60)
        await self._heartbeat()

    async def _heartbeat(self) -> None:
        info = await asyncio.wait_for(self.client.scheduler.identity(n_workers=-1), 5)
        workers = info.get("workers", {})
        self.health.update(connected=True, workers=len(workers),
                           threads=sum(w.get("nthreads", 0) for w in workers.values()), lost_since=None)

    async def _drop_client(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(client.close(timeout=5), 10)

    async def _lost(self, why: str) -> None:
        log.warning("lost the dask scheduler at %s: %s; running campaigns go back to the queue",
                    self.health["address"], why)
        self.health.update(connected=False, lost_since=self.health["lost_since"] or time.time(), last_error=why)
        for run in self.runs.values():
            run.reason = f"the dask scheduler was lost ({why})"
            run.abort.set()
        await self._drop_client()
        self.wake()

    async def _keep_client(self) -> None:
        backoff, last_beat = 0.5, 0.0
        while not self.closing:
            if self.client is None:
                try:
                    await self._connect()
                except Exception as exc:
                    await self._drop_client()
                    self.health.update(connected=False, last_error=f"{type(exc).__name__}: {exc}"[:300],
                                       lost_since=self.health["lost_since"] or time.time())
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, 10.0)
                    continue
                if self.health["reconnects"] or self.health["last_error"]:
                    log.info("connected to the dask scheduler at %s", self.health["address"])
                self.health["reconnects"] += 1
                backoff, last_beat = 0.5, time.monotonic()
                self.wake()
            if self.client.status != "running":
                await self._lost(f"client status {self.client.status}")
                continue
            if time.monotonic() - last_beat > self.config.heartbeat:
                last_beat = time.monotonic()
                try:
                    await self._heartbeat()
                except Exception as exc:
                    await self._lost(f"no heartbeat: {type(exc).__name__}: {exc}"[:300])
                    continue
            await asyncio.sleep(0.25)

    @property
    def connected(self) -> bool:
        return self.client is not None and self.client.status == "running" and bool(self.health["connected"])

    # ---------------------------------------------------------------- the loop
    async def _loop(self) -> None:
        while not self.closing:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), 1.0)
            self._wake.clear()
            try:
                self.tick()
            except Exception:
                log.exception("dispatcher tick failed")

    def tick(self) -> None:
        for cid, run in list(self.runs.items()):
            if run.task.done():
                self._settle(cid, run)  # a settle that fails (the database, for a moment) is tried again
                del self.runs[cid]
        for row in self.db.query("SELECT id, state FROM campaigns WHERE cancel_requested = 1 "
                                 "AND state IN ('queued', 'running')"):
            if row["state"] == "queued":
                self._set_state(row["id"], "cancelled", {"reason": "cancelled while queued"}, cancel_requested=0)
            elif row["id"] in self.runs:
                self._set_state(row["id"], "cancelling", {"reason": "cancel requested; the units in flight finish",
                                                          "timeout": self.config.cancel_timeout})
                self.runs[row["id"]].stop.set()
        for row in self.db.query("SELECT id, state, retry_failed FROM campaigns WHERE resubmit_requested = 1"):
            if row["state"] in TERMINAL:
                self._set_state(row["id"], "queued",
                                {"reason": "resubmitted", "retry_failed": bool(row["retry_failed"])},
                                resubmit_requested=0, finished=None, message=None, cancel_requested=0)
            else:
                self.db.update(row["id"], resubmit_requested=0)
        if not self.closing and self.connected:
            self._start_queued()

    def _settle(self, cid: str, run: Run) -> None:
        row = self.db.campaign(cid)
        if row is None:
            return
        cancelling = row["state"] == "cancelling" or bool(row["cancel_requested"])
        if run.task.cancelled():
            outcome, error = RunOutcome("lost", "the run was interrupted"), None
        else:
            error = run.task.exception()
            outcome = None if error is not None else run.task.result()
        if error is not None:
            why = f"{type(error).__name__}: {error}"[:500]
            # users see no server paths, pids or host names (the log has them)
            public = public_message(f"{type(error).__name__}: {error}", self.config.atlas_dir,
                                    self.config.state_dir)[:500]
            counts = None
            with contextlib.suppress(Exception):
                counts = read_counts(parse_spec(json.loads(row["spec_json"])), Path(row["store"]))
            if counts is not None and counts["units_done"] == counts["units_total"] and not cancelling:
                # every unit is committed: the error came after the work (closing the store, say); the
                # campaign did what it was for
                log.warning("campaign %s: every unit is committed; an error after them is not a failure: %s",
                            cid, why)
                self.transient.pop(cid, None)
                self._set_state(cid, "succeeded", {"units_computed": 0, "note": public}, cancel_requested=0, **counts)
            elif st_store.is_transient(error) and self.transient.get(cid, 0) < self.TRANSIENT_RETRIES:
                tries = self.transient[cid] = self.transient.get(cid, 0) + 1
                delay = min(2.0 ** tries, 60.0)
                self.not_before[cid] = time.monotonic() + delay
                log.warning("campaign %s: transient error (%s); queued again, retry %d of %d in %.0f s", cid, why,
                            tries, self.TRANSIENT_RETRIES, delay)
                self._set_state(cid, "queued", {"reason": f"transient error, retried in {delay:.0f} s: {public}"})
            else:
                log.error("campaign %s: run failed: %s", cid, why)
                self.transient.pop(cid, None)
                self._set_state(cid, "failed", {"reason": public}, message=public, cancel_requested=0)
        elif outcome.kind == "complete":
            self.transient.pop(cid, None)
            self._set_state(cid, "succeeded", {"units_computed": outcome.units_computed}, cancel_requested=0)
        elif outcome.kind == "stopped" or cancelling:
            self._set_state(cid, "cancelled", {"reason": "cancelled", "units_left": outcome.units_left},
                            cancel_requested=0)
        else:
            self._set_state(cid, "queued", {"reason": run.reason or outcome.message, "units_left": outcome.units_left})

    def _start_queued(self) -> None:
        running = self.db.query("SELECT owner, spec_hash FROM campaigns WHERE state IN ('running', 'cancelling')")
        free = self.config.max_running - len(running)
        if free <= 0:
            return
        busy = {r["spec_hash"] for r in running} | set(self.tracing)
        queued = [r for r in self.db.query("SELECT id, owner, priority, number, spec_hash FROM campaigns "
                                           "WHERE state = 'queued' AND cancel_requested = 0")
                  if r["spec_hash"] not in busy and self.not_before.get(r["id"], 0) <= time.monotonic()]
        for row in fair_order(queued, Counter(r["owner"] for r in running), self.config.user_max_running):
            if free <= 0:
                break
            if row["spec_hash"] in busy:
                continue
            busy.add(row["spec_hash"])
            free -= 1
            self._launch(row["id"])

    def _launch(self, cid: str) -> None:
        row = self.db.campaign(cid)
        now = time.time()
        self._set_state(cid, "running", {"run": row["runs"] + 1}, runs=row["runs"] + 1, started=now, run_started=now,
                        run_points=0, message=None)
        task = asyncio.create_task(self._run(cid, row, now), name=f"sweep-run-{cid}")
        run = Run(task)
        self.runs[cid] = run
        task.add_done_callback(lambda _: self.wake())

    async def _run(self, cid: str, row: dict[str, Any], run_started: float) -> RunOutcome:
        spec = parse_spec(json.loads(row["spec_json"]))
        run = self.runs[cid]
        run_points = 0

        def on_prepared(counts: dict[str, int]) -> None:
            self.db.update(cid, ("progress", counts), **counts)
            self.notify()

        async def on_unit(res, counts: dict[str, int]) -> None:
            nonlocal run_points
            run_points += res.points
            # the rate of this run as GET /campaigns/{id} reports it (its points / seconds since it started),
            # so that a client following the events shows the service's rate, not one from event timestamps
            elapsed = time.time() - run_started
            data = {"unit": res.unit.name, "points": res.points, "failed": res.failed, "run_points": run_points,
                    "points_per_second": run_points / elapsed if elapsed > 0 else None, **counts}
            if res.error:
                data["error"] = res.error[:300]
            if res.mirror_of:  # its values are its mirror's: committed by that unit's task, or copied (with_mirrors)
                data["mirror_of"] = res.mirror_of
            # the durable commit (an fsync) in a thread: the event loop keeps answering meanwhile; the
            # driver awaits it, so the unit events keep their order
            await asyncio.to_thread(st_store.retry_transient, self.db.update, cid, ("unit", data),
                                    run_points=run_points, **counts)
            self.notify()

        await asyncio.sleep(0)  # let _launch register the run
        return await drive(spec, Path(row["store"]), self.client, stop=run.stop, abort=run.abort,
                           cancel_timeout=self.config.cancel_timeout, retry_failed=bool(row["retry_failed"]),
                           on_prepared=on_prepared, on_unit=on_unit)
