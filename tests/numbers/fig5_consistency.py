"""Traced boundaries against the grid, both ways, on whole atlases (issue 14's consistency check at Fig. 5 size).

    python tests/numbers/fig5_consistency.py DRIVEN.zarr CONSERVATIVE.zarr [--check docs/figures.md]

For every traced panel: (1) every grid edge between a ``stable`` and an ``unstable`` point (the classes
``sweep boundaries`` traces) must lie within one grid cell of a traced stability curve (the distance from the
edge's midpoint to the nearest curve, in grid units); (2) every point where a traced curve crosses a grid
line must lie between grid points of those two classes. The same check as
``tests/test_boundaries_campaign.py::test_consistency_both_ways`` (whose helpers it uses), on a small atlas
there and on the full 141 x 91 Fig. 5 atlases of ``sweep paper`` here.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def tables(stores: list[str]) -> str:
    import sweep
    from sweep import boundaries as bnd
    from sweep import store as st_store
    from tests.test_boundaries_campaign import _dist_to_polyline
    from workers.boundaries import CLASS_STABLE, CLASS_UNSTABLE, FLAGS, KINDS

    out = ["| panel (s, Γ, h) | stable/unstable grid edges | farthest from a curve (cells) | beyond one cell "
           "| curves | curve points on grid lines | not between stable and unstable |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    pair = {CLASS_STABLE, CLASS_UNSTABLE}
    for store in stores:
        ds = sweep.open_atlas(store).load()
        table = st_store.open_boundaries(store)
        if table is None:
            raise SystemExit(f"{store} has no traced boundaries (run `sweep boundaries {store}`)")
        dw, dc = float(ds.omega[1] - ds.omega[0]), float(ds.c1[1] - ds.c1[0])
        for branch in ds.branch.values:
            for gamma in ds.gamma.values:
                for h in ds.h.values:
                    sl = ds.sel(branch=branch, gamma=gamma, h=h).transpose("c1", "omega")
                    cls = bnd.classes(sl)
                    w, c = sl.omega.values, sl.c1.values
                    m = ((table.branch.values == branch) & np.isclose(table.gamma.values, gamma)
                         & np.isclose(table.h.values, h) & (table.kind.values == KINDS["stability"]))
                    idx = np.flatnonzero(m)
                    curves = [idx[table.curve_index.values[idx] == k] for k in np.unique(table.curve_index.values[idx])]
                    edges = beyond = 0
                    worst = 0.0
                    for i in range(c.size):
                        for j in range(w.size):
                            for di, dj in ((0, 1), (1, 0)):
                                if i + di >= c.size or j + dj >= w.size or {cls[i, j], cls[i + di, j + dj]} != pair:
                                    continue
                                edges += 1
                                px, py = (w[j] + w[j + dj]) / 2 / dw, (c[i] + c[i + di]) / 2 / dc
                                d = min((_dist_to_polyline(px, py, table.omega.values[k] / dw,
                                                           table.c1.values[k] / dc) for k in curves), default=np.inf)
                                worst, beyond = max(worst, d), beyond + int(d > 1.0)
                    crossings = wrong = 0
                    for k in curves:
                        for p in k[table.flag.values[k] == FLAGS["grid_edge"]]:
                            crossings += 1
                            pw, pc = float(table.omega.values[p]), float(table.c1.values[p])
                            row = np.flatnonzero(np.isclose(c, pc, atol=1e-12))
                            if row.size:
                                jj = int(np.searchsorted(w, pw)) - 1
                                ends = {cls[row[0], jj], cls[row[0], jj + 1]}
                            else:
                                col = np.flatnonzero(np.isclose(w, pw, atol=1e-12))
                                ii = int(np.searchsorted(c, pc)) - 1
                                ends = {cls[ii, col[0]], cls[ii + 1, col[0]]}
                            wrong += int(ends != pair)
                    out.append(f"| ({int(branch):+d}, {gamma:g}, {h:g}) | {edges} | {worst:.3f} | {beyond} | "
                               f"{len(curves)} | {crossings} | {wrong} |")
    return "\n".join(out)


def main() -> int:
    from doctable import main as doctable_main

    return doctable_main(__doc__, tables, "many")


if __name__ == "__main__":
    sys.exit(main())
