"""Tongues narrower than a grid cell: what the grid shows of them (``workers.boundaries.suspect_points``)."""

from __future__ import annotations

import numpy as np

from workers.boundaries import CLASS_STABLE, CLASS_UNSTABLE, Panel, suspect_points

GAMMA = 0.04


def _panel(max_re, gamma=GAMMA, classes=None):
    max_re = np.asarray(max_re, dtype=float)
    if classes is None:
        classes = np.where(max_re > 1e-6, CLASS_UNSTABLE, CLASS_STABLE)
    n_c, n_w = max_re.shape
    return Panel(np.linspace(0, 0.1, n_w), np.linspace(0.3, 0.5, n_c), classes, 0.05, gamma, -1, max_re=max_re)


def test_a_stable_local_maximum_near_zero_is_a_suspect_and_the_damped_plateau_is_not():
    m = np.full((5, 7), -GAMMA)  # the damped plateau: Re lambda = -Gamma for complex sigma inside the parabola
    assert suspect_points(_panel(m)) == []
    m[2, 3] = -0.002  # the growth rate rises toward zero between grid points and falls again: along both lines
    m[2, 2] = m[2, 4] = m[1, 3] = m[3, 3] = -0.02
    assert suspect_points(_panel(m)) == [(2, 3)]
    m[2, 3] = -0.5 * GAMMA  # a local maximum far below zero (below -SUSPECT_MARGIN Gamma): not a suspect
    assert suspect_points(_panel(m)) == []


def test_an_unstable_point_is_a_traced_boundary_not_a_suspect():
    m = np.full((3, 5), -GAMMA)
    m[1, 2] = 1e-3
    assert suspect_points(_panel(m)) == []


def test_the_conservative_grid_carries_no_sign_of_a_hidden_tongue():
    m = np.zeros((3, 5))
    m[1, 2] = -1e-12  # round-off: a Hamiltonian spectrum puts every stable point on Re lambda = 0
    assert suspect_points(_panel(m, gamma=0.0)) == []
