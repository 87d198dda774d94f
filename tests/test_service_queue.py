"""The queue without computing: a real `sweep serve` whose scheduler is unreachable and whose queue is held.

Caps hold exactly under concurrent submissions from several users (429 with Retry-After past them, no
500, no "database is locked"); a user's second active submission of a spec is 409 naming their own
campaign, another user's gets a campaign of its own; cancel
of a queued campaign; delete; resubmit; the queue survives a restart; /health says the scheduler is
lost; a non-loopback bind is refused while no token exists.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import subprocess
import sys

import pytest

from tests.ports import refused_port
from tests.test_service_support import (
    Service,
    add_token,
    child_env,
    events,
    sweep,
    tiny_spec,
    wait_for,
    wait_state,
)

USER_MAX_QUEUED = 3


@pytest.fixture(scope="module")
def held(tmp_path_factory):
    state = tmp_path_factory.mktemp("held-state")
    users = ["u1", "u2", "u3", "u4", "u5", "u6", "u7"]
    tokens = {u: add_token(state, u) for u in users}
    with refused_port() as dead:  # the scheduler's address: nothing answers there for the module's life
        service = Service(state, "--scheduler", f"tcp://127.0.0.1:{dead}", "--max-running", "0",
                          "--user-max-queued", str(USER_MAX_QUEUED))
        service.tokens = tokens
        try:
            service.start(connected=False)
            yield service
        finally:
            service.stop()


def test_health_says_the_scheduler_is_lost(held):
    with held.client() as c:
        h = c.get("/health").json()
        assert h["status"] == "degraded" and not h["scheduler"]["connected"]
        h = wait_for(lambda: c.get("/health").json(), lambda h: h["scheduler"]["last_error"], 40)
    assert h["status"] == "degraded" and h["scheduler"]["lost_since"]


def test_caps_hold_exactly_under_concurrent_submissions(held, tmp_path):
    users = ["u1", "u2", "u3"]
    jobs = [(u, i) for u in users for i in range(2 * USER_MAX_QUEUED)]

    def post(job):
        user, i = job
        spec = tiny_spec(cells=8 + i % 5, h=[0.05 + 0.001 * i], gamma=[0.01 * (1 + users.index(user))])
        with held.client(held.tokens[user]) as c:
            return user, c.post("/campaigns", json=spec)

    with held.client(held.tokens["u1"]) as c:  # what other tests of this module left queued (any order)
        before = c.get("/queue").json()["queued"]
    assert not [e for e in before if e["owner"] in users], "this test's users must start with an empty queue"
    token_adders = [subprocess.Popen([sys.executable, "-m", "sweep.cli", "serve", "token", "add", f"extra{k}",
                                      "--state", os.fspath(held.state)], env=child_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True) for k in range(3)]
    with cf.ThreadPoolExecutor(len(jobs)) as pool:
        results = list(pool.map(post, jobs))
    for proc in token_adders:
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    for user in users:
        codes = sorted(r.status_code for u, r in results if u == user)
        assert codes == [201] * USER_MAX_QUEUED + [429] * USER_MAX_QUEUED, (user, [r.text for _, r in results])
    for _, r in results:
        if r.status_code == 429:
            assert int(r.headers["retry-after"]) > 0
            assert r.headers["content-type"].startswith("application/problem+json")
    with held.client(held.tokens["u1"]) as c:
        q = c.get("/queue").json()
        mine = [e for e in q["queued"] if e["owner"] == "u1"]
        assert len(q["queued"]) == len(before) + len(users) * USER_MAX_QUEUED and len(mine) == USER_MAX_QUEUED
        assert all(e["id"] is None for e in q["queued"] if e["owner"] != "u1")
        assert [e["position"] for e in q["queued"]] == list(range(len(q["queued"])))
        assert q["scheduler_connected"] is False
    log = held.log()
    assert "database is locked" not in log and "Traceback" not in log


def test_a_users_second_active_submission_is_409_naming_only_their_own(held):
    spec = tiny_spec(cells=12, h=[0.2])
    with held.client(held.tokens["u5"]) as a, held.client(held.tokens["u6"]) as b:
        first = a.post("/campaigns", json=spec)
        assert first.status_code == 201
        cid = first.json()["id"]
        again = a.post("/campaigns", json=spec)  # the owner's own duplicate: 409 naming their campaign
        assert again.status_code == 409 and again.json()["campaign_id"] == cid and cid in again.json()["detail"]
        other = b.post("/campaigns", json=spec)  # another user's identical spec: a campaign of its own
        assert other.status_code == 201
        oid = other.json()["id"]
        assert oid != cid and cid not in other.text
        for client, c in ((a, cid), (b, oid)):
            client.post(f"/campaigns/{c}/cancel")
            wait_state(client, c, "cancelled", timeout=10)
        assert a.post("/campaigns", json=spec).status_code == 201  # no longer active


def test_cancel_queued_delete_and_resubmit(held):
    with held.client(held.tokens["u4"]) as c:
        cid = c.post("/campaigns", json=tiny_spec(cells=9, h=[0.3])).json()["id"]
        assert c.delete(f"/campaigns/{cid}").status_code == 409  # active
        r = c.post(f"/campaigns/{cid}/cancel")
        assert r.status_code == 202 and r.json()["cancel_requested"]
        camp = wait_state(c, cid, "cancelled", timeout=10)
        assert camp["finished"] is not None
        kinds = [(e["type"], e["data"].get("state")) for e in events(c, cid)]
        assert kinds == [("submitted", "queued"), ("cancel_requested", None), ("state", "cancelled")]
        assert c.post(f"/campaigns/{cid}/resubmit").status_code == 202
        wait_state(c, cid, "queued", timeout=10)
        c.post(f"/campaigns/{cid}/cancel")
        wait_state(c, cid, "cancelled", timeout=10)
        assert c.delete(f"/campaigns/{cid}").status_code == 204
        assert c.get(f"/campaigns/{cid}").status_code == 404


def test_queue_survives_a_restart_without_gaps(held):
    with held.client(held.tokens["u2"]) as c:
        before = c.get("/campaigns").json()["items"]
    held.stop()
    held.start(connected=False)
    with held.client(held.tokens["u2"]) as c:
        after = c.get("/campaigns").json()["items"]
        assert [(x["id"], x["state"], x["seq"]) for x in after] == [(x["id"], x["state"], x["seq"]) for x in before]
        for camp in after:
            seqs = [e["seq"] for e in events(c, camp["id"])]
            assert seqs == list(range(1, camp["seq"] + 1))


def test_non_loopback_bind_needs_a_token(tmp_path):
    # behind a TLS proxy (so plain HTTP is not the reason): still refused while no token exists
    r = sweep("serve", "--state", os.fspath(tmp_path / "fresh"), "--host", "0.0.0.0", "--port", "0",
              "--behind-tls-proxy")
    assert r.returncode == 2 and "refusing to bind" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_event_stream_long_poll_and_cancel_command(held):
    import threading
    import time

    import httpx

    token = held.tokens["u7"]
    with held.client(token) as c:
        cid = c.post("/campaigns", json=tiny_spec(cells=10, h=[0.4])).json()["id"]
        seq = c.get(f"/campaigns/{cid}").json()["seq"]
        t0 = time.monotonic()
        threading.Timer(1.0, lambda: sweep("cancel", cid, "--server", held.url,
                                           env=child_env(SWEEP_TOKEN=token))).start()
        # the longest wait the API allows: the `sweep cancel` subprocess may take many seconds to start on a
        # loaded machine; a poll that returns a newer seq before its wait ran out was woken by the change
        camp = c.get(f"/campaigns/{cid}", params={"wait": 60, "after_seq": seq}, timeout=90).json()
        took = time.monotonic() - t0
        assert camp["seq"] > seq and 0.9 < took < 59, took  # not before the cancel, and not by the timeout
        wait_state(c, cid, "cancelled", timeout=10)
        total = c.get(f"/campaigns/{cid}").json()["seq"]

    def stream(**headers) -> list[tuple[str, str]]:
        out = []
        with httpx.stream("GET", f"{held.url}/v1/campaigns/{cid}/events", timeout=30,
                          headers={"Authorization": f"Bearer {token}", "Accept": "text/event-stream", **headers}) as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            fields = {}
            for line in r.iter_lines():
                if not line:
                    if "event" in fields:
                        out.append((fields.get("id", ""), fields["event"]))
                    fields = {}
                elif ":" in line and not line.startswith(":"):
                    k, _, v = line.partition(":")
                    fields[k] = v.strip()
        return out

    full = stream()
    assert [i for i, _ in full[:-1]] == [str(n) for n in range(1, total + 1)] and full[-1][1] == "end"
    resumed = stream(**{"Last-Event-ID": "2"})
    assert [i for i, _ in resumed[:-1]] == [str(n) for n in range(3, total + 1)]


def test_priority_change_reorders_the_queue(held):
    with held.client(held.tokens["u6"]) as c, held.client(held.tokens["u7"]) as other:
        first = c.post("/campaigns", json=tiny_spec(cells=11, h=[0.21])).json()["id"]
        second = c.post("/campaigns", json=tiny_spec(cells=11, h=[0.22])).json()["id"]

        def mine():
            return [q["id"] for q in c.get("/queue").json()["queued"] if q["id"] in (first, second)]

        assert mine() == [first, second]  # equal priority: submission order
        r = c.patch(f"/campaigns/{second}", json={"priority": 5})
        assert r.status_code == 200 and r.json()["priority"] == 5
        assert mine() == [second, first]
        ev = events(c, second)[-1]
        assert ev["type"] == "priority_changed" and ev["data"] == {"by": "u6", "from": 0, "to": 5}
        # the CLI client does the same
        env = child_env(SWEEP_TOKEN=held.tokens["u6"])
        r = sweep("priority", first, "9", "--server", held.url, env=env)
        assert r.returncode == 0 and "priority set to 9" in r.stderr, r.stderr
        assert mine() == [first, second]
        r = sweep("priority", first, "101", "--server", held.url, env=env)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "PRIORITY" in r.stderr
        for body, field in (({"priority": 101}, "body.priority"), ({"priority": "high"}, "body.priority"),
                            ({"priority": 1, "owner": "u7"}, "body.owner"), ({}, "body.priority")):
            r = c.patch(f"/campaigns/{first}", json=body)
            assert r.status_code == 422 and r.json()["errors"][0]["field"] == field, (body, r.text)
        assert other.patch(f"/campaigns/{first}", json={"priority": 50}).status_code == 404
        assert c.get(f"/campaigns/{first}").json()["priority"] == 9
        for cid in (first, second):
            c.post(f"/campaigns/{cid}/cancel")
            wait_state(c, cid, "cancelled", timeout=10)
        r = sweep("resubmit", first, "--server", held.url, env=env)
        assert r.returncode == 0 and "resubmitted" in r.stderr, r.stderr
        wait_state(c, first, "queued", timeout=10)
        c.post(f"/campaigns/{first}/cancel")
        wait_state(c, first, "cancelled", timeout=10)
