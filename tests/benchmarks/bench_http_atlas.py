"""The atlas over HTTP against the atlas on disk: time to open and load a Fig. 5-size atlas, as a ratio.

    python tests/benchmarks/bench_http_atlas.py [--repeat 3] [--spec sweep/specs/paper_fig5_driven.toml]

One `sweep serve` on 127.0.0.1 in a temporary state directory, holding its queue (``--max-running 0``):
the Fig. 5 spec (2 branches x 2 h x 91 c1 x 141 omega, 8 c1 per unit: 48 units, 10 variables) is
submitted and stays queued; its store (the path the service gives it) is filled with the template and
every unit committed with synthetic values through :func:`sweep.store.write_unit` (computing the real
atlas takes hours; the bytes, chunks and metadata are those of a real one). Then, alternately,
``xr.open_zarr(path).load()`` and ``xr.open_zarr(url, storage_options=headers).load()`` over loopback
(fsspec's HTTP file system, the route of ``sweep/service/routes_atlas.py``), ``--repeat`` times each; the
two datasets are checked identical. Prints one JSON object: median seconds of each and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from tests.test_service_support import Service, add_token  # noqa: E402


def fill(spec: dict, path: str) -> int:
    from sweep.plan import make_plan
    from sweep.spec import parse_spec
    from sweep.store import create_template, failed_arrays, mark_updated, write_unit
    from workers import status as st

    parsed = parse_spec({**spec, "run": {**spec["run"], "store": path}})
    plan = make_plan(parsed)
    create_template(parsed, path, plan)
    rng = np.random.default_rng(5)
    for unit in plan.units():
        arrays = failed_arrays((unit.c1_stop - unit.c1_start, plan.shape[4]))
        for a in arrays.values():
            if a.dtype.kind == "f":
                a[:] = rng.standard_normal(a.shape)
        arrays["status"][:] = st.OK
        arrays["newton_iterations"][:] = rng.integers(1, 30, arrays["status"].shape)
        write_unit(path, unit, arrays)
    mark_updated(path)
    return plan.n_points


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--spec", default=os.fspath(Path(__file__).resolve().parents[2] / "sweep/specs/"
                                                "paper_fig5_driven.toml"))
    args = ap.parse_args()
    spec = tomllib.loads(Path(args.spec).read_text())
    spec["run"].pop("store", None)
    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state"
        token = add_token(state, "bench")
        svc = Service(state, "--workers", "1", "--max-running", "0").start(connected=False, timeout=600)
        try:
            c = svc.client(token)
            r = c.post("/campaigns", json=spec)
            r.raise_for_status()
            cid = r.json()["id"]
            path = c.get(f"/campaigns/{cid}/atlas").json()["path"]
            points = fill(spec, path)
            url = f"{svc.url}/v1/campaigns/{cid}/zarr"
            opts = {"headers": {"Authorization": f"Bearer {token}"}}
            disk, http = [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                a = xr.open_zarr(path).load()
                disk.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                b = xr.open_zarr(url, storage_options=opts).load()
                http.append(time.perf_counter() - t0)
                xr.testing.assert_identical(a, b)
            files = len(c.get(f"/campaigns/{cid}/zarr").json()["files"])
        finally:
            svc.stop()
    out = {"points": points, "files": files, "repeat": args.repeat,
           "disk_open_load_s": statistics.median(disk), "http_open_load_s": statistics.median(http),
           "ratio_http_over_disk": statistics.median(http) / statistics.median(disk)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
