"""Growing an atlas: along every axis it equals an atlas computed from scratch on the grown grid, a crash at any
step of the re-layout reruns to the same store, and an extension that would change an existing value is refused.

A real LocalCluster (2 processes) computes the units; the stores are real zarr stores on disk.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from sweep import extend
from sweep import store as st_store
from sweep.errors import InputError, StoreError
from sweep.plan import make_plan
from sweep.runner import BLAS_ENV, run_campaign
from sweep.spec import parse_spec
from tests.conftest import run_sweep, write_spec
from tests.extend_support import assert_same_atlas, base_spec, grown_dict, status_keys

pytestmark = [pytest.mark.cluster]


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def base(tmp_path_factory, client) -> Path:
    path = tmp_path_factory.mktemp("base") / "atlas.zarr"
    run_campaign(base_spec(path), client=client, progress=False, say=None)
    return path


def _copy(base: Path, tmp_path: Path) -> Path:
    path = tmp_path / "atlas.zarr"
    shutil.copytree(base, path)
    return path


def _scratch(tmp_path: Path, add: dict, client) -> Path:
    path = tmp_path / "scratch.zarr"
    run_campaign(grown_dict(path, add), client=client, progress=False, say=None)
    return path


def _file_stamps(path: Path) -> dict[str, tuple[int, int]]:
    return {os.fspath(p.relative_to(path)): (p.stat().st_mtime_ns, p.stat().st_size) for p in path.rglob("*")
            if p.is_file()}


CASES = {
    "gamma": ({"gamma": [0.02, 0.06]}, dict(kept=0, moved=3, computed=6)),
    "gamma_appended": ({"gamma": [0.06]}, dict(kept=3, moved=0, computed=3)),
    "h": ({"h": [0.03, 0.07]}, dict(kept=0, moved=3, computed=6)),
    "branch": ({"branch": [-1]}, dict(kept=3, moved=0, computed=3)),
    # blocks [0.1, 0.15 | 0.3, 0.45 | 0.5, 0.6 | 0.75, 0.9]: the block of 0.3, 0.45 is moved (from two old units)
    "c1": ({"c1": [0.1, 0.5, 0.9]}, dict(kept=0, moved=1, computed=3)),
    # a new omega value changes every continuation line: every unit is computed again
    "omega": ({"omega": [0.05, 0.7]}, dict(kept=0, moved=0, computed=3)),
}


# c1 inserted in the middle (blocks moved and recomputed) runs by default; every other axis is slow-marked
@pytest.mark.parametrize("case", [c if c == "c1" else pytest.param(c, marks=pytest.mark.slow) for c in CASES])
def test_an_atlas_grown_along_an_axis_equals_one_computed_from_scratch(case, base, tmp_path, client):
    add, expected = CASES[case]
    path = _copy(base, tmp_path)
    before = _file_stamps(path)
    grown = extend.check_extension(path, add=add)
    result = run_campaign(grown, client=client, progress=False, say=None, extend=True)
    assert result.units_failed == 0
    assert_same_atlas(path, _scratch(tmp_path, add, client))
    attrs = st_store.read_attrs(path)
    history = json.loads(attrs[extend.EXTENSIONS_ATTR])
    entry = history[-1]
    assert (entry["units_kept"], entry["units_moved"], entry["units_to_compute"]) == \
        (expected["kept"], expected["moved"], expected["computed"])
    assert result.units_computed == expected["computed"] and result.units_already_done == \
        expected["kept"] + expected["moved"]
    assert entry["added"] == {k: v for k, v in add.items()}
    assert attrs["sweep_spec_hash"] == entry["to_hash"] != entry["from_hash"]
    assert attrs["created"] == st_store.read_attrs(base)["created"]
    assert not (path / extend.JOURNAL_NAME).exists() and not (path / extend.STAGE_DIR).exists()
    assert not (path / st_store.LOCK_NAME).exists()
    if expected["kept"]:  # the kept units' chunk files were not rewritten
        after = _file_stamps(path)
        kept = [k for k in before if k.startswith("status/c/") and k in after]
        assert len(kept) == expected["kept"] and all(after[k] == before[k] for k in kept)


@pytest.mark.slow
def test_growing_twice_keeps_the_history(base, tmp_path, client):
    path = _copy(base, tmp_path)
    run_campaign(extend.check_extension(path, add={"gamma": [0.06]}), client=client, progress=False, say=None,
                 extend=True)
    run_campaign(extend.check_extension(path, add={"c1": [0.5]}), client=client, progress=False, say=None,
                 extend=True)
    history = json.loads(st_store.read_attrs(path)[extend.EXTENSIONS_ATTR])
    assert [e["added"] for e in history] == [{"gamma": [0.06]}, {"c1": [0.5]}]
    assert history[0]["to_hash"] == history[1]["from_hash"]
    assert_same_atlas(path, _scratch(tmp_path, {"gamma": [0.06], "c1": [0.5]}, client))


# ---------------------------------------------------------------- a crash at any step of the re-layout
class Crash(Exception):
    pass


def _count_ops(monkeypatch, crash_at: int | None) -> dict[str, int]:
    """Count (and crash at the ``crash_at``-th) every write of the re-layout: file copies, deletions, the journal,
    the phase steps. Every one of them is atomic by itself (a rename, or one PUT), so a crash between two of them
    is every crash there can be."""
    counter = {"n": 0}
    copy_file, delete, journal, step = (extend._copy_file, st_store.Location.delete, extend._write_journal,
                                        extend._step)

    def tick():
        counter["n"] += 1
        if crash_at is not None and counter["n"] == crash_at:
            raise Crash(f"crash at op {crash_at}")

    def wrap(fn):
        def wrapped(*a, **k):
            tick()
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(extend, "_copy_file", wrap(copy_file))
    monkeypatch.setattr(st_store.Location, "delete", wrap(delete))
    monkeypatch.setattr(extend, "_write_journal", wrap(journal))
    monkeypatch.setattr(extend, "_step", wrap(step))
    return counter


CRASH_ADD = {"gamma": [0.06], "c1": [0.5]}  # kept, moved and new units, and a new panel


@pytest.mark.slow
def test_a_crash_at_any_step_of_the_relayout_reruns_to_the_same_store(base, tmp_path, client, monkeypatch):
    clean = _copy(base, tmp_path / "clean")
    target = extend.check_extension(clean, add=CRASH_ADD)
    with monkeypatch.context() as m:
        counter = _count_ops(m, None)
        extend.relayout(clean, target)
    n_ops = counter["n"]
    assert n_ops > 20
    # every journal write and phase step, and copies and deletions spread over the whole re-layout
    picks = sorted({1, 2, 3, 5} | set(range(6, n_ops + 1, max(1, n_ops // 6))) | {n_ops - 1, n_ops})
    for k in picks:
        path = _copy(base, tmp_path / f"crash{k}")
        grown = extend.check_extension(path, add=CRASH_ADD)
        with monkeypatch.context() as m:
            _count_ops(m, k)
            with pytest.raises(Crash):
                extend.relayout(path, grown)
        journal = extend.read_journal(path)
        if journal is not None:  # a plain run refuses the store until the extension is finished
            with pytest.raises(StoreError, match="sweep extend"):
                st_store.create_or_open(st_store.read_spec(path), path)
            assert extend.stored_target(path).axes["c1"].tolist() == target.axes["c1"].tolist()
        # rerun: `sweep extend STORE` with no values finishes whatever was interrupted
        extend.relayout(path, extend.check_extension(path, add=CRASH_ADD))
        st_store.remove_partials(path)
        assert extend.read_journal(path) is None, k
        assert_same_atlas(path, clean)
    # and the crashed-and-rerun store, computed, equals an atlas from scratch
    run_campaign(extend.check_extension(path), client=client, progress=False, say=None, extend=True)
    assert_same_atlas(path, _scratch(tmp_path, CRASH_ADD, client))


# ---------------------------------------------------------------- refusals
def _changed(path: Path, **changes) -> object:
    d = grown_dict(path, {"gamma": [0.06]})
    for dotted, value in changes.items():
        table, key = dotted.split("__")
        d.setdefault(table, {})[key] = value
    return parse_spec(d)


@pytest.mark.parametrize("changes, fields", [
    ({"lattice__cells": 24}, ["lattice.cells"]),
    ({"solver__tol": 1e-8}, ["solver.tol"]),
    ({"lattice__cells": 16, "solver__tol": 1e-9}, ["lattice.cells", "solver.tol"]),
    ({"run__c1_per_unit": 1}, ["run.c1_per_unit"]),
    ({"verdict__factors": [2]}, ["verdict.factors"]),
])
def test_an_extension_that_changes_a_value_is_refused_naming_the_fields(base, changes, fields):
    with pytest.raises(InputError) as err:
        extend.check_extension(base, _changed(base, **changes))
    msg = str(err.value)
    assert "\n" not in msg and all(f in msg for f in fields), msg


def test_a_grown_spec_that_drops_a_value_is_refused(base):
    d = grown_dict(base, {"gamma": [0.06]})
    d["grid"]["c1"] = [0.15, 0.3, 0.6, 0.75]
    with pytest.raises(InputError, match=r"`grid.c1` drops 0.45"):
        extend.check_extension(base, parse_spec(d))
    with pytest.raises(InputError, match="within 1e-12"):
        extend.check_extension(base, add={"c1": [0.3 + 1e-15]})


def test_the_cli_refuses_with_one_line_exit_2_and_writes_nothing(base, tmp_path):
    path = _copy(base, tmp_path)
    before = _file_stamps(path)
    d = grown_dict(path, {"gamma": [0.06]})
    d["lattice"]["cells"], d["solver"]["tol"] = 24, 1e-8
    proc = run_sweep("extend", str(path), str(write_spec(tmp_path / "grown.json", d)), "--workers", "1")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "lattice.cells" in lines[0] and "solver.tol" in lines[0], proc.stderr
    proc = run_sweep("extend", str(path), "--c1", "0.5,x")
    assert proc.returncode == 2 and "`--c1`" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = run_sweep("extend", str(path), "--gamma", "0.06", "--dry-run")
    assert proc.returncode == 0 and "3 kept in place, 0 moved" in proc.stdout and "3 to compute" in proc.stdout
    assert _file_stamps(path) == before
    assert status_keys(path) == status_keys(base)
    plan = make_plan(st_store.read_spec(path))
    assert np.array_equal(st_store.scan(plan, path).states, st_store.scan(plan, base).states)
