"""The conservative lattice's critical coupling c1/c2 versus nu: where the verdict first says ``unstable``.

    python tests/numbers/critical_coupling.py                  # print the table (markdown)
    python tests/numbers/critical_coupling.py --check FILE     # exit 1 unless FILE holds exactly this table

At each nu (Gamma = h = 0, c2 = 1, so omega = nu) the state is continued in c1 from 0.05 upward (Newton from the
previous c1, ``workers.boundaries.PanelSolver``; the branch is a graph over (nu, c1), no fold, see
``tests/numbers/fold_scan.py``, so this meets the atlas's states), sampled every 0.025 in c1. Each sample that
is unstable on the reference lattice of N cells gets the atlas's verdict (``workers.verdict.lattice_scan``: the
same state on 2N and 4N cells, continued from the onset in nu as the atlas does, and its growth rate judged).
The critical c1 is the first c1 whose verdict is ``unstable`` (an edge instability, not ``finite_size`` or
``unresolved``): the change of the verdict to ``unstable`` is bisected to 1e-6 in c1 between the last sample
that is not ``unstable`` and the first that is. The table gives it at N = 25 and 50 (verdict lattices up to
100 and 200 cells), with the type of the leading eigenvalue there, the verdict just below it (``stable``: the
edge instability is the first loss of stability; ``finite_size``: a finite-size instability precedes it), and
the first c1 at which the N-cell lattice is unstable at all (the number a single lattice would report).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

NUS = (0.1, 0.2, 0.3, 0.35, 0.4, 0.5)
CELLS = (25, 50)
C1_STEP = 0.025
C1_TOL = 1e-6


def critical_c1(nu: float, cells: int) -> dict:
    """The first c1 whose verdict is ``unstable`` at this nu on an N-cell reference lattice (see the docstring).

    Returns ``c1`` (NaN if none up to 0.95), ``type`` (oscillatory / exponential), ``below`` (the verdict name just
    below it), ``first_unstable_c1`` (the first c1 unstable on the N-cell lattice, the class bisected to 1e-6),
    ``rates`` (max Re lambda on N, 2N, 4N cells just above it), ``evaluations``.
    """
    from workers import closed_forms as cf
    from workers import verdict as vd
    from workers.boundaries import CLASS_STABLE, FLAGS, Panel, PanelSolver
    from workers.continuation import Continuation
    from workers.problems import PhaseLockedProblem
    from workers.states import START_NU, continuation_settings

    tol = vd.stability_tolerance(0.0)
    c1s = np.round(np.arange(0.05, 0.95 + 1e-9, C1_STEP), 10)
    panel = Panel(np.array([nu]), c1s, np.full((c1s.size, 1), CLASS_STABLE), 0.0, 0.0, 1, cells=cells,
                  unstable_tol=tol)
    solver = PanelSolver(panel)
    lat = solver.lattice(float(c1s[0]))
    start = min(START_NU, nu)
    cont = Continuation(PhaseLockedProblem(lat), cf.onset_profile(start, lat.sites, float(c1s[0]), 1.0), start, [nu],
                        continuation_settings())
    phi = [hit.x for hit in cont][0]

    def judge(c1: float, seed):
        """(verdict, evaluation) at (nu, c1), the state by Newton from ``seed``."""
        e = solver.evaluate(nu, c1, seed)
        if e.phi is None:
            return vd.NO_STATE, e, []
        if not solver.unstable(e):
            return vd.STABLE, e, [e.max_re]
        verdict, used = vd.lattice_scan(nu, c1, 0.0, 0.0, 1, e.max_re, cells=cells)
        return verdict, e, [u["max_re_lambda"] for u in used]

    out = {"c1": float("nan"), "type": "none", "below": "", "first_unstable_c1": float("nan"), "rates": []}
    prev = (nu, float(c1s[0]), phi)
    prev_verdict = vd.STABLE
    for c1 in c1s[1:]:
        verdict, e, _ = judge(float(c1), prev)
        if verdict == vd.NO_STATE:
            out["below"] = "no state"
            break
        if solver.unstable(e) and not np.isfinite(out["first_unstable_c1"]):
            pt = solver.crossing((nu, prev[1]), (nu, float(c1)), prev, (nu, float(c1), e.phi), FLAGS["grid_edge"])
            out["first_unstable_c1"] = pt.c1 if pt is not None else float("nan")
        if verdict == vd.UNSTABLE:
            lo, hi = (prev, prev_verdict), ((nu, float(c1), e.phi), verdict)
            hi_eval, hi_rates = e, None
            while hi[0][1] - lo[0][1] > C1_TOL:
                mid = 0.5 * (lo[0][1] + hi[0][1])
                v, em, rates = judge(mid, lo[0])
                if em.phi is None:
                    break
                if v == vd.UNSTABLE:
                    hi, hi_eval, hi_rates = ((nu, mid, em.phi), v), em, rates
                else:
                    lo = ((nu, mid, em.phi), v)
            out.update(c1=hi[0][1], below=vd.NAMES[int(lo[1])],
                       type="oscillatory" if abs(hi_eval.leading.imag) > 1e-6 else "exponential",
                       rates=hi_rates if hi_rates is not None else judge(hi[0][1], lo[0])[2])
            break
        prev, prev_verdict = (nu, float(c1), e.phi), verdict
    out["evaluations"] = solver.evaluations
    return out


def table() -> str:
    head = ("| ν | " + " | ".join(f"critical c1/c2, N = {n} | verdict below it, N = {n}" for n in CELLS)
            + " | type | " + " | ".join(f"first unstable c1 on N = {n}" for n in CELLS) + " |")
    rows = [head, "| --- " * (2 + 3 * len(CELLS)) + "|"]
    for nu in NUS:
        res = [critical_c1(nu, n) for n in CELLS]
        rows.append(f"| {nu:g} | " + " | ".join(f"{r['c1']:.5f} | {r['below']}" for r in res)
                    + f" | {res[-1]['type']} | " + " | ".join(f"{r['first_unstable_c1']:.5f}" for r in res) + " |")
    return "\n".join(rows)


def main() -> int:
    from doctable import main as doctable_main

    return doctable_main(__doc__, table)


if __name__ == "__main__":
    sys.exit(main())
