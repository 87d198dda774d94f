"""The service's application-level defences (issue 13, items 5, 6, 9, 11, 12, 13, 14), against a real `sweep serve`.

One service on 127.0.0.1 whose queue is held (``--max-running 0``: campaigns stay queued, nothing is
computed), so that every check here is about the front of the service: bad bodies get 413/422 problem
details and never a 500; size caps on units, not only points; a revoked token ends open long polls and
event streams; an event stream is bounded in time and in number per user; list pages are bounded in
bytes; a duplicate spec is refused only among one user's own campaigns, without naming another's.
"""

from __future__ import annotations

import json
import os
import threading
import time

import httpx
import pytest

from tests.test_service_security_support import EnvService
from tests.test_service_support import add_token, raw_socket, read_all, sweep, tiny_spec, wait_for, wait_state

pytestmark = pytest.mark.slow

STREAM_MAX_SECONDS = 15  # the service's bound on one event stream here (its default is 30 min)
MAX_BODY = 300_000


@pytest.fixture(scope="module")
def held(tmp_path_factory):
    state = tmp_path_factory.mktemp("held-state")
    users = ("alice", "bob", "dave", "erin", "fred", "gina")
    tokens = {u: add_token(state, u) for u in users}
    service = EnvService(state, "--workers", "1", "--max-running", "0", "--max-body-bytes", str(MAX_BODY),
                         "--user-max-queued", "10", env={"SWEEP_SERVE_STREAM_MAX_SECONDS": str(STREAM_MAX_SECONDS)})
    service.tokens = tokens
    try:
        service.start(connected=False, timeout=120)
        yield service
    finally:
        service.stop()


def _client(svc, user: str, **kw) -> httpx.Client:
    return svc.client(svc.tokens[user], **kw)


def _submit(c: httpx.Client, body, *, ctype: str = "application/json", **params) -> httpx.Response:
    content = body if isinstance(body, str | bytes) else json.dumps(body)
    return c.post("/campaigns", content=content, headers={"Content-Type": ctype}, params=params)


def _assert_problem(r: httpx.Response, statuses: tuple[int, ...]) -> dict:
    assert r.status_code in statuses, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == r.status_code and body["detail"], body
    return body


# ---------------------------------------------------------------- item 9: no 500 for any of these bodies
def _spec_text(**grid) -> str:
    d = tiny_spec(**grid)
    return json.dumps(d)


def _nested_toml_arrays(depth: int) -> str:
    return '[grid]\nomega = ' + "[" * depth + "]" * depth + '\nc1 = [0.3]\nh = 0.0\ngamma = 0.0\n'


def _nested_toml_tables(depth: int) -> str:
    return '[grid]\nomega = ' + "{a = " * depth + "1" + "}" * depth + '\nc1 = [0.3]\nh = 0.0\ngamma = 0.0\n'


BAD_BODIES = {
    "400-digit-in-axis": ("application/json", _spec_text(h=[10**400])),
    "400-digit-start": ("application/json", _spec_text(omega={"start": 10**400, "stop": 10**401, "num": 3})),
    "5000-digit-integer": ("application/json",
                           json.dumps(tiny_spec()).replace('"cells": 10', '"cells": ' + "7" * 5000)),
    "num-2**70": ("application/json", _spec_text(omega={"start": 0.0, "stop": 0.5, "num": 2**70})),
    "json-nested-5000": ("application/json", '{"grid": {"omega": ' + "[" * 5000 + "]" * 5000 + "}}"),
    "toml-arrays-nested-2000": ("application/toml", _nested_toml_arrays(2000)),
    "toml-arrays-nested-5000": ("application/toml", _nested_toml_arrays(5000)),
    "toml-tables-nested-2000": ("application/toml", _nested_toml_tables(2000)),
    "toml-tables-nested-5000": ("application/toml", _nested_toml_tables(5000)),
}


def test_bad_bodies_get_413_or_422_problem_never_500(held):
    with _client(held, "alice") as c:
        for name, (ctype, body) in BAD_BODIES.items():
            r = _submit(c, body, ctype=ctype)
            problem = _assert_problem(r, (413, 422))
            if name == "num-2**70":  # a size: 413, by its points
                assert r.status_code == 413 and problem["type"].endswith("/too-many-points"), problem
        assert c.get("/health").status_code == 200  # the connection and the service are still there
    assert "Traceback" not in held.log() and "internal error" not in held.log()


