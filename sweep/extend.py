"""Growing an atlas: new values along branch, gamma, h, c1 or omega, in the same store, computing only what is new.

An extension turns the atlas of a spec into the atlas of a grown spec (:func:`grown_spec`: every value of
every grid axis kept, new ones inserted where they sort; anything outside the grid axes unchanged, or it is
refused naming the fields). It is done in two phases under the store lock, then the new units are computed as
ordinary units of the grown spec by the ordinary runner (:class:`sweep.runner.Campaign` with ``extend=True``):

1. **staging** (the atlas is untouched): a journal ``.sweep-extend.json`` names the old and the grown spec; the
   grown layout is built under ``.sweep-extend/stage`` (the template of the grown spec, and every chunk of a
   unit of the grown grid whose values all exist, committed, in the atlas, copied there from its old place:
   a c1 value inserted in the middle shifts the blocks after it). Chunks whose key and content do not move
   ("kept") are not copied at all. A crash here leaves the atlas as it was; the next run starts the staging
   again.
2. **switch**: one write of the journal (``phase = "switched"``) is the commit point. From then on the atlas is
   made equal to the staged layout plus the kept chunks, key by key (obsolete chunk keys deleted, staged keys
   copied, the root metadata and its consolidation last), an idempotent step that a rerun repeats from the
   journal and the stage after a crash at any moment. Then the stage and the journal are removed.

No rename is needed, so it is as safe on an object store as on a local disk. A unit of the grown grid that
holds any new value (a new (branch, gamma, h) panel, a c1 block holding an inserted c1 value) is pending and
computed by the runner; a unit built from uncommitted old points is computed too. An old unit committed as
failed is data like a done one: when it is the whole of a unit of the grown grid it is kept or moved, and stays
failed (``--retry-failed`` computes it again, as for ``sweep resume``); a grown unit made of parts of old units is
copied only if every part is done. A new omega value changes every omega line (a unit is a whole continuation
along omega): every unit is computed again.
The traced ``boundaries`` groups belong to the old panels and are removed (``sweep boundaries`` traces again).
The history of extensions is the JSON list in the root attribute ``sweep_extensions``.
"""

from __future__ import annotations

import json
import math
import os
import signal
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from sweep.errors import InputError, StoreError
from sweep.plan import DONE, FAILED, Plan, make_plan
from sweep.spec import CampaignSpec, canonical_json, parse_spec, spec_diff, spec_hash
from sweep.storage import Location, location
from sweep.store import EXTEND_JOURNAL_NAME

__all__ = ["JOURNAL_NAME", "STAGE_DIR", "GRID_AXES", "Layout", "grown_spec", "stored_target", "check_extension",
           "plan_layout", "relayout", "read_journal", "EXTENSIONS_ATTR"]

JOURNAL_NAME = EXTEND_JOURNAL_NAME
STAGE_DIR = ".sweep-extend"  # the stage group is STAGE_DIR/stage (no zarr.json at STAGE_DIR: never a node)
EXTENSIONS_ATTR = "sweep_extensions"
GRID_AXES = ("branch", "gamma", "h", "c1", "omega")
RUN_ONLY = ("run.store", "run.retries", "run.max_points", "run.window")
DERIVED_GROUPS = ("boundaries", "boundary_panels")  # traced from the old panels: removed by an extension
# a new value this close to an existing one (relative) is refused: it is the same value printed differently
NEAR = 1e-12


# ---------------------------------------------------------------- the grown spec
def _merge(axis: str, old: np.ndarray, new: list[float]) -> list[float]:
    values = [float(v) for v in old]
    for v in new:
        v = float(v)
        if not math.isfinite(v):
            raise InputError(f"extend: `grid.{axis}` values must be finite (got {v})")
        if v in values:
            continue
        close = [u for u in values if abs(u - v) <= NEAR * max(1.0, abs(u))]
        if close:
            raise InputError(f"extend: `grid.{axis}` value {v!r} is within {NEAR:g} of the atlas's {close[0]!r}; "
                             f"give the atlas's value itself or one clearly apart")
        values.append(v)
    return sorted(values)


