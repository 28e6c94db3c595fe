"""Relative stability: every characteristic root left of Re s = -sigma (decay rate sigma [1/s]).

The closed loop's characteristic quasi-polynomial is affine in the gains
(:meth:`aqm_tuner.linear_model.LoopModel.characteristic_parts`)::

    chi(s) = F(s) + r0 A0(s) + r1 A1(s) + (r2 - R0) A2(s),

each part a sum of polynomials times delays exp(-s h).  Every root has
Re s < -sigma exactly when chi(s - sigma) is stable, and a root crosses the
line Re s = -sigma either at the real point s = -sigma or in a conjugate pair
s = -sigma +- j w.  So the D-decomposition of docs/tuning.md carries over to the
shifted line (section 15):

* the real-root boundary chi(-sigma) = 0 is one straight line of the (r2, r0)
  plane for each r1 (for sigma = 0 it is r0 = 0);
* the complex boundary chi(-sigma + j w) = 0 is, for each w > 0, two real
  equations linear in (r0, r2); on the shifted line the delay factor is
  exp(sigma h) exp(-j w h) and the system's determinant is
  exp(2 sigma h) (-2 sigma w) for the ideal PID, no longer zero: the boundary is a
  curve w -> (r2(w), r0(w)), as for the filtered PID at sigma = 0;
* no boundary comes from infinity: chi(s - sigma) is still retarded (the
  highest power of s only in the delay-free term), and the shifted truncation
  bound (:func:`decay_truncation_frequency`) gives the frequency beyond which no
  boundary point lies in a box.

The cells of {curve, real-root line, r0 = 0, box} are classified by
:func:`shifted_counts`, the argument principle on the shifted line.  For a
digital loop all of this is done for its continuous surrogate (the design model
of a sampled PID has no entire characteristic function; section 8).

:func:`max_decay` is the largest sigma any PID reaches: the PID that makes a
real root of multiplicity four (chi = chi' = chi'' = chi''' = 0; three gains)
and is dominant (no other root to its right, checked by the argument
principle).  Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .freq import frequency_grid
from .linear_model import LoopModel, NormalisedGains
from .numerics import refine_roots, unwrapped_phase_change
from .stability import RegionSlice, arrangement_cells, ideal_slice, nyquist_counts, region

__all__ = ["shifted_counts", "decay_truncation_frequency", "real_root_line", "decay_slice",
           "MaxDecay", "max_decay"]


def _delay_free(parts):
    """Coefficients of the delay-free term of F (the principal polynomial)."""
    return next(c for h, c in parts.F if h == 0.0)


def _abs_poly(c, rho):
    """sum |c_i| rho^i for coefficients c (descending): a bound of |p(s)| for |s| <= rho."""
    return np.polyval(np.abs(np.asarray(c, float)), rho)


def _shifted_end(model: LoopModel, parts, sigma: float, c: float, gmax) -> float:
    """A frequency beyond which |chi / q - 1| < 1/2 on the line s = -sigma + j w.

    q(s) = lead (s + c)^n has the principal term of chi; |chi - q| is bounded by
    the delay-free difference and every delayed term times exp(sigma h_k).
    """
    p0 = _delay_free(parts)
    n = p0.size - 1
    lead = abs(p0[0])
    qc = p0[0] * np.poly(np.full(n, -c)) if n else p0[:1]
    diff = np.polysub(p0, qc)
    h = model.total_delay
    w = np.geomspace(0.1 / h, 1e8 / h, 3000)
    rho = np.sqrt(sigma * sigma + w * w)
    num = _abs_poly(diff, rho)
    for hk, ck in parts.F:
        if hk > 0:
            num = num + math.exp(sigma * hk) * _abs_poly(ck, rho)
    for part, g in zip((parts.A0, parts.A1, parts.A2), gmax):
        for hk, ck in part:
            num = num + g * math.exp(sigma * hk) * _abs_poly(ck, rho)
    qmag = lead * ((c - sigma) ** 2 + w * w) ** (n / 2.0)
    bound = num / qmag
    above = np.nonzero(~(bound < 0.5))[0]
    if above.size == 0:
        return float(w[0])
    if above[-1] == w.size - 1:
        raise ValueError("the characteristic function does not approach its principal term")
    return float(w[above[-1] + 1])


def shifted_counts(model: LoopModel, X, sigma: float) -> np.ndarray:
    """Number of characteristic roots with Re s > -sigma for each row (r0, r1, r2) of X.

    Parameters
    ----------
    model : LoopModel
        Continuous loop, or the continuous surrogate of a digital one.
    X : array_like, shape (n, 3) or (3,)
        Normalised gains.
    sigma : float
        The decay rate [1/s] (0: the plain right-half-plane count).

    Returns
    -------
    ndarray of int
        The counts, -1 where undecided (a root on or extremely near the line).

    Notes
    -----
    Argument principle on Phi(w) = chi(-sigma + j w) / q(-sigma + j w), with
    q = lead (s + c)^n (c > sigma: no zero right of the line) of the degree and
    leading coefficient of chi's principal term, so Phi -> 1 as |s| -> inf in
    Re s >= -sigma (retarded).  Over the right region's boundary the change of
    arg Phi is -2 pi Z; by conjugate symmetry Z = -Delta / pi with Delta the
    unwrapped change of arg Phi for w from 0 to inf.  Beyond a proven w_end,
    |Phi - 1| < 1/2, so the rest of the change is minus the wrapped end phase.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    parts = model.characteristic_parts()
    R0 = model.op.R0
    p0 = _delay_free(parts)
    n = p0.size - 1
    lead = p0[0]
    h = model.total_delay
    c = sigma + 1.0 / h
    gmax = (float(np.max(np.abs(X[:, 0]))), float(np.max(np.abs(X[:, 1]))),
            float(np.max(np.abs(X[:, 2] - R0))))
    w_end = _shifted_end(model, parts, sigma, c, gmax)
    w = frequency_grid(model, w_end, per_period=24, n_log=48)
    r0, r1, r2p = X[:, 0:1], X[:, 1:2], X[:, 2:3] - R0

    def phi_rows(wv, rows=slice(None)):
        s = -sigma + 1j * np.asarray(wv, float)
        F, A0, A1, A2 = parts.evaluate(s)
        chi = F[None, :] + r0[rows] * A0[None, :] + r1[rows] * A1[None, :] + r2p[rows] * A2[None, :]
        return chi / (lead * (s + c) ** n)[None, :]

    phi = phi_rows(w)
    F0, A00, A10, A20 = (v.real for v in parts.evaluate(np.array([-sigma + 0j])))
    chi0 = F0 + X[:, 0] * A00 + X[:, 1] * A10 + (X[:, 2] - R0) * A20
    phi0 = chi0 / (lead * (c - sigma) ** n)
    full = np.concatenate([phi0[:, None].astype(complex), phi], axis=1)
    wfull = np.concatenate([[0.0], w])
    with np.errstate(divide="ignore", invalid="ignore"):
        dphi = np.angle(full[:, 1:] / full[:, :-1])
    delta = dphi.sum(axis=1)
    rough = ~np.all(np.abs(dphi) < np.pi / 3, axis=1)
    for i in np.nonzero(rough)[0]:
        delta[i] = unwrapped_phase_change(lambda wv, i=i: phi_rows(wv, slice(i, i + 1))[0], wfull,
                                          full[i])
    delta = delta - np.angle(phi[:, -1])            # the tail: arg Phi returns to 0
    z = -delta / np.pi
    zr = np.round(z)
    scale = np.max(np.abs(full), axis=1)
    ok = (np.isfinite(z) & (np.abs(z - zr) < 0.2) & (zr >= 0)
          & (np.abs(phi0) > 1e-13 * np.maximum(scale, 1.0)))
    return np.where(ok, zr, -1).astype(int)


