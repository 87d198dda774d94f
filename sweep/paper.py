"""``sweep paper OUTDIR``: regenerate every figure of the paper from the built-in specs.

The heatmaps and the P(omega) lines are atlases: the built-in campaign specs shipped in ``sweep/specs/``
(``paper_*.toml``) run through the same campaign engine users run (``sweep.run``), into stores under
``OUTDIR/atlases/``, and every figure is drawn from ``sweep.open_atlas``. The states of Fig. 4 are
``workers.states.solve_point`` (what ``sweep point`` runs), drawn by ``sweep.plot_state.plot_state``;
the dynamics of Fig. 6 are ``sweep.simulate.simulate`` (what ``sweep simulate`` runs), drawn by
``sweep.plot_dynamics.plot_spacetime``. ``--quick`` runs the same specs at a lower resolution computed
from them (:func:`quick_variant`). An existing store of the same spec is continued, not recomputed.

Outputs (PNG and PDF of each figure, the specs as run, the simulation datasets, ``index.md`` and
``index.html`` showing every figure with its parameters)::

    OUTDIR/index.md, index.html
    OUTDIR/fig2_zero_spectrum.png|pdf ... fig6_dynamics.png|pdf, extra_branches.png|pdf, extra_chart.png|pdf
    OUTDIR/specs/<name>.toml            the exact specs run (re-run any with ``sweep run``)
    OUTDIR/atlases/<name>.zarr          the atlases (``sweep.open_atlas``)
    OUTDIR/simulations/<case>_<model>.zarr
"""

from __future__ import annotations

import json
import os
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sweep import plots
from sweep.errors import InputError, StoreError

__all__ = ["SPEC_NAMES", "CASES", "QUICK", "builtin_spec", "quick_variant", "to_toml", "paper", "FigureRecord"]

SPEC_NAMES = ("paper_fig3_conservative", "paper_fig3_driven", "paper_fig5_conservative", "paper_fig5_driven",
              "paper_chart_conservative")
# the paper's three cases (PHYSICS.md section 3: its h = +0.05 panel is branch +1, its h = -0.05 panel branch -1)
CASES = (
    {"label": "a", "gamma": 0.0, "h": 0.0, "branch": 1},
    {"label": "b", "gamma": 0.04, "h": 0.05, "branch": 1},
    {"label": "c", "gamma": 0.04, "h": -0.05, "branch": -1},
)
PAPER_C1 = 0.6
PAPER_OMEGA = 0.37
EPS = 0.02
# --quick: every {start, stop, num} axis keeps every QUICK["stride"]-th point, lattices have QUICK["cells"] cells
QUICK = {"stride": 5, "cells": 20}
SIM = {"full": {"T": 200.0, "samples": 401}, "quick": {"T": 60.0, "samples": 121}}


# --------------------------------------------------------------------------- specs
def builtin_spec(name: str) -> dict:
    """The built-in spec ``sweep/specs/<name>.toml`` as a dict."""
    if name not in SPEC_NAMES:
        raise InputError(f"`spec` must be one of {', '.join(SPEC_NAMES)} (got {name!r}).")
    text = resources.files("sweep").joinpath("specs", f"{name}.toml").read_text()
    return tomllib.loads(text)


def quick_variant(spec: dict) -> dict:
    """The same spec at lower resolution: num -> (num - 1) // stride + 1 on every {start, stop, num} axis
    (the built-in specs have num - 1 divisible by the stride, so the quick grid is every stride-th point of
    the full one), and at most ``QUICK["cells"]`` cells."""
    out = json.loads(json.dumps(spec))
    for value in out["grid"].values():
        if isinstance(value, dict) and "num" in value:
            value["num"] = max(2, (int(value["num"]) - 1) // QUICK["stride"] + 1)
    out["lattice"]["cells"] = min(int(out["lattice"]["cells"]), QUICK["cells"])
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(spec: dict, header: str = "") -> str:
    """A spec dict (tables of scalars, lists and inline tables) as TOML text."""
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    for table, body in spec.items():
        lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


# --------------------------------------------------------------------------- the records behind the index
@dataclass
class FigureRecord:
    key: str
    title: str
    caption: str
    files: list[str]
    params: dict = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)
    drawn: dict = field(default_factory=dict, repr=False)  # what was handed to matplotlib, for the tests


