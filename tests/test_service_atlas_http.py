"""The atlas over HTTP (issue 15): ``xr.open_zarr`` on ``/v1/campaigns/{id}/zarr`` against a real `sweep serve`.

The reads over HTTP happen in a second process started in its own empty working directory with no path
of the service (only the URL and the token): its atlas must be identical to the one on disk, for a
finished campaign and for one that is running (committed units there, the others ``status`` 0). Another
user's token gets 404 on every key; no key reaches outside the store (``..``, encoded slashes, hidden
files, symlinks). ``sweep fetch`` copies the atlas, verified, and resumes after a damaged copy.
"""

import base64
import json
import os
import pickle
import socket
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import xarray as xr

from sweep.plan import make_plan
from sweep.spec import parse_spec
from tests.test_service_support import (
    Service,
    add_token,
    child_env,
    events,
    hammered,
    running_service,
    tiny_spec,
    wait_for,
    wait_state,
    wait_units,
)
from workers import status as st

pytestmark = [pytest.mark.slow]

READER = """
import base64, os, pickle, sys
import xarray as xr
url, token = sys.argv[1], os.environ["READER_TOKEN"]
ds = xr.open_zarr(url, storage_options={"headers": {"Authorization": f"Bearer {token}"}})
assert os.getcwd() == sys.argv[2]
status = ds["status"].load()  # the commit markers first: a unit marked committed here has all its data written
out = ds.load()
out["status"] = status
sys.stdout.write(base64.b64encode(pickle.dumps(out)).decode())
"""


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("atlas-http-state")
    service = Service(state, "--workers", "1", "--max-running", "2")
    service.alice = add_token(state, "alice")
    service.bob = add_token(state, "bob")
    try:
        service.start(timeout=300)
        yield service
    finally:
        service.stop()


