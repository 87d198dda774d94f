"""Jobs on a finished campaign's atlas (tracing its boundaries, validating it in the chain): one lifecycle for both.

A job of :mod:`sweep.service.routes_boundaries` or :mod:`sweep.service.routes_validation` runs as a task of
the service's loop, on the asynchronous dask client its campaigns use, while the dispatcher holds the atlas
(``Dispatcher.tracing``: no campaign of the spec starts meanwhile). :func:`atlas_job` is what they share:
the campaign's events of the job's kind (``{"state": ACTIVE}`` first, then what the job reports as it goes,
then its result), waiting for a lost scheduler and running the job again while some of its units were
cancelled by the loss (up to :data:`RETRIES` times; committed units are kept), the failure message made
public without server paths (:func:`sweep.service.guard.public_message`), and the atlas released at the end
whatever happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from typing import Any

__all__ = ["atlas_job", "RETRIES"]

log = logging.getLogger("sweep.service")
RETRIES = 5  # a job started again after the scheduler was lost under it (its committed units are kept)


async def atlas_job(kind: str, run_once: Callable[[Any, Callable[[dict[str, Any]], Awaitable[None]]], Awaitable[dict]],
                    summarize: Callable[[dict[str, Any]], dict[str, Any]], *, cid: str, spec_hash: str, db: Callable,
                    dispatcher: Callable, active: str, units: str, last: dict[str, dict[str, Any]]) -> None:
    """Run a job of ``kind`` on the atlas of campaign ``cid`` to its end; its result goes into ``last`` (by spec
    hash), then into the campaign's events.

    Parameters
    ----------
    kind : str
        The type of the campaign's events of the job and its name in the log (``boundaries``, ``validation``).
    run_once : callable
        ``await run_once(client, event)``: one pass over the job's pending units on the dask ``client``,
        returning counts with ``cancelled`` (units whose futures were cancelled: the scheduler was lost);
        ``await event(data)`` appends a ``kind`` event to the campaign (if it still exists).
    summarize : callable
        The job's result (``state``, counts, ``message``) from the counts of its last pass.
    cid, spec_hash : str
        The campaign and its spec (the atlas the dispatcher holds, released here at the end).
    db, dispatcher : callable
        The service's database and dispatcher.
    active : str
        The job's state while it runs (``tracing``, ``validating``); ``units``: what its units are, for the log.
    last : dict
        Spec hash -> how the last job of this kind ended (what the route's ``GET`` reports).
    """
    d = dispatcher()

    def append(data: dict[str, Any]) -> None:
        if db().campaign(cid) is not None:
            db().update(cid, (kind, data))
            d.notify()

    async def event(data: dict[str, Any]) -> None:
        await asyncio.to_thread(append, data)

    try:
        await event({"state": active})
        for attempt in range(RETRIES + 1):
            while not d.connected:  # a lost scheduler: wait for the dispatcher's reconnection
                if d.closing:
                    raise RuntimeError(f"the service stopped while {active}")
                await asyncio.sleep(1.0)
            out = await run_once(d.client, event)
            if not out["cancelled"]:
                break
            log.warning("%s of campaign %s: %d %s(s) cancelled (the scheduler was lost); running again (%d of %d)",
                        kind, cid, out["cancelled"], units, attempt + 1, RETRIES)
        result = summarize(out)
    except Exception as exc:
        from sweep.service.guard import public_message

        log.error("%s of campaign %s failed: %s: %s", kind, cid, type(exc).__name__, exc)
        cfg = d.config
        result = {"state": "failed", "message": public_message(f"{type(exc).__name__}: {exc}", cfg.atlas_dir,
                                                                cfg.state_dir)[:300]}
    finally:
        d.tracing.discard(spec_hash)
        d.wake()
    last[spec_hash] = result
    with contextlib.suppress(Exception):
        await event(result)
