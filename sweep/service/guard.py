"""The service's perimeter: what a request meets before any route, and what the service keeps to itself.

- :func:`guarded_protocol`: the HTTP protocol (uvicorn's httptools one) with the limits uvicorn lacks.
  A request head (request line and headers) must arrive whole within ``header_timeout`` seconds of the
  connection or of the previous response, and fit in ``max_header_bytes`` (else 431 and a close) with a
  request line of at most ``max_request_line`` bytes (414); a connection idle past that is closed (408
  if it had sent part of a head). Past ``max_connections`` open connections (those in their TLS
  handshake included), the one that has waited longest for a request head or for the end of its
  handshake is closed to make room, and a new one is refused (503 and a close; a close during the
  handshake) only when every connection is in a request. uvicorn itself only times out a keep-alive connection after a
  response, has no limit on the head with httptools, and its ``limit_concurrency`` answers 503 only to
  a connection that sends a request: idle sockets were never closed. A request body must arrive whole
  within ``body_timeout`` seconds of its head (else 408 and a close: uvicorn waits for a slow body
  forever). With a request-rate limit (``Limits.rate_limit``, :mod:`sweep.service.ratelimit`), a request
  without a body takes its token as soon as its head is parsed; a refused one is answered 429 after the
  limit's hold and its connection closed, before uvicorn has made a task or a cycle for it (a request
  pipelined behind it is never answered). An event stream's open (a GET of a path ending in ``/events``
  with ``Accept: text/event-stream``) by a user who already holds their cap of streams is refused the same
  way, after its token is taken (``Limits.stream_refusal``: the route's own rule and body,
  :class:`sweep.service.streams.EventStreams`), so a client that asks again at once is held too.
- :func:`serve`: uvicorn with that protocol, and a TLS handshake (``--tls-cert``) that must end within
  ``handshake_timeout`` seconds and counts towards ``max_connections`` from the moment the connection
  is accepted (asyncio's own TLS server hands a connection to the HTTP protocol only once its handshake
  is done, so a flood of silent handshakes was never counted).
- :class:`Guard`: an ASGI wrapper around the application. While the service is open (no token was ever
  added) it refuses a ``Host`` that is not the bound address (DNS rebinding: a web page whose name
  resolves to 127.0.0.1) and a cross-site ``Origin`` on requests that change something (a web page
  posting to the loopback port). Always, a body must say it is JSON or TOML (``Content-Type``), which a
  page cannot send across origins without the browser asking first. An exception that escapes the
  application is logged as one line (never a traceback a user can trigger at will).
- :func:`public_message`: a failure message without the server's absolute paths, pids and host name.
- :func:`private_state`: the state directory and its files readable by the service's account only.
- :func:`log_handler`: ``service.log``, rotated, private, with tracebacks cut short.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import logging.handlers
import os
import re
import socket
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["Limits", "guarded_protocol", "serve", "Guard", "public_message", "private_state", "log_handler",
           "raise_fd_limit", "BODY_TYPES"]

log = logging.getLogger("sweep.service")

# the media types a body may have (the spec as JSON or TOML; PATCH takes JSON)
BODY_TYPES = ("application/json", "application/toml", "text/toml", "text/x-toml")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class Limits:
    """The front door's limits (see the module docstring); defaults in :class:`sweep.service.config.ServiceConfig`."""

    def __init__(self, header_timeout: float = 20.0, max_header_bytes: int = 32 * 1024,
                 max_request_line: int = 8 * 1024, max_connections: int = 512, body_timeout: float = 30.0,
                 handshake_timeout: float = 10.0, rate_limit: Any = None, stream_refusal: Any = None):
        self.header_timeout, self.body_timeout, self.handshake_timeout = header_timeout, body_timeout, \
            handshake_timeout
        self.max_header_bytes = max_header_bytes
        self.max_request_line = max_request_line
        self.max_connections = max_connections
        # a sweep.service.ratelimit.RateLimit whose refusals of requests without a body are sent by the protocol
        self.rate_limit = rate_limit
        # stream_refusal(authorization, path): (Retry-After, the 429's body) for an event stream's open over its
        # user's cap, else None; sent by the protocol like a rate-limit refusal (held, then a close)
        self.stream_refusal = stream_refusal


