"""One user abuses the service, another uses it: p99 of `/health` and of the other user's campaign progress,
quiet and under abuse.

    python tests/benchmarks/bench_abuse.py [--seconds 20] [--summaries 6] [--streams 100] [--idle 300] [--pin]
                                           [--pause 0]

One `sweep serve` (embedded cluster, 2 worker processes) on 127.0.0.1 in a temporary state directory,
two tokens. ``mallory`` first computes a campaign of many (branch, gamma, h) rows (a costly `/summary`).
Then mallory submits a second campaign (it runs, and her streams follow it), ``bob`` submits one (both of
``--victim-cells`` cells, so that they still run when the abused phase ends: ``comparable`` in the output,
and ``within_target`` is null otherwise; at 12 cells they finished early on a fast machine), and a
probe reads `GET /v1/health` and bob's `GET /v1/campaigns/{id}`
one after the other for ``--seconds`` (quiet), then for ``--seconds`` more while a separate process,
as mallory: runs ``--summaries`` concurrent loops of `GET /summary` on her campaign, holds ``--streams``
event streams open (`Accept: text/event-stream`; re-opened when the server ends one), and holds
``--idle`` idle TCP connections (re-opened when the server closes one). A summary loop or a stream holder
that is refused (429: over mallory's request rate, or her stream cap) asks again after ``--pause``
seconds (default 0: at once, as fast as her core allows; the runs before the request-rate limit paused
0.2 s after a refused summary and 0.5 s after a refused stream). Everything is bounded: the
counts above, the two phases, and a 600 s overall limit. Loopback only.

With ``--pin``, the abuser's process runs on one core and everything else (this script and its probe,
the service and the processes it starts: its cluster's workers, its summary process) on another
(``os.sched_setaffinity``), so that the abuser's own client work does not take the service's core: on a
2-core machine the unpinned figure mixes the wait for a core with the work the abuse adds to the service.

Prints one JSON object: p50/p99 of each probe in each phase, the ratios abused/quiet (target: p99
within 2x), and what the abuser got (summaries answered, streams refused, idle connections the server
closed), the CPU share (of one core) of the service, of the processes it started and of the abuser,
the cores used, and the load average at the start and at the end.
The caps on summaries and streams per user belong to the service; this script only measures.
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
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[2]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

from tests.test_service_support import Service, add_token, tiny_spec, wait_state  # noqa: E402

LIMIT = 600.0  # seconds, the whole script


def summary_spec() -> dict:
    """Many summary rows, little computing: 2 branches x 4 gamma x 10 h, one c1 and 2 omega each."""
    spec = tiny_spec(cells=8, omega={"start": 0.1, "stop": 0.3, "num": 2}, c1=[0.4],
                     h={"start": 0.02, "stop": 0.2, "num": 10}, gamma={"start": 0.02, "stop": 0.06, "num": 4})
    spec["run"]["c1_per_unit"] = 1
    return spec


def victim_spec(cells: int = 12) -> dict:
    spec = tiny_spec(cells=cells, c1={"start": 0.1, "stop": 0.9, "num": 96}, omega={"start": -0.1, "stop": 0.6,
                                                                               "num": 40})
    spec["run"]["c1_per_unit"] = 2
    return spec


def _abuse(port: int, token: str, cid: str, stream_cid: str, summaries: int, streams: int, idle: int,
           seconds: float, ready, out, core: int | None = None, pause: float = 0.0) -> None:
    if core is not None:
        os.sched_setaffinity(0, {core})

    async def main():
        deadline = time.monotonic() + seconds
        stats = {"summaries_answered": 0, "summary_status": {}, "streams_opened": 0, "streams_refused": 0,
                 "streams_refused_429": 0, "idle_closed_by_server": 0, "idle_open_at_end": 0}
        auth = {"Authorization": f"Bearer {token}"}

        async def summary_loop(client: httpx.AsyncClient):
            while time.monotonic() < deadline:
                try:
                    r = await client.get(f"/campaigns/{cid}/summary", timeout=max(deadline - time.monotonic(), 0.1))
                    stats["summary_status"][r.status_code] = stats["summary_status"].get(r.status_code, 0) + 1
                    if r.status_code == 200:
                        stats["summaries_answered"] += 1
                    else:
                        await asyncio.sleep(pause)
                except httpx.HTTPError:
                    await asyncio.sleep(0.2)

        async def stream_holder():
            request = (f"GET /v1/campaigns/{stream_cid}/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                       f"Authorization: Bearer {token}\r\nAccept: text/event-stream\r\n\r\n").encode()
            while time.monotonic() < deadline:
                try:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                except OSError:
                    stats["streams_refused"] += 1
                    await asyncio.sleep(0.5)
                    continue
                writer.write(request)
                try:
                    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), max(deadline - time.monotonic(), .1))
                    if b" 200 " not in head.split(b"\r\n", 1)[0]:
                        stats["streams_refused"] += 1
                        stats["streams_refused_429"] += b" 429 " in head.split(b"\r\n", 1)[0]
                        await asyncio.sleep(pause)
                    else:
                        stats["streams_opened"] += 1
                        while time.monotonic() < deadline:  # read (and drop) until the server ends it
                            chunk = await asyncio.wait_for(reader.read(65536), max(deadline - time.monotonic(), .1))
                            if not chunk:
                                break
                except (OSError, TimeoutError, asyncio.IncompleteReadError):
                    pass
                finally:
                    writer.close()

        async def idle_holder():
            while time.monotonic() < deadline:
                try:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                except OSError:
                    await asyncio.sleep(0.5)
                    continue
                try:
                    if not await asyncio.wait_for(reader.read(1), max(deadline - time.monotonic(), 0.1)):
                        stats["idle_closed_by_server"] += 1
                except (OSError, TimeoutError):
                    stats["idle_open_at_end"] += 1
                finally:
                    writer.close()

        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}/v1", headers=auth,
                                     limits=httpx.Limits(max_connections=summaries)) as client:
            ready.set()
            await asyncio.gather(*(summary_loop(client) for _ in range(summaries)),
                                 *(stream_holder() for _ in range(streams)), *(idle_holder() for _ in range(idle)))
        out.put(stats)

    asyncio.run(main())


def probe(svc: Service, token: str, cid: str, seconds: float) -> dict[str, np.ndarray]:
    """`/health` and bob's campaign, alternately, for ``seconds``; latencies in ms."""
    lat: dict[str, list[float]] = {"health": [], "progress": []}
    deadline = time.monotonic() + seconds
    with svc.client(token, timeout=60) as c:
        while time.monotonic() < deadline:
            for name, path in (("health", "/health"), ("progress", f"/campaigns/{cid}")):
                t = time.perf_counter()
                r = c.get(path)
                lat[name].append((time.perf_counter() - t) * 1000)
                r.raise_for_status()
            time.sleep(0.02)
    return {k: np.asarray(v) for k, v in lat.items()}


