"""The physics numbers quoted in README.md and docs/*.md, recomputed (``docs/physics_numbers.json`` is the output).

    python docs/physics_numbers.py           # recompute the cheap groups, compare with the json (exit 1 if changed)
    python docs/physics_numbers.py --write   # recompute and rewrite docs/physics_numbers.json
    python docs/physics_numbers.py --atlases paper-figures/atlases [--write]   # also the full Fig. 5 atlas group

A number in the docs is written as ``TEXT<!--n:KEY-->``: the marker is invisible in rendered Markdown, and
``tests/test_docs_numbers.py`` checks that every marked TEXT equals ``numbers.json[KEY]`` and recomputes the
cheap groups (closed forms, single states, the c1 = 0.6 lines of Fig. 3 on 50 cells, the README's
``examples/quick.toml`` atlas), so that a change in the physics that changes a quoted digit fails a test. The
``atlas`` group (fractions over the full 141 x 91 Fig. 5 grid) needs the atlases of ``sweep paper`` and is
checked by running this script with ``--atlases``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
JSON = HERE / "physics_numbers.json"
OMEGA = np.linspace(-0.1, 0.6, 141)  # the Fig. 3 / Fig. 5 omega grid
C1, CELLS = 0.6, 50
CASES = {"cons": (0.0, 0.0, 1), "splus": (0.05, 0.04, 1), "sminus": (0.05, 0.04, -1)}  # h, gamma, branch


def sig(x: float, n: int = 3) -> str:
    return f"{float(x):.{n}g}"


def closed() -> dict[str, str]:
    from workers import closed_forms as cf

    rho2 = C1**2
    return {"onset_slope_c1_0p6": sig(cf.onset_slope(C1, 1.0), 4),
            "paper_slope_c1_0p6": sig(1.0 / (1.0 - C1**2), 5),
            "paper_factor_c1_0p6": sig(1.0 / (1.0 + rho2), 3),
            "sminus_onset_omega": sig(cf.onset_omega(0.05, 0.04, -1), 3),
            "sminus_band_edge_omega": sig(cf.onset_omega(0.05, 0.04, -1) + 1.0 - C1, 3)}


def _eig_text(lam: complex, n: int) -> str:
    return sig(lam.real, n) + (f" ± {abs(lam.imag):.4g}i" if abs(lam.imag) > 1e-9 else "")


def points() -> dict[str, str]:
    from workers.states import solve_point

    out = {}
    for key, n in (("cons", 3), ("splus", 3), ("sminus", 2)):
        h, g, b = CASES[key]
        out[f"fig4_{key}_lambda"] = _eig_text(solve_point(0.37, C1, h, g, b, cells=CELLS).spectrum.leading, n)
    out["cons_0p37_rate_20_cells"] = sig(solve_point(0.37, C1, 0.0, 0.0, 1, cells=20).spectrum.leading.real, 3)
    return out


def lines() -> dict[str, str]:
    from scipy.optimize import brentq

    from workers import verdict as vd
    from workers.states import solve_point
    from workers.unit import compute_unit

    out = {}
    res = {k: compute_unit(OMEGA, [C1], h, g, b, cells=CELLS) for k, (h, g, b) in CASES.items()}
    v = res["cons"]["verdict"][0]
    m = res["cons"]["max_re_lambda"][0]
    out["cons_stable_omegas"] = " and ".join(sig(w) for w in OMEGA[v == vd.STABLE])
    fs = OMEGA[v == vd.FINITE_SIZE]
    out["cons_finite_size_range"] = f"{sig(fs.min())}–{sig(fs.max())}"
    out["cons_finite_size_max_rate"] = sig(np.max(m[v == vd.FINITE_SIZE]), 1)
    # where the real (converging) instability of the edge pair starts: the first unstable omega above the last
    # finite-size one
    out["cons_unstable_from"] = sig(OMEGA[(v == vd.UNSTABLE) & (OMEGA > fs.max())].min())
    out["cons_unresolved_count"] = str(int((v == vd.UNRESOLVED).sum()))
    for w in (0.2, 0.3):
        out[f"cons_rate_{w:g}".replace(".", "p")] = sig(m[np.argmin(np.abs(OMEGA - w))], 2)
    vs = res["sminus"]["verdict"][0]
    stable = OMEGA[vs == vd.STABLE]
    out["sminus_last_stable_omega"] = sig(stable.max())
    first_unstable = OMEGA[(OMEGA > stable.max()) & np.isin(vs, [vd.UNSTABLE, vd.FINITE_SIZE, vd.UNRESOLVED])].min()
    out["sminus_unstable_verdict"] = vd.NAMES[int(vs[np.argmin(np.abs(OMEGA - first_unstable))])]
    out["sminus_boundary_omega"] = sig(brentq(lambda w: solve_point(w, C1, 0.05, 0.04, -1, cells=CELLS,
                                                                    with_mode=False).spectrum.leading.real,
                                              float(stable.max()), float(first_unstable), xtol=1e-7), 4)
    vp = res["splus"]["verdict"][0]
    out["splus_stable_count"] = str(int((vp == vd.STABLE).sum()))
    out["splus_unstable_count"] = str(int((vp == vd.UNSTABLE).sum()))
    return out


def margins() -> dict[str, str]:
    """How far the stable driven points lie from Re lambda = -Gamma (docs/spectra.md, the exclusion sketch):
    u = max Re lambda + Gamma over the stable points (max Re lambda < 0) of the c1 = 0.3, 0.5, 0.7, 0.9 lines,
    both branches, (Gamma, h) = (0.04, 0.05), on the Fig. 5 omega grid, 50 cells. u = 0 (to 1e-12) means every
    sigma of B A is real and above Gamma^2."""
    from workers import status as st
    from workers.states import solve_line

    u = []
    for c1 in (0.3, 0.5, 0.7, 0.9):
        for b in (1, -1):
            r = solve_line(OMEGA, c1, 0.05, 0.04, b, cells=CELLS, with_mode=False).arrays
            m = r["max_re_lambda"][r["status"] == st.OK]
            u.append(m[m < 0] + 0.04)
    u = np.concatenate(u)
    return {"margin_stable_points": str(u.size),
            "margin_exact_fraction": f"{float(np.mean(u <= 1e-12)):.0%}",
            "margin_below_milli_fraction": f"{float(np.mean(u < 1e-3)):.0%}",
            "margin_median": sig(float(np.median(u)), 2)}


def quick() -> dict[str, str]:
    """The README's ``examples/quick.toml`` atlas, unit by unit in this process (the values an atlas holds)."""
    import xarray as xr

    from sweep import queries
    from sweep.plan import DIMS, make_plan
    from sweep.spec import parse_spec
    from workers.states import VARIABLES
    from workers.unit import compute_unit

    spec = parse_spec(tomllib.loads((ROOT / "examples" / "quick.toml").read_text()))
    plan = make_plan(spec)
    axes = spec.axes
    data = {name: np.zeros(plan.shape, dtype=dtype) for name, dtype in VARIABLES.items()}
    for unit in plan.units():
        arrays = compute_unit(axes["omega"], axes["c1"][unit.c1_start:unit.c1_stop], unit.h, unit.gamma, unit.branch,
                              cells=spec.lattice.cells, verdict=spec.verdict.criterion())
        for name in VARIABLES:
            data[name][unit.selection] = arrays[name][None, None, None]
    ds = xr.Dataset({k: (DIMS, v) for k, v in data.items()}, coords=axes)
    frac = queries.stable_fraction(ds).squeeze()
    growth = queries.largest_growth(ds).squeeze()
    counts = queries.verdict_counts(ds).squeeze()
    out = {}
    for b, name in ((1, "plus"), (-1, "minus")):
        out[f"quick_stable_fraction_{name}"] = f"{float(frac.sel(branch=b)):.6f}"
        g = growth.sel(branch=b)
        out[f"quick_growth_{name}"] = f"{float(g.max_re_lambda):.6f}"
        out[f"quick_growth_imag_{name}"] = f"{float(g.leading_imag):.6f}"
        out[f"quick_growth_c1_{name}"] = sig(float(g.c1_at))
        out[f"quick_growth_omega_{name}"] = sig(float(g.omega_at))
        for k in ("unstable", "finite_size", "unresolved"):
            out[f"quick_{k}_{name}"] = str(int(counts[k].sel(branch=b)))
    return out