def _raw_response(status: int, reason: str, detail: str) -> bytes:
    body = json.dumps({"type": f"https://sweep.invalid/problems/{reason.lower().replace(' ', '-')}",
                       "title": reason, "status": status, "detail": detail}).encode()
    return _raw_problem(status, reason, body)


def _raw_problem(status: int, reason: str, body: bytes, extra: bytes = b"") -> bytes:
    return (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/problem+json\r\n"
            f"content-length: {len(body)}\r\n").encode() + extra + b"connection: close\r\n\r\n" + body


_HELD = (429, "Too Many Requests", "")  # a request refused by the rate limit, its 429 on hold


class _Door:
    """What ``max_connections`` counts, for one server (one event loop: no lock needed): uvicorn's set of HTTP
    connections and the connections still in their TLS handshake, with the ones that wait (for a request
    head, or for the end of the handshake) oldest first."""

    def __init__(self, limits: Limits):
        self.limits = limits
        self.connections: set[Any] = set()  # uvicorn's server_state.connections, once a protocol exists
        self.waiting: OrderedDict[Any, float] = OrderedDict()  # HTTP protocols waiting for a request head
        self.handshaking: OrderedDict[Any, float] = OrderedDict()  # TLS protocols in their handshake

    def over(self) -> bool:
        return len(self.connections) + len(self.handshaking) > self.limits.max_connections

    def close_longest_waiting(self) -> bool:
        """Close the connection that has waited longest (for a head or a handshake); False if none waits."""
        head = next(iter(self.waiting.items()), None)
        shake = next(iter(self.handshaking.items()), None)
        if head is None and shake is None:
            return False
        if shake is None or (head is not None and head[1] <= shake[1]):
            head[0]._close_waiting()
        else:
            self.handshaking.pop(shake[0])
            shake[0].raw.abort()  # its handshake fails (see _tls_gate)
        return True


def _tls_gate(loop: asyncio.AbstractEventLoop, make_http: Callable[[], Any], context, door: _Door, timeout: float):
    """The protocol of an accepted TCP connection of a TLS server: the loop's own TLS protocol (what its TLS
    server would make), counted by the door from the accept, not from the end of the handshake.

    It makes room under the cap as an HTTP connection does (possibly closing itself when every other
    connection is in a request), and leaves the door's handshakes when the handshake ends (the HTTP
    protocol's ``connection_made``, see :func:`guarded_protocol`) or the connection is lost (a failed,
    timed-out or evicted handshake)."""
    http = make_http()
    gate = _gate_class(loop)(loop, http, context, None, server_side=True, ssl_handshake_timeout=timeout)
    gate.door, gate.raw, gate._app_protocol_ref, http._gate = door, None, http, gate
    return gate


@functools.cache
def _gate_class_for(base: type) -> type:
    class Gate(base):
        def connection_made(self, transport) -> None:
            self.raw = transport
            door = self.door
            door.connections = self._app_protocol_ref.connections
            door.handshaking[self] = time.monotonic()
            if door.over():
                door.close_longest_waiting()  # possibly this one
            super().connection_made(transport)

        def connection_lost(self, exc) -> None:
            self.door.handshaking.pop(self, None)
            super().connection_lost(exc)

    return Gate


def _gate_class(loop: asyncio.AbstractEventLoop) -> type:
    """:func:`_tls_gate`'s class over the TLS protocol the loop's own TLS servers use (uvloop has its own)."""
    try:
        import uvloop
        from uvloop.loop import SSLProtocol as UvSSLProtocol
    except ImportError:
        uvloop = None
    if uvloop is not None and isinstance(loop, uvloop.Loop):
        return _gate_class_for(UvSSLProtocol)
    from asyncio.sslproto import SSLProtocol

    return _gate_class_for(SSLProtocol)


