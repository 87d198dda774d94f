"""Traced boundaries over HTTP: ``POST /v1/campaigns/{id}/boundaries`` traces a finished campaign's atlas on the
service's own engine, ``GET`` returns the curves.

The tracing is that of ``sweep boundaries`` (docs/boundaries.md): one :class:`sweep.plan.PanelUnit` per
complete (branch, Gamma, h) panel, the task :func:`sweep.runner.run_boundary_unit` submitted to the service's
asynchronous dask client (the one its campaigns run on) through :func:`sweep.runner.adrive_group` under the
store lock, with the deterministic panel keys and per-panel commits, then :func:`sweep.boundaries.combine` into
the ``boundaries`` group; the job's lifecycle is :func:`sweep.service.jobs.atlas_job`'s. A panel
already traced with the same options is not traced again (a tracing interrupted by a restart resumes; one
whose panels were cancelled because the scheduler was lost is started again once it is back).
While it runs, the dispatcher starts no campaign of the same spec (they would write the same store), and
the campaign's event log gets ``boundaries`` events (``state`` = ``tracing``, then ``traced`` or
``failed``, with the counts), so the dashboard redraws when the curves are there.

:func:`panel_curves` turns one panel of a ``boundaries`` table into what is drawn, as ``sweep plot``
draws it (:func:`sweep.plots.draw_boundaries`): each curve cut into runs of one type (a closed curve
repeats its first point), and the codim-2 points (circles where the type changes, squares on the band edge).
"""


import asyncio
import contextlib
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI

from sweep.service.jobs import atlas_job

__all__ = ["install", "panel_curves", "boundaries_json", "trace_atlas"]

log = logging.getLogger("sweep.service")


def _r(x: float) -> float | None:
    """A number to 7 significant digits (the dashboard's display precision), None if not finite."""
    x = float(x)
    return float(f"{x:.7g}") if math.isfinite(x) else None


def panel_curves(bnd, *, branch: int, gamma: float, h: float) -> dict[str, Any]:
    """The drawn runs and codim-2 markers of one panel of a ``boundaries`` table (points as [omega, c1])."""
    from workers import boundaries as wb

    kinds = {v: k for k, v in wb.KINDS.items()}
    types = {v: k for k, v in wb.TYPES.items()}
    lines: list[dict[str, Any]] = []
    markers: list[dict[str, Any]] = []
    if bnd is None or bnd.sizes.get("point", 0) == 0:
        return {"lines": lines, "markers": markers}
    m = ((bnd.branch.values == branch) & np.isclose(bnd.gamma.values, gamma, atol=1e-12)
         & np.isclose(bnd.h.values, h, atol=1e-12))
    idx = np.flatnonzero(m)
    xs, ys = bnd.omega.values, bnd.c1.values
    curve, typ, flag, closed = bnd.curve_index.values, bnd.type.values, bnd.flag.values, bnd.closed.values
    for k in np.unique(curve[idx]):
        pts = idx[curve[idx] == k]
        kind = kinds[int(bnd.kind.values[pts[0]])]
        if closed[k]:
            pts = np.append(pts, pts[0])
        start = 0
        for i in range(1, len(pts) + 1):
            if i == len(pts) or typ[pts[i]] != typ[pts[start]]:
                run = pts[start:min(i + 1, len(pts))]
                lines.append({"curve": int(k), "kind": kind, "type": types[int(typ[pts[start]])],
                              "points": [[_r(xs[a]), _r(ys[a])] for a in run]})
                start = i
    for name, marker in (("type_change", "circle"), ("band_edge", "square")):
        sel = idx[flag[idx] == wb.FLAGS[name]]
        if sel.size:
            markers.append({"flag": name, "marker": marker, "points": [[_r(xs[a]), _r(ys[a])] for a in sel]})
    return {"lines": lines, "markers": markers}


