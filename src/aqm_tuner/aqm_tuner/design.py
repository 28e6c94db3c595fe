"""The design: stable region, global minimum of Psi over it, certificate.

:func:`design` runs, for one network and one loop:

1. the r1 range with a stable cell (:func:`aqm_tuner.stability.r1_range`);
2. start points spread over the stable polygons of slices across the r1
   range, ranked by Psi on the base frequency grid (one broadcast evaluation);
3. local minimax descent (:func:`aqm_tuner.minimax.minimise_psi`) from the best
   start points in distinct parts of the region, every accepted step guarded by
   the Nyquist count (a step can never leave the stable set);
4. the certificate at the optimum (:func:`certify`): the rightmost
   characteristic roots (spectral collocation + Newton, :mod:`aqm_tuner.roots`),
   the Nyquist count, Psi with the frequency of its peak, gain/phase/delay margins.

Everything is a pure function of its arguments (safe to run in a worker
thread); nothing is cached between calls.  Results are small typed objects
(:class:`DesignResult`, :class:`Certificate`, :class:`Evaluation`), JSON-ready
through their ``to_dict()`` (:mod:`aqm_common.jsonutil`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from operator import attrgetter

import numpy as np

from aqm_common.jsonutil import to_jsonable

from .cost import DEFAULT_W1, DEFAULT_W2, PsiEvaluator, Weights, weights as make_weights
from .decay import MaxDecay, max_decay, shifted_counts
from .geometry import is_convex, polygon_centroid
from .linear_model import Gains, LoopModel, NormalisedGains, OperatingPoint, loop_model, r_from_gains
from .margins import Margins, margins as loop_margins
from .minimax import minimise_psi
from .roots import QuasiPolynomial, polish_roots, rightmost_roots
from .stability import (StabilityGuard, decide_unstable, ideal_companion, ideal_slice, ideal_slices,
                        nyquist_counts, r1_range)

__all__ = ["DesignResult", "Certificate", "Evaluation", "SearchLog", "StartRun", "NetworkDecay",
           "NotStabilisable", "design", "design_model", "evaluate", "certify",
           "slice_optimum", "min_psi_curve", "start_points", "pick_distinct", "point_box",
           "check_point", "POINT_BOX_FACTOR", "WARM_START_CHANGE"]


class NotStabilisable(ValueError):
    """No PID controller stabilises the loop; the message says why."""


@dataclass(frozen=True)
class Certificate:
    """Stability and performance of the loop at one point (:func:`certify`).

    Attributes
    ----------
    psi : float
        The mixed sensitivity sup_w |W1 S|^2 + |W2 T|^2 (dimensionless).
    psi_peak_omega : float
        Frequency where Psi is attained [rad/s]; inf when it is the limit w -> inf.
    psi_limit : float
        lim_{w -> inf} of the cost (nan for a digital loop: its band ends at pi/T).
    spectral_abscissa : float
        Largest real part of the characteristic roots [1/s] (of the continuous
        surrogate for a digital loop, see :meth:`LoopModel.quasi_polynomial`).
    rightmost_roots : tuple of complex
        The rightmost characteristic roots [1/s], upper half plane, Newton-polished.
    unstable_roots : int
        Closed-loop roots in the right half plane by the Nyquist count (-1: undecided).
    stable : bool
        True only if the Nyquist count is 0 and the spectral abscissa is < 0.
    margins : Margins
    decay : float
        The decay rate sigma [1/s] certified (0: plain stability).
    decay_roots : int
        Characteristic roots with Re s > -decay by the argument principle on the
        shifted line (:func:`aqm_tuner.decay.shifted_counts`; equals
        ``unstable_roots`` for decay 0 of a continuous loop; -1: undecided).
    decay_met : bool
        ``decay_roots`` is 0 and the spectral abscissa is <= -decay.
    """

    psi: float
    psi_peak_omega: float
    psi_limit: float
    spectral_abscissa: float
    rightmost_roots: tuple
    unstable_roots: int
    stable: bool
    margins: Margins
    decay: float = 0.0
    decay_roots: int = 0
    decay_met: bool = True

    def to_dict(self) -> dict:
        """JSON-ready dict; roots as [re, im] pairs."""
        return to_jsonable({
            "psi": self.psi, "psi_peak_omega": self.psi_peak_omega, "psi_limit": self.psi_limit,
            "spectral_abscissa": self.spectral_abscissa,
            "rightmost_roots": [[float(v.real), float(v.imag)] for v in self.rightmost_roots],
            "unstable_roots": self.unstable_roots, "stable": self.stable,
            "margins": self.margins.to_dict(), "decay": self.decay,
            "decay_roots": self.decay_roots, "decay_met": self.decay_met})


@dataclass(frozen=True)
class StartRun:
    """One local descent of the search.

    Attributes
    ----------
    start : NormalisedGains
        The start point.
    start_psi_grid : float
        Its Psi on the screening grid (a lower bound of its Psi).
    x : NormalisedGains
        Where the descent ended.
    psi : float
        Psi there.
    iterations : int
    converged : bool
    joined : bool
        It stopped on reaching an earlier start's optimum (within 1e-3 of the
        region's size in r, Psi within 1e-6): the starts agree.
    """

    start: NormalisedGains
    start_psi_grid: float
    x: NormalisedGains
    psi: float
    iterations: int
    converged: bool
    joined: bool = False

    def to_dict(self) -> dict:
        return to_jsonable({"start": self.start.to_dict(), "start_psi_grid": self.start_psi_grid,
                            "x": self.x.to_dict(), "psi": self.psi,
                            "iterations": self.iterations, "converged": self.converged,
                            "joined": self.joined})


@dataclass(frozen=True)
class SearchLog:
    """How the global minimum was found.

    Attributes
    ----------
    slices : int
        Region slices (fixed r1) computed.
    start_points : int
        Candidate start points that passed the stability test.
    starts : tuple of StartRun
        Every local descent (they agree at the global minimum).
    warm_start : bool
        The search was one descent from the previous design's gains
        (:func:`design` ``previous``), not the search over the whole region.
    """

    slices: int
    start_points: int
    starts: tuple = ()
    warm_start: bool = False

    def to_dict(self) -> dict:
        return {"slices": self.slices, "start_points": self.start_points,
                "starts": [s.to_dict() for s in self.starts], "warm_start": self.warm_start}


def _certificate_field(name: str, doc: str) -> property:
    """A read-only property that is ``self.certificate.<name>``."""
    return property(attrgetter(f"certificate.{name}"), doc=doc)


class _Certified:
    """The certificate's fields as properties of a result that holds ``certificate``."""

    psi = _certificate_field("psi", "Psi at the point (float, dimensionless).")
    stable = _certificate_field(
        "stable", "Both stability tests agree: no closed-loop root in Re s >= 0 (bool).")
    spectral_abscissa = _certificate_field(
        "spectral_abscissa", "Largest real part of the characteristic roots (float) [1/s].")
    unstable_roots = _certificate_field(
        "unstable_roots", "Nyquist count of closed-loop roots in the right half plane (int).")
    margins = _certificate_field("margins", "Gain, phase and delay margins (:class:`Margins`).")


