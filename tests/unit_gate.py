"""A gate on the units of a campaign: each unit, in whatever process computes it, waits for the test's word.

The dask task of every unit is :func:`sweep.runner.run_unit`. :meth:`UnitGate.wrap` wraps it so that a unit
first writes ``started-<unit>`` into the gate's directory, then waits until ``release-<unit>`` or
``release-all`` exists there (bounded: past ``hold`` seconds it raises instead of computing), then computes
and commits as usual, and finally writes ``finished-<unit>`` holding ``committed`` or the error that stopped
its commit. A test thereby knows, from files and not from a clock, which units are in flight, that none can
finish behind its back, and when their threads have ended (after which no commit of theirs can come).

A **selective** gate (``UnitGate(..., selective=True)``) holds only the units of the drive amplitudes a test
names (:meth:`hold_h`) and lets every other unit through: it is how a test holds one campaign of a service that
runs several (unit names repeat across campaigns; a test gives its held campaign an h of its own). Its files
carry the h: ``started-h<h>-<unit>``, ``release-h<h>-<unit>`` (:meth:`tag` makes the name).

Two ways in: :meth:`UnitGate.install` patches ``sweep.runner.run_unit`` in this process (for in-process
clusters: the runner looks the task function up when it submits), and :meth:`UnitGate.env` returns the
``PYTHONPATH`` that makes every Python process started with it (a ``sweep serve`` and the scheduler and
workers of its embedded cluster, which inherit its environment) patch it on import, through a
``sitecustomize`` module written into the gate's directory. The embedded cluster admits only the service's
in-memory TLS credentials and drops ``DASK_DISTRIBUTED__*`` from its children, so neither a client on its
workers nor a worker preload could do this; an inherited ``PYTHONPATH`` reaches them.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from pathlib import Path

__all__ = ["UnitGate"]

# written as sitecustomize.py into the gate's directory: on the import of sweep.runner (and only then), load
# this file as a module of its own and wrap run_unit; nothing else in the process changes
_SITECUSTOMIZE = '''\
import importlib.abc
import importlib.util
import sys

_GATE, _HELPER, _HOLD = {gate!r}, {helper!r}, {hold!r}


class _GateRunUnit(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "sweep.runner":
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        exec_module = spec.loader.exec_module

        def exec_and_gate(module):
            exec_module(module)
            helper_spec = importlib.util.spec_from_file_location("_sweep_unit_gate", _HELPER)
            helper = importlib.util.module_from_spec(helper_spec)
            helper_spec.loader.exec_module(helper)
            module.run_unit = helper.UnitGate(_GATE, hold=_HOLD).wrap(module.run_unit)

        spec.loader.exec_module = exec_and_gate
        return spec


sys.meta_path.insert(0, _GateRunUnit())
'''


class UnitGate:
    """The files of a gate in ``directory``; ``hold``: how long a unit waits for its release at most (s)."""

    def __init__(self, directory: str | os.PathLike, hold: float = 120.0, selective: bool = False):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.hold = hold
        if selective:
            self._write("selective", "")

    @staticmethod
    def tag(h: float, name: str | None = None) -> str:
        """The name a selective gate gives the unit ``name`` of drive amplitude ``h`` (without ``name``: the prefix
        of all of that h's units)."""
        return f"h{float(h):.6g}-" + (name or "")

    def _held(self, name: str, h: float, selective: bool) -> bool:
        if self._exists(f"release-{name}") or self._exists("release-all"):
            return False
        return self._exists(f"hold-{self.tag(h)}") if selective else True

    # ---- the worker's side
    def wrap(self, run_unit):
        gate = self

        @functools.wraps(run_unit)  # same module and name: pickled by reference, the worker's own copy is used
        def gated_run_unit(store, unit, params, run_id):
            selective = gate._exists("selective")
            name = gate.tag(unit.h, unit.name) if selective else unit.name
            gate._write(f"started-{name}", "")
            t0 = time.monotonic()
            while gate._held(name, unit.h, selective):
                if time.monotonic() - t0 > gate.hold:
                    gate._write(f"finished-{name}", "GateTimeout")
                    raise RuntimeError(f"unit {name} was not released within {gate.hold} s")
                time.sleep(0.01)
            outcome = "committed"
            try:
                return run_unit(store, unit, params, run_id)
            except BaseException as exc:
                outcome = f"{type(exc).__name__}: {exc}"
                raise
            finally:
                gate._write(f"finished-{name}", outcome)

        return gated_run_unit

    def install(self, monkeypatch) -> None:
        """Gate the units of in-process workers (``LocalCluster(processes=False)``) through ``monkeypatch``."""
        import sweep.runner

        monkeypatch.setattr(sweep.runner, "run_unit", self.wrap(sweep.runner.run_unit))

    def env(self) -> dict[str, str]:
        """``PYTHONPATH`` for a subprocess whose Python processes (and their children) gate their units."""
        site = self.directory / "site"
        site.mkdir(exist_ok=True)
        (site / "sitecustomize.py").write_text(_SITECUSTOMIZE.format(
            gate=os.fspath(self.directory.resolve()), helper=os.fspath(Path(__file__).resolve()), hold=self.hold))
        rest = os.environ.get("PYTHONPATH", "")
        return {"PYTHONPATH": os.pathsep.join([os.fspath(site.resolve())] + ([rest] if rest else []))}

    # ---- the test's side
    def release(self, name: str | None = None) -> None:
        """Let one unit (by name) or every unit, now and later, go on."""
        self._write(f"release-{name}" if name else "release-all", "")

    def hold_h(self, h: float) -> None:
        """(Selective gate) hold every unit of drive amplitude ``h`` that starts from now on until released."""
        self._write(f"hold-{self.tag(h)}", "")

    def release_h(self, h: float) -> None:
        """(Selective gate) let the units of ``h`` go on, those waiting and those to come."""
        (self.directory / f"hold-{self.tag(h)}").unlink(missing_ok=True)

    def started_h(self, h: float) -> set[str]:
        """(Selective gate) the tagged names of the units of ``h`` that have started (pass one to :meth:`release`)."""
        return {n for n in self.started() if n.startswith(self.tag(h))}

    def started(self) -> set[str]:
        return self._names("started-")

    def finished(self) -> dict[str, str]:
        """Unit name -> ``committed`` or the error of its commit, for the units whose thread has ended."""
        return {name: (self.directory / f"finished-{name}").read_text() for name in self._names("finished-")}

    def wait(self, predicate, what: str, timeout: float = 300.0):
        """Poll ``predicate()`` until it is true (the timeout is a guard against a hang, never the gate)."""
        t0 = time.monotonic()
        while not (value := predicate()):
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"timed out after {timeout} s waiting for {what} "
                                     f"(started {sorted(self.started())}, finished {self.finished()})")
            time.sleep(0.05)
        return value

    def wait_started(self, n: int, timeout: float = 300.0) -> set[str]:
        """Wait until at least ``n`` units have started; returns the names of those that have."""
        def enough():
            started = self.started()
            return started if len(started) >= n else None

        return self.wait(enough, f"{n} units started", timeout)

    def wait_finished(self, names, timeout: float = 300.0) -> dict[str, str]:
        """Wait until the threads of the units ``names`` have ended; returns :meth:`finished`."""
        names = set(names)

        def all_of_them():
            finished = self.finished()
            return finished if names <= set(finished) else None

        return self.wait(all_of_them, f"units {sorted(names)} to finish", timeout)

    # ---- files, written whole (a reader never sees half a file)
    def _names(self, prefix: str) -> set[str]:
        return {p.name[len(prefix):] for p in self.directory.glob(prefix + "*") if not p.name.endswith(".tmp")}

    def _exists(self, name: str) -> bool:
        return (self.directory / name).exists()

    def _write(self, name: str, text: str) -> None:
        tmp = self.directory / f"{name}.{os.getpid()}-{threading.get_ident()}.tmp"
        tmp.write_text(text)
        os.replace(tmp, self.directory / name)
