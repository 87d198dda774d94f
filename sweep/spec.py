"""The campaign spec: a frozen, validated description of one atlas (TOML or JSON).

    [lattice]  cells, c2, boundary
    [grid]     omega, c1, h, gamma: a strictly increasing list or {start, stop, num}; branch: 1, -1, "both" or a list
    [solver]   method, tol, max_iter, spectrum, audit_fraction
    [verdict]  factors, converged_rtol, finite_size_ratio, unstable_ratio (workers.verdict.Criterion)
    [run]      store, c1_per_unit, retries, max_points, window

Everything is checked at the boundary: :func:`load_spec` / :func:`parse_spec` raise
:class:`sweep.errors.SpecError` with one line naming the field, the value and what is allowed.
:func:`spec_hash` identifies the atlas a spec describes: it covers the lattice, the grid, the solver, the
verdict criterion and the chunking, not the run-only settings (``store``, ``retries``, ``max_points``,
``window``), so that a moved store or a resume with more retries is still the same atlas.

A relative ``run.store`` is relative to the current working directory of the process that runs the spec.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, WithJsonSchema, field_validator, model_validator

from sweep.errors import SpecError

__all__ = ["Axis", "LatticeSpec", "GridSpec", "SolverSpec", "RunSpec", "CampaignSpec", "SizeEstimate",
           "VerdictSpec", "load_spec", "parse_spec", "canonical_json", "spec_hash", "estimate_size", "check_size",
           "ATLAS_FIELDS", "BYTES_PER_POINT", "DEFAULT_C1_PER_UNIT", "loads_spec_text", "nesting_depth",
           "MAX_SPEC_DEPTH", "DEFAULT_SPECTRUM", "FORMER_DEFAULT_SPECTRUM"]

# bytes per grid point on disk, uncompressed: 11 float64 variables, newton_iterations and cells_large int32,
# status and verdict int8 (a literal, so that parsing a spec does not import the numerics; tests/test_spec.py
# checks it against VARIABLES)
BYTES_PER_POINT = 11 * 8 + 2 * 4 + 2 * 1
DEFAULT_MAX_POINTS = 100_000_000
# c1 values per unit when `run.c1_per_unit` is left out; a shorter c1 axis is one unit along c1 (see CampaignSpec)
DEFAULT_C1_PER_UNIT = 8
# the parts of a spec that determine the atlas (and its hash)
ATLAS_FIELDS = {"lattice": None, "grid": None, "solver": None, "verdict": None, "run": {"c1_per_unit"}}

_FROZEN = ConfigDict(extra="forbid", frozen=True, strict=True)

# `[solver] spectrum` when a spec does not name it (SolverSpec), and the one before: atlases made by a spec that
# named no spectrum before the default changed hold "dense" (docs/spectra.md, "The default")
DEFAULT_SPECTRUM, FORMER_DEFAULT_SPECTRUM = "tridiagonal-warm", "dense"
# above this many values a range is not checked for float resolution here (the size check refuses it first)
MAX_AXIS_NUM = 2**40
# the deepest nesting a spec needs is 3 (a table, an axis table, its keys); a body nested deeper is refused
MAX_SPEC_DEPTH = 8


def _short(v: Any) -> str:
    """``repr(v)``, shortened (a 5,000-digit integer is named by its digit count, not printed)."""
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10**20:
        return f"an integer of {len(str(abs(v)))} digits"
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _to_float(v: int | float, what: str) -> float:
    try:
        value = float(v)
    except OverflowError:
        raise ValueError(f"{what} must be a finite number (got {_short(v)}, beyond the float range)") from None
    if not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number (got {value})")
    return value


class Axis(BaseModel):
    """A grid axis: an explicit strictly increasing list, or ``{start, stop, num}`` (linspace, stop included)."""

    model_config = _FROZEN
    values: tuple[float, ...] | None = None
    start: float | None = None
    stop: float | None = None
    num: int | None = None

    @model_validator(mode="after")
    def _check(self) -> Axis:
        if self.values is not None:
            if not self.values:
                raise ValueError("must not be empty")
            for v in self.values:
                if not math.isfinite(v):
                    raise ValueError(f"must hold finite numbers (got {v})")
            if any(b <= a for a, b in zip(self.values, self.values[1:])):
                raise ValueError("must be strictly increasing")
        else:
            for k in ("start", "stop"):
                if not math.isfinite(getattr(self, k)):
                    raise ValueError(f"`{k}` must be finite (got {getattr(self, k)})")
            if self.num < 1:
                raise ValueError(f"`num` must be at least 1 (got {self.num})")
            if self.num > 1 and not self.stop > self.start:
                raise ValueError(f"needs stop > start when num > 1 (got start={self.start}, stop={self.stop})")
            if self.num == 1 and self.stop != self.start:
                raise ValueError("with num = 1, start and stop must be equal")
            if self.num > 1 and not math.isfinite(self.stop - self.start):
                # linspace would step by inf and make NaN and inf coordinates
                raise ValueError(f"the range from {self.start} to {self.stop} is wider than a float can hold "
                                 f"(stop - start overflows); use a narrower range")
            if self.num > 1 and self.num <= MAX_AXIS_NUM and not np.all(np.diff(self._linspace_ends()) > 0):
                raise ValueError(f"`num`: {self.num} values between {self.start} and {self.stop} are closer than "
                                 f"float resolution (they would not be strictly increasing)")
        return self

    def _linspace_ends(self) -> np.ndarray:
        """The first and last three values of the range (enough to see steps below float resolution)."""
        step = (self.stop - self.start) / (self.num - 1)
        idx = np.unique(np.r_[0:min(3, self.num), max(self.num - 3, 0):self.num])
        vals = self.start + idx * step
        vals[idx == self.num - 1] = self.stop
        return vals

    @classmethod
    def parse(cls, raw: Any) -> Axis:
        if isinstance(raw, Axis):
            return raw
        if isinstance(raw, bool):
            raise ValueError(f"must be a list of numbers or {{start, stop, num}} (got {raw!r})")
        if isinstance(raw, int | float):
            raw = [raw]
        if isinstance(raw, list | tuple):
            for v in raw:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ValueError(f"must be a list of numbers (got element {_short(v)})")
            return cls(values=tuple(_to_float(v, "an element") for v in raw))
        if isinstance(raw, dict):
            keys = set(raw)
            if keys != {"start", "stop", "num"}:
                extra, missing = sorted(keys - {"start", "stop", "num"}), sorted({"start", "stop", "num"} - keys)
                what = f"unknown keys {extra}" if extra else f"missing keys {missing}"
                raise ValueError(f"a range needs exactly start, stop, num ({what})")
            for k in ("start", "stop"):
                if isinstance(raw[k], bool) or not isinstance(raw[k], int | float):
                    raise ValueError(f"`{k}` must be a number (got {_short(raw[k])})")
            if isinstance(raw["num"], bool) or not isinstance(raw["num"], int):
                raise ValueError(f"`num` must be an integer (got {_short(raw['num'])})")
            return cls(start=_to_float(raw["start"], "`start`"), stop=_to_float(raw["stop"], "`stop`"),
                       num=int(raw["num"]))
        raise ValueError(f"must be a list of numbers or {{start, stop, num}} (got {raw!r})")

    @property
    def array(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, dtype=float)
        return np.linspace(self.start, self.stop, self.num)

    def __len__(self) -> int:
        return self.size

    @property
    def size(self) -> int:
        """The number of values (a Python int: a size check never overflows an index)."""
        return len(self.values) if self.values is not None else int(self.num)

    @property
    def minimum(self) -> float:
        """The smallest value, without building the array (a range of any ``num`` costs nothing to check)."""
        return min(self.values) if self.values is not None else self.start

    def to_json(self) -> list[float] | dict[str, Any]:
        if self.values is not None:
            return list(self.values)
        return {"start": self.start, "stop": self.stop, "num": self.num}


def _axis_schema(title: str, minimum: dict[str, float] | None = None) -> dict[str, Any]:
    """The JSON schema of what a grid axis accepts (not of the :class:`Axis` model): a number, a non-empty list
    of numbers (strictly increasing: checked, not expressible here) or exactly ``{start, stop, num}``."""
    number = {"type": "number", **(minimum or {})}
    return {"title": title, "anyOf": [
        number,
        {"type": "array", "items": number, "minItems": 1, "uniqueItems": True},
        {"type": "object", "additionalProperties": False, "required": ["start", "stop", "num"],
         "properties": {"start": number, "stop": number, "num": {"type": "integer", "minimum": 1}}},
    ]}


def _axis_field(title: str, minimum: dict[str, float] | None = None) -> Any:
    return Annotated[Axis, WithJsonSchema(_axis_schema(title, minimum))]


_BRANCH_SCHEMA = {"title": "Branch", "default": [1, -1], "anyOf": [
    {"type": "integer", "enum": [1, -1]},
    {"type": "string", "enum": ["both"]},
    {"type": "array", "items": {"type": "integer", "enum": [1, -1]}, "minItems": 1, "maxItems": 2,
     "uniqueItems": True},
]}


def _axis(info_name: str, raw: Any) -> Axis:
    try:
        return Axis.parse(raw)
    except ValidationError as exc:  # from the model validator: re-raise its own message
        raise ValueError(exc.errors()[0]["msg"].removeprefix("Value error, ")) from None


class LatticeSpec(BaseModel):
    model_config = _FROZEN
    cells: int = Field(50, ge=2, le=100_000)
    c2: float = Field(1.0, gt=0, allow_inf_nan=False)
    boundary: Literal["paper", "open"] = "paper"


class GridSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    omega: _axis_field("Omega")
    c1: _axis_field("C1", {"exclusiveMinimum": 0})
    h: _axis_field("H")
    gamma: _axis_field("Gamma", {"minimum": 0})
    branch: Annotated[tuple[int, ...], WithJsonSchema(_BRANCH_SCHEMA)] = (1, -1)

    @field_validator("omega", "c1", "h", "gamma", mode="before")
    @classmethod
    def _parse_axis(cls, raw: Any, info) -> Axis:
        return _axis(info.field_name, raw)

    @field_validator("c1")
    @classmethod
    def _c1_positive(cls, axis: Axis) -> Axis:
        if axis.minimum <= 0:
            raise ValueError(f"all values must be > 0 (got {axis.minimum:g})")
        return axis

    @field_validator("gamma")
    @classmethod
    def _gamma_nonnegative(cls, axis: Axis) -> Axis:
        if axis.minimum < 0:
            raise ValueError(f"all values must be >= 0 (got {axis.minimum:g})")
        return axis

    @field_validator("branch", mode="before")
    @classmethod
    def _branch(cls, raw: Any) -> tuple[int, ...]:
        if raw == "both":
            return (1, -1)
        if isinstance(raw, int) and not isinstance(raw, bool):
            raw = [raw]
        if not isinstance(raw, list | tuple) or not raw:
            raise ValueError(f"must be 1, -1, \"both\" or a non-empty list of them (got {raw!r})")
        for v in raw:
            if isinstance(v, bool) or v not in (1, -1):
                raise ValueError(f"must be 1, -1, \"both\" or a list of them (got element {v!r})")
        if len(set(raw)) != len(raw):
            raise ValueError(f"must not repeat a branch (got {list(raw)})")
        return tuple(int(v) for v in raw)


class SolverSpec(BaseModel):
    model_config = _FROZEN
    method: Literal["phase-locked", "general"] = "phase-locked"
    tol: float = Field(1e-10, gt=0, lt=1, allow_inf_nan=False)
    max_iter: int = Field(30, ge=1, le=10_000)
    # phase-locked eigenvalues: "tridiagonal-warm" (the default: workers.spectrum_tridiagonal, O(M^2), max Re
    # lambda certified to 1e-10 against B A, dense where it cannot certify, its hopeless points warm-started from
    # the line's previous spectra), "tridiagonal" (the same without the warm start), "dense" (LAPACK, the
    # reference, and the former default) or "structured" (workers.spectrum_structured); in the hash: the methods
    # agree only to round-off. docs/spectra.md
    spectrum: Literal["dense", "tridiagonal", "tridiagonal-warm", "structured"] = DEFAULT_SPECTRUM
    # a fraction of the points recomputed with the dense spectrum; the difference is the spectrum_audit variable
    audit_fraction: float = Field(0.0, ge=0, le=1, allow_inf_nan=False)


class VerdictSpec(BaseModel):
    """How a point unstable on the reference lattice is judged (``workers.verdict.Criterion``, docs/verdict.md).

    ``factors``: the larger lattices as multiples of ``[lattice] cells`` (increasing integers >= 2; an empty
    list computes no larger lattice, so every instability is ``unresolved``).
    """

    model_config = _FROZEN
    factors: tuple[int, ...] = (2, 4)
    converged_rtol: float = Field(1e-3, gt=0, lt=0.5, allow_inf_nan=False)
    finite_size_ratio: float = Field(0.75, gt=0, lt=1, allow_inf_nan=False)
    unstable_ratio: float = Field(0.9, gt=0, le=1, allow_inf_nan=False)

    @field_validator("factors", mode="before")
    @classmethod
    def _factors(cls, raw: Any) -> tuple[int, ...]:
        if not isinstance(raw, list | tuple):
            raise ValueError(f"must be a list of integers >= 2 (got {raw!r})")
        for v in raw:
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise ValueError(f"must be a list of integers >= 2 (got element {v!r})")
        if any(b <= a for a, b in zip(raw, raw[1:])):
            raise ValueError(f"must be strictly increasing (got {list(raw)})")
        if len(raw) > 4:
            raise ValueError(f"allows at most 4 larger lattices (got {len(raw)})")
        return tuple(int(v) for v in raw)

    @model_validator(mode="after")
    def _ratios(self) -> VerdictSpec:
        if not self.unstable_ratio > self.finite_size_ratio:
            raise ValueError(f"`unstable_ratio` must be above `finite_size_ratio` = {self.finite_size_ratio:g} "
                             f"(got {self.unstable_ratio:g})")
        return self

    def criterion(self):
        from workers.verdict import Criterion

        return Criterion(factors=self.factors, finite_size_ratio=self.finite_size_ratio,
                         unstable_ratio=self.unstable_ratio, converged_rtol=self.converged_rtol)


class RunSpec(BaseModel):
    model_config = _FROZEN
    store: str = Field("atlas.zarr", min_length=1)
    # left out: DEFAULT_C1_PER_UNIT, or the length of the c1 axis if that is shorter (filled in by CampaignSpec)
    c1_per_unit: int = Field(DEFAULT_C1_PER_UNIT, ge=1, description=(
        f"c1 values per work unit (one zarr chunk); default {DEFAULT_C1_PER_UNIT}, or the whole c1 axis "
        f"when it has fewer values"))
    retries: int = Field(2, ge=0, le=100)  # re-runs of a unit that raised (worker deaths: allowed-failures)
    max_points: int = Field(DEFAULT_MAX_POINTS, ge=1)  # refuse larger grids (the estimate is in the message)
    window: int | None = Field(None, ge=1)  # units in flight at once; default 2 x the cluster's threads + 2


class CampaignSpec(BaseModel):
    """One campaign: the lattice, the grid, the solver and how to run it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    lattice: LatticeSpec = LatticeSpec()
    grid: GridSpec
    solver: SolverSpec = SolverSpec()
    verdict: VerdictSpec = VerdictSpec()
    run: RunSpec = RunSpec()

    @model_validator(mode="before")
    @classmethod
    def _default_chunking(cls, data: Any) -> Any:
        """Fill in a left-out ``run.c1_per_unit`` as ``min(DEFAULT_C1_PER_UNIT, len(c1))``, so the default fits
        every valid grid. An axis of 8 or more c1 values gets 8, as before: the hash of such a spec is unchanged
        (the resolved value is what the canonical JSON holds). A malformed grid is left to the field validators."""
        if not isinstance(data, dict):
            return data
        run, grid = data.get("run", {}), data.get("grid")
        if isinstance(run, RunSpec):
            if "c1_per_unit" in run.model_fields_set:
                return data
        elif not isinstance(run, dict) or "c1_per_unit" in run:
            return data
        try:
            n_c1 = grid.c1.size if isinstance(grid, GridSpec) else Axis.parse(grid["c1"]).size
        except (ValueError, TypeError, KeyError, ValidationError):
            return data
        if n_c1 >= DEFAULT_C1_PER_UNIT:
            return data
        run = run.model_copy(update={"c1_per_unit": n_c1}) if isinstance(run, RunSpec) else {**run,
                                                                                               "c1_per_unit": n_c1}
        return {**data, "run": run}

    @model_validator(mode="after")
    def _chunking(self, info) -> CampaignSpec:
        limit = min(self.run.max_points, (info.context or {}).get("max_points") or self.run.max_points)
        if estimate_size(self).points > limit:
            return self  # too large: the size check (check_size, or the service's 413) says so, not the chunking
        if self.verdict.factors and self.lattice.cells * self.verdict.factors[-1] > 100_000:
            raise ValueError(f"`verdict.factors`: the largest lattice, {self.verdict.factors[-1]} x "
                             f"{self.lattice.cells} cells, is over the 100000 cells allowed")
        n_c1 = self.grid.c1.size
        if self.run.c1_per_unit > n_c1:
            raise ValueError(f"`run.c1_per_unit`: a unit of {self.run.c1_per_unit} c1 values cannot chunk a c1 axis "
                             f"of {n_c1} values (allowed: 1 to {n_c1})")
        chunk_bytes = self.run.c1_per_unit * self.grid.omega.size * 8
        if chunk_bytes > 2**31 - 1:
            raise ValueError(f"`run.c1_per_unit`: a chunk of {self.run.c1_per_unit} x {self.grid.omega.size} "
                             f"float64 is {chunk_bytes} bytes, over the 2 GiB a zarr chunk can hold")
        return self

    # ---- derived
    @property
    def axes(self) -> dict[str, np.ndarray]:
        """Coordinates in atlas dimension order: branch, gamma, h, c1, omega."""
        g = self.grid
        return {"branch": np.asarray(g.branch, dtype=np.int8), "gamma": g.gamma.array, "h": g.h.array,
                "c1": g.c1.array, "omega": g.omega.array}

    @property
    def shape(self) -> tuple[int, ...]:
        """Sizes in atlas dimension order, from the axis lengths (no array is built: a size check comes first)."""
        g = self.grid
        return len(g.branch), g.gamma.size, g.h.size, g.c1.size, g.omega.size

    def to_json_dict(self) -> dict[str, Any]:
        d = self.model_dump(mode="json")
        for name in ("omega", "c1", "h", "gamma"):
            d["grid"][name] = getattr(self.grid, name).to_json()
        d["grid"]["branch"] = list(self.grid.branch)
        return d

    def with_store(self, store: str) -> CampaignSpec:
        return self.model_copy(update={"run": self.run.model_copy(update={"store": str(store)})})

    def with_run(self, **update: Any) -> CampaignSpec:
        d = self.to_json_dict()
        d["run"].update({k: v for k, v in update.items() if v is not None})
        return parse_spec(d)


