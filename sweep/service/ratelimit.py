"""A request-rate limit per user and per client address, applied before the framework.

Every HTTP request (an event-stream open and a long poll included: each is one request) takes a token from
a bucket: the bucket of the user of its bearer token when the token is valid, else the bucket of the
client's address. A bucket holds at most ``burst`` tokens and refills at ``rate`` tokens a second; a request
that finds it empty is answered 429 (problem+json, as every error of the service) with a ``Retry-After`` of
the whole seconds until the bucket holds a token again (at least 1). :meth:`RateLimit.check` takes the token;
a request without a body is checked, and refused, by the front door's HTTP protocol
(:func:`sweep.service.guard.guarded_protocol`) as soon as its head is parsed, before uvicorn makes a task
for it (the 429 then closes the connection; measured in ``tests/benchmarks/bench_refusal_cost.py``); a
request with a body (whose refusal must not close the connection before the body is read) is checked by
:class:`RateLimit` as the ASGI layer between the front door (:class:`sweep.service.guard.Guard`) and the
application, which skips a request the protocol has admitted (``scope["sweep.admitted"]``): one token per
request either way, and a refused request meets nothing of FastAPI (its routing, validation,
dependencies, error middleware and telemetry hooks). The user is found the way the service's fast path
finds it (the token's hash among the active tokens, re-read only when the database changed): the
limiter's own work for a refusal is a hash and a dictionary lookup, never a route.

A refusal is sent :data:`REFUSAL_HOLD` seconds after the request (its ``Retry-After`` counted from then):
an HTTP/1.1 connection carries one request at a time, so a client that asks again at once, on the same
connection or on a new one, gets at most one refusal a second per connection it holds, and the
connections are capped by the front door (``max_connections``). Without the hold, a client refused at
once could send refusals as fast as its own core allows: measured with one user's hundred would-be event
streams, about 570 refusals a second (each a new connection), which took 0.46 of the service's core.

No request is exempt, ``GET /v1/health`` from a loopback address included: on a shared machine every local
account is a loopback client, so an exempt ``/health`` would be an unlimited way in for any of them (it
queries the database). A health probe at the default rate never meets the limit, and a probe with a token
has its user's bucket, which nobody else can drain; an unauthenticated probe shares its address's bucket
with every other unauthenticated client of that address (behind a proxy: everyone the proxy forwards).

The buckets are bounded (:class:`TokenBuckets`): a bucket that has refilled is the same as a new one and is
dropped, and past ``max_keys`` buckets of a kind the least recently used is dropped (at worst that gives one
of many addresses a fresh bucket; the memory stays bounded whatever the number of addresses). An address
bucket is that of the client's network as far as one client can choose its address: every loopback
address of IPv4 (any local account can send from any of 127.0.0.0/8) is one bucket, and an IPv6 address
counts by its /64. The address is the socket's peer, never ``X-Forwarded-For``: uvicorn takes that header
from any connection from 127.0.0.1, and every local account can send it.
"""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import json
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["TokenBuckets", "RateLimit", "address_key", "MAX_BUCKETS", "REFUSAL_HOLD", "ADMITTED"]

MAX_BUCKETS = 4096  # buckets of each kind (users, addresses) kept at most
REFUSAL_HOLD = 1.0  # seconds a refused request waits for its 429
ADMITTED = "sweep.admitted"  # in a request's scope: the front door's protocol took its token


class TokenBuckets:
    """Token buckets by key: ``take(key)`` is 0.0 when the request may go, else the seconds until it may.

    Each bucket is (tokens, time of the last take), in least-recently-used order; on every take the
    oldest buckets that have refilled to ``burst`` are dropped (lossless: a full bucket is a new one), and
    the oldest past ``max_keys`` are dropped whatever their level.
    """

    def __init__(self, rate: float, burst: int, max_keys: int = MAX_BUCKETS,
                 clock: Callable[[], float] = time.monotonic):
        if not rate > 0 or burst < 1 or max_keys < 1:
            raise ValueError("rate > 0, burst >= 1 and max_keys >= 1")
        self.rate, self.burst, self.max_keys, self.clock = float(rate), float(burst), max_keys, clock
        self.full_after = self.burst / self.rate  # seconds: an untouched bucket is full again after this
        self._buckets: OrderedDict[Hashable, tuple[float, float]] = OrderedDict()

    def take(self, key: Hashable) -> float:
        now = self.clock()
        buckets = self._buckets
        old = buckets.pop(key, None)
        if old is None:
            tokens = self.burst
        else:
            tokens = min(self.burst, old[0] + (now - old[1]) * self.rate)
        if tokens >= 1.0:
            buckets[key] = (tokens - 1.0, now)
            wait = 0.0
        else:
            buckets[key] = (tokens, now)
            wait = (1.0 - tokens) / self.rate
        while buckets:  # the refilled (idle) and the surplus buckets, oldest first
            oldest, (_, t) = next(iter(buckets.items()))
            if len(buckets) > self.max_keys or now - t >= self.full_after:
                del buckets[oldest]
            else:
                break
        return wait

    def __len__(self) -> int:
        return len(self._buckets)


