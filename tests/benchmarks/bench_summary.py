"""Benchmark: the service's ``/summary`` read-out against the row-by-row one of ``sweep show`` (the same numbers).

    python tests/benchmarks/bench_summary.py [--gamma 30] [--h 60]

Builds the template of an atlas with 2 x GAMMA x H (branch, gamma, h) rows (one c1, two omega values each;
nothing computed: the read-outs cost the same on NaN), then times :func:`sweep.queries.summary_rows` (one
``.sel`` per row) and :func:`sweep.service.engine.summary_rows` (the rows read off the arrays at once),
checks that they agree row for row, and prints the times and their ratio. Both include opening the atlas.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gamma", type=int, default=30)
    ap.add_argument("--h", type=int, default=60)
    args = ap.parse_args(argv)

    import sweep
    from sweep import queries
    from sweep import store as st_store
    from sweep.plan import make_plan
    from sweep.service.engine import summary_rows
    from sweep.spec import parse_spec

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "atlas.zarr"
        spec = parse_spec({"lattice": {"cells": 10},
                           "grid": {"omega": [0.1, 0.2], "c1": [0.3], "branch": "both",
                                    "gamma": {"start": 0.0, "stop": 0.1, "num": args.gamma},
                                    "h": {"start": 0.0, "stop": 0.2, "num": args.h}},
                           "run": {"store": str(path), "c1_per_unit": 1}})
        st_store.create_or_open(spec, path, make_plan(spec))
        rows = 2 * args.gamma * args.h
        t0 = time.perf_counter()
        old = queries.summary_rows(sweep.open_atlas(path), queries.STABILITY_TOL)
        t_old = time.perf_counter() - t0
        t0 = time.perf_counter()
        new = summary_rows(path, queries.STABILITY_TOL)
        t_new = time.perf_counter() - t0

    def same(a, b) -> bool:
        return all((x is None and y is None) or x == y or (isinstance(x, float) and math.isclose(x, y))
                   for x, y in zip(a.values(), b.values())) and a.keys() == b.keys()

    if len(old) != rows or len(new) != rows or not all(same(a, b) for a, b in zip(old, new)):
        print("the two read-outs disagree", file=sys.stderr)
        return 1
    print(f"{rows} rows: row by row {t_old:.2f} s ({1e3 * t_old / rows:.2f} ms/row), "
          f"at once {t_new:.3f} s; ratio {t_old / t_new:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