def boundaries_json(bnd) -> dict[str, Any]:
    """The whole ``boundaries`` table as columns (NaN as null), with its options."""
    def col(name):
        v = bnd[name].values
        if v.dtype.kind == "f":
            return [None if not math.isfinite(x) else float(x) for x in v.tolist()]
        return v.tolist()

    from sweep.boundaries import CURVE_VARIABLES, POINT_VARIABLES

    return {"options": json.loads(bnd.attrs.get("options", "{}")), "method": bnd.attrs.get("method"),
            "points": {k: col(k) for k in POINT_VARIABLES}, "curves": {k: col(k) for k in CURVE_VARIABLES},
            "codes": {k: dict(zip(bnd[k].attrs["flag_meanings"].split(), bnd[k].attrs["flag_values"]))
                      for k in ("kind", "type", "flag") if "flag_meanings" in bnd[k].attrs}}


async def trace_atlas(store: Path, client, *, finite_size: bool = False, refine: int = 1,
                      on_panel=None) -> dict[str, Any]:
    """Trace every complete, untraced panel of the atlas at ``store`` on the asynchronous dask ``client``."""
    from sweep import boundaries as bnd
    from sweep import store as st_store
    from sweep.plan import make_plan, panel_key, panel_units, traceable_panels
    from sweep.runner import adrive_group, run_boundary_unit
    from sweep.storage import location

    options = bnd.options_doc(finite_size=finite_size, refine=refine)
    ohash = bnd.options_hash(options)
    plan = make_plan(await asyncio.to_thread(st_store.read_spec, store))
    loc = location(store)
    lock = st_store.StoreLock(store)
    await asyncio.to_thread(lock.acquire)
    try:
        panels = panel_units(plan)
        states = (await asyncio.to_thread(st_store.scan, plan, store)).states
        ready = traceable_panels(plan, states)
        done = await asyncio.to_thread(st_store.boundary_panels_done, store, ohash)
        pending = [p for p in ready if p.name not in done]
        out = {"panels": len(panels), "ready": len(ready), "already": len(ready) - len(pending), "traced": 0,
               "failed": 0, "cancelled": 0}
        async def on_result(panel, summary, exc) -> None:
            if exc is not None:  # the panel stays untraced
                log.warning("boundaries of %s: panel %s failed: %s", store.name[:12], panel.name, exc)
            if on_panel is not None:
                await on_panel(panel, summary, exc)

        counts = await adrive_group(client, loc.for_workers(), lock.run_id, run_boundary_unit, pending, options,
                                    lambda p: panel_key(plan, p, ohash), on_result)
        out.update(traced=counts["done"], failed=counts["failed"], cancelled=counts["cancelled"])

        def combine() -> dict[str, int]:
            traced = st_store.boundary_panels_done(store, ohash)
            tables = [st_store.read_boundary_panel(store, p.name) for p in panels if p.name in traced]
            if not tables:
                return {"curves": 0, "points": 0}
            table = bnd.combine(tables, {"sweep_spec_hash": plan.hash, "options": json.dumps(options),
                                         "options_hash": ohash})
            st_store.write_boundaries(store, table)
            return {"curves": int(table.sizes["curve"]), "points": int(table.sizes["point"])}

        out.update(await asyncio.to_thread(combine))
        return out
    finally:
        await asyncio.to_thread(lock.release)