def remote_read(svc, cid: str, tmp_path: Path) -> xr.Dataset:
    """The atlas read over HTTP by a second process in an empty directory of its own."""
    cwd = tmp_path / "elsewhere"
    cwd.mkdir(exist_ok=True)
    env = child_env(READER_TOKEN=svc.alice)
    env.pop("PYTHONPATH", None)  # it needs xarray, zarr and fsspec only, not this checkout
    out = subprocess.run([sys.executable, "-c", READER, f"{svc.url}/v1/campaigns/{cid}/zarr", os.fspath(cwd)],
                         cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return pickle.loads(base64.b64decode(out.stdout))


def disk_read(path: str) -> xr.Dataset:
    return xr.open_zarr(path).load()


def submit(c: httpx.Client, spec: dict) -> str:
    r = c.post("/campaigns", json=spec)
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture(scope="module")
def finished(svc):
    c = svc.client(svc.alice)
    cid = submit(c, tiny_spec(cells=11))
    row = wait_state(c, cid, ["succeeded"], timeout=600)
    return cid, c.get(f"/campaigns/{cid}/atlas").json()["path"], row


def test_a_finished_atlas_over_http_is_identical_to_the_one_on_disk(svc, finished, tmp_path):
    cid, path, _ = finished
    remote = remote_read(svc, cid, tmp_path)
    disk = disk_read(path)
    xr.testing.assert_identical(remote[list(disk.data_vars)], disk[list(disk.data_vars)])
    xr.testing.assert_identical(remote, disk)
    assert (remote.status.values != 0).all()


def test_a_running_atlas_over_http_shows_the_committed_units(svc, tmp_path):
    c = svc.client(svc.alice)
    spec = tiny_spec(cells=24, c1={"start": 0.15, "stop": 0.75, "num": 6}, omega={"start": -0.1, "stop": 0.6,
                                                                                     "num": 12})
    spec["run"].update(c1_per_unit=1, window=1)  # one unit of 24 points in flight at a time: a run of a while
    cid = submit(c, spec)
    wait_units(c, cid, 1, timeout=600)
    path = c.get(f"/campaigns/{cid}/atlas").json()["path"]
    before = disk_read(path)
    remote = remote_read(svc, cid, tmp_path)  # units go on committing meanwhile: compare unit by unit
    after = disk_read(path)
    plan = make_plan(parse_spec({**spec, "run": {**spec["run"], "store": path}}))
    names = list(after.data_vars)
    committed = 0
    for unit in plan.units():
        region = unit.region
        seen = remote.status.isel(region).values
        if (seen != 0).all():  # committed: identical to the disk (a committed unit is never rewritten)
            ours, theirs = remote[names].isel(region), after[names].isel(region)
            ours.attrs, theirs.attrs = {}, {}  # the global attributes (the `updated` time) move as units commit
            xr.testing.assert_identical(ours, theirs)
            committed += 1
        else:  # not committed when the remote read it: all not_computed, and not committed before it
            assert (seen == 0).all(), unit
            assert (before.status.isel(region).values == 0).all(), unit
    assert committed >= int((before.status.values != 0).sum()) // plan.points(next(plan.units()))
    assert committed >= 1
    if (after.status.values == 0).any():
        assert committed < plan.n_units, "a running campaign: some units are not computed over HTTP either"
    ours, theirs = remote.coords.to_dataset(), after.coords.to_dataset()
    moving = {"updated"}  # the time of the last commit: it moves between the two reads
    assert {k: v for k, v in ours.attrs.items() if k not in moving} == \
        {k: v for k, v in theirs.attrs.items() if k not in moving}
    ours.attrs, theirs.attrs = {}, {}
    xr.testing.assert_identical(ours, theirs)
    c.post(f"/campaigns/{cid}/cancel")
    wait_state(c, cid, ["cancelled", "succeeded"], timeout=600)


def test_another_users_token_gets_404_and_no_token_401(svc, finished):
    cid, _, _ = finished
    bob = svc.client(svc.bob)
    for key in ("", "/zarr.json", "/status/zarr.json", "/status/c/0/0/0/0/0"):
        assert bob.get(f"/campaigns/{cid}/zarr{key}").status_code == 404
    assert bob.get(f"/campaigns/{cid}/heatmap").status_code == 404
    assert httpx.get(f"{svc.url}/v1/campaigns/{cid}/zarr/zarr.json").status_code == 401
    with pytest.raises(FileNotFoundError):  # the same through zarr: bob cannot open it
        xr.open_zarr(f"{svc.url}/v1/campaigns/{cid}/zarr",
                     storage_options={"headers": {"Authorization": f"Bearer {svc.bob}"}})


def _raw_get(svc, target: str, token: str) -> int:
    """A GET with the request target sent exactly as given (no client-side normalisation of .. or %2F)."""
    with socket.create_connection(("127.0.0.1", svc.port), timeout=30) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1:{svc.port}\r\nAuthorization: Bearer {token}\r\n"
                  f"Connection: close\r\n\r\n".encode())
        head = b""
        while b"\r\n" not in head:
            chunk = s.recv(4096)
            if not chunk:
                break
            head += chunk
    return int(head.split(b" ", 2)[1])


def test_no_path_outside_the_store_is_reachable(svc, finished, tmp_path):
    cid, path, _ = finished
    store = Path(path)
    secret = tmp_path / "secret.txt"
    secret.write_text("not part of any atlas")
    (store / "link.json").symlink_to(secret)
    (store / "status" / "linkdir").symlink_to(tmp_path, target_is_directory=True)
    base = f"/v1/campaigns/{cid}/zarr"
    assert _raw_get(svc, f"{base}/zarr.json", svc.alice) == 200
    for target in (f"{base}/../../../../etc/passwd", f"{base}/status/../../zarr.json", f"{base}/..%2f..%2fzarr.json",
                   f"{base}/status%2fzarr.json", f"{base}/%2e%2e/%2e%2e/etc/passwd", f"{base}/.sweep-lock.json",
                   f"{base}/.sweep-progress.json", f"{base}/link.json", f"{base}/status/linkdir/secret.txt",
                   f"{base}/status", f"{base}//etc/passwd", f"{base}/status\\zarr.json", f"{base}/%00"):
        assert _raw_get(svc, target, svc.alice) in (400, 404), target
    keys = {f["key"] for f in svc.client(svc.alice).get(f"/campaigns/{cid}/zarr").json()["files"]}
    assert "zarr.json" in keys and not any("link" in k or k.startswith(".") for k in keys)


