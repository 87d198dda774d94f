"""The live campaign list: ``GET /v1/events``, one server-sent event stream per user for every campaign they see.

The dashboard's list follows this stream instead of polling ``GET /v1/campaigns``. Events:

- ``ids``: at the start of every connection, the ids of every campaign the user may see now (the client drops
  any row it holds that is not among them: a campaign deleted while it was away);
- ``campaign``: one campaign (the JSON of ``GET /v1/campaigns/{id}``), sent when its row changed (state,
  progress, priority, a request); its ``id:`` is the campaign's ``updated`` time in microseconds, the
  newest sent so far, so ``Last-Event-ID`` is a cursor: a reconnection gets the campaigns changed since
  (and those of the last :data:`SLACK_SECONDS` again: a transaction stamped just before another one may
  commit just after it; a re-sent campaign replaces itself), without one, every campaign;
- ``removed``: a campaign deleted during the connection (``{"id": ...}``);
- ``queue``: the queue's counts for all users (running, queued, the cap, the scheduler's connection), sent
  when they change; ``error`` (the token was revoked or expired: the stream ends).

Without ``Accept: text/event-stream`` the route answers the ids, the queue's counts and the cursor as one
JSON object (:class:`ListSnapshot`). As for every stream (:class:`sweep.service.streams.EventStreams`), the
token is checked again every second, the stream is closed after ``stream_max_seconds`` (the client reconnects
with ``Last-Event-ID`` and misses nothing), and it counts against the same ``user_max_streams`` cap as the
campaign streams. Changes are noticed from the dispatcher's change notices (every write of the service
notifies), at least once a second; an admin sees every campaign, as in ``GET /v1/campaigns``.
"""


import functools
import json
import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import FastAPI, Header, Request
from pydantic import BaseModel

from sweep.service.streams import EventStreams

__all__ = ["install", "SLACK_SECONDS", "cursor_of", "QueueCounts", "ListSnapshot"]

SLACK_SECONDS = 2.0  # campaigns changed this long before the cursor are sent again on a reconnection
_KEEPALIVE_SECONDS = 15.0


class QueueCounts(BaseModel):
    running: int
    queued: int
    max_running: int
    scheduler_connected: bool


class ListSnapshot(BaseModel):
    """``GET /v1/events`` without ``Accept: text/event-stream``: what a stream would start with."""

    ids: list[str]
    queue: QueueCounts
    cursor: str


def cursor_of(last_event_id: str | None) -> int:
    """The cursor (microseconds) of a ``Last-Event-ID`` header; 0 (everything) if absent or not a number."""
    if last_event_id and last_event_id.isdigit() and len(last_event_id) < 19:
        return int(last_event_id)
    return 0


def install(app: FastAPI, prefix: str, *, user_dep, db: Callable, dispatcher: Callable, config,
            streams: EventStreams, campaign_json: Callable[[dict[str, Any]], bytes], recheck_seconds: float = 1.0,
            responses=lambda *codes: {}) -> None:
    """Mount ``GET {prefix}/events`` (``streams``: the service's event streams, shared with the campaign streams)."""

    def visible_sql(user) -> tuple[str, tuple]:
        return ("", ()) if user.admin else (" WHERE owner = ?", (user.name,))

    def queue_counts() -> dict[str, Any]:
        n = {r["state"]: r["n"] for r in db().query(
            "SELECT state, COUNT(*) AS n FROM campaigns WHERE state IN ('queued', 'running', 'cancelling') "
            "GROUP BY state")}
        return {"running": n.get("running", 0) + n.get("cancelling", 0), "queued": n.get("queued", 0),
                "max_running": config.max_running, "scheduler_connected": bool(dispatcher().connected)}

    async def list_events(user, request: Request, cursor: int, closes: float):
        where, params = visible_sql(user)
        sent: dict[str, tuple] = {}
        newest = cursor
        ids: set[str] | None = None
        last_queue = None
        quiet_since = time.monotonic()
        while True:
            yield None  # where the stream ends if its token is no longer valid or its time is up
            now_ids = {r["id"] for r in db().query(f"SELECT id FROM campaigns{where}", params)}
            if ids is None:
                yield f"event: ids\ndata: {json.dumps(sorted(now_ids))}\n\n"
            else:
                for gone in sorted(ids - now_ids):
                    sent.pop(gone, None)
                    yield f"event: removed\ndata: {json.dumps({'id': gone})}\n\n"
            ids = now_ids
            since = (newest - SLACK_SECONDS * 1e6) / 1e6 if newest else -1.0
            clause = f"{where} AND" if where else " WHERE"
            rows = db().query(f"SELECT * FROM campaigns{clause} updated > ? ORDER BY updated, number LIMIT 500",
                              (*params, since))
            changed = False
            for row in rows:
                key = (row["updated"], row["last_seq"])
                if sent.get(row["id"]) == key:
                    continue
                sent[row["id"]] = key
                newest = max(newest, int(row["updated"] * 1e6))
                changed = True
                yield f"id: {newest}\nevent: campaign\ndata: {campaign_json(row).decode()}\n\n"
            floor = newest / 1e6 - 2 * SLACK_SECONDS  # what the query can no longer return need not be remembered
            if len(sent) > 1000:
                for k in [k for k, v in sent.items() if v[0] < floor]:
                    del sent[k]
            q = queue_counts()
            if q != last_queue:
                last_queue = q
                changed = True
                yield f"event: queue\ndata: {json.dumps(q)}\n\n"
            if len(rows) == 500:
                continue
            if changed:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > _KEEPALIVE_SECONDS:
                quiet_since = time.monotonic()
                yield ": keep-alive\n\n"
            if await request.is_disconnected():
                return
            await dispatcher().wait_change(min(recheck_seconds, max(closes - time.monotonic(), 0.01)))

    @app.get(f"{prefix}/events", tags=["dashboard"], summary="a live stream of every campaign you may see "
             "(server-sent events; resume with `Last-Event-ID`)",
             response_model=ListSnapshot,
             responses={**responses(429), 200: {"description": "with `Accept: text/event-stream`: `ids`, `campaign`, "
                                                "`removed` and `queue` events (`id:` is a cursor for `Last-Event-ID`);"
                                                " otherwise the ids, the queue and the cursor as JSON",
                                                "content": {"text/event-stream": {"schema": {"type": "string"}}}}})
    async def list_stream(request: Request, user: user_dep,
                          last_event_id: Annotated[str | None, Header(max_length=20)] = None) -> ListSnapshot:
        if "text/event-stream" not in request.headers.get("accept", ""):
            where, params = visible_sql(user)
            rows = db().query(f"SELECT id, updated FROM campaigns{where}", params)
            return ListSnapshot(ids=sorted(r["id"] for r in rows), queue=QueueCounts(**queue_counts()),
                                cursor=str(max((int(r["updated"] * 1e6) for r in rows), default=0)))
        return streams.response(user.name, request, functools.partial(list_events, user, request,
                                                                      cursor_of(last_event_id)),
                                poll=f"GET {prefix}/campaigns")
