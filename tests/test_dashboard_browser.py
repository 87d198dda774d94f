"""The dashboard (issue 15) in a real headless Chromium driven by Playwright, against a real `sweep serve`.

Log in with a token (kept in sessionStorage: not in the URL, no cookie), submit a small campaign through
the API, watch the page's progress reach 100 %, then check the heatmap against the atlas on disk: one drawn
cell per committed point, the most stable point blue and the most unstable red (RdBu_r centred at zero),
below-onset points (nu_s = omega - s chi <= 0, eq:nu_s_def) light grey, and the hover text of a cell
carrying the atlas's numbers. A failed-points fixture (a unit committed as failed, as the driver does
when a task keeps failing) turns its points mid grey with status ``failed``; a cancelled campaign
resubmitted from the page's button resumes and reaches 100 %. The list follows the per-user event stream
(a new campaign and its state change appear without a reload and without a single poll; the page
reconnects with Last-Event-ID when the server closes the stream, and falls back to polling when the stream
cannot be opened). The traced boundaries (the page's button, traced on the service's engine) are drawn
with the line styles of `sweep plot`, their points those of the atlas's ``boundaries`` table, and the grid
contour before them. Screenshots go to the test's tmp directory on failure. Without Chromium (or
Playwright) the tests skip locally and fail when ``CI=true``.
"""

import contextlib
import os
import re
import shutil

import numpy as np
import pytest
import xarray as xr

from tests.test_service_support import (
    Service,
    add_token,
    hammered,
    running_service,
    tiny_spec,
    wait_for,
    wait_state,
    wait_units,
)
from workers import closed_forms as cf
from workers import status as st

pytestmark = [pytest.mark.slow]

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
INSTALL = "apt-get install -y chromium (and pip install playwright; never `playwright install`)"


def _chromium() -> str | None:
    for path in ("/usr/bin/chromium", shutil.which("chromium") or "", shutil.which("chromium-browser") or ""):
        if path and os.access(path, os.X_OK):
            return path
    return None


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if exe is None or sync_playwright is None:
        what = "no Chromium found" if exe is None else "the playwright package is missing"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{what}: the browser test must run in CI ({INSTALL})")
        pytest.skip(f"{what}; install with: {INSTALL}")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("dashboard-state")
    # event streams closed after 8 s: the pages must reconnect (with Last-Event-ID) to follow anything longer
    service = Service(state, "--workers", "1", "--max-running", "2", env={"SWEEP_SERVE_STREAM_MAX_SECONDS": "8"})
    service.alice = add_token(state, "alice")
    try:
        service.start(timeout=300)
        yield service
    finally:
        service.stop()


@contextlib.contextmanager
def new_page(browser, out, timeout_ms: int = 60_000):
    """A page in a context of its own (closed after), its errors in ``pg.errors``, ``pg.out`` for screenshots."""
    context = browser.new_context(viewport={"width": 1300, "height": 1000})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors, pg.out = errors, out
    pg.set_default_timeout(timeout_ms)
    try:
        yield pg
    finally:
        context.close()


@pytest.fixture
def page(browser, svc, tmp_path):
    """A fresh page; a test body runs inside ``with shots(pg):`` so that a failure saves a screenshot."""
    with new_page(browser, tmp_path) as pg:
        yield pg


@contextlib.contextmanager
def shots(pg):
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            pg.screenshot(path=os.fspath(pg.out / "failure.png"), full_page=True)
            print(f"screenshot of the failure: {pg.out / 'failure.png'}")
        raise


def login(pg, svc) -> None:
    pg.goto(f"{svc.url}/ui")
    pg.fill("#token", svc.alice)
    pg.click("#login-form button")
    pg.wait_for_selector("#list:not([hidden])")
    assert pg.evaluate("sessionStorage.getItem('sweep-token')") == svc.alice
    assert pg.evaluate("document.cookie") == ""
    assert svc.alice not in pg.url


def wait_done(pg, cid: str, timeout_ms: int = 900_000) -> None:
    pg.wait_for_function("id => { const p = document.getElementById('c-progress');"
                         " return p && p.dataset.state === 'succeeded' && p.textContent.includes('(100 %)'); }",
                         arg=cid, timeout=timeout_ms)