def guarded_protocol(limits: Limits) -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol with ``limits`` (a class for ``uvicorn.run(http=...)``; its ``door`` is
    what :func:`serve` shares with the TLS handshakes)."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from sweep.service.ratelimit import ADMITTED, REFUSAL_HOLD

    door = _Door(limits)
    waiting = door.waiting  # connections waiting for a request head, oldest first
    rate_limit, stream_refusal = limits.rate_limit, limits.stream_refusal
    early = rate_limit is not None or stream_refusal is not None
    hold = REFUSAL_HOLD if rate_limit is None else rate_limit.hold

    class GuardedHttpToolsProtocol(HttpToolsProtocol):
        _head_timer = None
        _body_timer = None
        _in_body = False
        _head_bytes = 0
        _too_big: tuple[int, str, str] | None = None
        _gate = None  # a TLS connection's protocol (counted, and admitted, by the door since its accept)

        def connection_made(self, transport) -> None:
            door.connections = self.connections
            if self._gate is not None:  # its handshake is done: out of the door's handshakes, into uvicorn's set
                door.handshaking.pop(self._gate, None)
            super().connection_made(transport)
            if self._gate is None and door.over() and not door.close_longest_waiting():
                # every other connection is in a request: refuse this one
                transport.write(_raw_response(503, "Service Unavailable",
                                              f"over {limits.max_connections} open connections"))
                transport.close()
                self.connections.discard(self)
                return
            self._await_head()

        def _await_head(self) -> None:
            self._head_bytes = 0
            waiting[self] = time.monotonic()
            self._head_timer = self.loop.call_later(limits.header_timeout, self._head_timeout)

        def _head_done(self) -> None:
            waiting.pop(self, None)
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _close_waiting(self) -> None:
            self._head_done()
            if not self.transport.is_closing():
                self.transport.close()

        def _head_timeout(self) -> None:
            self._head_timer = None
            waiting.pop(self, None)
            if self.transport.is_closing():
                return
            if self._head_bytes:
                self.transport.write(_raw_response(408, "Request Timeout", f"the request head did not arrive "
                                                                           f"within {limits.header_timeout:g} s"))
            self.transport.close()

        def _refuse(self, status: int, reason: str, detail: str) -> None:
            self._head_done()
            self.transport.write(_raw_response(status, reason, detail))
            self.transport.close()

        def _body_timeout(self) -> None:
            self._body_timer = None
            if not self._in_body or self.transport.is_closing():
                return
            self._in_body = False
            cycle = self.cycle
            if cycle is not None and not cycle.response_started:
                self.transport.write(_raw_response(408, "Request Timeout", f"the request body did not arrive "
                                                                           f"within {limits.body_timeout:g} s"))
            if cycle is not None:  # the application's next receive() says the client is gone
                cycle.disconnected = True
                cycle.message_event.set()
            self.transport.close()

        def _body_done(self) -> None:
            self._in_body = False
            if self._body_timer is not None:
                self._body_timer.cancel()
                self._body_timer = None

        def data_received(self, data: bytes) -> None:
            if self._head_timer is None and self._too_big is None:
                super().data_received(data)
                # a head whose body is still to come (most requests arrive whole: no timer for them)
                if self._in_body and self._body_timer is None and not self.transport.is_closing():
                    self._body_timer = self.loop.call_later(limits.body_timeout, self._body_timeout)
                return
            self._head_bytes += len(data)
            super().data_received(data)
            if self.transport.is_closing():
                return
            if self._too_big is None and self._head_timer is not None:  # still in the head: too long already?
                self._too_big = self._over(len(getattr(self, "url", b"")), self._head_bytes)
            if self._too_big is _HELD:
                return
            if self._too_big is not None:
                self._refuse(*self._too_big)
            elif self._in_body and self._body_timer is None:
                self._body_timer = self.loop.call_later(limits.body_timeout, self._body_timeout)

        @staticmethod
        def _over(line: int, head: int) -> tuple[int, str, str] | None:
            if line > limits.max_request_line:
                return 414, "URI Too Long", f"the request line is over {limits.max_request_line} bytes"
            if head > limits.max_header_bytes:
                return 431, "Request Header Fields Too Large", f"the request head is over " \
                                                               f"{limits.max_header_bytes} bytes"
            return None

        def on_headers_complete(self) -> None:
            if self._too_big is _HELD:  # a request pipelined behind a refused one: the connection closes
                return
            self._head_done()
            # a head that arrived in one read: measured here (the request never reaches the application)
            head = len(self.url) + sum(len(k) + len(v) + 4 for k, v in self.headers)
            self._too_big = self._over(len(self.url), head)
            if self._too_big is None and early and self._refused_early():
                return
            if self._too_big is None:
                self._in_body = True  # until on_message_complete (in this read, for a request without a body)
                # the socket's peer, which uvicorn's proxy-headers middleware leaves alone (it rewrites
                # `client` from an X-Forwarded-For that any local account can send): the rate limit's address
                self.scope["sweep.peer"] = self.client
                super().on_headers_complete()

        def _refused_early(self) -> bool:
            """Take the request's token from the rate limit here, before a task exists, and refuse an event
            stream's open over its user's cap; True if the request is refused (its 429 then goes out after
            the limit's hold, and the connection closes). A request with a body, or pipelined behind one in
            progress, is left to the limit's ASGI layer and to the route (a close with its body unread could
            reset the connection before the client reads the 429)."""
            auth = accept = None
            for k, v in self.headers:
                if k == b"content-length" and v.strip() not in (b"", b"0") or k == b"transfer-encoding":
                    return False
                if k == b"authorization" and auth is None:
                    auth = v.decode("latin-1")
                elif k == b"accept":
                    accept = v
            if self.cycle is not None and not self.cycle.response_complete:
                return False
            path = self.url.split(b"?", 1)[0].decode("latin-1")
            refused = None
            if rate_limit is not None:
                refused = rate_limit.check(auth, self.client, path)
                self.scope[ADMITTED] = True
            if refused is None and stream_refusal is not None and accept is not None and \
                    b"text/event-stream" in accept and path.endswith("/events") and \
                    self.parser.get_method() == b"GET":
                try:
                    refused = stream_refusal(auth, path)
                except Exception:  # the route answers (and logs) it
                    refused = None
            if refused is None:
                return False
            self._too_big = _HELD
            self.transport.pause_reading()
            retry, body = refused
            self.loop.call_later(hold, self._send_held, _raw_problem(
                429, "Too Many Requests", body, b"retry-after: %d\r\n" % retry))
            return True

        def _send_held(self, response: bytes) -> None:
            if not self.transport.is_closing():
                self.transport.write(response)
                self.transport.close()

        def on_body(self, body: bytes) -> None:
            if self._too_big is None:
                super().on_body(body)

        def on_message_complete(self) -> None:
            self._body_done()
            if self._too_big is None:
                super().on_message_complete()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and not self.pipeline and self._head_timer is None:
                self._await_head()

        def connection_lost(self, exc) -> None:
            self._head_done()
            self._body_done()
            super().connection_lost(exc)

    GuardedHttpToolsProtocol.door = door
    return GuardedHttpToolsProtocol


