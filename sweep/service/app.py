"""The HTTP API of ``sweep serve`` (FastAPI, one uvicorn worker, the asynchronous dask client on its loop).

Every route is under ``/v1``; errors are RFC 9457 problem details (``application/problem+json``) and a
validation error names each field in ``errors``. Handlers never change a campaign's state: they record
a request in the database and wake the dispatcher (:mod:`sweep.service.dispatcher`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import hashlib
import json
import logging
import os
import platform
import re
import secrets
import shutil
import time
from collections import Counter, OrderedDict
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request, Response, Security
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.security import HTTPBearer
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from sweep.errors import SpecError
from sweep.service import models as m
from sweep.service.auth import AuthError, User, authenticate
from sweep.service.config import ServiceConfig
from sweep.service.db import ACTIVE, TERMINAL, Database
from sweep.service.dispatcher import Dispatcher, fair_order
from sweep.service.guard import one_line
from sweep.service.ratelimit import RateLimit
from sweep.service.streams import EventStreams
from sweep.service.summaries import BrokenProcessPool, SummaryProcess
from sweep.spec import CampaignSpec, canonical_json, estimate_size, loads_spec_text, parse_spec, spec_hash

__all__ = ["create_app", "ProblemError", "API_PREFIX"]

API_PREFIX = "/v1"
PROBLEM = "application/problem+json"
TOML_TYPES = ("application/toml", "text/toml", "text/x-toml")
log = logging.getLogger("sweep.service")
_bearer = HTTPBearer(auto_error=False, description="a token from `sweep serve token add USER`")


class ProblemError(Exception):
    """An error response as problem details."""

    def __init__(self, status: int, title: str, detail: str, *, kind: str | None = None,
                 headers: dict[str, str] | None = None, errors: list[dict[str, str]] | None = None, **extra: Any):
        super().__init__(detail)
        self.status, self.title, self.detail, self.headers = status, title, detail, headers or {}
        self.kind = kind or re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")
        self.errors, self.extra = errors, extra


def _problem(request: Request, status: int, title: str, detail: str | None, kind: str,
             errors: list[dict[str, str]] | None = None, headers: dict[str, str] | None = None,
             **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": f"https://sweep.invalid/problems/{kind}", "title": title, "status": status,
                            "detail": detail, "instance": request.url.path}
    if errors is not None:
        body["errors"] = errors
    body.update(extra)
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


# ---------------------------------------------------------------- spec validation with field names
def _loc_name(loc: tuple) -> str:
    out = ""
    for p in loc:
        if isinstance(p, str) and p.startswith("function-"):
            continue
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def spec_errors(data: Any, max_points: int | None = None) -> list[dict[str, str]]:
    """Every problem of a spec body, each naming its field (``grid.omega.num``, ``lattice.cells``, ...)."""
    if not isinstance(data, dict):
        return [{"field": "body", "message": f"must be a table of [lattice], [grid], [solver], [run] "
                                             f"(got {type(data).__name__})"}]
    try:
        CampaignSpec.model_validate(data, context={"max_points": max_points})
    except ValidationError as exc:
        out = []
        for err in exc.errors():
            field = _loc_name(err["loc"])
            msg = err["msg"].removeprefix("Value error, ")
            sub = re.match(r"`([^`]+)`:?\s*(.*)", msg)
            if sub:  # a validator naming the field itself: `num` inside an axis, or `run.c1_per_unit`
                name = sub.group(1)
                field = f"{field}.{name}" if field and not name.startswith(field) else name
                msg = sub.group(2) or msg
            out.append({"field": field or "body", "message": msg})
        return out
    return []


def _parse_body(body: bytes, content_type: str) -> Any:
    kind = content_type.split(";")[0].strip().lower()
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise ProblemError(422, "Invalid campaign spec", "the body is not UTF-8 text", kind="spec-invalid",
                           errors=[{"field": "body", "message": "is not UTF-8 text"}]) from None
    fmt = "toml" if kind in TOML_TYPES else "json" if kind in ("application/json", "") or kind.endswith("+json") \
        else None
    if fmt is not None:
        # one parser for the CLI and the service: duplicate keys, over-long integers and deep nesting are
        # refused with one line (never a 500)
        try:
            return loads_spec_text(text, fmt, "the body")
        except SpecError as exc:
            msg = str(exc).removeprefix("spec: the body ")
            raise ProblemError(422, "Invalid campaign spec", f"the body {msg}", kind="spec-invalid",
                               errors=[{"field": "body", "message": msg}]) from None
    raise ProblemError(415, "Unsupported media type",
                       f"send the spec as application/json or application/toml (got {kind!r})")


# ---------------------------------------------------------------- rows -> models
def _dt(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, UTC)


def campaign_model(row: dict[str, Any]) -> m.Campaign:
    total = row["points_total"]
    rate = eta = None
    if row["state"] in ("running", "cancelling") and row["run_points"] and row["run_started"]:
        elapsed = time.time() - row["run_started"]
        if elapsed > 0:
            rate = row["run_points"] / elapsed
            eta = max(total - row["points_done"], 0) / rate
    progress = m.Progress(units_total=row["units_total"], units_done=row["units_done"],
                          units_failed=row["units_failed"], points_total=total, points_done=row["points_done"],
                          points_failed=row["points_failed"],
                          fraction=row["points_done"] / total if total else 0.0, points_per_second=rate,
                          eta_seconds=eta)
    base = f"{API_PREFIX}/campaigns/{row['id']}"
    links = {"self": base, "events": f"{base}/events", "summary": f"{base}/summary", "atlas": f"{base}/atlas",
             "cancel": f"{base}/cancel", "resubmit": f"{base}/resubmit"}
    return m.Campaign(id=row["id"], owner=row["owner"], state=row["state"], priority=row["priority"],
                      spec_hash=row["spec_hash"], spec=json.loads(row["spec_json"]), created=_dt(row["created"]),
                      updated=_dt(row["updated"]), started=_dt(row["started"]), finished=_dt(row["finished"]),
                      cancel_requested=bool(row["cancel_requested"]),
                      resubmit_requested=bool(row["resubmit_requested"]), runs=row["runs"], message=row["message"],
                      progress=progress, seq=row["last_seq"], links=links)


AUTH_RECHECK_SECONDS = 1.0  # a long poll or an event stream checks its token again at least this often
CAMPAIGN_POLL = f"GET {API_PREFIX}/campaigns/{{id}}?wait="  # what a client refused a stream may poll instead
LIST_POLL = f"GET {API_PREFIX}/campaigns"  # what a client refused the list's stream may poll instead


class BoundedCache:
    """Serialized responses by key, each valid for one version, at most ``max_bytes`` in all (LRU).

    ``get(key, version)`` is a hit only for the version that was put; an entry larger than a quarter of
    the bound is not kept (it would push everything else out)."""

    def __init__(self, max_bytes: int):
        self.max_bytes, self.size = max_bytes, 0
        self._items: OrderedDict[Any, tuple[Any, bytes]] = OrderedDict()

    def get(self, key: Any, version: Any) -> bytes | None:
        hit = self._items.get(key)
        if hit is None or hit[0] != version:
            return None
        self._items.move_to_end(key)
        return hit[1]

    def put(self, key: Any, version: Any, body: bytes) -> None:
        old = self._items.pop(key, None)
        if old is not None:
            self.size -= len(old[1])
        if len(body) > self.max_bytes // 4:
            return
        self._items[key] = (version, body)
        self.size += len(body)
        while self.size > self.max_bytes:
            _, (_, dropped) = self._items.popitem(last=False)
            self.size -= len(dropped)

    def __len__(self) -> int:
        return len(self._items)


class _PollFastPath:
    """ASGI fast path for the polling hot spot, ``GET /v1/campaigns/{id}`` with no query (no long poll).

    It answers only the plain success case, from the same pieces as the route (the token check, the
    owner check, the cached serialization); anything else (no or bad token, not found, not yours, a
    query string) goes on to the FastAPI route, which answers it the same way it always does. It saves
    the framework's routing and dependency resolution, most of a request's cost at 100 concurrent polls.
    (An event stream over its user's cap is refused earlier, by the front door's protocol:
    ``app.state.stream_refusal``.)
    """

    def __init__(self, app, lookup):
        self.app, self.lookup = app, lookup

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "GET" and not scope.get("query_string"):
            path = scope["path"]
            prefix = f"{API_PREFIX}/campaigns/"
            if path.startswith(prefix) and "/" not in path[len(prefix):] and len(path) > len(prefix):
                auth = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"authorization"), None)
                try:
                    body = self.lookup(path[len(prefix):], auth)
                except Exception:  # the route answers (and logs) it
                    body = None
                if body is not None:
                    await send({"type": "http.response.start", "status": 200,
                                "headers": [(b"content-type", b"application/json"),
                                            (b"content-length", str(len(body)).encode())]})
                    await send({"type": "http.response.body", "body": body})
                    return
        await self.app(scope, receive, send)


# ---------------------------------------------------------------- authentication
def current_user(request: Request, _credentials: Annotated[Any, Security(_bearer)] = None) -> User:
    """The user of the request's bearer token (401 problem details otherwise)."""
    try:
        return authenticate(request.app.state.db, request.headers.get("authorization"))
    except AuthError as exc:
        raise ProblemError(401, "Unauthorized", str(exc), headers={"WWW-Authenticate": 'Bearer realm="sweep"'}) \
            from None


