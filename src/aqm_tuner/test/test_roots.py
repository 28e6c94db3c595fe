"""Spectral roots against closed forms (Lambert W, polynomials) and the argument principle."""

import numpy as np
import pytest
from scipy.special import lambertw

from aqm_tuner.linear_model import loop_model
from aqm_tuner.roots import (QuasiPolynomial, count_rhp_roots, polish_roots, rhp_root_bound,
                             rightmost_roots, spectral_abscissa)


@pytest.mark.parametrize("a, h", [(1.0, 1.0), (0.5, 2.0), (3.0, 0.4), (1.7, 1.0)])
def test_scalar_delay_equation_matches_lambert_w(a, h):
    """s + a exp(-s h) = 0 has the roots W_k(-a h) / h; the principal branch is rightmost."""
    qp = QuasiPolynomial.from_terms([(0.0, [1.0, 0.0]), (h, [a])])
    roots = rightmost_roots(qp, count=3)
    exact = np.array([lambertw(-a * h, k) / h for k in (0, 1)])
    exact = np.where(exact.imag < 0, exact.conj(), exact)
    for e in exact:
        assert np.min(np.abs(roots - e)) < 1e-10 * max(1, abs(e))
    assert spectral_abscissa(qp) == pytest.approx(float(np.max(exact.real)), abs=1e-10)
    # stability changes at a h = pi / 2
    assert count_rhp_roots(qp) == (0 if a * h < np.pi / 2 else 2)


def test_polynomial_case_is_numpy_roots():
    qp = QuasiPolynomial.from_terms([(0.0, [1.0, 2.0, 3.0, 4.0])])
    r = rightmost_roots(qp, count=5)
    ref = np.roots([1.0, 2.0, 3.0, 4.0])
    for x in ref[ref.imag >= 0]:
        assert np.min(np.abs(r - x)) < 1e-12


def test_not_retarded_is_refused():
    with pytest.raises(ValueError, match="not retarded"):
        QuasiPolynomial.from_terms([(0.0, [1.0, 0.0]), (1.0, [2.0, 1.0])])


def test_root_bound_holds_on_random_quasi_polynomials():
    rng = np.random.default_rng(3)
    for _ in range(20):
        terms = [(0.0, rng.normal(size=4)), (0.3, rng.normal(size=3)), (0.7, rng.normal(size=2))]
        qp = QuasiPolynomial.from_terms(terms)
        rho = rhp_root_bound(qp)
        r = rightmost_roots(qp, count=12, N=40)
        assert np.all(np.abs(r[r.real >= 0]) < rho)


def test_spectral_count_equals_argument_principle_on_the_aqm_loop():
    """Random gains, three loops: the number of roots with Re > 0 from the spectral
    method equals the argument-principle count."""
    rng = np.random.default_rng(7)
    models = [loop_model(50, 300, 0.2, 100), loop_model(40, 250, 0.3, 100, coefficients="paper"),
              loop_model(50, 300, 0.2, 100, derivative_filter_tc=0.05, latency=0.03)]
    checked = {0: 0, 2: 0}
    for m in models:
        for _ in range(15):
            x = (rng.uniform(0.05, 12), rng.uniform(-1.5, 6), rng.uniform(-1, 4.5))
            qp = QuasiPolynomial.from_terms(m.quasi_polynomial(*x))
            r = rightmost_roots(qp, count=10)
            n_spec = int(sum(2 if v.imag > 0 else 1 for v in r if v.real > 0))
            assert count_rhp_roots(qp) == n_spec
            checked[min(n_spec, 2)] = checked.get(min(n_spec, 2), 0) + 1
    assert checked[0] > 3 and checked[2] > 3          # both stable and unstable cases seen