def atlas(directory: Path) -> dict[str, str]:
    """Numbers over the full Fig. 5 grid, from the atlases ``sweep paper`` writes."""
    import sweep
    from sweep import queries
    from workers import status as st
    from workers import verdict as vd

    drv = sweep.open_atlas(directory / "paper_fig5_driven.zarr").load()
    cons = sweep.open_atlas(directory / "paper_fig5_conservative.zarr").load()
    frac = queries.stable_fraction(drv).sel(gamma=0.04, h=0.05)
    out = {"fig5_stable_fraction_minus": f"{float(frac.sel(branch=-1)):.0%}",
           "fig5_stable_count_plus": str(int(queries.stable_mask(drv).sel(branch=1, gamma=0.04, h=0.05).sum()))}
    ok = drv.status == st.OK
    loc = drv.max_re_lambda.where(ok & (drv.localization >= 0.5)).max(["c1", "omega"]).sel(gamma=0.04, h=0.05)
    out["fig5_localized_growth_plus"] = sig(float(loc.sel(branch=1)), 2)
    out["fig5_localized_growth_minus"] = sig(float(loc.sel(branch=-1)), 2)
    counts = queries.verdict_counts(drv).sel(gamma=0.04, h=0.05)
    for b, name in ((1, "plus"), (-1, "minus")):
        for k in ("unstable", "finite_size", "unresolved"):
            out[f"fig5_{k}_{name}"] = str(int(counts[k].sel(branch=b)))
    cc = queries.verdict_counts(cons).squeeze()
    for k in ("stable", "unstable", "finite_size", "unresolved"):
        out[f"fig5_cons_{k}"] = str(int(cc[k]))
    c = cons.squeeze()
    real = (c.verdict == vd.UNSTABLE).any("omega")
    out["fig5_cons_first_c1_unstable"] = sig(float(c.c1.where(real, drop=True).min()))
    deloc = ((c.status == st.OK) & (c.localization < 0.5)).any("omega")
    out["fig5_cons_first_c1_delocalized"] = sig(float(c.c1.where(deloc, drop=True).min()))
    return out