def cells(pg) -> list[dict]:
    return pg.eval_on_selector_all("rect.cell", "rs => rs.map(r => ({omega: +r.dataset.omega, c1: +r.dataset.c1, "
                                   "fill: r.getAttribute('fill'), status: r.dataset.status, "
                                   "panel: r.ownerSVGElement.dataset.branch}))")


def rgb(hex_colour: str) -> tuple[int, int, int]:
    return tuple(int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))


def numbers(text: str) -> dict[str, float | str]:
    out: dict[str, float | str] = {}
    for key, value in re.findall(r"(ω|c1|max Re λ|Im λ|power|verdict|status) = (\S+)", text):
        try:
            out[key] = float(value)
        except ValueError:
            out[key] = value
    return out


def atlas_of(c, cid: str) -> xr.Dataset:
    return xr.open_zarr(c.get(f"/campaigns/{cid}/atlas").json()["path"]).load()


def hover(pg, branch: int, omega: float, c1: float) -> dict:
    from playwright.sync_api import Error as PlaywrightError

    for attempt in range(5):  # the page may redraw the heatmap (a late event) between the look-up and the hover
        cell = pg.evaluate_handle("([b, w, c]) => [...document.querySelectorAll(`svg[data-branch='${b}'] rect.cell`)]"
                                  ".find(r => +r.dataset.omega === w && +r.dataset.c1 === c)", [branch, omega, c1])
        try:
            cell.as_element().hover()
            break
        except PlaywrightError as exc:
            if "not attached" not in str(exc) or attempt == 4:
                raise
    pg.wait_for_selector("#tip:not([hidden])")
    return numbers(pg.inner_text("#tip"))


def test_login_progress_and_the_heatmap_match_the_atlas(page, svc):
    pg, c = page, svc.client(svc.alice)
    with shots(pg):
        login(pg, svc)
        cid = c.post("/campaigns", json=tiny_spec(cells=9)).json()["id"]
        pg.wait_for_selector(f'#campaigns tr[data-id="{cid}"]')  # the list picks it up live
        pg.click(f'#campaigns tr[data-id="{cid}"] a')
        wait_done(pg, cid)
        ds = atlas_of(c, cid)
        committed = int((ds.status.values != st.NOT_COMPUTED).sum())
        pg.wait_for_function(f"() => document.querySelectorAll('rect.cell').length === {committed}")
        drawn = cells(pg)
        assert len(drawn) == committed == ds.status.size
        ok = ds.status == st.OK
        v = ds.max_re_lambda.where(ok)
        assert np.isfinite(v.values).any(), "the tiny grid has states"
        stable = v.where(v == v.min(), drop=True)
        unstable = v.where(v == v.max(), drop=True)
        by_key = {(int(d["panel"]), d["omega"], d["c1"]): d for d in drawn}
        for pt, want in ((stable, "blue"), (unstable, "red")):
            b, w, c1 = int(pt.branch[0]), float(pt.omega[0]), float(pt.c1[0])
            value = float(pt.values.ravel()[np.isfinite(pt.values.ravel())][0])
            r, _, bl = rgb(by_key[(b, w, c1)]["fill"])
            if want == "blue":
                assert value < 0 and bl > r + 40, (value, by_key[(b, w, c1)])
            else:
                if value > 1e-6:  # an unstable point exists on this grid
                    assert r > bl + 40, (value, by_key[(b, w, c1)])
            tip = hover(pg, b, w, c1)
            point = ds.sel(branch=b, omega=w, c1=c1).isel(gamma=0, h=0)
            assert tip["ω"] == pytest.approx(w, rel=1e-12) and tip["c1"] == pytest.approx(c1, rel=1e-12)
            assert tip["max Re λ"] == pytest.approx(float(point.max_re_lambda), rel=1e-5)
            assert tip["Im λ"] == pytest.approx(float(point.leading_imag), rel=1e-5, abs=1e-300)
            assert tip["power"] == pytest.approx(float(point.power), rel=1e-5)
            assert tip["status"] == "ok"
        # below onset (closed form nu_s <= 0): light grey, the colour of `sweep plot`
        g, h = float(ds.gamma[0]), float(ds.h[0])
        below = [d for d in drawn if cf.nu_of_omega(d["omega"], h, g, int(d["panel"])) <= 0]
        assert below and all(d["fill"] == "#cccccc" and d["status"] == "below_onset" for d in below)
        assert pg.locator("#summary tbody tr").count() == ds.sizes["branch"]
        assert pg.locator("#events li").count() > 0
        assert not pg.errors, pg.errors