def decay_truncation_frequency(model: LoopModel, r1: float, box, sigma: float) -> float:
    """Omega_sigma: no complex boundary point chi(-sigma + j w) = 0 with w > Omega_sigma
    lies in the box.

    Parameters
    ----------
    model, r1, box
        As :func:`aqm_tuner.stability.truncation_frequency`.
    sigma : float
        The decay rate [1/s].

    Returns
    -------
    float
        [rad/s], at least 1.

    Notes
    -----

    At a boundary point, dividing chi = 0 by s (1 + Tf s) (|s| = rho >= w >= 1):
    |b s^2 + a s + 2| <= R0 rho e^{sigma R0} + e^{sigma h_d} (|r1| + M0 / rho + M2 rho / |1 + Tf s|),
    h_d the largest delay of a gain term, M0 = max |r0|, M2 = max |r2 - R0| in the box;
    with |b s^2 + a s + 2| >= b rho^2 - a rho - 2 this fails beyond the larger root of
    b rho^2 - beta rho - gamma (docs/tuning.md, section 15).  For sigma = 0 and the
    ideal PID this is the bound of section 5 (with the a rho term kept).
    """
    r2_lo, r2_hi, r0_lo, r0_hi = box
    R0 = model.op.R0
    M0 = max(abs(r0_lo), abs(r0_hi))
    M2 = max(abs(r2_lo - R0), abs(r2_hi - R0))
    parts = model.characteristic_parts()
    hd = max(hk for part in (parts.A0, parts.A1, parts.A2) for hk, _ in part)
    e = math.exp(sigma * hd)
    b, a = model.b, model.a
    base_beta = a + R0 * math.exp(sigma * R0)
    base_gamma = 2.0 + e * (abs(r1) + M0)
    Tf = model.derivative_filter_tc
    options = []
    if Tf == 0.0:
        options.append((base_beta + e * M2, base_gamma))
    else:
        # rho / |1 + Tf s| <= (1 + sigma) / Tf for w >= 1, and <= rho / (1 - Tf sigma) if Tf sigma < 1
        options.append((base_beta, base_gamma + e * M2 * (1.0 + sigma) / Tf))
        if Tf * sigma < 1.0:
            options.append((base_beta + e * M2 / (1.0 - Tf * sigma), base_gamma))
    best = math.inf
    for beta, gamma in options:
        best = min(best, (beta + math.sqrt(beta * beta + 4.0 * b * gamma)) / (2.0 * b))
    return max(1.0, best)


