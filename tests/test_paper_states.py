"""The paper's representative states (omega = 0.37, c1 = 0.6, c2 = 1; its Fig. 4) and Ma & Susanto (2021)."""

import numpy as np
import pytest

from workers import status as st
from workers.states import solve_line, solve_point


def test_fig4_conservative_state_has_an_oscillatory_instability():
    s = solve_point(0.37, 0.6, 0.0, 0.0, 1, cells=50)
    lead = s.spectrum.leading
    assert s.status == st.OK and lead.real > 1e-3 and abs(lead.imag) > 0.1
    assert s.localization > 0.8  # still an edge state


def test_fig4_branch_plus_has_a_real_positive_eigenvalue():
    s = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=50)
    lead = s.spectrum.leading
    assert lead.real > 0.05 and abs(lead.imag) < 1e-9
    assert s.spectrum.mode_localization > 0.9


def test_fig4_branch_minus_is_a_much_weaker_complex_pair():
    plus = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=50).spectrum.leading
    minus = solve_point(0.37, 0.6, -0.05, 0.04, -1, cells=50).spectrum.leading
    assert 0 < minus.real < plus.real / 10
    assert abs(minus.imag) > 0.1


@pytest.mark.parametrize("cells", [50, 80])
def test_ma_susanto_stable_below_about_0_35(cells):
    """c1 = 0.25: stable over the whole gap but for tiny bulk-mode bubbles of the finite lattice.

    Found here: max Re lambda <= 3e-4 over 0 < omega < c2 - c1, every such instability carried by an
    eigenmode with less than half its norm in the first quarter (bulk bands, not the edge); it shrinks
    with N (2.7e-4 at N = 50, 1.7e-4 at N = 80).
    """
    omega = np.linspace(0.005, 0.745, 75)
    a = solve_line(omega, 0.25, 0.0, 0.0, 1, cells=cells).arrays
    assert (a["status"] == st.OK).all()
    mr, ml = a["max_re_lambda"], a["mode_localization"]
    assert np.nanmax(mr) < 5e-4
    unstable = mr > 1e-6
    assert np.all(ml[unstable] < 0.5)


def test_ma_susanto_oscillatory_instability_above_0_35():
    """c1 = 0.5: an interval of edge-localized oscillatory instability with growth ~4e-2."""
    omega = np.linspace(0.005, 0.495, 50)
    a = solve_line(omega, 0.5, 0.0, 0.0, 1, cells=50).arrays
    mr, ml, im = a["max_re_lambda"], a["mode_localization"], a["leading_imag"]
    edge_unstable = (mr > 1e-3) & (ml > 0.5)
    assert edge_unstable.sum() >= 10
    assert np.all(im[edge_unstable] > 1e-3)  # oscillatory: complex pairs
    assert 0.02 < mr.max() < 0.08
    assert mr[omega < 0.05].max() < 1e-3  # stable near onset
