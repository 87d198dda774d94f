"""The request-rate limit of `sweep serve` (issue 13, "Done when": one user's request rate must not take the
service from the others) and the product client's answers to it and to a connection closed under a request.

One real `sweep serve` on 127.0.0.1 (its scheduler address refused: nothing is computed, every check is about
the front of the service) with a low limit, ``--rate-limit 5 --rate-burst 10``, and a short
``--header-timeout``. A user over it gets 429 problem+json with an integer ``Retry-After`` while another
user's requests in the same window all get 200, and 200 again once that ``Retry-After`` has passed; an event
stream's open counts; clients without a valid token share the bucket of their address, every loopback
address one (each refusal comes a second after its request: :data:`sweep.service.ratelimit.REFUSAL_HOLD`).
The client (:mod:`sweep.service.client`) sends a GET again on a new connection when the
service's end closed the old one under it (a TCP relay in front of the service closes it at the moment the
request arrives, as the service's keep-alive timeout does to an unlucky client), never a POST, and waits a
429's ``Retry-After`` for a GET. Bounded: a few hundred requests, about half a minute.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import math
import re
import socket
import threading
import time

import httpx
import pytest

from sweep.service.client import ServiceClient, ServiceError
from sweep.service.ratelimit import TokenBuckets, address_key
from tests.test_service_support import Service, add_token, raw_socket, read_all, sweep, tiny_spec, unreachable_scheduler

RATE, BURST = 5, 10
MAX_POLLS = 2
HEADER_TIMEOUT = 2.0


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    state = tmp_path_factory.mktemp("ratelimit-state")
    tokens = {u: add_token(state, u) for u in ("alice", "bob", "carol", "dave", "erin", "frank", "grace", "heidi")}
    with unreachable_scheduler() as dead:
        service = Service(state, "--scheduler", dead, "--rate-limit", str(RATE), "--rate-burst", str(BURST),
                          "--header-timeout", str(HEADER_TIMEOUT), "--user-max-polls", str(MAX_POLLS))
        service.tokens = tokens
        try:
            service.start(connected=False, timeout=240)
            yield service
        finally:
            service.stop()


def _assert_rate_problem(r: httpx.Response) -> int:
    assert r.status_code == 429, (r.status_code, r.text[:300])
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == 429 and body["title"] == "Too many requests", body
    assert body["type"].endswith("/rate-limit") and body["instance"] == r.request.url.path, body
    assert f"{RATE:g} a second" in body["detail"], body
    retry = r.headers["retry-after"]
    assert retry.isdigit() and int(retry) >= 1, retry
    return int(retry)


def _until_refused(c: httpx.Client, path: str = "/campaigns", bound: int = 300,
                   **kw) -> tuple[list[int], httpx.Response]:
    """Requests back to back until one is refused (at most ``bound``): the statuses, and the refusal."""
    codes = []
    for _ in range(bound):
        r = c.get(path, **kw)
        codes.append(r.status_code)
        if r.status_code == 429:
            return codes, r
    raise AssertionError(f"no 429 in {bound} requests at --rate-limit {RATE} --rate-burst {BURST}: {codes}")


def test_a_user_over_the_rate_gets_429_and_others_do_not(limited):
    with limited.client(limited.tokens["alice"]) as a, limited.client(limited.tokens["bob"]) as b:
        codes, bob = [], []
        for i in range(300):
            r = a.get("/campaigns")
            codes.append(r.status_code)
            if i % 5 == 0:  # bob, in the same window, at a fifth of alice's rate: under his own bucket
                bob.append(b.get("/campaigns").status_code)
            if r.status_code == 429:
                break
        assert codes[:BURST] == [200] * BURST, codes  # a full bucket: a burst goes through
        assert codes[-1] == 429 and set(codes) == {200, 429}, codes
        _assert_rate_problem(r)
        # an event stream's open is a request: it takes from the same bucket (the refusal came a second
        # late, so the bucket has refilled a little) and is refused by the rate before the route sees it
        streams, s = _until_refused(a, "/campaigns/c_nonexistent/events", bound=100,
                                    headers={"Accept": "text/event-stream"})
        assert set(streams[:-1]) <= {404} and len(streams) <= BURST, streams  # the route: no such campaign
        retry = _assert_rate_problem(s)
        assert bob and set(bob) == {200}, bob
        assert b.get("/queue").status_code == 200  # bob meanwhile, once more
        # after Retry-After (whole seconds, rounded up), alice is served again
        time.sleep(retry)
        assert a.get("/campaigns").status_code == 200


def test_clients_without_a_valid_token_share_their_address_bucket(limited):
    """No token and a wrong token count against the client's address, and every loopback address is one
    address: a local account cannot get a fresh bucket by sending from 127.0.0.2, nor by naming another
    address in X-Forwarded-For."""
    other = httpx.HTTPTransport(local_address="127.0.0.2")
    try:
        with httpx.Client(transport=other) as probe:
            probe.get(limited.url + "/v1/health", timeout=10)
    except httpx.ConnectError:
        pytest.skip("cannot send from 127.0.0.2 here")
    with httpx.Client(base_url=limited.url + "/v1", timeout=30) as anon, \
            httpx.Client(base_url=limited.url + "/v1", timeout=30, headers={"Authorization": "Bearer swp_wrong"},
                         transport=httpx.HTTPTransport(local_address="127.0.0.2")) as wrong, \
            limited.client(limited.tokens["dave"]) as dave:
        t0 = time.monotonic()
        codes: dict[str, list[int]] = {"anon": [], "wrong": []}
        refusal = None
        for i in range(200):  # alternately, until each has been refused
            for name, c in (("anon", anon), ("wrong", wrong)):
                # a new X-Forwarded-For each time (uvicorn believes it from 127.0.0.1): still one address
                r = c.get("/health", headers={"X-Forwarded-For": f"198.51.100.{i % 250}"})
                codes[name].append(r.status_code)
                if r.status_code == 429:
                    refusal = r
            if 429 in codes["anon"] and 429 in codes["wrong"]:
                break
        elapsed = time.monotonic() - t0
        assert 429 in codes["anon"] and 429 in codes["wrong"], codes
        _assert_rate_problem(refusal)
        # one bucket between them: at most a burst and what refilled meanwhile were served (two buckets
        # would have served about twice that before both were refused)
        served = codes["anon"].count(200) + codes["wrong"].count(200)
        assert served <= BURST + math.ceil(RATE * elapsed) + 1, (served, elapsed, codes)
        assert set(codes["wrong"]) <= {401, 200, 429}  # /health needs no token: a wrong one is no valid user
        assert dave.get("/health").status_code == 200  # a valid token has its user's bucket


def test_the_buckets_are_bounded():
    now = [0.0]
    buckets = TokenBuckets(rate=5, burst=10, max_keys=100, clock=lambda: now[0])
    for i in range(10_000):  # ten thousand addresses at once: at most max_keys buckets
        assert buckets.take(f"10.0.{i // 256}.{i % 256}") == 0.0  # each a new (full) bucket
        assert len(buckets) <= 100
    assert [buckets.take("x") for _ in range(11)][-1] == pytest.approx(0.2)  # the 11th of a burst of 10
    now[0] = 10 / 5  # every bucket has refilled: the next take drops them all but its own
    buckets.take("y")
    assert len(buckets) == 1
    assert {address_key("127.0.0.1"), address_key("127.1.2.3"), address_key("::ffff:127.0.0.9")} == {"127.0.0.0/8"}
    assert address_key("2001:db8::1") == address_key("2001:db8::ffff:1") == "2001:db8::/64"
    assert address_key("192.0.2.7") == "192.0.2.7"


@pytest.mark.parametrize("option, value", [("--rate-limit", "0"), ("--rate-limit", "nan"), ("--rate-limit", "fast"),
                                           ("--rate-burst", "0"), ("--user-max-polls", "0"),
                                           ("--user-max-polls", "many"), ("--worker-nice", "20"),
                                           ("--worker-nice", "-1"), ("--worker-nice", "low")])
def test_bad_rate_options_are_one_line_exit_2(tmp_path, option, value):
    r = sweep("serve", "--state", str(tmp_path / "state"), option, value, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0], r.stderr


class DropRelay:
    """A TCP relay on 127.0.0.1 in front of the service, counting the requests it sees (their request lines).

    After :meth:`drop_next`, the next request to arrive on any connection is not passed on: its
    connection is closed with no answer, as the service closing an idle keep-alive connection (at its
    header or keep-alive timeout) does to a request sent at that moment."""

    def __init__(self, port: int):
        self.target = port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.seen: list[tuple[str, bool]] = []  # (request line, dropped)
        self._drop = threading.Event()
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def drop_next(self) -> None:
        self._drop.set()

    def count(self, method: str, path: str) -> int:
        with self._lock:
            return sum(1 for line, _ in self.seen if line.startswith(f"{method} /v1{path}"))

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            threading.Thread(target=self._relay, args=(client,), daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        upstream = socket.create_connection(("127.0.0.1", self.target))

        def back():
            with contextlib.suppress(OSError):
                while data := upstream.recv(65536):
                    client.sendall(data)
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_WR)

        threading.Thread(target=back, daemon=True).start()
        try:
            while data := client.recv(65536):
                lines = [m.group(0).decode() for m in re.finditer(rb"(?m)^(GET|HEAD|POST|PATCH|DELETE) \S+", data)]
                drop = bool(lines) and self._drop.is_set()
                with self._lock:
                    self.seen += [(line, drop) for line in lines]
                if drop:
                    self._drop.clear()
                    return  # closed below, unanswered
                upstream.sendall(data)
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                client.close()
            with contextlib.suppress(OSError):
                upstream.close()

    def close(self) -> None:
        self.server.close()


def test_the_client_resends_a_get_on_a_closed_connection_never_a_post(limited):
    relay = DropRelay(limited.port)
    url = f"http://127.0.0.1:{relay.port}"
    try:
        # the failure the client must survive: a plain httpx client gets it
        with httpx.Client(base_url=url + "/v1", headers={"Authorization": f"Bearer {limited.tokens['erin']}"},
                          transport=httpx.HTTPTransport()) as plain:
            assert plain.get("/campaigns").status_code == 200
            relay.drop_next()
            with pytest.raises(httpx.RemoteProtocolError, match="without sending a response"):
                plain.get("/campaigns")
        with ServiceClient(url, limited.tokens["erin"]) as c:
            assert c.request("GET", "/campaigns")["items"] == []  # a kept-alive connection now in the pool
            before = relay.count("GET", "/campaigns")
            relay.drop_next()
            assert c.request("GET", "/campaigns")["items"] == []  # sent again, on a new connection
            assert relay.count("GET", "/campaigns") == before + 2
            # idle past the service's header timeout (it closes the connection), then a GET just works
            time.sleep(HEADER_TIMEOUT + 1)
            assert c.request("GET", "/queue")["running"] == []
            posts = relay.count("POST", "/campaigns")
            relay.drop_next()
            with pytest.raises(ServiceError, match="cannot reach the service") as err:
                c.request("POST", "/campaigns", json={"lattice": {"cells": 10}})
            assert "\n" not in str(err.value)
            assert relay.count("POST", "/campaigns") == posts + 1  # never sent twice
            assert c.request("GET", "/campaigns")["items"] == []  # and the service never saw it
    finally:
        relay.close()


@contextlib.contextmanager
def _drained(svc, token: str):
    """Inside, the user's bucket is empty: 3 x BURST requests at once, and the context entered once BURST of
    them were answered 200 (the others are being refused: each refusal waits a second before it is sent)."""
    n = 3 * BURST
    time.sleep(BURST / RATE)  # the bucket's refill time: full again, whatever an earlier attempt left in it
    with httpx.Client(base_url=svc.url + "/v1", headers={"Authorization": f"Bearer {token}"}, timeout=60,
                      limits=httpx.Limits(max_connections=n)) as c, cf.ThreadPoolExecutor(n) as pool:
        futures = [pool.submit(c.get, "/campaigns") for _ in range(n)]
        served = 0
        for f in cf.as_completed(futures):
            served += f.result().status_code == 200
            if served >= BURST:
                break
        yield
        codes = [f.result().status_code for f in futures]
    assert 429 in codes, codes


def test_the_client_waits_retry_after_for_a_get_and_not_for_a_post(limited):
    relay = DropRelay(limited.port)
    url = f"http://127.0.0.1:{relay.port}"
    token = limited.tokens["carol"]
    try:
        with ServiceClient(url, token) as c:
            waited = False
            for _ in range(5):  # a loaded machine may refill the bucket before the client's request: again
                before = relay.count("GET", "/campaigns")
                with _drained(limited, token):
                    assert c.request("GET", "/campaigns")["items"] == []
                if relay.count("GET", "/campaigns") - before >= 2:  # refused, waited, then answered
                    waited = True
                    break
            assert waited, "the client's GET never met the limit"
            refused = False
            for _ in range(5):
                posts = relay.count("POST", "/campaigns")
                with _drained(limited, token), pytest.raises(ServiceError) as err:
                    c.request("POST", "/campaigns", json={})  # 429 (over the rate), or 422 if it refilled
                assert relay.count("POST", "/campaigns") == posts + 1  # a POST is never sent again
                if err.value.status == 429:
                    refused = True
                    assert str(err.value).startswith("429 Too many requests: ") and "\n" not in str(err.value)
                    break
            assert refused, "the client's POST never met the limit"
    finally:
        relay.close()


def test_a_refusal_without_a_body_is_the_front_doors_and_closes_a_body_one_keeps_the_connection(limited):
    """A refused request without a body is answered by the front door's protocol (before the application
    has a task for it): 429 a second later, then the connection closes, and a request pipelined behind it is
    never answered; a refused request with a body goes on to the limit's ASGI layer (its body read), and the
    connection stays open. Either way one request takes one token (the first test: a whole burst passes)."""
    token = limited.tokens["frank"]
    with limited.client(token) as c:
        codes, refused = _until_refused(c)
        assert codes.count(200) >= BURST, codes  # one token per request, not one per layer
        _assert_rate_problem(refused)
        assert refused.headers.get("connection") == "close", refused.headers
        # a burst on raw sockets (3 x BURST at once, each with a second request pipelined behind it): the
        # bucket refills during a refusal's hold, so the refusals come from requests sent together
        def one(_):
            t0 = time.monotonic()
            head = (f"GET /v1/campaigns HTTP/1.1\r\nHost: 127.0.0.1:{limited.port}\r\n"
                    f"Authorization: Bearer {token}\r\n\r\n")
            with raw_socket(limited.port, head.encode() + b"GET /v1/queue HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n") as raw:
                reply = read_all(raw)
            return reply, time.monotonic() - t0

        time.sleep(BURST / RATE)  # a full bucket again
        with cf.ThreadPoolExecutor(3 * BURST) as pool:
            replies = list(pool.map(one, range(3 * BURST)))
        refusals = [(reply, held) for reply, held in replies if reply.startswith(b"HTTP/1.1 429 ")]
        assert refusals, [reply[:60] for reply, _ in replies]
        for reply, held in refusals:
            assert reply.count(b"HTTP/1.1 ") == 1, reply[:400]  # the pipelined request: never answered
            assert b"retry-after: " in reply.lower() and b"/rate-limit" in reply, reply[:400]
            assert 0.9 <= held < 60, held  # held a second before it was sent
        # with a body: the ASGI layer refuses it, on a connection that stays open for the next request
        for _ in range(5):  # a loaded machine may refill the bucket before the POST: again
            with _drained(limited, token):
                r = c.post("/campaigns", json={})  # 429 over the rate, else 422 (an empty spec)
            if r.status_code == 429:
                break
        _assert_rate_problem(r)
        assert r.headers.get("connection") != "close", r.headers


def test_long_polls_are_capped_per_user(limited):
    """At most --user-max-polls long polls of one user wait at once: one more gets 429 problem+json (a cap,
    with Retry-After) at once, another user's long poll waits as usual, and once one has ended the user may
    wait again. A poll without `wait` is never refused by the cap."""
    tokens = limited.tokens
    with limited.client(tokens["grace"]) as g:
        r = g.post("/campaigns", json=tiny_spec(cells=9))
        assert r.status_code in (201, 202), r.text[:300]
        cid = r.json()["id"]
        seq = r.json()["seq"]
        wait = 6
        with cf.ThreadPoolExecutor(MAX_POLLS) as pool:
            holders = [pool.submit(g.get, f"/campaigns/{cid}", params={"wait": wait, "after_seq": seq})
                       for _ in range(MAX_POLLS)]
            time.sleep(2)  # both are waiting (nothing happens to a campaign the unreachable scheduler holds)
            assert not any(f.done() for f in holders), [f.result().status_code for f in holders if f.done()]
            t0 = time.monotonic()
            over = g.get(f"/campaigns/{cid}", params={"wait": wait, "after_seq": seq})
            assert over.status_code == 429 and time.monotonic() - t0 < wait / 2, (over.status_code, over.text)
            body = over.json()
            assert body["title"] == "Too many long polls" and f"the cap is {MAX_POLLS}" in body["detail"], body
            assert int(over.headers["retry-after"]) >= 1
            assert g.get(f"/campaigns/{cid}").status_code == 200  # no wait: answered
            with limited.client(tokens["heidi"]) as h:  # another user is not capped by grace's polls
                assert h.get(f"/campaigns/{cid}", params={"wait": 1}).status_code == 404  # not hers
                mine = h.post("/campaigns", json=tiny_spec(cells=8)).json()
                t0 = time.monotonic()
                r = h.get(f"/campaigns/{mine['id']}", params={"wait": 1, "after_seq": mine["seq"]})
                assert r.status_code == 200 and time.monotonic() - t0 >= 0.9, r.status_code  # it waited
                assert h.get("/queue").json()["caps"]["user_max_polls"] == MAX_POLLS
                h.post(f"/campaigns/{mine['id']}/cancel")
            assert [f.result().status_code for f in holders] == [200] * MAX_POLLS
        t0 = time.monotonic()
        again = g.get(f"/campaigns/{cid}", params={"wait": 1, "after_seq": seq})
        assert again.status_code == 200 and time.monotonic() - t0 >= 0.9, again.status_code
        g.post(f"/campaigns/{cid}/cancel")
