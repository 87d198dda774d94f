"""The service end to end: a real `sweep serve` (embedded LocalCluster, 2 worker processes) in a subprocess.

Submit -> the atlas equals `sweep run` of the same spec value for value and /summary equals `sweep show`;
the same spec from two users runs once; idempotency keys; cancel of a running campaign within the
timeout and a resubmit that completes the atlas; authentication; malformed specs and limits.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import time
from pathlib import Path

import pytest

from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    child_env,
    committed_units,
    events,
    reference_atlas,
    sweep,
    tiny_spec,
    wait_for,
    wait_state,
    wait_units,
)
from tests.unit_gate import UnitGate

pytestmark = pytest.mark.cluster

CANCEL_TIMEOUT = 30
HELD_CANCEL = 0.0613  # the drive amplitudes of the campaigns the unit gate holds (no other test uses them)
HELD_A1 = 0.0711


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("service-state")
    tokens = {u: add_token(state, u, admin=(u == "root")) for u in ("alice", "bob", "carol", "root")}
    # holds only the campaigns a test gives an h of its own (HELD_*), and lets every other unit through
    gate = UnitGate(tmp_path_factory.mktemp("service-gate"), hold=900, selective=True)
    # workers at the service's own priority (`--worker-nice 0`): these tests time no request against a
    # campaign, and at the default nice 10 a loaded machine (the stress runs beside two busy processes) gave
    # their campaigns a tenth of a core
    service = Service(state, "--workers", "2", "--max-running", "2", "--user-max-running", "1",
                      "--max-body-bytes", "20000", "--max-points", "5000", "--max-cells", "50",
                      "--cancel-timeout", str(CANCEL_TIMEOUT), "--access-log", "--worker-nice", "0", env=gate.env())
    service.tokens, service.gate = tokens, gate
    try:
        service.start(timeout=300)  # a hang guard: the embedded workers start slowly under load
        yield service
    finally:
        service.stop()


@pytest.fixture
def alice(svc):
    with svc.client(svc.tokens["alice"]) as c:
        yield c


@pytest.fixture
def bob(svc):
    with svc.client(svc.tokens["bob"]) as c:
        yield c


@pytest.fixture
def root(svc):
    with svc.client(svc.tokens["root"]) as c:
        yield c


def toml_text(spec: dict) -> str:
    """The spec as TOML (the tiny specs only use tables of scalars, lists and inline ranges)."""

    def value(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    return "\n".join(f"[{table}]\n" + "\n".join(f"{k} = {value(v)}" for k, v in body.items()) + "\n"
                     for table, body in spec.items())


@pytest.mark.slow
def test_end_to_end_equals_sweep_run_and_show(svc, alice, tmp_path):
    spec = tiny_spec(cells=10)
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(toml_text(spec))
    token_file = tmp_path / "token"
    token_file.write_text(svc.tokens["alice"])
    r = sweep("submit", os.fspath(spec_file), "--server", svc.url, "--token-file", os.fspath(token_file))
    assert r.returncode == 0, r.stderr
    cid = r.stdout.strip()
    w = sweep("watch", cid, "--server", svc.url, env=child_env(SWEEP_TOKEN=svc.tokens["alice"]), timeout=180)
    assert w.returncode == 0, w.stderr
    camp = alice.get(f"/campaigns/{cid}").json()
    assert camp["state"] == "succeeded"
    assert camp["progress"]["points_done"] == camp["progress"]["points_total"] == 2 * 4 * 6
    atlas = alice.get(f"/campaigns/{cid}/atlas").json()
    assert atlas["complete"] and atlas["exists"]
    assert Path(atlas["path"]).name == f"{camp['spec_hash']}.zarr"

    cli_spec = dict(spec, run=dict(spec["run"], store=os.fspath(tmp_path / "cli.zarr")))
    (tmp_path / "cli.json").write_text(json.dumps(cli_spec))
    run = sweep("run", os.fspath(tmp_path / "cli.json"), "--workers", "1", "--no-progress", "--dashboard", ":0",
                timeout=240)
    assert run.returncode == 0, run.stderr
    import xarray as xr

    cli = xr.open_zarr(os.fspath(tmp_path / "cli.zarr"), consolidated=True)
    assert_atlas_equal(atlas["path"], {name: cli[name].values for name in cli.data_vars})

    show = sweep("show", os.fspath(tmp_path / "cli.zarr"), "--json")
    assert show.returncode == 0, show.stderr
    summary = alice.get(f"/campaigns/{cid}/summary").json()
    assert summary["rows"] == json.loads(show.stdout)["rows"]
    assert summary["tol"] == json.loads(show.stdout)["tol"]
    listed = sweep("campaigns", "--server", svc.url, "--json", env=child_env(SWEEP_TOKEN=svc.tokens["alice"]))
    assert cid in [c["id"] for c in json.loads(listed.stdout)]


def test_same_spec_from_two_users_runs_once(svc, alice, bob):
    spec = tiny_spec(cells=11)
    first = alice.post("/campaigns", json=spec)
    assert first.status_code == 201, first.text
    cid = first.json()["id"]
    # another user's identical spec is a campaign of its own, not a 409 naming alice's (docs/service.md)
    second = bob.post("/campaigns", json=spec)
    assert second.status_code == 201, second.text
    a = wait_state(alice, cid, "succeeded")
    b = wait_state(bob, second.json()["id"], "succeeded")
    assert a["spec_hash"] == b["spec_hash"] == first.json()["spec_hash"]
    total = a["progress"]["units_total"]
    assert b["progress"]["units_total"] == total and a["progress"]["units_done"] == b["progress"]["units_done"] == total
    # one atlas, one writer: the two never run at once, so the one that started first computed every unit and
    # the other none. Which one is not fixed: alice's waits when another test left a campaign of hers running
    # (--user-max-running 1; seen in a shuffled run, where bob's then computed the atlas)
    ua = [e["data"]["unit"] for e in events(alice, cid) if e["type"] == "unit"]
    ub = [e["data"]["unit"] for e in events(bob, b["id"]) if e["type"] == "unit"]
    assert sorted([len(ua), len(ub)]) == [0, total], (ua, ub)
    assert len(set(ua) | set(ub)) == total  # nothing computed twice


def test_idempotency_key_makes_one_campaign(svc, alice, root):
    spec = tiny_spec(cells=12)
    body = json.dumps(spec)

    def post(_):
        with svc.client(svc.tokens["alice"]) as c:
            return c.post("/campaigns", content=body, headers={"Content-Type": "application/json",
                                                               "Idempotency-Key": "k-12"})

    with cf.ThreadPoolExecutor(10) as pool:
        responses = list(pool.map(post, range(10)))
    assert sorted(r.status_code for r in responses) == [200] * 9 + [201], [r.text for r in responses]
    ids = {r.json()["id"] for r in responses}
    assert len(ids) == 1
    cid = ids.pop()
    all_campaigns = root.get("/campaigns", params={"limit": 200}).json()["items"]
    assert [c["id"] for c in all_campaigns if c["spec"]["lattice"]["cells"] == 12] == [cid]
    other = alice.post("/campaigns", json=tiny_spec(cells=12, h=[0.06]), headers={"Idempotency-Key": "k-12"})
    assert other.status_code == 422 and other.json()["errors"][0]["field"] == "Idempotency-Key"
    wait_state(alice, cid, "succeeded")


def test_cancel_running_then_resubmit_completes(svc, alice):
    gate = svc.gate
    # four units (2 c1 x 2 branches), one in flight at a time: one committed before the cancel, three
    # computed after the resubmission (it was 24 units of 20 points: under two busy processes and other test
    # runs the resubmitted 23, one at a time on workers at nice 10 at about 15 s each, took the test past
    # pytest's 600 s with the service's start)
    spec = tiny_spec(cells=9, h=[HELD_CANCEL], c1={"start": 0.15, "stop": 0.75, "num": 2},
                     omega={"start": -0.1, "stop": 0.6, "num": 10})
    spec["run"].update(c1_per_unit=1, window=1)  # one unit in flight
    gate.hold_h(HELD_CANCEL)
    r = alice.post("/campaigns", json=spec)
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    # one unit through the gate and committed, the next one held in flight: the campaign cannot finish (on
    # however fast a machine) before the cancel
    first = gate.wait(lambda: gate.started_h(HELD_CANCEL), "the first unit to start")
    assert len(first) == 1, first
    gate.release(first.pop())
    wait_units(alice, cid, 1)
    gate.wait(lambda: len(gate.started_h(HELD_CANCEL)) >= 2, "the second unit to start")
    c = alice.post(f"/campaigns/{cid}/cancel")
    assert c.status_code == 202 and c.json()["cancel_requested"]
    # the guard is generous (a loaded machine); that the cancel does not wait for the units in flight is
    # tested on held units (tests/test_service_engine.py), not here by a clock
    camp = wait_state(alice, cid, ("cancelled", "succeeded"), timeout=CANCEL_TIMEOUT + 120)
    assert camp["state"] == "cancelled", camp
    assert camp["progress"]["units_done"] == 1, camp["progress"]
    gate.release_h(HELD_CANCEL)  # the abandoned unit goes on; it must not commit into the cancelled run
    states = [e["data"]["state"] for e in events(alice, cid) if e["type"] == "state"]
    assert states == ["running", "cancelling", "cancelled"]
    store = alice.get(f"/campaigns/{cid}/atlas").json()["path"]
    done_before = committed_units(spec, store)
    assert 0 < len(done_before) < camp["progress"]["units_total"]
    again = alice.post(f"/campaigns/{cid}/resubmit")
    assert again.status_code == 202, again.text
    assert alice.post(f"/campaigns/{cid}/resubmit").status_code == 409  # already requested
    wait_state(alice, cid, "succeeded")
    evs = events(alice, cid)
    resubmitted = next(e["seq"] for e in evs if e["type"] == "resubmit_requested")
    computed = [e["data"]["unit"] for e in evs if e["type"] == "unit" and e["seq"] > resubmitted]
    assert [e["seq"] for e in evs] == list(range(1, len(evs) + 1))
    assert not set(computed) & done_before, "a committed unit was computed again"
    assert len(computed) == len(set(computed)) == camp["progress"]["units_total"] - len(done_before)
    assert_atlas_equal(store, reference_atlas(spec))
    assert alice.post(f"/campaigns/{cid}/resubmit").status_code == 202  # terminal: allowed, nothing to compute
    wait_state(alice, cid, "succeeded")


def test_auth(svc, alice, bob, root):
    cid = alice.post("/campaigns", json=tiny_spec(cells=8, h=[0.09])).json()["id"]
    with svc.client() as anon:
        r = anon.get("/campaigns")
        assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
        assert r.headers["content-type"].startswith("application/problem+json")
        assert anon.get("/campaigns", headers={"Authorization": f"Basic {svc.tokens['alice']}"}).status_code == 401
        assert anon.get("/campaigns", headers={"Authorization": "Bearer"}).status_code == 401
        assert anon.get("/campaigns", headers={"Authorization": "Bearer swp_not-a-token"}).status_code == 401
        assert anon.post("/campaigns", json=tiny_spec()).status_code == 401
        assert anon.get("/health").status_code == 200  # no token needed
    with svc.client(svc.tokens["carol"]) as carol:
        assert carol.get("/campaigns").status_code == 200
        r = sweep("serve", "token", "revoke", "carol", "--state", os.fspath(svc.state))
        assert r.returncode == 0, r.stderr
        assert carol.get("/campaigns").status_code == 401
    # an expiring token works before its expiry (an hour: no race) and is refused, saying why, after it
    r = sweep("serve", "token", "add", "dave", "--expires", "1h", "--state", os.fspath(svc.state))
    assert r.returncode == 0, r.stderr
    with svc.client(r.stdout.strip()) as dave:
        assert dave.get("/campaigns").status_code == 200
    r = sweep("serve", "token", "add", "erin", "--expires", "1s", "--state", os.fspath(svc.state))
    assert r.returncode == 0, r.stderr
    with svc.client(r.stdout.strip()) as erin:
        r = wait_for(lambda: erin.get("/campaigns"), lambda r: r.status_code != 200, 120)
        assert r.status_code == 401 and "expired" in r.json()["detail"]
    for method, path in (("GET", ""), ("GET", "/events"), ("GET", "/summary"), ("GET", "/atlas"),
                         ("POST", "/cancel"), ("POST", "/resubmit"), ("DELETE", "")):
        assert bob.request(method, f"/campaigns/{cid}{path}").status_code == 404, (method, path)
    assert cid not in [c["id"] for c in bob.get("/campaigns").json()["items"]]
    assert root.get(f"/campaigns/{cid}").status_code == 200
    assert cid in [c["id"] for c in root.get("/campaigns", params={"owner": "alice"}).json()["items"]]


BAD_SPECS = [  # (path, value, the field the 422 names)
    ("lattice.cells", 1, "lattice.cells"),
    ("lattice.cells", "ten", "lattice.cells"),
    ("lattice.c2", -1.0, "lattice.c2"),
    ("lattice.boundary", "periodic", "lattice.boundary"),
    ("lattice.colour", "red", "lattice.colour"),
    ("grid.omega", {"start": 0, "stop": 1}, "grid.omega"),
    ("grid.omega", {"start": 0, "stop": 1, "num": 0}, "grid.omega.num"),
    ("grid.omega", [0.3, 0.2], "grid.omega"),
    ("grid.c1", [-0.1, 0.2], "grid.c1"),
    ("grid.gamma", [-0.01], "grid.gamma"),
    ("grid.h", "x", "grid.h"),
    ("grid.branch", 2, "grid.branch"),
    ("solver.method", "magic", "solver.method"),
    ("solver.tol", 0.0, "solver.tol"),
    ("solver.max_iter", 0, "solver.max_iter"),
    ("run.c1_per_unit", 0, "run.c1_per_unit"),
    ("run.c1_per_unit", 9, "run.c1_per_unit"),
    ("run.retries", -1, "run.retries"),
    ("colour", 1, "colour"),
]


def _with(path: str, value) -> dict:
    spec = tiny_spec(cells=8)
    *parents, last = path.split(".")
    cur = spec
    for p in parents:
        cur = cur[p]
    cur[last] = value
    return spec


def test_malformed_specs_are_422_naming_the_field_and_write_nothing(svc, alice, root):
    wait_for(lambda: root.get("/queue").json(), lambda q: not q["running"] and not q["queued"], 120)
    before = [c["id"] for c in root.get("/campaigns", params={"limit": 200}).json()["items"]]
    atlases = sorted(os.listdir(svc.state / "atlases"))
    for path, value, field in BAD_SPECS:
        r = alice.post("/campaigns", json=_with(path, value))
        assert r.status_code == 422, (path, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        problem = r.json()
        assert problem["status"] == 422 and problem["errors"][0]["field"] == field, (path, problem)
        assert f"`{field}" in problem["detail"], problem["detail"]
    no_grid = tiny_spec(cells=8)
    del no_grid["grid"]
    for body, ctype, field in ((json.dumps(no_grid), "application/json", "grid"),
                               ("{not json", "application/json", "body"),
                               ("[1, 2]", "application/json", "body"),
                               ("[lattice\ncells = ", "application/toml", "body")):
        r = alice.post("/campaigns", content=body, headers={"Content-Type": ctype})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == field, r.text
    assert alice.post("/campaigns", content="x = 1", headers={"Content-Type": "text/csv"}).status_code == 415
    r = alice.post("/campaigns", json=dict(tiny_spec(cells=8), padding="x" * 30000))
    assert r.status_code == 413
    r = alice.post("/campaigns", json=tiny_spec(cells=8, omega={"start": -0.1, "stop": 0.6, "num": 1000}))
    assert r.status_code == 413 and "points" in r.json()["detail"]
    r = alice.post("/campaigns", json=_with("lattice.cells", 60))
    assert r.status_code == 413 and r.json()["errors"][0]["field"] == "lattice.cells"
    r = alice.get("/campaigns", params={"state": "bogus"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "query.state"
    assert [c["id"] for c in root.get("/campaigns", params={"limit": 200}).json()["items"]] == before
    assert sorted(os.listdir(svc.state / "atlases")) == atlases


def test_tokens_never_logged(svc):
    log = svc.log() + (svc.state / "service.log").read_text()
    assert "POST /v1/campaigns" in log  # the log is the one we think
    for user, token in svc.tokens.items():
        assert token not in log, f"the token of {user} is in the log"
        assert token[len("swp_"):][:12] not in log


@pytest.mark.slow  # three campaigns through a service: ~30 s
def test_running_caps_fair_share_and_priority(svc, alice, bob, root):
    def slow(h: float) -> dict:
        spec = tiny_spec(cells=8, h=[h], c1={"start": 0.15, "stop": 0.75, "num": 8})
        spec["run"].update(c1_per_unit=1, window=1)
        return spec

    wait_for(lambda: root.get("/queue").json(), lambda q: not q["running"] and not q["queued"], 120)
    # the order of events is made, not assumed from dispatcher ticks or from a1 being long: a1 running (its
    # units held by the gate), then b1 running beside it (bob is not behind alice's queue), then a2 and a3
    # queued behind alice's cap of one; then a1 is let go
    gate = svc.gate
    gate.hold_h(HELD_A1)
    a1 = alice.post("/campaigns", json=slow(HELD_A1)).json()["id"]
    wait_state(alice, a1, "running", timeout=120)
    gate.wait(lambda: gate.started_h(HELD_A1), "a unit of a1 to be held")
    b1 = bob.post("/campaigns", json=slow(0.074)).json()["id"]
    a2 = alice.post("/campaigns", json=slow(0.072)).json()["id"]
    a3 = alice.post("/campaigns", json=slow(0.073), params={"priority": 5}).json()["id"]
    wait_state(bob, b1, ("running", "succeeded"), timeout=120)
    q = root.get("/queue").json()
    assert a1 in [e["id"] for e in q["running"]], q
    assert {a2, a3} <= {e["id"] for e in q["queued"]}, q
    gate.release_h(HELD_A1)
    t0 = time.monotonic()
    while True:
        q = root.get("/queue").json()
        owners = [e["owner"] for e in q["running"]]
        assert len(owners) <= 2 and all(owners.count(u) <= 1 for u in owners), q["running"]
        states = {cid: root.get(f"/campaigns/{cid}").json() for cid in (a1, a2, a3, b1)}
        if all(c["state"] == "succeeded" for c in states.values()):
            break
        # a guard against a hang only, never a measure of speed: under a background load of two busy processes
        # (the workers run at nice 10) the four campaigns took more than 180 s
        assert time.monotonic() - t0 < 900, {k: v["state"] for k, v in states.items()}
        time.sleep(0.1)
    started = {cid: c["started"] for cid, c in states.items()}
    assert started[a1] < started[b1] < started[a3] < started[a2]  # bob is not behind alice's queue; priority


def test_the_workers_run_at_the_given_nice(svc):
    """`--worker-nice 0`: the embedded cluster's workers (the nannies and their worker processes) have the
    runner's own nice value, not the default's 10 more (os.nice is relative: the runner may be niced)."""
    import psutil

    base = os.getpriority(os.PRIO_PROCESS, 0)
    workers = [p for p in psutil.Process(svc.proc.pid).children(recursive=True)
               if any("dask_worker" in a or "spawn_main" in a for a in p.cmdline())]
    assert len(workers) >= 2, [p.cmdline() for p in psutil.Process(svc.proc.pid).children(recursive=True)]
    assert {p.nice() for p in workers} == {base}, [(p.pid, p.nice(), p.cmdline()[:3]) for p in workers]
