"""D-decomposition of the PID parameter space and the Nyquist (argument-principle) count.

For a fixed ``r1 = K Kp`` the closed loop has a root at ``s = j w`` exactly when

    E(w) = K/P_loop(jw) + r1 + r0 I(w) + (r2 - R0) Dd(w) = 0,

two real equations, linear in ``(r0, r2)`` (docs/tuning.md, "D-decomposition").

* Continuous PID without filter (``LoopModel.ideal``): ``I = 1/(jw)``,
  ``Dd = jw`` are imaginary, the 2x2 determinant vanishes identically and the
  real part gives one equation in w alone,

      g(w) = Re(D(jw) exp(jw (R0 + tau))) + r1 = 0,

  whose positive roots w_i each give the straight line
  ``r0 = w_i^2 r2 + w_i Im(D(jw_i) exp(jw_i (R0 + tau))) - w_i^2 R0``.
  With ``r0 = 0`` (a root at s = 0) these are all the boundaries: the
  quasi-polynomial is retarded, so no root enters from infinity.  By
  Pontryagin's interlacing theorem a stable point satisfies
  ``(-1)^i Re G(j w_i) > 0`` for every i, so the stable set of the slice is
  contained in one convex polygon: the intersection of those half planes.  It is
  computed exactly (:func:`ideal_slice`) and then *tested* (it is stable or the
  slice has no stable point) at its centroid by :func:`decide_unstable`: the
  Nyquist count, with the spectral roots as referee when it is undecided.
* Filtered or digital PID: the determinant is not zero, each w gives one point
  and the boundary is a curve; the cells are the faces of the arrangement of
  that curve, r0 = 0 and a bounding box, each classified the same way
  (:func:`curve_slice`).

Truncation (docs/tuning.md, "Truncation"): in a box with |r0| <= M0 and
|r2 - R0| <= M2 no boundary point exists at any w > Omega, where Omega is the
larger root of ``b w^2 - (R0 + M2) w - (2 + |r1| + c_I M0) = 0`` (at least 1),
so the cells computed from the frequencies up to Omega are cells of the full
arrangement.

The Nyquist count (:func:`nyquist_counts`) is the argument principle applied to
``iota(w) (1 + L(jw))`` with ``iota = 1/I`` (cancels the integrator): the
number of closed-loop roots in Re s > 0 (continuous loop) or outside the unit
circle (digital loop, the band up to pi/T) is ``(theta_end - Delta) / pi``,
Delta the unwrapped phase change, theta_end = pi/2 (continuous) or 0 (digital).
The plant has no poles in Re s >= 0 for any network (proof in docs/tuning.md),
so no open-loop term appears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .freq import FrequencyData, band_grid, frequency_grid, unity_gain_end
from .geometry import (clip_halfplane, faces_of_segments, interior_point, polygon_area,
                       polygon_centroid)
from .linear_model import LoopModel
from .numerics import golden_min, refine_roots, sign_brackets, unwrapped_phase_change
from .roots import QuasiPolynomial, rightmost_roots

__all__ = [
    "RegionSlice",
    "R1Range",
    "g_function",
    "line_coefficients",
    "crossing_frequencies",
    "truncation_frequency",
    "ideal_slice",
    "ideal_slices",
    "level_function",
    "curve_slice",
    "arrangement_cells",
    "region",
    "nyquist_counts",
    "decide_unstable",
    "StabilityGuard",
    "r1_range",
    "r1_range_scan",
    "ideal_companion",
]

_BIG = 1e8


# ---------------------------------------------------------------------------
# the ideal case: g(w) and the lines
# ---------------------------------------------------------------------------
def g_function(model: LoopModel, r1: float, omega):
    """g(w) = Re(K / P_loop(jw)) + r1: its roots are the crossing frequencies (ideal PID).

    Parameters
    ----------
    model : LoopModel
    r1 : float
    omega : float or ndarray
        [rad/s].

    Returns
    -------
    ndarray
    """
    return model.inverse_loop_plant(omega).real + r1


def line_coefficients(model: LoopModel, omega):
    """The boundary line r0 = slope r2 + intercept of a crossing frequency (ideal PID).

    Parameters
    ----------
    model : LoopModel
    omega : float or ndarray
        Crossing frequencies [rad/s].

    Returns
    -------
    (slope, intercept) : ndarrays
    """
    w = np.asarray(omega, dtype=float)
    kq = model.inverse_loop_plant(w)
    return w * w, w * kq.imag - w * w * model.op.R0


def crossing_frequencies(model: LoopModel, r1: float, omega_max: float) -> np.ndarray:
    """Positive roots of g(w) on (0, omega_max], ascending (ideal PID).

    Parameters
    ----------
    model : LoopModel
    r1 : float
    omega_max : float
        [rad/s].

    Returns
    -------
    ndarray
        [rad/s].
    """
    if not model.ideal:
        raise ValueError("crossing frequencies as roots of g(w) exist for the continuous "
                         "PID without derivative filter only")
    h = model.total_delay
    w = frequency_grid(model, omega_max, per_period=48, n_log=80, omega_low=1e-9 / h)

    def f(x):
        return g_function(model, r1, x)

    lo, hi, flo, fhi = sign_brackets(f, w)
    roots = refine_roots(f, lo, hi, flo, fhi)
    return np.sort(roots[(roots > 0) & (roots <= omega_max)])


def truncation_frequency(model: LoopModel, r1: float, box) -> float:
    """Omega: no boundary point (line or curve) at any w > Omega lies in ``box``.

    Parameters
    ----------
    model : LoopModel
    r1 : float
    box : tuple
        ``(r2_lo, r2_hi, r0_lo, r0_hi)``.

    Returns
    -------
    float
        [rad/s], at least 1.  Proof in docs/tuning.md, section 5: at a boundary
        point |K/P_loop + r1| = |r0 I + (r2 - R0) Dd| <= c_I M0 / w + M2 w, while
        |K/P_loop| = |D(jw)| >= b w^2 - 2 - R0 w.
    """
    r2_lo, r2_hi, r0_lo, r0_hi = box
    M0 = max(abs(r0_lo), abs(r0_hi))
    M2 = max(abs(r2_lo - model.op.R0), abs(r2_hi - model.op.R0))
    cI = 1.0 if model.sample_period == 0 else math.pi / 2
    beta = model.op.R0 + M2
    gamma = 2.0 + abs(r1) + cI * M0
    b = model.b
    return max(1.0, (beta + math.sqrt(beta * beta + 4.0 * b * gamma)) / (2.0 * b))


# ---------------------------------------------------------------------------
# region slices
# ---------------------------------------------------------------------------
@dataclass
class RegionSlice:
    """The stable set in the (r2, r0) plane for one r1 (all coordinates dimensionless).

    Attributes
    ----------
    r1 : float
        The slice r1 = K Kp.
    kind : str
        "lines" (continuous PID without filter: straight boundaries) or "curves".
    cells : list of ndarray
        Stable polygons, (n, 2) arrays of [r2, r0] vertices, counter-clockwise
        (at most one for the ideal PID).
    omegas : list
        Ideal: all crossing frequencies up to ``omega_max`` [rad/s]; curves: the
        [w_lo, w_hi] intervals of the boundary pieces that bound a stable cell.
    omega_max : float
        The truncation frequency Omega [rad/s]: no boundary of a higher frequency
        meets the cells.
    lines : list of tuple
        Ideal: (w [rad/s], slope, intercept) of each line r0 = slope r2 + intercept.
    edge_omegas : list of float
        Ideal: the frequencies of the lines that carry an edge of the cell.
    box : tuple
        (r2_lo, r2_hi, r0_lo, r0_hi): the cell's bounding box (ideal) or the
        box searched (curves).
    reason : str
        Why the slice is empty (or that a cell touches the box).
    unstable_counts : list of int
        Unstable-root counts of the candidate cells that were refused.
    curve : ndarray or None
        Curves: the sampled boundary, rows [r2, r0, w].
    sigma : float
        The decay rate [1/s] of a decay slice (every root left of Re s = -sigma);
        0 for the plain stable region.
    """

    r1: float
    kind: str
    cells: list = field(default_factory=list)
    omegas: list = field(default_factory=list)
    omega_max: float = 0.0
    lines: list = field(default_factory=list)
    edge_omegas: list = field(default_factory=list)
    box: tuple = ()
    reason: str = ""
    unstable_counts: list = field(default_factory=list)
    curve: np.ndarray | None = None
    sigma: float = 0.0

    @property
    def stable(self) -> bool:
        """True when the slice has a stable cell."""
        return bool(self.cells)

    def to_dict(self) -> dict:
        """JSON-ready dict (``aqm region --json``)."""
        out = {
            "r1": self.r1,
            "kind": self.kind,
            "stable": self.stable,
            "cells": [[[float(x), float(y)] for x, y in c] for c in self.cells],
            "crossing_frequencies": [
                (float(w) if np.ndim(w) == 0 else [float(w[0]), float(w[1])]) for w in self.omegas],
            "omega_max": self.omega_max,
        }
        if self.kind == "lines":
            out["lines"] = [{"omega": float(w), "slope": float(m), "intercept": float(c)}
                            for w, m, c in self.lines]
            out["edge_frequencies"] = [float(w) for w in self.edge_omegas]
        if self.sigma:
            out["decay"] = self.sigma
        if self.reason:
            out["reason"] = self.reason
        return out


@dataclass(frozen=True)
class R1Range:
    """The interval(s) of r1 = K Kp (dimensionless) with a stable cell (:func:`r1_range`).

    Attributes
    ----------
    intervals : tuple of (float, float)
        The stabilising r1 intervals, ascending (empty: no PID stabilises).
    slices : dict
        {r1: RegionSlice} of the slices computed for the model itself.
    """

    intervals: tuple
    slices: dict = field(default_factory=dict)

    @property
    def found(self) -> bool:
        """True when some r1 has a stable cell."""
        return bool(self.intervals)

    @property
    def low(self) -> float:
        """Lower end of the first interval."""
        return self.intervals[0][0]

    @property
    def high(self) -> float:
        """Upper end of the last interval."""
        return self.intervals[-1][1]


def _bbox(poly: np.ndarray):
    return (float(poly[:, 0].min()), float(poly[:, 0].max()),
            float(poly[:, 1].min()), float(poly[:, 1].max()))


def _polish_vertices(poly: np.ndarray, slopes, intercepts) -> np.ndarray:
    """Recompute each vertex as the exact intersection of the two boundaries nearest to it.

    Clipping a huge initial box leaves rounding errors of order 1e-16 * box size;
    boundaries: the lines r0 = m r2 + c and r0 = 0.  (All vertices at once.)
    """
    A = np.column_stack([-np.append(slopes, 0.0), np.ones(len(slopes) + 1)])   # -m r2 + r0
    rhs = np.append(intercepts, 0.0)
    norm = np.hypot(A[:, 0], A[:, 1])
    res = np.abs(poly @ A.T - rhs[None, :]) / norm[None, :]           # (vertices, lines)
    two = np.argsort(res, axis=1)[:, :2]
    i, j = two[:, 0], two[:, 1]
    a1, b1, c1 = A[i, 0], A[i, 1], rhs[i]
    a2, b2, c2 = A[j, 0], A[j, 1], rhs[j]
    det = a1 * b2 - a2 * b1
    ok = np.abs(det) > 1e-14 * norm[i] * norm[j]
    out = poly.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (c1 * b2 - c2 * b1) / det
        y = (a1 * c2 - a2 * c1) / det
    out[ok, 0], out[ok, 1] = x[ok], y[ok]
    return out


def level_function(model: LoopModel, omega):
    """lambda(w): the r1 at which the boundary point of frequency w lies on r0 = 0.

    Parameters
    ----------
    model : LoopModel
    omega : float or ndarray
        [rad/s].

    Returns
    -------
    ndarray

    Notes
    -----

    For the ideal PID the level curve -Re(K / P_loop(jw)) (g(w) = r1 - lambda(w));
    for a filtered/digital PID -Re(kq) + Im(kq) Re(Dd) / Im(Dd) with kq = K / P_loop
    (r0 of the curve point is 0 exactly there).  The stabilising r1 end at the first
    maximum of lambda (docs/tuning.md, section 4).
    """
    w = np.asarray(omega, dtype=float)
    kq = model.inverse_loop_plant(w)
    if model.ideal:
        return -kq.real
    Dd = model.derivative(w)
    return -kq.real + kq.imag * Dd.real / Dd.imag


def _crossings_many(model: LoopModel, r1s, omega_max: float):
    """The crossing frequencies (roots of g = r1 - lambda on (0, omega_max]) of several
    slices of the ideal PID at once: one level-curve grid, one vectorised refinement."""
    h = model.total_delay
    w = frequency_grid(model, omega_max, per_period=48, n_log=80, omega_low=1e-9 / h)
    lev = level_function(model, w)
    parts = []
    for r1 in r1s:
        lo, hi, flo, fhi = sign_brackets(lambda x, r1=r1: r1 - level_function(model, x), w,
                                         values=r1 - lev)
        parts.append((lo, hi, flo, fhi))
    owner = np.concatenate([np.full(len(p[0]), i) for i, p in enumerate(parts)]) \
        if parts else np.zeros(0, int)
    r1v = np.asarray(r1s, float)[owner.astype(int)] if owner.size else np.zeros(0)
    cat = [np.concatenate([p[k] for p in parts]) for k in range(4)] if parts else [np.zeros(0)] * 4
    roots = refine_roots(lambda x: r1v - level_function(model, x), *cat)
    out = []
    for i in range(len(r1s)):
        r = roots[owner == i] if roots.size else np.zeros(0)
        out.append(np.sort(r[(r > 0) & (r <= omega_max)]))
    return out


def ideal_slice(model: LoopModel, r1: float, check: bool = True) -> RegionSlice:
    """The exact stable polygon for the continuous PID (lines) at this r1.

    Parameters
    ----------
    model : LoopModel
        The continuous PID without derivative filter (``model.ideal``).
    r1 : float
    check : bool
        Decide stability of the candidate polygon by the Nyquist count at its
        centroid (otherwise the candidate is returned unchecked).

    Returns
    -------
    RegionSlice
    """
    return ideal_slices(model, [r1], check=check)[0]


def ideal_slices(model: LoopModel, r1s, check: bool = True) -> list:
    """:func:`ideal_slice` of several r1 at once (one level-curve grid, one Nyquist batch).

    Parameters
    ----------
    model : LoopModel
    r1s : sequence of float
    check : bool

    Returns
    -------
    list of RegionSlice
    """
    if not model.ideal:
        raise ValueError("ideal_slice needs the continuous PID without derivative filter")
    r1s = [float(r) for r in r1s]
    outs = [RegionSlice(r1=r1, kind="lines") for r1 in r1s]
    h = model.total_delay
    todo = {}
    for i, r1 in enumerate(r1s):
        if not r1 > -2.0:
            outs[i].reason = ("r1 = K Kp must be > -2: Pontryagin's condition at w = 0 "
                              "(Kp > -1/P(0)) fails")
        else:
            todo[i] = 4.0 * math.pi / h             # the frequency range needed so far
    done = {}
    for _ in range(30):
        if not todo:
            break
        idx = list(todo)
        omega_cur = max(todo.values())
        crossings = _crossings_many(model, [r1s[i] for i in idx], omega_cur)
        nxt = {}
        for i, omegas in zip(idx, crossings):
            r1 = r1s[i]
            poly = np.array([[-_BIG, 0.0], [_BIG, 0.0], [_BIG, _BIG], [-_BIG, _BIG]])
            slopes, intercepts = line_coefficients(model, omegas)
            for k, (m, c) in enumerate(zip(slopes, intercepts), start=1):
                sg = -1.0 if k % 2 else 1.0
                poly = clip_halfplane(poly, -sg * m, sg, -sg * c)
                if len(poly) == 0:
                    break
            out = outs[i]
            if len(poly) < 3 or polygon_area(poly) <= 0:
                out.reason = ("empty: the alternation conditions (-1)^i Re G(j w_i) > 0 of "
                              "Pontryagin's theorem have no common solution")
                out.omegas = list(omegas)
                out.omega_max = omega_cur
                out.lines = list(zip(omegas, slopes, intercepts))
                continue
            if np.max(np.abs(poly)) >= 0.5 * _BIG:
                if 2.0 * omega_cur > 1e6 / h:     # not bounded yet: more lines
                    out.reason = "the stable set is unbounded (no crossing frequencies)"
                else:
                    nxt[i] = 2.0 * omega_cur
                continue
            needed = truncation_frequency(model, r1, _bbox(poly))
            if needed > omega_cur:
                nxt[i] = needed
                continue
            done[i] = (poly, omegas, slopes, intercepts, needed)
        todo = nxt
    for i, (poly, omegas, slopes, intercepts, needed) in done.items():
        out = outs[i]
        keep = omegas <= needed
        omegas = omegas[keep]
        slopes, intercepts = slopes[keep], intercepts[keep]
        poly = _polish_vertices(poly, slopes, intercepts)
        out.omegas = list(map(float, omegas))
        out.omega_max = float(needed)
        out.lines = list(zip(map(float, omegas), map(float, slopes), map(float, intercepts)))
        out.box = _bbox(poly)
        # which lines carry an edge of the polygon
        edge = []
        scale = 1.0 + np.max(np.abs(poly))
        for w, m, c in zip(omegas, slopes, intercepts):
            res = np.abs(poly[:, 1] - m * poly[:, 0] - c) / math.sqrt(1 + m * m)
            if np.count_nonzero(res < 1e-9 * scale) >= 2:
                edge.append(float(w))
        out.edge_omegas = edge
        out.cells = [poly]
    if check and done:
        ids = list(done)
        C = np.array([polygon_centroid(outs[i].cells[0]) for i in ids])
        z = decide_unstable(model, np.column_stack([C[:, 1], [r1s[i] for i in ids], C[:, 0]]))
        for i, zi in zip(ids, z):
            if zi != 0:
                outs[i].cells = []
                outs[i].unstable_counts = [int(zi)]
                outs[i].reason = (f"the only candidate cell has {int(zi)} closed-loop roots in "
                                  f"the right half plane (Nyquist count at its centroid)")
    return outs


def ideal_companion(model: LoopModel) -> LoopModel:
    """The same network and loop delay tau with the continuous ideal PID.

    Parameters
    ----------
    model : LoopModel
        Any loop: digital, with a latency or with a derivative filter.

    Returns
    -------
    LoopModel
        ``sample_period = 0``, no derivative filter, ``latency = model.tau`` (the
        calibrated extra delay included; the gain factor kept).
    """
    return replace(model, sample_period=0.0, derivative_filter_tc=0.0, latency=model.tau,
                   extra_delay=0.0)


def _solve_curve(model: LoopModel, r1: float, w: np.ndarray):
    """Boundary points (r2, r0) and the determinant at frequencies w (non-ideal PID)."""
    kq = model.inverse_loop_plant(w)
    I = model.integral(w)
    Dd = model.derivative(w)
    det = I.real * Dd.imag - I.imag * Dd.real
    rr = kq.real + r1
    with np.errstate(divide="ignore", invalid="ignore"):
        r0 = (-rr * Dd.imag + kq.imag * Dd.real) / det
        r2p = (-kq.imag * I.real + rr * I.imag) / det
    return r2p + model.op.R0, r0, det


def curve_slice(model: LoopModel, r1: float, box, *, seg_tol: float = 4e-3,
                max_points: int = 60000) -> RegionSlice:
    """Stable cells for a filtered or digital PID at this r1, inside ``box``.

    Parameters
    ----------
    model : LoopModel
        A filtered or digital PID (``not model.ideal``).
    r1 : float
    box : tuple
        ``(r2_lo, r2_hi, 0, r0_hi)``.
    seg_tol : float
        Longest boundary segment inside the box, relative to its size.
    max_points : int
        Cap of the adaptive sampling.

    Returns
    -------
    RegionSlice
        The boundary curve is sampled on (0, min(Omega, pi/T)] adaptively, the
        faces of the arrangement {curve, r0 = 0, box} are classified by
        :func:`decide_unstable`, and the stable faces returned.  When a stable
        face touches the box's sides or top, ``reason`` says so (the caller
        enlarges the box).
    """
    out = RegionSlice(r1=float(r1), kind="curves", box=tuple(box))
    if not r1 > -2.0:
        out.reason = "r1 = K Kp must be > -2 (Kp > -1/P(0))"
        return out
    omega_top = min(truncation_frequency(model, r1, box), model.omega_nyquist)
    return arrangement_cells(
        out, lambda w: _solve_curve(model, r1, w), model, omega_top, box,
        classify=lambda X: decide_unstable(model, X), seg_tol=seg_tol, max_points=max_points,
        band_end=model.omega_nyquist)


def arrangement_cells(out: RegionSlice, solve, model: LoopModel, omega_top: float, box, *,
                      classify, seg_tol: float = 4e-3, max_points: int = 60000,
                      band_end: float = math.inf, lines=(), reflect_start: bool = False
                      ) -> RegionSlice:
    """The classified faces of {boundary curve, r0 = 0, extra lines, box} (fills ``out``).

    Parameters
    ----------
    out : RegionSlice
        Receives the cells, the sampled curve, ``omega_max`` and ``omegas``.
    solve : callable
        ``solve(w) -> (r2, r0, det)``: the boundary point of frequency w [rad/s]
        and the determinant of its 2x2 system (a sign change of det splits the curve).
    model : LoopModel
        Sets the frequency grid (delay and band).
    omega_top : float
        Highest frequency of the curve [rad/s] (a truncation bound).
    box : tuple
        ``(r2_lo, r2_hi, r0_lo, r0_hi)``.
    classify : callable
        Rows (r0, r1, r2) of interior points -> counts (0: the face is a cell).
    lines : sequence of ((r2, r0), (r2, r0))
        Extra straight boundaries (e.g. the real-root line of a decay slice).
    reflect_start : bool
        The curve's limit at w -> 0 lies on one of ``lines`` (the real-root line
        of a decay slice: the curve is even in w); the curve is continued by its
        reflection through that point, so that it crosses the line there instead
        of ending on it.
    """
    r2_lo, r2_hi, r0_lo, r0_hi = box
    r1 = out.r1
    sx, sy = r2_hi - r2_lo, r0_hi - r0_lo
    out.omega_max = float(omega_top)
    h = model.total_delay
    w = frequency_grid(model, omega_top, per_period=64, n_log=60, omega_low=1e-7 / h)
    if omega_top >= band_end and w[-1] < omega_top:
        w = np.append(w, omega_top)

    def norm(w):
        r2, r0, det = solve(w)
        return np.column_stack([(r2 - r2_lo) / sx, (r0 - r0_lo) / sy]), det

    pts, det = norm(w)
    for _ in range(40):
        c = pts - 0.5
        cmp_ = c / (1.0 + np.abs(c))                # compactified: infinity at +-1
        jump = np.linalg.norm(np.diff(cmp_, axis=0), axis=1)
        seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        near = np.all(np.abs(c[:-1]) < 1.0, axis=1) | np.all(np.abs(c[1:]) < 1.0, axis=1)
        same = np.signbit(det[1:]) == np.signbit(det[:-1])
        bad = same & ((jump > 0.02) | (near & (seg_len > seg_tol)))
        bad &= np.isfinite(jump)
        k = np.nonzero(bad & (np.diff(w) > 1e-13 * w[1:]))[0]
        if k.size == 0 or w.size > max_points:
            break
        wm = 0.5 * (w[k] + w[k + 1])
        pm, dm = norm(wm)
        w = np.insert(w, k + 1, wm)
        pts = np.insert(pts, k + 1, pm, axis=0)
        det = np.insert(det, k + 1, dm)
    if reflect_start and np.all(np.isfinite(pts[0])):
        far = np.nonzero(np.linalg.norm(pts - pts[0], axis=1) > 1e-6)[0]
        if far.size:
            j = int(far[0])
            pts = np.vstack([2 * pts[0] - pts[j], pts[0], pts[j:]])
            w = np.concatenate([[-w[j]], [w[0]], w[j:]])
            det = np.concatenate([[det[j]], [det[0]], det[j:]])
    # split into pieces: at determinant sign changes, unresolved jumps, far-away segments
    c = pts - 0.5
    cmp_ = c / (1.0 + np.abs(c))
    jump = np.linalg.norm(np.diff(cmp_, axis=0), axis=1)
    same = np.signbit(det[1:]) == np.signbit(det[:-1])
    lo_ = np.minimum(pts[:-1], pts[1:])
    hi_ = np.maximum(pts[:-1], pts[1:])
    in_reach = np.all(hi_ > -0.25, axis=1) & np.all(lo_ < 1.25, axis=1)
    good = same & (jump <= 0.05) & in_reach & np.all(np.isfinite(pts[:-1]) & np.isfinite(pts[1:]),
                                                     axis=1)
    pieces, piece_w = [], []
    k = 0
    n = len(good)
    while k < n:
        if not good[k]:
            k += 1
            continue
        j = k
        while j < n and good[j]:
            j += 1
        pieces.append(pts[k:j + 1])
        piece_w.append(w[k:j + 1])
        k = j
    n_curve = len(pieces)
    for (a, b) in lines:
        pa = np.array([(a[0] - r2_lo) / sx, (a[1] - r0_lo) / sy])
        pb = np.array([(b[0] - r2_lo) / sx, (b[1] - r0_lo) / sy])
        pieces.append(np.vstack([pa, pb]))
    box_piece = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    faces, face_edges = faces_of_segments(pieces + [box_piece])
    inside, polys, edges = [], [], []
    for f, e in zip(faces, face_edges):
        p = interior_point(f)
        if 0.0 < p[0] < 1.0 and 0.0 < p[1] < 1.0:
            inside.append(p)
            polys.append(f)
            edges.append(e)
    out.curve = np.column_stack([pts[:, 0] * sx + r2_lo, pts[:, 1] * sy + r0_lo, w])
    if not polys:
        out.reason = "no cell"
        return out
    P = np.array(inside)
    X = np.column_stack([P[:, 1] * sy + r0_lo, np.full(len(P), r1), P[:, 0] * sx + r2_lo])
    z = classify(X)
    touches = False
    for zi, f, e in zip(z, polys, edges):
        if zi != 0:
            out.unstable_counts.append(int(zi))
            continue
        cell = np.column_stack([f[:, 0] * sx + r2_lo, f[:, 1] * sy + r0_lo])
        out.cells.append(cell)
        # w-intervals of the curve edges of this cell
        spans = {}
        for pid, sid in e:
            if pid >= n_curve:
                continue
            lo_w, hi_w = piece_w[pid][sid], piece_w[pid][sid + 1]
            a_, b_ = spans.get(pid, (math.inf, -math.inf))
            spans[pid] = (min(a_, lo_w), max(b_, hi_w))
        out.omegas.extend([list(v) for v in spans.values()])
        on_side = (np.abs(f[:, 0]) < 1e-9) | (np.abs(f[:, 0] - 1) < 1e-9) | (np.abs(f[:, 1] - 1) < 1e-9)
        if on_side.any():
            touches = True
    if touches:
        out.reason = "a stable cell touches the bounding box"
    return out


def region(model: LoopModel, r1: float, box=None, *, seg_tol: float = 4e-3) -> RegionSlice:
    """The stable set of the slice r1 (exact polygon for the ideal PID, curves otherwise).

    Parameters
    ----------
    model : LoopModel
    r1 : float
    box : tuple, optional
        For the filtered/digital PID: ``(r2_lo, r2_hi, 0, r0_hi)``; default the
        ideal companion's polygon (same network and loop delay) enlarged, and
        enlarged until no stable cell touches it.
    seg_tol : float
        Longest boundary segment inside the box, relative to its size.

    Returns
    -------
    RegionSlice
    """
    if model.ideal:
        return ideal_slice(model, r1)
    if box is None:
        box = _default_curve_box(model, r1)
        if box is None:
            out = RegionSlice(r1=float(r1), kind="curves")
            out.reason = "no stable cell (the ideal companion has none near this r1)"
            return out
    for _ in range(5):
        sl = curve_slice(model, r1, box, seg_tol=seg_tol)
        if sl.reason != "a stable cell touches the bounding box":
            return sl
        r2_lo, r2_hi, _, r0_hi = box
        wdt = r2_hi - r2_lo
        box = (r2_lo - wdt, r2_hi + wdt, 0.0, 2.0 * r0_hi)
    return sl


def _default_curve_box(model: LoopModel, r1: float):
    ideal = ideal_companion(model)
    polys = []
    for d in (0.0, 0.05, -0.05, 0.2, -0.2):
        sl = ideal_slice(ideal, r1 + d * (abs(r1) + 1), check=False)
        if sl.cells:
            polys.append(sl.cells[0])
        elif sl.box:
            polys.append(np.array([[sl.box[0], sl.box[2]], [sl.box[1], sl.box[3]]]))
        if polys and d == 0.0:
            break
    if not polys:
        return None
    allp = np.vstack(polys)
    x0, x1 = allp[:, 0].min(), allp[:, 0].max()
    y1 = allp[:, 1].max()
    wdt = max(x1 - x0, 1e-3)
    return (x0 - 0.5 * wdt, x1 + 0.5 * wdt, 0.0, 1.6 * y1)


# ---------------------------------------------------------------------------
# Nyquist count
# ---------------------------------------------------------------------------
def _phi(model: LoopModel, x, w: np.ndarray) -> np.ndarray:
    """iota(w) (1 + L(jw)) for one gain vector at frequencies w."""
    return (1.0 + model.loop(w, *x)) / model.integral(w)


def _phase_steps(model: LoopModel, X: np.ndarray, w: np.ndarray, fd=None):
    fd = FrequencyData.on(model, w) if fd is None else fd
    L = fd.loops(X)
    phi = (1.0 + L) / fd.integ[None, :]
    # w = 0: iota (1 + L) -> r0 Lhat(0) = r0 / D(0) = r0 / 2
    phi = np.concatenate([(X[:, 0] / 2.0).astype(complex)[:, None], phi], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        dphi = np.angle(phi[:, 1:] / phi[:, :-1])
    return dphi, L[:, -1], phi


def _refined_change(model: LoopModel, x, w0: np.ndarray, phi0: np.ndarray, depth: int = 4):
    """Total phase change of iota (1 + L) for one row over [0, w0[-1]], subdividing the
    intervals with large steps (the value at w = 0 is its limit r0 / 2); ``phi0``: the
    row's values at 0 and w0 (:func:`_phase_steps`), only the subdivisions are new."""
    r0 = x[0]

    def phi_at(ws):
        ws = np.asarray(ws, float)
        out = np.empty(ws.shape, complex)
        zero = ws == 0.0
        out[zero] = r0 / 2.0
        out[~zero] = _phi(model, x, ws[~zero])
        return out

    wfull = np.concatenate([[0.0], w0])
    return unwrapped_phase_change(phi_at, wfull, phi0, depth=depth)