def _save(fig, outdir: Path, stem: str) -> list[str]:
    files = []
    for suffix in (".png", ".pdf"):
        plots.save_figure(fig, outdir / f"{stem}{suffix}")
        files.append(f"{stem}{suffix}")
    return files


def _say(msg: str, progress: bool) -> None:
    if progress:
        print(msg, flush=True)


# --------------------------------------------------------------------------- campaigns
def _client(workers: int | None, scheduler: str | None):
    """One client for every campaign and simulation: an existing scheduler, or one embedded LocalCluster."""
    from distributed import Client

    if scheduler is not None:
        from sweep.runner import _connect

        return _connect(scheduler), None
    from sweep.runner import make_local_cluster

    cluster = make_local_cluster(workers, dashboard_address=":0")
    return Client(cluster), cluster


def run_atlases(outdir: Path, *, quick: bool, client, progress: bool, timings: dict | None = None) -> dict[str, Path]:
    """Run every built-in spec (or its quick variant) through ``sweep.run``; returns name -> store path.

    ``timings`` (if given) receives the wall seconds of each campaign."""
    import sweep

    (outdir / "specs").mkdir(parents=True, exist_ok=True)
    (outdir / "atlases").mkdir(parents=True, exist_ok=True)
    stores = {}
    for name in SPEC_NAMES:
        spec = builtin_spec(name)
        tag = f"{name}-quick" if quick else name
        if quick:
            spec = quick_variant(spec)
        store = (outdir / "atlases" / f"{tag}.zarr").resolve()
        spec["run"]["store"] = os.fspath(store)
        header = (f"Run by `sweep paper{' --quick' if quick else ''}` from the built-in spec sweep/specs/{name}.toml"
                  + (f" (quick variant: every {QUICK['stride']}th point, at most {QUICK['cells']} cells)"
                     if quick else ""))
        spec_file = outdir / "specs" / f"{tag}.toml"
        spec_file.write_text(to_toml(spec, header))
        _say(f"[sweep paper] atlas {tag}", progress)
        t0 = time.perf_counter()
        try:
            stores[name] = Path(sweep.run(spec_file, client=client, progress=progress))
        except StoreError as exc:
            if "another spec" not in str(exc):
                raise
            raise StoreError(f"{_rel(store, outdir)} in {os.fspath(outdir)!r} was made from another version of the "
                             f"built-in spec {name}: delete it (or use another OUTDIR) to recompute it") from None
        if timings is not None:
            timings[f"atlas {tag}"] = time.perf_counter() - t0
    return stores


def _simulate_all(client, *, cells: int, sim: dict) -> dict[tuple[str, str], object]:
    from sweep.simulate import simulate

    futures = {}
    for case in CASES:
        for model in ("reduced", "kg"):
            kw = dict(model=model, omega=PAPER_OMEGA, c1=PAPER_C1, h=case["h"], gamma=case["gamma"],
                      branch=case["branch"], cells=cells, eps=EPS, T=sim["T"], samples=sim["samples"],
                      perturb="eigenmode", amplitude=1e-3, seed=0, progress=False)
            key = (case["label"], model)
            futures[key] = client.submit(simulate, pure=False, **kw) if client is not None else kw
    if client is None:
        return {k: simulate(**kw) for k, kw in futures.items()}
    return {k: f.result() for k, f in futures.items()}


# --------------------------------------------------------------------------- the figures
def _rel(path: Path, outdir: Path) -> str:
    try:
        return os.fspath(Path(path).resolve().relative_to(outdir.resolve()))
    except ValueError:
        return os.fspath(path)