@dataclass(frozen=True)
class DesignResult(_Certified):
    """The certified optimum of one design (:func:`design`).

    Attributes
    ----------
    operating_point : OperatingPoint
        The network and its equilibrium (R0 [s], W0 [packets], p0, K [packets]).
    r : NormalisedGains
        The optimum in the paper's normalised coordinates (dimensionless).
    gains : Gains
        The optimum as Kp [1/packet], Ki [1/(packet s)], Kd [s/packet].
    certificate : Certificate
        Psi, the rightmost roots and the Nyquist count, the margins at the optimum.
    r1_range : tuple of float
        (low, high): the interval of r1 = K Kp with a stable cell.
    r1_intervals : tuple of tuple
        Every such interval (one for every network seen so far).
    seconds : float
        Wall time of the design [s].
    coefficients : str
        "derived" or "paper".
    loop : dict
        {sample_period, latency, derivative_filter_tc, tau} [s].
    weights : Weights
    search : SearchLog
    max_decay : MaxDecay or None
        The best decay rate any PID reaches for this loop, and a PID reaching it
        (:func:`aqm_tuner.decay.max_decay`).

    ``psi``, ``stable``, ``spectral_abscissa``, ``margins``, ``decay`` ... are the
    certificate's (properties).  :meth:`to_dict` is the JSON form (``aqm design
    --json``, the tuner's published design): the keys above with the
    certificate's fields at the top level.
    """

    operating_point: OperatingPoint
    r: NormalisedGains
    gains: Gains
    certificate: Certificate
    r1_range: tuple
    r1_intervals: tuple
    seconds: float
    coefficients: str
    loop: dict
    weights: Weights
    search: SearchLog = field(default_factory=lambda: SearchLog(0, 0))
    max_decay: MaxDecay | None = None
    decay_networks: tuple = ()

    decay = _certificate_field(
        "decay", "The decay rate (float) [1/s] the design guarantees (0: plain stability).")

    def to_dict(self) -> dict:
        """JSON-ready dict (the contract of ``aqm design --json`` and the tuner node)."""
        return to_jsonable({
            "operating_point": self.operating_point.to_dict(),
            "r": self.r.to_dict(), "gains": self.gains.to_dict(),
            **self.certificate.to_dict(),
            "r1_range": list(self.r1_range),
            "r1_intervals": [list(v) for v in self.r1_intervals],
            "seconds": self.seconds, "coefficients": self.coefficients, "loop": dict(self.loop),
            "weights": self.weights.to_dict(), "search": self.search.to_dict(),
            "max_decay": self.max_decay.sigma if self.max_decay else None,
            "max_decay_r": self.max_decay.r.to_dict() if self.max_decay else None,
            "max_decay_method": self.max_decay.method if self.max_decay else None,
            "decay_networks": [n.to_dict() for n in self.decay_networks]})


@dataclass(frozen=True)
class NetworkDecay:
    """The decay certificate of a design on one more network (:func:`design`
    ``decay_networks``): the same gains (Kp, Ki, Kd) on that network's loop.

    Attributes
    ----------
    N, C, Tp : float
        The network [flows], [packets/s], [s] (q0 and the loop: the design's).
    spectral_abscissa : float
        Largest real part of its characteristic roots [1/s].
    unstable_roots : int
        Its closed-loop roots in the right half plane (Nyquist count; -1 undecided).
    decay_roots : int
        Its roots right of Re s = -decay (shifted argument principle; -1 undecided).
    """

    N: float
    C: float
    Tp: float
    spectral_abscissa: float
    unstable_roots: int
    decay_roots: int

    def to_dict(self) -> dict:
        return {"N": self.N, "C": self.C, "Tp": self.Tp,
                "spectral_abscissa": self.spectral_abscissa,
                "unstable_roots": self.unstable_roots, "decay_roots": self.decay_roots}


@dataclass(frozen=True)
class Evaluation(_Certified):
    """One point (r0, r1, r2) of a network evaluated and certified (:func:`evaluate`).

    Attributes
    ----------
    r : NormalisedGains
    gains : Gains
        Kp [1/packet], Ki [1/(packet s)], Kd [s/packet].
    operating_point : OperatingPoint
    certificate : Certificate
    coefficients : str
    loop : dict
        {sample_period, latency, derivative_filter_tc, tau} [s].
    weights : Weights

    ``psi``, ``stable``, ``spectral_abscissa``, ``unstable_roots``, ``margins``:
    the certificate's.
    """

    r: NormalisedGains
    gains: Gains
    operating_point: OperatingPoint
    certificate: Certificate
    coefficients: str
    loop: dict
    weights: Weights

    def to_dict(self) -> dict:
        """JSON-ready dict (``aqm evaluate --json``)."""
        op = self.operating_point
        return to_jsonable({
            "r": self.r.to_dict(), "gains": self.gains.to_dict(),
            "operating_point": {"R0": op.R0, "W0": op.W0, "p0": op.p0, "K": op.K},
            "coefficients": self.coefficients, "loop": dict(self.loop),
            "weights": self.weights.to_dict(), **self.certificate.to_dict()})