def install(app: FastAPI, prefix: str, *, user_dep, visible, db, dispatcher, problem,
            responses=lambda *codes: {}) -> None:
    """Mount ``POST`` and ``GET {prefix}/campaigns/{id}/boundaries``."""
    from sweep.service.db import TERMINAL

    jobs: dict[str, asyncio.Task] = {}  # spec hash -> the tracing of its atlas
    last: dict[str, dict[str, Any]] = {}  # spec hash -> how the last tracing ended (while the service runs)

    def status_of(row: dict[str, Any]) -> dict[str, Any]:
        h = row["spec_hash"]
        store = Path(row["store"])
        traced = (store / "boundaries" / "zarr.json").exists()
        if h in jobs and not jobs[h].done():
            state = "tracing"
        elif h in last and last[h].get("state") == "failed":
            state = "failed"
        else:
            state = "traced" if traced else "none"
        return {"campaign_id": row["id"], "state": state, "traced": traced, **{k: v for k, v in last.get(h, {}).items()
                                                                             if k != "state"}}

    async def run(cid: str, row: dict[str, Any]) -> None:
        store = Path(row["store"])

        async def run_once(client, event) -> dict[str, Any]:
            async def on_panel(panel, summary, exc) -> None:
                data = {"state": "tracing", "panel": panel.name, "branch": panel.branch, "gamma": panel.gamma,
                        "h": panel.h}
                data.update({"curves": summary["curves"], "points": summary["points"]} if exc is None else
                            {"failed": True})
                await event(data)

            return await trace_atlas(store, client, on_panel=on_panel)

        def summarize(out: dict[str, Any]) -> dict[str, Any]:
            result = {"state": "traced" if not (out["failed"] or out["cancelled"]) else "failed", **out}
            if out["failed"] or out["cancelled"]:
                result["message"] = (f"{out['failed'] + out['cancelled']} panel(s) failed; they stay untraced "
                                     f"(trace again)")
            return result

        await atlas_job("boundaries", run_once, summarize, cid=cid, spec_hash=row["spec_hash"], db=db,
                        dispatcher=dispatcher, active="tracing", units="panel", last=last)

    @app.post(f"{prefix}/campaigns/{{cid}}/boundaries", status_code=202, tags=["boundaries"],
              summary="trace the stability and existence boundaries of a finished campaign's atlas (as "
                      "`sweep boundaries` does, on the service's workers)",
              responses=responses(404, 409, 503))
    async def start(cid: str, user: user_dep) -> dict[str, Any]:
        row = visible(cid, user)
        h = row["spec_hash"]
        if h in jobs and not jobs[h].done():
            return status_of(row)
        if row["state"] not in TERMINAL or row["resubmit_requested"]:
            raise problem(409, "Conflict", f"campaign {cid} is {row['state']}; its atlas can be traced once it has "
                          f"finished", kind="not-finished")
        other = db().one("SELECT id FROM campaigns WHERE spec_hash = ? AND state IN ('running', 'cancelling')", (h,))
        if other is not None:
            raise problem(409, "Conflict", "a campaign is computing this atlas now; trace it when it has finished",
                          kind="atlas-busy")
        if not (Path(row["store"]) / "zarr.json").exists():
            raise problem(409, "No atlas yet", f"campaign {cid} has no atlas", kind="no-atlas")
        if not dispatcher().connected:
            raise problem(503, "No scheduler", "the dask scheduler is not connected; try again later",
                          kind="no-scheduler", headers={"Retry-After": "10"})
        dispatcher().tracing.add(h)
        last.pop(h, None)
        jobs[h] = asyncio.create_task(run(cid, row), name=f"sweep-boundaries-{cid}")
        log.info("campaign %s: boundaries requested by %s", cid, user.name)
        return status_of(row)

    @app.get(f"{prefix}/campaigns/{{cid}}/boundaries", tags=["boundaries"],
             summary="the traced boundaries of a campaign's atlas (the `boundaries` table as columns)",
             responses=responses(404))
    async def get(cid: str, user: user_dep) -> dict[str, Any]:
        from sweep import store as st_store

        row = visible(cid, user)
        out = status_of(row)
        table = None
        if out["traced"] and out["state"] != "tracing":  # while tracing, the group is being written
            with contextlib.suppress(Exception):
                table = await asyncio.to_thread(st_store.open_boundaries, os.fspath(row["store"]))
        out["table"] = None if table is None else boundaries_json(table)
        return out