def serve(app, limits: Limits, **options: Any) -> None:
    """``uvicorn.run(app, **options)`` with :func:`guarded_protocol` and guarded TLS handshakes.

    uvicorn gives the event loop no handshake timeout (asyncio's default is 60 s) and cannot be told
    one, and asyncio's TLS server shows a connection to the HTTP protocol only once its handshake is
    done. The loop made here serves every TLS server it creates as a plain TCP server whose protocol
    (:func:`_tls_gate`: the loop's own TLS protocol, with the handshake bounded by
    ``limits.handshake_timeout``) is counted from the accept and makes room for itself under
    ``limits.max_connections`` as an HTTP connection does."""
    import sys

    import uvicorn

    protocol = guarded_protocol(limits)

    class GuardedConfig(uvicorn.Config):
        def get_loop_factory(self):
            base = super().get_loop_factory()
            return None if base is None else _tls_gated(base, protocol.door, limits.handshake_timeout)

    server = uvicorn.Server(GuardedConfig(app, http=protocol, **options))
    server.run()
    if not server.started:
        sys.exit(3)  # uvicorn's STARTUP_FAILURE


def _tls_gated(loop_factory: Callable[[], asyncio.AbstractEventLoop], door: _Door, timeout: float):
    def factory() -> asyncio.AbstractEventLoop:
        loop = loop_factory()
        create_server = loop.create_server

        async def gated_create_server(protocol_factory, *args, **kw):
            context = kw.pop("ssl", None)
            if context is None:
                return await create_server(protocol_factory, *args, **kw)
            kw.pop("ssl_handshake_timeout", None)
            return await create_server(lambda: _tls_gate(loop, protocol_factory, context, door, timeout), *args,
                                       **kw)

        loop.create_server = gated_create_server
        return loop

    return factory


