"""The first `/summary` of a big atlas does not stall the service (issue: `sweep serve` on a shared machine).

Computing a summary reads three variables of the atlas (one chunk file per unit each) and builds one JSON
row per (branch, gamma, h): in a thread of the service it held the GIL in stretches of 100-500 ms (zarr's
per-chunk Python, ``json.dumps``), and every request waited. It now runs in a process of its own.

The atlas is synthetic: a campaign of 51,200 points (1,600 rows and units) submitted to a service whose
queue is held (no cluster), and its atlas written by the store's own template where the service expects it
(nothing computed: the summary reads the same chunk layout, every point "not computed"). A probe reads
`GET /v1/health` back to back, first quiet, then while the first `/summary` is computed (from its request
to its answer: gated on the answer, not on a clock). It asserts the share of the probe's time spent waiting
beyond 50 ms per request (long stalls; robust to the scattered delays of a loaded machine) and p99, each
against the quiet phase of the same test with slack; `-s` prints the figures. Loopback only; bounded in
count and time.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from tests.test_service_support import Service, unreachable_scheduler

pytestmark = pytest.mark.slow


def big_spec() -> dict:
    """51,200 points: 2 branches x 16 gamma x 50 h (1,600 summary rows, one unit each) x 8 c1 x 4 omega."""
    return {"lattice": {"cells": 10, "c2": 1.0, "boundary": "paper"},
            "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": 4}, "c1": {"start": 0.15, "stop": 0.75, "num": 8},
                     "h": {"start": 0.01, "stop": 0.3, "num": 50}, "gamma": {"start": 0.01, "stop": 0.1, "num": 16},
                     "branch": "both"},
            "solver": {"method": "phase-locked", "tol": 1e-10, "max_iter": 30},
            "run": {"c1_per_unit": 8}}


def write_template(spec: dict, store: Path) -> None:
    """The atlas of ``spec`` at ``store`` as the campaign engine makes it before its first unit."""
    from sweep.spec import parse_spec
    from sweep.store import create_or_open

    parsed = parse_spec({**spec, "run": {**spec["run"], "store": os.fspath(store)}})
    create_or_open(parsed, store)


def submit_big(svc: Service, client: httpx.Client, spec: dict | None = None) -> tuple[str, Path]:
    """Submit ``spec`` (default :func:`big_spec`) and write its atlas's template; its id and atlas path."""
    r = client.post("/campaigns", json=spec or big_spec())
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    store = Path(client.get(f"/campaigns/{cid}/atlas").json()["path"])
    write_template(spec or big_spec(), store)
    return cid, store


def _cpu(proc: psutil.Process) -> float:
    """The CPU seconds of ``proc`` itself (not of its children)."""
    t = proc.cpu_times()
    return t.user + t.system


def _stalled(latency: np.ndarray, over: float = 50.0, spikes: int = 2) -> float:
    """The share of the probe's time spent waiting beyond ``over`` ms per request, without its ``spikes``
    slowest requests (a loaded machine leaves a process without a core for up to a second or so, now and
    then, in either phase; a stalling loop does so again and again)."""
    latency = np.sort(latency)[:-spikes]
    return float(np.clip(latency - over, 0, None).sum() / latency.sum())


def _health_until(client: httpx.Client, done, n_max: int, proc: psutil.Process) -> tuple[np.ndarray, float]:
    """`/health` latencies (ms), back to back, until ``done()`` (at most ``n_max`` requests), and the CPU
    seconds ``proc`` used meanwhile."""
    out, cpu0 = [], _cpu(proc)
    while not done() and len(out) < n_max:
        t0 = time.perf_counter()
        assert client.get("/health").status_code == 200
        out.append((time.perf_counter() - t0) * 1000)
    return np.asarray(out), _cpu(proc) - cpu0


def test_first_summary_of_a_big_atlas_does_not_stall_the_loop(tmp_path):
    with unreachable_scheduler() as scheduler:
        # /health back to back is far over the default request rate (tests/test_service_ratelimit.py tests that
        # limit): this test measures the event loop, so its one client gets a rate it cannot reach
        svc = Service(tmp_path / "state", "--scheduler", scheduler, "--max-running", "0",
                      "--rate-limit", "100000", "--rate-burst", "100000")
        try:
            svc.start(connected=False, timeout=180)
            with svc.client(timeout=300) as c:
                cid, store = submit_big(svc, c)
                service = psutil.Process(svc.proc.pid)
                warm_until = time.monotonic() + 2  # the service settles after the submission
                _health_until(c, lambda: time.monotonic() > warm_until, 3000, service)
                # quiet: as many /health requests as the service answers in a few seconds
                quiet_until = time.monotonic() + 5
                quiet, quiet_cpu = _health_until(c, lambda: time.monotonic() > quiet_until, 3000, service)
                answer: dict = {}

                def ask() -> None:
                    with svc.client(timeout=600) as s:
                        answer["r"] = s.get(f"/campaigns/{cid}/summary")

                asker = threading.Thread(target=ask)
                asker.start()
                during, during_cpu = _health_until(c, lambda: not asker.is_alive(), 20000, service)
                asker.join(600)
            r = answer["r"]
            assert r.status_code == 200, r.text
            assert len(r.json()["rows"]) == 1600
            assert all(row["computed"] == 0 and row["points"] == 32 for row in r.json()["rows"])
            assert during.size >= 50, during.size  # the summary took a while: the probe saw it
            q99, d99 = np.percentile(quiet, 99), np.percentile(during, 99)
            computed = [line for line in svc.log().splitlines() if f"summary of atlas {store.name[:12]}" in line]
            assert len(computed) == 1, computed
            seconds = float(computed[0].split(" computed in ")[1].split()[0])
            # the service's own CPU during the summary beyond what its /health answers cost when quiet
            extra_cpu = during_cpu - quiet_cpu / quiet.size * during.size
            qs, ds = _stalled(quiet), _stalled(during)
            print(f"/health quiet n {quiet.size} p99 {q99:.1f} max {quiet.max():.1f} ms; during the summary "
                  f"n {during.size} p99 {d99:.1f} max {during.max():.1f} ms; "
                  f"stalled share {qs:.4f} -> {ds:.4f}; summary {seconds:.1f} s; "
                  f"service CPU quiet {quiet_cpu:.2f} s, during {during_cpu:.2f} s, extra {extra_cpu:.2f} s")
            # The bounds, with slack for a loaded machine (single runs at load average 15-19 on 2 cores): in a
            # thread of the service (before), the probe spent 9.9 % of its time waiting beyond 50 ms per request
            # (p99 12 -> 105 ms; another run 9 -> 101 ms); in a process of its own, 0.1 % (p99 6 -> 11 ms).
            # (Before the two slowest requests of each phase were left out: one run of each kind had a single
            # 0.5-1.5 s wait for a core in one phase.)
            assert ds <= 2 * qs + 0.02, f"/health waited beyond 50 ms for {ds:.1%} of the time (quiet: {qs:.1%})"
            assert d99 <= 3 * q99 + 20, f"/health p99 {q99:.1f} ms quiet, {d99:.1f} ms during the first summary"
        finally:
            svc.stop()
