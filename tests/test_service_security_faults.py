"""Faults of the service process itself (issue 13, items 3 and 15), with real processes.

- Out of file descriptors (EMFILE) for a while, in the service process only (its workers are separate
  processes and keep committing units): the campaign ends ``succeeded``, its atlas whole and its lock
  gone, and it can be resubmitted, with no restart. The descriptors are taken by a thread of the
  service process itself (a wrapper that then runs ``sweep serve``), under a lowered ``RLIMIT_NOFILE``.
- kill -9 of the service while units are in flight: the units its workers commit after the kill have
  no event; at restart they are replayed from the atlas (``"replayed": true``), one ``unit`` event per
  unit in all.
"""

from __future__ import annotations

import json
import os
import sqlite3
import textwrap
from pathlib import Path

import pytest

from tests.test_service_security_support import EnvService, dask_cluster
from tests.test_service_support import (
    add_token,
    assert_atlas_equal,
    committed_units,
    events,
    reference_atlas,
    tiny_spec,
    wait_for,
    wait_state,
    wait_units,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with dask_cluster(tmp_path_factory.mktemp("faults-dask")) as address:
        yield address


def _units(spec: dict):
    from sweep.plan import make_plan
    from sweep.spec import parse_spec

    return list(make_plan(parse_spec(spec)).units())


# the wrapper: a thread that, once TRIGGER exists, takes every free file descriptor of the service process,
# keeps taking any that comes free until every status chunk in UNTIL exists plus HOLD seconds, then gives
# them back; the rest is `sweep serve`
HOG = textwrap.dedent('''
    import json, os, resource, sys, threading, time

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(512, hard), hard))
    trigger, until, hold = os.environ["HOG_TRIGGER"], json.loads(os.environ["HOG_UNTIL"]), float(os.environ["HOG_HOLD"])

    def grab(fds):
        while True:
            try:
                fds.append(os.open("/dev/null", os.O_RDONLY))
            except OSError:
                return

    def hog():
        while not os.path.exists(trigger):
            time.sleep(0.01)
        fds = []
        grab(fds)
        os.mkdir(trigger + ".held")  # (mkdir needs no descriptor)
        end = None
        while end is None or time.monotonic() < end:
            grab(fds)
            if end is None and all(os.path.exists(p) for p in until):
                end = time.monotonic() + hold
            time.sleep(0.005)
        for fd in fds:
            os.close(fd)
        os.mkdir(trigger + ".released")

    threading.Thread(target=hog, daemon=True, name="fd-hog").start()
    from sweep.cli import main
    sys.exit(main(sys.argv[1:]))
''')


def test_emfile_in_the_service_does_not_fail_a_complete_campaign_nor_leak_its_lock(cluster, tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = tiny_spec(cells=40, omega={"start": -0.1, "stop": 0.6, "num": 24})
    spec["run"]["c1_per_unit"] = 1
    # the units after the first must still be running when the descriptors are taken: the dense spectrum keeps
    # the workload this test was sized with (the default certified one finishes them before the trigger)
    spec.setdefault("solver", {})["spectrum"] = "dense"
    from sweep.spec import parse_spec, spec_hash

    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    until = [os.fspath(store / "status" / "c" / "/".join(map(str, u.index)) / "0") for u in _units(spec)]
    trigger = tmp_path / "hog-trigger"
    wrapper = tmp_path / "hog_serve.py"
    wrapper.write_text(HOG)
    svc = EnvService(state, "--scheduler", cluster, wrapper=wrapper,
                     env={"HOG_TRIGGER": os.fspath(trigger), "HOG_UNTIL": json.dumps(until), "HOG_HOLD": "4"})
    try:
        svc.start()
        with svc.client(token) as c:
            cid = c.post("/campaigns", json=spec).json()["id"]
            wait_units(c, cid, 1)
        trigger.touch()  # from here the service has no file descriptor to spare until the end of the hold
        wait_for(lambda: Path(f"{trigger}.released").exists(), bool, 300)
        with svc.client(token, timeout=60) as c:
            camp = wait_state(c, cid, ("succeeded", "failed"), timeout=300)
            assert camp["state"] == "succeeded", camp
            assert not (store / ".sweep-lock.json").exists()
            assert committed_units(spec, store) == {u.name for u in _units(spec)}
            assert_atlas_equal(store, reference_atlas(spec))
            r = c.post(f"/campaigns/{cid}/resubmit")  # the lock does not stand in the way (no restart)
            assert r.status_code == 202, r.text
            again = wait_state(c, cid, ("succeeded", "failed"), timeout=120)
            assert again["state"] == "succeeded" and again["runs"] > camp["runs"], again
        assert Path(f"{trigger}.held").exists()  # the descriptors were really taken
        assert "Too many open files" in svc.log(), svc.log()[-3000:]  # and the service met them missing
    finally:
        svc.stop()


def _db_unit_events(state: Path, cid: str) -> list[str]:
    with sqlite3.connect(f"file:{state / 'sweep-service.sqlite'}?mode=ro", uri=True) as db:
        return [json.loads(d)["unit"] for (d,) in db.execute(
            "SELECT data FROM events WHERE campaign_id = ? AND type = 'unit'", (cid,))]


def test_units_committed_after_kill9_get_their_events_at_restart(cluster, tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = tiny_spec(cells=40, omega={"start": -0.1, "stop": 0.6, "num": 24},
                     c1={"start": 0.15, "stop": 0.75, "num": 6})
    spec["run"]["c1_per_unit"] = 1
    spec.setdefault("solver", {})["spectrum"] = "dense"  # units still in flight at the kill: as in the test above
    names = {u.name for u in _units(spec)}
    svc = EnvService(state, "--scheduler", cluster)
    try:
        svc.start()
        with svc.client(token) as c:
            cid = c.post("/campaigns", json=spec).json()["id"]
            wait_units(c, cid, 1)
            store = Path(c.get(f"/campaigns/{cid}/atlas").json()["path"])
        svc.kill9()
        # the workers finish the units they were computing and commit them: no service records their events
        wait_for(lambda: (len(committed_units(spec, store)), len(_db_unit_events(state, cid))),
                 lambda n: n[0] > n[1], 120)
        svc.start()
        with svc.client(token) as c:
            camp = wait_state(c, cid, "succeeded", timeout=300)
            units = [e for e in events(c, cid) if e["type"] == "unit"]
        seen = [e["data"]["unit"] for e in units]
        assert sorted(seen) == sorted(names), (len(seen), len(names))  # one event per unit, none missing
        assert any(e["data"].get("replayed") for e in units)
        assert camp["progress"]["units_done"] == len(names)
        assert_atlas_equal(store, reference_atlas(spec))
    finally:
        svc.stop()