def design_model(N, C, Tp, q0, *, coefficients="derived", sample_period=0.0, latency=0.0,
                 derivative_filter_tc=0.0) -> LoopModel:
    """The validated :class:`LoopModel` (ValueError naming a bad value).

    Parameters and errors as :func:`aqm_tuner.linear_model.loop_model`.
    """
    return loop_model(N, C, Tp, q0, coefficients=coefficients, sample_period=sample_period,
                      latency=latency, derivative_filter_tc=derivative_filter_tc)


#: how far beyond the scale of the stable set a point may be evaluated
POINT_BOX_FACTOR = 1000.0


def point_box(model: LoopModel) -> tuple[float, float, float]:
    """Bounds (|r0|, |r1|, |r2 - R0|) of the points :func:`evaluate` accepts.

    The scale of the stable set is S = 2 + b/h^2 + a/h (h = R0 + tau; the level
    curve's size at w = 1/h, where the stabilising r1 end), with r0 ~ S/h and
    r2 - R0 ~ S h; a point may be up to :data:`POINT_BOX_FACTOR` times that
    (further out every frequency grid grows with the gains).

    Returns
    -------
    (r0_max [1/s], r1_max, r2p_max [s]) : tuple of float
    """
    h = model.total_delay
    S = 2.0 + model.b / h ** 2 + model.a / h
    k = POINT_BOX_FACTOR
    return k * S / h, k * S, k * S * h