def test_failed_points_are_drawn_as_failed(page, svc):
    from sweep.plan import make_plan
    from sweep.spec import parse_spec
    from sweep.store import write_failed

    pg, c = page, svc.client(svc.alice)
    with shots(pg):
        spec = tiny_spec(cells=8)
        cid = c.post("/campaigns", json=spec).json()["id"]
        wait_state(c, cid, ["succeeded"], timeout=900)
        path = c.get(f"/campaigns/{cid}/atlas").json()["path"]
        plan = make_plan(parse_spec({**spec, "run": {**spec["run"], "store": path}}))
        unit = next(plan.units())
        n_failed = plan.points(unit)
        write_failed(path, unit)  # the fixture: the first unit committed as failed, as the driver leaves it
        ds = atlas_of(c, cid)
        assert (ds.status.values == st.FAILED).sum() == n_failed
        login(pg, svc)
        pg.goto(f"{svc.url}/ui#/c/{cid}")
        wait_done(pg, cid)
        pg.wait_for_function(f"() => document.querySelectorAll('rect.cell[data-status=\"failed\"]').length"
                             f" === {n_failed}")
        drawn = [d for d in cells(pg) if d["status"] == "failed"]
        assert {d["fill"] for d in drawn} == {"#737373"}  # mid grey: no state
        d = drawn[0]
        tip = hover(pg, int(d["panel"]), d["omega"], d["c1"])
        assert tip["status"] == "failed" and tip["max Re λ"] == "—"
        summary_failed = pg.eval_on_selector_all("#summary tbody tr", "rs => rs.map(r => +r.children[6].textContent)")
        assert sum(summary_failed) == n_failed


def test_a_cancelled_campaign_resumed_from_the_page_reaches_100(page, svc):
    pg, c = page, svc.client(svc.alice)
    with shots(pg):
        spec = tiny_spec(cells=12, c1={"start": 0.15, "stop": 0.75, "num": 4}, omega={"start": -0.1, "stop": 0.6,
                                                                                        "num": 8})
        spec["run"].update(c1_per_unit=1, window=1)
        cid = c.post("/campaigns", json=spec).json()["id"]
        login(pg, svc)
        pg.goto(f"{svc.url}/ui#/c/{cid}")
        wait_units(c, cid, 1, timeout=900)
        pg.click("#c-cancel")
        row = wait_state(c, cid, ["cancelled", "succeeded"], timeout=900)
        pg.wait_for_function("s => document.getElementById('c-progress').dataset.state === s", arg=row["state"])
        done_before = row["progress"]["points_done"]
        pg.wait_for_function(f"() => document.querySelectorAll('rect.cell').length === {done_before}")
        if row["state"] == "cancelled":
            pg.fill("#c-priority", "5")
            pg.click("#c-priority-set")
            pg.wait_for_selector("#c-action-msg:has-text('priority set')")
            assert c.get(f"/campaigns/{cid}").json()["priority"] == 5
            pg.click("#c-resubmit")
        wait_done(pg, cid)
        total = c.get(f"/campaigns/{cid}").json()["progress"]["points_total"]
        pg.wait_for_function(f"() => document.querySelectorAll('rect.cell').length === {total}")
        assert c.get(f"/campaigns/{cid}").json()["runs"] >= (2 if row["state"] == "cancelled" else 1)
        assert not pg.errors, pg.errors


