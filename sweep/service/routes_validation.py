"""Validation over HTTP: ``POST /v1/campaigns/{id}/validation`` runs a stratified sample of a finished campaign's
atlas in the full Klein–Gordon chain on the service's own engine, ``GET`` returns its state and table.

The validation is that of ``sweep validate`` (docs/validation.md): the sample of :func:`sweep.validation.
sample_points`, one :class:`sweep.plan.ValidationUnit` per (sample point, eps), the task
:func:`sweep.runner.run_validation_unit` submitted to the service's asynchronous dask client (the one its
campaigns run on) through :func:`sweep.runner.adrive_group` under the store lock, with the deterministic unit keys
and a commit per unit (its ``chain_verdict`` chunk, written last), into the atlas's ``validation`` group (the
job's lifecycle is :func:`sweep.service.jobs.atlas_job`'s). A validation interrupted by a restart or a lost
scheduler is continued by the next request with the same options (the committed units are kept). While it
runs, the dispatcher starts no campaign of the same spec (they would write the same store), and the campaign's
event log gets ``validation`` events (``state`` = ``validating``, one per unit with its chain verdict, then
``validated`` or ``failed`` with the counts).

The group belongs to the atlas, which the service shares between the campaigns of one spec: every campaign of
that spec sees the same validation, and a request with other options is refused (409) unless it asks to
``replace`` it, as ``sweep validate --replace`` does.
"""

import asyncio
import contextlib
import logging
import math
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI
from pydantic import BaseModel, ConfigDict, Field

from sweep.service.jobs import atlas_job

__all__ = ["install", "ValidationRequest", "ValidationState", "validate_atlas", "validation_json", "LIMITS"]

log = logging.getLogger("sweep.service")
# the service's bounds on one validation (the CLI has none): units = size x len(eps), each two chains to T
LIMITS = {"size": 1000, "eps": 4, "T": 1000.0, "series": 2001}


class ValidationRequest(BaseModel):
    """The options of ``sweep validate`` (docs/validation.md), bounded by the service."""

    model_config = ConfigDict(extra="forbid")
    size: int = Field(40, ge=1, le=LIMITS["size"], description="sample points, shared equally by the (branch, "
                                                                "verdict) strata")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the sample (numpy.random.default_rng)")
    eps: list[float] = Field([0.02], min_length=1, max_length=LIMITS["eps"],
                             description="epsilon values of the chain, each in (0, 0.5], distinct")
    T: float = Field(100.0, gt=0, le=LIMITS["T"], description="slow time T = eps^2 t / 2 each run lasts at most")
    amplitude: float = Field(1e-3, gt=0, le=0.01, description="the perturbation along the leading eigenmode, "
                                                              "relative to ||psi||")
    series: int = Field(201, ge=11, le=LIMITS["series"], description="output times per run")
    replace: bool = Field(False, description="replace a validation of the atlas made with other options")


class ValidationState(BaseModel):
    """The state of an atlas's validation and, once it is not being written, its table."""

    model_config = ConfigDict(extra="allow")
    campaign_id: str
    state: Literal["none", "validating", "validated", "failed"]
    validated: bool = Field(description="the atlas has a validation group (complete or not)")
    table: dict[str, Any] | None = Field(None, description="GET only: the group as columns (`samples`: per sample "
                                                           "point; `units`: per (sample, eps), lists over eps), "
                                                           "its `options`, and the confusion matrix as `rows`")


def _num(x: Any) -> Any:
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def validation_json(table) -> dict[str, Any]:
    """The ``validation`` group as JSON columns (NaN as null; the perturbation series are left in the store)."""
    import json

    from sweep import validation as val

    def col(name):
        v = np.asarray(table[name].values)
        return [[_num(x) for x in row] for row in v.tolist()] if v.ndim == 2 else [_num(x) for x in v.tolist()]

    samples = [n for n in table.data_vars if table[n].dims == ("sample",)]
    units = [n for n in table.data_vars if table[n].dims == ("sample", "eps")]
    return {"options": json.loads(table.attrs.get("options", "{}")), "options_hash": table.attrs.get("options_hash"),
            "eps": [float(e) for e in table["eps"].values], "samples": {n: col(n) for n in ["sample", *samples]},
            "units": {n: col(n) for n in units}, "rows": val.confusion_rows(table),
            "codes": {"chain_verdict": {v: k for k, v in val.CHAIN_NAMES.items()},
                      "reduced_verdict": {v: k for k, v in val.REDUCED_NAMES.items()}}}


