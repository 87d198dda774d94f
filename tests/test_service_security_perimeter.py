"""The service's perimeter (issue: `sweep serve` on a shared machine): the embedded cluster admits only the
service, the state is private, the front door times out and bounds what it reads, an open service
answers only its own address, a body must say what it is, TLS, and what an unauthenticated client sees.

Every test runs against a real `sweep serve` subprocess on 127.0.0.1 with its real embedded dask cluster,
over real sockets; every probe is bounded in count and time.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from tests.ports import uvicorn_port
from tests.test_service_support import (
    Service,
    add_token,
    child_env,
    raw_socket,
    read_all,
    stop_process,
    sweep,
    tiny_spec,
    unreachable_scheduler,
    wait_for,
    wait_state,
)

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

HEADER_TIMEOUT = 3  # seconds, given to the service below
MAX_CONNECTIONS = 40


@pytest.fixture(scope="module")
def open_svc(tmp_path_factory):
    """An open service (no token): the strict case for Host and Origin checks."""
    svc = Service(tmp_path_factory.mktemp("perimeter") / "state", "--workers", "1", "--header-timeout",
                  str(HEADER_TIMEOUT), "--max-connections", str(MAX_CONNECTIONS), "--access-log",
                  "--log-max-bytes", "20000")
    try:
        svc.start(timeout=240)
        yield svc
    finally:
        svc.stop()


# ---------------------------------------------------------------- item 1: the cluster and the state files
def test_cluster_admits_only_the_service(open_svc):
    from distributed import Client
    from distributed.security import Security

    info = json.loads((open_svc.state / "cluster" / "scheduler.json").read_text())
    address = info["address"]
    assert address.startswith("tls://127.0.0.1:"), address
    # no token, no address
    health = httpx.get(open_svc.url + "/v1/health", timeout=30).json()
    assert health["scheduler"]["address"] is None and health["scheduler"]["connected"]
    port = address.rsplit(":", 1)[1]
    # a stranger: over plain TCP, and over TLS with credentials of its own making (the scheduler asks for a
    # certificate of the service's own authority)
    for addr, security in ((f"tcp://127.0.0.1:{port}", None), (address, Security.temporary())):
        with pytest.raises((OSError, TimeoutError)):
            with Client(addr, timeout=5, security=security) as c:
                c.run(os.getpid)  # pragma: no cover (it must not get here)
    # and a TLS client that presents no certificate at all
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    with pytest.raises((ssl.SSLError, OSError)):
        with socket.create_connection(("127.0.0.1", int(port)), timeout=10) as raw, \
                ctx.wrap_socket(raw) as tls:
            tls.sendall(b"x" * 64)
            if not tls.recv(1):  # the server closed it after the handshake (TLS 1.3 checks the client late)
                raise ConnectionResetError("closed")
    # the scheduler's plain-HTTP server (on even without a dashboard) serves none of its /info pages
    http_port = info["services"]["dashboard"]
    assert httpx.get(f"http://127.0.0.1:{http_port}/health", timeout=30).status_code == 200
    for page in ("/info/main/workers.html", "/info/call-stacks/x", "/json/counts.json", "/metrics"):
        assert httpx.get(f"http://127.0.0.1:{http_port}{page}", timeout=30).status_code == 404, page
    # while the service's own client runs campaigns
    with open_svc.client() as c:
        r = c.post("/campaigns", json=tiny_spec(cells=8))
        assert r.status_code == 201, r.text
        assert wait_state(c, r.json()["id"], {"succeeded", "failed"}, timeout=400)["state"] == "succeeded"


def test_state_files_are_private(open_svc):
    state = open_svc.state
    paths = [state, state / "sweep-service.sqlite", state / "service.log", state / "cluster",
             state / "cluster" / "scheduler.json", state / "atlases"]
    paths += [p for p in (state / "sweep-service.sqlite-wal", state / "sweep-service.sqlite-shm") if p.exists()]
    paths += list((state / "atlases").glob("*.zarr"))
    for p in paths:
        assert p.exists(), p
        mode = os.stat(p).st_mode
        assert mode & 0o077 == 0, f"{p.relative_to(state.parent)} has mode {oct(mode & 0o777)}"


def test_token_add_makes_a_private_database(tmp_path):
    state = tmp_path / "fresh"
    add_token(state, "alice")
    for p in (state, state / "sweep-service.sqlite"):
        assert os.stat(p).st_mode & 0o077 == 0, oct(os.stat(p).st_mode)


# ---------------------------------------------------------------- item 2: the front door
def test_idle_connection_is_closed(open_svc):
    s = raw_socket(open_svc.port)
    t0 = time.monotonic()
    try:
        assert s.recv(1024) == b""  # closed by the server (a socket timeout of 30 s raises instead)
    finally:
        s.close()
    assert time.monotonic() - t0 < 30


def test_half_sent_head_gets_408(open_svc):
    s = raw_socket(open_svc.port, b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
    try:
        reply = read_all(s)
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]


def test_oversize_head_and_request_line(open_svc):
    big = b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nX-Big: %s\r\n\r\n" % (open_svc.port, b"a" * 200_000)
    s = raw_socket(open_svc.port, big)
    try:
        reply = read_all(s)
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
    long_line = b"GET /v1/health?x=%s HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n" % (b"a" * 16_000)
    s = raw_socket(open_svc.port, long_line)
    try:
        reply = read_all(s)
    finally:
        s.close()
    assert reply.startswith(b"HTTP/1.1 414"), reply[:200]
    # a normal request is untouched
    assert httpx.get(open_svc.url + "/v1/health", timeout=30).status_code == 200


def _established(pid: int, port: int) -> int:
    return sum(1 for c in psutil.Process(pid).net_connections("tcp")
               if c.laddr and c.laddr.port == port and c.status == psutil.CONN_ESTABLISHED)


def test_connection_cap_closes_idle_connections(open_svc):
    socks = [raw_socket(open_svc.port) for _ in range(MAX_CONNECTIONS + 30)]
    try:
        # a new client still gets in (the longest idle connections make room), and the service never holds
        # more than the cap (plus the one being answered)
        with httpx.Client(timeout=30) as c:
            assert c.get(open_svc.url + "/v1/health").status_code == 200
            held = _established(open_svc.proc.pid, open_svc.port)
        assert held <= MAX_CONNECTIONS + 1, held
    finally:
        for s in socks:
            s.close()


# ---------------------------------------------------------------- item 7: Host, Origin, Content-Type
def test_open_service_answers_only_its_address(open_svc):
    with httpx.Client(base_url=open_svc.url + "/v1", timeout=30) as c:
        assert c.get("/campaigns", headers={"Host": f"rebind.example:{open_svc.port}"}).status_code == 421
        assert c.get("/health", headers={"Host": "rebind.example"}).status_code == 421
        assert c.get("/campaigns", headers={"Host": f"127.0.0.1:{open_svc.port + 1}"}).status_code == 421
        assert c.get("/campaigns", headers={"Host": f"localhost:{open_svc.port}"}).status_code == 200
        assert c.get("/campaigns").status_code == 200
        r = c.post("/campaigns", json=tiny_spec(cells=9), headers={"Origin": "https://evil.example"})
        assert r.status_code == 403 and r.headers["content-type"] == "application/problem+json"
        r = c.post("/campaigns/c_000000000000/cancel", headers={"Sec-Fetch-Site": "cross-site"})
        assert r.status_code == 403


def test_a_body_must_be_json_or_toml(open_svc):
    body = json.dumps(tiny_spec(cells=9)).encode()
    with httpx.Client(base_url=open_svc.url + "/v1", timeout=30) as c:
        for headers in ({}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"}):
            r = c.post("/campaigns", content=body, headers=headers)
            assert r.status_code == 415, (headers, r.status_code, r.text)
            assert r.json()["status"] == 415
        r = c.patch("/campaigns/c_000000000000", content=b'{"priority": 1}', headers={"Content-Type": "text/plain"})
        assert r.status_code == 415


# ---------------------------------------------------------------- item 16: what an unauthenticated client sees
def test_no_cdn_docs_and_no_versions_without_a_token(open_svc):
    with httpx.Client(base_url=open_svc.url, timeout=30) as c:
        for page in ("/docs", "/redoc"):
            r = c.get(page)
            assert r.status_code == 404 or ("https://" not in r.text and "http://" not in r.text), page
        assert c.get("/openapi.json").json()["openapi"].startswith("3.")
        v = c.get("/v1/version").json()
        assert v["packages"] == {} and v["python"] is None and v["api"] == "v1"


def test_failed_campaign_message_hides_paths_pid_and_host(open_svc):
    from sweep.spec import parse_spec, spec_hash
    from sweep.store import StoreLock

    spec = tiny_spec(cells=11)
    store = open_svc.state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    store.mkdir(parents=True)
    with StoreLock(store):  # a live process (this one) holds the atlas: the campaign fails
        with open_svc.client() as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            camp = wait_state(c, r.json()["id"], {"failed", "succeeded"}, timeout=400)
            evs = c.get(f"/campaigns/{camp['id']}/events").json()["events"]
    assert camp["state"] == "failed"
    texts = [camp["message"]] + [json.dumps(e["data"]) for e in evs]
    for text in texts:
        assert os.fspath(open_svc.state) not in text and "/tmp" not in text, text
        assert str(os.getpid()) not in text, text
        assert socket.gethostname() not in text, text
    assert store.name in camp["message"]  # the atlas keeps its name


# ---------------------------------------------------------------- item 9 (the log)
def test_log_rotates_and_holds_no_user_triggered_traceback(open_svc):
    deep = ("[" * 5000 + "]" * 5000).encode()
    with httpx.Client(base_url=open_svc.url + "/v1", timeout=30) as c:
        for _ in range(3):
            r = c.post("/campaigns", content=deep, headers={"Content-Type": "application/json"})
            assert r.status_code >= 400
        for _ in range(250):  # access-log lines: past --log-max-bytes 20000
            c.get("/health")
    logs = [open_svc.state / "service.log", *sorted(open_svc.state.glob("service.log.*"))]
    assert len(logs) >= 2, "service.log did not rotate"
    for p in logs:
        assert os.stat(p).st_size <= 25_000, (p, os.stat(p).st_size)
        assert os.stat(p).st_mode & 0o077 == 0
        assert "Traceback" not in p.read_text(), p


# ---------------------------------------------------------------- item 10: TLS
def _self_signed(directory: Path) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = directory / "cert.pem", directory / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    key_path.chmod(0o600)
    return cert_path, key_path


def test_tls_service_and_what_a_token_shows(tmp_path):
    state = tmp_path / "state"
    admin = add_token(state, "root", admin=True)
    user = add_token(state, "alice")
    cert, key = _self_signed(tmp_path)
    log = open(tmp_path / "serve.log", "w")
    # no cluster needed here: a scheduler address nobody listens on (the service says "degraded" and answers)
    with unreachable_scheduler("tls") as scheduler:
        proc = subprocess.Popen([sys.executable, "-m", "sweep.cli", "serve", "--state", os.fspath(state), "--port", "0",
                                 "--tls-cert", os.fspath(cert), "--tls-key", os.fspath(key), "--scheduler",
                                 scheduler], stdout=log, stderr=subprocess.STDOUT, env=child_env(),
                                start_new_session=True)
        try:
            port = wait_for(lambda: uvicorn_port((tmp_path / "serve.log").read_text(), scheme="https")
                            or proc.poll() is not None, lambda got: got, 120)
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            url = f"https://127.0.0.1:{port}/v1"
            with httpx.Client(base_url=url, verify=ssl.create_default_context(cafile=os.fspath(cert)), timeout=30) as c:
                t0 = time.monotonic()
                while True:
                    assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
                    assert time.monotonic() - t0 < 120, "no TLS service after 120 s"
                    try:
                        h = c.get("/health").json()
                        break
                    except httpx.HTTPError:
                        pass
                    time.sleep(0.3)
                assert h["scheduler"]["address"] is None
                assert c.get("/health", headers={"Authorization": f"Bearer {user}"}).json()["scheduler"]["address"] \
                    is None
                shown = c.get("/health", headers={"Authorization": f"Bearer {admin}"}).json()["scheduler"]["address"]
                assert shown.startswith("tls://")
                assert c.get("/campaigns").status_code == 401
                assert c.get("/campaigns", headers={"Authorization": f"Bearer {user}"}).status_code == 200
                assert c.get("/version").json()["packages"] == {}
                assert "numpy" in c.get("/version", headers={"Authorization": f"Bearer {user}"}).json()["packages"]
            # plain HTTP to the TLS port gets no answer
            with pytest.raises(httpx.HTTPError):
                httpx.get(f"http://127.0.0.1:{port}/v1/health", timeout=10)
        finally:
            stop_process(proc)
            log.close()


def test_non_loopback_bind_needs_tls_or_a_proxy(tmp_path):
    state = tmp_path / "state"
    add_token(state, "alice")
    # 192.0.2.1 (TEST-NET-1) is never an address of this machine: nothing could listen even if the check failed
    r = sweep("serve", "--state", os.fspath(state), "--host", "192.0.2.1", "--port", "0", timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "--tls-cert" in r.stderr and "--behind-tls-proxy" in r.stderr
    r = sweep("serve", "--state", os.fspath(state), "--tls-cert", os.fspath(tmp_path / "cert.pem"), timeout=120)
    assert r.returncode == 2 and "--tls-key" in r.stderr
