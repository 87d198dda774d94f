"""The front door after the head (issue: `sweep serve` on a shared machine): a slow request body and a slow
TLS handshake are bounded, event pages are bounded by bytes as well as by count, and `--behind-tls-proxy`.

Every test runs against a real `sweep serve` subprocess over real sockets, bound to port 0 of 127.0.0.1
(one bounded test binds this host's own interface address, see below); every probe is bounded in count and
time. The TLS service has no cluster (a scheduler address nobody listens on: it answers "degraded").
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from tests.ports import refused_port, uvicorn_port
from tests.test_service_security_perimeter import _self_signed
from tests.test_service_support import (
    Service,
    add_token,
    child_env,
    stop_process,
    sweep,
    tiny_spec,
)

BODY_TIMEOUT = 2.0  # seconds, given to the services below
HANDSHAKE_TIMEOUT = 2.0
HEADER_TIMEOUT = 60.0  # far longer: a close within the bounds above is theirs, not the head's


class TlsService:
    """`sweep serve --tls-cert ... --port 0` (no cluster); ``port`` read from uvicorn's start-up line."""

    def __init__(self, tmp: Path, *args: str):
        self.state = tmp / "state"
        self.cert, self.key = _self_signed(tmp)
        self.log_path = tmp / "serve.log"
        self.args = args

    def __enter__(self) -> TlsService:
        self._held = contextlib.ExitStack()
        dead = self._held.enter_context(refused_port())  # a scheduler address where nothing answers
        log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "sweep.cli", "serve", "--state", os.fspath(self.state),
                                      "--port", "0", "--tls-cert", os.fspath(self.cert), "--tls-key",
                                      os.fspath(self.key), "--scheduler", f"tls://127.0.0.1:{dead}",
                                      *self.args], stdout=log, stderr=subprocess.STDOUT, env=child_env(),
                                     start_new_session=True)
        log.close()
        t0 = time.monotonic()
        while True:
            assert self.proc.poll() is None, self.log_path.read_text()[-3000:]
            assert time.monotonic() - t0 < 180, "no TLS service after 180 s"
            self.port = uvicorn_port(self.log_path.read_text(), scheme="https")
            if self.port is not None:
                try:
                    httpx.get(f"https://127.0.0.1:{self.port}/v1/health", verify=self.context(), timeout=5)
                    return self
                except httpx.HTTPError:
                    pass
            time.sleep(0.3)

    def __exit__(self, *exc) -> None:
        stop_process(self.proc)
        self._held.close()

    def context(self) -> ssl.SSLContext:
        return ssl.create_default_context(cafile=os.fspath(self.cert))

    def tls_socket(self, timeout: float = 30) -> ssl.SSLSocket:
        raw = socket.create_connection(("127.0.0.1", self.port), timeout=timeout)
        return self.context().wrap_socket(raw, server_hostname="127.0.0.1")


@pytest.fixture(scope="module")
def tls_svc(tmp_path_factory):
    with TlsService(tmp_path_factory.mktemp("door"), "--body-timeout", str(BODY_TIMEOUT), "--handshake-timeout",
                    str(HANDSHAKE_TIMEOUT), "--header-timeout", str(HEADER_TIMEOUT)) as svc:
        yield svc


def _closed_within(s: socket.socket, bound: float) -> tuple[bytes, float]:
    """What the server sends until it closes ``s``, and when it closed it (at most ``bound`` s of waiting)."""
    t0, out = time.monotonic(), b""
    s.settimeout(bound)
    with contextlib.suppress(ConnectionResetError, ssl.SSLError):
        while chunk := s.recv(65536):
            out += chunk
    return out, time.monotonic() - t0


def test_a_silent_or_partial_tls_handshake_is_closed(tls_svc):
    # five connections that never start the handshake and one that sends part of a ClientHello: each closed
    # by the server within the handshake bound (asyncio's default was 60 s; the head's timer never starts)
    hello_part = bytes.fromhex("16030100c8010000c40303") + b"\x00" * 8
    sockets = [socket.create_connection(("127.0.0.1", tls_svc.port), timeout=30) for _ in range(5)]
    sockets[-1].sendall(hello_part)
    try:
        for s in sockets:
            data, took = _closed_within(s, 30)
            assert data == b"", data[:200]
            assert took < HANDSHAKE_TIMEOUT + 10, f"a stalled handshake was closed only after {took:.1f} s"
    finally:
        for s in sockets:
            s.close()
    # the service still answers a real client
    assert httpx.get(f"https://127.0.0.1:{tls_svc.port}/v1/health", verify=tls_svc.context(),
                     timeout=30).status_code == 200