def real_root_line(model: LoopModel, r1: float, sigma: float):
    """The real-root boundary chi(-sigma) = 0 of the slice r1.

    Parameters
    ----------
    model : LoopModel
    r1 : float
    sigma : float
        [1/s].

    Returns
    -------
    (alpha, beta, gamma) : floats
        The line alpha r2 + beta r0 + gamma = 0 (for sigma = 0: r0 = 0).
    """
    parts = model.characteristic_parts()
    F, A0, A1, A2 = (float(v.real[0]) for v in parts.evaluate(np.array([-sigma + 0j])))
    R0 = model.op.R0
    return A2, A0, F + r1 * A1 - R0 * A2


def _shifted_solver(model: LoopModel, r1: float, sigma: float):
    parts = model.characteristic_parts()
    R0 = model.op.R0

    def solve(w):
        s = -sigma + 1j * np.asarray(w, float)
        F, A0, A1, A2 = parts.evaluate(s)
        rhs = -(F + r1 * A1)
        det = A0.real * A2.imag - A0.imag * A2.real
        with np.errstate(divide="ignore", invalid="ignore"):
            r0 = (rhs.real * A2.imag - rhs.imag * A2.real) / det
            r2p = (A0.real * rhs.imag - A0.imag * rhs.real) / det
        return r2p + R0, r0, det
    return solve