# ---------------------------------------------------------------- item 13: finite values only
def test_range_overflowing_to_inf_is_refused_by_service_and_cli(held, tmp_path):
    omega = {"start": -1.7e308, "stop": 1.7e308, "num": 3}
    with _client(held, "alice") as c:
        problem = _assert_problem(_submit(c, tiny_spec(omega=omega)), (422,))
        assert any(e["field"] == "grid.omega" for e in problem["errors"]), problem
    spec = tiny_spec(omega=omega)
    spec["run"]["store"] = os.fspath(tmp_path / "atlas.zarr")
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    r = sweep("run", os.fspath(tmp_path / "spec.json"), "--no-progress")
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "`grid.omega`" in r.stderr, r.stderr
    assert not (tmp_path / "atlas.zarr").exists()


# ---------------------------------------------------------------- item 14: consistent validation
def test_duplicate_json_keys_refused_like_toml(held):
    body = '{"lattice": {"cells": 10, "cells": 11}, "grid": {"omega": [0.1], "c1": [0.3], "h": 0.0, "gamma": 0.0}}'
    toml = "[lattice]\ncells = 10\ncells = 11\n[grid]\nomega = [0.1]\nc1 = [0.3]\nh = 0.0\ngamma = 0.0\n"
    with _client(held, "alice") as c:
        p_json = _assert_problem(_submit(c, body), (422,))
        _assert_problem(_submit(c, toml, ctype="application/toml"), (422,))
        assert "cells" in p_json["detail"] and "twice" in p_json["detail"], p_json


def test_patch_priority_is_not_coerced(held):
    with _client(held, "gina") as c:
        r = _submit(c, tiny_spec(cells=9))
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        for bad in ("5", 5.0, True):
            _assert_problem(c.patch(f"/campaigns/{cid}", json={"priority": bad}), (422,))
        assert c.get(f"/campaigns/{cid}").json()["priority"] == 0
        assert c.patch(f"/campaigns/{cid}", json={"priority": 5}).json()["priority"] == 5
        c.post(f"/campaigns/{cid}/cancel")


def test_huge_num_gets_413_for_its_size(held):
    with _client(held, "alice") as c:
        problem = _assert_problem(_submit(c, tiny_spec(omega={"start": 0.0, "stop": 0.5, "num": 10**12})), (413,))
        assert problem["type"].endswith("/too-many-points") and "c1_per_unit" not in problem["detail"], problem


# ---------------------------------------------------------------- item 5: units are capped, not only points
def test_ten_million_units_refused_with_413(held):
    spec = tiny_spec(h={"start": 0.0, "stop": 0.5, "num": 5000}, gamma={"start": 0.0, "stop": 0.1, "num": 1000},
                     c1=[0.3], omega=[0.1])
    spec["run"]["c1_per_unit"] = 1
    with _client(held, "alice") as c:
        caps = c.get("/queue").json()["caps"]
        assert 2 * 5000 * 1000 <= caps["max_points"]  # within the points: refused for its units alone
        problem = _assert_problem(_submit(c, spec), (413,))
        assert problem["type"].endswith("/too-many-units"), problem
        assert not [x for x in c.get("/campaigns").json()["items"] if x["progress"]["units_total"] > 10**6]


# ---------------------------------------------------------------- item 6: revocation reaches open connections
def test_revocation_ends_long_poll_and_event_stream(held):
    token = add_token(held.state, "hank")
    with held.client(token) as c:
        cid = _submit(c, tiny_spec(cells=11)).json()["id"]
        seq = c.get(f"/campaigns/{cid}").json()["seq"]
    result: dict = {}

    def long_poll():
        with held.client(token, timeout=60) as c:
            result["poll"] = c.get(f"/campaigns/{cid}", params={"wait": 20, "after_seq": seq})

    lines: list[str] = []
    with httpx.Client(base_url=held.url + "/v1", headers={"Authorization": f"Bearer {token}"},
                      timeout=httpx.Timeout(30, read=25)) as sc, \
            sc.stream("GET", f"/campaigns/{cid}/events", headers={"Accept": "text/event-stream"}) as stream:
        assert stream.status_code == 200
        it = stream.iter_lines()
        lines.append(next(it))  # "retry: ...": the stream is open
        poller = threading.Thread(target=long_poll)
        poller.start()
        time.sleep(1.0)  # let the long poll reach its wait (it passes also if it arrives after the revocation)
        r = sweep("serve", "token", "revoke", "hank", "--state", os.fspath(held.state))
        assert r.returncode == 0, r.stderr
        revoked = time.monotonic()
        for line in it:  # the server ends the stream (on main it stayed open, with keep-alives)
            lines.append(line)
            assert time.monotonic() - revoked < 30, "the stream outlived its revoked token"
        poller.join(60)
    assert result["poll"].status_code == 401, (result["poll"].status_code, result["poll"].text[:300])
    assert not any(line.startswith("event: state") or line.startswith("event: unit") for line in lines[1:]), lines