def fig2(outdir: Path, *, cells: int) -> FigureRecord:
    cases = [dict(omega=0.0, c1=PAPER_C1, h=0.0, gamma=0.0), dict(omega=0.0, c1=PAPER_C1, h=0.05, gamma=0.04),
             dict(omega=PAPER_OMEGA, c1=PAPER_C1, h=0.05, gamma=0.04)]
    fig, drawn = plots.zero_spectrum_figure(cases, cells=cells, labels="abc")
    plots._footer(fig, None, None, "Dots: eigenvalues of the finite lattice's linearization at ψ = 0; bands: "
                  "eq:essential_spectrum; circles: eq:edge_eigs_zero, λ = −Γ ± sqrt(h² − ω²).")
    return FigureRecord("fig2", "Fig. 2: spectrum of the linearization about the zero state",
                        "(a) conservative, ω = 0; (b) Γ = 0.04, h = 0.05, ω = 0 (the paper's figure: bands on "
                        "Re λ = −Γ, a real edge pair, one unstable: the parametric instability below onset); "
                        "(c) the same at ω = 0.37, where the band edge ω − |C(k)| meets |h| and part of the "
                        "essential spectrum leaves the line Re λ = −Γ.",
                        _save(fig, outdir, "fig2_zero_spectrum"),
                        {"c1": PAPER_C1, "c2": 1.0, "cells": cells, "boundary": "paper"},
                        ["workers.lattice.linearization_dense at ψ = 0", "workers.closed_forms"],
                        {"cases": cases, "panels": drawn})


def fig3(outdir: Path, stores: dict, tol: float) -> FigureRecord:
    import sweep

    cons = sweep.open_atlas(stores["paper_fig3_conservative"])
    drv = sweep.open_atlas(stores["paper_fig3_driven"])
    panels = [(cons if c["gamma"] == 0 else drv, dict(branch=c["branch"], gamma=c["gamma"], h=c["h"], c1=PAPER_C1))
              for c in CASES]
    fig, drawn = plots.power_figure(panels, tol=tol, labels="abc")
    return FigureRecord("fig3", "Fig. 3: power P versus ω along c1 = 0.6",
                        "Blue stable, red unstable (tolerance on max Re λ below); dashed: the paper's "
                        "approximation eq:power_edge_approx; dash-dotted: the exact onset slope "
                        "(c1² + c2²)/(c2² − c1²) (PHYSICS.md §4), which the numerics follow and the paper's "
                        "c2²/(c2² − c1²) misses (inset). Ticks: finite-size instabilities (bottom: the atlas's "
                        "verdict, their growth rate falls toward zero on larger lattices), delocalized states (top).",
                        _save(fig, outdir, "fig3_power"),
                        {"c1": PAPER_C1, "c2": 1.0, "cells": int(cons.attrs.get("lattice_cells", 0)),
                         "stability tolerance": tol, "omega": _axis_text(cons.omega.values),
                         "panels": "; ".join(plots.panel_label(c["branch"], c["gamma"], c["h"]) for c in CASES)},
                        [_rel(stores["paper_fig3_conservative"], outdir), _rel(stores["paper_fig3_driven"], outdir)],
                        {"panels": drawn})