def grown_spec(stored: CampaignSpec, target: CampaignSpec | None = None,
               add: dict[str, list[float]] | None = None) -> CampaignSpec:
    """The spec of the grown atlas: ``stored`` with ``add`` (axis -> values) and/or grown to ``target``.

    ``target`` (a full spec of the grown grid) must hold every grid value of ``stored`` and equal it outside the
    grid axes (up to the run-only ``store``, ``retries``, ``max_points``, ``window``); otherwise
    :class:`sweep.errors.InputError` names the fields, in one line. Branches keep the order 1, -1; the other
    axes stay strictly increasing. Axes that do not change keep their stored form (a range stays a range).
    """
    old = stored.to_json_dict()
    axes = stored.axes
    adds: dict[str, list[float]] = {k: list(v) for k, v in (add or {}).items() if v is not None and len(v)}
    unknown = sorted(set(adds) - set(GRID_AXES))
    if unknown:
        raise InputError(f"extend: {', '.join(unknown)} is not a grid axis (allowed: {', '.join(GRID_AXES)})")
    run_update: dict[str, Any] = {}
    if target is not None:
        new = target.to_json_dict()
        diffs = [d for d in spec_diff({k: v for k, v in old.items() if k != "grid"},
                                      {k: v for k, v in new.items() if k != "grid"})
                 if d.split(":")[0] not in RUN_ONLY]
        if diffs:
            fields = ", ".join(d.split(":")[0] for d in diffs)
            raise InputError(f"extend: the grown spec changes {fields} ({'; '.join(diffs)[:300]}); an extension "
                             f"only adds grid values, every other field must equal the atlas's (another lattice or "
                             f"solver is another atlas: use another store)")
        taxes = target.axes
        missing = []
        for axis in GRID_AXES:
            gone = [float(v) for v in axes[axis] if float(v) not in set(float(u) for u in taxes[axis])]
            if gone:
                missing.append(f"`grid.{axis}` drops {', '.join(f'{v:g}' for v in gone[:4])}"
                               + (f" and {len(gone) - 4} more" if len(gone) > 4 else ""))
            else:
                extra = [float(v) for v in taxes[axis] if float(v) not in set(float(u) for u in axes[axis])]
                if extra:
                    adds.setdefault(axis, []).extend(extra)
        if missing:
            raise InputError(f"extend: the grown spec must keep every value of the atlas: {'; '.join(missing)}")
        run_update = {k: new["run"][k] for k in ("retries", "max_points", "window")}
    grid = dict(old["grid"])
    for axis, values in adds.items():
        if axis == "branch":
            for b in values:
                if isinstance(b, bool) or b not in (1, -1):
                    raise InputError(f"extend: `grid.branch` values must be 1 or -1 (got {b!r})")
            have = {int(b) for b in axes["branch"]} | {int(b) for b in values}
            grid["branch"] = [b for b in (1, -1) if b in have]
        else:
            merged = _merge(axis, axes[axis], values)
            if len(merged) != len(axes[axis]):
                grid[axis] = merged
    d = dict(old, grid=grid, run=dict(old["run"], **run_update))
    return parse_spec(d)


# ---------------------------------------------------------------- the journal
def read_journal(path) -> dict[str, Any] | None:
    loc = location(path)
    try:
        return json.loads(loc.read_text(JOURNAL_NAME))
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, UnicodeDecodeError):
        # written in one atomic step (a rename, or one PUT): never torn; an unreadable one is not ours
        raise StoreError(f"{loc.url!r}: the extension journal {JOURNAL_NAME} is unreadable; move it away and run "
                         f"`sweep verify` on the atlas") from None


def _write_journal(loc: Location, doc: dict[str, Any]) -> None:
    loc.write_text(JOURNAL_NAME, json.dumps(doc, sort_keys=True))