# ---------------------------------------------------------------- parsing and errors
def _field(loc: tuple) -> str:
    parts = [str(p) for p in loc if not (isinstance(p, str) and p.startswith("function-"))]
    # list indices become [i]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out


def _known_keys(loc: tuple) -> list[str]:
    model: Any = CampaignSpec
    for part in loc:
        field = model.model_fields.get(part) if isinstance(part, str) else None
        if field is None or not isinstance(field.annotation, type) or not issubclass(field.annotation, BaseModel):
            return []
        model = field.annotation
    return list(model.model_fields)


def _allowed(err: dict) -> str:
    t, ctx, msg = err["type"], err.get("ctx") or {}, err["msg"]
    if t == "extra_forbidden":
        return f"is not a known key (allowed: {', '.join(_known_keys(err['loc'][:-1]))})"
    if t == "missing":
        return "is required"
    if t in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[t]
        bound = next(iter(ctx.values()))
        return f"must be {op} {bound}"
    if t == "literal_error":
        return f"must be one of {ctx.get('expected')}"
    if t.startswith("int_") or t == "int_type":
        return "must be an integer"
    if t == "finite_number":
        return "must be a finite number"
    if t.startswith("float"):
        return "must be a number"
    if t.startswith("string") or t == "str_type":
        return "must be a string"
    if t in ("model_type", "model_attributes_type", "dict_type"):
        return "must be a table"
    if t == "value_error":
        return msg.removeprefix("Value error, ")
    return msg[0].lower() + msg[1:]


