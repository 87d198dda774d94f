"""The plan: the grid cut into work units, each exactly one zarr chunk of every atlas variable.

A unit is all of omega for a block of ``run.c1_per_unit`` c1 values at one (branch, gamma, h); its chunk
shape is (1, 1, 1, c1_per_unit, n_omega) in the atlas dimension order (branch, gamma, h, c1, omega); the
last c1 block may be shorter. Which units are pending is a pure function of the plan and the stored
``status`` (:func:`unit_states`, :func:`pending_units`): no dask, no I/O. A unit at -h whose unit at +h is
pending too is committed by the same task, and a unit whose mirror is already committed is copied from it
(:func:`with_mirrors`: the sign of h is not physics).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from sweep.spec import CampaignSpec, spec_hash
from workers import status as st

__all__ = ["DIMS", "Unit", "Plan", "make_plan", "unit_states", "pending_units", "with_mirrors", "PENDING", "DONE",
           "FAILED",
           "PanelUnit", "panel_units", "traceable_panels", "panel_key", "ValidationUnit", "validation_key"]

DIMS = ("branch", "gamma", "h", "c1", "omega")

# the state of a unit, as read from its status chunk
PENDING = 0  # not committed: no status chunk, or one still holding the fill value somewhere (torn)
DONE = 1  # committed by the unit itself
FAILED = 2  # committed as failed by the driver (the task raised or kept killing workers)


@dataclass(frozen=True)
class Unit:
    """One work unit: its indices in unit space (branch, gamma, h, c1 block) and its parameters.

    ``mirrors``: the units at -h that its task also commits, with the same arrays; ``copy_of``: its mirror, already
    committed, whose arrays its task copies instead of computing them (:func:`with_mirrors`)."""

    index: tuple[int, int, int, int]
    branch: int
    gamma: float
    h: float
    c1_start: int
    c1_stop: int
    mirrors: tuple[Unit, ...] = field(default=(), compare=False, repr=False)
    copy_of: Unit | None = field(default=None, compare=False, repr=False)

    @property
    def commits(self) -> int:
        """How many units its task commits: itself and its mirrors."""
        return 1 + len(self.mirrors)

    @property
    def region(self) -> dict[str, slice]:
        """The unit's region in the atlas, as integer slices (for ``to_zarr(region=...)``)."""
        ib, ig, ih, _ = self.index
        return {"branch": slice(ib, ib + 1), "gamma": slice(ig, ig + 1), "h": slice(ih, ih + 1),
                "c1": slice(self.c1_start, self.c1_stop)}

    @property
    def selection(self) -> tuple[slice, ...]:
        r = self.region
        return (r["branch"], r["gamma"], r["h"], r["c1"], slice(None))

    @property
    def name(self) -> str:
        return "-".join(str(i) for i in self.index)


@dataclass(frozen=True)
class Plan:
    """The units of a spec, in a deterministic order (branch, gamma, h, c1 block: row-major)."""

    spec: CampaignSpec
    hash: str
    shape: tuple[int, ...]  # atlas shape (branch, gamma, h, c1, omega)
    chunks: tuple[int, ...]  # zarr chunk shape
    unit_shape: tuple[int, int, int, int]  # units along (branch, gamma, h, c1 block)

    @property
    def n_units(self) -> int:
        return math.prod(self.unit_shape)

    @property
    def n_points(self) -> int:
        return math.prod(self.shape)

    def unit(self, index: Iterable[int]) -> Unit:
        ib, ig, ih, ic = (int(i) for i in index)
        axes = self.spec.axes
        cpu = self.chunks[3]
        return Unit((ib, ig, ih, ic), int(axes["branch"][ib]), float(axes["gamma"][ig]), float(axes["h"][ih]),
                    ic * cpu, min((ic + 1) * cpu, self.shape[3]))

    def units(self) -> Iterator[Unit]:
        for index in np.ndindex(*self.unit_shape):
            yield self.unit(index)

    def points(self, unit: Unit) -> int:
        return (unit.c1_stop - unit.c1_start) * self.shape[4]

    def key(self, unit: Unit) -> str:
        """The deterministic dask task key of a unit (same spec, same unit and mirrors -> same key)."""
        return (f"sweep-unit-{self.hash[:16]}-{unit.name}" + "".join(f"+{m.name}" for m in unit.mirrors)
                + (f"-copy-{unit.copy_of.name}" if unit.copy_of is not None else ""))

    def mirror(self, unit: Unit) -> Unit | None:
        """The unit at -h with the same branch, gamma and c1 block, if the campaign may commit one as the other.

        The sign of h is not physics (PHYSICS.md section 3: psi -> i psi maps the lattice at h onto the one at
        -h, branch onto branch), and on the phase-locked path every atlas variable at -h, the verdict's and the
        audit's included, is bit for bit the one at +h (tests/test_symmetries.py): so a grid holding both h and
        -h computes each such pair once. None for h = 0, for an h whose -h is not on the grid, and on the
        general path (its Newton iterates at -h are its own: equal to round-off, not bit for bit)."""
        if self.spec.solver.method != "phase-locked" or unit.h == 0.0:
            return None
        hit = np.flatnonzero(self.spec.axes["h"] == -unit.h)
        if hit.size == 0:
            return None
        ib, ig, _, ic = unit.index
        return self.unit((ib, ig, int(hit[0]), ic))