def test_event_stream_on_a_queued_campaign_is_bounded(held):
    with _client(held, "bob") as c:
        cid = _submit(c, tiny_spec(cells=12)).json()["id"]
    t0 = time.monotonic()
    with httpx.Client(base_url=held.url + "/v1", headers={"Authorization": f"Bearer {held.tokens['bob']}"},
                      timeout=httpx.Timeout(30, read=40)) as sc, \
            sc.stream("GET", f"/campaigns/{cid}/events", headers={"Accept": "text/event-stream"}) as stream:
        for _ in stream.iter_lines():
            assert time.monotonic() - t0 < 60, "the stream on a queued campaign did not end"
    # closed by the server, not ended: the campaign is still queued and a client reconnects
    with _client(held, "bob") as c:
        assert c.get(f"/campaigns/{cid}").json()["state"] == "queued"
        c.post(f"/campaigns/{cid}/cancel")


# ---------------------------------------------------------------- item 11: streams per user, pages by bytes
def test_event_streams_are_capped_per_user(held):
    with _client(held, "erin") as c:
        cid = _submit(c, tiny_spec(cells=8)).json()["id"]
        cap = c.get("/queue").json()["caps"]["user_max_streams"]
    clients, streams, iterators = [], [], []
    t0 = time.monotonic()
    try:
        for _ in range(cap):
            sc = httpx.Client(base_url=held.url + "/v1", headers={"Authorization": f"Bearer {held.tokens['erin']}"},
                              timeout=30)
            clients.append(sc)
            s = sc.stream("GET", f"/campaigns/{cid}/events", headers={"Accept": "text/event-stream"})
            r = s.__enter__()
            streams.append(s)
            assert r.status_code == 200
            lines = r.iter_lines()  # kept: a line iterator dropped half-read closes its connection
            iterators.append(lines)
            next(lines)
        with _client(held, "erin") as c:
            asked = time.monotonic()
            r = c.get(f"/campaigns/{cid}/events", headers={"Accept": "text/event-stream"})
            answered = time.monotonic()
            # (the streams opened first must still be open: they close after STREAM_MAX_SECONDS)
            assert answered - t0 < STREAM_MAX_SECONDS, "opening the streams took too long to test the cap"
            body = _assert_problem(r, (429,))
            assert f"the cap is {cap}" in body["detail"] and "campaigns/{id}?wait=" in body["detail"], body
            assert int(r.headers["retry-after"]) >= 1, r.headers
            # refused by the front door's protocol, as a rate-limit refusal is: held a second, then a close
            # (the route refused it at once, so a client asking again at once was refused as fast as it asked)
            assert answered - asked >= 0.9 and r.headers.get("connection") == "close", (answered - asked, r.headers)
            listing = c.get("/events", headers={"Accept": "text/event-stream"})  # the list's stream: the same cap
            assert "poll `GET /v1/campaigns`" in _assert_problem(listing, (429,))["detail"], listing.text
            assert c.get(f"/campaigns/{cid}/events").status_code == 200  # a JSON page is not a stream
        assert time.monotonic() - t0 < STREAM_MAX_SECONDS - 2, "the streams may close before the raw checks"
        head = (f"GET /v1/campaigns/{cid}/events HTTP/1.1\r\nHost: 127.0.0.1:{held.port}\r\n"
                f"Authorization: Bearer {held.tokens['erin']}\r\nAccept: text/event-stream\r\n").encode()
        with raw_socket(held.port, head + b"\r\n" + b"GET /v1/queue HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n") as raw:
            reply = read_all(raw)  # a request pipelined behind the refused one is never answered
        assert reply.startswith(b"HTTP/1.1 429 ") and reply.count(b"HTTP/1.1 ") == 1, reply[:400]
        assert b"Too many event streams" in reply, reply[:400]
        # with a body the protocol leaves it to the route (its body must be read first): the same refusal
        with raw_socket(held.port, head + b"Connection: close\r\nContent-Type: application/json\r\n"
                        b"Content-Length: 2\r\n\r\n{}") as raw:
            reply = read_all(raw)
        assert reply.startswith(b"HTTP/1.1 429 ") and b"Too many event streams" in reply, reply[:400]
        with _client(held, "alice") as c:  # another user is not affected
            acid = _submit(c, tiny_spec(cells=8, h=[0.07])).json()["id"]
            with c.stream("GET", f"/campaigns/{acid}/events", headers={"Accept": "text/event-stream"}) as r:
                assert r.status_code == 200
            c.post(f"/campaigns/{acid}/cancel")
    finally:
        for s in streams:
            s.__exit__(None, None, None)
        for sc in clients:
            sc.close()
    with _client(held, "erin") as c:  # closed streams no longer count (the server sees the disconnects)

        def reopened() -> bool:
            with c.stream("GET", f"/campaigns/{cid}/events", headers={"Accept": "text/event-stream"}) as r:
                return r.status_code == 200

        wait_for(reopened, lambda ok: ok, 30)
        c.post(f"/campaigns/{cid}/cancel")


