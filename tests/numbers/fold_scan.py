"""No fold of the edge branch in the physically allowed range: the Jacobian's inertia along every c1 row.

    python tests/numbers/fold_scan.py                  # print the table (markdown)
    python tests/numbers/fold_scan.py --check FILE     # exit 1 unless FILE holds exactly this table

The edge branch is continued from the onset in nu (``workers.continuation.Continuation``, the atlas's own
continuation, pseudo-arclength between targets, so a fold would be passed and reported in ``report.folds``)
to nu = 0.005, 0.010, ..., 0.700 (every nu_s of the Fig. 5 grids, whose largest is 0.63) on every c1 row of
the Fig. 5 grid (0.05 ... 0.95, 91 rows, c2 = 1, paper boundary). At every state the symmetric tridiagonal
Jacobian J = K + diag(3 phi^2) - nu is factorized (its eigenvalues, ``scipy.linalg.eigvalsh_tridiagonal``): a
fold, or any branch point, in any direction of (nu, c1) needs an eigenvalue of J through zero, which changes
the number of negative eigenvalues (the inertia). The table gives, per lattice, how many rows reached every
target, the folds the continuation saw, the rows whose inertia changed, and the smallest |eigenvalue| of J
over nu >= 0.05 and its smallest ratio to nu below (near the onset nu -> 0 the edge direction's eigenvalue
goes to zero like 2 nu: the pitchfork from psi = 0, a closed-form existence boundary).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

CELLS = (25, 50)
C1S = np.round(np.linspace(0.05, 0.95, 91), 10)
NUS = np.round(np.arange(1, 141) * 0.005, 10)
NEAR_ONSET = 0.05


def scan(cells: int) -> dict:
    from scipy.linalg import eigvalsh_tridiagonal

    from workers import closed_forms as cf
    from workers.continuation import Continuation
    from workers.lattice import make_lattice
    from workers.problems import PhaseLockedProblem
    from workers.states import START_NU, continuation_settings

    out = {"rows": 0, "complete": 0, "folds": 0, "inertia_changes": 0, "min_eig": np.inf, "min_ratio": np.inf,
           "points": 0}
    for c1 in C1S:
        lat = make_lattice(cells, float(c1), 1.0, "paper")
        cont = Continuation(PhaseLockedProblem(lat), cf.onset_profile(START_NU, lat.sites, float(c1), 1.0), START_NU,
                            NUS, continuation_settings())
        inertia = set()
        n = 0
        for hit in cont:
            eig = eigvalsh_tridiagonal(3 * hit.x**2 - hit.p, lat.kappa)
            inertia.add(int((eig < 0).sum()))
            small = float(np.min(np.abs(eig)))
            if hit.p >= NEAR_ONSET:
                out["min_eig"] = min(out["min_eig"], small)
            else:
                out["min_ratio"] = min(out["min_ratio"], small / hit.p)
            n += 1
        out["rows"] += 1
        out["points"] += n
        out["complete"] += int(n == NUS.size)
        out["folds"] += len(cont.report.folds)
        out["inertia_changes"] += int(len(inertia) > 1)
    return out


def table() -> str:
    rows = ["| cells | c1 rows | states | rows reaching ν = 0.7 | folds seen | rows whose inertia changes "
            f"| min abs eig J, ν ≥ {NEAR_ONSET:g} | min abs eig J / ν, ν < {NEAR_ONSET:g} |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for cells in CELLS:
        r = scan(cells)
        rows.append(f"| {cells} | {r['rows']} | {r['points']} | {r['complete']} | {r['folds']} | "
                    f"{r['inertia_changes']} | {r['min_eig']:.3g} | {r['min_ratio']:.3g} |")
    return "\n".join(rows)


def main() -> int:
    from doctable import main as doctable_main

    return doctable_main(__doc__, table)


if __name__ == "__main__":
    sys.exit(main())