def _line_in_box(line, box):
    """The segment of alpha r2 + beta r0 + gamma = 0 inside the box, extended past it."""
    al, be, ga = line
    r2_lo, r2_hi, r0_lo, r0_hi = box
    wx, wy = r2_hi - r2_lo, r0_hi - r0_lo
    if abs(be) * wy >= abs(al) * wx * 1e-12 and be != 0.0:
        xs = np.array([r2_lo - wx, r2_hi + wx])
        ys = -(al * xs + ga) / be
    else:
        ys = np.array([r0_lo - wy, r0_hi + wy])
        xs = np.full(2, -ga / al)
    return ((float(xs[0]), float(ys[0])), (float(xs[1]), float(ys[1])))


def decay_slice(model: LoopModel, r1: float, sigma: float, box=None, *,
                seg_tol: float = 4e-3) -> RegionSlice:
    """The set of (r2, r0) placing every root left of Re s = -sigma, for one r1.

    Parameters
    ----------
    model : LoopModel
    r1 : float
        The slice r1 = K Kp.
    sigma : float
        Decay rate [1/s], > 0 (sigma = 0 is :func:`aqm_tuner.stability.region`).
    box : tuple, optional
        ``(r2_lo, r2_hi, r0_lo, r0_hi)`` to search; default the plain stable
        region's bounding box at this r1, enlarged by 5 % (the decay-constrained
        set lies inside the stable one).
    seg_tol : float
        Longest boundary segment inside the box, relative to its size.

    Returns
    -------
    RegionSlice
        ``kind = "decay"``; its cells are faces of {the shifted boundary curve,
        the real-root line chi(-sigma) = 0, the box} on which
        :func:`shifted_counts` is 0 (and, for a digital loop, the design model's
        Nyquist count too).
    """
    if not sigma > 0:
        raise ValueError(f"decay = {sigma!r} 1/s is out of range: must be > 0 "
                         f"(decay 0 is the plain stable region)")
    out = RegionSlice(r1=float(r1), kind="decay", sigma=float(sigma))
    if box is None:
        plain = ideal_slice(model, r1) if model.ideal else region(model, r1)
        if not plain.cells:
            out.reason = "no stable cell at this r1: " + (plain.reason or "empty")
            return out
        allv = np.vstack(plain.cells)
        x0, x1 = allv[:, 0].min(), allv[:, 0].max()
        y1 = allv[:, 1].max()
        dx, dy = 0.05 * (x1 - x0) + 1e-9, 0.05 * y1 + 1e-9
        box = (x0 - dx, x1 + dx, 0.0, y1 + dy)
    line = real_root_line(model, r1, sigma)

    def classify(X):
        z = shifted_counts(model, X, sigma)
        if model.sample_period > 0:
            z = np.where(nyquist_counts(model, X) == 0, z, np.maximum(z, 1))
        return z

    for _ in range(5):
        sl = RegionSlice(r1=float(r1), kind="decay", box=tuple(float(v) for v in box),
                         sigma=float(sigma))
        sl = arrangement_cells(sl, _shifted_solver(model, r1, sigma), model,
                               decay_truncation_frequency(model, r1, box, sigma), box,
                               classify=classify, seg_tol=seg_tol,
                               lines=[_line_in_box(line, box)], reflect_start=True)
        sl.lines = [("real root", *line)]
        if sl.reason != "a stable cell touches the bounding box":
            break
        r2_lo, r2_hi, r0_lo, r0_hi = box
        wdt = r2_hi - r2_lo
        box = (r2_lo - 0.5 * wdt, r2_hi + 0.5 * wdt, r0_lo, r0_lo + 1.5 * (r0_hi - r0_lo))
    return sl