def fig4(outdir: Path, stores: dict) -> FigureRecord:
    from matplotlib.figure import Figure

    import sweep
    from sweep.plot_state import plot_state
    from workers.states import solve_point

    cons = sweep.open_atlas(stores["paper_fig3_conservative"])
    drv = sweep.open_atlas(stores["paper_fig3_driven"])
    lat = plots._lattice_attrs(cons)
    fig = Figure(figsize=(12.5, 10.0), layout="constrained")
    axes = fig.subplots(3, 3)
    checks = []
    states = []
    for row, case in zip(axes, CASES):
        state = solve_point(PAPER_OMEGA, PAPER_C1, case["h"], case["gamma"], case["branch"], cells=lat["cells"],
                            c2=lat["c2"], boundary=lat["boundary"])
        if state.psi is None:
            for ax in row:
                ax.text(0.5, 0.5, f"no state (status {state.status})", ha="center", transform=ax.transAxes)
            continue
        plot_state(state, axes=row)
        states.append(state)
        row[0].set_title(f"({case['label']}) " + plots.panel_label(case["branch"], case["gamma"], case["h"],
                                                                   c1=PAPER_C1, omega=PAPER_OMEGA), fontsize=9,
                         loc="left")
        ds = cons if case["gamma"] == 0 else drv
        sl = plots.select(ds, branch=case["branch"], gamma=case["gamma"], h=case["h"], c1=PAPER_C1)
        at = sl.sel(omega=PAPER_OMEGA, method="nearest")
        lead = state.spectrum.leading
        kind = "oscillatory (complex pair)" if abs(lead.imag) > plots.IMAG_TOL else "exponential (real)"
        checks.append(f"({case['label']}) leading λ = {lead.real:.4g} {lead.imag:+.4g}i, {kind}; atlas at "
                      f"ω = {float(at.omega):g}: max Re λ = {float(at.max_re_lambda):.4g}")
    plots._footer(fig, None, plots.SIGN_NOTE)
    return FigureRecord("fig4", "Fig. 4: three states at ω = 0.37, c1 = 0.6 and their spectra",
                        "Re ψ_n, Im ψ_n and the linearization spectrum (circled: the leading eigenvalue). "
                        + "; ".join(checks) + ".",
                        _save(fig, outdir, "fig4_states"),
                        {"omega": PAPER_OMEGA, "c1": PAPER_C1, **lat},
                        ["workers.states.solve_point (as sweep point)", "sweep.plot_state.plot_state"],
                        {"states": states, "axes": axes})


def _traced(stores: dict, cases) -> list | None:
    """The traced boundaries (``sweep boundaries``) of the Fig. 5 atlases, one per case (None: not traced)."""
    from sweep.store import open_boundaries

    tables = {name: open_boundaries(stores[name]) for name in ("paper_fig5_conservative", "paper_fig5_driven")}
    if all(t is None for t in tables.values()):
        return None
    # a panel of an atlas that was not traced keeps the grid contour
    return [tables["paper_fig5_conservative" if c["gamma"] == 0 else "paper_fig5_driven"] for c in cases]


def trace_fig5(stores: dict, client, progress: bool, timings: dict | None = None) -> None:
    """Trace the boundaries of the Fig. 5 atlases (``sweep boundaries``) on the same client."""
    from sweep.runner import run_boundaries

    for name in ("paper_fig5_conservative", "paper_fig5_driven"):
        _say(f"[sweep paper] boundaries of {name}", progress)
        t0 = time.perf_counter()
        run_boundaries(stores[name], client=client, say=(lambda m: _say(m, progress)))
        if timings is not None:
            timings[f"boundaries {name}"] = time.perf_counter() - t0