async def validate_atlas(store: Path, client, checked: dict[str, Any], *, replace: bool = False,
                         on_unit=None) -> dict[str, Any]:
    """Run every pending unit of the atlas's validation of ``checked`` options on the asynchronous ``client``."""
    from sweep import store as st_store
    from sweep import validation as val
    from sweep.plan import validation_key
    from sweep.runner import (
        adrive_group,
        run_validation_unit,
        validation_pending,
        validation_setup,
        validation_template_needed,
    )
    from sweep.storage import location

    ds, options, existing = await asyncio.to_thread(validation_setup, store, checked, replace=replace)
    ohash = val.options_hash(options)
    lock = st_store.StoreLock(store)
    await asyncio.to_thread(lock.acquire)
    try:
        await asyncio.to_thread(st_store.remove_partials, store)
        if validation_template_needed(existing, ohash):
            await asyncio.to_thread(lambda: st_store.create_validation(store, val.template(ds, options)))
        units, pending, _shape = await asyncio.to_thread(validation_pending, store)

        async def on_result(unit, value, exc) -> None:
            if exc is not None:
                log.warning("validation of %s: unit %s failed: %s", store.name[:12], unit.name, exc)
                if not isinstance(exc, st_store.StaleRunError):
                    await asyncio.to_thread(st_store.write_validation_unit, store, unit,
                                            val.failed_arrays(options["series"]), lock.run_id)
            if on_unit is not None:
                await on_unit(unit, value, exc)

        counts = await adrive_group(client, location(store).for_workers(), lock.run_id, run_validation_unit,
                                    pending, options, lambda u: validation_key(ohash, u), on_result)
        return {"units": len(units), "already": len(units) - len(pending), "run": counts["done"],
                "failed": counts["failed"], "cancelled": counts["cancelled"], "options_hash": ohash}
    finally:
        await asyncio.to_thread(lock.release)


