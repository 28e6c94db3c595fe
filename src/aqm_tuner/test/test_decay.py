"""Relative stability (issue 12.1): the shifted argument principle against spectral roots,
the decay-constrained region against the rightmost root of points just inside and just
outside it, the shifted truncation bound, the best decay rate, and the decay design."""

import numpy as np
import pytest

from aqm_tuner.decay import (decay_slice, decay_truncation_frequency, max_decay, real_root_line,
                             shifted_counts, _shifted_solver)
from aqm_tuner.design import NotStabilisable, design, evaluate
from aqm_tuner.linear_model import loop_model
from aqm_tuner.roots import QuasiPolynomial, rightmost_roots
from aqm_tuner.stability import ideal_slice, nyquist_counts

NOMINAL = (50, 300, 0.2, 100)
DIGITAL = {"sample_period": 0.01, "derivative_filter_tc": 0.02}


def roots_of(m, x, count=12):
    return rightmost_roots(QuasiPolynomial.from_terms(m.quasi_polynomial(*x)), count=count)


def abscissa(m, x):
    return float(np.max(roots_of(m, x, count=6).real))


@pytest.mark.parametrize("kw", [{}, {"latency": 0.05}, {"coefficients": "paper"}, DIGITAL])
def test_shifted_count_equals_the_spectral_count(kw):
    """Roots right of Re s = -sigma: argument principle on the shifted line = the
    Newton-polished spectral roots (conjugate pairs counted twice)."""
    m = loop_model(*NOMINAL, **kw)
    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(0.02, 15, 40), rng.uniform(-1.9, 7, 40),
                         rng.uniform(-1.5, 5, 40)])
    compared, seen = 0, set()
    for sigma in (0.0, 0.3, 1.0):
        z = shifted_counts(m, X, sigma)
        for x, zi in zip(X, z):
            r = roots_of(m, x)
            if np.any(np.abs(r.real + sigma) < 1e-3):
                continue                            # a root on the line: nothing to compare
            n = int(sum(2 if v.imag > 0 else 1 for v in r if v.real > -sigma))
            assert zi == n, (sigma, x, zi, n)
            compared += 1
            seen.add(min(n, 3))
    assert compared > 100 and {0, 1, 2} <= seen
    if m.sample_period == 0:                       # sigma = 0 is the Nyquist count
        np.testing.assert_array_equal(shifted_counts(m, X, 0.0), nyquist_counts(m, X))


@pytest.mark.parametrize("kw, r1, sigma", [({}, 2.15, 0.5), ({}, 4.0, 0.3), ({}, 1.3036, 1.0),
                                           (DIGITAL, 2.0, 0.6), (DIGITAL, 4.0, 0.3)])
def test_decay_region_against_the_rightmost_root_inside_and_outside(kw, r1, sigma):
    """Points just inside the decay-constrained cell (shrunk towards its centre) have every
    root left of Re s = -sigma, points just outside (pushed out) do not."""
    m = loop_model(*NOMINAL, **kw)
    sl = decay_slice(m, r1, sigma)
    assert len(sl.cells) == 1 and not sl.reason, sl.reason
    cell = sl.cells[0]
    c = cell.mean(axis=0)
    idx = np.linspace(0, len(cell) - 1, 10).astype(int)
    for f, inside in ((0.97, True), (1.03, False)):
        for p in c + f * (cell[idx] - c):
            alpha = abscissa(m, (p[1], r1, p[0]))
            assert (alpha < -sigma) == inside, (f, p, alpha)
    # the cell lies in the plain stable region, and the plain cell's centroid is outside it
    plain = ideal_slice(m, r1) if m.ideal else None
    if plain is not None:
        from matplotlib.path import Path
        assert np.all(Path(plain.cells[0]).contains_points(c + 0.99 * (cell - c)))


def test_boundaries_are_roots_on_the_shifted_line():
    m = loop_model(*NOMINAL)
    r1, sigma = 2.15, 0.5
    al, be, ga = real_root_line(m, r1, sigma)
    qp = lambda r0, r2: QuasiPolynomial.from_terms(m.quasi_polynomial(r0, r1, r2))  # noqa: E731
    for r2 in (0.3, 1.0, 2.0):
        r0 = -(al * r2 + ga) / be
        assert abs(qp(r0, r2)(-sigma)) < 1e-12 * (1 + abs(r0))          # a real root at -sigma
    w = np.array([0.4, 1.3, 2.7, 5.0])
    r2s, r0s, det = _shifted_solver(m, r1, sigma)(w)
    assert np.all(det != 0)                      # the shifted ideal PID has curves, not lines
    for wi, r2, r0 in zip(w, r2s, r0s):
        assert abs(qp(r0, r2)(-sigma + 1j * wi)) < 1e-9 * (1 + abs(r0) + abs(r2))


