"""The connection cap counts the TLS handshakes (issue: `sweep serve` on a shared machine): a flood of silent
TLS handshakes cannot hold more sockets than ``--max-connections``, and a real client still gets in.

asyncio's TLS server shows a connection to the HTTP protocol only once its handshake is done, so connections
that never send a ClientHello used to sit outside the cap until ``--handshake-timeout``. Every test runs
against a real `sweep serve --tls-cert` subprocess (no cluster) on port 0 of 127.0.0.1, with raw sockets;
every probe is bounded in count (at most 2 x the cap) and in time. The handshake and head timeouts are long
(60 s) so that a close within a few seconds is the cap's, never a timeout's.
"""

from __future__ import annotations

import select
import socket
import ssl
import time

import httpx
import psutil
import pytest

from tests.test_service_security_door import TlsService

CAP = 20
FLOOD = 2 * CAP
QUICK = 15.0  # seconds: "at once" on a loaded machine, far below the 60-s timeouts
TIMEOUT = 60.0


@pytest.fixture(scope="module")
def capped(tmp_path_factory):
    with TlsService(tmp_path_factory.mktemp("cap"), "--max-connections", str(CAP), "--handshake-timeout",
                    str(TIMEOUT), "--header-timeout", str(TIMEOUT), "--body-timeout", str(TIMEOUT)) as svc:
        yield svc


def _closed_by_server(s: socket.socket) -> bool:
    """Whether the server has closed ``s`` (EOF or a reset is readable now)."""
    if not select.select([s], [], [], 0)[0]:
        return False
    s.settimeout(0.5)  # a TLS socket may be readable for a record that carries no data (a session ticket)
    try:
        return s.recv(1) == b""
    except TimeoutError:
        return False
    except (ConnectionResetError, ssl.SSLError, OSError):
        return True


def _wait_closed(socks: list[socket.socket], count: int, bound: float) -> set[int]:
    """The indices of ``socks`` the server has closed, once ``count`` are (or after ``bound`` s)."""
    closed: set[int] = set()
    t0 = time.monotonic()
    while len(closed) < count and time.monotonic() - t0 < bound:
        select.select([s for i, s in enumerate(socks) if i not in closed], [], [], 0.2)
        closed |= {i for i, s in enumerate(socks) if i not in closed and _closed_by_server(s)}
    return closed


def _held(svc: TlsService) -> int:
    """The service's established connections on its port."""
    return sum(1 for c in psutil.Process(svc.proc.pid).net_connections("tcp")
               if c.laddr and c.laddr.port == svc.port and c.status == psutil.CONN_ESTABLISHED)


def _health(svc: TlsService) -> tuple[int, float]:
    t0 = time.monotonic()
    r = httpx.get(f"https://127.0.0.1:{svc.port}/v1/health", verify=svc.context(), timeout=30)
    return r.status_code, time.monotonic() - t0


def test_silent_handshakes_count_towards_the_cap(capped):
    service = psutil.Process(capped.proc.pid)
    assert _health(capped)[0] == 200
    fds_before = service.num_fds()
    socks = [socket.create_connection(("127.0.0.1", capped.port), timeout=30) for _ in range(FLOOD)]
    try:
        # the cap holds CAP of them: the FLOOD - CAP that have waited longest are closed at once (before the
        # fix none was closed before the 60-s handshake timeout, and the service held all FLOOD)
        closed = _wait_closed(socks, FLOOD - CAP, QUICK)
        assert closed == set(range(FLOOD - CAP)), sorted(closed)
        assert not _wait_closed(socks[FLOOD - CAP:], 1, 1.0)  # the newest CAP stay (nothing is over the cap)
        assert _held(capped) <= CAP
        assert service.num_fds() <= fds_before + CAP + 2, (fds_before, service.num_fds())
        # a real client gets in now (its handshake makes room: the oldest silent one goes) and is answered
        status, took = _health(capped)
        assert status == 200 and took < QUICK, took
        assert _wait_closed(socks[FLOOD - CAP:], 1, QUICK) == {0}
        assert _held(capped) <= CAP
    finally:
        for s in socks:
            s.close()
    assert _health(capped)[0] == 200


def _head_of_a_slow_post(svc: TlsService) -> ssl.SSLSocket:
    """A TLS connection in a request: its head sent and read (the service's `100 Continue` says so: the
    application asks for the body), its body (10 bytes) never."""
    s = svc.tls_socket()
    s.sendall((f"POST /v1/campaigns HTTP/1.1\r\nHost: 127.0.0.1:{svc.port}\r\nContent-Type: application/json\r\n"
               f"Content-Length: 10\r\nExpect: 100-continue\r\n\r\n").encode())
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = s.recv(1024)
        assert chunk, reply
        reply += chunk
    assert reply.startswith(b"HTTP/1.1 100 "), reply
    return s


def test_a_handshake_over_a_full_cap_is_closed_at_once_and_a_client_gets_in_when_it_frees(capped):
    # CAP connections each in a request (nothing waits for a head or a handshake: nothing to make room with)
    busy = [_head_of_a_slow_post(capped) for _ in range(CAP)]
    extra = []
    try:
        assert _held(capped) == CAP
        # the extra connections are closed at once, in their handshake (no HTTP can be sent before it)
        extra = [socket.create_connection(("127.0.0.1", capped.port), timeout=30) for _ in range(CAP)]
        assert _wait_closed(extra, CAP, QUICK) == set(range(CAP))
        assert not _wait_closed(busy, 1, 0.5)  # the requests in progress are untouched
        assert _held(capped) <= CAP
        with pytest.raises((httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError)):
            httpx.get(f"https://127.0.0.1:{capped.port}/v1/health", verify=capped.context(), timeout=QUICK)
        # the cap frees (one request's client goes away): a real client gets in, within the bound
        busy.pop().close()
        t0 = time.monotonic()
        while True:
            try:
                status, _ = _health(capped)
                break
            except (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError):
                assert time.monotonic() - t0 < QUICK, "no way in after the cap freed"
                time.sleep(0.1)
        assert status == 200 and time.monotonic() - t0 < QUICK
    finally:
        for s in busy + extra:
            s.close()
