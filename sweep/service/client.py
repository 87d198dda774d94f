"""A small HTTP client of the service (behind ``sweep submit | campaigns | watch | cancel``).

The server URL: ``--server``, else ``$SWEEP_SERVER``, else ``http://127.0.0.1:8750``. The token:
``--token-file``, else ``$SWEEP_TOKEN``, else the file named by ``$SWEEP_TOKEN_FILE``; none on an open
(loopback, token-less) service.

:class:`WatchProgress` folds a campaign's events into what ``sweep watch`` shows: it starts from the
campaign's current progress (or from zero when replaying from the start), takes the rate the service
reports in its ``unit`` events, and never moves backwards within a run.

:class:`IdempotentRetry` is the client's transport: a GET or HEAD whose connection the service closed under it
before any response (the service closes idle keep-alive connections) is sent once more on a new connection; a
POST, PATCH or DELETE never is. :meth:`ServiceClient.request` and the event stream honour a 429's
``Retry-After`` for a GET (the service's request-rate limit, :mod:`sweep.service.ratelimit`, and its stream
cap): they wait that long and ask again, at most :data:`RATE_RETRIES` times, each wait at most
:data:`MAX_RETRY_AFTER` seconds; past that, or for another method, the 429 is the error.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx  # (this module is imported only by the commands that talk to a service)

from sweep.errors import InputError, SweepError

__all__ = ["ServiceClient", "ServiceError", "WatchProgress", "IdempotentRetry", "retry_after", "resolve_server",
           "resolve_token", "DEFAULT_SERVER", "RATE_RETRIES", "MAX_RETRY_AFTER"]

DEFAULT_SERVER = "http://127.0.0.1:8750"
RATE_RETRIES = 5  # a GET answered 429 is asked again at most this many times
MAX_RETRY_AFTER = 60.0  # seconds: a longer Retry-After is not waited for (the 429 is the error)
IDEMPOTENT = frozenset({"GET", "HEAD"})


class ServiceError(SweepError):
    """An error response of the service (its problem details' detail), or the service cannot be reached."""

    def __init__(self, message: str, status: int | None = None, problem: dict | None = None):
        super().__init__(message)
        self.status, self.problem = status, problem or {}


def resolve_server(server: str | None) -> str:
    return (server or os.environ.get("SWEEP_SERVER") or DEFAULT_SERVER).rstrip("/")


def resolve_token(token_file: str | None) -> str | None:
    if token_file:
        try:
            return Path(token_file).read_text().strip()
        except OSError as exc:
            raise InputError(f"`--token-file`: cannot read {token_file!r}: {exc.strerror}") from None
    if os.environ.get("SWEEP_TOKEN"):
        return os.environ["SWEEP_TOKEN"].strip()
    if os.environ.get("SWEEP_TOKEN_FILE"):
        try:
            return Path(os.environ["SWEEP_TOKEN_FILE"]).read_text().strip()
        except OSError as exc:
            raise InputError(f"`SWEEP_TOKEN_FILE`: cannot read it: {exc.strerror}") from None
    return None


@dataclass
class WatchProgress:
    """What ``sweep watch`` shows of a campaign: points done of the total, its state and the service's rate.

    Built from the campaign (:meth:`from_campaign`, a late watch: its current progress and the rate
    ``GET /campaigns/{id}`` reports) or from zero (:meth:`from_start`, a replay of the history), then updated
    by :meth:`apply` for each event in order:

    - ``unit``: points done and total from the event, never below what is shown already (events arrive in
      order, so this only guards against a replay mixed with a current value); the rate is the event's
      ``points_per_second``, the service's rate of the run at that commit (none from an older service);
    - ``progress`` (the service recounting the atlas when a run starts): taken as it is, the one place the
      count may go down (``resubmit --retry-failed`` computes the failed points again);
    - ``state`` and ``submitted``: the state; a run starting or ending clears the rate.
    """

    points_done: int
    points_total: int
    state: str
    points_per_second: float | None = None

    @classmethod
    def from_campaign(cls, camp: dict[str, Any]) -> WatchProgress:
        p = camp["progress"]
        rate = p.get("points_per_second") if camp["state"] in ("running", "cancelling") else None
        return cls(p["points_done"], p["points_total"], camp["state"], rate)

    @classmethod
    def from_start(cls, camp: dict[str, Any]) -> WatchProgress:
        return cls(0, camp["progress"]["points_total"], "queued")

    @property
    def key(self) -> tuple[int, int, str]:
        """What a change is (one line of the line mode each): points done, points total, state."""
        return self.points_done, self.points_total, self.state

    @property
    def eta_seconds(self) -> float | None:
        if not self.points_per_second or self.state not in ("running", "cancelling"):
            return None
        return max(self.points_total - self.points_done, 0) / self.points_per_second

    def apply(self, event: dict[str, Any]) -> bool:
        """Update from one event; True if points done, points total or the state changed."""
        before = self.key
        kind, data = event.get("type"), event.get("data") or {}
        if kind in ("state", "submitted") and isinstance(data.get("state"), str):
            if data["state"] != self.state:
                self.points_per_second = None
            self.state = data["state"]
        elif kind == "progress" and "points_done" in data:
            self.points_done = int(data["points_done"])
            self.points_total = int(data.get("points_total", self.points_total))
        elif kind == "unit" and "points_done" in data:
            self.points_total = int(data.get("points_total", self.points_total))
            self.points_done = max(self.points_done, int(data["points_done"]))
            rate = data.get("points_per_second")
            self.points_per_second = float(rate) if isinstance(rate, int | float) and rate > 0 else None
        return self.key != before

    def describe(self) -> str:
        """The state, and while it runs the service's rate and the ETA from it: ``running, 120 pt/s, ETA 0:42``."""
        out = self.state
        if self.points_per_second and self.state in ("running", "cancelling"):
            out += f", {self.points_per_second:,.1f} pt/s"
            eta = self.eta_seconds
            if eta is not None:
                m, sec = divmod(round(eta), 60)
                out += f", ETA {m // 60}:{m % 60:02d}:{sec:02d}" if m >= 60 else f", ETA {m}:{sec:02d}"
        return out

    def line(self, cid: str) -> str:
        """One line of the line mode: ``ID DONE/TOTAL STATE[, RATE pt/s, ETA M:SS]``."""
        return f"{cid} {self.points_done}/{self.points_total} {self.describe()}"


class IdempotentRetry(httpx.HTTPTransport):
    """A transport that sends a GET or HEAD again, once, when the connection closed under it before any response.

    The service closes a connection that sends no request head within its header timeout (20 s) after the
    previous response, and an idle keep-alive connection after 5 s (issue 13: idle sockets are a way down).
    A client idle about that long can send its next request on the connection just as the service closes
    it: "Server disconnected without sending a response" (httpx's RemoteProtocolError). Sending an
    idempotent request again on a new connection is what HTTP clients do then (RFC 9110 §9.2.2); a POST, a
    PATCH or a DELETE is never sent twice (it may have been acted on)."""

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        try:
            return super().handle_request(request)
        except httpx.RemoteProtocolError:
            if request.method not in IDEMPOTENT:
                raise
            return super().handle_request(request)


def retry_after(response) -> float | None:
    """The seconds a 429 asks to wait (its ``Retry-After`` in seconds), None if it names none or too long."""
    try:
        seconds = float(response.headers.get("retry-after", ""))
    except ValueError:
        return None
    return seconds if 0 <= seconds <= MAX_RETRY_AFTER else None


class ServiceClient:
    def __init__(self, server: str, token: str | None = None, timeout: float = 30.0,
                 rate_retries: int = RATE_RETRIES):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server, self.rate_retries = server, rate_retries
        self.http = httpx.Client(base_url=server + "/v1", headers=headers, timeout=timeout,
                                 transport=IdempotentRetry())

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send(self, method: str, path: str, **kw) -> httpx.Response:
        """The response to one request; a GET or HEAD answered 429 is asked again after its ``Retry-After``
        (at most ``rate_retries`` times; the response's ``retried`` extension counts them). httpx's own
        errors propagate."""
        tries = 0
        while True:
            r = self.http.request(method, path, **kw)
            wait = retry_after(r) if r.status_code == 429 and method.upper() in IDEMPOTENT else None
            if wait is None or tries >= self.rate_retries:
                r.extensions["retried"] = tries
                return r
            tries += 1
            time.sleep(max(wait, 0.1))

    def request(self, method: str, path: str, **kw) -> Any:
        """The JSON of the response to one request (:meth:`send`), or :class:`ServiceError` in one line."""
        try:
            r = self.send(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServiceError(f"cannot reach the service at {self.server}: {exc}") from None
        tries = r.extensions["retried"]
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"detail": r.text[:300]}
            detail = problem.get("detail") or problem.get("title") or r.reason_phrase
            again = f" (after {tries} waits for Retry-After)" if tries else ""
            raise ServiceError(f"{r.status_code} {problem.get('title', r.reason_phrase)}: {detail}{again}",
                               r.status_code, problem)
        return r.json() if r.content else None

    def submit(self, spec_path: Path, *, priority: int = 0, idempotency_key: str | None = None) -> dict:
        try:
            body = spec_path.read_bytes()
        except OSError as exc:
            raise InputError(f"`SPEC`: cannot read {os.fspath(spec_path)!r}: {exc.strerror}") from None
        ctype = "application/json" if spec_path.suffix.lower() == ".json" else "application/toml"
        headers = {"Content-Type": ctype}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        return self.request("POST", "/campaigns", content=body, headers=headers, params={"priority": priority})

    def stream_events(self, cid: str, after: int = 0) -> Iterator[dict]:
        """Server-sent events of a campaign until it ends (reconnecting with ``Last-Event-ID`` if dropped)."""
        last, failures, refused = after, 0, 0
        while True:
            try:
                with self.http.stream("GET", f"/campaigns/{cid}/events", params={"after": last},
                                      headers={"Accept": "text/event-stream", "Last-Event-ID": str(last)},
                                      timeout=httpx.Timeout(30.0, read=60.0)) as r:
                    if r.status_code == 429 and refused < self.rate_retries and retry_after(r) is not None:
                        refused += 1  # over the request rate or the stream cap: wait as asked, then again
                        r.read()
                        time.sleep(max(retry_after(r), 0.1))
                        continue
                    if r.status_code >= 400:
                        r.read()
                        self._raise(r)
                    refused = 0
                    failures = 0
                    kind, data = None, []
                    for line in r.iter_lines():
                        if line == "":
                            if kind == "end":
                                return
                            if data:
                                event = json.loads("\n".join(data))
                                last = event["seq"]
                                yield event
                            kind, data = None, []
                        elif line.startswith("event:"):
                            kind = line[6:].strip()
                        elif line.startswith("data:"):
                            data.append(line[5:].strip())
            except httpx.HTTPError as exc:
                failures += 1
                if failures > 5:
                    raise ServiceError(f"lost the event stream of {cid}: {exc}") from None
                time.sleep(min(2 ** failures * 0.25, 5))

    @staticmethod
    def _raise(r) -> None:
        try:
            problem = r.json()
        except ValueError:
            problem = {}
        raise ServiceError(f"{r.status_code} {problem.get('title', '')}: {problem.get('detail', '')}", r.status_code,
                           problem)