def _format_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    field = _field(err["loc"])
    what = _allowed(err)
    shown = err.get("input")
    got = ""
    if err["type"] not in ("missing", "extra_forbidden") and not isinstance(shown, dict) and "(got" not in what:
        got = f" (got {_short(shown)})"
    more = f"; and {len(exc.errors()) - 1} more problem(s)" if len(exc.errors()) > 1 else ""
    if not field:
        return f"spec: {what}{got}{more}"
    if what.startswith("`") and "`" in what[1:]:  # a sub-field named by the validator, e.g. `num`
        sub, rest = what[1:].split("`", 1)
        return f"spec: `{field}.{sub}`{rest}{got}{more}"
    return f"spec: `{field}` {what}{got}{more}"


def parse_spec(data: Any, *, max_points: int | None = None) -> CampaignSpec:
    """A validated spec from a dict (as read from TOML/JSON) or a spec model.

    ``max_points``: a limit of the caller's (the service's) below ``run.max_points``: a grid over it is
    left to the caller's size check rather than blamed on its chunking."""
    if isinstance(data, CampaignSpec):
        return data
    if not isinstance(data, dict):
        raise SpecError(f"spec: must be a table of [lattice], [grid], [solver], [verdict], [run] "
                        f"(got {type(data).__name__})")
    try:
        return CampaignSpec.model_validate(data, context={"max_points": max_points})
    except ValidationError as exc:
        raise SpecError(_format_error(exc)) from None


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a TOML (``.toml``) or JSON spec file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"spec: cannot read {str(path)!r}: {exc.strerror}") from None
    return parse_spec(loads_spec_text(text, "json" if path.suffix.lower() == ".json" else "toml", path.name))


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(f"the key {_short(key)} appears twice in one table")
        out[key] = value
    return out


