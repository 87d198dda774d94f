"""``sweep extend STORE [SPEC] [--gamma V,...] [--h ...] [--c1 ...] [--omega ...] [--branch ...]``: grow an atlas.

The grown grid is the atlas's with the values given (``--AXIS``, comma-separated) and/or the grid of ``SPEC``
(a full spec of the grown grid: it must hold every value of the atlas and equal it outside the grid axes).
Everything is checked before the store is touched (exit 2, one line naming the fields); then the atlas is grown
in place (:mod:`sweep.extend`) and the new units are computed by the ordinary runner. Run it again after a crash
(the same command, or ``sweep extend STORE`` alone) and it finishes: the result equals an atlas computed from
scratch on the grown grid. ``--dry-run`` says what would be kept, moved and computed, and writes nothing.
"""

from __future__ import annotations

import os
import sys

from sweep.errors import InputError

__all__ = ["register", "parse_values"]

AXES = ("branch", "gamma", "h", "c1", "omega")


def parse_values(axis: str, text: str) -> list[float]:
    """``"0.02,0.06"`` -> [0.02, 0.06]; for ``--branch`` also ``both``. One-line InputError otherwise."""
    if axis == "branch" and text.strip() == "both":
        return [1, -1]
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = int(part) if axis == "branch" else float(part)
        except ValueError:
            what = "1, -1 or both" if axis == "branch" else "numbers"
            raise InputError(f"`--{axis}` must be a comma-separated list of {what} (got {part!r})") from None
        out.append(v)
    if not out:
        raise InputError(f"`--{axis}` needs at least one value")
    return out


def register(subparsers) -> None:
    from sweep.cli.campaign import _cluster_options

    p = subparsers.add_parser("extend", help="grow an atlas: more gamma, h, branch, c1 or omega values, in place")
    p.add_argument("store", metavar="STORE", help="the atlas to grow (a path or an s3:// URL)")
    p.add_argument("spec", metavar="SPEC", nargs="?",
                   help="a spec of the grown grid (.toml or .json); its run.store is ignored")
    for axis in AXES:
        p.add_argument(f"--{axis}", metavar="V,...", type=str, default=None,
                       help=f"{axis} values to add (comma-separated)" + (" or both" if axis == "branch" else ""))
    p.add_argument("--dry-run", action="store_true", help="say what would be kept, moved and computed; write nothing")
    _cluster_options(p)
    p.set_defaults(func=_extend)


def _extend(args) -> int:
    from sweep.cli.campaign import _campaign_kwargs, _existing_store, _exit_code, _sigterm_to_interrupt
    from sweep.spec import check_size, load_spec

    add = {axis: parse_values(axis, getattr(args, axis)) for axis in AXES if getattr(args, axis) is not None}
    target = load_spec(args.spec) if args.spec else None  # a bad spec: exit 2 before the store is read
    path = _existing_store(args.store)
    from sweep import extend

    stored = extend.stored_target(path)
    grown = extend.check_extension(path, target, add)  # refusals: exit 2, nothing written
    check_size(grown)
    if args.dry_run:
        return _dry_run(path, stored, grown)
    kwargs = _campaign_kwargs(args)
    if extend.read_journal(path) is None and grown.shape == stored.shape:
        print(f"extend: nothing to add to {os.fspath(path)}; continuing it", file=sys.stderr)
    _sigterm_to_interrupt()
    from sweep.runner import run_campaign

    return _exit_code(run_campaign(grown, extend=True, **kwargs))


def _dry_run(path, stored, grown) -> int:
    from sweep import store as st_store
    from sweep.extend import plan_layout
    from sweep.plan import make_plan

    old, new = make_plan(stored), make_plan(grown)
    if extend_pending(path):
        print(f"an extension of {os.fspath(path)} was interrupted; running `sweep extend` finishes it first")
        return 0
    layout = plan_layout(old, new, st_store.scan(old, path).states)
    dims = " x ".join(f"{d} {n}" for d, n in zip(AXES, new.shape))
    print(f"grown grid {dims}: {new.n_units} units; {len(layout.kept)} kept in place, {len(layout.copied)} moved "
          f"(copied to their new chunk), {layout.computed} to compute")
    return 0


def extend_pending(path) -> bool:
    from sweep.extend import read_journal

    return read_journal(path) is not None