def fig5(outdir: Path, stores: dict, tol: float) -> FigureRecord:
    import sweep

    cons = sweep.open_atlas(stores["paper_fig5_conservative"])
    drv = sweep.open_atlas(stores["paper_fig5_driven"])
    panels = [(cons if c["gamma"] == 0 else drv, dict(branch=c["branch"], gamma=c["gamma"], h=c["h"])) for c in CASES]
    traced = _traced(stores, CASES)
    fig, drawn = plots.heatmap_figure(panels, tol=tol, labels="abc", boundaries=traced)
    cells = int(cons.attrs.get("lattice_cells", 0))
    verdict_cells = list(cons.attrs.get("verdict_cells", [cells]))
    fractions = []
    for c, d in zip(CASES, drawn):
        ok = np.isfinite(d.values)
        fs, un = int(d.hatched["finite_size"].sum()), int(d.hatched["unresolved"].sum())
        fractions.append(f"({c['label']}) {d.stable[ok].mean():.0%} of the states stable, {fs} finite-size and "
                         f"{un} unresolved instabilities" if ok.any() else "")
    return FigureRecord("fig5", "Fig. 5: max Re λ over (ω, c1)",
                        "Diverging colour scale centred at zero (blue stable, red unstable), symmetric-log beyond "
                        f"±{plots.SYMLOG_LINTHRESH:g}; black lines: the traced stability boundaries (solid "
                        "exponential, dash-dotted oscillatory; circles: type changes); dashed: the analytic "
                        "existence region 0 < ν_s < |c2 − c1|; grey: no state (light: below onset). Dots: a "
                        "finite-size instability (the verdict: its growth rate falls toward zero on the larger "
                        "lattices, PHYSICS.md §5); crosses: unresolved (the lattices tried do not settle it); "
                        "slashes: delocalized states; squares: a boundary meets the band edge. "
                        + "; ".join(fractions) + ".",
                        _save(fig, outdir, "fig5_heatmaps"),
                        {"omega": _axis_text(cons.omega.values), "c1": _axis_text(cons.c1.values),
                         "cells": cells, "verdict lattices (cells)": verdict_cells, "stability tolerance": tol,
                         "localization threshold": plots.LOCALIZATION_THRESHOLD},
                        [_rel(stores["paper_fig5_conservative"], outdir), _rel(stores["paper_fig5_driven"], outdir)],
                        {"panels": drawn})


def fig6(outdir: Path, sims: dict, sim: dict, cells: int) -> FigureRecord:
    from matplotlib.figure import Figure

    from sweep.plot_dynamics import plot_spacetime
    from sweep.simulate import save_dataset, summary

    (outdir / "simulations").mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(10.5, 11.0), layout="constrained")
    axes = fig.subplots(3, 2)
    notes = []
    meshes = {}
    for row, case in zip(axes, CASES):
        pair = [sims[(case["label"], m)] for m in ("reduced", "kg")]
        vmax = max(float(np.nanmax(ds.amplitude.values)) for ds in pair)
        for k, (ax, ds, model) in enumerate(zip(row, pair, ("reduced", "kg"))):
            letter = "abcdef"[2 * CASES.index(case) + k]
            name = "reduced SSH lattice" if model == "reduced" else f"Klein–Gordon chain, ε = {EPS:g}"
            meshes[(case["label"], model)] = plot_spacetime(ds, ax=ax, vmax=vmax,
                           title=f"({letter}) {name}\n" + plots.panel_label(case["branch"], case["gamma"], case["h"],
                                                                          c1=PAPER_C1, omega=PAPER_OMEGA))
            save_dataset(ds, outdir / "simulations" / f"case_{case['label']}_{model}.zarr")
            s = summary(ds)
            notes.append(f"({letter}) localization {s['localization_start']:.2f} → {s['localization_end']:.2f}")
    plots._footer(fig, None, plots.SIGN_NOTE, "Both models in reduced units |ψ_n| over slow time T = ε² t / 2 "
                  "(PHYSICS.md §6); one colour scale per row.")
    return FigureRecord("fig6", "Fig. 6: time evolution, reduced lattice and Klein–Gordon chain",
                        "The state of Fig. 4 plus 1e-3 along its leading eigenmode. " + "; ".join(notes) + ".",
                        _save(fig, outdir, "fig6_dynamics"),
                        {"omega": PAPER_OMEGA, "c1": PAPER_C1, "eps": EPS, "T": sim["T"], "cells": cells,
                         "perturbation": "eigenmode, amplitude 1e-3"},
                        ["sweep.simulate.simulate (as sweep simulate)", "sweep.plot_dynamics.plot_spacetime",
                         "simulations/*.zarr"],
                        {"meshes": meshes, "datasets": sims})


