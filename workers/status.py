"""Status codes of a grid point (the atlas ``status`` variable, int8, CF flag_values / flag_meanings).

``NOT_COMPUTED`` is the zarr fill value: a status chunk that still holds it has not been committed.
"""

from __future__ import annotations

__all__ = ["NOT_COMPUTED", "OK", "BELOW_ONSET", "NO_PHASE_LOCKED", "NOT_TOPOLOGICAL", "NOT_CONVERGED",
           "BRANCH_ENDED", "FAILED", "EDGE_MODES_HYBRIDIZED", "FLAGS", "FLAG_VALUES", "FLAG_MEANINGS"]

NOT_COMPUTED = 0  # fill value: the unit has not written this point
OK = 1  # a converged, nontrivial edge state and its spectrum
BELOW_ONSET = 2  # nu_s <= 0 (to round-off: nu_s <= 1e-12 c2 is the onset itself): no nontrivial state on this branch
NO_PHASE_LOCKED = 3  # |h| < Gamma: no phase-locked stationary state exists
NOT_TOPOLOGICAL = 4  # c1 >= c2: no topological edge mode at the left end
NOT_CONVERGED = 5  # Newton / continuation could not reach this point
BRANCH_ENDED = 6  # the branch turned back at a fold before this omega
FAILED = 7  # the task computing this point failed on the cluster (exception or killed workers)
EDGE_MODES_HYBRIDIZED = 8  # open chain, nu_s <= 10 delta: the two edge modes hybridize, no separate left-edge state

FLAGS = {
    "not_computed": NOT_COMPUTED,
    "ok": OK,
    "below_onset": BELOW_ONSET,
    "no_phase_locked_state": NO_PHASE_LOCKED,
    "not_topological": NOT_TOPOLOGICAL,
    "not_converged": NOT_CONVERGED,
    "branch_ended": BRANCH_ENDED,
    "failed": FAILED,
    "edge_modes_hybridized": EDGE_MODES_HYBRIDIZED,
}
FLAG_VALUES = list(FLAGS.values())
FLAG_MEANINGS = " ".join(FLAGS)