GROUPS = {"closed": closed, "points": points, "lines": lines, "margins": margins, "quick": quick}


def compute(atlases: Path | None = None, groups=None) -> dict[str, dict[str, str]]:
    out = {name: fn() for name, fn in GROUPS.items() if groups is None or name in groups}
    if atlases is not None:
        out["atlas"] = atlas(atlases)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="rewrite docs/physics_numbers.json")
    ap.add_argument("--atlases", type=Path, help="the atlases directory of `sweep paper` (for the atlas group)")
    args = ap.parse_args()
    stored = json.loads(JSON.read_text()) if JSON.exists() else {}
    new = compute(args.atlases)
    if args.write:
        merged = {**stored, **new}
        JSON.write_text(json.dumps(merged, indent=1, sort_keys=True, ensure_ascii=False) + "\n")
        print(f"wrote {JSON.name}: " + ", ".join(f"{k} ({len(v)})" for k, v in merged.items()))
        return 0
    changed = [f"{g}.{k}: {stored.get(g, {}).get(k)!r} -> {v!r}" for g, d in new.items() for k, v in d.items()
               if stored.get(g, {}).get(k) != v]
    for line in changed:
        print(line)
    print("numbers unchanged" if not changed else
          f"{len(changed)} numbers changed: rerun with --write and fix the docs")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
