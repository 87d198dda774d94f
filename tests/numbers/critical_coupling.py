"""The conservative lattice's critical coupling c1/c2 versus nu, and its change with the lattice size N.

    python tests/numbers/critical_coupling.py                  # print the table (markdown)
    python tests/numbers/critical_coupling.py --check FILE     # exit 1 unless FILE holds exactly this table

At each nu (Gamma = h = 0, c2 = 1) the state is continued in c1 from 0.05 upward (Newton from the previous c1,
``workers.boundaries.PanelSolver``), max Re lambda is sampled every 0.025 in c1, and the first crossing of
max Re lambda = 1e-8 is solved by bisection of the class between the last stable and the first unstable
sample (``PanelSolver.crossing``), at N = 25, 50, 100 cells. The growth rate 0.05 above the critical c1 at the
three N says what the instability is (PHYSICS.md section 5): converging with N, an edge instability; falling
by about half per doubling, a finite-size one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

NUS = (0.05, 0.1, 0.2, 0.3, 0.35, 0.4, 0.5)
CELLS = (25, 50, 100)
C1_STEP = 0.025


def critical_c1(nu: float, cells: int) -> tuple[float, float, str]:
    from workers import closed_forms as cf
    from workers.boundaries import CLASS_STABLE, FLAGS, Panel, PanelSolver
    from workers.continuation import Continuation
    from workers.problems import PhaseLockedProblem
    from workers.states import START_NU, continuation_settings

    c1s = np.round(np.arange(0.05, 0.95 + 1e-9, C1_STEP), 10)
    panel = Panel(np.array([nu]), c1s, np.full((c1s.size, 1), CLASS_STABLE), 0.0, 0.0, 1, cells=cells)
    solver = PanelSolver(panel)
    lat = solver.lattice(float(c1s[0]))
    start = min(START_NU, nu)
    cont = Continuation(PhaseLockedProblem(lat), cf.onset_profile(start, lat.sites, float(c1s[0]), 1.0), start, [nu],
                        continuation_settings())
    phi = [hit.x for hit in cont][0]
    prev = (nu, float(c1s[0]), phi)
    for c1 in c1s[1:]:
        e = solver.evaluate(nu, float(c1), prev)
        if e.phi is None:
            return float("nan"), float("nan"), "no state"
        if solver.unstable(e):
            pt = solver.crossing((nu, prev[1]), (nu, float(c1)), prev, (nu, float(c1), e.phi), FLAGS["grid_edge"])
            above = solver.evaluate(nu, pt.c1 + 0.05, (nu, float(c1), e.phi))
            kind = "oscillatory" if pt.imag > 1e-6 else "exponential"
            return pt.c1, above.max_re if above.phi is not None else float("nan"), kind
        prev = (nu, float(c1), e.phi)
    return float("nan"), float("nan"), "stable up to c1 = 0.95"


def table() -> str:
    rows = ["| ν | " + " | ".join(f"critical c1/c2, N = {n}" for n in CELLS) + " | type | "
            + " | ".join(f"max Re λ at +0.05, N = {n}" for n in CELLS) + " |",
            "| --- " * (2 + 2 * len(CELLS)) + "|"]
    for nu in NUS:
        res = [critical_c1(nu, n) for n in CELLS]
        rows.append(f"| {nu:g} | " + " | ".join(f"{c:.6f}" for c, _, _ in res) + f" | {res[1][2]} | "
                    + " | ".join(f"{g:.3g}" for _, g, _ in res) + " |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", metavar="FILE", help="exit 1 unless FILE contains this table")
    args = ap.parse_args()
    text = table()
    print(text)
    if args.check and text not in Path(args.check).read_text():
        print(f"{args.check} does not hold this table", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