def test_the_list_follows_the_event_stream_without_polling(page, svc):
    pg, c = page, svc.client(svc.alice)
    with shots(pg):
        requests: list[tuple[str, dict]] = []
        pg.on("request", lambda r: requests.append((r.url, r.headers)))
        login(pg, svc)
        pg.wait_for_selector("#list[data-live='stream']")
        start = len(requests)
        cid = c.post("/campaigns", json=tiny_spec(cells=11, c1={"start": 0.2, "stop": 0.7, "num": 4})).json()["id"]
        pg.wait_for_selector(f'#campaigns tr[data-id="{cid}"]')  # a new campaign appears
        assert c.post(f"/campaigns/{cid}/cancel").status_code == 202
        row = wait_state(c, cid, ["cancelled", "succeeded"], timeout=900)
        state = row["state"]
        pg.wait_for_selector(f'#campaigns tr[data-id="{cid}"][data-state="{state}"]')  # and its state changes
        assert pg.inner_text(f'#campaigns tr[data-id="{cid}"] td.points').startswith(
            f"{row['progress']['points_done']}/{row['progress']['points_total']}")
        # the server closes a stream after 8 s: the page has reconnected, from where it was
        pg.wait_for_function("() => +document.getElementById('list').dataset.connections >= 2", timeout=120_000)
        later = requests[start:]
        polls = [u for u, _ in later if re.search(r"/v1/(campaigns(\?|$)|queue)", u)]
        assert polls == [], polls
        streams = [h for u, h in later if u.endswith("/v1/events")]
        assert len(streams) >= 1 and any(h.get("last-event-id", "").isdigit() for h in streams), streams
        assert pg.evaluate("document.getElementById('list').dataset.live") == "stream"
        # no stream (a proxy that cannot pass one): the list falls back to polling, and still shows the campaigns
        pg.route("**/v1/events", lambda route: route.abort())
        pg.reload()
        pg.wait_for_selector("#list[data-live='poll']", timeout=60_000)
        pg.wait_for_selector(f'#campaigns tr[data-id="{cid}"][data-state="{state}"]')
        assert not pg.errors, pg.errors


@pytest.mark.timeout(1800)  # a campaign and its tracing: on a loaded 2-core machine more than the default 600 s
def test_traced_boundaries_are_drawn_as_the_boundaries_table_with_the_styles_of_sweep_plot(page, svc):
    from sweep import store as st_store
    from workers import boundaries as wb

    pg, c = page, svc.client(svc.alice)
    with shots(pg):
        cid = c.post("/campaigns", json=tiny_spec(cells=10)).json()["id"]
        login(pg, svc)
        pg.goto(f"{svc.url}/ui#/c/{cid}")
        wait_done(pg, cid)
        hm = c.get(f"/campaigns/{cid}/heatmap").json()
        contours = sum(len(p["contour"]) for p in hm["panels"])
        assert contours > 0 and not hm["traced"]  # the s = -1 panel has stable and unstable points
        pg.wait_for_function(f"() => document.querySelectorAll('polyline.contour').length === {contours}")
        pg.click("#c-trace")
        pg.wait_for_selector("#panels[data-traced='1']", timeout=900_000)
        assert pg.locator("polyline.contour").count() == 0  # the traced curves replace the grid contour
        table = st_store.open_boundaries(c.get(f"/campaigns/{cid}/atlas").json()["path"])
        assert table is not None and table.sizes["point"] > 0
        drawn = pg.eval_on_selector_all("polyline.boundary", "ls => ls.map(l => ({branch: +l.ownerSVGElement.dataset"
                                        ".branch, kind: l.dataset.kind, type: l.dataset.type, data: l.dataset.points,"
                                        " pix: l.getAttribute('points'), dash: l.getAttribute('stroke-dasharray'), "
                                        "stroke: l.getAttribute('stroke'), width: l.getAttribute('stroke-width'), "
                                        "left: +l.ownerSVGElement.dataset.left, top: +l.ownerSVGElement.dataset.top, "
                                        "cw: +l.ownerSVGElement.dataset.cw, ch: +l.ownerSVGElement.dataset.ch}))")
        assert drawn
        axes = {p["branch"]: (np.array(p["omega"]), np.array(p["c1"])) for p in hm["panels"]}
        seen = set()
        for line in drawn:
            data = np.array([[float(v) for v in q.split(",")] for q in line["data"].split()])
            pix = np.array([[float(v) for v in q.split(",")] for q in line["pix"].split()])
            seen |= {(line["branch"], w, c1) for w, c1 in data.tolist()}
            # the pixels are the points: back through the panel's axes (cell centres at the grid values)
            omega, c1 = axes[line["branch"]]
            jx = (pix[:, 0] - line["left"]) / line["cw"] - 0.5
            iy = len(c1) - 0.5 - (pix[:, 1] - line["top"]) / line["ch"]
            np.testing.assert_allclose(np.interp(jx, np.arange(len(omega)), omega), data[:, 0],
                                       atol=0.006 / line["cw"] * np.diff(omega).max())
            np.testing.assert_allclose(np.interp(iy, np.arange(len(c1)), c1), data[:, 1],
                                       atol=0.006 / line["ch"] * np.diff(c1).max())
            # `sweep plot`'s styles: solid exponential, dash-dotted oscillatory (dashes scaled by the width)
            style = {"exponential": None, "oscillatory": "6.5,1.95,1.3,1.95"}
            if line["kind"] == "stability":
                assert line["dash"] == style[line["type"]] and line["stroke"] == "#000000" and line["width"] == "1.3"
        # every point of the table is drawn, to the page's display precision (7 significant digits)
        want = {(int(b), float(f"{w:.7g}"), float(f"{c1:.7g}"))
                for b, w, c1 in zip(table.branch.values, table.omega.values, table.c1.values)}
        assert seen == want
        for flag, selector in (("type_change", "circle.codim2-type_change"), ("band_edge", "rect.codim2-band_edge")):
            assert pg.locator(selector).count() == int((table.flag.values == wb.FLAGS[flag]).sum()), flag
        assert not pg.errors, pg.errors


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    """A service with a low request rate (four a second, a burst of four): the page meets its 429s while
    the hammer's 24 connections ask about 24 times a second."""
    with running_service(tmp_path_factory.mktemp("dashboard-limited"), "--workers", "1", "--rate-limit", "4",
                         "--rate-burst", "4") as service:
        yield service