def stored_target(path) -> CampaignSpec:
    """The spec the atlas holds, or, while an extension is under way, the spec it is being grown to."""
    from sweep.store import read_spec

    loc = location(path)
    journal = read_journal(loc)
    if journal is not None:
        return parse_spec(json.loads(journal["new_spec"])).with_store(loc.url)
    return read_spec(loc)


def check_extension(path, target: CampaignSpec | None = None,
                    add: dict[str, list[float]] | None = None) -> CampaignSpec:
    """The grown spec for the atlas at ``path`` (its ``run.store`` set to ``path``), checked, nothing written.

    With neither ``target`` nor ``add``: the spec of an interrupted extension, or the atlas's own (a resume)."""
    loc = location(path)
    stored = stored_target(loc)
    return grown_spec(stored, target, add).with_store(loc.url)


# ---------------------------------------------------------------- the layout of the grown grid
@dataclass
class Layout:
    """What becomes of each unit of the grown plan: kept in place, copied from an old unit, or computed."""

    old: Plan
    new: Plan
    kept: list[tuple[int, ...]]  # new unit index == old unit index, same values: the chunk files stay
    copied: list[tuple[tuple[int, ...], tuple[int, int, int, int, int]]]  # new index, (ob, og, oh, c1 start, stop)
    computed: int  # units of the grown plan left pending (new values, old points not committed or failed parts)


