"""The service's CPU per request, by kind: a request the rate limit refuses, against the same request answered.

    python tests/benchmarks/bench_refusal_cost.py [--requests 600] [--connections 20] [--tree DIR ...]

One `sweep serve` on 127.0.0.1 (its scheduler address refused: nothing is computed), one token. For each kind
(`GET /v1/health`, `GET /v1/campaigns`, an event stream's open on no campaign), on kept-alive connections and
on a new connection per request, ``--requests`` requests from ``--connections`` concurrent raw clients,
twice: with ``--rate-limit 100000`` (every request answered) and with ``--rate-limit 1 --rate-burst 10``
(nearly every request refused, each refusal a second after its request). The CPU time of the service
process meanwhile, less its idle CPU (measured for 20 s first), per request. A client whose response says
``connection: close`` (a refusal of the front door's protocol) connects again for its next request, so the
"keep_alive" refusals of that code cost a connection each. With ``--tree``, each of the given checkouts of
the project (``git worktree add DIR REV``; the current one is ``.``) runs its own service, one after the
other for each case, so that two versions of the code are compared in one run. Loopback only, bounded.
Prints one JSON object: milliseconds of CPU per request for each case (and tree).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[2]))

import psutil  # noqa: E402

from tests.test_service_support import Service, add_token, unreachable_scheduler  # noqa: E402


async def _send(port: int, head: bytes, n: int, conc: int, new_conn: bool) -> None:
    async def worker(k: int) -> None:
        reader = writer = None
        for _ in range(k):
            if new_conn or reader is None:
                if writer is not None:
                    writer.close()
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(head)
            got = await reader.readuntil(b"\r\n\r\n")
            lines = [line.lower() for line in got.split(b"\r\n")]
            length = next(int(line.split(b":")[1]) for line in lines if line.startswith(b"content-length"))
            await reader.readexactly(length)
            if b"connection: close" in lines:  # the service closes this one: the next request on a new one
                writer.close()
                reader = writer = None
        if writer is not None:
            writer.close()

    await asyncio.gather(*(worker(n // conc) for _ in range(conc)))


def _cpu(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


def _measure(tree: Path, rate: list[str], requests: int, connections: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp, unreachable_scheduler() as dead:
        state = Path(tmp) / "state"
        token = add_token(state, "u")
        svc = Service(state, "--scheduler", dead, *rate, env={"PYTHONPATH": os.fspath(tree)}).start(connected=False)
        try:
            proc = psutil.Process(svc.proc.pid)
            time.sleep(3)
            c0, t0 = _cpu(proc), time.monotonic()
            time.sleep(20)
            idle = (_cpu(proc) - c0) / (time.monotonic() - t0)
            auth = f"Authorization: Bearer {token}\r\n"
            kinds = {"health": f"GET /v1/health HTTP/1.1\r\nHost: x\r\n{auth}\r\n",
                     "campaigns": f"GET /v1/campaigns HTTP/1.1\r\nHost: x\r\n{auth}\r\n",
                     "stream_open": f"GET /v1/campaigns/c_x/events HTTP/1.1\r\nHost: x\r\n{auth}"
                                    f"Accept: text/event-stream\r\n\r\n"}
            res = {"idle_core": round(idle, 4)}
            for name, head in kinds.items():
                for new in (False, True):
                    c0, t0 = _cpu(proc), time.monotonic()
                    asyncio.run(_send(svc.port, head.encode(), requests, connections, new))
                    wall = time.monotonic() - t0
                    ms = (_cpu(proc) - c0 - idle * wall) / requests * 1e3
                    res[f"{name}_{'new_connection' if new else 'keep_alive'}_ms"] = round(ms, 3)
            return res
        finally:
            svc.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=600)
    ap.add_argument("--connections", type=int, default=20)
    ap.add_argument("--tree", action="append", metavar="DIR",
                    help="a checkout of the project whose service to measure (repeatable; default: this one)")
    args = ap.parse_args()
    trees = [Path(t).resolve() for t in (args.tree or [Path(__file__).resolve().parents[2]])]
    if args.requests > 5000 or args.connections > 200:
        raise SystemExit("bounded: at most 5000 requests and 200 connections")
    out: dict = {"load_average_start": os.getloadavg()}
    for label, rate in (("answered", ["--rate-limit", "100000"]), ("refused", ["--rate-limit", "1",
                                                                             "--rate-burst", "10"])):
        for tree in trees:
            key = label if len(trees) == 1 else f"{label} {tree.name}"
            out[key] = _measure(tree, rate, args.requests, args.connections)
    out["load_average_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
