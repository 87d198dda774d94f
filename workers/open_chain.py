"""The open chain (2N sites): reaching its left-edge soliton, not a right-edge or two-edge state.

The open chain has a topological edge mode at each end; they hybridize with the splitting delta of
:func:`workers.closed_forms.open_edge_splitting` (about (c2^2 - c1^2)/c2 (c1/c2)^N). For nu of the order of
delta the states are two-edge combinations and a continuation from the onset follows whichever one
round-off picks (PHYSICS.md section 7); a left-edge state exists only for nu >= 2 delta, and its share of
power on the right edge, (1 - sqrt(1 - 4 delta^2/nu^2))/2 (:func:`workers.closed_forms.open_edge_right_share`),
falls below 1 % only for nu >= 10 delta. So points with nu <= ``HYBRIDIZATION_FACTOR`` * delta get the status
``edge_modes_hybridized``; above that, :func:`follow_left_edge` reaches the left-edge state from the
paper-boundary state (2N - 1 sites, one edge) padded with a zero at the extra site b_N, whose residual on the
open chain is c1 |a_N| ~ (c1/c2)^N, and continues it along the line on the open chain itself (inside the
band, where the state spreads over the whole chain, the padded paper state is no longer close to it). Where
that continuation stops, it restarts from the padded paper state at the next target it can reach.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from workers.continuation import Continuation, ContinuationReport, Hit, Problem, Settings
from workers.newton import NewtonResult, banded_solver, newton

__all__ = ["HYBRIDIZATION_FACTOR", "pad_paper_state", "follow_left_edge"]

HYBRIDIZATION_FACTOR = 10.0  # nu <= this * delta: the left-edge state is not separated from the right edge


def pad_paper_state(x: np.ndarray, values_per_site: int) -> np.ndarray:
    """The paper-boundary state (2N - 1 sites) on the open chain (2N sites): zero at the extra site b_N."""
    return np.concatenate([np.asarray(x, dtype=float), np.zeros(values_per_site)])


class _Lazy:
    """The hits of a continuation, consumed only as far as they are asked for (targets in increasing order)."""

    def __init__(self, hits: Iterator[Hit]):
        self._hits = iter(hits)
        self._last: Hit | None = None
        self._done = False

    def at(self, index: int) -> Hit | None:
        while not self._done and (self._last is None or self._last.index < index):
            try:
                self._last = next(self._hits)
            except StopIteration:
                self._done = True
        return self._last if self._last is not None and self._last.index == index else None


def follow_left_edge(paper_hits: Iterator[Hit], problem: Problem, values_per_site: int, targets,
                     settings: Settings) -> tuple[dict[int, tuple[np.ndarray, NewtonResult]], ContinuationReport]:
    """Left-edge states of the open chain at ``targets`` (strictly increasing parameter values).

    Parameters
    ----------
    paper_hits : the paper-boundary continuation over the same ``targets`` (a ``Continuation``); consumed
        lazily, only where the open-chain continuation needs a (re)start.
    problem : the stationary problem on the open chain (phase-locked or general), in the same parameter.
    values_per_site : 1 (phase-locked, phi real) or 2 (general, Re/Im interleaved).
    settings : the continuation settings (tolerances, the ``accept`` check against jumps).

    Returns the states by target index (the state and its last Newton result) and one report for the line:
    ``reason`` is that of the last open-chain continuation, or why no start could be made.
    """
    targets = np.asarray(targets, dtype=float)
    paper = _Lazy(paper_hits)
    solve = banded_solver(*problem.bands)
    results: dict[int, tuple[np.ndarray, NewtonResult]] = {}
    report = ContinuationReport()
    i = 0
    while i < targets.size:
        hit = paper.at(i)
        if hit is None:
            if paper._done:
                reason = getattr(paper_hits, "report", None)
                report.reason = f"paper-boundary start: {reason.reason}" if reason is not None else "no start"
                break
            i += 1
            continue
        p = float(targets[i])
        x0 = pad_paper_state(hit.x, values_per_site)
        r = newton(lambda y, p=p: problem.residual(y, p), lambda y, p=p: problem.jacobian(y, p), solve, x0,
                   tol=settings.tol, max_iter=settings.max_iter)
        report.newton_iterations += r.iterations
        scale = float(np.max(np.abs(x0)))
        if not (r.converged and np.all(np.isfinite(r.x)) and float(np.max(np.abs(r.x - x0))) <= 0.5 * scale
                and (settings.accept is None or settings.accept(x0, r.x))):
            report.rejected += 1
            report.reason = f"no open-chain state near the padded paper-boundary state at p={p:.6g}"
            i += 1
            continue
        results[i] = (r.x, r)
        report.steps += 1
        cont = Continuation(problem, r.x, p, targets[i + 1:], settings)
        for h in cont:
            results[i + 1 + h.index] = (h.x, h.newton)
        rep = cont.report
        report.steps += rep.steps
        report.rejected += rep.rejected
        report.folds.extend(rep.folds)
        report.newton_iterations += rep.newton_iterations
        report.reason = rep.reason
        report.stopped_at = rep.stopped_at
        i += 1 + rep.reached
    report.reached = len(results)
    if report.reached == targets.size:
        report.reason = "all targets reached"
    return results, report
