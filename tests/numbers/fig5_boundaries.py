"""The boundary numbers docs/figures.md quotes, from the traced curves of the Fig. 5 atlases.

    python tests/numbers/fig5_boundaries.py DRIVEN.zarr [CONSERVATIVE.zarr]            # print the tables
    python tests/numbers/fig5_boundaries.py DRIVEN.zarr [CONSERVATIVE.zarr] --check docs/figures.md

The atlases are those of ``sweep paper`` (OUTDIR/atlases/paper_fig5_*.zarr), traced by ``sweep boundaries``
(``sweep paper`` traces them). ``--check`` exits 1 unless the file holds exactly these tables.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

C1_LINE = 0.6


def tables(stores: list[str]) -> str:
    from sweep import boundaries as bnd
    from sweep import store as st_store
    from workers import boundaries as wb

    types = {v: k for k, v in wb.TYPES.items()}
    out = ["| panel (s, Γ, h) | stability curves | points | exponential / oscillatory points | type changes "
           "| meets band edge |", "| --- | --- | --- | --- | --- | --- |"]
    line = [f"| panel (s, Γ, h) | ω where the class changes along c1 = {C1_LINE:g} (type, abs Im λ) |",
            "| --- | --- |"]
    codim = ["| panel (s, Γ, h) | codim-2 point | ω | c1 | abs Im λ |", "| --- | --- | --- | --- | --- |"]
    for store in stores:
        table = st_store.open_boundaries(store)
        if table is None:
            raise SystemExit(f"{store} has no traced boundaries (run `sweep boundaries {store}`)")
        for r in bnd.summary_rows(table):
            key = f"({r['branch']:+d}, {r['gamma']:g}, {r['h']:g})"
            m = ((table.branch.values == r["branch"]) & np.isclose(table.gamma.values, r["gamma"])
                 & np.isclose(table.h.values, r["h"]) & (table.kind.values == wb.KINDS["stability"]))
            idx = np.flatnonzero(m)
            out.append(f"| {key} | {r['stability_curves']} | {r['points']} | {r['exponential_points']} / "
                       f"{r['oscillatory_points']} | {r['type_changes']} | {r['band_edge_points']} |")
            on = [p for p in idx if np.isclose(table.c1.values[p], C1_LINE, atol=1e-12)
                  and table.flag.values[p] == wb.FLAGS["grid_edge"]]
            on.sort(key=lambda p: table.omega.values[p])
            cells = ", ".join(f"{table.omega.values[p]:.7f} ({types[int(table.type.values[p])]}, "
                              f"{table.imag_lambda.values[p]:.4f})" for p in on) or "none"
            line.append(f"| {key} | {cells} |")
            for code, name in ((wb.FLAGS["type_change"], "type change"), (wb.FLAGS["band_edge"], "band edge")):
                for p in idx[table.flag.values[idx] == code]:
                    codim.append(f"| {key} | {name} | {table.omega.values[p]:.6f} | {table.c1.values[p]:.6f} | "
                                 f"{table.imag_lambda.values[p]:.4f} |")
    return "\n".join(out) + "\n\n" + "\n".join(line) + "\n\n" + "\n".join(codim)


def main() -> int:
    from doctable import main as doctable_main

    return doctable_main(__doc__, tables, "many")


if __name__ == "__main__":
    sys.exit(main())