@dataclass(frozen=True)
class MaxDecay:
    """The largest decay rate any PID reaches for a loop (:func:`max_decay`).

    A requested decay must lie below ``sigma``: the tuner's parameter check and
    :func:`aqm_tuner.design.design` refuse one that does not, and every design
    reports it (``DesignResult.max_decay``).

    Attributes
    ----------
    sigma : float
        The decay rate [1/s]: every characteristic root of the PID ``r`` has
        Re s <= -sigma, and no PID does better (see ``method``).
    r : NormalisedGains
        A PID that reaches it.
    method : str
        "quadruple root": ``r`` places a real root of multiplicity four at
        s = -sigma that is dominant (argument principle: no root right of
        Re s = -sigma (1 - 1e-2)); a local minimiser of the spectral abscissa
        (docs/tuning.md, section 15).  "triple root and a pair": the quadruple
        root is not dominant; ``r`` places a triple real root and a complex pair
        on the line Re s = -sigma, dominant.  "search": neither exists; a
        derivative-free minimisation of the spectral abscissa.
    """

    sigma: float
    r: NormalisedGains
    method: str

    def to_dict(self) -> dict:
        return {"sigma": self.sigma, "r": self.r.to_dict(), "method": self.method}


def _derivative_matrix(parts, s: np.ndarray):
    """(n, 4, 4): rows k = 0..3 (derivative order), columns A0, A1, A2, F at real s."""
    cols = parts.derivatives(s + 0j, 3)
    M = np.empty((s.size, 4, 4))
    for k in range(4):
        F, A0, A1, A2 = (v.real for v in cols[k])
        M[:, k, 0], M[:, k, 1], M[:, k, 2], M[:, k, 3] = A0, A1, A2, F
    return M


def _collocation_roots(model: LoopModel, x) -> np.ndarray:
    """Eigenvalues of the collocated generator (unpolished: near a multiple root Newton
    does not converge, and a screen needs no more)."""
    from .roots import QuasiPolynomial, _generator_matrix

    qp = QuasiPolynomial.from_terms(model.quasi_polynomial(*x))
    return np.linalg.eigvals(_generator_matrix(qp, 24))


def _quadruple_det(parts, s):
    M = _derivative_matrix(parts, np.atleast_1d(np.asarray(s, float)))
    M = M / np.max(np.abs(M), axis=1, keepdims=True)      # column scaling: the sign stays
    return np.linalg.det(M)


def max_decay(model: LoopModel) -> MaxDecay:
    """The best decay rate sigma [1/s] any PID reaches, and a PID reaching it.

    Parameters
    ----------
    model : LoopModel
        The loop; a digital one is taken as its continuous surrogate
        (:meth:`~aqm_tuner.linear_model.LoopModel.characteristic_parts`).

    Returns
    -------
    MaxDecay

    Raises
    ------
    ValueError
        When the search finds no PID that stabilises the loop.

    Notes
    -----
    With three gains, chi can have a real root s0 of multiplicity four:
    chi^(k)(s0) = 0 for k = 0..3 are four equations, linear in (r0, r1, r2 - R0),
    solvable exactly where the 4x4 determinant of [A0, A1, A2, F] and their first
    three derivatives vanishes: a one-dimensional root problem in s0.  When the
    quadruple root is dominant (no other root right of it, the multiplicity-
    induced-dominancy property of such quasi-polynomials), sigma = -s0.
    """
    parts = model.characteristic_parts()
    h = model.total_delay
    R0 = model.op.R0
    s = -np.geomspace(1e-3 / h, 30.0 / h, 240)[::-1]          # from -30/h up to -1e-3/h
    d = _quadruple_det(parts, s)
    k = np.nonzero(np.signbit(d[1:]) != np.signbit(d[:-1]))[0]
    roots = refine_roots(lambda x: _quadruple_det(parts, x), s[k], s[k + 1], d[k], d[k + 1])
    candidates, screened = [], []
    for s0 in np.sort(np.atleast_1d(roots)):
        x = _multiple_root_gains(parts, s0, 4, R0)
        if x is None or not x[0] > 0:
            continue
        # cheap screen: collocation eigenvalues clearly right of s0 mean it is not dominant
        approx = _collocation_roots(model, x)
        if np.any(approx.real > s0 + 0.05 * abs(s0)):
            screened.append(float(s0))
            continue
        if _dominant(model, x, s0):
            candidates.append((float(-s0), x))
    if candidates:
        sigma, x = max(candidates, key=lambda t: t[0])
        return MaxDecay(sigma=sigma, r=NormalisedGains.of(x), method="quadruple root")
    for s_q in sorted(screened):
        found = _triple_and_pair(model, parts, s_q, R0)
        if found is not None:
            return found
    return _search_max_decay(model)


