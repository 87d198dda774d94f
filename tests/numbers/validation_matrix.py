"""The validation numbers docs/figures.md quotes, from the ``validation`` group of an atlas (``sweep validate``).

    python tests/numbers/validation_matrix.py STORE                         # print the tables
    python tests/numbers/validation_matrix.py STORE --check docs/figures.md  # exit 1 unless the file holds them

One table per branch: the confusion matrix reduced verdict (rows) x chain verdict (columns) at every eps, and
the agreement of the chain's growth rates with eps^2 lambda / 2 over the points that grow in the chain.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def tables(store: str) -> str:
    from sweep import store as st_store
    from sweep import validation as val
    from workers import validation as wv

    table = st_store.open_validation(st_store.store_path(store))
    if table is None:
        raise SystemExit(f"{store}: no validation group")
    rows = val.confusion_rows(table)
    chain = [c for c in val.CHAIN_NAMES.values() if any(r[c] for r in rows)]
    out = ["| branch | ε | reduced verdict | samples | " + " | ".join(chain) + " |",
           "| --- | --- | --- | --- | " + " | ".join("---" for _ in chain) + " |"]
    for r in rows:
        if r["samples"]:
            out.append(f"| {r['branch']:+d} | {r['eps']:g} | {r['reduced']} | {r['samples']} | "
                       + " | ".join(str(r[c]) for c in chain) + " |")
    out += ["", "| ε | points that grow in the chain | median chain λ / Re λ | within 5 % | within 1 % |",
            "| --- | --- | --- | --- | --- |"]
    for j, e in enumerate(table.eps.values):
        grows = table.chain_verdict.values[:, j] == wv.GROWS
        ratio = table.rate_ratio.values[grows, j]
        ratio = ratio[np.isfinite(ratio)]
        if not ratio.size:
            continue
        out.append(f"| {e:g} | {grows.sum()} | {np.median(ratio):.4f} | {np.mean(np.abs(ratio - 1) < 0.05):.0%} | "
                   f"{np.mean(np.abs(ratio - 1) < 0.01):.0%} |")
    return "\n".join(out) + "\n"


def main() -> int:
    from doctable import main as doctable_main

    return doctable_main(__doc__, tables, "one")


if __name__ == "__main__":
    sys.exit(main())