def nyquist_counts(model: LoopModel, X, *, data: FrequencyData | None = None) -> np.ndarray:
    """Number of unstable closed-loop roots for each row (r0, r1, r2) of X; -1 if undecided.

    Parameters
    ----------
    model : LoopModel
    X : array_like, shape (n, 3) or (3,)
        Normalised gains, one point a row.
    data : FrequencyData, optional
        A precomputed grid (:class:`StabilityGuard`) whose end is beyond the
        unity-gain end of every row; computed here otherwise.

    Returns
    -------
    ndarray of int
        The counts; -1 where undecided.

    Notes
    -----
    Argument principle on iota(w) (1 + L(jw)) over w in [0, w_end] (continuous:
    w_end beyond which |L| < 1/2, the tail's phase change is then the wrapped
    end phase; digital: the band to pi/T).  Intervals where the phase steps by
    more than pi/3 are subdivided (a few levels); a row on a boundary (r0 = 0,
    or 1 + L = 0) or still unresolved gives -1.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    digital = model.sample_period > 0
    if data is None:
        R0 = model.op.R0
        w_end = unity_gain_end(model, float(np.max(np.abs(X[:, 0]))),
                               float(np.max(np.abs(X[:, 1]))), float(np.max(np.abs(X[:, 2] - R0))))
        # beyond w_end |L| < 1/2: arg(1 + L) stays within pi/6 of 0, so a coarse grid
        # to the band end pi/T (digital) keeps every phase step below pi
        w = band_grid(model, w_end, per_period=24, n_log=48)
    else:
        w = data.omega
    dphi, L_end, phi = _phase_steps(model, X, w, data)
    delta = dphi.sum(axis=1)
    rough = ~np.all(np.abs(dphi) < np.pi / 3, axis=1)
    for i in np.nonzero(rough & (X[:, 0] != 0))[0]:
        delta[i] = _refined_change(model, X[i], w, phi[i])
    theta_end = 0.0 if digital else np.pi / 2
    if not digital:
        delta = delta - np.angle(1.0 + L_end)     # tail: |L| < 1/2, arg(1 + L) returns to 0
    z = (theta_end - delta) / np.pi
    zr = np.round(z)
    ok = np.isfinite(z) & (np.abs(z - zr) < 0.2) & (zr >= 0) & (X[:, 0] != 0)
    return np.where(ok, zr, -1).astype(int)


def decide_unstable(model: LoopModel, X, *, data: FrequencyData | None = None) -> np.ndarray:
    """Unstable-root counts for rows of X: the Nyquist count, with the spectral method as referee.

    Parameters
    ----------
    model, X, data
        As :func:`nyquist_counts`.

    Returns
    -------
    ndarray of int
        0: stable; -1: undecided (digital).

    Notes
    -----

    Where the Nyquist count is undecided (a root extremely close to the
    imaginary axis makes the phase jump between grid points) and the loop is
    continuous, the rightmost roots computed by spectral collocation + Newton
    decide (their real parts are accurate to ~1e-12 however close to the
    axis).  Undecided digital cases count as unstable (-1).
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    z = nyquist_counts(model, X, data=data)
    if model.sample_period == 0:
        for i in np.nonzero(z < 0)[0]:
            r0, r1, r2 = X[i]
            if r0 <= 0:
                continue
            roots = rightmost_roots(QuasiPolynomial.from_terms(model.quasi_polynomial(r0, r1, r2)),
                                    count=8)
            unstable = roots[roots.real >= 0]
            z[i] = int(np.sum(np.where(unstable.imag > 0, 2, 1)))
    return z


