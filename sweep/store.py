"""The atlas store: a zarr v3 group (an xarray dataset), one chunk per work unit.

Layout and protocol:

- The template (coordinates, every variable's metadata, CF attributes, provenance) is written once, by
  the driver, from lazy single-chunk dask arrays with the real zarr chunking in ``encoding`` and
  ``compute=False``: only metadata and coordinates reach the disk. The root attribute
  ``sweep_template = "complete"`` is set last; a store without it is an interrupted template and is
  rebuilt (no unit can have run before it is set).
- A unit writes its own region with integer slices in ``r+`` mode: the data variables first, then
  ``status``. ``status`` is the commit marker; its fill value 0 means "not computed". Every chunk is
  stored, also all-NaN ones (``write_empty_chunks=True``), so a missing chunk file means nothing was
  written. The task checks that its region is exactly one chunk before it writes.
- A local store is opened by plain path: zarr's ``LocalStore`` then writes every chunk to a ``*.partial``
  file and renames it into place, so a killed writer leaves a partial file, never a torn chunk;
  :func:`remove_partials` removes those when no writer runs (under the lock). A URL store
  (``s3://bucket/atlas.zarr``) goes through fsspec (:mod:`sweep.storage`): a PUT is atomic, so there
  are no partial files there.
- :class:`StoreLock` (``.sweep-lock.json`` in the store): two runs never write one store. A lock left by
  a dead process on this host is recognised (pid and process start time) and replaced, with a notice;
  a lock of another host is broken only on request (``break_lock``, ``--break-lock``). On an object
  store the lock is an object created with a conditional PUT (``If-None-Match: *``) and read back; on a
  server that ignores the condition, two runs started within the same moment may both believe they hold
  it; the run id checked before every commit still keeps a unit from being committed by a run that lost
  the lock.
- Reopening compares the spec hash and refuses another spec, naming the fields that differ.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import logging
import os
import socket
import subprocess
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sweep.errors import StoreError
from sweep.plan import DIMS, DONE, FAILED, PENDING, Plan, Unit, make_plan, unit_states
from sweep.spec import (
    DEFAULT_SPECTRUM,
    FORMER_DEFAULT_SPECTRUM,
    CampaignSpec,
    canonical_json,
    parse_spec,
    spec_diff,
    spec_hash,
)
from sweep.storage import Location, is_url, location
from workers import status as st
from workers import verdict as vd

__all__ = ["VARIABLE_ATTRS", "COORD_ATTRS", "LOCK_NAME", "PROGRESS_NAME", "StoreLock", "ScanResult",
           "template_dataset", "create_or_open", "create_template", "read_attrs", "read_spec", "check_spec",
           "scan", "write_unit", "read_unit", "write_failed", "uncommit", "remove_partials", "verify", "mark_updated",
           "provenance", "read_progress", "write_progress", "store_path",
           "TRANSIENT_ERRNOS", "is_transient", "retry_transient"]

LOCK_NAME = ".sweep-lock.json"
PROGRESS_NAME = ".sweep-progress.json"
EXTEND_JOURNAL_NAME = ".sweep-extend.json"  # an extension under way (sweep.extend)


def _variables() -> dict[str, str]:
    """``workers.states.VARIABLES``, imported only when needed (it pulls in scipy; `sweep status` does not)."""
    from workers.states import VARIABLES

    return VARIABLES

VARIABLE_ATTRS: dict[str, dict[str, Any]] = {
    "max_re_lambda": {"long_name": "largest real part of the linearization spectrum", "units": "1"},
    "leading_imag": {"long_name": "imaginary part of the leading eigenvalue (0 for an exponential instability)",
                     "units": "1"},
    "power": {"long_name": "power P = sum |psi_n|^2", "units": "1"},
    "power_paper": {"long_name": "the paper's analytic approximation of the power (eq:power_edge_approx)",
                    "units": "1"},
    "edge_amplitude": {"long_name": "edge amplitude |psi_1|", "units": "1"},
    "localization": {"long_name": "fraction of the power in the first quarter of the lattice", "units": "1"},
    "mode_localization": {"long_name": "fraction of the leading eigenmode's norm in the first quarter of the lattice",
                          "units": "1",
                          "comment": "a diagnostic only: it does not tell a finite-size instability from a real one "
                                     "(PHYSICS.md section 5); the verdict does"},
    "mode_localization_right": {"long_name": "fraction of the leading eigenmode's norm in the last quarter of the "
                                             "lattice (the right edge)", "units": "1"},
    "newton_iterations": {"long_name": "Newton iterations of the last continuation step", "units": "1"},
    "residual": {"long_name": "max norm of the stationary residual", "units": "1"},
    "spectrum_audit": {"long_name": "|max Re lambda of the spectrum method - that of the dense path| at the points "
                                    "audited ([solver] audit_fraction), NaN elsewhere", "units": "1"},
    "status": {"long_name": "status of the grid point", "units": "1", "flag_values": list(st.FLAG_VALUES),
               "flag_meanings": st.FLAG_MEANINGS,
               "comment": "0 (the fill value) means not computed; float variables are NaN where status != ok"},
    "verdict": {"long_name": "stability verdict from the leading growth rate on the reference and larger lattices",
                "units": "1", "flag_values": list(vd.FLAG_VALUES), "flag_meanings": vd.FLAG_MEANINGS,
                "comment": "0 (the fill value) means not computed; stable: max_re_lambda <= stability_tolerance; "
                           "unstable: the growth rate converges as the lattice grows; finite_size: it falls toward "
                           "zero; unresolved: the lattices tried do not settle it; no_state: status != ok "
                           "(docs/verdict.md)"},
    "max_re_lambda_large": {"long_name": "largest real part of the linearization spectrum on the largest lattice "
                                         "the verdict used (cells_large cells)", "units": "1",
                            "comment": "NaN where only the reference lattice was needed (stable or no state)"},
    "cells_large": {"long_name": "unit cells of the largest lattice the verdict used", "units": "1",
                    "comment": "0 where only the reference lattice was needed"},
}
COORD_ATTRS: dict[str, dict[str, str]] = {
    "branch": {"long_name": "phase-locked branch s", "units": "1"},
    "gamma": {"long_name": "damping Gamma", "units": "1"},
    "h": {"long_name": "parametric drive amplitude h", "units": "1"},
    "c1": {"long_name": "intra-cell coupling c1", "units": "1"},
    "omega": {"long_name": "drive frequency omega", "units": "1"},
}


def store_path(store: str | os.PathLike) -> Path | str:
    """A plain local path (zarr writes atomically only to a plain path, so ``file://`` becomes one), or a URL.

    A URL (``s3://bucket/atlas.zarr``) is returned as a string, after checking that fsspec can open it
    (a one-line StoreError names the missing package, e.g. s3fs).
    """
    loc = Location(store)
    return loc.url if loc.remote else loc.path


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _git_revision() -> str:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict[str, str]:
    """Versions, git revision and host of the process writing the store."""
    import importlib.metadata as md

    from workers import __version__

    out = {"sweep_version": __version__, "sweep_git_revision": _git_revision(), "host": socket.gethostname()}
    for pkg in ("numpy", "scipy", "dask", "distributed", "zarr", "xarray"):
        try:
            out[f"version_{pkg}"] = md.version(pkg)
        except md.PackageNotFoundError:
            out[f"version_{pkg}"] = "not installed"
    return out


# ---------------------------------------------------------------- the template
def template_dataset(spec: CampaignSpec, plan: Plan | None = None):
    """The atlas as lazy arrays (one dask chunk per variable) with the zarr chunking in ``encoding``."""
    import dask.array as da
    import xarray as xr

    plan = plan or make_plan(spec)
    coords = {}
    for name, values in spec.axes.items():
        coords[name] = xr.Variable((name,), values, attrs=COORD_ATTRS[name])
    data_vars = {}
    for name, dtype in _variables().items():
        fill = np.nan if np.dtype(dtype).kind == "f" else 0
        arr = da.full(plan.shape, fill, dtype=dtype, chunks=plan.shape)  # one dask chunk: a one-task graph
        var = xr.Variable(DIMS, arr, attrs=VARIABLE_ATTRS[name])
        var.encoding = {"chunks": plan.chunks, "fill_value": fill}
        data_vars[name] = var
    lat, sol = spec.lattice, spec.solver
    attrs = {
        "title": "stability atlas of topological edge solitons in the driven-damped nonlinear SSH lattice",
        "Conventions": "CF-1.10",
        "sweep_spec": canonical_json(spec),
        "sweep_spec_hash": plan.hash,
        "lattice_cells": lat.cells, "lattice_c2": lat.c2, "lattice_boundary": lat.boundary,
        "solver_method": sol.method, "solver_tol": sol.tol, "solver_max_iter": sol.max_iter,
        "stability_tolerance": vd.STABILITY_TOL,
        "verdict_factors": list(spec.verdict.factors),
        "verdict_cells": spec.verdict.criterion().lattices(lat.cells),
        "verdict_converged_rtol": spec.verdict.converged_rtol,
        "verdict_finite_size_ratio": spec.verdict.finite_size_ratio,
        "verdict_unstable_ratio": spec.verdict.unstable_ratio,
        "c1_per_unit": spec.run.c1_per_unit,
        **provenance(),
        "created": _now(), "updated": _now(),
    }
    return xr.Dataset(data_vars, coords=coords, attrs=attrs)


def _quiet_zarr():
    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
    warnings.filterwarnings("ignore", message=".*not recognized as a component of a Zarr hierarchy.*")
    return ctx


def create_template(spec: CampaignSpec, path, plan: Plan | None = None) -> None:
    """Write the template (metadata and coordinates only). The caller holds the store lock."""
    import zarr

    plan = plan or make_plan(spec)
    ds = template_dataset(spec, plan)
    loc = location(path)
    ctx = _quiet_zarr()
    try:
        ds.to_zarr(loc.zarr_store(), mode="a", compute=False, zarr_format=3, consolidated=True,
                   write_empty_chunks=True)
        store = loc.zarr_store()
        group = zarr.open_group(store, mode="r+")
        group.attrs["sweep_template"] = "complete"
        zarr.consolidate_metadata(store)
    finally:
        ctx.__exit__(None, None, None)


def read_attrs(path) -> dict[str, Any]:
    import zarr

    loc = location(path)
    try:
        group = zarr.open_group(loc.zarr_store(read_only=True), mode="r")
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, zarr.errors.NodeTypeValidationError) as exc:
        raise StoreError(f"{loc.url!r} is not a sweep atlas (no zarr group there: {exc})") from None
    return dict(group.attrs)


def read_spec(path) -> CampaignSpec:
    """The spec stored in an atlas (its ``run.store`` replaced by ``path``)."""
    attrs = read_attrs(path)
    if "sweep_spec" not in attrs:
        info = read_lock(path)
        if info and stale_reason(info) is None:  # a live run is making this atlas: its attributes come next
            raise StoreError(_locked_message(path, info))
        raise StoreError(f"{_name(path)!r} is not a sweep atlas (no `sweep_spec` attribute)")
    return parse_spec(json.loads(attrs["sweep_spec"])).with_store(_name(path))


def _name(path) -> str:
    return path.url if isinstance(path, Location) else os.fspath(path)


def check_spec(path, spec: CampaignSpec) -> None:
    """Refuse to continue a store made by another spec, naming what differs."""
    attrs = read_attrs(path)
    stored_hash = attrs.get("sweep_spec_hash")
    if stored_hash == spec_hash(spec):
        return
    stored = json.loads(attrs.get("sweep_spec", "{}"))
    new = json.loads(canonical_json(spec))
    diffs = [d for d in spec_diff(stored, new)
             if d.split(":")[0] not in ("run.store", "run.retries", "run.max_points", "run.window")]
    what = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "") if diffs else \
        f"hash {stored_hash} != {spec_hash(spec)}"
    former = (stored.get("solver", {}).get("spectrum") == FORMER_DEFAULT_SPECTRUM
              and spec.solver.spectrum == DEFAULT_SPECTRUM)
    hint = (f" (a spec that names no `[solver] spectrum` now means {DEFAULT_SPECTRUM!r}: name spectrum = "
            f"{FORMER_DEFAULT_SPECTRUM!r} to continue an atlas made with the former default)" if former else "")
    raise StoreError(f"{_name(path)!r} holds an atlas of another spec ({what}); use another `run.store` "
                     f"or continue it with `sweep resume {_name(path)}`{hint}")


def _template_complete(path) -> bool:
    try:
        return read_attrs(path).get("sweep_template") == "complete"
    except StoreError:
        return False


def create_or_open(spec: CampaignSpec, path, plan: Plan | None = None) -> bool:
    """Create the template or check an existing store against ``spec``. Returns True if created.

    The caller holds the lock (so no writer runs): an interrupted template is removed and rewritten.
    """
    plan = plan or make_plan(spec)
    loc = location(path)
    if loc.exists(EXTEND_JOURNAL_NAME):
        raise StoreError(f"{loc.url!r}: an extension of this atlas was interrupted; `sweep extend {loc.url}` "
                         f"finishes it")
    if _template_complete(loc):
        check_spec(loc, spec)
        return False
    ours = {LOCK_NAME, PROGRESS_NAME, EXTEND_JOURNAL_NAME}
    if loc.exists("zarr.json"):
        try:
            attrs = read_attrs(loc)
        except StoreError:
            attrs = {}
        if "sweep_spec_hash" not in attrs:
            raise StoreError(f"{loc.url!r} is a zarr store but not a sweep atlas (or its template was cut "
                             f"short before any attribute was written); choose another `run.store` or delete it")
        check_spec(loc, spec)
        # an interrupted template of this spec: nothing was computed into it yet (units start after it)
        for name in loc.entries():
            if name not in ours:
                loc.remove_entry(name)
    elif any(name not in ours for name in loc.entries()):
        raise StoreError(f"{loc.url!r} exists and is not a sweep atlas; choose another `run.store`")
    create_template(spec, loc, plan)
    return True


def mark_updated(path) -> None:
    """Set the ``updated`` attribute (driver only, under the lock) and re-consolidate the metadata.

    A transient error (:func:`is_transient`) is retried: the units are committed by then, and a full file
    descriptor table for a moment is no reason to fail the campaign that wrote them."""
    retry_transient(_mark_updated, path)


def _mark_updated(path) -> None:
    import zarr

    store = location(path).zarr_store()
    ctx = _quiet_zarr()
    try:
        group = zarr.open_group(store, mode="r+")
        group.attrs["updated"] = _now()
        zarr.consolidate_metadata(store)
    finally:
        ctx.__exit__(None, None, None)


# ---------------------------------------------------------------- transient errors
# errors of the moment, not of the store: out of file descriptors (EMFILE, ENFILE), of memory or buffers,
# an interrupted or timed-out call; retried, never a reason to fail a campaign or to leave its lock behind
TRANSIENT_ERRNOS = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOBUFS, errno.EAGAIN, errno.EINTR,
                              errno.EBUSY, errno.ETIMEDOUT})


def is_transient(exc: BaseException | None) -> bool:
    """True for an error that may pass if the same call is made again (see :data:`TRANSIENT_ERRNOS`)."""
    seen = 0
    while exc is not None and seen < 10:  # also a transient OSError wrapped by zarr, fsspec or sqlite3
        if isinstance(exc, OSError) and exc.errno in TRANSIENT_ERRNOS:
            return True
        if type(exc).__name__ == "OperationalError" and "unable to open database file" in str(exc):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def retry_transient(fn, *args, seconds: float = 60.0, first_delay: float = 0.05, **kwargs):
    """``fn(*args, **kwargs)``, called again with growing delays while it raises a transient error, for at most
    ``seconds``; any other error, or a transient one after that, is raised."""
    deadline, delay, warned = time.monotonic() + seconds, first_delay, False
    while True:
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            if not is_transient(exc) or time.monotonic() + delay > deadline:
                raise
            if not warned:
                warned = True
                logging.getLogger("sweep.store").warning("transient error in %s: %s: %s; retrying for up to %.0f s",
                                                         getattr(fn, "__name__", "a call"), type(exc).__name__, exc,
                                                         seconds)
        time.sleep(delay)
        delay = min(delay * 2, 2.0)


# ---------------------------------------------------------------- the lock
# run ids of the locks this process holds: a lock naming this process with another run id is left by a run
# of this process that has ended (a long-running service runs many), so it is stale though its pid lives
_HELD_RUN_IDS: set[str] = set()


def _process_start(pid: int) -> float | None:
    import psutil

    try:
        proc = psutil.Process(pid)
        if proc.status() == psutil.STATUS_ZOMBIE:
            return None
        return proc.create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None


def _pid_namespace() -> str | None:
    """The pid namespace of this process (Linux): two containers may share a host name, never pids."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


class StaleRunError(StoreError):
    """A task of a run that no longer holds the store lock: it did not commit (the unit stays pending)."""


@dataclass
class StoreLock:
    """An exclusive lock on a store: ``.sweep-lock.json``, created with O_EXCL on a local store.

    Holds the pid, the process start time, the host and a run id. The run id is what the tasks check
    before they commit a unit, so that a task left over from a dead or stopped run never commits into
    the store once another run holds it. On an object store the lock object is created with a
    conditional PUT, then read back to check that this run's id is in it.
    ``break_lock``: replace a lock whose owner cannot be checked from here (another host), with a notice.
    """

    path: Any
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    notice: str = ""  # set when a stale lock was replaced
    held: bool = False
    break_lock: bool = False

    def __post_init__(self) -> None:
        self.loc = location(self.path)

    @property
    def file(self) -> Path | str:
        return self.loc.ref(LOCK_NAME)

    def _info(self) -> dict[str, Any]:
        pid = os.getpid()
        return {"pid": pid, "host": socket.gethostname(), "pid_namespace": _pid_namespace(),
                "process_start": _process_start(pid), "run_id": self.run_id, "since": _now(), "time": time.time()}

    def _create(self) -> bool:
        """Create the lock if there is none; False if one is there."""
        if not self.loc.create(LOCK_NAME, json.dumps(self._info())):
            return False
        if self.loc.remote:  # a server that ignores conditional PUTs: a concurrent writer's PUT lands, then we see it
            time.sleep(0.2)
            if read_lock(self.loc).get("run_id") != self.run_id:
                raise StoreError(f"could not lock {self.loc.url!r}: another run took the lock at the same moment")
        return True

    def acquire(self) -> StoreLock:
        self.loc.mkdir()
        _HELD_RUN_IDS.add(self.run_id)  # before the file exists: a concurrent check in this process sees it held
        try:
            return self._acquire()
        except BaseException:
            if not self.held:
                _HELD_RUN_IDS.discard(self.run_id)
            raise

    def _acquire(self) -> StoreLock:
        for _ in range(3):
            try:
                created = self._create()
            except StoreError:
                raise
            except Exception as exc:
                if not self.loc.remote:
                    raise
                # no bucket, no credentials, no endpoint: one line, not a botocore traceback
                text = str(exc).strip().splitlines()
                raise StoreError(f"cannot write the lock object of {self.loc.url!r}: {type(exc).__name__}: "
                                 f"{text[0] if text else ''} (does the bucket exist; are AWS_ACCESS_KEY_ID, "
                                 f"AWS_SECRET_ACCESS_KEY and AWS_ENDPOINT_URL set?)") from None
            if created:
                self.held = True
                return self
            info = read_lock(self.loc)
            reason = stale_reason(info)
            if reason is None and self.break_lock and _unverifiable(info):
                reason = f"broken on request (`--break-lock`): {_holder(info)}"
            if reason is None:
                raise StoreError(_locked_message(self.loc, info))
            self.notice = (f"note: replaced a stale lock on {self.loc.url!r}: {reason}; "
                           f"its uncommitted units will be recomputed")
            self.loc.delete(LOCK_NAME)
        raise StoreError(f"could not lock {self.loc.url!r}: another process keeps taking the lock")

    def release(self) -> None:
        """Remove the lock if it is still this run's. A transient error (say, no file descriptor left) is
        retried for up to a minute; should it persist, the lock is still known stale to this process
        (:data:`_HELD_RUN_IDS`) and to any other once this process ends."""
        if self.held:
            try:
                info = retry_transient(_read_lock_strict, self.loc)
                if info.get("run_id") == self.run_id:
                    retry_transient(self.loc.delete, LOCK_NAME)
            finally:
                self.held = False
                _HELD_RUN_IDS.discard(self.run_id)

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def read_lock(path) -> dict[str, Any]:
    try:
        return _read_lock_strict(path)
    except OSError:
        return {"corrupt": True}


def _read_lock_strict(path) -> dict[str, Any]:
    """The lock's content ({} if there is none, ``corrupt`` if unreadable); an OSError of reading is raised."""
    try:
        return json.loads(location(path).read_text(LOCK_NAME) or "{}")
    except FileNotFoundError:
        return {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {"corrupt": True}


def stale_reason(info: dict[str, Any]) -> str | None:
    """Why a lock is stale, or None if its owner may still be running."""
    if not info:
        return "the lock file vanished"
    if info.get("corrupt") or "pid" not in info:
        return "the lock file is unreadable (its writer was killed while writing it)"
    if info.get("host") != socket.gethostname():
        return None  # cannot tell from here
    if info.get("pid_namespace") and info["pid_namespace"] != _pid_namespace():
        return None  # the same host name in another container: its pids are not ours to check
    started = _process_start(int(info["pid"]))
    if started is None:
        return f"process {info['pid']} that took it at {info.get('since')} no longer exists"
    if info.get("process_start") is not None and abs(started - float(info["process_start"])) > 1.0:
        return f"process {info['pid']} that took it at {info.get('since')} is gone (the pid was reused)"
    if int(info["pid"]) == os.getpid() and info.get("run_id") not in _HELD_RUN_IDS:
        return f"this process took it at {info.get('since')} for a run that has ended"
    return None


def _unverifiable(info: dict[str, Any]) -> bool:
    """True if the lock's owner cannot be checked from here (another host, or another pid namespace)."""
    return info.get("host") != socket.gethostname() or bool(
        info.get("pid_namespace") and info["pid_namespace"] != _pid_namespace())


def _holder(info: dict[str, Any]) -> str:
    return f"process {info.get('pid')} on host {info.get('host')} since {info.get('since')}"


def _ago(seconds: float) -> str:
    seconds = max(seconds, 0)
    return f"{seconds:.0f} s" if seconds < 120 else (f"{seconds / 60:.0f} min" if seconds < 7200 else
                                                     f"{seconds / 3600:.1f} h")


def _locked_message(path, info: dict[str, Any]) -> str:
    loc = location(path)
    hint = ""
    if _unverifiable(info):
        runs = read_progress(loc).get("runs") or [{}]
        last = runs[-1].get("updated") if runs[-1].get("run_id") == info.get("run_id") else None
        seen = f"its last progress was {_ago(time.time() - last)} ago; " if last else ""
        hint = (f"; its owner runs on another host (or container) and cannot be checked from here ({seen}a run "
                f"on a node that was lost or a batch job that ended leaves such a lock): if no run is active there, "
                f"run again with `--break-lock`")
    return (f"{loc.url!r} is being written by another run ({_holder(info)}); two runs never write one store"
            f" (see its progress with `sweep status {loc.url}`){hint}")


def lock_owner(path) -> str | None:
    """A description of a live lock holder, or None."""
    info = read_lock(path)
    if not info or stale_reason(info) is not None:
        return None
    return _holder(info)


def remove_partials(path) -> int:
    """Delete ``*.partial`` files left by killed writers (call only under the lock, with no writer running).

    An object store has none (a PUT is atomic).
    """
    loc = location(path)
    if loc.remote:
        return 0
    n = 0
    for p in loc.path.rglob("*.partial"):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            n += 1
    return n


# ---------------------------------------------------------------- progress (for `sweep status`)
def read_progress(path) -> dict[str, Any]:
    try:
        return json.loads(location(path).read_text(PROGRESS_NAME))
    except (FileNotFoundError, json.JSONDecodeError):
        return {"runs": []}


def write_progress(path, progress: dict[str, Any]) -> None:
    location(path).write_text(PROGRESS_NAME, json.dumps(progress))


# ---------------------------------------------------------------- the resume scan
@dataclass
class ScanResult:
    states: np.ndarray  # per unit: PENDING / DONE / FAILED
    torn: list[Unit]  # units whose status chunk could not be decoded
    status: np.ndarray | None = None  # the full status array, where readable

    def count(self, state: int) -> int:
        return int((self.states == state).sum())


def _open_array(path, name: str, mode: str = "r"):
    import zarr

    loc = location(path)
    return zarr.open_array(loc.zarr_store(read_only=mode == "r"), path=name, mode=mode)


def _status_array(path):
    return _open_array(path, "status")


def _chunk_key(arr, variable: str, unit: Unit) -> str:
    return f"{variable}/{arr.metadata.encode_chunk_key((*unit.index, 0))}"


def chunk_file(path, variable: str, unit: Unit) -> Path | str:
    """The file (local: a Path) or object (a URL) of a unit's chunk of ``variable``."""
    loc = location(path)
    return loc.ref(_chunk_key(_open_array(loc, variable), variable, unit))


def scan(plan: Plan, path) -> ScanResult:
    """Read the status chunks and classify every unit. Undecodable (torn) status chunks count as pending.

    Only the chunk files that exist are read (concurrently); a missing one is a pending unit.
    """
    import asyncio

    from zarr.core.sync import sync

    loc = location(path)
    arr = _status_array(loc)
    if tuple(arr.shape) != plan.shape or tuple(arr.chunks) != plan.chunks:
        raise StoreError(f"{loc.url!r}: `status` has shape {arr.shape} and chunks {arr.chunks}, the spec "
                         f"needs {plan.shape} and {plan.chunks}")
    present = loc.files("status") - {"zarr.json"}
    encode = arr.metadata.encode_chunk_key
    units = [u for u in plan.units() if encode((*u.index, 0)) in present] if present else []
    status = np.zeros(plan.shape, dtype=np.int8)
    torn: list[Unit] = []
    aarr = arr._async_array

    async def read(unit: Unit):
        try:
            return unit, await aarr.getitem(unit.selection)
        except Exception:
            return unit, None

    async def read_all():
        return await asyncio.gather(*(read(u) for u in units))

    if len(units) * 4 >= plan.n_units:  # mostly written: one read of the whole array is quicker
        try:
            status = np.asarray(arr[...])
            return ScanResult(unit_states(plan, status), [], status)
        except Exception:  # a chunk does not decode: find which, unit by unit
            status = np.zeros(plan.shape, dtype=np.int8)
    for unit, values in (sync(read_all()) if units else []):
        if values is None:
            torn.append(unit)
        else:
            status[unit.selection] = np.asarray(values)
    return ScanResult(unit_states(plan, status), torn, status)


def uncommit(path, unit: Unit) -> None:
    """Delete a unit's status chunk: the unit becomes pending (its data chunks are rewritten by the rerun)."""
    loc = location(path)
    loc.delete(_chunk_key(_status_array(loc), "status", unit))


def verify(plan: Plan, path) -> list[tuple[Unit, str]]:
    """Check every committed unit: each variable's chunk exists and decodes, status is all set, NaN where not ok.

    Returns (unit, problem) pairs; an empty list means the store is sound.
    """
    loc = location(path)
    result = scan(plan, loc)
    problems: list[tuple[Unit, str]] = [(u, "status chunk does not decode (torn)") for u in result.torn]
    arrays = {name: _open_array(loc, name) for name in _variables()}
    present = {name: loc.files(name) for name in arrays}
    for index in zip(*np.nonzero(result.states != PENDING)):
        unit = plan.unit(index)
        status = result.status[unit.selection]
        for name, arr in arrays.items():
            if arr.metadata.encode_chunk_key((*unit.index, 0)) not in present[name]:
                problems.append((unit, f"`{name}` chunk is missing"))
                continue
            try:
                values = np.asarray(arr[unit.selection])
            except Exception as exc:
                problems.append((unit, f"`{name}` chunk does not decode ({type(exc).__name__})"))
                continue
            if values.dtype.kind == "f" and not np.all(np.isnan(values[status != st.OK])):
                problems.append((unit, f"`{name}` is not NaN where status is not ok"))
    return problems


def reachable(store: str) -> bool:
    """True if this process (a worker) can read the atlas's root metadata (run with ``client.run``)."""
    try:
        return location(store).exists("zarr.json")
    except Exception:
        return False


# ---------------------------------------------------------------- region writes (on the workers)
def _check_region(arr, unit: Unit) -> None:
    chunks, shape = tuple(arr.chunks), tuple(arr.shape)
    sel = unit.selection
    for axis, s in enumerate(sel[:4]):
        start, stop = s.start, s.stop
        if start % chunks[axis] != 0 or stop != min(start + chunks[axis], shape[axis]):
            raise StoreError(f"unit {unit.name}: region {sel} is not exactly one chunk of {chunks} in shape {shape} "
                             f"(parallel writes would lose data)")
    if chunks[4] != shape[4]:
        raise StoreError(f"unit {unit.name}: the store chunks omega by {chunks[4]}, a unit writes all {shape[4]}")


def _check_lock(path, run_id: str | None, unit: Unit) -> None:
    if run_id is None:
        return
    if read_lock(path).get("run_id") != run_id:
        raise StaleRunError(f"unit {unit.name}: the run that submitted it no longer holds the lock on "
                            f"{_name(path)!r}; not committing")


async def _arrays(store, mode: str, names: list[str]) -> list:
    """The atlas arrays ``names`` of ``store`` (zarr's asynchronous API; consolidated: the metadata comes from the
    root document, the store is never listed)."""
    import asyncio

    import zarr.api.asynchronous as za

    group = await za.open_group(store, mode=mode, use_consolidated=True)
    return await asyncio.gather(*(group.getitem(name) for name in names))


async def _write_region(store, unit: Unit, arrays: dict[str, np.ndarray], names: list[str]) -> None:
    """Write one unit's chunk of each of ``names``, all at once (zarr's asynchronous API: the chunk writes
    overlap, 2.4x faster than xarray's variable-by-variable ``to_zarr(region=...)``, which wrote the same
    bytes: tests/test_store.py compares them chunk file by chunk file)."""
    import asyncio

    variables = _variables()
    targets = await _arrays(store, "r+", names)
    sel = unit.selection
    await asyncio.gather(*(arr.setitem(sel, np.asarray(arrays[name], dtype=variables[name])[None, None, None])
                           for arr, name in zip(targets, names, strict=True)))


def write_unit(path, unit: Unit, arrays: dict[str, np.ndarray], run_id: str | None = None) -> None:
    """Write one unit's arrays (each (n_c1, n_omega)) into its region: data first, then the status commit."""
    loc = location(path)
    arr = _status_array(loc)
    _check_region(arr, unit)
    expected = (unit.c1_stop - unit.c1_start, arr.shape[4])
    variables = _variables()
    for name in variables:
        if np.shape(arrays[name]) != expected:
            raise StoreError(f"unit {unit.name}: `{name}` has shape {np.shape(arrays[name])}, the region is {expected}")
    if (np.asarray(arrays["status"]) == st.NOT_COMPUTED).any():  # would never count as committed
        raise StoreError(f"unit {unit.name}: the computed status holds the fill value {st.NOT_COMPUTED} "
                         f"(not computed) at some points; not committing")
    _check_lock(loc, run_id, unit)
    # All-NaN chunks must be stored: zarr's `array.write_empty_chunks` is set for the whole (worker) process,
    # not in a context (a context would be restored under a concurrent task in another thread).
    import zarr
    from zarr.core.sync import sync

    if not zarr.config.get("array.write_empty_chunks"):
        zarr.config.set({"array.write_empty_chunks": True})
    store = loc.zarr_store()
    sync(_write_region(store, unit, arrays, [name for name in variables if name != "status"]))
    _check_lock(loc, run_id, unit)
    sync(_write_region(store, unit, arrays, ["status"]))


def read_unit(path, unit: Unit) -> dict[str, np.ndarray]:
    """One committed unit's arrays (each (n_c1, n_omega), every atlas variable), as ``write_unit`` takes them."""
    from zarr.core.sync import sync

    return sync(_read_region(location(path).zarr_store(read_only=True), unit, list(_variables())))


async def _read_region(store, unit: Unit, names: list[str]) -> dict[str, np.ndarray]:
    import asyncio

    targets = await _arrays(store, "r", names)
    values = await asyncio.gather(*(arr.getitem(unit.selection) for arr in targets))
    return {name: np.asarray(v)[0, 0, 0] for name, v in zip(names, values, strict=True)}


def failed_arrays(shape: tuple[int, int]) -> dict[str, np.ndarray]:
    out = {}
    for name, dtype in _variables().items():
        fill = np.nan if np.dtype(dtype).kind == "f" else 0
        out[name] = np.full(shape, fill, dtype=dtype)
    out["status"][:] = st.FAILED
    out["verdict"][:] = vd.NO_STATE
    return out


def write_failed(path, unit: Unit, run_id: str | None = None) -> None:
    """Commit a unit as failed (the driver does this when its task raised or kept killing workers)."""
    loc = location(path)
    n_omega = _status_array(loc).shape[4]
    write_unit(loc, unit, failed_arrays((unit.c1_stop - unit.c1_start, n_omega)), run_id)


def open_dataset(store):
    """The atlas as a lazy xarray Dataset (a local path or a URL)."""
    import xarray as xr

    return xr.open_zarr(location(store).zarr_store(read_only=True), consolidated=True)


__all__ += ["lock_owner", "read_lock", "stale_reason", "chunk_file", "failed_arrays", "PENDING", "DONE", "FAILED",
            "StaleRunError", "reachable", "open_dataset", "is_url"]


# ---------------------------------------------------------------- boundary groups (the tracing units)
BOUNDARIES_GROUP = "boundaries"  # the traced curves of the whole atlas: xarray.open_zarr(store, group="boundaries")
BOUNDARY_PANELS_GROUP = "boundary_panels"  # one group per traced panel (the units' results), boundary_panels/<name>
BOUNDARY_COMMIT = "sweep_boundaries_options"  # a panel group's commit marker: the tracing options' hash, set last


def write_boundary_panel(path, panel, table, options: str, run_id: str | None = None) -> None:
    """Write one traced panel's table (an ``xarray.Dataset``) as ``boundary_panels/<panel.name>``, the commit last.

    The group is replaced whole; until its commit attribute is set it counts as not traced.
    """
    import zarr

    loc = location(path)
    group = f"{BOUNDARY_PANELS_GROUP}/{panel.name}"
    _check_lock(loc, run_id, panel)
    ctx = _quiet_zarr()
    try:
        table.to_zarr(loc.zarr_store(), group=group, mode="w", zarr_format=3, consolidated=False)
        _check_lock(loc, run_id, panel)
        zarr.open_group(loc.zarr_store(), path=group, mode="r+").attrs[BOUNDARY_COMMIT] = options
    finally:
        ctx.__exit__(None, None, None)


def boundary_panels_done(path, options: str) -> set[str]:
    """The names of the panels traced (committed) with these options."""
    import zarr

    loc = location(path)
    done = set()
    try:
        root = zarr.open_group(loc.zarr_store(read_only=True), path=BOUNDARY_PANELS_GROUP, mode="r",
                               use_consolidated=False)
    except Exception:  # no panel traced yet
        return done
    for name, node in root.groups():
        if node.attrs.get(BOUNDARY_COMMIT) == options:
            done.add(name)
    return done


def read_boundary_panel(path, name: str):
    import xarray as xr

    loc = location(path)
    return xr.open_zarr(loc.zarr_store(read_only=True), group=f"{BOUNDARY_PANELS_GROUP}/{name}",
                        consolidated=False).load()


def write_boundaries(path, table) -> None:
    """Write the combined table as the ``boundaries`` group (driver only, under the lock) and re-consolidate."""
    import zarr

    loc = location(path)
    ctx = _quiet_zarr()
    try:
        table.to_zarr(loc.zarr_store(), group=BOUNDARIES_GROUP, mode="w", zarr_format=3, consolidated=False)
        zarr.consolidate_metadata(loc.zarr_store())
    finally:
        ctx.__exit__(None, None, None)


def open_boundaries(path):
    """The ``boundaries`` group as an ``xarray.Dataset`` (loaded), or None if the atlas was never traced."""
    import xarray as xr

    loc = location(path)
    if not loc.exists(f"{BOUNDARIES_GROUP}/zarr.json"):
        return None
    ctx = _quiet_zarr()
    try:
        return xr.open_zarr(loc.zarr_store(read_only=True), group=BOUNDARIES_GROUP, consolidated=False).load()
    finally:
        ctx.__exit__(None, None, None)


__all__ += ["BOUNDARIES_GROUP", "BOUNDARY_PANELS_GROUP", "write_boundary_panel", "boundary_panels_done",
            "read_boundary_panel", "write_boundaries", "open_boundaries"]


# ---------------------------------------------------------------- the validation group (the validation units)
VALIDATION_GROUP = "validation"  # xarray.open_zarr(store, group="validation"): one (sample, eps) chunk per unit


def validation_attrs(path) -> dict[str, Any] | None:
    """The ``validation`` group's attributes, or None if the atlas has none (or only a cut-short template)."""
    import zarr

    loc = location(path)
    if not loc.exists(f"{VALIDATION_GROUP}/zarr.json"):
        return None
    try:
        group = zarr.open_group(loc.zarr_store(read_only=True), path=VALIDATION_GROUP, mode="r",
                                use_consolidated=False)
    except Exception:  # noqa: BLE001 - an unreadable group is a cut-short template
        return None
    return dict(group.attrs)


def create_validation(path, table) -> None:
    """Write the group's template (``sweep.validation.template``; driver only, under the lock), its commit last."""
    import zarr

    from sweep.validation import TEMPLATE_ATTR

    loc = location(path)
    ctx = _quiet_zarr()
    try:
        table.to_zarr(loc.zarr_store(), group=VALIDATION_GROUP, mode="w", compute=False, zarr_format=3,
                      consolidated=False, write_empty_chunks=True)
        store = loc.zarr_store()
        zarr.open_group(store, path=VALIDATION_GROUP, mode="r+").attrs[TEMPLATE_ATTR] = "complete"
        zarr.consolidate_metadata(store, path=VALIDATION_GROUP)
        zarr.consolidate_metadata(store)  # the root's too: xarray finds the group through it
    finally:
        ctx.__exit__(None, None, None)


def validation_states(path) -> np.ndarray:
    """``chain_verdict`` of every (sample, eps): 0 where the unit is not committed (an undecodable chunk is 0)."""
    from sweep.validation import COMMIT

    arr = _open_array(path, f"{VALIDATION_GROUP}/{COMMIT}")
    try:
        return np.asarray(arr[...])
    except Exception:  # noqa: BLE001 - a chunk that does not decode: read unit by unit
        out = np.zeros(arr.shape, dtype=np.int8)
        for i, j in np.ndindex(*arr.shape):
            with contextlib.suppress(Exception):
                out[i, j] = arr[i, j]
        return out


def write_validation_unit(path, unit, arrays: dict[str, np.ndarray], run_id: str | None = None) -> None:
    """Write one validation unit's region (``sweep.validation.unit_arrays``): the figures first, the commit last."""
    import zarr

    from sweep.validation import COMMIT

    loc = location(path)
    if not zarr.config.get("array.write_empty_chunks"):
        zarr.config.set({"array.write_empty_chunks": True})
    group = zarr.open_group(loc.zarr_store(), path=VALIDATION_GROUP, mode="r+", use_consolidated=True)
    i, j = unit.index
    _check_lock(loc, run_id, unit)
    for name, values in arrays.items():
        if name != COMMIT:
            group[name][i: i + 1, j: j + 1] = values
    _check_lock(loc, run_id, unit)
    group[COMMIT][i: i + 1, j: j + 1] = arrays[COMMIT]


def open_validation(path, variables: list[str] | None = None):
    """The ``validation`` group as an ``xarray.Dataset`` (loaded), or None if the atlas was never validated.

    ``variables``: load only these (and the coordinates); on an object store every chunk is a request, and the
    driver needs only the per-sample variables to list the units, not every unit's figures and series."""
    import xarray as xr

    loc = location(path)
    if validation_attrs(loc) is None:
        return None
    ctx = _quiet_zarr()
    try:
        ds = xr.open_zarr(loc.zarr_store(read_only=True), group=VALIDATION_GROUP, consolidated=True)
        if variables is not None:  # every coordinate kept (eps, step too)
            ds = ds.drop_vars([name for name in ds.data_vars if name not in set(variables)])
        return ds.load()
    finally:
        ctx.__exit__(None, None, None)


__all__ += ["VALIDATION_GROUP", "validation_attrs", "create_validation", "validation_states", "write_validation_unit",
            "open_validation"]
