"""The small solvers and grids against cases worked out independently; the regression points of
issue 18, item 11 (the gain margin's phase crossover at (60, 3750, 0.2, 175), paper coefficients)."""

import math

import numpy as np
import pytest

from aqm_tuner.freq import frequency_grid
from aqm_tuner.linear_model import loop_model
from aqm_tuner.margins import margins
from aqm_tuner.numerics import refine_roots
from aqm_tuner.roots import QuasiPolynomial, rightmost_roots

# the certified optimum of aqm design --N 60 --C 3750 --Tp 0.2 --q0 175 --coefficients paper
HOLLOT_PAPER = (60, 3750, 0.2, 175)
R_HOLLOT_PAPER = (2.01650829533366, 4.327549421501818, 4.047357381717918)


def test_refine_roots_finds_roots_of_brackets_in_either_order():
    f = np.cos                                         # roots pi/2, 3 pi/2
    lo, hi = np.array([1.0, 5.0]), np.array([2.0, 4.0])  # the second bracket given backwards
    x = refine_roots(f, lo, hi, f(lo), f(hi))
    assert x == pytest.approx([math.pi / 2, 3 * math.pi / 2], rel=1e-13)


def test_refine_roots_refuses_a_bracket_without_a_sign_change():
    f = np.cos
    lo, hi = np.array([2.0]), np.array([4.0])          # cos < 0 at both ends
    with pytest.raises(ValueError, match="does not bracket a root"):
        refine_roots(f, lo, hi, f(lo), f(hi))


def test_frequency_grid_from_beyond_its_knee_is_increasing():
    """Extending a grid from omega_low above the knee 0.5/(R0 + tau) (margins' and Psi's tail
    extensions): the log part used to run from omega_low back down to the knee."""
    m = loop_model(*HOLLOT_PAPER, coefficients="paper")
    knee = 0.5 / m.total_delay
    start = 7.264
    assert start > knee
    w = frequency_grid(m, 4 * start, per_period=64, n_log=2, omega_low=start)
    assert w[0] == start and np.all(np.diff(w) > 0) and w[-1] == pytest.approx(4 * start)
    # the uniform part's points above omega_low, as without omega_low
    full = frequency_grid(m, 4 * start, per_period=64, n_log=2)
    assert np.array_equal(w[1:], full[full > start])


def test_gain_margin_phase_crossover_at_the_hollot_network_paper_coefficients():
    """Issue 18, item 11: reported 6.32285 rad/s (the loop's phase there -179.912 deg) and
    GM 6.25061; the crossover is where Im L changes sign, found here by a scan of 200 001
    points and bisection, independent of margins()."""
    m = loop_model(*HOLLOT_PAPER, coefficients="paper")
    r = R_HOLLOT_PAPER
    w = np.linspace(6.0, 6.6, 200_001)
    im = m.loop(w, *r).imag
    k = np.nonzero(np.signbit(im[1:]) != np.signbit(im[:-1]))[0]
    assert k.size == 1
    a, b = w[k[0]], w[k[0] + 1]
    for _ in range(60):
        c = 0.5 * (a + b)
        if np.signbit(m.loop(c, *r).imag) == np.signbit(m.loop(a, *r).imag):
            a = c
        else:
            b = c
    wpc = 0.5 * (a + b)
    gm = 1.0 / abs(m.loop(wpc, *r))
    assert wpc == pytest.approx(6.329025, abs=1e-6) and gm == pytest.approx(6.25677, abs=1e-5)
    mg = margins(m, *r)
    assert mg.phase_crossover[0] == pytest.approx(wpc, rel=1e-9)
    assert mg.gain_margin == pytest.approx(gm, rel=1e-9)
    # and the loop becomes unstable there: the rightmost root changes sign within +-0.1 %
    R0 = m.op.R0

    def abscissa(k_):
        x = (k_ * r[0], k_ * r[1], k_ * (r[2] - R0) + R0)
        return float(np.max(rightmost_roots(QuasiPolynomial.from_terms(m.quasi_polynomial(*x)),
                                            count=4).real))
    assert abscissa(0.999 * gm) < 0 < abscissa(1.001 * gm)