UserDep = Annotated[User, Depends(current_user)]


# ---------------------------------------------------------------- the application
_ERRORS = {401: {"description": "missing, malformed, wrong or revoked token"},
           404: {"description": "no such campaign (or not yours)"}}


def _responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {400: "bad request", 409: "conflict", 413: "body or campaign over the server's limits",
            415: "unsupported media type", 422: "validation error (names the field)",
            429: "over a cap (see Retry-After)"}
    out: dict[int | str, dict[str, Any]] = {c: {"model": m.Problem, **_ERRORS.get(c, {"description": text.get(c, "")})}
                                            for c in (401, 422, *codes)}
    return out


def _preload() -> None:
    """Import what the first campaign would import (dask.array, xarray, zarr, the numerics): once, at start."""
    import dask.array  # noqa: F401
    import xarray  # noqa: F401
    import zarr  # noqa: F401

    import sweep.store  # noqa: F401
    import workers.states  # noqa: F401


def create_app(config: ServiceConfig) -> FastAPI:
    db_holder: dict[str, Any] = {}
    json_cache = BoundedCache(config.cache_max_bytes // 2)  # serialized campaigns
    long_polls: Counter[str] = Counter()  # long polls (`GET /campaigns/{id}?wait=`) waiting, per user
    summary_cache = BoundedCache(config.cache_max_bytes // 2)  # serialized summary rows, per atlas version
    summary_flights: dict[tuple, asyncio.Future] = {}
    # the summaries run in a process of their own: never in the default pool that the dispatcher's store
    # and database work uses (six summaries there held another user's first unit back by minutes), and
    # never on the event loop's GIL (sweep.service.summaries)
    summary_process = SummaryProcess(nice=config.worker_nice)
    stream_max_seconds = float(os.environ.get("SWEEP_SERVE_STREAM_MAX_SECONDS", config.stream_max_seconds))
    # the open event streams per user, capped; both kinds of stream are opened through it
    streams = EventStreams(cap=config.user_max_streams, retry_after=config.retry_after,
                           max_seconds=stream_max_seconds, authenticate=current_user, problem=ProblemError)
    page_max_bytes = int(os.environ.get("SWEEP_SERVE_PAGE_MAX_BYTES", config.page_max_bytes))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        config.atlas_dir.mkdir(parents=True, exist_ok=True)
        db = Database(config.db_path)
        dispatcher = Dispatcher(config, db)
        db_holder.update(db=db, dispatcher=dispatcher)
        app.state.db, app.state.dispatcher = db, dispatcher
        await dispatcher.start()
        await asyncio.to_thread(_preload)
        # what exists now (the imported modules, the app, the client) lives as long as the service: out of
        # the collector's reach, a full collection no longer walks it (gen-2 pauses of 100-140 ms before)
        gc.collect()
        gc.freeze()
        log.info("serving on %s://%s:%d%s (state %s)", "https" if config.tls_cert else "http", config.host,
                 config.port, API_PREFIX, config.state_dir)
        try:
            yield
        finally:
            await dispatcher.stop()
            summary_process.close()
            db.close()

    # no /docs or /redoc: their pages load JavaScript from a public CDN (unreachable offline, and code from
    # outside on the service's origin); the schema stays at /openapi.json for any OpenAPI viewer
    app = FastAPI(title="sweep service", version="1", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Submitted stability-atlas campaigns: a queue over the sweep campaign engine.")

    def db() -> Database:
        return db_holder["db"]

    def dispatcher() -> Dispatcher:
        return db_holder["dispatcher"]

    # ---- errors as problem details
    @app.exception_handler(ProblemError)
    async def _problem_error(request: Request, exc: ProblemError):
        return _problem(request, exc.status, exc.title, exc.detail, exc.kind, exc.errors, exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        errors = [{"field": _loc_name(tuple(e["loc"])), "message": e["msg"]} for e in exc.errors()]
        detail = "; ".join(f"`{e['field']}` {e['message']}" for e in errors[:3])
        return _problem(request, 422, "Validation error", detail, "validation-error", errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "HTTP error")
        return _problem(request, exc.status_code, title, str(exc.detail), title.lower().replace(" ", "-"),
                        headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _server_error(request: Request, exc: Exception):
        # one line: a request can trigger this at will, and a traceback (thousands of lines for a
        # RecursionError) per request would flood the log
        log.error("internal error on %s %s: %s", request.method, request.url.path[:200], one_line(exc))
        return _problem(request, 500, "Internal server error", f"{type(exc).__name__}", "internal-error")

    def visible(cid: str, user: User) -> dict[str, Any]:
        row = db().campaign(cid)
        if row is None or (row["owner"] != user.name and not user.admin):
            raise ProblemError(404, "Not found", f"no campaign {cid!r}", kind="not-found")
        return row

    router = APIRouter(prefix=API_PREFIX)

    # ---- submit
    @router.post("/campaigns", status_code=201, response_model=m.Campaign,
                 responses={200: {"model": m.Campaign, "description": "a replay of an earlier request with the same "
                                  "`Idempotency-Key` and body: the campaign that request made",
                                  "headers": {"Location": {"schema": {"type": "string"}}}},
                            **_responses(404, 409, 413, 415, 429)},
                 summary="submit a campaign (spec as JSON or TOML)",
                 openapi_extra={"requestBody": {"required": True, "content": {
                     "application/json": {"schema": {"$ref": "#/components/schemas/CampaignSpec"},
                                          "example": _EXAMPLE_SPEC},
                     "application/toml": {"schema": {"type": "string"}, "example": _EXAMPLE_TOML}}}})
    async def submit(request: Request, response: Response, user: UserDep,
                     priority: Annotated[int, Query(ge=-100, le=100, description="higher starts first, per user")] = 0,
                     idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
                     grows: Annotated[str | None, Query(max_length=64, description="a campaign of yours whose atlas "
                                      "this spec grows (docs/extend.md)")] = None) -> m.Campaign:
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > config.max_body_bytes:
            raise ProblemError(413, "Content too large", f"the body is {length} bytes; the limit is "
                                                         f"{config.max_body_bytes}", kind="body-too-large")
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > config.max_body_bytes:
                raise ProblemError(413, "Content too large", f"the body is over the limit of {config.max_body_bytes} "
                                                             f"bytes", kind="body-too-large")
        data = _parse_body(bytes(body), request.headers.get("content-type", ""))
        key_hash = hashlib.sha256(b"%d\n" % priority + bytes(body)).hexdigest()
        replay = _idempotent_replay(user, idempotency_key, key_hash)
        if replay is not None:
            response.status_code = 200
            response.headers["Location"] = f"{API_PREFIX}/campaigns/{replay['id']}"
            response.headers["Idempotent-Replayed"] = "true"
            return campaign_model(replay)
        try:
            spec = parse_spec(data, max_points=config.max_points)
        except SpecError as exc:
            raise ProblemError(422, "Invalid campaign spec", str(exc), kind="spec-invalid",
                               errors=spec_errors(data, config.max_points) or [{"field": "body", "message": str(exc)}]
                               ) from None
        est = estimate_size(spec)
        limit = min(config.max_points, spec.run.max_points)
        if est.points > limit:
            raise ProblemError(413, "Campaign too large", f"the grid has {est.points:,} points; the limit is {limit:,} "
                               f"({'`run.max_points`' if limit == spec.run.max_points else 'the server'})",
                               kind="too-many-points", errors=[{"field": "grid", "message": f"{est}"}])
        # units and chunk files cost the planner, the template and every read-out of the atlas, whatever the
        # points: a grid of one point per unit is refused by its units
        from workers.states import VARIABLES

        files = est.units * len(VARIABLES)
        if est.units > config.max_units or files > config.max_chunk_files:
            raise ProblemError(413, "Campaign too large", f"the grid has {est.units:,} units ({files:,} chunk files); "
                               f"the server allows {config.max_units:,} units and {config.max_chunk_files:,} chunk "
                               f"files (raise `run.c1_per_unit` or use a coarser grid)", kind="too-many-units",
                               errors=[{"field": "run.c1_per_unit", "message": f"{est}"}])
        if spec.lattice.cells > config.max_cells:
            raise ProblemError(413, "Campaign too large", f"`lattice.cells` is {spec.lattice.cells}; the server allows "
                               f"at most {config.max_cells}", kind="too-many-cells",
                               errors=[{"field": "lattice.cells", "message": f"must be <= {config.max_cells}"}])
        largest = spec.lattice.cells * max(spec.verdict.factors, default=1)
        if largest > config.max_cells:  # the verdict's larger lattices are lattices too
            raise ProblemError(413, "Campaign too large", f"`verdict.factors`: the largest lattice of the verdict has "
                               f"{largest} cells; the server allows at most {config.max_cells}", kind="too-many-cells",
                               errors=[{"field": "verdict.factors",
                                        "message": f"cells x largest factor must be <= {config.max_cells}"}])
        h = spec_hash(spec)
        store = config.atlas_dir / f"{h}.zarr"
        spec = spec.with_store(os.fspath(store))
        if grows is not None:  # the grown spec's atlas made from the parent's (hard links), then grown in place
            await _grow(visible(grows, user), spec, store)
        cid = "c_" + secrets.token_hex(6)
        # from the idempotency check above to the insert there is no await: one step of the event loop, so
        # concurrent submissions cannot interleave (and the transaction guards against other processes)
        with db().transaction() as c:
            # a duplicate is refused only among the user's own campaigns (whose ids they may see); another
            # user's identical spec gets a campaign of its own that waits for the one writer of the atlas and
            # then completes from it, computing only what is still missing (docs/service.md, "One atlas per spec")
            other = c.execute(f"SELECT id FROM campaigns WHERE spec_hash = ? AND owner = ? AND state IN {ACTIVE}",
                              (h, user.name)).fetchone()
            if other is not None:
                raise ProblemError(409, "Duplicate campaign", f"your campaign {other['id']} is already computing this "
                                   f"spec (atlas {h[:12]})", kind="duplicate", campaign_id=other["id"])
            queued = c.execute("SELECT COUNT(*) FROM campaigns WHERE owner = ? AND state = 'queued'",
                               (user.name,)).fetchone()[0]
            if queued >= config.user_max_queued:
                raise ProblemError(429, "Too many queued campaigns", f"{user.name} has {queued} queued campaigns; "
                                   f"the cap is {config.user_max_queued}", kind="cap",
                                   headers={"Retry-After": str(config.retry_after)})
            db().insert_campaign(c, {"id": cid, "owner": user.name, "priority": priority,
                                     "spec_json": canonical_json(spec), "spec_hash": h, "store": os.fspath(store),
                                     "units_total": est.units, "points_total": est.points})
            if idempotency_key is not None:
                c.execute("INSERT INTO idempotency (owner, key, body_hash, campaign_id, created) "
                          "VALUES (?, ?, ?, ?, ?)", (user.name, idempotency_key, key_hash, cid, time.time()))
        log.info("campaign %s submitted by %s (spec %s, %d points)", cid, user.name, h[:12], est.points)
        dispatcher().wake()
        await _refresh_counts(cid, spec, store)
        dispatcher().notify()
        response.headers["Location"] = f"{API_PREFIX}/campaigns/{cid}"
        return campaign_model(db().campaign(cid))

    async def _grow(parent: dict[str, Any], spec: CampaignSpec, store: Path) -> None:
        from sweep.errors import InputError, StoreError
        from sweep.service.grow import grow_atlas

        try:
            await asyncio.to_thread(grow_atlas, parent, spec, store, db())
        except InputError as exc:
            raise ProblemError(422, "Not a growth of the atlas", str(exc), kind="not-a-growth",
                               errors=[{"field": "grows", "message": str(exc)}]) from None
        except StoreError as exc:
            raise ProblemError(409, "Conflict", str(exc), kind="atlas-busy") from None

    def _idempotent_replay(user: User, key: str | None, key_hash: str) -> dict[str, Any] | None:
        if key is None:
            return None
        row = db().one("SELECT body_hash, campaign_id FROM idempotency WHERE owner = ? AND key = ?", (user.name, key))
        if row is None:
            return None
        if row["body_hash"] != key_hash:
            raise ProblemError(422, "Idempotency key reused", "this Idempotency-Key was used with another body "
                               f"(campaign {row['campaign_id']}); use a new key for a new submission",
                               kind="idempotency-key-reused",
                               errors=[{"field": "Idempotency-Key", "message": "was used with another body"}])
        return db().campaign(row["campaign_id"])

    async def _refresh_counts(cid: str, spec: CampaignSpec, store: Path) -> None:
        """Progress from an atlas left by an earlier campaign of the same spec (cheap: status chunks only)."""
        if not (store / "zarr.json").exists():
            return
        from sweep.service.engine import read_counts

        counts = await asyncio.to_thread(read_counts, spec, store)
        row = db().campaign(cid)
        if counts and row is not None and row["state"] == "queued":
            db().update(cid, **counts)

    # ---- list, get
    @router.get("/campaigns", response_model=m.CampaignPage, responses=_responses())
    async def list_campaigns(user: UserDep, state: Annotated[m.State | None, Query()] = None,
                             owner: Annotated[str | None, Query(max_length=200,
                                                                description="admins only")] = None,
                             limit: Annotated[int, Query(ge=1, le=200)] = 50,
                             cursor: Annotated[str | None, Query(pattern=r"^[0-9]{1,18}$")] = None
                             ) -> m.CampaignPage:
        where, params = ["number > ?"], [int(cursor) if cursor else 0]
        if not user.admin:
            where.append("owner = ?")
            params.append(user.name)
        elif owner is not None:
            where.append("owner = ?")
            params.append(owner)
        if state is not None:
            where.append("state = ?")
            params.append(state)
        rows = db().query(f"SELECT * FROM campaigns WHERE {' AND '.join(where)} ORDER BY number LIMIT ?",
                          (*params, limit + 1))
        more = len(rows) > limit
        rows = rows[:limit]
        # a page stops at about `page_max_bytes` (at least one campaign): sixty big specs are several pages,
        # not 13 MB built on the event loop
        items, size = [], 0
        for i, r in enumerate(rows):
            body = _campaign_json(r)
            if items and size + len(body) > page_max_bytes:
                more, rows = True, rows[:i]
                break
            items.append(body)
            size += len(body) + 1
        cursor = json.dumps(str(rows[-1]["number"]) if more else None).encode()
        return Response(b'{"items":[' + b",".join(items) + b'],"next_cursor":' + cursor + b"}",
                        media_type="application/json")

    @router.get("/campaigns/{cid}", response_model=m.Campaign, responses=_responses(404))
    async def get_campaign(cid: str, request: Request, user: UserDep,
                           wait: Annotated[float, Query(ge=0, le=60, description="long poll: seconds to wait "
                                                        "for an event after `after_seq`")] = 0,
                           after_seq: Annotated[int | None, Query(ge=0, le=2**62)] = None) -> m.Campaign:
        row = visible(cid, user)
        if not wait or row["last_seq"] > (after_seq if after_seq is not None else row["last_seq"]):
            return Response(_campaign_json(row), media_type="application/json")
        # a waiting long poll holds a connection and its slot under the front door's connection cap: one user
        # may hold at most user_max_polls of them (with the event streams' cap, a bound on what one user holds)
        if long_polls[user.name] >= config.user_max_polls:
            raise ProblemError(429, "Too many long polls", f"{user.name} has {long_polls[user.name]} long polls "
                               f"waiting; the cap is {config.user_max_polls} (let one end, or poll without `wait`)",
                               kind="cap", headers={"Retry-After": str(config.retry_after)})
        long_polls[user.name] += 1
        try:
            deadline = time.monotonic() + wait
            while row["last_seq"] <= (after_seq if after_seq is not None else row["last_seq"]):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                # in slices of a second: a token revoked meanwhile (by `sweep serve token revoke`, another
                # process) ends the wait with a 401, not with the data
                await dispatcher().wait_change(min(remaining, AUTH_RECHECK_SECONDS))
                current_user(request)
                row = visible(cid, user)
        finally:
            long_polls[user.name] -= 1
            if long_polls[user.name] <= 0:
                del long_polls[user.name]
        return Response(_campaign_json(row), media_type="application/json")

    def _campaign_json(row: dict[str, Any]) -> bytes:
        """The serialized campaign, cached until the row changes (polling clients cost one row read)."""
        key = (row["updated"], row["last_seq"])
        body = json_cache.get(row["id"], key)
        if body is None:
            body = campaign_model(row).model_dump_json().encode()
            json_cache.put(row["id"], key, body)
        return body

    # ---- requests: priority, cancel, resubmit, delete
    @router.patch("/campaigns/{cid}", response_model=m.Campaign, responses=_responses(404),
                  summary="change a campaign's priority (it orders the owner's queued campaigns)")
    async def update(cid: str, user: UserDep, change: m.CampaignUpdate) -> m.Campaign:
        row = visible(cid, user)
        if change.priority != row["priority"]:
            db().update(cid, ("priority_changed", {"by": user.name, "from": row["priority"], "to": change.priority}),
                        priority=change.priority)
            dispatcher().wake()
            dispatcher().notify()
        return campaign_model(db().campaign(cid))

    @router.post("/campaigns/{cid}/cancel", status_code=202, response_model=m.Campaign, responses=_responses(404))
    async def cancel(cid: str, user: UserDep) -> m.Campaign:
        row = visible(cid, user)
        if row["state"] in ("queued", "running") and not row["cancel_requested"]:
            db().update(cid, ("cancel_requested", {"by": user.name}), cancel_requested=1)
            dispatcher().wake()
            dispatcher().notify()
        return campaign_model(db().campaign(cid))

    @router.post("/campaigns/{cid}/resubmit", status_code=202, response_model=m.Campaign,
                 responses=_responses(404, 409, 429))
    async def resubmit(cid: str, user: UserDep,
                       retry_failed: Annotated[bool, Query(description="compute the failed units again")] = False
                       ) -> m.Campaign:
        row = visible(cid, user)
        with db().transaction() as c:
            if row["state"] not in TERMINAL or row["resubmit_requested"]:
                raise ProblemError(409, "Conflict", f"campaign {cid} is {row['state']}; only a finished campaign "
                                   f"(succeeded, failed, cancelled) can be resubmitted", kind="not-finished")
            other = c.execute(f"SELECT id FROM campaigns WHERE spec_hash = ? AND id != ? AND owner = ? "
                              f"AND state IN {ACTIVE}", (row["spec_hash"], cid, row["owner"])).fetchone()
            if other is not None:
                raise ProblemError(409, "Duplicate campaign", f"campaign {other['id']} of the same owner is already "
                                   f"computing this spec", kind="duplicate", campaign_id=other["id"])
            queued = c.execute("SELECT COUNT(*) FROM campaigns WHERE owner = ? AND state = 'queued'",
                               (row["owner"],)).fetchone()[0]
            if queued >= config.user_max_queued:
                raise ProblemError(429, "Too many queued campaigns", f"the cap is {config.user_max_queued}",
                                   kind="cap", headers={"Retry-After": str(config.retry_after)})
            db()._update(c, cid, {"resubmit_requested": 1, "retry_failed": int(retry_failed)})
            db().append_event(c, cid, "resubmit_requested", {"by": user.name, "retry_failed": retry_failed})
        dispatcher().wake()
        dispatcher().notify()
        return campaign_model(db().campaign(cid))

    @router.delete("/campaigns/{cid}", status_code=204, responses=_responses(404, 409))
    async def delete(cid: str, user: UserDep,
                     purge_atlas: Annotated[bool, Query(description="also delete the atlas if no other campaign "
                                                        "uses it")] = False) -> Response:
        row = visible(cid, user)
        if row["state"] not in TERMINAL or row["resubmit_requested"]:
            raise ProblemError(409, "Conflict", f"campaign {cid} is {row['state']}; cancel it first",
                               kind="not-finished")
        db().delete_campaign(cid)
        if purge_atlas and db().one("SELECT 1 AS x FROM campaigns WHERE spec_hash = ?", (row["spec_hash"],)) is None:
            # from the check to the rename there is no await: a submission of the same spec (on this loop)
            # comes either before the check (and keeps the atlas) or after the rename (and makes a new
            # one); only the renamed directory is deleted, in a thread, under nobody's feet
            store = Path(row["store"])
            trash = store.with_name(f".{store.name}.deleted-{secrets.token_hex(4)}")
            try:
                os.rename(store, trash)
            except FileNotFoundError:
                trash = None
            if trash is not None:
                await asyncio.to_thread(shutil.rmtree, trash, True)
        log.info("campaign %s deleted by %s", cid, user.name)
        return Response(status_code=204)

    # ---- events
    @router.get("/campaigns/{cid}/events", response_model=m.EventPage, responses={
        **_responses(404, 429), 200: {"description": "a JSON page, or with `Accept: text/event-stream` a live stream "
                                 "(`id:` is the event number; resume with `Last-Event-ID`)",
                                 "content": {"text/event-stream": {"schema": {"type": "string"}}}}})
    async def events(cid: str, request: Request, user: UserDep,
                     after: Annotated[int, Query(ge=0, le=2**62, description="events after this number")] = 0,
                     limit: Annotated[int, Query(ge=1, le=1000)] = 200,
                     last_event_id: Annotated[str | None, Header(max_length=20)] = None):
        row = visible(cid, user)
        if "text/event-stream" in request.headers.get("accept", ""):
            start = int(last_event_id) if last_event_id and last_event_id.isdigit() and len(last_event_id) < 19 \
                else after
            return streams.response(user.name, request, functools.partial(_stream_events, cid, start, request),
                                    poll=CAMPAIGN_POLL)
        # a page stops at `limit` events or at about `page_max_bytes` (at least one event), whichever comes first:
        # a thousand events with big data (failure messages) are several pages, not megabytes on the loop
        items, size, last = [], 0, after
        for e in db().events(cid, after, limit):
            body = m.Event(seq=e["seq"], time=_dt(e["time"]), type=e["type"], data=e["data"]).model_dump_json()
            if items and size + len(body) > page_max_bytes:
                break
            items.append(body)
            size += len(body) + 1
            last = e["seq"]
        finished = row["state"] in TERMINAL and not row["resubmit_requested"] and last >= row["last_seq"]
        return Response(f'{{"campaign_id":{json.dumps(cid)},"events":[{",".join(items)}],"last_seq":{last},'
                        f'"finished":{json.dumps(finished)}}}', media_type="application/json")

    async def _stream_events(cid: str, last: int, request: Request, closes: float):
        """The events of a campaign as they come. The stream ends at the campaign's end (``event: end``), or
        where :class:`sweep.service.streams.EventStreams` ends every stream (at a None: its token revoked or
        expired, checked every second; after ``stream_max_seconds``)."""
        quiet_since = time.monotonic()
        while True:
            yield None
            evs = db().events(cid, last, 500)
            for e in evs:
                payload = json.dumps({"seq": e["seq"], "time": e["time"], "type": e["type"], "data": e["data"]})
                yield f"id: {e['seq']}\nevent: {e['type']}\ndata: {payload}\n\n"
                last = e["seq"]
            if evs:
                continue
            row = db().campaign(cid)
            if row is None or (row["state"] in TERMINAL and not row["resubmit_requested"] and last >= row["last_seq"]):
                yield f"event: end\ndata: {json.dumps({'state': row['state'] if row else 'deleted'})}\n\n"
                return
            if await request.is_disconnected():
                return
            before = row["last_seq"]
            await dispatcher().wait_change(min(AUTH_RECHECK_SECONDS, max(closes - time.monotonic(), 0.01)))
            row = db().campaign(cid)
            if row is not None and row["last_seq"] != before:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > 15:
                quiet_since = time.monotonic()
                yield ": keep-alive\n\n"

    # ---- results
    @router.get("/campaigns/{cid}/summary", response_model=m.Summary, responses=_responses(404, 409))
    async def summary(cid: str, user: UserDep,
                      tol: Annotated[float | None, Query(gt=0, lt=1, description="stability tolerance on max Re lambda "
                                                  "(default: the atlas's, with its verdict, as `sweep show`)")]
                      = None) -> m.Summary:
        from sweep.queries import STABILITY_TOL

        row = visible(cid, user)
        store = Path(row["store"])
        if not (store / "zarr.json").exists():
            raise ProblemError(409, "No atlas yet", f"campaign {cid} has not created its atlas yet", kind="no-atlas")
        # the atlas changes only when a unit commits, and every commit is an event of a campaign of its
        # spec: the sum of their event numbers is the atlas version (one computation per version, shared
        # by every caller and every campaign of the spec)
        version = tuple(db().one("SELECT COUNT(*) AS n, SUM(last_seq) AS seq FROM campaigns WHERE spec_hash = ?",
                                 (row["spec_hash"],)).values())
        key = (row["store"], tol)
        body = summary_cache.get(key, version)
        if body is None:
            flight = summary_flights.get((key, version))
            if flight is None:
                flight = asyncio.ensure_future(_summary_json(summary_process, store, tol, version))
                summary_flights[(key, version)] = flight
                flight.add_done_callback(lambda _: summary_flights.pop((key, version), None))
            body = await asyncio.shield(flight)
            summary_cache.put(key, version, body)
        head = json.dumps({"campaign_id": cid, "tol": STABILITY_TOL if tol is None else tol})[:-1].encode()
        return Response(head + b', "rows": ' + body + b"}", media_type="application/json")

    @router.get("/campaigns/{cid}/atlas", response_model=m.AtlasInfo, responses=_responses(404))
    async def atlas(cid: str, user: UserDep) -> m.AtlasInfo:
        from sweep.service.engine import read_counts

        row = visible(cid, user)
        store = Path(row["store"])
        spec = parse_spec(json.loads(row["spec_json"]))
        counts = await asyncio.to_thread(read_counts, spec, store)
        exists = counts is not None
        counts = counts or {"units_total": row["units_total"], "units_done": 0, "units_failed": 0,
                            "points_total": row["points_total"], "points_done": 0, "points_failed": 0}
        return m.AtlasInfo(campaign_id=cid, path=os.fspath(store), spec_hash=row["spec_hash"], exists=exists,
                           complete=exists and counts["units_done"] == counts["units_total"],
                           units={k.removeprefix("units_"): v for k, v in counts.items() if k.startswith("units_")},
                           points={k.removeprefix("points_"): v for k, v in counts.items() if k.startswith("points_")},
                           open_with=f"import xarray as xr; ds = xr.open_zarr({os.fspath(store)!r}, consolidated=True)")

    # ---- the queue and the service
    @router.get("/queue", response_model=m.Queue, responses=_responses())
    async def queue(user: UserDep) -> m.Queue:
        def entry(r: dict[str, Any], position: int | None = None) -> m.QueueEntry:
            mine = user.admin or r["owner"] == user.name
            return m.QueueEntry(id=r["id"] if mine else None, owner=r["owner"] if mine else None, state=r["state"],
                                priority=r["priority"], position=position)

        running = db().query("SELECT id, owner, state, priority, number FROM campaigns WHERE state IN "
                             "('running', 'cancelling') ORDER BY number")
        queued = db().query("SELECT id, owner, state, priority, number FROM campaigns WHERE state = 'queued'")
        order = fair_order(queued, Counter(r["owner"] for r in running))
        caps = m.Caps(max_running=config.max_running, user_max_queued=config.user_max_queued,
                      user_max_running=config.user_max_running, max_points=config.max_points,
                      max_cells=config.max_cells, max_body_bytes=config.max_body_bytes, max_units=config.max_units,
                      max_chunk_files=config.max_chunk_files, user_max_streams=config.user_max_streams,
                      user_max_polls=config.user_max_polls)
        return m.Queue(running=[entry(r) for r in running], queued=[entry(r, i) for i, r in enumerate(order)],
                       caps=caps, scheduler_connected=dispatcher().connected)

    def _token_user(request: Request) -> User | None:
        """The user of a valid token in the request, if there is one (the routes that need none)."""
        if not request.headers.get("authorization"):
            return None
        try:
            return authenticate(db(), request.headers.get("authorization"))
        except AuthError:
            return None

    @router.get("/health", response_model=m.Health, summary="service and scheduler health (no token needed; the "
                "scheduler's address only with an admin's token)")
    async def health(request: Request) -> m.Health:
        d = dispatcher()
        if not d.connected and d.health["lost_since"] is None:  # seen lost before the client task noticed
            d.health["lost_since"] = time.time()
        h = dict(d.health)
        h["lost_since"] = _dt(h["lost_since"])
        h["connected"] = d.connected
        user = _token_user(request)
        if user is None or not user.admin:
            h["address"] = None
        counts = {r["state"]: r["n"] for r in db().query("SELECT state, COUNT(*) AS n FROM campaigns GROUP BY state")}
        return m.Health(status="ok" if h["connected"] else "degraded", scheduler=m.SchedulerHealth(**h),
                        database="ok", campaigns=counts)

    @router.get("/version", response_model=m.Version, summary="versions (no token needed; the Python and package "
                "versions only with a token)")
    async def version(request: Request) -> m.Version:
        full = _version()
        if _token_user(request) is None:
            return m.Version(sweep=full.sweep, api=full.api, python=None, packages={})
        return full

    def fast_user(authorization: str | None) -> User | None:
        """The user of a valid token for the fast path (None: the route answers, as it would)."""
        if "db" not in db_holder:
            return None
        try:
            return authenticate(db(), authorization)
        except AuthError:
            return None

    def poll_lookup(cid: str, authorization: str | None) -> bytes | None:
        user = fast_user(authorization)
        if user is None:
            return None
        row = db().campaign(cid)
        if row is None or (row["owner"] != user.name and not user.admin):
            return None
        return _campaign_json(row)

    app.include_router(router)
    from sweep.service import routes_atlas, routes_dashboard  # the atlas over HTTP; the dashboard at /ui
    app.include_router(routes_atlas.atlas_router(API_PREFIX, UserDep, visible, ProblemError, _responses))
    routes_dashboard.install(app, API_PREFIX, UserDep, visible, ProblemError, _responses)
    from sweep.service import routes_boundaries, routes_live  # the live list stream; boundaries on the engine

    routes_live.install(app, API_PREFIX, user_dep=UserDep, db=db, dispatcher=dispatcher, config=config,
                        streams=streams, campaign_json=_campaign_json, recheck_seconds=AUTH_RECHECK_SECONDS,
                        responses=_responses)
    routes_boundaries.install(app, API_PREFIX, user_dep=UserDep, visible=visible, db=db, dispatcher=dispatcher,
                              problem=ProblemError, responses=_responses)
    from sweep.service import routes_validation  # validation in the Klein-Gordon chain, on the engine

    routes_validation.install(app, API_PREFIX, user_dep=UserDep, visible=visible, db=db, dispatcher=dispatcher,
                              problem=ProblemError, responses=_responses)

    def stream_refusal(authorization: str | None, path: str) -> tuple[int, bytes] | None:
        """(Retry-After, the 429's body) for an event stream's open by a user already at the stream cap (None:
        let the route decide): for the front door's protocol, which refuses it before uvicorn makes a task
        (measured: about a hundred refusals a second from one user who holds a hundred would-be streams)."""
        user = fast_user(authorization)
        if user is None:
            return None
        body = streams.refusal_body(user.name, LIST_POLL if path == f"{API_PREFIX}/events" else CAMPAIGN_POLL)
        return None if body is None else (config.retry_after, body)

    app.add_middleware(_PollFastPath, lookup=poll_lookup)
    app.state.stream_refusal = stream_refusal

    def rate_key(authorization: str | None) -> str | None:
        user = fast_user(authorization)
        return None if user is None else user.name

    # the request-rate limit's layer, for the server to put in front of the application (outside FastAPI: a
    # refused request meets none of the framework, its telemetry hooks and error middleware included)
    app.state.rate_limited = functools.partial(RateLimit, rate=config.rate_limit, burst=config.rate_burst,
                                               identify=rate_key)
    app.openapi = lambda: _openapi(app)
    return app


async def _summary_json(process: SummaryProcess, store: Path, tol: float | None, version: tuple) -> bytes:
    try:
        body, seconds = await process.compute(store, tol)
    except BrokenProcessPool:
        log.warning("the summary process died computing the summary of atlas %s (a new one starts at the next "
                    "summary)", store.name[:12])
        raise ProblemError(503, "Summary unavailable", "the process computing summaries stopped; try again",
                           headers={"Retry-After": "1"}) from None
    log.info("summary of atlas %s (version %s, tol %s) computed in %.3f s", store.name[:12], version, tol, seconds)
    return body


@functools.cache
def _version() -> m.Version:
    import importlib.metadata as md

    from workers import __version__

    pkgs = {}
    for name in ("numpy", "scipy", "dask", "distributed", "zarr", "xarray", "fastapi", "uvicorn", "pydantic"):
        with contextlib.suppress(md.PackageNotFoundError):
            pkgs[name] = md.version(name)
    return m.Version(sweep=__version__, api="v1", python=platform.python_version(), packages=pkgs)


# a small campaign (one branch, 2 c1 x 8 omega = 16 points): the request-body example of the schema and its UI
_EXAMPLE_SPEC: dict[str, Any] = {
    "lattice": {"cells": 12},
    "grid": {"omega": {"start": 0.05, "stop": 0.5, "num": 8}, "c1": [0.3, 0.5], "h": 0.05, "gamma": 0.02,
             "branch": -1},
    "run": {"c1_per_unit": 1},
}
_EXAMPLE_TOML = """[lattice]
cells = 12

[grid]
omega = { start = 0.05, stop = 0.5, num = 8 }
c1 = [0.3, 0.5]
h = 0.05
gamma = 0.02
branch = -1

[run]
c1_per_unit = 1
"""


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The generated schema, with the spec's own pydantic schema as the request body and problem+json errors."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    spec_schema = CampaignSpec.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in spec_schema.pop("$defs", {}).items():
        comps[name] = sub
    comps["CampaignSpec"] = spec_schema
    problem_ref = {"schema": {"$ref": "#/components/schemas/Problem"}}
    for path in schema.get("paths", {}).values():
        for op in path.values():
            # any request may be over its user's (or address's) request rate (sweep.service.ratelimit)
            op.setdefault("responses", {}).setdefault("429", {"description": "over a cap or the request rate "
                                                                             "(see Retry-After)"})
            for code, resp in op.get("responses", {}).items():
                if code.isdigit() and int(code) >= 400:
                    resp["content"] = {PROBLEM: problem_ref}
                    if code == "429":
                        resp["headers"] = {"Retry-After": {"schema": {"type": "integer"},
                                                           "description": "seconds"}}
    for unused in ("HTTPValidationError", "ValidationError"):
        comps.pop(unused, None)
    app.openapi_schema = schema
    return schema
