"""The service's server-sent event streams: one place for their cap per user, their token check and their end.

Both streams of the service, a campaign's events (``GET /v1/campaigns/{id}/events``) and the live campaign
list (``GET /v1/events``, :mod:`sweep.service.routes_live`), are opened by :meth:`EventStreams.response`:
it refuses a user already holding ``cap`` streams (429 with ``Retry-After``; the front door's protocol,
:func:`sweep.service.guard.guarded_protocol`, sends the same body from :meth:`EventStreams.refusal_body`
before a request without a body reaches the application), counts the stream until it
ends, however it ends (its generator finishing, or the response's background task after a disconnect), and
checks on every turn of the route's event loop (the loop yields None at its top): a revoked or expired token
ends the stream with an ``error`` event (a stream never outlives its token), and ``max_seconds`` after its start
it is closed (the client reconnects with ``Last-Event-ID`` and misses nothing; a stream on a campaign that
stays queued is bounded too).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from typing import Any

from fastapi import Request
from fastapi.responses import StreamingResponse
from starlette.background import BackgroundTask

__all__ = ["EventStreams", "REVOKED"]

REVOKED = "event: error\ndata: {\"status\": 401, \"detail\": \"the token was revoked or expired\"}\n\n"


class EventStreams:
    """The open event streams of every user (``open[name]``) and how one is opened.

    ``authenticate(request)`` raises ``problem`` for a token that is no longer valid; ``problem`` is the
    service's problem-details exception (status, title, detail, ``kind=``, ``headers=``)."""

    def __init__(self, *, cap: int, retry_after: int, max_seconds: float, authenticate: Callable[[Request], Any],
                 problem: type[Exception]):
        self.cap, self.retry_after, self.max_seconds = cap, retry_after, max_seconds
        self.authenticate, self.problem = authenticate, problem
        self.open: Counter[str] = Counter()

    def refusal(self, user: str, poll: str) -> str | None:
        """The detail of the 429 for ``user`` if they are at the cap (``poll``: what to poll instead), else None."""
        n = self.open[user]
        if n < self.cap:
            return None
        return f"{user} has {n} open event streams; the cap is {self.cap} (close one, or poll `{poll}`)"

    def response(self, user: str, request: Request, events: Callable[[float], AsyncIterator[str | None]],
                 poll: str) -> StreamingResponse:
        """The stream of the chunks of ``events(closes)`` for ``user`` (429 at the cap).

        ``events`` yields None at the top of every turn of its loop (at least once a second): there the
        stream ends if its token is no longer valid or ``time.monotonic()`` is past ``closes``."""
        detail = self.refusal(user, poll)
        if detail is not None:
            raise self.problem(429, "Too many event streams", detail, kind="cap",
                               headers={"Retry-After": str(self.retry_after)})
        self.open[user] += 1
        released = False

        def release() -> None:  # once, from the stream's end or the response's (whichever runs)
            nonlocal released
            if not released:
                released = True
                self.open[user] -= 1
                if self.open[user] <= 0:
                    del self.open[user]

        closes = time.monotonic() + self.max_seconds

        def ended() -> str | None:
            """None while the stream may go on; else its last chunk (empty once its time is up)."""
            try:
                self.authenticate(request)
            except self.problem:
                return REVOKED
            return "" if time.monotonic() > closes else None

        async def body() -> AsyncIterator[str]:
            try:
                yield "retry: 2000\n\n"
                async with contextlib.aclosing(events(closes)) as chunks:
                    async for chunk in chunks:
                        if chunk is not None:
                            yield chunk
                        elif (end := ended()) is not None:
                            if end:
                                yield end
                            return
            finally:
                release()

        return StreamingResponse(body(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
                                 background=BackgroundTask(release))

    def refusal_body(self, user: str, poll: str) -> bytes | None:
        """:meth:`refusal` as the problem-details body of the 429 (for a path that answers without the framework)."""
        detail = self.refusal(user, poll)
        if detail is None:
            return None
        return json.dumps({"type": "https://sweep.invalid/problems/cap", "title": "Too many event streams",
                           "status": 429, "detail": detail}).encode()