def extra_branches(outdir: Path, stores: dict, tol: float) -> FigureRecord:
    """Both branches side by side at the same (Gamma, h), for h = +0.05 (top) and h = -0.05 (bottom)."""
    from matplotlib.figure import Figure

    import sweep

    drv = sweep.open_atlas(stores["paper_fig5_driven"])
    sels = [dict(branch=s, gamma=0.04, h=h) for h in (0.05, -0.05) for s in (1, -1)]
    slices = [plots.select(drv, **sel) for sel in sels]
    half = max(float(np.nanmax(np.abs(sl.max_re_lambda.values))) for sl in slices)
    norm = plots.make_norm(half)
    fig = Figure(figsize=(10.5, 9.0), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True, sharey=True)
    drawn = [plots.plot_heatmap(drv, ax=ax, norm=norm, tol=tol, colorbar=False, legend=False, **sel)
             for ax, sel in zip(axes.ravel(), sels)]
    fig.colorbar(drawn[0].mesh, ax=list(axes.ravel()), label="max Re λ (symlog scale)", shrink=0.8)
    fig.legend(handles=plots.heatmap_legend_handles(), loc="outside upper center", ncol=4, fontsize=7,
               frameon=False)
    diff = max(float(np.nanmax(np.abs(drawn[i].values - drawn[i + 2].values))) for i in (0, 1))
    plots._footer(fig, None, plots.SIGN_NOTE, f"Rows: h = +0.05, h = −0.05; columns: branch s = +1, s = −1. "
                  f"max |Δ max Re λ| between h and −h on the same branch: {diff:.1e}.")
    return FigureRecord("extra_branches", "Not in the paper: both branches side by side at the same (Γ, h)",
                        "At Γ = 0.04 the two phase-locked branches s = ±1 coexist at the same h; the branch, not "
                        "the sign of h, decides stability. The rows (h = +0.05, h = −0.05) agree to "
                        f"{diff:.1e} (PHYSICS.md §3): the campaign computes each such pair once and commits the "
                        "row at −h as its mirror (docs/campaigns.md); that the two rows are the same bit for bit "
                        "when each is computed is tests/test_symmetries.py's check.",
                        _save(fig, outdir, "extra_branches"),
                        {"gamma": 0.04, "h": "±0.05", "branch": "±1", "stability tolerance": tol},
                        [_rel(stores["paper_fig5_driven"], outdir)],
                        {"panels": drawn, "selections": sels})


def extra_chart(outdir: Path, stores: dict, tol: float) -> FigureRecord:
    import sweep

    ds = sweep.open_atlas(stores["paper_chart_conservative"])
    fig, d = plots.chart_figure(ds, tol=tol)
    counts = {plots.CHART_CLASSES[k]: int((d.classes == k).sum()) for k in plots.CHART_CLASSES}
    return FigureRecord("extra_chart", "Not in the paper: the conservative stability chart over (ν, c1)",
                        "Conservative lattice (Γ = h = 0, ν = ω), to set beside Ma & Susanto's chart. Classes: "
                        + ", ".join(f"{k}: {v}" for k, v in counts.items()) + " points.",
                        _save(fig, outdir, "extra_chart"),
                        {"nu": _axis_text(ds.omega.values), "c1": _axis_text(ds.c1.values),
                         "cells": int(ds.attrs.get("lattice_cells", 0)), "stability tolerance": tol,
                         "imaginary-part tolerance": plots.IMAG_TOL},
                        [_rel(stores["paper_chart_conservative"], outdir)],
                        {"chart": d})


def _axis_text(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v[0]:g} … {v[-1]:g} ({v.size} points)" if v.size > 1 else f"{v[0]:g}"


