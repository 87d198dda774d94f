"""Benchmark: wall time of `sweep paper --quick` and of the full `sweep paper` on this machine.

    python tests/benchmarks/bench_paper.py [OUTDIR] [--quick-only] [--workers N]

Runs the real command (`python -m sweep.cli paper ...`) in a subprocess, each into a fresh directory
(so nothing is reused from an earlier run), and prints the wall times against the budgets of the issue:
--quick within 2 minutes, the full run (heatmaps 141 omega x 91 c1 per panel at cells = 50) within 15 minutes.
Writes OUTDIR/bench_paper.json. Exit code 1 if a budget is exceeded or a run fails.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BUDGETS = {"quick": 120.0, "full": 900.0}
from sweep.runner import BLAS_ENV  # noqa: E402  (one definition: the runner's)


def run(outdir: Path, quick: bool, workers: int | None) -> dict:
    if outdir.exists():
        shutil.rmtree(outdir)
    cmd = [sys.executable, "-m", "sweep.cli", "paper", os.fspath(outdir), "--no-progress"]
    if quick:
        cmd.append("--quick")
    if workers:
        cmd += ["--workers", str(workers)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=dict(os.environ, **BLAS_ENV), capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    figures = sorted(p.name for p in outdir.glob("*.png"))
    return {"mode": "quick" if quick else "full", "seconds": round(seconds, 1), "returncode": proc.returncode,
            "figures": figures, "budget_seconds": BUDGETS["quick" if quick else "full"],
            "cpu_count": os.cpu_count(), "stderr_tail": proc.stderr.strip().splitlines()[-3:]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outdir", nargs="?", default=None)
    ap.add_argument("--quick-only", action="store_true")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    base = Path(args.outdir) if args.outdir else Path(tempfile.mkdtemp(prefix="bench_paper_"))
    base.mkdir(parents=True, exist_ok=True)
    results = [run(base / "quick", True, args.workers)]
    if not args.quick_only:
        results.append(run(base / "full", False, args.workers))
    ok = True
    for r in results:
        within = r["returncode"] == 0 and r["seconds"] <= r["budget_seconds"]
        ok &= within
        print(f"sweep paper{' --quick' if r['mode'] == 'quick' else ''}: {r['seconds']:.1f} s "
              f"(budget {r['budget_seconds']:.0f} s, {len(r['figures'])} figures, exit {r['returncode']}) "
              f"{'OK' if within else 'OVER BUDGET / FAILED'}")
    (base / "bench_paper.json").write_text(json.dumps(results, indent=2))
    print(f"results: {os.fspath(base / 'bench_paper.json')}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