def _post_head(port: int, length: int) -> bytes:
    return (f"POST /v1/campaigns HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {length}\r\n\r\n").encode()


def test_a_slow_body_gets_408_and_a_close(tls_svc):
    # a body that stops after 10 of 1,000 bytes
    with tls_svc.tls_socket() as s:
        t0 = time.monotonic()
        s.sendall(_post_head(tls_svc.port, 1000) + b'{"lattice"')
        data, _ = _closed_within(s, 30)
        took = time.monotonic() - t0
    assert data.startswith(b"HTTP/1.1 408 "), data[:300]
    assert b"body" in data and b"connection: close" in data.lower()
    assert BODY_TIMEOUT - 0.5 < took < BODY_TIMEOUT + 10, took
    # a body dripped a byte every 0.25 s (never idle for long): bounded as a whole, not per read
    with tls_svc.tls_socket() as s:
        s.sendall(_post_head(tls_svc.port, 1000))
        t0, data = time.monotonic(), b""
        s.settimeout(0.25)
        for _ in range(200):  # at most 50 s and 200 bytes
            try:
                s.sendall(b" ")
                data += s.recv(65536)
                if data:
                    break
            except TimeoutError:
                continue
            except (ConnectionResetError, BrokenPipeError, ssl.SSLError):
                break
        took = time.monotonic() - t0
    assert data.startswith(b"HTTP/1.1 408 "), data[:300]
    assert took < BODY_TIMEOUT + 10, took
    # a body that arrives in time, in pieces, is read and answered (an empty spec: 422 naming the fields)
    with tls_svc.tls_socket() as s:
        s.sendall(_post_head(tls_svc.port, 2) + b"{")
        time.sleep(0.2)
        s.sendall(b"}")
        data = s.recv(65536)
    assert data.startswith(b"HTTP/1.1 422 "), data[:300]
    # and the service answers others meanwhile
    assert httpx.get(f"https://127.0.0.1:{tls_svc.port}/v1/health", verify=tls_svc.context(),
                     timeout=30).status_code == 200


def test_a_slow_body_over_plain_http(tmp_path, dead_port):
    """The same bound without TLS (the path of every loopback service)."""
    svc = Service(tmp_path / "state", "--scheduler", f"tcp://127.0.0.1:{dead_port}", "--body-timeout",
                  str(BODY_TIMEOUT), "--header-timeout", str(HEADER_TIMEOUT))
    try:
        svc.start(connected=False, timeout=180)
        with socket.create_connection(("127.0.0.1", svc.port), timeout=30) as s:
            s.sendall(_post_head(svc.port, 500) + b"{")
            data, took = _closed_within(s, 30)
        assert data.startswith(b"HTTP/1.1 408 "), data[:300]
        assert took < BODY_TIMEOUT + 10, took
        assert httpx.get(svc.url + "/v1/health", timeout=30).status_code == 200
        assert "Traceback" not in svc.log()
    finally:
        svc.stop()


# ---------------------------------------------------------------- event pages bounded by bytes
PAGE_MAX_BYTES = 1500


def test_event_pages_are_bounded_by_bytes(tmp_path, dead_port):
    # a queued campaign (the queue is held, no cluster) whose events are its submission and 40 changes of
    # priority, each a real event of the database
    svc = Service(tmp_path / "state", "--scheduler", f"tcp://127.0.0.1:{dead_port}", "--max-running", "0",
                  env={"SWEEP_SERVE_PAGE_MAX_BYTES": str(PAGE_MAX_BYTES)})
    try:
        svc.start(connected=False, timeout=180)
        with svc.client() as c:
            r = c.post("/campaigns", json=tiny_spec(cells=9))
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            for priority in range(1, 41):
                assert c.patch(f"/campaigns/{cid}", json={"priority": priority}).status_code == 200
            camp = c.get(f"/campaigns/{cid}").json()
            pages, after = [], 0
            for _ in range(200):
                r = c.get(f"/campaigns/{cid}/events", params={"after": after, "limit": 1000})
                assert r.status_code == 200, r.text
                page = r.json()
                assert set(page) == {"campaign_id", "events", "last_seq", "finished"} and page["campaign_id"] == cid
                pages.append((len(r.content), page))
                if not page["events"]:
                    break
                after = page["last_seq"]
            # the count still bounds a page
            assert len(c.get(f"/campaigns/{cid}/events", params={"limit": 3}).json()["events"]) == 3
        events = [e for _, p in pages for e in p["events"]]
        # nothing lost, nothing twice: the event numbers run 1..seq, with each change of priority in order
        assert [e["seq"] for e in events] == list(range(1, camp["seq"] + 1))
        assert [e["data"]["to"] for e in events if e["type"] == "priority_changed"] == list(range(1, 41))
        assert len(events) > 40
        full = [p for _, p in pages if p["events"]]
        assert len(full) > 3  # cut by bytes: the count (1,000) would have given one page
        for size, p in pages:
            biggest = max((len(json.dumps(e)) for e in p["events"]), default=0)
            assert size <= PAGE_MAX_BYTES + biggest + 200, (size, len(p["events"]))
        # each page but the last stopped because the next event would not fit
        for (_, p), (_, nxt) in zip(pages, pages[1:]):
            if nxt["events"]:
                used = sum(len(json.dumps(e, separators=(",", ":"))) + 1 for e in p["events"])
                assert used + len(json.dumps(nxt["events"][0], separators=(",", ":"))) > PAGE_MAX_BYTES
            assert not p["finished"]  # queued: more may come
    finally:
        svc.stop()