def check_point(model: LoopModel, r0: float, r1: float, r2: float) -> None:
    """Refuse a point outside :func:`point_box` or not finite.

    Parameters
    ----------
    model : LoopModel
    r0, r1, r2 : float

    Raises
    ------
    ValueError
        Naming the value and the allowed range.
    """
    m0, m1, m2 = point_box(model)
    R0 = model.op.R0
    for name, v, lo, hi in (("r0", r0, -m0, m0), ("r1", r1, -m1, m1),
                            ("r2", r2, R0 - m2, R0 + m2)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise ValueError(f"{name} = {v!r} is not a finite number")
        if not lo <= v <= hi:
            raise ValueError(f"{name} = {v!r} is out of range: must be in [{lo:.6g}, {hi:.6g}] "
                             f"for this network ({POINT_BOX_FACTOR:g} times the size of its "
                             f"stable set)")


def _cell_points(cell: np.ndarray, per_cell: int) -> np.ndarray:
    """Points spread over one cell ([r2, r0] vertices): its centroid and more inside.

    A convex cell (every ideal-PID polygon) gets points on the rays from its
    centroid to its vertices and edge midpoints, inside by convexity; any other
    cell a lattice over its bounding box, kept by
    :meth:`matplotlib.path.Path.contains_points`.
    """
    c = polygon_centroid(cell)
    if is_convex(cell):
        mids = 0.5 * (cell + np.roll(cell, -1, axis=0))
        ends = np.vstack([cell, mids])
        t = (np.arange(per_cell // 2) + 1.0) / (per_cell // 2 + 1)
        pts = c + (ends[None, :, :] - c) * t[:, None, None]
        return np.vstack([c[None, :], pts.reshape(-1, 2)])
    from matplotlib.path import Path

    x0, x1 = cell[:, 0].min(), cell[:, 0].max()
    y0, y1 = cell[:, 1].min(), cell[:, 1].max()
    gx, gy = np.meshgrid(np.linspace(x0, x1, per_cell + 2)[1:-1],
                         np.linspace(y0, y1, per_cell + 2)[1:-1])
    cand = np.column_stack([gx.ravel(), gy.ravel()])
    return np.vstack([c[None, :], cand[Path(cell).contains_points(cand)]])


def start_points(cells_by_r1, per_cell: int = 7) -> np.ndarray:
    """(r0, r1, r2) start points spread over stable cells.

    Parameters
    ----------
    cells_by_r1 : dict
        {r1: [polygon of [r2, r0] vertices, ...]}.
    per_cell : int
        Density: about per_cell (convex) or per_cell^2 (other cells) points per cell.

    Returns
    -------
    ndarray, shape (n, 3)
        Rows (r0, r1, r2).
    """
    pts = []
    for r1, cells in cells_by_r1.items():
        for cell in cells:
            P = _cell_points(np.asarray(cell, float), per_cell)
            pts.append(np.column_stack([P[:, 1], np.full(len(P), float(r1)), P[:, 0]]))
    return np.vstack(pts) if pts else np.zeros((0, 3))


def _slice_start_points(model: LoopModel, r1_low: float, r1_high: float,
                        count: int = 16) -> np.ndarray:
    """Start points over the whole stable set: the polygons of ``count`` r1 slices.

    For a filtered/digital PID the polygons are the ideal companion's (same
    network and loop delay; exact and cheap); :func:`_stable_best` keeps the
    points the true loop's stability test accepts.
    """
    scout = model if model.ideal else ideal_companion(model)
    r1s = r1_low + (r1_high - r1_low) * (np.arange(count) + 0.5) / count
    return start_points({sl.r1: sl.cells for sl in ideal_slices(scout, r1s)})


def _stable_best(model: LoopModel, X: np.ndarray, values: np.ndarray, want: int = 40,
                 sigma: float = 0.0, also=None):
    """Indices of the best (lowest ``values``) rows of X that are stable for ``model``
    (and have every root left of Re s = -sigma when ``sigma`` > 0, and pass
    ``also(rows) -> bool mask`` when given).

    For the ideal PID the start points lie inside certified polygons (all
    stable); otherwise they are checked in order of value, in chunks.
    """
    order = np.argsort(values)
    if model.ideal and sigma == 0 and also is None:
        return order[:want]
    keep = []
    for k in range(0, len(order), want):
        idx = order[k:k + want]
        ok = np.ones(len(idx), bool)
        if not model.ideal:
            ok &= decide_unstable(model, X[idx]) == 0
        if sigma > 0:
            ok[ok] = shifted_counts(model, X[idx[ok]], sigma) == 0
        if also is not None and ok.any():
            ok[ok] = also(X[idx[ok]])
        keep += list(idx[ok])
        if len(keep) >= want:
            break
    return np.array(keep[:want], dtype=int)


def pick_distinct(X, values, k, scale, min_dist=0.2) -> list:
    """Indices of up to k lowest ``values`` whose rows of X are far apart.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
    values : ndarray, shape (n,)
    k : int
    scale : ndarray, shape (3,)
        Per-coordinate scale of the distance.
    min_dist : float
        Minimum pairwise distance in units of ``scale``.

    Returns
    -------
    list of int
    """
    order = np.argsort(values)
    chosen = []
    for i in order:
        if not np.isfinite(values[i]):
            break
        if all(np.linalg.norm((X[i] - X[j]) / scale) > min_dist for j in chosen):
            chosen.append(i)
        if len(chosen) >= k:
            break
    return chosen


def certify(model: LoopModel, x, evaluator: PsiEvaluator | None = None,
            wts: Weights | None = None, decay: float = 0.0) -> Certificate:
    """Stability certificate and performance at one point.

    Parameters
    ----------
    model : LoopModel
    x : sequence of float
        (r0, r1, r2), normalised gains.
    evaluator : PsiEvaluator, optional
        Reused if given (built from ``wts`` otherwise).
    wts : Weights, optional
        Default: the paper's weights.
    decay : float
        A decay rate sigma [1/s] to certify as well (every root left of Re s = -sigma).

    Returns
    -------
    Certificate
        Psi (with its peak frequency and limit), the spectral abscissa and the
        rightmost roots (upper half plane) of the characteristic quasi-polynomial
        (for a digital loop: of its continuous surrogate, see
        :meth:`LoopModel.quasi_polynomial`), the Nyquist count of unstable roots,
        ``stable`` (both agree that there is none), and the margins.
    """
    r0, r1, r2 = (float(v) for v in x)
    if evaluator is None:
        evaluator = PsiEvaluator(model, wts or make_weights(),
                                 gain_box=(abs(r0), abs(r1), abs(r2 - model.op.R0)))
    R = evaluator.evaluate((r0, r1, r2))
    qp = QuasiPolynomial.from_terms(model.quasi_polynomial(r0, r1, r2))
    roots = rightmost_roots(qp, count=6)
    alpha = float(np.max(roots.real)) if roots.size else -math.inf
    z = int(nyquist_counts(model, np.array([[r0, r1, r2]]))[0])
    if decay > 0 or model.sample_period > 0:
        zd = int(shifted_counts(model, np.array([[r0, r1, r2]]), decay)[0])
    else:
        zd = z
    return Certificate(
        psi=R.psi, psi_peak_omega=R.omega, psi_limit=R.limit, spectral_abscissa=alpha,
        rightmost_roots=tuple(complex(v) for v in roots), unstable_roots=z,
        stable=bool(z == 0 and alpha < 0), margins=loop_margins(model, r0, r1, r2),
        decay=float(decay), decay_roots=zd, decay_met=bool(zd == 0 and alpha <= -decay))


def _check_decay(decay) -> float:
    try:
        sigma = float(decay)
    except (TypeError, ValueError):
        raise ValueError(f"decay = {decay!r} is not a number: must be >= 0 1/s") from None
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"decay = {decay!r} 1/s is out of range: must be >= 0 and below the "
                         f"network's max_decay (0: plain stability)")
    return sigma


def _unreachable_decay(model: LoopModel, sigma: float, md: MaxDecay) -> NotStabilisable:
    op = model.op
    return NotStabilisable(
        f"decay = {sigma:g} 1/s is out of range: no PID places every root left of "
        f"Re s = -{sigma:g} for N = {op.N:g}, C = {op.C:g}, Tp = {op.Tp:g}, q0 = {op.q0:g}; "
        f"must be < max_decay = {md.sigma:.6g} 1/s, the best decay rate any PID reaches "
        f"({md.method} at r = ({md.r.r0:.6g}, {md.r.r1:.6g}, {md.r.r2:.6g}))")


#: the decay-constrained descent keeps the rightmost roots this far (relative) inside the line
DECAY_MARGIN = 1e-4


def _decay_constraints(model: LoopModel, sigma: float):
    """The decay constraint linearised for the descent: c(x) <= 0 with gradients.

    From a point with every root left of Re s = -sigma, a root can only reach the
    line through s = -sigma (real) or as a complex pair at -sigma +- j w.  So the
    constraints are (i) chi(-sigma) > 0, which is *linear* in the gains (the
    real-root boundary), and (ii) Re(lambda) + sigma (1 + margin) <= 0 for the
    complex roots lambda near the line, whose gradients
    d lambda / d r = -(d chi / d r)(lambda) / chi'(lambda) are finite where the
    root is simple (real roots, which collide into pairs with infinite gradients,
    need no constraint of their own).  The margin keeps the iterates strictly
    inside, where the argument-principle guard decides.

    The roots near the line (Re s > -sigma - band) are tracked from one call to
    the next (the descent's iterates are close): Newton from the previous call's
    roots (:func:`aqm_tuner.roots.polish_roots`), accepted when the distinct roots it
    finds right of -sigma - band are as many (conjugates counted twice) as the
    argument principle on that line counts (:func:`aqm_tuner.decay.shifted_counts`):
    then they are all the roots there, each simple.  Otherwise (a root entered the
    band from the left, two collided, Newton failed) the spectral collocation
    (:func:`aqm_tuner.roots.rightmost_roots`) is computed again.  Tracking gives the
    collocation's roots to Newton precision at a fraction of its cost (the collocation
    matrix is n (N + 1) = 100 wide with a derivative filter).
    """
    parts = model.characteristic_parts()
    band = 0.5 * max(sigma, 0.1)
    target = sigma * (1.0 + DECAY_MARGIN)
    F0, A00, A10, A20 = (float(v.real[0]) for v in parts.evaluate(np.array([-target + 0j])))
    R0 = model.op.R0
    lin = np.array([A00, A10, A20])
    lin_scale = float(np.max(np.abs(lin)))
    tracked = [None]                       # the previous call's roots (None: collocate)
    count = 6

    # the collocation degree whose matrix n (N + 1) stays at most 72 wide: its eigenvalues
    # cost a few ms, while a 100-wide one (N = 24 with a derivative filter, n = 4) takes
    # 80-180 ms on a loaded machine (the BLAS goes multi-threaded above about 90)
    steer_N = max(12, 72 // QuasiPolynomial.from_terms(model.quasi_polynomial(1.0, 0.0, 0.0)).degree
                  - 1)

    def complete(x, r) -> bool:
        """Are the roots r all the roots right of some line Re s = -sc, sc in
        [sigma + band, sigma + 2 band] (then all those of the band)?  The line is
        put in the widest gap between the real parts of r (the argument principle is
        cheap away from roots)."""
        edges = np.sort(np.concatenate([[sigma + band, sigma + 2 * band],
                                        -r.real[(-r.real > sigma + band)
                                                & (-r.real < sigma + 2 * band)]]))
        k = int(np.argmax(np.diff(edges)))
        sc = 0.5 * (edges[k] + edges[k + 1])
        inside = r[r.real > -sc]
        n = int(np.sum(np.where(inside.imag > 0, 2, 1)))
        return n == int(shifted_counts(model, np.asarray(x, float), sc)[0])

    def band_roots(x, qp):
        if tracked[0] is not None:
            r = polish_roots(qp, tracked[0])[:count]
            if complete(x, r):
                tracked[0] = r
                return r
        for N in (steer_N, None):          # a small collocation first, verified likewise
            r = rightmost_roots(qp, count=count, N=N)
            if N is None or complete(x, r):
                break
        tracked[0] = r
        return r

    def cons(x):
        # (i): -chi(-sigma (1 + margin)) <= 0, scaled
        c_lin = -(F0 + lin @ np.array([x[0], x[1], x[2] - R0])) / lin_scale
        vals, grads = [c_lin], [-lin / lin_scale]
        qp = QuasiPolynomial.from_terms(model.quasi_polynomial(*x))
        roots = band_roots(x, qp)
        near = roots[(roots.real > -sigma - band) & (roots.imag > 1e-6 * (1 + np.abs(roots)))]
        if near.size:
            _, A0, A1, A2 = parts.evaluate(near)
            g = -np.stack([A0, A1, A2], axis=-1) / qp.derivative(near)[:, None]
            ok = np.all(np.isfinite(g), axis=1)
            vals += list(near.real[ok] + target)
            grads += list(g.real[ok])
        pair = _real_pair(roots, sigma + band)
        if pair is not None:
            # the two rightmost real roots: their mean, smooth through their collision into
            # a complex pair (whose real part it then is)
            vals.append(0.5 * (pair[0] + pair[1]) + target)
            grads.append(0.5 * _pair_sum_gradient(parts, qp, roots, pair))
        return np.array(vals), np.array(grads)
    return cons


def _real_pair(roots: np.ndarray, line: float):
    """The two rightmost real roots if both are right of Re s = -line, else None."""
    real = np.sort(roots[(roots.imag == 0) & (roots.real > -line)].real)[::-1]
    return (float(real[0]), float(real[1])) if real.size >= 2 else None


def _pair_sum_gradient(parts, qp: QuasiPolynomial, roots: np.ndarray, pair) -> np.ndarray:
    """d (l1 + l2) / d (r0, r1, r2) for two real roots l1, l2 of chi.

    Each root's gradient -(d chi / d r)(l) / chi'(l) grows without bound as the two
    collide, their sum does not: it is -(1 / 2 pi j) times the contour integral of
    (d chi / d r) / chi around a circle holding the two and no other root (the sum of
    the roots inside is (1 / 2 pi j) times the integral of s chi' / chi; integrate by
    parts), by the trapezoidal rule (spectrally accurate).  Far apart, the two
    gradients are added directly.
    """
    a, b = pair
    c, half = 0.5 * (a + b), 0.5 * abs(a - b)
    others = np.array([r for r in np.concatenate([roots, np.conj(roots[roots.imag != 0])])
                       if not (r.imag == 0 and r.real in pair)])
    gap = float(np.min(np.abs(others - c))) if others.size else np.inf
    if half > 0.2 * gap or half > 0.05 * (1 + abs(c)):
        _, A0, A1, A2 = parts.evaluate(np.array([a + 0j, b + 0j]))
        g = -np.stack([A0, A1, A2], axis=-1) / qp.derivative(np.array([a + 0j, b + 0j]))[:, None]
        return g.real.sum(axis=0)
    rho = max(4.0 * half, 1e-6 * (1 + abs(c)))
    rho = min(rho, 0.5 * gap)
    e = np.exp(2j * np.pi * (np.arange(64) + 0.5) / 64)
    z = c + rho * e
    _, A0, A1, A2 = parts.evaluate(z)
    w = rho * e / qp(z)
    return -np.array([np.mean(A0 * w).real, np.mean(A1 * w).real, np.mean(A2 * w).real])


#: iterations of one local descent: plain, and decay-constrained (near max_decay the set is a
#: thin neighbourhood of the max-decay PID, and the descent along it takes 120-140
#: iterations: sigma = 1.4 and 1.5 for the paper's network and the tuner's loop)
MAX_ITERATIONS = 80
MAX_ITERATIONS_DECAY = 300


def _max_iterations(sigma: float) -> int:
    return MAX_ITERATIONS if sigma == 0 else MAX_ITERATIONS_DECAY


#: the largest relative change of N, C, Tp or q0 for which a retune warm-starts (``previous``)
WARM_START_CHANGE = 0.25


def _warm_start_point(model: LoopModel, wts: Weights, sigma: float, previous, lo: float,
                      hi: float):
    """The previous design's gains in this model's coordinates, or None when not comparable."""
    if previous is None:
        return None
    d = previous.to_dict() if hasattr(previous, "to_dict") else previous
    try:
        g, op = d["gains"], d["operating_point"]
        same = (d["coefficients"] == model.coefficients
                and all(abs(float(d["loop"][k]) - v) <= 1e-12 * (1 + abs(v))
                        for k, v in model.to_dict().items() if k != "tau")
                and Weights(*(tuple(c) for pair in (d["weights"]["w1"], d["weights"]["w2"])
                              for c in pair)) == wts
                and abs(float(d.get("decay", 0.0)) - sigma) <= 1e-12 * (1 + sigma))
        near = all(abs(float(op[k]) - v) <= WARM_START_CHANGE * abs(v)
                   for k, v in (("N", model.op.N), ("C", model.op.C), ("Tp", model.op.Tp),
                                ("q0", model.op.q0)))
        kp, ki, kd = float(g["Kp"]), float(g["Ki"]), float(g["Kd"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (same and near):
        return None
    x = np.array(r_from_gains(kp, ki, kd, model.op))
    if not (np.all(np.isfinite(x)) and x[0] > 0 and lo < x[1] < hi):
        return None
    return x


def _descend_from(model: LoopModel, wts: Weights, sigma: float, x0: np.ndarray, lo: float,
                  hi: float, t0: float, r1r, md):
    """One certified local descent from x0 (a retune's warm start), or None if x0 is not
    stable (decay-feasible) for this model or the descent fails certification."""
    R0 = model.op.R0
    gain_box = (2.0 * abs(x0[0]) + 1.0, 2.0 * abs(x0[1]) + 1.0, 2.0 * abs(x0[2] - R0) + 1.0)
    guard = StabilityGuard(model, *gain_box)

    def accept(x):
        if not guard.stable(x):
            return False
        return sigma == 0 or shifted_counts(model, x, sigma)[0] == 0

    if not accept(x0):
        return None
    ev = PsiEvaluator(model, wts, gain_box=gain_box)
    scale = np.array(gain_box) / 2.0
    res = minimise_psi(ev, x0, lower=(1e-12, lo, -np.inf), upper=(np.inf, hi, np.inf),
                       accept=accept, scale=scale,
                       constraints=_decay_constraints(model, sigma) if sigma > 0 else None,
                       max_iterations=_max_iterations(sigma))
    cert = certify(model, res.x, ev, decay=sigma)
    if not (cert.stable and cert.decay_met and res.converged):
        return None
    r = NormalisedGains.of(res.x)
    run = StartRun(start=NormalisedGains.of(x0), start_psi_grid=float(ev.psi_grid(x0[None])[0]),
                   x=r, psi=res.psi.psi, iterations=res.iterations, converged=res.converged)
    return DesignResult(
        operating_point=model.op, r=r, gains=Gains.from_r(r, model.op), certificate=cert,
        r1_range=(float(lo), float(hi)),
        r1_intervals=tuple((float(a), float(b)) for a, b in r1r.intervals),
        seconds=time.perf_counter() - t0, coefficients=model.coefficients, loop=model.to_dict(),
        weights=wts, search=SearchLog(slices=len(r1r.slices), start_points=1, starts=(run,),
                                      warm_start=True),
        max_decay=md)


class _OtherNetwork:
    """The decay constraint on one more network, in the design network's coordinates:
    the same gains (Kp, Ki, Kd) map r -> (k r0, k r1, k (r2 - R0) + R0'), k = K' / K."""

    def __init__(self, model: LoopModel, net, sigma: float):
        N, C, Tp = (float(v) for v in net)
        op = model.op
        self.net = (N, C, Tp)
        self.model = design_model(N, C, Tp, op.q0, coefficients=model.coefficients,
                                  sample_period=model.sample_period, latency=model.latency,
                                  derivative_filter_tc=model.derivative_filter_tc)
        self.k = self.model.op.K / op.K
        self.R0, self.R0e = op.R0, self.model.op.R0
        self.sigma = sigma
        self._cons = _decay_constraints(self.model, sigma)

    def map(self, X):
        X = np.array(X, dtype=float)
        Y = self.k * X
        Y[..., 2] = self.k * (X[..., 2] - self.R0) + self.R0e
        return Y

    def unmap(self, Y):
        Y = np.array(Y, dtype=float)
        X = Y / self.k
        X[..., 2] = (Y[..., 2] - self.R0e) / self.k + self.R0
        return X

    def feasible(self, X) -> np.ndarray:
        Y = np.atleast_2d(self.map(X))
        ok = decide_unstable(self.model, Y) == 0
        if ok.any():
            ok[ok] = shifted_counts(self.model, Y[ok], self.sigma) == 0
        return ok

    def cons(self, x):
        v, g = self._cons(self.map(x))
        return v, self.k * np.asarray(g)             # chain rule: d map / d x = k I

    def certify(self, x) -> NetworkDecay:
        y = self.map(x)
        qp = QuasiPolynomial.from_terms(self.model.quasi_polynomial(*y))
        roots = rightmost_roots(qp, count=6)
        return NetworkDecay(
            N=self.net[0], C=self.net[1], Tp=self.net[2],
            spectral_abscissa=float(np.max(roots.real)) if roots.size else -math.inf,
            unstable_roots=int(decide_unstable(self.model, y[None, :])[0]),
            decay_roots=int(shifted_counts(self.model, y[None, :], self.sigma)[0]))


def _other_networks(model: LoopModel, sigma: float, decay_networks) -> list:
    nets = [] if decay_networks is None else list(decay_networks)
    if nets and not sigma > 0:
        raise ValueError("decay_networks needs decay > 0: they are networks on which the decay "
                         "rate must hold as well")
    out = []
    for net in nets:
        try:
            if len(net) != 3:
                raise TypeError
            out.append(_OtherNetwork(model, net, sigma))
        except TypeError:
            raise ValueError(f"decay_networks entry {net!r} is not (N, C, Tp)") from None
    return out


def design(N, C, Tp, q0, *, coefficients: str = "derived", w1=DEFAULT_W1, w2=DEFAULT_W2,
           sample_period: float = 0.0, latency: float = 0.0,
           derivative_filter_tc: float = 0.0, decay: float = 0.0,
           starts: int = 3, previous=None, decay_networks=None) -> DesignResult:
    """The PID gains minimising Psi over all stabilising gains, certified.

    Parameters
    ----------
    N, C, Tp, q0 : float
        The network: flows, capacity [packets/s], propagation delay [s], queue
        set point [packets].
    coefficients : {"derived", "paper"}
        The plant's s^2 coefficient convention (:mod:`aqm_tuner.linear_model`).
    w1, w2 : pair of sequences
        Weights on S and T, ``((num...), (den...))`` in descending powers of s.
    sample_period : float
        Controller sample period [s]; 0 is the continuous PID.
    latency : float
        Extra loop delay [s].
    derivative_filter_tc : float
        Derivative filter time constant [s].
    decay : float
        Decay rate sigma [1/s]: minimise Psi over the gains that place every
        characteristic root left of Re s = -sigma (0: over all stabilising
        gains).  Must be below the network's ``max_decay``.
    starts : int
        Local descents from the best distinct start points.
    previous : DesignResult or its ``to_dict()``, optional
        A retune's warm start: the current design.  When it was made with the
        same coefficients, loop, weights and decay for a network within
        :data:`WARM_START_CHANGE` (relative, each of N, C, Tp, q0) of this one,
        its gains (Kp, Ki, Kd), in this network's coordinates, are the start
        of one local descent instead of the search over the whole region; the
        r1 range and the certificate are computed again as always.  Otherwise
        (or when its gains do not stabilise this network) the full search runs.
    decay_networks : sequence of (N, C, Tp), optional
        More networks (same q0 and loop) on which the same gains (Kp, Ki, Kd) must
        place every root left of Re s = -decay too: a decay rate that holds where
        the plant may really be, not only on the design network (Psi is still the
        design network's).  Needs decay > 0; certified on each (the result's
        ``decay_networks``); no warm start.

    Returns
    -------
    DesignResult

    Raises
    ------
    ValueError
        For an invalid input, naming the value and its range.
    NotStabilisable
        When no PID stabilises the loop (or reaches the decay rate).
    """
    t0 = time.perf_counter()
    model = design_model(N, C, Tp, q0, coefficients=coefficients, sample_period=sample_period,
                         latency=latency, derivative_filter_tc=derivative_filter_tc)
    wts = make_weights(w1, w2)
    sigma = _check_decay(decay)
    r1r = r1_range(model)
    if not r1r.found:
        reasons = sorted({sl.reason for sl in r1r.slices.values() if sl.reason})
        raise NotStabilisable(
            f"no PID stabilises the loop for N = {model.op.N:g}, C = {model.op.C:g}, "
            f"Tp = {model.op.Tp:g}, q0 = {model.op.q0:g} (R0 = {model.op.R0:.4g} s, "
            f"tau = {model.tau:.4g} s): no r1 = K Kp in (-2, {max(r1r.slices):.4g}] has a "
            f"stable cell; " + "; ".join(reasons[:2]))
    md = max_decay(model)
    if sigma > 0 and not sigma < md.sigma:
        raise _unreachable_decay(model, sigma, md)
    others = _other_networks(model, sigma, decay_networks)
    lo, hi = r1r.low, r1r.high
    warm = None if others else _warm_start_point(model, wts, sigma, previous, lo, hi)
    if warm is not None:
        res = _descend_from(model, wts, sigma, warm, lo, hi, t0, r1r, md)
        if res is not None:
            return res
    X = _slice_start_points(model, lo, hi)
    if len(X) == 0:
        raise NotStabilisable(f"no stable start point found in the stable r1 range "
                              f"[{lo:.6g}, {hi:.6g}]")
    if sigma > 0:
        # the decay-constrained set is a neighbourhood of the max-decay PID (in it for every
        # sigma < max_decay): start points on the rays from it towards the stable set's
        # (and from the other networks' max-decay PIDs, in this network's coordinates)
        plain_X = X
        spread = np.ptp(plain_X, axis=0)
        gen = np.random.default_rng(0)
        centres = [md.r.as_array()] + [o.unmap(max_decay(o.model).r.as_array()) for o in others]
        t = np.array([0.05, 0.1, 0.2, 0.35, 0.5, 0.7])
        extra = []
        for xs in centres:
            rays = xs[None, None, :] + t[None, :, None] * (plain_X[:, None, :] - xs[None, None, :])
            # and clouds around it at shrinking scales (fixed random seed: deterministic)
            clouds = [xs + f * spread * gen.standard_normal((150, 3))
                      for f in (0.1, 0.03, 0.01, 0.003)]
            extra += [xs[None, :], rays.reshape(-1, 3)] + clouds
        X = np.vstack([plain_X] + extra)
        X = X[X[:, 0] > 0]
    R0 = model.op.R0
    gain_box = (float(np.max(np.abs(X[:, 0]))) * 1.5, float(np.max(np.abs(X[:, 1]))) * 1.2 + 1,
                float(np.max(np.abs(X[:, 2] - R0))) * 1.5)
    ev = PsiEvaluator(model, wts, gain_box=gain_box)
    coarse = ev.psi_grid(X)
    def feasible_elsewhere(rows):
        ok = np.ones(len(rows), bool)
        for o in others:
            ok[ok] = o.feasible(rows[ok])
        return ok

    good = _stable_best(model, X, coarse, sigma=sigma,
                        also=feasible_elsewhere if others else None)
    if good.size == 0 and others:
        nets = ", ".join(f"(N = {o.net[0]:g}, C = {o.net[1]:g}, Tp = {o.net[2]:g})" for o in others)
        raise NotStabilisable(f"decay = {sigma:g} 1/s is out of reach on the design network and "
                              f"{nets} together: no start point places every root of all of them "
                              f"left of Re s = -{sigma:g}")
    if good.size == 0:
        raise NotStabilisable(f"no start point in the stable r1 range "
                              f"[{lo:.6g}, {hi:.6g}] passed the stability test")
    X, coarse = X[good], coarse[good]
    scale = np.maximum(np.ptp(X, axis=0), 1e-6)
    picks = pick_distinct(X, coarse, starts if sigma == 0 else max(starts, 5), scale,
                          min_dist=0.1)
    lower = (1e-12, lo, -np.inf)
    upper = (np.inf, hi, np.inf)
    guard = StabilityGuard(model, *gain_box)

    def accept(x):
        if not guard.stable(x):
            return False
        return sigma == 0 or (shifted_counts(model, x, sigma)[0] == 0
                              and all(o.feasible(x)[0] for o in others))

    cons = _decay_constraints(model, sigma) if sigma > 0 else None
    if others:
        own = cons

        def cons(x):
            parts_ = [own(x)] + [o.cons(x) for o in others]
            return (np.concatenate([p[0] for p in parts_]),
                    np.vstack([np.atleast_2d(p[1]) for p in parts_]))
    best = None
    runs = []
    for i in picks:
        join = None if best is None else (best.x, best.psi.psi)
        res = minimise_psi(ev, X[i], lower=lower, upper=upper, accept=accept, scale=scale,
                           constraints=cons, join=join, max_iterations=_max_iterations(sigma))
        runs.append(StartRun(start=NormalisedGains.of(X[i]), start_psi_grid=float(coarse[i]),
                             x=NormalisedGains.of(res.x), psi=res.psi.psi,
                             iterations=res.iterations, converged=res.converged,
                             joined=res.joined))
        if best is None or res.psi.psi < best.psi.psi:
            best = res
    x = best.x
    cert = certify(model, x, ev, decay=sigma)
    if not (cert.stable and cert.decay_met):
        raise NotStabilisable(  # the guard makes this unreachable unless the tests disagree
            f"the optimum at r = {x.tolist()} failed certification: Nyquist count "
            f"{cert.unstable_roots}, spectral abscissa {cert.spectral_abscissa:.3g}, "
            f"roots right of -decay {cert.decay_roots}")
    elsewhere = tuple(o.certify(x) for o in others)
    for nd in elsewhere:
        if not (nd.unstable_roots == 0 and nd.decay_roots == 0
                and nd.spectral_abscissa <= -sigma):
            raise NotStabilisable(
                f"the optimum at r = {x.tolist()} failed the decay certificate on N = "
                f"{nd.N:g}, C = {nd.C:g}, Tp = {nd.Tp:g}: spectral abscissa "
                f"{nd.spectral_abscissa:.3g}, roots right of -decay {nd.decay_roots}")
    r = NormalisedGains.of(x)
    return DesignResult(
        operating_point=model.op, r=r, gains=Gains.from_r(r, model.op), certificate=cert,
        r1_range=(float(lo), float(hi)),
        r1_intervals=tuple((float(a), float(b)) for a, b in r1r.intervals),
        seconds=time.perf_counter() - t0, coefficients=model.coefficients, loop=model.to_dict(),
        weights=wts,
        search=SearchLog(slices=len(r1r.slices), start_points=int(len(X)), starts=tuple(runs)),
        max_decay=md, decay_networks=elsewhere)


def evaluate(r0, r1, r2, N, C, Tp, q0, *, coefficients: str = "derived", w1=DEFAULT_W1,
             w2=DEFAULT_W2, sample_period: float = 0.0, latency: float = 0.0,
             derivative_filter_tc: float = 0.0, decay: float = 0.0) -> Evaluation:
    """Psi, stability certificate, margins and gains at one point.

    Parameters
    ----------
    r0, r1, r2 : float
        Normalised gains, inside :func:`point_box`.
    N, C, Tp, q0, coefficients, w1, w2, sample_period, latency, derivative_filter_tc
        As :func:`design`.
    decay : float
        A decay rate [1/s] to certify too (the certificate's ``decay_met``).

    Returns
    -------
    Evaluation

    Raises
    ------
    ValueError
        For an invalid input, naming the value and its range.
    """
    model = design_model(N, C, Tp, q0, coefficients=coefficients, sample_period=sample_period,
                         latency=latency, derivative_filter_tc=derivative_filter_tc)
    check_point(model, r0, r1, r2)
    wts = make_weights(w1, w2)
    r = NormalisedGains.of((r0, r1, r2))
    return Evaluation(r=r, gains=Gains.from_r(r, model.op), operating_point=model.op,
                      certificate=certify(model, (r0, r1, r2), wts=wts, decay=_check_decay(decay)),
                      coefficients=model.coefficients, loop=model.to_dict(), weights=wts)


def slice_optimum(model: LoopModel, r1: float, evaluator: PsiEvaluator, cells=None):
    """min Psi over the stable cells of one slice.

    Parameters
    ----------
    model : LoopModel
        The loop whose stability (:func:`aqm_tuner.stability.decide_unstable`)
        each start point must have.
    r1 : float
        The slice r1 = K Kp.
    evaluator : PsiEvaluator
    cells : list of ndarray, optional
        The slice's cells ([r2, r0] vertices); default the ideal (companion's)
        polygon, whose start points are then checked with the true loop.

    Returns
    -------
    (x, psi) : (ndarray of (r0, r1, r2), float), or (None, inf) without a stable cell.
    """
    if cells is None:
        scout = model if model.ideal else ideal_companion(model)
        cells = ideal_slice(scout, r1).cells
    if not cells:
        return None, math.inf
    X = start_points({float(r1): cells})
    coarse = evaluator.psi_grid(X)
    good = _stable_best(model, X, coarse, want=8)
    if good.size == 0:
        return None, math.inf
    X, coarse = X[good], coarse[good]

    def accept(x):
        return decide_unstable(model, x[None, :])[0] == 0

    best = None
    for i in pick_distinct(X, coarse, 2, np.maximum(np.ptp(X, axis=0), 1e-6), min_dist=0.1):
        res = minimise_psi(evaluator, X[i], free=(True, False, True), lower=(1e-12, -2, -np.inf),
                           accept=accept)
        if best is None or res.psi.psi < best.psi.psi:
            best = res
    return best.x, best.psi.psi


def min_psi_curve(model: LoopModel, r1_values, wts: Weights | None = None):
    """min over (r0, r2) of Psi for each r1 (the paper's "Psi versus r1" figure).

    Parameters
    ----------
    model : LoopModel
    r1_values : array_like
    wts : Weights, optional

    Returns
    -------
    (r1, psi, x) : ndarrays
        The r1 values, the minimum Psi of each slice (inf where no stable
        cell) and the slice optima (n, 3).
    """
    wts = wts or make_weights()
    r1_values = np.asarray(r1_values, dtype=float)
    scout = model if model.ideal else ideal_companion(model)
    slices = [ideal_slice(scout, float(r1)) for r1 in r1_values]
    pts = np.vstack([c for sl in slices for c in sl.cells]) if any(sl.cells for sl in slices) \
        else np.zeros((1, 2))
    R0 = model.op.R0
    ev = PsiEvaluator(model, wts, gain_box=(1.5 * float(np.max(pts[:, 1])) + 1,
                                            float(np.max(np.abs(r1_values))) + 1,
                                            1.5 * float(np.max(np.abs(pts[:, 0] - R0))) + 1))
    psis = np.full(len(r1_values), math.inf)
    xs = np.full((len(r1_values), 3), np.nan)
    for k, (r1, sl) in enumerate(zip(r1_values, slices)):
        x, p = slice_optimum(model, float(r1), ev, sl.cells)
        if x is not None:
            psis[k], xs[k] = p, x
    return r1_values, psis, xs
