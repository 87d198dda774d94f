"""The one command line of the scripts that put numbers into the docs: print a table, or check a file holds it.

Each script under ``tests/numbers/`` computes Markdown tables from the numerics or from an atlas. ``main`` prints
them, and with ``--check FILE`` exits 1 unless FILE holds exactly that text, so a number in the docs fails its
check as soon as the code that produces it changes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["main"]


def main(doc: str, tables: Callable[..., str], stores: str | None = None) -> int:
    """Parse the command line, print ``tables(...)`` and check it against ``--check FILE``.

    ``stores``: None (``tables()`` takes no argument), ``"one"`` (one positional STORE) or ``"many"`` (one or
    more STOREs, passed as a list).
    """
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    if stores == "one":
        ap.add_argument("store")
    elif stores == "many":
        ap.add_argument("stores", nargs="+")
    ap.add_argument("--check", metavar="FILE", help="exit 1 unless FILE holds exactly these tables")
    args = ap.parse_args()
    text = tables(*([] if stores is None else [args.store if stores == "one" else args.stores]))
    print(text, end="" if text.endswith("\n") else "\n")
    if args.check and text not in Path(args.check).read_text():
        print(f"{args.check} does not hold these tables", file=sys.stderr)
        return 1
    return 0
