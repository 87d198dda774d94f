"""``sweep point``: one edge state, continued from the onset: its numbers, its profile and spectrum.

If the state is unstable on its lattice of N cells, the same branch is computed on the larger lattices of the
verdict (``--verdict-factors``, default 2N and 4N, as ``[verdict] factors`` of a campaign), and the JSON
reports the verdict (``workers.verdict``) and the leading growth rate on each lattice used.
"""

from __future__ import annotations

import argparse
import json
import math

from sweep.errors import InputError
from sweep.validate import choice, finite, float_arg, int_arg, positive, positive_int

__all__ = ["register", "point_summary", "add_state_arguments", "state_parameters"]


def add_state_arguments(p, solver: bool = True) -> None:
    """The arguments that name one state (shared with ``sweep simulate``); ``p`` may be an argument group."""
    p.add_argument("--omega", type=float_arg, required=True, help="detuning omega")
    p.add_argument("--c1", type=float_arg, required=True, help="intra-cell coupling c1 (0 < c1 < c2)")
    p.add_argument("--h", type=float_arg, default=0.0, help="parametric drive h (default 0)")
    p.add_argument("--gamma", type=float_arg, default=0.0, help="damping Gamma >= 0 (default 0)")
    p.add_argument("--branch", type=int_arg, default=1, help="phase-locked branch s: 1 or -1 (default 1)")
    p.add_argument("--cells", type=int_arg, default=50, help="unit cells N (default 50)")
    p.add_argument("--c2", type=float_arg, default=1.0, help="inter-cell coupling c2 (default 1)")
    p.add_argument("--boundary", default="paper", help="'paper' (2N-1 sites, default) or 'open' (2N sites)")
    p.add_argument("--method", default="phase-locked", help="'phase-locked' (default) or 'general'")
    if solver:
        p.add_argument("--tol", type=float_arg, default=1e-10, help="Newton tolerance on the residual (max norm)")
        p.add_argument("--max-iter", type=int_arg, default=30, help="Newton iterations per point")


def state_parameters(args) -> dict:
    """Validated state parameters from parsed arguments (InputError naming the field otherwise)."""
    from workers.lattice import BOUNDARIES
    from workers.states import METHODS

    omega = finite("omega", args.omega)
    c1 = positive("c1", args.c1)
    c2 = positive("c2", args.c2)
    h = finite("h", args.h)
    gamma = finite("gamma", args.gamma)
    if gamma < 0:
        raise InputError(f"`gamma` must be >= 0 (got {gamma:g}).")
    choice("branch", args.branch, (1, -1))
    cells = positive_int("cells", args.cells)
    choice("boundary", args.boundary, BOUNDARIES)
    choice("method", args.method, METHODS)
    tol = positive("tol", args.tol)
    max_iter = positive_int("max-iter", args.max_iter)
    if not c1 < c2:
        raise InputError(f"`c1` must be below `c2` = {c2:g} for a topological edge (got {c1:g}).")
    if abs(h) < gamma:
        raise InputError(f"`h` must satisfy |h| >= gamma = {gamma:g} for a phase-locked state (got {h:g}).")
    from workers import closed_forms as cf

    onset = cf.onset_omega(h, gamma, args.branch)
    if not omega > onset:
        raise InputError(f"`omega` must be above the onset s*chi = {onset:.6g} of branch {args.branch} "
                         f"(got {omega:g}): no edge state below it.")
    return dict(omega=omega, c1=c1, h=h, gamma=gamma, branch=args.branch, cells=cells, c2=c2,
                boundary=args.boundary, method=args.method, tol=tol, max_iter=max_iter)


def _factors(text: str) -> tuple[int, ...]:
    """``--verdict-factors``: '2,4' -> (2, 4); 'none' -> ()."""
    if text.strip().lower() in ("none", ""):
        return ()
    try:
        out = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be integers >= 2, comma-separated, increasing, or 'none' "
                                         f"(got {text!r})") from None
    if any(f < 2 for f in out) or any(b <= a for a, b in zip(out, out[1:])) or len(out) > 4:
        raise argparse.ArgumentTypeError(f"must be at most 4 integers >= 2, comma-separated, increasing, or "
                                         f"'none' (got {text!r})")
    return out