def _multiple_root_gains(parts, s0: float, multiplicity: int, R0: float):
    """Gains (r0, r1, r2) making s0 a root of multiplicity 3 (and 4 when s0 solves
    the determinant condition), or None where the 3x3 system is singular or, for
    multiplicity 4, the fourth equation does not hold."""
    M = _derivative_matrix(parts, np.array([float(s0)]))[0]
    try:
        g = np.linalg.solve(M[:3, :3], -M[:3, 3])
    except np.linalg.LinAlgError:
        return None
    if multiplicity == 4:
        resid = M[3, :3] @ g + M[3, 3]
        if not abs(resid) <= 1e-6 * (np.abs(M[3, :3]) @ np.abs(g) + abs(M[3, 3])):
            return None                       # a pole of the 3x3 solution, not a root
    return np.array([g[0], g[1], g[2] + R0])


def _dominant(model: LoopModel, x, s0: float) -> bool:
    """No characteristic root right of Re s = s0 + 1e-2 |s0| (argument principle)."""
    eps = 1e-2 * abs(s0)
    try:
        return bool(shifted_counts(model, x, -(s0 + eps))[0] == 0)
    except ValueError:                  # too far left to bound the count: not a candidate
        return False


def _triple_and_pair(model: LoopModel, parts, s_q: float, R0: float):
    """The PID with a triple real root at s0 and a complex pair on the same line Re s = s0.

    Along the family of gains with a triple root at s0, the other roots' abscissa
    a(s0) is right of s0 at the (not dominant) quadruple root s_q; the configuration
    is the root of a(s0) - s0 between s_q and 0, found by bisection.
    """
    def gap(s0):
        x = _multiple_root_gains(parts, s0, 3, R0)
        if x is None or not x[0] > 0:
            return math.nan, x
        ev = _collocation_roots(model, x)
        order = np.argsort(np.abs(ev - s0))
        others = ev[order[3:]]
        return float(np.max(others.real) - s0), x

    lo, (g_lo, _) = s_q, gap(s_q)
    if not g_lo > 0:
        return None
    hi = None
    for f in (0.9, 0.8, 0.65, 0.5, 0.3, 0.1):
        g, _ = gap(f * s_q)
        if g < 0:
            hi = f * s_q
            break
        if g > 0:
            lo = f * s_q
    if hi is None:
        return None
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        g, _ = gap(mid)
        if not math.isfinite(g):
            return None
        if g > 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * abs(mid):
            break
    _, x = gap(hi)
    if x is None or not _dominant(model, x, hi):
        return None
    return MaxDecay(sigma=float(-hi), r=NormalisedGains.of(x), method="triple root and a pair")


def _search_max_decay(model: LoopModel) -> MaxDecay:
    """Fallback: minimise the spectral abscissa (Nelder-Mead from the stable set's centre)."""
    from scipy.optimize import minimize

    from .roots import QuasiPolynomial, rightmost_roots
    from .stability import r1_range

    rr = r1_range(model)
    if not rr.found:
        raise ValueError("no PID stabilises this loop: no decay rate is reachable")
    r1 = 0.5 * (rr.low + rr.high)
    sl = ideal_slice(model, r1) if model.ideal else region(model, r1)
    c = sl.cells[0].mean(axis=0)

    def alpha(x):
        roots = rightmost_roots(QuasiPolynomial.from_terms(model.quasi_polynomial(*x)), count=4)
        return float(np.max(roots.real))

    res = minimize(alpha, np.array([c[1], r1, c[0]]), method="Nelder-Mead",
                   options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 2000})
    return MaxDecay(sigma=-float(res.fun), r=NormalisedGains.of(res.x), method="search")
