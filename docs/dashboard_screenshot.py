"""Regenerate the README's screenshot of the dashboard (docs/figures/dashboard.png) with headless Chromium.

    python docs/dashboard_screenshot.py [-o docs/figures/dashboard.png] [--chromium /usr/bin/chromium]

Starts a `sweep serve` on 127.0.0.1 in a temporary state directory (one worker), submits a small campaign
(6 omega x 4 c1, both branches, Gamma = 0.04, h = 0.05, 10 cells: 48 points), waits for it, traces its
boundaries through ``POST /v1/campaigns/{id}/boundaries``, then opens the campaign page in Chromium
(Playwright with the system browser; ``apt-get install -y chromium``), hovers a stable cell of the s = -1
panel and saves a 1100 x 800 screenshot of the page. Takes one to a few minutes.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, os.fspath(ROOT))

from tests.test_service_support import Service, add_token, events, tiny_spec, wait_for, wait_state  # noqa: E402

SPEC = tiny_spec(cells=10)  # 6 omega x 4 c1 x 2 branches = 48 points; its s = -1 panel has a stability boundary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=os.fspath(ROOT / "docs" / "figures" / "dashboard.png"))
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state"
        token = add_token(state, "alice")
        svc = Service(state, "--workers", "1", "--max-running", "1").start(timeout=600)
        try:
            c = svc.client(token, timeout=120)
            cid = c.post("/campaigns", json=SPEC).json()["id"]
            wait_state(c, cid, ["succeeded"], timeout=1800)
            assert c.post(f"/campaigns/{cid}/boundaries").status_code == 202
            done = wait_for(lambda: [e for e in events(c, cid) if e["type"] == "boundaries"
                                     and e["data"]["state"] != "tracing"], bool, timeout=1800, interval=1)
            assert done[-1]["data"]["state"] == "traced", done[-1]
            hm = c.get(f"/campaigns/{cid}/heatmap").json()
            panel = next(p for p in hm["panels"] if p["branch"] == -1)
            # a stable cell next to the traced curve: the one whose max Re lambda is closest below zero
            k = max((k for k, s in enumerate(panel["stability"]) if s == 1),
                    key=lambda k: panel["max_re_lambda"][k])
            omega, c1 = panel["omega"][k % len(panel["omega"])], panel["c1"][k // len(panel["omega"])]
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=args.chromium, headless=True,
                                            args=["--headless", "--no-sandbox", "--disable-gpu"])
                page = browser.new_page(viewport={"width": 1100, "height": 800})
                page.goto(f"{svc.url}/ui")
                page.fill("#token", token)
                page.click("#login-form button")
                page.wait_for_selector("#list[data-live='stream']")
                page.goto(f"{svc.url}/ui#/c/{cid}")
                page.wait_for_selector("#panels[data-traced='1'] polyline.boundary", timeout=120_000)
                page.wait_for_selector("#summary tbody tr")
                cell = page.evaluate_handle("([w, c]) => [...document.querySelectorAll(\"svg[data-branch='-1'] "
                                            "rect.cell\")].find(r => +r.dataset.omega === w && +r.dataset.c1 === c)",
                                            [omega, c1])
                cell.as_element().hover()
                page.wait_for_selector("#tip:not([hidden])")
                time.sleep(0.3)  # let the tooltip paint
                page.screenshot(path=args.output)
                browser.close()
        finally:
            svc.stop()
    print(f"wrote {args.output} (campaign {cid}: {hm['points_drawn']} points, traced)")


if __name__ == "__main__":
    main()