def test_caching_headers_and_byte_ranges(svc, finished):
    cid, path, _ = finished
    c = svc.client(svc.alice)
    chunk = next(f for f in c.get(f"/campaigns/{cid}/zarr").json()["files"] if f["key"].startswith("power/c/"))
    data = (Path(path) / chunk["key"]).read_bytes()
    r = c.get(f"/campaigns/{cid}/zarr/{chunk['key']}")
    assert r.content == data and r.headers["etag"].strip('"') == chunk["sha256"]
    assert "immutable" in r.headers["cache-control"]  # a campaign that succeeded: nothing rewrites its chunks
    meta = c.get(f"/campaigns/{cid}/zarr/zarr.json")
    assert "no-cache" in meta.headers["cache-control"] and json.loads(meta.content) == json.loads(
        (Path(path) / "zarr.json").read_text())
    assert c.get(f"/campaigns/{cid}/zarr/{chunk['key']}", headers={"If-None-Match": r.headers["etag"]}
                 ).status_code == 304
    part = c.get(f"/campaigns/{cid}/zarr/{chunk['key']}", headers={"Range": "bytes=2-5"})
    assert part.status_code == 206 and part.content == data[2:6]
    assert part.headers["content-range"] == f"bytes 2-5/{len(data)}"
    tail = c.get(f"/campaigns/{cid}/zarr/{chunk['key']}", headers={"Range": "bytes=-3"})
    assert tail.status_code == 206 and tail.content == data[-3:]
    assert c.get(f"/campaigns/{cid}/zarr/{chunk['key']}", headers={"Range": f"bytes={len(data)}-"}
                 ).status_code == 416


def test_sweep_fetch_copies_verifies_and_resumes(svc, finished, tmp_path):
    cid, path, _ = finished
    token_file = tmp_path / "token"
    token_file.write_text(svc.alice)
    out = tmp_path / "copy.zarr"
    cmd = [sys.executable, "-m", "sweep.cli", "fetch", cid, "-o", os.fspath(out), "--server", svc.url,
           "--token-file", os.fspath(token_file), "--json"]
    env = child_env(PYTHONPATH=os.getcwd())
    first = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    res = json.loads(first.stdout)
    assert res["fetched"] == res["files"] > 0 and res["complete"]
    xr.testing.assert_identical(disk_read(os.fspath(out)), disk_read(path))
    # damage one chunk and remove another: a second run fetches exactly those two
    chunks = sorted(p for p in (out / "max_re_lambda" / "c").rglob("*") if p.is_file())
    chunks[0].write_bytes(b"garbage")
    chunks[-1].unlink()
    second = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert json.loads(second.stdout)["fetched"] == 2
    xr.testing.assert_identical(disk_read(os.fspath(out)), disk_read(path))
    # `sweep open` reads the same atlas lazily
    opened = subprocess.run([sys.executable, "-m", "sweep.cli", "open", cid, "--server", svc.url, "--token-file",
                             os.fspath(token_file), "--json"], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=300)
    assert opened.returncode == 0, opened.stderr
    info = json.loads(opened.stdout)
    assert set(info["data_vars"]) == set(disk_read(path).data_vars)
    assert info["dims"] == {k: int(v) for k, v in disk_read(path).sizes.items()}
    bob_file = tmp_path / "bob"
    bob_file.write_text(svc.bob)
    denied = subprocess.run([*cmd[:-2], os.fspath(bob_file), "--json"], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=300)
    assert denied.returncode == 1 and "404" in denied.stderr


def test_the_heatmap_endpoint_matches_the_atlas(svc, finished):
    from sweep import plots
    from sweep.service.routes_dashboard import expand_cells

    cid, path, _ = finished
    r = svc.client(svc.alice).get(f"/campaigns/{cid}/heatmap", headers={"Accept-Encoding": "gzip"})
    assert r.headers.get("content-encoding") == "gzip"  # httpx decodes it
    hm = r.json()
    ds = disk_read(path)
    assert hm["points_drawn"] == int((ds.status.values != 0).sum())
    for p, cells in zip(hm["panels"], expand_cells(hm)):
        sl = ds.sel(branch=p["branch"], gamma=p["gamma"], h=p["h"])
        assert len(cells) == p["points_drawn"] == int((sl.status.values != 0).sum())
        for cell in cells:
            pt = sl.sel(omega=cell["omega"], c1=cell["c1"])
            v = float(pt.max_re_lambda)
            assert cell["status"] == {code: name for name, code in st.FLAGS.items()}[int(pt.status)]
            if np.isfinite(v):
                assert cell["max_re_lambda"] == pytest.approx(v, rel=5e-7, abs=0)  # 7 significant digits
                assert cell["power"] == pytest.approx(float(pt.power), rel=5e-7, abs=0)
                # RdBu_r: blue (b > r) where max Re lambda < 0, red where > 0 (the norm is centred at zero)
                r, b = int(cell["colour"][1:3], 16), int(cell["colour"][5:7], 16)
                if abs(v) > 1e-3:
                    assert (b > r) == (v < 0), (cell, v)
            else:
                assert cell["max_re_lambda"] is None
        # the grid contour of `sweep plot` (no traced boundaries yet): present where the panel has both classes
        ok = (sl.status == st.OK).transpose("c1", "omega").values
        lam = sl.max_re_lambda.transpose("c1", "omega").values
        stable = plots.stable_mask(np.where(ok, lam, np.nan), p["gamma"], p["h"]) & ok
        assert bool(p["contour"]) == bool(stable.any() and (ok & ~stable).any()), p["label"]
        assert p["boundaries"] is None