def install(app: FastAPI, prefix: str, *, user_dep, visible, db, dispatcher, problem,
            responses=lambda *codes: {}) -> None:
    """Mount ``POST`` and ``GET {prefix}/campaigns/{id}/validation``."""
    from sweep.service.db import TERMINAL

    jobs: dict[str, asyncio.Task] = {}  # spec hash -> the validation of its atlas
    last: dict[str, dict[str, Any]] = {}  # spec hash -> how the last validation ended (while the service runs)

    def status_of(row: dict[str, Any]) -> dict[str, Any]:
        h = row["spec_hash"]
        validated = (Path(row["store"]) / "validation" / "zarr.json").exists()
        if h in jobs and not jobs[h].done():
            state = "validating"
        elif h in last and last[h].get("state") == "failed":
            state = "failed"
        else:
            state = "validated" if validated else "none"
        return {"campaign_id": row["id"], "state": state, "validated": validated,
                **{k: v for k, v in last.get(h, {}).items() if k != "state"}}

    async def run(cid: str, row: dict[str, Any], checked: dict[str, Any], replace: bool) -> None:
        store = Path(row["store"])

        async def run_once(client, event) -> dict[str, Any]:
            async def on_unit(unit, value, exc) -> None:
                data = {"state": "validating", "unit": unit.name, "branch": unit.branch, "omega": unit.omega,
                        "c1": unit.c1, "eps": unit.eps}
                data.update({"chain_verdict": value["chain_verdict"]} if exc is None else {"failed": True})
                await event(data)

            return await validate_atlas(store, client, checked, replace=replace, on_unit=on_unit)

        def summarize(out: dict[str, Any]) -> dict[str, Any]:
            result = {"state": "validated" if not out["cancelled"] else "failed", **out}
            if out["failed"] + out["cancelled"]:
                result["message"] = (f"{out['failed']} unit(s) failed (committed as failed: POST again with the same "
                                     f"options does not rerun them), {out['cancelled']} cancelled (POST again)")
            return result

        await atlas_job("validation", run_once, summarize, cid=cid, spec_hash=row["spec_hash"], db=db,
                        dispatcher=dispatcher, active="validating", units="unit", last=last)

    @app.post(f"{prefix}/campaigns/{{cid}}/validation", status_code=202, tags=["validation"],
              response_model=ValidationState,
              summary="run a stratified sample of a finished campaign's atlas in the Klein-Gordon chain (as "
                      "`sweep validate` does, on the service's workers)",
              responses=responses(404, 409, 503))
    async def start(cid: str, user: user_dep, body: ValidationRequest | None = None) -> dict[str, Any]:
        from sweep import validation as val
        from sweep.errors import InputError
        from sweep.runner import validation_setup

        row = visible(cid, user)
        body = body or ValidationRequest()
        h = row["spec_hash"]
        if h in jobs and not jobs[h].done():
            return status_of(row)
        try:
            checked = val.check_options(size=body.size, seed=body.seed, eps=body.eps, T=body.T,
                                        amplitude=body.amplitude, series=body.series)
        except InputError as exc:
            raise problem(422, "Invalid validation options", str(exc), kind="options-invalid") from None
        if row["state"] not in TERMINAL or row["resubmit_requested"]:
            raise problem(409, "Conflict", f"campaign {cid} is {row['state']}; its atlas can be validated once it has "
                          f"finished", kind="not-finished")
        other = db().one("SELECT id FROM campaigns WHERE spec_hash = ? AND state IN ('running', 'cancelling')", (h,))
        if other is not None or h in dispatcher().tracing:
            raise problem(409, "Conflict", "the atlas is being computed or traced now; validate it when that has "
                          "finished", kind="atlas-busy")
        store = Path(row["store"])
        if not (store / "zarr.json").exists():
            raise problem(409, "No atlas yet", f"campaign {cid} has no atlas", kind="no-atlas")
        try:  # the atlas has a verdict and points, and no validation of other options (unless replaced)
            await asyncio.to_thread(validation_setup, os.fspath(store), checked, replace=body.replace)
        except InputError as exc:
            from sweep.service.guard import public_message

            cfg = dispatcher().config
            raise problem(409, "Cannot validate", public_message(str(exc), cfg.atlas_dir, cfg.state_dir)[:300],
                          kind="cannot-validate") from None
        if not dispatcher().connected:
            raise problem(503, "No scheduler", "the dask scheduler is not connected; try again later",
                          kind="no-scheduler", headers={"Retry-After": "10"})
        dispatcher().tracing.add(h)
        last.pop(h, None)
        jobs[h] = asyncio.create_task(run(cid, row, checked, body.replace), name=f"sweep-validation-{cid}")
        log.info("campaign %s: validation requested by %s (%d points x %d eps)", cid, user.name, checked["size"],
                 len(checked["eps"]))
        return status_of(row)

    @app.get(f"{prefix}/campaigns/{{cid}}/validation", tags=["validation"], response_model=ValidationState,
             summary="the validation of a campaign's atlas: its state and the `validation` table as columns",
             responses=responses(404))
    async def get(cid: str, user: user_dep) -> dict[str, Any]:
        from sweep import store as st_store

        row = visible(cid, user)
        out = status_of(row)
        table = None
        if out["validated"] and out["state"] != "validating":  # while validating, the group is being written
            with contextlib.suppress(Exception):
                table = await asyncio.to_thread(st_store.open_validation, os.fspath(row["store"]))
        out["table"] = None if table is None else validation_json(table)
        return out