def _cpu_seconds(procs: list[psutil.Process]) -> float:
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
    return total


def _with_cpu(run, *groups: list[psutil.Process]):
    """``run()`` and the CPU time of each group of processes meanwhile, as a share of one core (a process
    that ends meanwhile is counted up to its last reading: none of these should)."""
    before = [_cpu_seconds(g) for g in groups]
    t0 = time.monotonic()
    value = run()
    wall = time.monotonic() - t0
    return value, [round((_cpu_seconds(g) - b) / wall, 3) for g, b in zip(groups, before)]


def _stats(a: np.ndarray) -> dict[str, float]:
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    ap.add_argument("--summaries", type=int, default=6)
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--idle", type=int, default=300)
    ap.add_argument("--pin", action="store_true", help="the abuser on one core, the service and the probe on another")
    ap.add_argument("--pause", type=float, default=0.0, help="seconds an abuser's loop waits after a refusal")
    ap.add_argument("--victim-cells", type=int, default=40,
                    help="lattice of the two running campaigns (bob's, and the one mallory's streams follow): "
                         "large enough that both still run at the end of the abused phase")
    args = ap.parse_args()
    if args.summaries + args.streams + args.idle > 2000 or args.seconds > 120:
        raise SystemExit("bounded: at most 2000 connections and 120 s per phase")
    t_start = time.monotonic()
    load_start = os.getloadavg()
    cores = sorted(os.sched_getaffinity(0))
    service_core = abuser_core = None
    if args.pin:
        if len(cores) < 2:
            raise SystemExit("--pin needs two cores")
        service_core, abuser_core = cores[0], cores[1]
        os.sched_setaffinity(0, {service_core})  # this process, and the service and its children it starts
    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state"
        mallory, bob = add_token(state, "mallory"), add_token(state, "bob")
        svc = Service(state, "--workers", "2", "--max-running", "2")
        try:
            svc.start(timeout=240)
            with svc.client(mallory) as m:
                r = m.post("/campaigns", json=summary_spec())
                r.raise_for_status()
                target = r.json()["id"]
                wait_state(m, target, "succeeded", timeout=LIMIT)
                t = time.perf_counter()
                rows = len(m.get(f"/campaigns/{target}/summary", timeout=120).json()["rows"])
                one_summary_ms = (time.perf_counter() - t) * 1000
                # her streams follow a campaign that runs (a finished one's stream ends at once)
                r = m.post("/campaigns", json=victim_spec(cells=args.victim_cells - 1))
                r.raise_for_status()
                stream_cid = r.json()["id"]
            with svc.client(bob) as b:
                r = b.post("/campaigns", json=victim_spec(cells=args.victim_cells))
                r.raise_for_status()
                cid = r.json()["id"]
            service = psutil.Process(svc.proc.pid)
            started = service.children(recursive=True)  # its cluster, its summary process
            quiet, quiet_cpu = _with_cpu(lambda: probe(svc, bob, cid, args.seconds), [service], started)
            ctx = mp.get_context("spawn")
            ready, out = ctx.Event(), ctx.Queue()
            proc = ctx.Process(target=_abuse, args=(svc.port, mallory, target, stream_cid, args.summaries, args.streams,
                                                    args.idle, args.seconds + 5, ready, out, abuser_core,
                                                    args.pause))
            proc.start()
            if not ready.wait(60):
                raise RuntimeError("the abuser did not start")
            time.sleep(2)  # let it open its connections
            abused, abused_cpu = _with_cpu(lambda: probe(svc, bob, cid, args.seconds), [service], started,
                                           [psutil.Process(proc.pid)])
            abuse_stats = out.get(timeout=120)
            proc.join(timeout=30)
            with svc.client(bob) as b:
                state_of_victim = b.get(f"/campaigns/{cid}").json()["state"]
            with svc.client(mallory) as m:
                state_of_followed = m.get(f"/campaigns/{stream_cid}").json()["state"]
        finally:
            svc.stop()
        if time.monotonic() - t_start > LIMIT:
            print(f"warning: the run took {time.monotonic() - t_start:.0f} s (limit {LIMIT:.0f})", file=sys.stderr)
    # both campaigns must still run at the end, or the abused phase measured another workload (a finished
    # campaign's cached JSON; streams that end at once and reopen): a run where one finished is not comparable
    result = {"summary_rows": rows, "one_summary_ms": one_summary_ms, "victim_state_at_end": state_of_victim,
              "followed_state_at_end": state_of_followed,
              "comparable": state_of_victim == state_of_followed == "running"}
    for name in ("health", "progress"):
        q, a = _stats(quiet[name]), _stats(abused[name])
        result[name] = {"quiet": q, "abused": a, "p99_ratio": a["p99_ms"] / q["p99_ms"],
                        "p50_ratio": a["p50_ms"] / q["p50_ms"]}
    result["abuser"] = abuse_stats
    # share of one core: the service process when quiet; the service and the abuser when abused (a
    # service far from 1.0 is not saturated: its tail is the wait for a core on a busy machine)
    result["cpu_share"] = {"service_quiet": quiet_cpu[0], "service_abused": abused_cpu[0],
                           "service_children_quiet": quiet_cpu[1], "service_children_abused": abused_cpu[1],
                           "abuser": abused_cpu[2]}
    result["cores"] = {"available": cores, "pinned": bool(args.pin), "service_and_probe": service_core,
                       "abuser": abuser_core}
    result["target_p99_ratio"] = 2.0
    result["within_target"] = all(result[n]["p99_ratio"] <= 2.0 for n in ("health", "progress")) \
        if result["comparable"] else None
    result["load_average"] = {"start": load_start, "end": os.getloadavg()}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