class StabilityGuard:
    """:func:`decide_unstable` with the frequency grid computed once for a box of gains.

    The design's local search tests one point per step; the grid (and the
    loop's responses on it) for the box |r0| <= r0max, |r1| <= r1max,
    |r2 - R0| <= r2pmax serves every point inside, so a test costs one
    broadcast multiply; points outside fall back to :func:`decide_unstable`.
    """

    def __init__(self, model: LoopModel, r0max: float, r1max: float, r2pmax: float):
        self.model = model
        self.box = (float(r0max), float(r1max), float(r2pmax))
        w_end = unity_gain_end(model, *self.box)
        self.data = FrequencyData.on(model, band_grid(model, w_end, per_period=24, n_log=48))

    def unstable(self, X) -> np.ndarray:
        """Unstable-root counts of the rows of X (0: stable)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        R0 = self.model.op.R0
        inside = (np.all(np.abs(X[:, 0]) <= self.box[0]) and np.all(np.abs(X[:, 1]) <= self.box[1])
                  and np.all(np.abs(X[:, 2] - R0) <= self.box[2]))
        return decide_unstable(self.model, X, data=self.data if inside else None)

    def stable(self, x) -> bool:
        """True when the point (r0, r1, r2) is stable."""
        return bool(self.unstable(np.asarray(x, float)[None, :])[0] == 0)


# ---------------------------------------------------------------------------
# the range of r1
# ---------------------------------------------------------------------------
def r1_range(model: LoopModel, *, tol: float | None = None, scan: int = 32) -> R1Range:
    """The r1 interval(s) with a stable cell.

    Parameters
    ----------
    model : LoopModel
    tol : float, optional
        Tolerance of the scan-and-bisection fallback (relative to 1 + |r1|;
        default 1e-6 ideal, 1e-4 curves).
    scan : int
        Points of that fallback's scan.

    Returns
    -------
    R1Range

    Notes
    -----
    The ends follow from one-dimensional problems (docs/tuning.md, section 4):
    r1 > -2 is necessary (Pontryagin at w = 0) and approached as r0 -> 0; at the
    upper end the cell shrinks to the point where the boundary touches r0 = 0,
    the first maximum of :func:`level_function` (for the ideal PID beyond it Im G
    lacks two real zeros: no stable point).  The interval is accepted when the
    level curve has the shape this needs (lambda(0+) = -2, its later minima below
    -2 and maxima above the first one on the band checked) and a stable point is
    verified just inside each end.  For the ideal PID the cell can also close
    just before that maximum (its edge on r0 = 0 shrinks to a point where two
    lines meet r0 = 0 together); then the end is bisected on slices between the
    middle of the range and the maximum.  Otherwise :func:`r1_range_scan` (a scan
    from -2 upwards with bisection of each end) decides.
    """
    found = _r1_range_level(model)
    if found is not None:
        return found
    return r1_range_scan(model, tol=tol, scan=scan)


def _r1_range_level(model: LoopModel) -> R1Range | None:
    h = model.total_delay
    w = frequency_grid(model, 12.0 * math.pi / h, per_period=48, n_log=40, omega_low=1e-7 / h)
    if model.sample_period > 0:
        w = w[w < model.omega_nyquist]
    lev = level_function(model, w)
    if not (np.all(np.isfinite(lev)) and abs(lev[0] + 2.0) < 1e-6):
        return None
    kmax = np.nonzero((lev[1:-1] > lev[:-2]) & (lev[1:-1] >= lev[2:]))[0] + 1
    kmin = np.nonzero((lev[1:-1] < lev[:-2]) & (lev[1:-1] <= lev[2:]))[0] + 1
    if kmax.size == 0:
        return None
    k = int(kmax[0])
    wx, fx = golden_min(lambda x: -level_function(model, x), w[k - 1], w[k + 1], iterations=80)
    hi = float(-fx)
    # the shape the argument needs: later minima below -2, later maxima above the first
    if not (hi > -2.0 and np.all(lev[kmin[kmin > k]] < -2.0) and np.all(lev[kmax[1:]] > hi)):
        return None
    slices: dict[float, RegionSlice] = {}
    lo_in, hi_in = -2.0 + 1e-6 * 3.0, hi - 1e-6 * (1.0 + abs(hi))
    if model.ideal:
        mid = 0.5 * (-2.0 + hi)
        for r1, sl in zip((lo_in, mid, hi_in), ideal_slices(model, [lo_in, mid, hi_in])):
            slices[r1] = sl
        if not (slices[lo_in].stable and slices[mid].stable):
            return None
        if not slices[hi_in].stable:
            # the cell closed before the boundary touched r0 = 0 (its edge on r0 = 0 between
            # two lines shrank to a point first): bisect the stable slice between mid and hi
            a, b = mid, hi_in
            while b - a > 1e-6 * (1.0 + abs(b)):
                m = 0.5 * (a + b)
                sl = ideal_slices(model, [m])[0]
                slices[m] = sl
                if sl.stable:
                    a = m
                else:
                    b = m
            hi = a
    else:
        # a point just inside each end: the ideal companion's centroid near -2, the arch
        # of the boundary over r0 = 0 at the first maximum of lambda near the top
        comp = ideal_slices(ideal_companion(model), [lo_in])[0]
        if not comp.cells:
            return None
        c = polygon_centroid(comp.cells[0])
        r2a, r0a, _ = _solve_curve(model, hi_in, np.array([float(wx)]))
        X = np.array([[c[1], lo_in, c[0]], [0.5 * r0a[0], hi_in, r2a[0]]])
        if not (r0a[0] > 0 and np.all(decide_unstable(model, X) == 0)):
            return None
    return R1Range(((-2.0, hi),), slices)


def r1_range_scan(model: LoopModel, *, tol: float | None = None, scan: int = 32) -> R1Range:
    """The r1 interval(s) with a stable cell by a scan and bisection of region slices.

    r1 > -2 is necessary (Pontryagin at w = 0).  A scan from -2 upwards
    (extended while its top is still stabilisable) finds the intervals; each
    end is bisected to ``tol`` (relative to 1 + |r1|; default 1e-6 for the ideal
    PID, 1e-4 for curves).  For a filtered/digital PID the scan uses the ideal
    companion (same network and loop delay; cheap exact polygons) and only the
    bisection, with brackets widened until they hold, uses the curve slices.
    The reference for :func:`r1_range` (and its fallback).

    Returns
    -------
    R1Range
    """
    h = model.total_delay
    top = 2.0 + 3.0 * (model.b / h ** 2 + model.a / h + 2.0)
    if tol is None:
        tol = 1e-6 if model.ideal else 1e-4
    slices: dict[float, RegionSlice] = {}
    scout = model if model.ideal else ideal_companion(model)
    scout_slices: dict[float, RegionSlice] = {}
    seg_tol = 2e-2

    def has(r1: float) -> bool:
        r1 = float(r1)
        if r1 <= -2.0:
            return False
        if r1 not in slices:
            slices[r1] = (ideal_slice(model, r1) if model.ideal
                          else region(model, r1, seg_tol=seg_tol))
        return slices[r1].stable

    def scout_has(r1: float) -> bool:
        if model.ideal:
            return has(r1)
        if r1 not in scout_slices:
            scout_slices[r1] = ideal_slice(scout, r1)
        return scout_slices[r1].stable

    grid = list(np.linspace(-2.0, top, scan + 1)[1:])
    flags = [scout_has(r) for r in grid]
    while flags[-1] and top < 1e6:
        extra = list(np.linspace(top, 2 * top + 2, scan // 2 + 1)[1:])
        top = 2 * top + 2
        grid += extra
        flags += [scout_has(r) for r in extra]
    pts = [-2.0] + grid
    fl = [False] + flags
    step = pts[2] - pts[1]

    def bisect(a: float, b: float, rising: bool) -> float:
        """Transition between a (flag = not rising) and b (flag = rising), a < b."""
        if not model.ideal:
            # the scout's bracket need not hold for the model itself: widen it
            for _ in range(8):
                ok_a, ok_b = has(a), has(b)
                if ok_a != rising and ok_b == rising:
                    break
                if ok_a == rising:
                    a = max(-2.0, a - step)
                if ok_b != rising:
                    b = b + step
        while b - a > tol * (1 + abs(b)):
            m = 0.5 * (a + b)
            if has(m) == rising:
                b = m
            else:
                a = m
        return b if rising else a

    intervals = []
    start = None
    for i in range(1, len(pts)):
        if fl[i] and not fl[i - 1]:
            start = bisect(pts[i - 1], pts[i], True)
        if fl[i - 1] and not fl[i]:
            intervals.append((start, bisect(pts[i - 1], pts[i], False)))
            start = None
    if start is not None:
        intervals.append((start, pts[-1]))
    intervals = [(float(a), float(b)) for a, b in intervals
                 if a is not None and b is not None and b > a]
    return R1Range(tuple(intervals), slices)