def raise_fd_limit(target: int = 65536) -> int:
    """Raise the soft limit on open files towards the hard one (at most ``target``); returns the soft limit."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(target, hard) if hard != resource.RLIM_INFINITY else target
    if want > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    return soft


# ---------------------------------------------------------------- the ASGI wrapper
def _split_host(value: str) -> tuple[str, int | None]:
    value = value.strip().lower()
    if value.startswith("["):  # [::1]:8750
        host, _, rest = value[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    else:
        host, _, port = value.rpartition(":") if value.count(":") == 1 else (value, "", "")
    if port and not port.isdigit():
        return host, -1
    return host, int(port) if port else None


class Guard:
    """The ASGI application seen by the server: checks, then ``app`` (see the module docstring).

    ``open_mode()`` says whether the service is open (no token ever added); ``host``/``port`` are the
    bound address.
    """

    def __init__(self, app, host: str, port: int, open_mode: Callable[[], bool]):
        self.app, self.port, self._open_mode, self._closed = app, port, open_mode, False
        self.hosts = {"127.0.0.1", "localhost", "::1", host.lower().strip("[]")}

    def open_mode(self) -> bool:
        if self._closed:
            return False
        try:
            is_open = self._open_mode()
        except Exception:  # before the database is open (start-up): treat as open, the strict case
            return True
        self._closed = not is_open  # once a token was added the service never becomes open again
        return is_open

    def host_ok(self, value: str | None, bound: int | None = None) -> bool:
        """``value`` names this service: a loopback or the bound host, and the bound port (``bound``: the port
        the server socket really has, for a service started with ``--port 0``)."""
        if not value:
            return False
        host, port = _split_host(value)
        expected = self.port or bound
        return host in self.hosts and (port is None or not expected or port == expected)

    def origin_ok(self, value: str, bound: int | None = None) -> bool:
        scheme, sep, rest = value.partition("://")
        return bool(sep) and scheme in ("http", "https") and self.host_ok(rest, bound)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers: dict[bytes, bytes] = {}
        for k, v in scope["headers"]:
            headers.setdefault(k, v)
        method = scope["method"]
        problem = None
        if self.open_mode():
            host = headers.get(b"host", b"").decode("latin-1")
            bound = (scope.get("server") or (None, None))[1]
            if not self.host_ok(host, bound):
                problem = (421, "Misdirected request", f"`Host` {host[:100]!r} is not this service's address (while "
                           f"no token exists the service answers only to its loopback address)")
            elif method not in SAFE_METHODS:
                origin = headers.get(b"origin")
                site = headers.get(b"sec-fetch-site", b"").decode("latin-1")
                if (origin is not None and not self.origin_ok(origin.decode("latin-1"), bound)) or \
                        site in ("cross-site", "same-site"):
                    problem = (403, "Forbidden", "a cross-site request to an open service (no token exists)")
        if problem is None:
            length = headers.get(b"content-length")
            has_body = b"transfer-encoding" in headers or (length is not None and length.strip() not in (b"", b"0"))
            kind = headers.get(b"content-type", b"").decode("latin-1").split(";")[0].strip().lower()
            if has_body and not (kind in BODY_TYPES or (kind.startswith("application/") and kind.endswith("+json"))):
                problem = (415, "Unsupported media type", f"a body must be sent as application/json or "
                           f"application/toml (got {kind[:100] or 'no Content-Type'!r})")
        if problem is not None:
            await self._answer(scope, send, *problem)
            return
        started = False

        async def tracked(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked)
        except Exception as exc:
            log.error("error on %s %s: %s", method, scope.get("path", "")[:200], one_line(exc))
            if not started:
                await self._answer(scope, send, 500, "Internal server error", type(exc).__name__)

    @staticmethod
    async def _answer(scope, send, status: int, title: str, detail: str) -> None:
        body = json.dumps({"type": f"https://sweep.invalid/problems/{title.lower().replace(' ', '-')}",
                           "title": title, "status": status, "detail": detail,
                           "instance": scope.get("path", "")[:200]}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/problem+json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


def one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` on one line, cut at ``limit`` characters."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[:limit] + "..."


# ---------------------------------------------------------------- messages users see
_PID = re.compile(r"\b(process|pid)[ =:#]*\d+\b", re.IGNORECASE)
_HOST = re.compile(r"\bon host \S+")
_ABSPATH = re.compile(r"(?<![\w.:/])(?:file://)?/(?:[^\s'\"/:,;()]+/)+([^\s'\"/:,;()]+)")


def public_message(text: str | None, *roots: str | os.PathLike) -> str | None:
    """``text`` without absolute server paths (an atlas keeps its own name), pids and the host name."""
    if text is None:
        return None
    for root in sorted((os.fspath(r) for r in roots if r), key=len, reverse=True):
        text = text.replace(root.rstrip("/") + "/", "")
    text = _ABSPATH.sub(lambda m: m.group(1), text)
    text = _HOST.sub("on a host", text)
    text = _PID.sub(lambda m: "a process" if m.group(1).lower() == "process" else "pid", text)
    host = socket.gethostname()
    if len(host) > 2:
        text = text.replace(host, "<host>")
    return text


# ---------------------------------------------------------------- files
def private_state(state_dir: Path, *paths: Path) -> None:
    """Files the service makes from now on readable by its account only (umask 077); ``state_dir`` and
    ``paths`` (directories 0700, files 0600) made so if they exist."""
    os.umask(0o077)
    for p in (state_dir, *paths):
        try:
            os.chmod(p, 0o700 if p.is_dir() else 0o600)
        except FileNotFoundError:
            pass


class _ShortTracebacks(logging.Formatter):
    """A formatter that keeps the last ``frames`` lines of a traceback (a RecursionError's is thousands)."""

    def __init__(self, fmt: str, lines: int = 30):
        super().__init__(fmt)
        self.lines = lines

    def formatException(self, ei) -> str:  # noqa: N802 (logging's name)
        out = traceback.format_exception(*ei)
        text = "".join(out).rstrip("\n").splitlines()
        if len(text) > self.lines:
            text = [text[0], f"  ... {len(text) - self.lines} lines cut ...", *text[-self.lines + 1:]]
        return "\n".join(text)


def log_handler(path: Path, max_bytes: int = 10 * 1024 * 1024, backups: int = 5) -> logging.Handler:
    """``service.log``: rotated at ``max_bytes`` (``backups`` old files kept), mode 0600, short tracebacks."""
    handler = logging.handlers.RotatingFileHandler(path, maxBytes=max_bytes, backupCount=backups)
    os.chmod(path, 0o600)
    handler.setFormatter(_ShortTracebacks("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    return handler


def short_formatter() -> logging.Formatter:
    return _ShortTracebacks("%(asctime)s %(levelname)s %(name)s: %(message)s")