# --------------------------------------------------------------------------- the index
def write_index(outdir: Path, records: list[FigureRecord], meta: dict) -> tuple[Path, Path]:
    md = ["# The paper's figures, regenerated", "",
          f"Made by `{meta['command']}` in {meta['seconds']:.0f} s ({meta['when']}, sweep {meta['version']}).",
          "", plots.SIGN_NOTE, "",
          "Wall time by step: " + ", ".join(f"{k} {v:.1f} s" for k, v in meta.get("timings", {}).items())
          + f" (on {meta.get('cpu_count')} cores).", ""]
    html = ["<!doctype html><html><head><meta charset='utf-8'><title>sweep paper</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}img{max-width:100%}"
            "td,th{padding:2px 8px;text-align:left}</style></head><body>",
            "<h1>The paper's figures, regenerated</h1>",
            f"<p>Made by <code>{meta['command']}</code> in {meta['seconds']:.0f} s ({meta['when']}, "
            f"sweep {meta['version']}).</p><p>{plots.SIGN_NOTE}</p>"]
    for r in records:
        png = next(f for f in r.files if f.endswith(".png"))
        pdf = next((f for f in r.files if f.endswith(".pdf")), None)
        md += [f"## {r.title}", "", f"![{r.key}]({png})", "", r.caption, "", "| parameter | value |", "| --- | --- |"]
        md += [f"| {k} | {v} |" for k, v in r.params.items()]
        md += ["", "From: " + ", ".join(f"`{s}`" for s in r.sources) + (f". PDF: [{pdf}]({pdf})" if pdf else ""), ""]
        html += [f"<h2>{r.title}</h2>", f"<img src='{png}' alt='{r.key}'>", f"<p>{r.caption}</p>", "<table>"]
        html += [f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in r.params.items()]
        html += ["</table>", "<p>From: " + ", ".join(f"<code>{s}</code>" for s in r.sources)
                 + (f". PDF: <a href='{pdf}'>{pdf}</a>" if pdf else "") + "</p>"]
    html.append("</body></html>")
    (outdir / "index.md").write_text("\n".join(md) + "\n")
    (outdir / "index.html").write_text("\n".join(html) + "\n")
    return outdir / "index.md", outdir / "index.html"


# --------------------------------------------------------------------------- the command
def paper(outdir, *, quick: bool = False, workers: int | None = None, scheduler: str | None = None,
          progress: bool = True, tol: float = plots.STABILITY_TOL) -> list[FigureRecord]:
    """Regenerate every figure into ``outdir``; returns the records written to the index."""
    from workers import __version__

    if workers is not None and scheduler is not None:
        raise InputError("give either `--workers` (embedded cluster) or `--scheduler` (existing cluster), not both")
    if workers is not None and workers < 1:
        raise InputError(f"`--workers` must be at least 1 (got {workers}).")
    t0 = time.perf_counter()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    sim = SIM["quick" if quick else "full"]
    cells = QUICK["cells"] if quick else int(builtin_spec("paper_fig3_conservative")["lattice"]["cells"])
    timings: dict[str, float] = {}
    client, cluster = _client(workers, scheduler)
    timings["cluster start"] = time.perf_counter() - t0
    try:
        stores = run_atlases(outdir, quick=quick, client=client, progress=progress, timings=timings)
        trace_fig5(stores, client, progress, timings)
        _say("[sweep paper] simulations (reduced and Klein–Gordon, three cases)", progress)
        t1 = time.perf_counter()
        sims = _simulate_all(client, cells=cells, sim=sim)
        timings["simulations"] = time.perf_counter() - t1
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    _say("[sweep paper] figures", progress)
    records = []
    for key, make in (("fig2", lambda: fig2(outdir, cells=cells)), ("fig3", lambda: fig3(outdir, stores, tol)),
                      ("fig4", lambda: fig4(outdir, stores)), ("fig5", lambda: fig5(outdir, stores, tol)),
                      ("fig6", lambda: fig6(outdir, sims, sim, cells)),
                      ("extra_branches", lambda: extra_branches(outdir, stores, tol)),
                      ("extra_chart", lambda: extra_chart(outdir, stores, tol))):
        t1 = time.perf_counter()
        records.append(make())
        timings[f"figure {key}"] = time.perf_counter() - t1
    seconds = time.perf_counter() - t0
    meta = {"command": "sweep paper OUTDIR" + (" --quick" if quick else ""), "seconds": seconds,
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "version": __version__,
            "timings": timings, "cpu_count": os.cpu_count()}
    index_md, _ = write_index(outdir, records, meta)
    _say(f"[sweep paper] {len(records)} figures in {seconds:.0f} s; index: {os.fspath(index_md)}", progress)
    return records
