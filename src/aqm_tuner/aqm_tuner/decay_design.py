"""The decay-constrained search: the decay constraint linearised for the descent, and the
same decay rate on further networks (docs/tuning.md, section 15).

:func:`aqm_tuner.design.design` with ``decay = sigma`` minimises Psi over the gains
that place every characteristic root left of Re s = -sigma; :func:`decay_constraints`
is the constraint its descent linearises (the guard and the certificate decide), and
:class:`OtherNetwork` the same constraint for one more network in the design network's
coordinates (``decay_networks``).  Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .decay import MaxDecay, max_decay, shifted_counts
from .linear_model import LoopModel, loop_model
from .roots import QuasiPolynomial, polish_roots, rightmost_roots
from .stability import decide_unstable

__all__ = ["DECAY_MARGIN", "POLISH_MARGIN", "NetworkDecay", "OtherNetwork", "check_decay", "decay_constraints",
           "decay_start_points", "joint_constraints", "other_networks", "unreachable_decay_reason"]


def check_decay(decay) -> float:
    """The decay rate sigma [1/s] as a float >= 0; ValueError naming the value and range."""
    try:
        sigma = float(decay)
    except (TypeError, ValueError):
        raise ValueError(f"decay = {decay!r} is not a number: must be >= 0 1/s") from None
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"decay = {decay!r} 1/s is out of range: must be >= 0 and below the "
                         f"network's max_decay (0: plain stability)")
    return sigma


def unreachable_decay_reason(model: LoopModel, sigma: float, md: MaxDecay) -> str:
    """Why no PID reaches the decay rate sigma on ``model`` (md: its max_decay)."""
    op = model.op
    return (f"decay = {sigma:g} 1/s is out of range: no PID places every root left of "
            f"Re s = -{sigma:g} for N = {op.N:g}, C = {op.C:g}, Tp = {op.Tp:g}, q0 = {op.q0:g}; "
            f"must be < max_decay = {md.sigma:.6g} 1/s, the best decay rate any PID reaches "
            f"({md.method} at r = ({md.r.r0:.6g}, {md.r.r1:.6g}, {md.r.r2:.6g}))")


@dataclass(frozen=True)
class NetworkDecay:
    """The decay certificate of a design on one more network (:func:`aqm_tuner.design.design`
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


#: the decay-constrained descent keeps the rightmost roots this far (relative) inside the line
DECAY_MARGIN = 1e-4
#: ... and in the final polish of the best start (issue 18, item 11: with the margin above the
#: descent stopped at Psi 3.2345874 for sigma = 1.28334 where a feasible Psi 3.2345396 exists;
#: at 1e-6 the certificate's root finder can miss the double real root on the line)
POLISH_MARGIN = 1e-5


def decay_constraints(model: LoopModel, sigma: float, margin: float = DECAY_MARGIN):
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
    target = sigma * (1.0 + margin)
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


class OtherNetwork:
    """The decay constraint on one more network, in the design network's coordinates:
    the same gains (Kp, Ki, Kd) map r -> (k r0, k r1, k (r2 - R0) + R0'), k = K' / K
    (the same q0, loop and calibration)."""

    def __init__(self, model: LoopModel, net, sigma: float):
        N, C, Tp = (float(v) for v in net)
        op = model.op
        self.net = (N, C, Tp)
        self.model = loop_model(**{**model.description(), "N": N, "C": C, "Tp": Tp})
        self.k = self.model.K / model.K
        self.R0, self.R0e = op.R0, self.model.op.R0
        self.sigma = sigma
        self._cons = {}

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

    def cons(self, x, margin: float = DECAY_MARGIN):
        if margin not in self._cons:
            self._cons[margin] = decay_constraints(self.model, self.sigma, margin)
        v, g = self._cons[margin](self.map(x))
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


def other_networks(model: LoopModel, sigma: float, decay_networks) -> list:
    """:class:`OtherNetwork` for each (N, C, Tp) of ``decay_networks`` (None: none);
    ValueError for a malformed entry or networks without a decay rate."""
    nets = [] if decay_networks is None else list(decay_networks)
    if nets and not sigma > 0:
        raise ValueError("decay_networks needs decay > 0: they are networks on which the decay "
                         "rate must hold as well")
    out = []
    for net in nets:
        try:
            if len(net) != 3:
                raise TypeError
            out.append(OtherNetwork(model, net, sigma))
        except TypeError:
            raise ValueError(f"decay_networks entry {net!r} is not (N, C, Tp)") from None
    return out


def decay_start_points(plain_X: np.ndarray, md: MaxDecay, others=()) -> np.ndarray:
    """Start points of a decay-constrained search, rows (r0, r1, r2) with r0 > 0.

    The decay-constrained set is a neighbourhood of the max-decay PID (in it for every
    sigma < max_decay): the plain search's start points, points on the rays from the
    max-decay PID towards them (and from each further network's max-decay PID, in the
    design network's coordinates) and clouds around those centres at shrinking scales
    (fixed random seed: deterministic).
    """
    spread = np.ptp(plain_X, axis=0)
    gen = np.random.default_rng(0)
    centres = [md.r.as_array()] + [o.unmap(max_decay(o.model).r.as_array()) for o in others]
    t = np.array([0.05, 0.1, 0.2, 0.35, 0.5, 0.7])
    extra = []
    for xs in centres:
        rays = xs[None, None, :] + t[None, :, None] * (plain_X[:, None, :] - xs[None, None, :])
        clouds = [xs + f * spread * gen.standard_normal((150, 3))
                  for f in (0.1, 0.03, 0.01, 0.003)]
        extra += [xs[None, :], rays.reshape(-1, 3)] + clouds
    X = np.vstack([plain_X] + extra)
    return X[X[:, 0] > 0]


def joint_constraints(model: LoopModel, sigma: float, others=(), margin: float = DECAY_MARGIN):
    """The descent's linearised decay constraints on the design network and on each
    further network, stacked: ``cons(x) -> (values, gradients)`` (None for sigma = 0)."""
    if not sigma > 0:
        return None
    own = decay_constraints(model, sigma, margin)
    if not others:
        return own

    def cons(x):
        parts = [own(x)] + [o.cons(x, margin) for o in others]
        return (np.concatenate([p[0] for p in parts]),
                np.vstack([np.atleast_2d(p[1]) for p in parts]))
    return cons