# ---------------------------------------------------------------- --behind-tls-proxy
def _interface_address() -> str | None:
    """An IPv4 address of this host that is not a loopback one (where the flag matters), if any."""
    import ipaddress

    for addrs in psutil.net_if_addrs().values():
        for a in addrs:
            if a.family == socket.AF_INET and not ipaddress.ip_address(a.address).is_loopback:
                return a.address
    return None


def test_behind_tls_proxy_forms_and_refusals(tmp_path):
    state = tmp_path / "state"
    # 127.0.0.2 is a loopback address too: served over plain HTTP without the flag (and the flag changes nothing)
    from sweep.service.config import is_loopback

    assert is_loopback("127.0.0.2") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1") and not is_loopback("127.example")
    # the flag takes no value
    r = sweep("serve", "--state", os.fspath(state), "--behind-tls-proxy=yes", timeout=120)
    assert r.returncode == 2 and "--behind-tls-proxy" in r.stderr, r.stderr[-1000:]
    # with the flag but no token, a non-loopback bind is still refused (anyone could submit)
    r = sweep("serve", "--state", os.fspath(state), "--host", "0.0.0.0", "--behind-tls-proxy", "--port", "0",
              timeout=120)
    assert r.returncode == 2 and "no token exists" in r.stderr, r.stderr[-1000:]
    # without the flag (and a token), 0.0.0.0 is refused, naming both ways out
    add_token(state, "alice")
    r = sweep("serve", "--state", os.fspath(state), "--host", "0.0.0.0", "--port", "0", timeout=120)
    assert r.returncode == 2 and "--tls-cert" in r.stderr and "--behind-tls-proxy" in r.stderr, r.stderr[-1000:]


def test_behind_tls_proxy_serves_on_the_interface_address(tmp_path, dead_port):
    """Bounded: one service on this host's own interface address for a few requests, a token required, no
    cluster; the requests come from this host."""
    address = _interface_address()
    if address is None:
        pytest.skip("this host has no non-loopback IPv4 address")
    state = tmp_path / "state"
    token = add_token(state, "alice")
    r = sweep("serve", "--state", os.fspath(state), "--host", address, "--port", "0", timeout=120)
    assert r.returncode == 2 and "--behind-tls-proxy" in r.stderr
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sweep.cli", "serve", "--state", os.fspath(state), "--host",
                             address, "--port", "0", "--behind-tls-proxy", "--scheduler",
                             f"tcp://127.0.0.1:{dead_port}"], stdout=log, stderr=subprocess.STDOUT,
                            env=child_env(), start_new_session=True)
    log.close()
    try:
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            assert time.monotonic() - t0 < 180
            found = re.search(rf"Uvicorn running on http://{re.escape(address)}:(\d+)",
                              (tmp_path / "serve.log").read_text())
            if found:
                break
            time.sleep(0.3)
        url = f"http://{address}:{found.group(1)}/v1"
        for _ in range(300):
            with contextlib.suppress(httpx.HTTPError):
                h = httpx.get(url + "/health", timeout=5)
                break
            time.sleep(0.2)
        assert h.status_code == 200 and h.json()["scheduler"]["address"] is None
        # a token is needed for everything else, and the proxy's X-Forwarded-Proto changes nothing of that
        assert httpx.get(url + "/campaigns", timeout=30).status_code == 401
        assert httpx.get(url + "/campaigns", headers={"X-Forwarded-Proto": "https"}, timeout=30).status_code == 401
        assert httpx.get(url + "/campaigns", headers={"Authorization": f"Bearer {token}",
                                                      "X-Forwarded-Proto": "https"}, timeout=30).status_code == 200
        # and the loopback address is not served (the bind is the interface address only)
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"http://127.0.0.1:{found.group(1)}/v1/health", timeout=10)
    finally:
        stop_process(proc)