@pytest.mark.parametrize("kw", [{}, DIGITAL])
def test_shifted_truncation_bound(kw):
    """No complex boundary point of a frequency above Omega_sigma lies in the box."""
    m = loop_model(*NOMINAL, **kw)
    r1, sigma = 2.15, 0.8
    box = (-2.0, 5.0, 0.0, 14.0)
    Om = decay_truncation_frequency(m, r1, box, sigma)
    w = np.linspace(Om * (1 + 1e-9), 60 * Om, 200_000)
    r2, r0, _ = _shifted_solver(m, r1, sigma)(w)
    inside = (r2 >= box[0]) & (r2 <= box[1]) & (r0 >= box[2]) & (r0 <= box[3])
    assert not inside.any()
    # and the bound is not vacuous: below it, boundary points do enter the box
    w = np.linspace(1e-3, Om, 20_000)
    r2, r0, _ = _shifted_solver(m, r1, sigma)(w)
    assert np.any((r2 >= box[0]) & (r2 <= box[1]) & (r0 >= box[2]) & (r0 <= box[3]))


@pytest.mark.parametrize("kw", [{}, {"coefficients": "paper"}, DIGITAL])
def test_max_decay_is_a_dominant_quadruple_root_no_pid_beats(kw):
    m = loop_model(*NOMINAL, **kw)
    md = max_decay(m)
    assert md.method == "quadruple root"
    x = md.r.as_array()
    s0 = -md.sigma
    # chi and its first three derivatives vanish at s0
    parts = m.characteristic_parts()
    for k in range(4):
        F, A0, A1, A2 = (v.real[0] for v in parts.evaluate(np.array([s0 + 0j]), derivative=k))
        val = F + x[0] * A0 + x[1] * A1 + (x[2] - m.op.R0) * A2
        scale = abs(F) + abs(x[0] * A0) + abs(x[1] * A1) + abs((x[2] - m.op.R0) * A2)
        assert abs(val) < 1e-8 * scale
    # dominant: no root right of it (argument principle) ...
    assert shifted_counts(m, x, md.sigma * 0.99)[0] == 0
    assert shifted_counts(m, x, md.sigma * 1.01)[0] == 4
    # ... and no PID on a grid over the whole stable set decays faster
    rr = design(*NOMINAL, **kw).r1_range
    best = np.inf
    scout = loop_model(*NOMINAL, coefficients=m.coefficients, latency=m.tau)
    for r1 in np.linspace(rr[0], rr[1], 14)[1:-1]:
        cell = ideal_slice(scout, r1).cells[0]
        c = cell.mean(axis=0)
        for t in (0.2, 0.5, 0.8):
            for v in cell:
                p = c + t * (v - c)
                best = min(best, abscissa(m, (p[1], r1, p[0])))
    assert best > s0


def test_max_decay_with_a_long_latency_is_a_triple_root_and_a_pair():
    """When the quadruple root is not dominant, the best PID aligns a triple real root and
    a complex pair on one vertical line."""
    m = loop_model(60, 400, 0.15, 80, latency=1.0)
    md = max_decay(m)
    assert md.method == "triple root and a pair"
    r = roots_of(m, md.r.as_array(), count=8)
    # a triple root is resolved only to about the cube root of the backward error (the
    # three computed roots lie within 3e-5 of it, one of them a nearly real pair)
    assert np.max(r.real) <= -md.sigma + 5e-5
    pair = r[r.imag > 1e-3]
    assert np.min(np.abs(pair.real + md.sigma)) < 1e-6          # a pair on the line
    assert shifted_counts(m, md.r.as_array(), md.sigma * 0.99)[0] == 0


@pytest.fixture(scope="module")
def plain():
    return design(*NOMINAL)


def test_decay_design_is_certified_and_costs_psi(plain):
    d = design(*NOMINAL, decay=1.0)
    assert d.stable and d.certificate.decay_met and d.certificate.decay_roots == 0
    assert d.spectral_abscissa <= -1.0 and d.decay == 1.0
    assert d.psi > plain.psi                             # the plain optimum has abscissa -0.873
    assert abscissa(loop_model(*NOMINAL), d.r.as_array()) <= -1.0
    # the starts agree at this decay rate
    psis = [s.psi for s in d.search.starts if s.converged]
    assert len(psis) >= 2 and max(psis) - min(psis) < 1e-6 * min(psis)
    j = d.to_dict()
    assert j["decay"] == 1.0 and j["decay_met"] is True
    assert j["max_decay"] == pytest.approx(1.60417135, rel=1e-7)
    # a decay rate the plain optimum already meets changes nothing
    easy = design(*NOMINAL, decay=0.5)
    assert easy.psi == pytest.approx(plain.psi, rel=1e-10)