def test_list_pages_are_bounded_in_bytes(held):
    n, per_spec = 6, 12000  # six specs of about 230 kB each (an explicit omega list)
    ids = []
    with _client(held, "fred") as c:
        for i in range(n):
            omega = [0.01 + 1.2345678901234e-5 * k + 1e-9 * i for k in range(per_spec)]
            r = _submit(c, tiny_spec(omega=omega, c1=[0.3, 0.5]))
            assert r.status_code == 201, r.text[:300]
            assert len(r.content) > 150_000
            ids.append(r.json()["id"])
        pages, cursor = [], None
        while True:
            r = c.get("/campaigns", params={"limit": 200, **({"cursor": cursor} if cursor else {})})
            assert r.status_code == 200
            page = r.json()
            pages.append((len(r.content), [x["id"] for x in page["items"]]))
            cursor = page["next_cursor"]
            if cursor is None:
                break
        for cid in ids:
            c.post(f"/campaigns/{cid}/cancel")
    assert [cid for _, got in pages for cid in got] == ids  # every campaign once, in order
    assert len(pages) > 1, pages
    assert all(size < 1_000_000 + 250_000 for size, _ in pages), [size for size, _ in pages]


# ---------------------------------------------------------------- item 12: duplicates across users
def test_duplicate_spec_of_another_user_is_accepted_and_names_no_foreign_id(held):
    spec = tiny_spec(cells=10, h=[0.09])
    with _client(held, "alice") as a, _client(held, "bob") as b:
        ra = _submit(a, spec, priority=-100)  # a low-priority campaign, queued
        assert ra.status_code == 201, ra.text
        alice_id = ra.json()["id"]
        rb = _submit(b, spec)
        assert rb.status_code == 201, rb.text  # not blocked by alice's campaign, and given its own record
        bob_id = rb.json()["id"]
        assert bob_id != alice_id and alice_id not in rb.text
        again = _submit(b, spec)  # bob's own duplicate: refused, naming bob's own campaign only
        problem = _assert_problem(again, (409,))
        assert problem["campaign_id"] == bob_id and alice_id not in again.text
        for c, cid in ((a, alice_id), (b, bob_id)):
            c.post(f"/campaigns/{cid}/cancel")
        # a resubmission is refused only for the owner's own active duplicate, never naming another's
        wait_state(a, alice_id, "cancelled", timeout=30)
        wait_state(b, bob_id, "cancelled", timeout=30)
        rb2 = _submit(b, spec)
        assert rb2.status_code == 201, rb2.text
        rr = a.post(f"/campaigns/{alice_id}/resubmit")
        assert rr.status_code == 202 and rb2.json()["id"] not in rr.text, rr.text
        for c, cid in ((a, alice_id), (b, rb2.json()["id"])):
            c.post(f"/campaigns/{cid}/cancel")


def test_response_cache_is_bounded_in_bytes():
    """The caches of serialized campaigns and summaries hold at most their byte bound (least recently used out)."""
    from sweep.service.app import BoundedCache

    cache = BoundedCache(1_000_000)
    body = b"x" * 200_000  # a campaign with a big spec
    for i in range(10_000):
        cache.put(f"c_{i}", (i, 1), body)
        assert cache.size <= 1_000_000
    assert len(cache) == 5 and cache.get("c_9999", (9999, 1)) == body
    assert cache.get("c_9999", (9999, 2)) is None  # another version of the row: a miss
    cache.get("c_9995", (9995, 1))  # used: kept over the older ones
    cache.put("c_new", 0, body)
    assert cache.get("c_9995", (9995, 1)) == body and cache.get("c_9996", (9996, 1)) is None
    cache.put("huge", 0, b"x" * 600_000)  # over a quarter of the bound: not kept
    assert cache.get("huge", 0) is None and cache.size <= 1_000_000
