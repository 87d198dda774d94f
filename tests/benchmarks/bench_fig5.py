"""The Fig. 5 driven atlas end to end: `sweep run` of 141 omega x 91 c1, both branches, h = +-0.05, at 200 cells.

    python tests/benchmarks/bench_fig5.py [--cells 200] [--spectra tridiagonal-warm tridiagonal dense]
                                          [--omega-num 141] [--c1-num 91] [--factors] [--workdir DIR]

Issue 12's target: at most 10 minutes on 2 cores. For each ``[solver] spectrum`` in ``--spectra``: one
``sweep run SPEC --workers 2 --no-progress`` subprocess on a fresh store (the wall time from the launch of the
CLI to its exit: interpreter, cluster start-up, scheduling and zarr writes included), the grid of
``sweep/specs/paper_fig5_driven.toml`` at ``--cells`` cells (``--omega-num``/``--c1-num`` thin it for a quick
look), ``[verdict] factors`` as given (default none: the paper's method judges no point on larger lattices,
and ``bench_end_to_end.py`` has the same default; ``--factors 2 4`` is the spec default). Prints, per spectrum:
the wall time, the core-seconds of the whole process tree (user + system: the CLI, the scheduler, the nannies,
the workers), the units the CLI reports as computed and as mirrors at -h (docs/campaigns.md: the grid holds
both signs of h, so half of its units are committed as the mirror of the other half), and the load average
before and after; then the atlases against the first spectrum's (same statuses, max |delta max Re lambda| over
the ok points, leading eigenvalues that changed type). One run each: on a shared machine compare the spectra
within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parent))

from bench_end_to_end import _children_cpu  # noqa: E402

TARGET_MINUTES = 10.0


def fig5_spec(store: Path, cells: int, omega_num: int, c1_num: int, spectrum: str, factors: list[int]) -> dict:
    return {
        "lattice": {"cells": cells, "c2": 1.0, "boundary": "paper"},
        "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": omega_num},
                 "c1": {"start": 0.05, "stop": 0.95, "num": c1_num},
                 "h": [-0.05, 0.05], "gamma": [0.04], "branch": [1, -1]},
        "solver": {"method": "phase-locked", "spectrum": spectrum},
        "verdict": {"factors": factors},
        "run": {"store": str(store), "c1_per_unit": 8 if c1_num >= 8 else c1_num},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=200)
    ap.add_argument("--omega-num", type=int, default=141)
    ap.add_argument("--c1-num", type=int, default=91)
    ap.add_argument("--spectra", nargs="+", default=["tridiagonal-warm", "tridiagonal"])
    ap.add_argument("--factors", type=int, nargs="*", default=[])
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-fig5-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONWARNINGS="ignore")
    points = 2 * 2 * args.omega_num * args.c1_num
    rows = []
    for spectrum in args.spectra:
        name = f"fig5-{args.cells}-{spectrum}"
        path = work / f"{name}.json"
        path.write_text(json.dumps(fig5_spec(work / f"{name}.zarr", args.cells, args.omega_num, args.c1_num,
                                             spectrum, args.factors)))
        load0 = os.getloadavg()[0]
        cpu0, t0 = _children_cpu(), time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "sweep.cli", "run", str(path), "--workers", "2",
                               "--no-progress", "--dashboard", "none"], env=env, capture_output=True, text=True)
        wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
            return proc.returncode
        done = re.search(r"done: (\d+) units computed(?: \((\d+) as mirrors at -h\))?", proc.stderr)
        units, mirrored = (int(done.group(1)), int(done.group(2) or 0)) if done else (None, None)
        row = {"spectrum": spectrum, "cells": args.cells, "points": points, "wall_s": round(wall, 1),
               "minutes": round(wall / 60, 2), "within_target": wall / 60 <= TARGET_MINUTES,
               "core_s": round(cpu, 1), "ms_cpu_per_point": round(1e3 * cpu / points, 2),
               "units": units, "mirrored": mirrored, "load": [round(load0, 2), round(os.getloadavg()[0], 2)]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if len(rows) > 1:
        first = rows[0]
        print(json.dumps({"wall_ratio_vs_" + first["spectrum"]: {r["spectrum"]: round(r["wall_s"] / first["wall_s"], 2)
                                                              for r in rows[1:]}}))
        print(json.dumps(agreement(work, args.cells, args.spectra)))
    return 0


def agreement(work: Path, cells: int, spectra: list[str]) -> dict:
    """The atlases of the spectra against the first one: same statuses, max |delta max Re lambda| over the ok points,
    and the points whose leading eigenvalue changed type (real / complex, |Im| > 1e-7)."""
    import numpy as np
    import xarray as xr

    def load(spectrum):
        ds = xr.open_zarr(work / f"fig5-{cells}-{spectrum}.zarr")
        return {k: ds[k].values for k in ("status", "max_re_lambda", "leading_imag")}

    ref = load(spectra[0])
    ok = ref["status"] == 1
    out = {"against": spectra[0], "ok_points": int(ok.sum())}
    for spectrum in spectra[1:]:
        other = load(spectrum)
        out[spectrum] = {"same_status": bool(np.array_equal(other["status"], ref["status"])),
                         "max_abs_delta_max_re_lambda": float(np.nanmax(np.abs(other["max_re_lambda"][ok]
                                                                                - ref["max_re_lambda"][ok]))),
                         "type_changes": int(((other["leading_imag"][ok] > 1e-7) != (ref["leading_imag"][ok]
                                                                                      > 1e-7)).sum())}
    return out


if __name__ == "__main__":
    sys.exit(main())