def _clean(x: float):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def point_summary(state, verdict: int | None = None, lattices: list[dict] | None = None) -> dict:
    """The JSON object of ``sweep point --json`` (keys of DESIGN.md, plus the parameters).

    ``verdict``, ``lattices``: from ``workers.verdict.lattice_scan`` (``verdict`` is then one of its flag
    names and ``growth_rates`` lists ``{"cells", "max_re_lambda"}`` per lattice used); None: not computed.
    """
    from workers import closed_forms as cf
    from workers import verdict as vd
    from workers.states import mode_region
    from workers.status import FLAGS

    names = {v: k for k, v in FLAGS.items()}
    spec = state.spectrum
    lead = spec.leading if spec is not None else complex("nan")
    out = {
        "status": names[state.status],
        "status_code": state.status,
        "message": state.message,
        "omega": state.omega, "c1": state.c1, "c2": state.lattice.c2, "h": state.h, "gamma": state.gamma,
        "branch": state.branch, "cells": state.lattice.cells, "sites": state.lattice.sites,
        "boundary": state.lattice.boundary, "method": state.method, "nu": state.nu,
        "power": state.power,
        "max_re_lambda": lead.real,
        "leading_eigenvalue": [lead.real, abs(lead.imag)],
        "instability": ("none" if not lead.real > vd.stability_tolerance(state.gamma) else
                        "oscillatory" if abs(lead.imag) > 1e-9 else "exponential"),
        "stability_tolerance": vd.stability_tolerance(state.gamma),
        "verdict": vd.NAMES[verdict] if verdict is not None else "not_computed",
        "growth_rates": lattices or [],
        "edge_amplitude": abs(state.psi[0]) if state.psi is not None else float("nan"),
        "localization": state.localization,
        "mode_localization": spec.mode_localization if spec is not None else float("nan"),
        "mode_localization_right": state.mode_localization_right,
        "leading_mode": (str(mode_region(spec.mode_localization, state.mode_localization_right)) or None
                         if spec is not None else None),
        # open chain: the splitting of its two edge modes (edge_modes_hybridized where nu_s <= 10 delta)
        "edge_splitting": (cf.open_edge_splitting(state.c1, state.lattice.c2, state.lattice.cells)
                           if state.lattice.boundary == "open" else None),
        "power_paper": float(cf.paper_power(state.nu, state.c1, state.lattice.c2)),
        # the exact onset law P = (c1^2 + c2^2) / (c2^2 - c1^2) nu (PHYSICS.md section 4) at this nu: a power
        "power_onset_law": cf.onset_slope(state.c1, state.lattice.c2) * state.nu,
        "newton_iterations": state.newton_iterations,
        "residual": state.residual,
    }
    def clean(val):
        if isinstance(val, dict):
            return {k: clean(v) for k, v in val.items()}
        if isinstance(val, list):
            return [clean(v) for v in val]
        return _clean(val)

    return {k: clean(val) for k, val in out.items()}


def _run(args) -> int:
    params = state_parameters(args)
    if args.plot:
        from pathlib import Path

        suffix = Path(args.plot).suffix.lower()
        if suffix not in (".png", ".pdf", ".svg"):
            raise InputError(f"`--plot` must end in .png, .pdf or .svg (got {args.plot!r}).")
    from workers.states import solve_point

    state = solve_point(**params)
    verdict, lattices = None, None
    if state.status == 1:
        from workers.verdict import Criterion, lattice_scan

        kw = {k: params[k] for k in ("c2", "boundary", "method", "tol", "max_iter")}
        verdict, lattices = lattice_scan(params["omega"], params["c1"], params["h"], params["gamma"],
                                         params["branch"], state.spectrum.leading.real, cells=params["cells"],
                                         criterion=Criterion(factors=args.verdict_factors), **kw)
    summary = point_summary(state, verdict, lattices)
    if args.plot and state.psi is not None:
        from sweep.plot_state import save_state_figure

        save_state_figure(state, args.plot)
    if args.json:
        print(json.dumps(summary))
    else:
        width = max(len(k) for k in summary)
        for k, v in summary.items():
            print(f"{k:<{width}}  {v}")
    return 0 if state.status == 1 else 1


def register(sub) -> None:
    p = sub.add_parser("point", help="one edge state continued from the onset: numbers, profile, spectrum",
                       description=__doc__)
    add_state_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--verdict-factors", type=_factors, default=(2, 4), metavar="F,F",
                   help="larger lattices for the verdict of an unstable state, as multiples of --cells "
                        "(default 2,4; 'none': only the reference lattice)")
    p.add_argument("--plot", metavar="FILE", help="draw the Re/Im profile and the spectrum (PNG/PDF/SVG)")
    p.set_defaults(func=_run)
