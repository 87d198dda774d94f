"""``sweep simulate``: evolve a perturbed edge state in the reduced lattice or the pendulum chain.

    sweep simulate --omega 0.37 --c1 0.6 --h 0.05 --gamma 0.04 --branch 1 --model kg --eps 0.02 \\
        --T 100 --perturb eigenmode --amplitude 1e-3 --out run.nc --plot run.png --json

Bad input exits with code 2 and one line naming the field; the output and plot paths are checked
before anything is computed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sweep.cli.point import add_state_arguments
from sweep.errors import InputError
from sweep.validate import float_arg as _float
from sweep.validate import int_arg as _int

__all__ = ["register", "run"]

PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="time evolution of a perturbed edge state (reduced model or Klein-Gordon chain)",
        description="Evolve a stationary edge state plus a small perturbation in the reduced SSH lattice "
                    "(eq:ssh-pddnls) or in the full pendulum chain (eq:nondim). Times are the reduced "
                    "model's slow time T = eps^2 t / 2.")
    state = p.add_argument_group("state (as for `sweep point`)")
    add_state_arguments(state, solver=False)
    run_ = p.add_argument_group("evolution")
    run_.add_argument("--model", default="reduced", help="'reduced' (default) or 'kg' (Klein-Gordon chain)")
    run_.add_argument("--eps", type=_float, default=0.02, help="epsilon of the chain (default 0.02)")
    run_.add_argument("--T", type=_float, default=100.0, dest="T", help="final slow time T (default 100)")
    run_.add_argument("--perturb", default="eigenmode", help="'eigenmode' (leading, default) or 'noise'")
    run_.add_argument("--amplitude", type=_float, default=1e-3, help="2-norm of the perturbation (default 1e-3)")
    run_.add_argument("--seed", type=_int, default=0, help="seed of the noise (default 0)")
    run_.add_argument("--integrator", default=None,
                      help="reduced: 'rk4' (default) or 'adaptive' (DOP853); kg: 'saba' (default)")
    run_.add_argument("--dt", type=_float, default=None,
                      help="fixed step: in T for rk4 (default 0.01), in t for the chain (default 0.25)")
    run_.add_argument("--samples", type=_int, default=401, help="number of output times (default 401)")
    run_.add_argument("--no-reference", action="store_true",
                      help="kg: skip the unperturbed reference run (the growth fit then has an O(eps^2) floor)")
    out = p.add_argument_group("output")
    out.add_argument("--out", default=None, help="write the dataset: FILE.nc (netCDF) or FILE.zarr")
    out.add_argument("--plot", default=None, help="space-time picture of the amplitude: FILE.png / .pdf / .svg")
    out.add_argument("--json", action="store_true", help="print a JSON summary (growth rate, end state)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _check_path(name: str, path: str | None, suffixes: tuple[str, ...]) -> None:
    if path is None:
        return
    p = Path(path)
    if p.suffix not in suffixes:
        raise InputError(f"`{name}` must end in {' or '.join(suffixes)} (got {path!r}).")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"`{name}`: directory {str(parent)!r} does not exist.")


def run(args) -> int:
    from sweep.simulate import save_dataset, simulate, summary

    _check_path("out", args.out, (".nc", ".zarr"))
    _check_path("plot", args.plot, PLOT_SUFFIXES)
    progress = not args.no_progress and sys.stderr.isatty()
    ds = simulate(model=args.model, omega=args.omega, c1=args.c1, h=args.h, gamma=args.gamma, branch=args.branch,
                  cells=args.cells, c2=args.c2, boundary=args.boundary, method=args.method, eps=args.eps, T=args.T,
                  perturb=args.perturb, amplitude=args.amplitude, seed=args.seed, integrator=args.integrator,
                  samples=args.samples, dt=args.dt, reference=not args.no_reference, progress=progress)
    ds.attrs["command"] = "sweep " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["simulate"] else "sweep simulate"
    if args.out:
        save_dataset(ds, args.out)
    if args.plot:
        from sweep.plot_dynamics import save_spacetime

        save_spacetime(ds, args.plot)
    info = summary(ds)
    if args.json:
        print(json.dumps(info))
    else:
        rate = info["growth_rate_fitted"]
        print(f"{info['model']}: T = {info['T']:g}, leading eigenvalue {info['leading_eigenvalue'][0]:.6g}"
              f"{info['leading_eigenvalue'][1]:+.6g}i, fitted growth rate "
              f"{'n/a' if rate is None else format(rate, '.6g')}, edge amplitude "
              f"{info['edge_amplitude_start']:.6g} -> {info['edge_amplitude_end']:.6g}, localization "
              f"{info['localization_start']:.4g} -> {info['localization_end']:.4g}, {info['wall_time_s']:.3g} s")
    return 0
