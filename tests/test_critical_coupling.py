"""The conservative critical coupling (``tests/numbers/critical_coupling.py``): the first c1 whose verdict is
``unstable``, checked on an independent path and against the number docs/boundaries.md quotes.

The script continues the state in c1 at fixed nu; the check takes the atlas's own path instead (the state
continued from the onset in nu at fixed c1, ``workers.states.solve_line``) just below and just above the critical
c1, and the verdict from the growth rates on N, 2N and 4N cells (``workers.verdict.lattice_scan``).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np

from workers import status as st
from workers import verdict as vd
from workers.states import solve_line

ROOT = Path(__file__).resolve().parents[1]
NU, CELLS = 0.4, 25


def _script():
    path = ROOT / "tests" / "numbers" / "critical_coupling.py"
    spec = importlib.util.spec_from_file_location("critical_coupling", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _verdict(c1: float) -> tuple[int, float]:
    a = solve_line([NU], c1, 0.0, 0.0, 1, cells=CELLS, with_mode=False).arrays
    assert a["status"][0] == st.OK
    rate = float(a["max_re_lambda"][0])
    return vd.lattice_scan(NU, c1, 0.0, 0.0, 1, rate, cells=CELLS)[0], rate


def test_critical_coupling_is_where_the_verdict_turns_unstable():
    mod = _script()
    r = mod.critical_c1(NU, CELLS)
    c1 = r["c1"]
    assert 0.3 < c1 < 0.45, r  # Ma & Susanto: about 0.35
    below, rate_below = _verdict(c1 - 2 * mod.C1_TOL)
    above, rate_above = _verdict(c1 + 2 * mod.C1_TOL)
    assert below != vd.UNSTABLE and above == vd.UNSTABLE, (below, above, rate_below, rate_above)
    assert r["type"] == "oscillatory" and r["below"] == vd.NAMES[below]
    # at nu = 0.4 the edge instability is the first loss of stability: the class changes there too
    assert below == vd.STABLE and abs(r["first_unstable_c1"] - c1) < 2 * mod.C1_TOL
    # the rates on 2N and 4N cells agree (converged: an edge instability)
    assert len(r["rates"]) == 3 and np.isclose(r["rates"][1], r["rates"][2], rtol=0.1)
    # the number docs/boundaries.md quotes (the table of the script, N = 25 column)
    text = (ROOT / "docs" / "boundaries.md").read_text()
    row = re.search(rf"^\| {NU:g} \| ([0-9.]+) \| (\w+) \|", text, re.M)
    assert row is not None and row.group(1) == f"{c1:.5f}" and row.group(2) == r["below"]
