"""`kill -9` of the service mid-campaign, restart on the same state directory: the campaign resumes from its
atlas, only the missing units are computed, the atlas equals the reference, the events have no gaps."""

from __future__ import annotations

import time

import pytest

from sweep.spec import parse_spec, spec_hash
from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    committed_units,
    events,
    reference_atlas,
    tiny_spec,
    wait_state,
)

pytestmark = [pytest.mark.slow, pytest.mark.cluster]


def slow_spec() -> dict:
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 12},
                     omega={"start": -0.1, "stop": 0.6, "num": 20})
    spec["run"].update(c1_per_unit=1, window=1)  # 24 units, one in flight: a run of several seconds
    return spec


def test_kill9_mid_campaign_resumes_only_missing_units(tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = slow_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    svc = Service(state, "--workers", "2")
    try:
        svc.start()
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            total = r.json()["progress"]["units_total"]
            t0 = time.monotonic()
            while len([e for e in events(c, cid) if e["type"] == "unit"]) < 4:
                assert time.monotonic() - t0 < 120, "the campaign did not progress"
                time.sleep(0.1)
        svc.kill9()
        done_at_kill = committed_units(spec, store)
        assert 4 <= len(done_at_kill) < total, "kill the service mid-campaign"

        svc.start()
        with svc.client(token) as c:
            camp = wait_state(c, cid, "succeeded", timeout=180)
            evs = events(c, cid)
        assert [e["seq"] for e in evs] == list(range(1, camp["seq"] + 1)), "the event sequence has a gap"
        requeued = [e for e in evs if e["type"] == "state" and e["data"]["state"] == "queued"]
        assert len(requeued) == 1 and "restarted" in requeued[0]["data"]["reason"]
        after = [e for e in evs if e["seq"] > requeued[0]["seq"]]
        progress = next(e for e in after if e["type"] == "progress")
        assert progress["data"]["units_done"] == len(done_at_kill)  # the atlas is the truth about progress
        computed = [e["data"]["unit"] for e in after if e["type"] == "unit"]
        assert len(computed) == len(set(computed)) == total - len(done_at_kill)
        assert not set(computed) & done_at_kill, "a committed unit was computed again"
        assert camp["runs"] == 2 and camp["progress"]["units_done"] == total
        assert_atlas_equal(store, reference_atlas(spec))
    finally:
        svc.stop()