class TamperingProxy:
    """An HTTP proxy on 127.0.0.1 in front of the service that changes one byte of one key's body.

    ``fix_etag``: also send the ETag of the changed bytes (as a proxy that re-encodes would), so that only
    the manifest's SHA-256 can tell."""

    def __init__(self, upstream: str, key: str, fix_etag: bool):
        import hashlib
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        proxy = self
        self.hits = 0

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                headers = {k: v for k, v in self.headers.items() if k.lower() in ("authorization", "accept")}
                r = httpx.get(upstream + self.path, headers=headers, timeout=60)
                body, out = r.content, dict(r.headers)
                if self.path.endswith("/zarr/" + key):
                    proxy.hits += 1
                    body = bytes([body[0] ^ 0xFF]) + body[1:]
                    if fix_etag:
                        out["etag"] = f'"{hashlib.sha256(body).hexdigest()}"'
                self.send_response(r.status_code)
                for k, v in out.items():
                    if k.lower() not in ("content-length", "content-encoding", "transfer-encoding", "connection"):
                        self.send_header(k, v)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


def test_sweep_fetch_refuses_a_tampered_chunk_installs_nothing_and_resumes(svc, finished, tmp_path):
    cid, path, _ = finished
    token_file = tmp_path / "token"
    token_file.write_text(svc.alice)
    out = tmp_path / "copy.zarr"
    files = svc.client(svc.alice).get(f"/campaigns/{cid}/zarr").json()["files"]
    # the order in which `sweep fetch` copies (chunks first, deepest first, metadata last): a chunk in the middle
    order = sorted(files, key=lambda f: (f["key"].rsplit("/", 1)[-1] == "zarr.json", -f["key"].count("/"), f["key"]))
    chunks = [f["key"] for f in order if "/c/" in f["key"]]
    victim = chunks[len(chunks) // 2]
    env = child_env(PYTHONPATH=os.getcwd())

    def fetch(server: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sweep.cli", "fetch", cid, "-o", os.fspath(out), "--server",
                               server, "--token-file", os.fspath(token_file), "--json"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300)

    for fix_etag, says in ((False, "ETag"), (True, "manifest")):
        proxy = TamperingProxy(svc.url, victim, fix_etag)
        try:
            bad = fetch(proxy.url)
        finally:
            proxy.close()
        assert proxy.hits == 1
        assert bad.returncode == 1, bad.stdout
        assert victim in bad.stderr and says in bad.stderr and "run again" in bad.stderr, bad.stderr
        assert not (out / victim).exists()  # not installed
        assert not list(out.rglob("*.fetching")) and not (out / "zarr.json").exists()  # no store without its chunks
    kept = sum(1 for p in out.rglob("*") if p.is_file())
    assert kept >= len(chunks) // 2  # the verified files before it stay
    good = fetch(svc.url)  # resumed from the service directly: only what is missing
    assert good.returncode == 0, good.stderr
    res = json.loads(good.stdout)
    assert res["skipped"] == kept and res["fetched"] == res["files"] - kept
    xr.testing.assert_identical(disk_read(os.fspath(out)), disk_read(path))
    assert (out / victim).read_bytes() == (Path(path) / victim).read_bytes()


def _sse(response):
    """(event, id, data) of a server-sent event stream, one at a time."""
    event, eid, data = "message", None, ""
    for line in response.iter_lines():
        if line.startswith(":"):
            continue
        if not line:
            if data:
                yield event, eid, json.loads(data)
            event, eid, data = "message", None, ""
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("id:"):
            eid = line[3:].strip()
        elif line.startswith("data:"):
            data += line[5:].strip()


def test_the_list_stream_sends_changes_live_and_resumes_from_last_event_id(svc, finished):
    cid, _, _ = finished
    c = svc.client(svc.alice)
    mine = {x["id"] for x in c.get("/campaigns", params={"limit": 200}).json()["items"]}
    sse = {"Accept": "text/event-stream"}
    with svc.client(svc.bob, timeout=httpx.Timeout(30, read=20)) as bob, bob.stream("GET", "/events",
                                                                                   headers=sse) as r:
        first = next(_sse(r))
        assert first[0] == "ids" and not set(first[2]) & mine  # bob sees none of alice's campaigns
    with svc.client(svc.alice, timeout=httpx.Timeout(30, read=20)) as a, a.stream("GET", "/events", headers=sse) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        events = _sse(r)
        kind, _, ids = next(events)
        assert kind == "ids" and set(ids) == mine
        seen, last_id = {}, None
        for kind, eid, data in events:  # the snapshot: every campaign once, then the queue
            if kind == "campaign":
                seen[data["id"]] = data
                assert int(eid) >= int(last_id or 0)
                last_id = eid
            if kind == "queue":
                break
        assert set(seen) == mine
        assert seen[cid] == c.get(f"/campaigns/{cid}").json()
        # a change while connected arrives as it happens
        old = seen[cid]["priority"]
        assert c.patch(f"/campaigns/{cid}", json={"priority": old + 1}).status_code == 200
        for kind, eid, data in events:
            if kind == "campaign" and data["id"] == cid and data["priority"] == old + 1:
                last_id = eid
                break
    # a change while disconnected: the reconnection with Last-Event-ID gets it, and not the whole list again
    assert c.patch(f"/campaigns/{cid}", json={"priority": old + 2}).status_code == 200
    with svc.client(svc.alice, timeout=httpx.Timeout(30, read=20)) as a, a.stream(
            "GET", "/events", headers={**sse, "Last-Event-ID": last_id}) as r:
        events = _sse(r)
        assert next(events)[0] == "ids"
        again = {}
        for kind, eid, data in events:
            if kind == "campaign":
                again[data["id"]] = data
                assert int(eid) > int(last_id)
            if kind == "queue":
                break
        assert again[cid]["priority"] == old + 2
    assert c.patch(f"/campaigns/{cid}", json={"priority": old}).status_code == 200


def test_boundaries_are_traced_on_the_service_engine_as_sweep_boundaries_traces_them(svc, finished, tmp_path):
    import shutil

    from sweep import store as st_store
    from sweep.runner import run_boundaries

    cid, path, _ = finished
    c = svc.client(svc.alice)
    before = c.get(f"/campaigns/{cid}/boundaries").json()
    assert before["state"] == "none" and before["table"] is None
    assert svc.client(svc.bob).post(f"/campaigns/{cid}/boundaries").status_code == 404
    copy = tmp_path / "untraced.zarr"
    shutil.copytree(path, copy)
    r = c.post(f"/campaigns/{cid}/boundaries")
    assert r.status_code == 202 and r.json()["state"] in ("tracing", "traced"), r.text
    done = wait_for(lambda: [e for e in events(c, cid) if e["type"] == "boundaries"
                             and e["data"]["state"] != "tracing"], bool, timeout=600, interval=0.5)
    assert done[-1]["data"]["state"] == "traced", done[-1]
    got = c.get(f"/campaigns/{cid}/boundaries").json()
    assert got["state"] == "traced" and got["table"] is not None
    # the same tracing as `sweep boundaries` (the CLI's driver, on a LocalCluster of its own), value for value
    run_boundaries(copy, workers=1, say=None)
    want = st_store.open_boundaries(copy)
    assert want.sizes["point"] == len(got["table"]["points"]["omega"]) > 0
    for name, col in got["table"]["points"].items():
        np.testing.assert_allclose(np.array(col, dtype=float), want[name].values.astype(float), rtol=1e-12,
                                   err_msg=name, equal_nan=True)
    # the heatmap now draws the traced curves instead of the grid contour, every point of the table
    hm = c.get(f"/campaigns/{cid}/heatmap").json()
    assert hm["traced"] and all(p["contour"] == [] for p in hm["panels"])
    drawn = {(p["branch"], tuple(q)) for p in hm["panels"] for ln in p["boundaries"]["lines"] for q in ln["points"]}
    table = {(int(b), (float(f"{w:.7g}"), float(f"{c1:.7g}")))
             for b, w, c1 in zip(want.branch.values, want.omega.values, want.c1.values)}
    assert drawn == table
    key = next(f["key"] for f in c.get(f"/campaigns/{cid}/zarr").json()["files"] if f["key"].startswith("boundaries/"))
    assert "no-cache" in c.get(f"/campaigns/{cid}/zarr/{key}").headers["cache-control"]  # a retrace rewrites it


LIMITED_READER = """
import base64, logging, os, pickle, sys
import sweep
waits = []
class Count(logging.Handler):
    def emit(self, record):
        waits.append(record.getMessage())
logging.getLogger("sweep.service.atlas_http").addHandler(Count())
logging.getLogger("sweep.service.atlas_http").setLevel(logging.INFO)
url, cid, token = sys.argv[1], sys.argv[2], os.environ["READER_TOKEN"]
open(sys.argv[3], "w").close()  # the parent starts the hammer now
import time
while not os.path.exists(sys.argv[4]):  # and says when the bucket is empty
    time.sleep(0.05)
if sys.argv[5] == "plain":  # what a user without the middleware gets
    import xarray as xr
    try:
        xr.open_zarr(url + "/v1/campaigns/" + cid + "/zarr",
                     storage_options={"headers": {"Authorization": "Bearer " + token}}).load()
        sys.stdout.write("read")
    except Exception as exc:
        sys.stdout.write("failed: " + type(exc).__name__ + ": " + str(exc)[:300])
    sys.exit(0)
ds = sweep.open_atlas(cid, server=url, token=token).load()
sys.stdout.write(base64.b64encode(pickle.dumps((ds, waits))).decode())
"""


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    """A service with a low request rate (five a second, a burst of five)."""
    with running_service(tmp_path_factory.mktemp("atlas-http-limited"), "--workers", "1", "--rate-limit", "5",
                         "--rate-burst", "5") as service:
        yield service


def _read_hammered(svc, cid: str, tmp_path: Path, how: str) -> str:
    """A lazy read in a second process while 24 other clients keep alice's request bucket empty for 8 s."""
    ready, go = tmp_path / f"{how}.ready", tmp_path / f"{how}.go"
    env = child_env(READER_TOKEN=svc.alice, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen([sys.executable, "-c", LIMITED_READER, svc.url, cid, os.fspath(ready), os.fspath(go),
                             how], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(ready.exists, bool, timeout=300, interval=0.05)
        with hammered(svc, svc.alice, seconds=8) as refused:
            wait_for(lambda: sum(refused), bool, timeout=60, interval=0.05)  # the bucket is empty
            go.touch()
            out, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    return out


def test_a_lazy_read_waits_out_the_rate_limit(limited, tmp_path):
    """`sweep.open_atlas(ID, server=)` (what `sweep open` runs) meets 429s while other clients drain its
    user's bucket (24 connections, about 24 requests a second, against 5), waits their Retry-After (fsspec's
    aiohttp session with :func:`sweep.service.atlas_http.wait_out_429`) and reads the atlas on disk exactly;
    the same read through plain ``xr.open_zarr`` at the same moment fails with the 429 (the control: the
    hammer is effective)."""
    c = limited.client(limited.alice)
    cid = submit(c, tiny_spec(cells=11))
    wait_state(c, cid, ["succeeded"], timeout=600)
    path = c.get(f"/campaigns/{cid}/atlas").json()["path"]
    files = c.get(f"/campaigns/{cid}/zarr").json()["files"]
    assert len(files) > 20, "more files than the bucket holds"
    plain = _read_hammered(limited, cid, tmp_path, "plain")
    assert plain.startswith("failed:") and "429" in plain, plain
    ds, waits = pickle.loads(base64.b64decode(_read_hammered(limited, cid, tmp_path, "sweep")))
    assert waits and all("429 for GET /v1/campaigns/" in w for w in waits), waits
    xr.testing.assert_identical(ds, disk_read(path))