@pytest.mark.timeout(1800)  # a service of its own and a campaign: on a loaded 2-core machine more than 600 s
def test_the_page_waits_out_the_rate_limit(browser, limited, tmp_path):
    """The page meets 429s while other clients drain its user's bucket (during the login and while a campaign
    is opened, each time until the page has been refused once): the GETs and the event streams wait the
    Retry-After (counted in body[data-rate-waits]) and the page ends as it would without them (the list,
    the campaign at 100 %, one cell per point), with no error on the page."""
    c = limited.client(limited.alice)
    cid = c.post("/campaigns", json=tiny_spec(cells=9)).json()["id"]
    wait_state(c, cid, ["succeeded"], timeout=900)
    ds = atlas_of(c, cid)
    refused = []
    with new_page(browser, tmp_path, timeout_ms=120_000) as pg, shots(pg):
        pg.on("response", lambda r: refused.append(r.url) if r.status == 429 else None)
        pg.goto(f"{limited.url}/ui")
        # the hammer stops at the page's first 429 of each phase, so that the page's retries then succeed
        with hammered(limited, limited.alice, until=lambda: len(refused) >= 1) as hammer:
            wait_for(lambda: sum(hammer), bool, timeout=60, interval=0.02)  # the bucket is empty now
            pg.fill("#token", limited.alice)
            pg.click("#login-form button")
            pg.wait_for_selector(f'#campaigns tr[data-id="{cid}"][data-state="succeeded"]')
        waits_list = int(pg.evaluate("+(document.body.dataset.rateWaits || 0)"))
        before = len(refused)
        with hammered(limited, limited.alice, until=lambda: len(refused) > before) as hammer:
            wait_for(lambda: sum(hammer), bool, timeout=60, interval=0.02)
            pg.click(f'#campaigns tr[data-id="{cid}"] a')
            wait_done(pg, cid)
            pg.wait_for_function(f"() => document.querySelectorAll('rect.cell').length === {ds.status.size}")
        waits = int(pg.evaluate("+(document.body.dataset.rateWaits || 0)"))
        page_429 = [u for u in refused if "/v1/" in u]
        assert waits_list >= 1 and waits > waits_list, (waits_list, waits, page_429)
        assert len(page_429) == waits, (waits, page_429)  # every 429 the page met was waited out
        assert pg.locator("#summary tbody tr").count() == ds.sizes["branch"]
        assert pg.inner_text("#rate-line") == ""
        assert not pg.errors, pg.errors