def test_polished_roots_are_roots_of_chi():
    m = loop_model(50, 300, 0.2, 100)
    qp = QuasiPolynomial.from_terms(m.quasi_polynomial(1.5652, 2.1509, 1.1272))
    r = rightmost_roots(qp, count=6)
    scale = np.abs(qp.coeffs[0][0]) * np.abs(r) ** 3 + 1
    assert np.all(np.abs(qp(r)) < 1e-11 * scale)
    # discretisation independence: a much finer collocation finds the same rightmost roots
    r2 = rightmost_roots(qp, count=6, N=60)
    np.testing.assert_allclose(r[:4], r2[:4], rtol=1e-10)


def test_a_nearly_double_real_root_is_not_dropped():
    """The decay-constrained optimum for N, C, Tp, q0 = 50, 300, 0.2, 100 and decay 1.2 has two
    real roots 1.2e-4 apart on the line Re s = -1.2 (chi > 0, < 0, > 0 across them: an
    independent bracket).  Newton's step there stays above rounding level (chi' is tiny) while
    chi is zero to machine precision; the roots were dropped, and the spectral abscissa
    reported as -1.5504 (the next pair) for the collocation degree 24 but not for 12."""
    m = loop_model(50, 300, 0.2, 100)
    qp = QuasiPolynomial.from_terms(m.quasi_polynomial(1.466823106350519, 1.871061364223051,
                                                       0.8142202615816688))
    real = lambda s: float(qp(np.array([s + 0j]))[0].real)  # noqa: E731
    assert real(-1.21) > 0 and real(-1.2001) < 0 and real(-1.19) > 0   # two roots in (-1.21, -1.19)
    for N in (12, 24, 40):
        r = rightmost_roots(qp, count=4, N=N)
        real_roots = np.sort(r[r.imag == 0].real)
        assert real_roots.size == 2, (N, r)
        assert -1.21 < real_roots[0] < -1.2001 < real_roots[1] < -1.19
        assert np.all(np.abs(qp(real_roots + 0j)) <= 1e-12 * qp.magnitude(real_roots + 0j))
        assert spectral_abscissa(qp, N=N) == pytest.approx(-1.2, abs=1e-6)


def test_polish_roots_finds_both_roots_of_a_pair_that_split_or_merged():
    """Tracking: from one complex start near the two real roots (a pair that has just split)
    or from two starts on one root (a pair about to merge), Newton deflated by the root found
    first reaches the other one."""
    m = loop_model(50, 300, 0.2, 100)
    qp = QuasiPolynomial.from_terms(m.quasi_polynomial(1.466823106350519, 1.871061364223051,
                                                       0.8142202615816688))
    ref = np.sort(rightmost_roots(qp, count=2).real)
    for starts in ([-1.2 + 0.01j], [-1.20006, -1.20006], [-1.19, -1.19, -1.55 + 1.67j]):
        r = polish_roots(qp, starts)
        real = np.sort(r[r.imag == 0].real)
        np.testing.assert_allclose(real, ref, rtol=1e-9)
    r = polish_roots(qp, [-1.55 + 1.67j, -5.3 + 14j])
    np.testing.assert_allclose(r, rightmost_roots(qp, count=4)[2:], rtol=1e-10)
    assert polish_roots(qp, [np.nan]).size == 0


def test_a_nearly_double_root_reached_in_the_lower_half_plane_is_kept():
    """At the polished sigma = 1.2 optimum (two real roots within 1e-6 of -1.20001) the
    collocation's upper eigenvalue of the pair polished to the *lower* root of a nearly real
    pair, which was dropped: the reported abscissa was -1.5233 for N = 24.  The argument
    principle on the shifted lines counts the two roots independently."""
    from aqm_tuner.decay import shifted_counts
    from aqm_tuner.linear_model import loop_model

    m = loop_model(50, 300, 0.2, 100)
    x = np.array([1.492707653764097, 1.9142372162413313, 0.8322247581531372])
    assert shifted_counts(m, x, 1.1999)[0] == 0 and shifted_counts(m, x, 1.2001)[0] == 2
    qp = QuasiPolynomial.from_terms(m.quasi_polynomial(*x))
    for N in (12, 24, 40):
        r = rightmost_roots(qp, count=4, N=N)
        assert -1.2001 < np.max(r.real) < -1.1999