@functools.lru_cache(maxsize=MAX_BUCKETS)
def address_key(address: str) -> str:
    """The bucket of a client address: 127.0.0.0/8 as one, IPv6 by its /64, any other IPv4 address itself."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return address[:100]
    if ip.version == 6 and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    if ip.version == 4:
        return "127.0.0.0/8" if ip.is_loopback else str(ip)
    return "::1" if ip.is_loopback else str(ipaddress.ip_network(f"{ip}/64", strict=False))


class RateLimit:
    """ASGI layer: a request over its bucket's rate gets 429 before the application sees it (module docstring).

    ``identify(authorization)`` is the user name of a valid token (None: no token, or not a valid one,
    and the request counts against its client address)."""

    def __init__(self, app, *, rate: float, burst: int, identify: Callable[[str | None], str | None],
                 max_keys: int = MAX_BUCKETS, hold: float = REFUSAL_HOLD, clock: Callable[[], float] = time.monotonic):
        self.app, self.identify, self.hold = app, identify, hold
        self.users = TokenBuckets(rate, burst, max_keys, clock)
        self.addresses = TokenBuckets(rate, burst, max_keys, clock)
        self.rate, self.burst = rate, burst

    def check(self, authorization: str | None, peer: tuple | None, path: str = "") -> tuple[int, bytes] | None:
        """Take a token for one request: None if it may go, else (Retry-After seconds, the 429's body).

        ``peer`` is the socket's peer (host, port); the request counts against its user when
        ``authorization`` is a valid token, else against the peer's address (:func:`address_key`). The
        Retry-After is counted from the end of the refusal's hold."""
        try:
            user = self.identify(authorization)
        except Exception:  # the database not open yet (start-up), or gone: count it by address
            user = None
        if user is not None:
            wait, who = self.users.take(user), f"user {user}"
        else:
            address = address_key(peer[0]) if peer else "unknown"
            wait, who = self.addresses.take(address), f"address {address}"
        if wait <= 0.0:
            return None
        retry = max(1, math.ceil(wait - self.hold))
        detail = (f"{who[:120]} is over the request rate of {self.rate:g} a second (bursts of {self.burst}); "
                  f"retry after {retry} s")
        return retry, json.dumps({"type": "https://sweep.invalid/problems/rate-limit", "title": "Too many requests",
                                  "status": 429, "detail": detail, "instance": path[:200]}).encode()

    async def __call__(self, scope: dict[str, Any], receive, send) -> None:
        if scope["type"] != "http" or scope.get(ADMITTED):  # the front door's protocol took its token already
            await self.app(scope, receive, send)
            return
        auth = None
        for k, v in scope["headers"]:
            if k == b"authorization":
                auth = v.decode("latin-1")
                break
        # the socket's peer (sweep.service.guard), not `client`: uvicorn takes that from X-Forwarded-For on a
        # connection from 127.0.0.1, which any local account can send
        refused = self.check(auth, scope.get("sweep.peer") or scope.get("client"), scope.get("path", ""))
        if refused is None:
            await self.app(scope, receive, send)
            return
        await asyncio.sleep(self.hold)
        retry, body = refused
        await send({"type": "http.response.start", "status": 429,
                    "headers": [(b"content-type", b"application/problem+json"),
                                (b"content-length", b"%d" % len(body)), (b"retry-after", b"%d" % retry)]})
        await send({"type": "http.response.body", "body": body})