def nesting_depth(data: Any) -> int:
    """How deep tables and lists nest in ``data`` (a scalar: 0), without recursion."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list | tuple):
            deepest = max(deepest, depth)
            if depth <= MAX_SPEC_DEPTH:  # deeper is refused anyway: stop walking
                stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


def loads_spec_text(text: str, kind: str, name: str = "the spec") -> Any:
    """Parse the text of a spec (``kind``: ``"json"`` or ``"toml"``) into plain data, one way for every reader.

    JSON is read as strictly as TOML: a key repeated in one object is refused (TOML refuses it by its
    grammar); ``NaN``/``Infinity`` (like TOML's ``nan``/``inf``) pass here and are refused by the field that
    holds them (finite values only, see :class:`Axis`); integers of more digits than Python converts, and bodies
    nested deeper than a spec can be (:data:`MAX_SPEC_DEPTH`), are refused with one line, never a traceback.
    Raises :class:`sweep.errors.SpecError`.
    """
    label = "JSON" if kind == "json" else "TOML"
    try:
        if kind == "json":
            data = json.loads(text, object_pairs_hook=_no_duplicates)
        else:
            data = tomllib.loads(text)
    except RecursionError:
        raise SpecError(f"spec: {name} is not a valid spec: it nests tables or lists deeper than "
                        f"{MAX_SPEC_DEPTH} levels") from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, ValueError) as exc:
        # ValueError: a repeated key, or an integer over Python's digit limit for conversion
        raise SpecError(f"spec: {name} is not valid {label}: {str(exc).splitlines()[0][:300]}") from None
    depth = nesting_depth(data)
    if depth > MAX_SPEC_DEPTH:
        raise SpecError(f"spec: {name} is not a valid spec: it nests tables or lists deeper than {MAX_SPEC_DEPTH} "
                        f"levels")
    return data


def canonical_json(spec: CampaignSpec, *, atlas_only: bool = False) -> str:
    """Sorted-key, compact JSON of the spec (``atlas_only``: only the fields that determine the atlas)."""
    d = spec.to_json_dict()
    if atlas_only:
        d = {k: (d[k] if keep is None else {f: d[k][f] for f in sorted(keep)}) for k, keep in ATLAS_FIELDS.items()}
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)


def spec_hash(spec: CampaignSpec) -> str:
    """SHA-256 (hex) of the canonical JSON of the atlas-determining fields."""
    return hashlib.sha256(canonical_json(spec, atlas_only=True).encode()).hexdigest()


def spec_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Fields where two JSON spec dicts differ, as ``field: a -> b``."""
    out = []
    for k in sorted(set(a) | set(b)):
        name = f"{prefix}.{k}" if prefix else k
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += spec_diff(va, vb, name)
        elif va != vb:
            out.append(f"{name}: {json.dumps(va)} -> {json.dumps(vb)}")
    return out


# ---------------------------------------------------------------- size
class SizeEstimate(BaseModel):
    points: int
    units: int
    bytes: int  # on disk, uncompressed upper bound

    def __str__(self) -> str:
        return f"{self.points:,} points in {self.units:,} units, at most {_human(self.bytes)} on disk"


def _human(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"


def estimate_size(spec: CampaignSpec) -> SizeEstimate:
    nb, ng, nh, nc, no = spec.shape
    points = nb * ng * nh * nc * no
    units = nb * ng * nh * math.ceil(nc / spec.run.c1_per_unit)
    coords = 8 * (nb + ng + nh + nc + no)
    return SizeEstimate(points=points, units=units, bytes=points * BYTES_PER_POINT + coords)


def check_size(spec: CampaignSpec) -> SizeEstimate:
    """The estimate, or a SpecError if the grid is over ``run.max_points``."""
    est = estimate_size(spec)
    if est.points > spec.run.max_points:
        raise SpecError(f"spec: the grid is too large: {est}; `run.max_points` allows {spec.run.max_points:,} "
                        f"(raise it in [run] or use a coarser grid)")
    return est
