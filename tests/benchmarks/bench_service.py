"""The service under read load: p99 latency of 100 concurrent `GET /v1/campaigns/{id}` while a campaign runs,
and that campaign's throughput against the same campaign with no requests.

    python tests/benchmarks/bench_service.py [--repeat 2] [--c1 192] [--burst 100] [--interval 1.0]

One `sweep serve` (embedded LocalCluster, 2 worker processes) on 127.0.0.1 in a temporary state
directory. Each repetition runs the campaign twice from an empty atlas (DELETE ?purge_atlas=true in
between): once quiet, once while a load process sends bursts of ``--burst`` concurrent GETs every
``--interval`` seconds (one kept-alive connection per request, a raw asyncio client). Throughput = points / (last unit
event - first progress event) of the run, from the service's own event log. Targets (the issue): p99
under 50 ms, loaded throughput within 5 % of quiet. On one machine the load generator shares the cores
with the workers, so each run also reports the CPU share the service process and the load generator
took (cpu_share_*): the loss a loaded run cannot avoid. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[2]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from tests.test_service_support import Service, add_token, events, tiny_spec, wait_state  # noqa: E402


def bench_spec(n_c1: int, c1_per_unit: int = 2) -> dict:
    spec = tiny_spec(cells=12, c1={"start": 0.1, "stop": 0.9, "num": n_c1}, omega={"start": -0.1, "stop": 0.6,
                                                                                     "num": 40})
    spec["run"]["c1_per_unit"] = c1_per_unit
    return spec


def _load(port: int, token: str, ids, ready, burst: int, interval: float, stop, out) -> None:
    """Bursts of ``burst`` concurrent GETs, one per kept-alive connection (a raw asyncio HTTP/1.1 client:
    httpx's pool, at 100 concurrent requests, costs more than the server and would measure itself).

    Started before the campaign: it imports and connects, sets ``ready``, then waits for the campaign id
    on ``ids``, so that its own start-up is not counted against the campaign it loads."""

    async def main():
        conns = [await asyncio.open_connection("127.0.0.1", port) for _ in range(burst)]
        ready.set()
        cid = await asyncio.to_thread(ids.get)
        cpu0 = time.process_time()
        request = (f"GET /v1/campaigns/{cid} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                   f"Authorization: Bearer {token}\r\n\r\n").encode()

        async def one(reader, writer) -> float:
            t = time.perf_counter()
            writer.write(request)
            await writer.drain()
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head.split(b" ", 2)[1])
            length = next(int(line.split(b":")[1]) for line in head.split(b"\r\n")
                          if line.lower().startswith(b"content-length"))
            await reader.readexactly(length)
            if status != 200:
                raise RuntimeError(f"GET returned {status}")
            return time.perf_counter() - t

        latencies = []
        while not stop.is_set():
            t0 = time.perf_counter()
            latencies += await asyncio.gather(*(one(r, w) for r, w in conns))
            await asyncio.sleep(max(interval - (time.perf_counter() - t0), 0))
        for _, w in conns:
            w.close()
        out.put((latencies, time.process_time() - cpu0))

    asyncio.run(main())


def _throughput(client: httpx.Client, cid: str) -> tuple[float, int]:
    evs = events(client, cid)
    t = lambda e: datetime.fromisoformat(e["time"]).timestamp()  # noqa: E731
    start = max(t(e) for e in evs if e["type"] == "progress")
    units = [e for e in evs if e["type"] == "unit"]
    points = sum(e["data"]["points"] for e in units)
    return points / (max(t(e) for e in units) - start), points


def run_once(svc: Service, client: httpx.Client, token: str, spec: dict, load: bool, burst: int,
             interval: float) -> dict:
    import psutil

    server = psutil.Process(svc.proc.pid)
    latencies: list[float] = []
    load_cpu = 0.0
    proc = None
    if load:
        ctx = mp.get_context("spawn")
        stop, ready, ids, out = ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
        proc = ctx.Process(target=_load, args=(svc.port, token, ids, ready, burst, interval, stop, out))
        proc.start()
        if not ready.wait(60):
            raise RuntimeError("the load generator did not start")
    cpu0, t0 = sum(server.cpu_times()[:2]), time.perf_counter()
    r = client.post("/campaigns", json=spec)
    r.raise_for_status()
    cid = r.json()["id"]
    if load:
        ids.put(cid)
    try:
        wait_state(client, cid, "succeeded", timeout=600)
    finally:
        if proc is not None:
            stop.set()
            latencies, load_cpu = out.get(timeout=60)
            proc.join(timeout=30)
    wall = time.perf_counter() - t0
    server_cpu = sum(server.cpu_times()[:2]) - cpu0  # the service process only (its workers are children)
    rate, points = _throughput(client, cid)
    client.delete(f"/campaigns/{cid}", params={"purge_atlas": "true"}).raise_for_status()
    # the share of the machine's cores that the service process and the load generator took from the workers
    res = {"load": load, "points": points, "points_per_second": rate,
           "cpu_share_service": server_cpu / (wall * os.cpu_count()),
           "cpu_share_load": load_cpu / (wall * os.cpu_count())}
    if latencies:
        lat = np.asarray(latencies) * 1000
        res.update(requests=len(lat), p50_ms=float(np.percentile(lat, 50)), p99_ms=float(np.percentile(lat, 99)),
                   max_ms=float(lat.max()), _latencies_ms=lat)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--c1", type=int, default=192, help="c1 values (the campaign's size: 2 x c1 x 40 points)")
    ap.add_argument("--c1-per-unit", type=int, default=2, help="unit size (2: 80-point units of ~0.1 s)")
    ap.add_argument("--burst", type=int, default=100)
    ap.add_argument("--interval", type=float, default=1.0)
    args = ap.parse_args()
    spec = bench_spec(args.c1, args.c1_per_unit)
    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state"
        token = add_token(state, "bench")
        # the load is a hundred pollers' worth from one token: over the per-user request rate it measures
        # the poll path, not the rate limit (sweep.service.ratelimit), so the limit is raised above it
        rate = max(100.0, 4 * args.burst / args.interval)
        svc = Service(state, "--workers", "2", "--rate-limit", f"{rate:g}",
                      "--rate-burst", str(max(500, 4 * args.burst)))
        svc.start()
        try:
            with svc.client(token) as client:
                warm = run_once(svc, client, token, bench_spec(4), False, args.burst, args.interval)  # imports, JIT
                runs = []
                for _ in range(args.repeat):
                    runs.append(run_once(svc, client, token, spec, False, args.burst, args.interval))
                    runs.append(run_once(svc, client, token, spec, True, args.burst, args.interval))
        finally:
            svc.stop()
    quiet = [r["points_per_second"] for r in runs if not r["load"]]
    loaded = [r for r in runs if r["load"]]
    # each loaded run against the quiet run just before it (the machine's own load drifts between pairs)
    pair_ratios = [lo["points_per_second"] / q for lo, q in zip(loaded, quiet, strict=True)]
    pooled = np.concatenate([r.pop("_latencies_ms") for r in loaded])
    print(json.dumps({
        "warmup_points_per_second": warm["points_per_second"],
        "runs": runs,
        "quiet_points_per_second": float(np.mean(quiet)),
        "loaded_points_per_second": float(np.mean([r["points_per_second"] for r in loaded])),
        "throughput_ratio": float(np.mean([r["points_per_second"] for r in loaded]) / np.mean(quiet)),
        "pair_ratios": pair_ratios,
        "median_pair_ratio": float(np.median(pair_ratios)),
        "p50_ms": float(np.percentile(pooled, 50)),  # over every request of every loaded run
        "p99_ms": float(np.percentile(pooled, 99)),
        "worst_run_p99_ms": float(max(r["p99_ms"] for r in loaded)),
        "requests": int(pooled.size),
        "load_average": os.getloadavg(),
    }, indent=1))


if __name__ == "__main__":
    main()