def test_unreachable_decay_is_not_stabilisable():
    with pytest.raises(NotStabilisable, match=r"must be < max_decay = 1\.60417 1/s"):
        design(*NOMINAL, decay=2.0)
    with pytest.raises(ValueError, match="decay = -1"):
        design(*NOMINAL, decay=-1.0)


def test_no_damping_cone_holds_every_root():
    """Why there is no damping-sector region: a retarded quasi-polynomial has infinitely
    many roots with Re s ~ -(1/h) ln|s| while |Im s| grows like 2 pi k / h, so their damping
    ratio -Re s / |s| tends to 0 for every PID (here the optimum's and the max-decay PID's)."""
    m = loop_model(*NOMINAL)
    for x in (design(*NOMINAL).r.as_array(), max_decay(m).r.as_array()):
        r = roots_of(m, x, count=40)
        r = r[r.imag > 0]
        far = r[np.argsort(np.abs(r))][-5:]            # by increasing |s|
        zeta = -far.real / np.abs(far)
        assert np.all(np.diff(zeta) < 0) and zeta[-1] < 0.1


@pytest.mark.parametrize("kw", [{}, {"derivative_filter_tc": 0.05}])
def test_tracked_decay_constraint_equals_the_collocated_one(kw, monkeypatch):
    """The decay constraint tracks the roots near the line by Newton from one call to the
    next (verified by the shifted count): along a path of gains through the sigma = 1.2
    optimum (two real roots on the line, a complex pair that splits into two real roots),
    its values and gradients equal those from the spectral collocation at every point, and
    it collocates only at the first."""
    import aqm_tuner.decay_design as design_module
    collocations = []

    def counted(*a, **k):
        collocations.append(1)
        return rightmost_roots(*a, **k)

    monkeypatch.setattr(design_module, "rightmost_roots", counted)
    m = loop_model(*NOMINAL, **kw)
    opt = np.array([1.466823106350519, 1.871061364223051, 0.8142202615816688])
    end = max_decay(m).r.as_array()
    tracked = design_module.decay_constraints(m, 1.2)
    for t in np.linspace(-0.3, 0.9, 25):            # (not to the quadruple root itself)
        x = opt + t * (end - opt)
        n = len(collocations)
        v, g = tracked(x)
        tracked_calls = len(collocations) - n
        v0, g0 = design_module.decay_constraints(m, 1.2)(x)      # a fresh one collocates
        assert tracked_calls == (1 if t == -0.3 else 0), t
        assert v.shape == v0.shape, (t, v, v0)
        # (two nearly equal real roots are determined only to about sqrt(rounding))
        np.testing.assert_allclose(v, v0, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(g, g0, rtol=1e-5, atol=1e-8)


def test_pair_sum_gradient_is_smooth_through_the_collision():
    """The constraint on two real roots near the line is their mean; its gradient (a contour
    integral) equals central differences of the sum of the two roots, across gains where they
    are real on one side and a complex pair on the other."""
    from aqm_tuner.decay_design import _pair_sum_gradient
    m = loop_model(*NOMINAL)
    x = np.array([1.466823106350519, 1.871061364223051, 0.8142202615816688])

    def pair_sum(x):
        r = roots_of(m, x, count=4)
        near = r[np.abs(r + 1.2) < 0.05]
        return sum(2 * v.real if v.imag > 0 else v.real for v in near), len(near)

    qp = QuasiPolynomial.from_terms(m.quasi_polynomial(*x))
    r = roots_of(m, x, count=4)
    real = np.sort(r[r.imag == 0].real)[::-1]
    g = _pair_sum_gradient(m.characteristic_parts(), qp, r, (real[0], real[1]))
    shapes = set()
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        (sp, n_plus), (sm, n_minus) = pair_sum(x + e), pair_sum(x - e)
        shapes.add((n_plus, n_minus))
        assert (sp - sm) / 2e-6 == pytest.approx(g[k], rel=1e-5)
    assert shapes >= {(1, 2), (2, 1)}                 # a pair on one side, two reals on the other


def test_decay_design_at_a_double_real_root_reaches_the_optimum():
    """At sigma = 1.2 the optimum has a double real root on the line (chi = chi' = 0 at
    -sigma: a straight line of gains).  Without a constraint on the two real roots, every
    start stalled where the guard stopped it (Psi 3.0929, 3.1174, 3.1742, 3.1076, 3.2646);
    with their mean constrained, the starts agree, within the margin's cost of the best point
    found on that line by a scan (3.08653 at r1 = 1.91); the polish with the finer margin
    ends below it (3.086487: the scan's r1 steps were coarse)."""
    d = design(*NOMINAL, decay=1.2)
    assert d.stable and d.certificate.decay_met
    psis = [s.psi for s in d.search.starts if s.converged]
    assert len(psis) >= 3 and max(psis) - min(psis) < 1e-5 * min(psis)
    assert 3.0864 < d.psi < min(psis) and d.search.polish.converged
    r = roots_of(loop_model(*NOMINAL), d.r.as_array(), count=4)
    near = r[np.abs(r.imag) < 1e-4]                   # the double root: two real or a nearly real pair
    assert np.all(np.abs(near.real + 1.2) < 1e-3) and near.size >= 1
    assert d.spectral_abscissa == pytest.approx(-1.2, abs=1e-4)


def test_decay_on_more_networks_is_certified_on_each():
    """decay_networks: the same gains (Kp, Ki, Kd) place every root left of -sigma on the
    paper's real plant too (checked on its own loop model by the roots and the shifted count),
    which the plain optimum does not (its real-plant abscissa is about -0.3)."""
    real = (40, 250, 0.3)
    d = design(*NOMINAL, decay=0.6, decay_networks=[real])
    assert d.stable and d.certificate.decay_met and d.spectral_abscissa <= -0.6
    (nd,) = d.decay_networks
    assert (nd.N, nd.C, nd.Tp) == real and nd.unstable_roots == 0 and nd.decay_roots == 0
    mr = loop_model(*real, NOMINAL[3])
    g = d.gains
    op = mr.op
    xr = (op.K * g.Ki, op.K * g.Kp, op.K * g.Kd + op.R0)
    assert abscissa(mr, xr) == pytest.approx(nd.spectral_abscissa, abs=1e-9)
    assert -0.61 < nd.spectral_abscissa <= -0.6                     # active: on the line
    assert shifted_counts(mr, xr, 0.6)[0] == 0 and shifted_counts(mr, xr, 0.62)[0] > 0
    g0 = design(*NOMINAL).gains
    assert abscissa(mr, (op.K * g0.Ki, op.K * g0.Kp, op.K * g0.Kd + op.R0)) > -0.35
    assert d.to_dict()["decay_networks"][0]["decay_roots"] == 0


def test_decay_networks_bad_input():
    with pytest.raises(ValueError, match="decay_networks needs decay > 0"):
        design(*NOMINAL, decay_networks=[(40, 250, 0.3)])
    with pytest.raises(ValueError, match=r"decay_networks entry \(40, 250\) is not \(N, C, Tp\)"):
        design(*NOMINAL, decay=0.5, decay_networks=[(40, 250)])
    with pytest.raises(ValueError, match="N"):
        design(*NOMINAL, decay=0.5, decay_networks=[(-1, 250, 0.3)])
    with pytest.raises(NotStabilisable, match="out of reach on the design network and"):
        design(*NOMINAL, decay=0.9, decay_networks=[(40, 250, 0.3)])


def test_decay_design_near_max_decay_converges():
    """Near max_decay the set is a thin neighbourhood of the max-decay PID; the descent takes
    more than the plain limit of 80 iterations (it used to stop there, unconverged, at Psi
    4.0195 for sigma = 1.5, above 3.9946 for 1.4 although the sets are nested)."""
    d14, d15 = design(*NOMINAL, decay=1.4), design(*NOMINAL, decay=1.5)
    for d in (d14, d15):
        assert d.certificate.decay_met and all(s.converged for s in d.search.starts)
    assert d14.psi < d15.psi < 3.5


def test_decay_design_reaches_the_feasible_point_below_it():
    """Issue 18, item 11: at sigma = 1.28334 (0.8 max_decay) the design stopped at Psi
    3.23459 (the roots held 1e-4 inside the line, where two real roots nearly collide)
    while r = (1.476207938, 1.832320863, 0.776857623) is feasible with Psi 3.2345396."""
    sigma = 1.28334
    point = evaluate(1.476207938, 1.832320863, 0.776857623, *NOMINAL, decay=sigma)
    assert point.certificate.decay_met and point.psi == pytest.approx(3.2345396, abs=1e-7)
    d = design(*NOMINAL, decay=sigma)
    assert d.certificate.decay_met and d.spectral_abscissa <= -sigma
    assert d.psi <= point.psi