@dataclass(frozen=True)
class PanelUnit:
    """A boundary-tracing unit: one (branch, gamma, h) panel of the atlas, all of its (omega, c1) plane.

    Its result is the panel's group ``boundary_panels/<name>`` in the store (:mod:`sweep.boundaries`).
    """

    index: tuple[int, int, int]
    branch: int
    gamma: float
    h: float

    @property
    def name(self) -> str:
        return "-".join(str(i) for i in self.index)

    @property
    def selection(self) -> dict[str, int]:
        """The panel in the atlas, as integer indices (for ``ds.isel``)."""
        ib, ig, ih = self.index
        return {"branch": ib, "gamma": ig, "h": ih}


def panel_units(plan: Plan) -> list[PanelUnit]:
    """Every panel of the plan, in plan order."""
    axes = plan.spec.axes
    return [PanelUnit((ib, ig, ih), int(axes["branch"][ib]), float(axes["gamma"][ig]), float(axes["h"][ih]))
            for ib, ig, ih in np.ndindex(*plan.unit_shape[:3])]


def traceable_panels(plan: Plan, states: np.ndarray) -> list[PanelUnit]:
    """The panels whose every unit is committed (done or failed): their boundaries can be traced."""
    states = np.asarray(states)
    committed = (states != PENDING).all(axis=-1)
    return [p for p in panel_units(plan) if committed[p.index]]


def panel_key(plan: Plan, panel: PanelUnit, options: str) -> str:
    """The deterministic dask task key of a panel's tracing (same spec, options and panel -> same key)."""
    return f"sweep-boundaries-{plan.hash[:12]}-{options[:8]}-{panel.name}"


def make_plan(spec: CampaignSpec) -> Plan:
    shape = spec.shape
    cpu = spec.run.c1_per_unit
    chunks = (1, 1, 1, cpu, shape[4])
    unit_shape = (shape[0], shape[1], shape[2], math.ceil(shape[3] / cpu))
    return Plan(spec, spec_hash(spec), shape, chunks, unit_shape)


def unit_states(plan: Plan, status: np.ndarray) -> np.ndarray:
    """Per-unit state (PENDING / DONE / FAILED) from the full ``status`` array (fill value 0 = not computed).

    A unit is committed only if every one of its points holds a status other than the fill value; a unit
    whose points are partly filled (a torn write) is pending. Returns an int8 array of ``plan.unit_shape``.
    """
    status = np.asarray(status)
    if status.shape != plan.shape:
        raise ValueError(f"status has shape {status.shape}, the plan needs {plan.shape}")
    nb, ng, nh, nblocks = plan.unit_shape
    cpu, nc = plan.chunks[3], plan.shape[3]
    pad = nblocks * cpu - nc
    s = status
    if pad:  # pad the last block with a committed value so that it reduces like the others
        s = np.concatenate([s, np.full(s.shape[:3] + (pad, s.shape[4]), st.OK, dtype=s.dtype)], axis=3)
    blocks = s.reshape(nb, ng, nh, nblocks, cpu * s.shape[4])
    committed = (blocks != st.NOT_COMPUTED).all(axis=-1)
    failed = (blocks == st.FAILED).any(axis=-1)
    out = np.full(plan.unit_shape, PENDING, dtype=np.int8)
    out[committed] = DONE
    out[committed & failed] = FAILED
    return out


def pending_units(plan: Plan, states: np.ndarray, *, retry_failed: bool = False) -> list[Unit]:
    """The units still to compute, in plan order: not committed, and failed ones if ``retry_failed``."""
    states = np.asarray(states)
    if states.shape != plan.unit_shape:
        raise ValueError(f"unit states have shape {states.shape}, the plan needs {plan.unit_shape}")
    todo = states == PENDING
    if retry_failed:
        todo |= states == FAILED
    return [plan.unit(index) for index in zip(*np.nonzero(todo))]


def with_mirrors(plan: Plan, pending: list[Unit], states: np.ndarray | None = None) -> list[Unit]:
    """The tasks for ``pending`` units: where a unit and its mirror (:meth:`Plan.mirror`) are both pending, the
    one at h > 0 carries the other in ``mirrors`` (computed once, committed to both regions) and the other is
    left out; a unit whose mirror is committed (``DONE`` in the unit ``states``: an atlas extended to -h, or a
    run killed between the two commits of a pair) carries it in ``copy_of`` (its task copies the mirror's
    arrays, the values it would compute, bit for bit); every other unit is its own task, computed (a mirror
    committed as failed is not copied). Plan order of the tasks."""
    waiting = {u.index for u in pending}
    tasks = []
    for unit in pending:
        partner = plan.mirror(unit)
        if partner is not None and partner.index in waiting:
            if unit.h > 0:
                tasks.append(dataclasses.replace(unit, mirrors=(partner,)))
        elif partner is not None and states is not None and states[partner.index] == DONE:
            tasks.append(dataclasses.replace(unit, copy_of=partner))
        else:
            tasks.append(unit)
    return tasks


@dataclass(frozen=True)
class ValidationUnit:
    """A validation unit: one sample point of the atlas run in the Klein–Gordon chain at one eps.

    ``index`` is (sample, eps index) in the ``validation`` group (:mod:`sweep.validation`); its result is that
    group's (sample, eps) region, committed by ``chain_verdict``.
    """

    index: tuple[int, int]
    branch: int
    gamma: float
    h: float
    c1: float
    omega: float
    eps: float

    @property
    def name(self) -> str:
        return f"s{self.index[0]}-e{self.index[1]}"


def validation_key(options_hash: str, unit: ValidationUnit) -> str:
    """The deterministic dask task key of a validation unit (same options and unit -> same key)."""
    return f"sweep-validation-{options_hash[:12]}-{unit.name}"