def _index_map(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    pos = {float(v): i for i, v in enumerate(old)}
    return np.array([pos.get(float(v), -1) for v in new], dtype=np.int64)


def plan_layout(old: Plan, new: Plan, old_states: np.ndarray) -> Layout:
    """Map every unit of the grown plan onto the committed units of the old one (pure: no I/O)."""
    oa, na = old.spec.axes, new.spec.axes
    maps = {axis: _index_map(oa[axis], na[axis]) for axis in GRID_AXES}
    same_omega = np.array_equal(oa["omega"], na["omega"])
    cpu = new.chunks[3]
    if old.chunks[3] != cpu:
        raise StoreError(f"the atlas chunks c1 by {old.chunks[3]}, the grown spec by {cpu}")
    kept, copied, computed = [], [], 0
    for unit in new.units():
        ib, ig, ih, ic = unit.index
        ob, og, oh = int(maps["branch"][ib]), int(maps["gamma"][ig]), int(maps["h"][ih])
        oc = maps["c1"][unit.c1_start:unit.c1_stop]
        if not same_omega or min(ob, og, oh) < 0 or (oc < 0).any():
            computed += 1
            continue
        blocks = np.unique(oc // cpu)
        start, stop = int(oc[0]), int(oc[-1]) + 1  # contiguous: a new value between them would be in this block
        old_unit = old.unit((ob, og, oh, start // cpu))
        states = old_states[ob, og, oh, blocks]
        whole = len(blocks) == 1 and (start, stop) == (old_unit.c1_start, old_unit.c1_stop)
        # a unit committed as failed is data, as a done one is: kept (or moved) when it is the whole of the new
        # unit, so that the grown unit is what it would be from scratch (a `--retry-failed` run computes it again);
        # a new unit made of parts of old units is computed unless every part is done
        if not ((states == DONE).all() or (whole and states[0] == FAILED)):
            computed += 1  # not computed in the atlas, or a failed part of a new block: computed
            continue
        if (ob, og, oh, start // cpu) == unit.index and (start, stop) == (old_unit.c1_start, old_unit.c1_stop):
            kept.append(unit.index)
        else:
            copied.append((unit.index, (ob, og, oh, start, stop)))
    return Layout(old, new, kept, copied, computed)


# ---------------------------------------------------------------- crash points (for the fault tests)
_STEPS = {"n": 0}


def _step(phase: str) -> None:
    """A point where a crash may happen: with ``SWEEP_EXTEND_STOP_AT="PHASE:N"`` the process stops itself
    (SIGSTOP) at its N-th step of that phase, so that a test can SIGKILL it there (a real kill, gated on
    an event, not on a clock). No effect otherwise."""
    at = os.environ.get("SWEEP_EXTEND_STOP_AT")
    if not at:
        return
    want, _, n = at.partition(":")
    if want != phase:
        return
    _STEPS["n"] += 1
    if _STEPS["n"] == int(n or 1):
        os.kill(os.getpid(), signal.SIGSTOP)


# ---------------------------------------------------------------- the two phases
def _stage_loc(loc: Location) -> Location:
    return location(f"{loc.url}/{STAGE_DIR}/stage" if loc.remote else loc.path / STAGE_DIR / "stage")


def _array_meta(loc: Location, name: str) -> dict[str, Any]:
    meta = json.loads(loc.read_text(f"{name}/zarr.json"))
    meta.pop("shape", None)
    return meta


def _copy_file(src: Location, dst: Location, rel: str) -> None:
    """Copy one file (a chunk or a metadata document) byte for byte, atomically at the destination."""
    if not dst.remote and not src.remote:
        target = dst.path / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".partial")  # removed by remove_partials if we are killed here
        tmp.write_bytes((src.path / rel).read_bytes())
        os.replace(tmp, target)
        return
    if src.remote and dst.remote and src.fs is dst.fs:
        src.fs.copy(src._key(rel), dst._key(rel))
        return
    data = (src.path / rel).read_bytes() if not src.remote else src.fs.cat_file(src._key(rel))
    if dst.remote:
        dst.fs.pipe_file(dst._key(rel), data)
    else:
        (dst.path / rel).parent.mkdir(parents=True, exist_ok=True)
        (dst.path / rel).write_bytes(data)


def _remove_stage(loc: Location) -> None:
    import contextlib

    there = (loc.path / STAGE_DIR).exists() if not loc.remote else bool(loc.files(STAGE_DIR))
    if there:
        with contextlib.suppress(FileNotFoundError):
            loc.remove_entry(STAGE_DIR)


def _pool():
    return ThreadPoolExecutor(max_workers=16)


def _stage(loc: Location, layout: Layout) -> None:
    """Phase 1: the grown template and the copied units under the stage; the atlas is only read."""
    import asyncio

    import zarr
    import zarr.api.asynchronous as za
    from zarr.core.sync import sync

    from sweep.store import _quiet_zarr, _variables, create_template

    stage = _stage_loc(loc)
    _remove_stage(loc)
    create_template(layout.new.spec, stage, layout.new)
    if not zarr.config.get("array.write_empty_chunks"):
        zarr.config.set({"array.write_empty_chunks": True})
    names = list(_variables())
    old_store, stage_store = loc.zarr_store(read_only=True), stage.zarr_store()

    async def copy_all(batch):
        src = await za.open_group(old_store, mode="r", use_consolidated=True)
        dst = await za.open_group(stage_store, mode="r+", use_consolidated=True)
        sarr = await asyncio.gather(*(src.getitem(n) for n in names))
        darr = await asyncio.gather(*(dst.getitem(n) for n in names))

        async def one(index, source):
            ob, og, oh, start, stop = source
            sel_old = (slice(ob, ob + 1), slice(og, og + 1), slice(oh, oh + 1), slice(start, stop), slice(None))
            unit = layout.new.unit(index)
            values = await asyncio.gather(*(a.getitem(sel_old) for a in sarr))
            await asyncio.gather(*(a.setitem(unit.selection, v) for a, v in zip(darr, values, strict=True)))

        await asyncio.gather(*(one(i, s) for i, s in batch))

    ctx = _quiet_zarr()
    try:
        batch_size = 8
        for k in range(0, len(layout.copied), batch_size):
            sync(copy_all(layout.copied[k:k + batch_size]))
            _step("stage")
    finally:
        ctx.__exit__(None, None, None)


def _is_ours(rel: str) -> bool:
    return rel.split("/", 1)[0] in (JOURNAL_NAME, STAGE_DIR, ".sweep-lock.json", ".sweep-progress.json") or \
        rel.endswith(".partial") or rel.endswith(".tmp")


def _apply(loc: Location, journal: dict[str, Any]) -> None:
    """Phase 2 (after the switch): the atlas becomes the stage plus the kept chunks. Idempotent."""
    import zarr

    from sweep.store import _quiet_zarr

    stage = _stage_loc(loc)
    new_spec = parse_spec(json.loads(journal["new_spec"]))
    plan = make_plan(new_spec)
    arrays = set(journal["arrays"])
    staged = {rel for rel in stage.files("") if not rel.endswith(".partial")}
    if "zarr.json" not in staged:
        raise StoreError(f"{loc.url!r}: the extension's stage is incomplete after its switch; the atlas cannot be "
                         f"finished from it (was {STAGE_DIR} deleted by hand?)")
    status = zarr.open_array(stage.zarr_store(read_only=True), path="status", mode="r")
    kept = set()
    for index in journal["kept"]:
        key = status.metadata.encode_chunk_key((*index, 0))
        kept |= {f"{name}/{key}" for name in journal["variables"]}
    present = {rel for rel in loc.files("") if not _is_ours(rel)}
    top = {rel.split("/", 1)[0] for rel in present}
    obsolete = [rel for rel in present if rel.split("/", 1)[0] in arrays | set(DERIVED_GROUPS)
                and rel not in staged and rel not in kept and rel != "zarr.json"]
    # the status chunks first: from here on a crash leaves no old commit marker at a moved key ...
    obsolete.sort(key=lambda rel: not rel.startswith("status/"))
    with _pool() as pool:
        list(pool.map(loc.delete, [r for r in obsolete if r.startswith("status/")]))
        _step("apply")
        list(pool.map(loc.delete, [r for r in obsolete if not r.startswith("status/")]))
        _step("apply")
        # ... the data chunks and the arrays' metadata, then the status chunks (the commit markers) last
        todo = sorted((r for r in staged if r != "zarr.json"), key=lambda rel: rel.startswith("status/"))
        data = [r for r in todo if not r.startswith("status/")]
        marks = [r for r in todo if r.startswith("status/")]
        for part in (data[:len(data) // 2], data[len(data) // 2:], marks):
            list(pool.map(lambda rel: _copy_file(stage, loc, rel), part))
            _step("apply")
    for name in DERIVED_GROUPS:
        if name in top and not loc.remote:
            import shutil

            shutil.rmtree(loc.path / name, ignore_errors=True)
    # the root: the grown spec's attributes, then the consolidated metadata of the grown arrays
    _copy_file(stage, loc, "zarr.json")
    _step("apply")
    ctx = _quiet_zarr()
    try:
        store = loc.zarr_store()
        group = zarr.open_group(store, mode="r+", use_consolidated=False)
        attrs = dict(group.attrs)
        attrs.update(journal["attrs"])
        group.attrs.put(attrs)
        zarr.consolidate_metadata(store)
    finally:
        ctx.__exit__(None, None, None)
    _step("apply")
    assert plan.shape == tuple(zarr.open_array(loc.zarr_store(read_only=True), path="status", mode="r").shape)


def _finish(loc: Location, journal: dict[str, Any]) -> None:
    if journal["phase"] == "switched":
        _apply(loc, journal)
        journal = dict(journal, phase="applied")
        _write_journal(loc, journal)
        _step("apply")
    _remove_stage(loc)
    _step("apply")
    loc.delete(JOURNAL_NAME)


def relayout(path, target: CampaignSpec, say=None) -> dict[str, Any] | None:
    """Grow the atlas at ``path`` to ``target`` (the caller holds the store lock, no writer runs).

    Finishes an interrupted extension first (whatever its target), then does this one. Returns the history
    entry of the extension done, or None if the atlas already is ``target``'s (or is not there yet)."""
    import zarr

    from sweep.store import _variables, read_attrs, read_spec, scan

    say = say or (lambda msg: None)
    loc = location(path)
    journal = read_journal(loc)
    if journal is not None and journal["phase"] in ("switched", "applied"):
        say(f"extend: finishing the interrupted extension to spec {journal['to_hash'][:12]}")
        _finish(loc, journal)
    elif journal is not None:  # interrupted while staging: the atlas is as it was; stage again
        say("extend: an extension was interrupted while staging; the atlas is unchanged, staging again")
    if not loc.exists("zarr.json"):
        return None
    attrs = read_attrs(loc)
    if "sweep_spec" not in attrs or attrs.get("sweep_template") != "complete":
        return None
    stored = read_spec(loc)
    if spec_hash(stored) == spec_hash(target):
        if journal is not None and journal["phase"] == "staging":
            _remove_stage(loc)
            loc.delete(JOURNAL_NAME)
        return None
    checked = grown_spec(stored, target)  # refuses a spec that is not a growth (naming the fields)
    if not all(np.array_equal(checked.axes[a], target.axes[a]) for a in GRID_AXES):
        raise InputError("extend: the grown spec must hold every grid value of the atlas")
    target = target.with_store(loc.url)  # its own form of the axes (a range stays a range): its own hash
    old, new = make_plan(stored), make_plan(target)
    variables = list(_variables())
    have = {name for name, _ in zarr.open_group(loc.zarr_store(read_only=True), mode="r").arrays()}
    if missing := [v for v in variables if v not in have]:
        raise StoreError(f"{loc.url!r} was made by an older sweep without {', '.join(missing)}; it cannot be grown "
                         f"(compute the grown grid in a new store)")
    result = scan(old, loc)
    layout = plan_layout(old, new, result.states)
    added = {axis: [float(v) if axis != "branch" else int(v) for v in target.axes[axis]
                    if float(v) not in set(float(u) for u in stored.axes[axis])] for axis in GRID_AXES}
    entry = {"time": _now(), "from_hash": spec_hash(stored), "to_hash": spec_hash(target),
             "added": {k: v for k, v in added.items() if v}, "units_kept": len(layout.kept),
             "units_moved": len(layout.copied), "units_to_compute": layout.computed,
             "omega_changed": bool(added["omega"])}
    history = json.loads(attrs.get(EXTENSIONS_ATTR, "[]")) + [entry]
    journal = {"phase": "staging", "from_hash": entry["from_hash"], "to_hash": entry["to_hash"],
               "old_spec": canonical_json(stored), "new_spec": canonical_json(target),
               "arrays": variables + list(GRID_AXES), "variables": variables, "kept": [], "entry": entry,
               "attrs": {"created": attrs.get("created"), EXTENSIONS_ATTR: json.dumps(history),
                         "sweep_template": "complete"}}
    _write_journal(loc, journal)
    say(f"extend: {stored.shape} -> {new.shape} (branch, gamma, h, c1, omega): {len(layout.kept)} units kept in "
        f"place, {len(layout.copied)} moved, {layout.computed} to compute"
        + ("; a new omega value: every omega line is computed again" if added["omega"] else ""))
    _stage(loc, layout)
    stage = _stage_loc(loc)
    if layout.kept and not all(_array_meta(loc, n) == _array_meta(stage, n) for n in variables):
        _remove_stage(loc)  # an atlas of another encoding (an older sweep): give up, the atlas is unchanged
        loc.delete(JOURNAL_NAME)
        raise StoreError(f"{loc.url!r}: its chunk encoding differs from this sweep's; grow it with the sweep "
                         f"version that made it, or compute the grown grid in a new store")
    journal = dict(journal, kept=[list(i) for i in layout.kept], phase="switched")
    _write_journal(loc, journal)  # the commit point
    _step("switch")
    _finish(loc, journal)
    return entry


def _now() -> str:
    from sweep.store import _now as now

    return now()
