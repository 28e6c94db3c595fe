"""Local minimisation of Psi(x) = sup_w f(x, w): a sequential-QP minimax method.

Psi is the maximum of smooth functions (the peaks of f over w), so it has kinks
where two peaks are equal, and its minimum usually sits on such a kink.  Each
iteration linearises every peak (w fixed at the peaks of the current and the
previous iterate: the local-reduction method for semi-infinite problems) and
solves

    min_d  max_k (f_k + g_k . d) + 1/2 d' B d,

B the multiplier-weighted Hessian of the peaks (exact second derivatives,
made positive definite) plus a Levenberg-Marquardt term mu I.  Its dual is a
small quadratic programme over the simplex, solved exactly by an active-set
method (:func:`simplex_qp`).  A step is accepted when the true Psi (recomputed
with all peaks) decreases by a fair share of the predicted decrease and the
trial point passes ``accept`` (the stability guard); otherwise mu grows.
Converges superlinearly on kinks.  Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["simplex_qp", "MinimaxResult", "minimise_psi", "merge_frequencies"]


def simplex_qp(M: np.ndarray, f: np.ndarray, iterations: int = 200,
               n_simplex: int | None = None, start=None) -> np.ndarray:
    """argmin of q(l) = 1/2 l' M l - f' l (M symmetric positive semidefinite) over
    the simplex, or over (simplex of the first ``n_simplex`` entries) x (orthant of the rest).

    Parameters
    ----------
    M : ndarray, shape (m, m)
    f : ndarray, shape (m,)
    iterations : int
    n_simplex : int, optional
        Entries 0..n_simplex-1 are the peaks' multipliers (>= 0, summing to 1);
        the others the multipliers of inequality constraints (>= 0). Default: all m.
    start : ndarray, optional
        A feasible first iterate (e.g. the previous sub-problem's multipliers): its
        positive entries are the first working set (a warm start).

    Returns
    -------
    ndarray, shape (m,)

    Notes
    -----
    Primal active-set method (Nocedal & Wright, Numerical Optimization, 16.3)
    with the working set = multipliers fixed at zero.  The equality-constrained
    step on the free multipliers is solved in the null space of the sum
    constraint by an eigen-decomposition of the reduced Hessian, so a singular M
    (it has rank <= number of gains) is handled: a direction of zero curvature
    along which q decreases is followed to the next bound.
    """
    m = len(f)
    ns = m if n_simplex is None else int(n_simplex)
    lam = np.zeros(m)
    if start is not None and len(start) == m and min(start) >= 0 and sum(start[:ns]) > 0:
        lam = np.array(start, dtype=float)
        lam[:ns] /= lam[:ns].sum()
    else:
        lam[int(np.argmax(f[:ns]))] = 1.0
    free = lam > 0
    scale = max(1.0, float(np.abs(M).max()), float(np.abs(f).max()))
    tiny, small = 1e-12 * scale, 1e-13 * scale
    for _ in range(iterations):
        r = M @ lam - f
        F = free.nonzero()[0]
        p = np.zeros(m)
        unbounded = False
        k = F.size
        # F is ascending and the simplex entries come first: its first s are the peaks'
        s = k if ns == m else int(np.count_nonzero(F < ns))
        if k > 1 or (k == 1 and s == 0):
            # a basis of the null space of eF' p_F = 0: unit vectors of the free constraint
            # multipliers, differences e_j - e_last of the free peak multipliers (not
            # orthonormal; the reduced problem and its flat directions do not need it)
            Z = _null_basis(k, s)
            MF = M if k == m else M[F][:, F]
            Hr = Z.T @ MF @ Z
            gr = Z.T @ r[F]
            if Hr.shape[0] == 1:
                # one free direction: its eigen-decomposition is itself (LAPACK's for n = 1)
                h1, g1 = float(Hr[0, 0]), float(gr[0])
                if h1 <= tiny:
                    if abs(g1) > small:
                        y = -np.array([g1])          # zero curvature, descent
                        unbounded = True
                    else:
                        y = np.zeros(1)
                else:
                    y = -np.array([g1 / h1])
            else:
                ev, V = np.linalg.eigh(0.5 * (Hr + Hr.T))
                gv = V.T @ gr
                flat = ev <= tiny
                if (flat & (np.abs(gv) > small)).any():
                    y = -V[:, flat] @ gv[flat]          # zero curvature, descent
                    unbounded = True
                else:
                    y = -V[:, ~flat] @ (gv[~flat] / ev[~flat])
            p[F] = Z @ y
        if np.abs(p).max() <= 1e-12:         # no move on this face (rounding level)
            # optimal on this face? multipliers of the zero bounds
            nu = float(r[F[:s]].sum() / s) if s else 0.0
            W = (~free).nonzero()[0]
            if W.size == 0:
                return lam
            mult = r[W] - nu * (W < ns)
            j = int(np.argmin(mult))
            if mult[j] >= -tiny:
                return lam
            free[W[j]] = True
            continue
        neg = p < -1e-300
        with np.errstate(divide="ignore"):
            ratios = np.where(neg & free, lam / np.where(neg, -p, 1.0), np.inf)
        jblock = int(np.argmin(ratios))
        alpha = ratios[jblock]
        if not unbounded and alpha >= 1.0:
            lam = lam + p
        else:
            if not np.isfinite(alpha):
                return lam          # cannot happen on the simplex; guard
            lam = lam + alpha * p
            lam[jblock] = 0.0
            free[jblock] = False
        lam = np.maximum(lam, 0.0)
        lam[:ns] /= lam[:ns].sum()
    return lam


#: the null-space bases of simplex_qp's working sets, by (free multipliers, free peak multipliers)
_NULL_BASES: dict = {}


def _null_basis(k: int, s: int) -> np.ndarray:
    """Columns spanning {p in R^k: p_0 + ... + p_(s-1) = 0}: unit vectors e_j of the free
    constraint multipliers (j >= s) and e_j - e_(s-1) of the free peak multipliers (j < s - 1).
    Cached (read-only): the working sets repeat."""
    Z = _NULL_BASES.get((k, s))
    if Z is None:
        Z = np.eye(k)
        if s:
            Z[s - 1, :s] = -1.0
            Z = Z[:, [j for j in range(k) if j != s - 1]]
        Z.setflags(write=False)
        Z = _NULL_BASES[(k, s)] = Z
    return Z


@dataclass
class MinimaxResult:
    """Where a local descent of :func:`minimise_psi` ended.

    Attributes
    ----------
    x : ndarray
        The point (r0, r1, r2).
    psi : PsiResult
        Psi at x with its peaks.
    iterations : int
    evaluations : int
        Psi evaluations.
    converged : bool
        The predicted decrease fell below the tolerance (or the descent joined ``join``).
    joined : bool
        The descent stopped in the neighbourhood of the ``join`` point.
    """

    x: np.ndarray
    psi: object          # cost.PsiResult at x
    iterations: int
    evaluations: int
    converged: bool
    joined: bool = False


def merge_frequencies(omegas: np.ndarray, rel: float = 1e-7) -> np.ndarray:
    """Sorted frequencies with near-duplicates merged.

    Parameters
    ----------
    omegas : ndarray
        [rad/s] (non-finite entries dropped).
    rel : float
        Relative distance below which two are one.

    Returns
    -------
    ndarray
    """
    w = np.sort(omegas[np.isfinite(omegas)])
    if w.size < 2:
        return w
    keep = np.append(True, np.diff(w) > rel * w[1:])
    return w[keep]


def _pd(B: np.ndarray, floor: float) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (B + B.T))
    w = np.maximum(np.abs(w), floor)
    return (V * w) @ V.T


def minimise_psi(evaluator, x0, *, free=(True, True, True), lower=None, upper=None,
                 accept=None, max_iterations: int = 80, tol: float = 1e-11,
                 scale=None, constraints=None, join=None) -> MinimaxResult:
    """Minimise Psi from x0 = (r0, r1, r2) over the ``free`` coordinates.

    Parameters
    ----------
    evaluator : PsiEvaluator or compatible
        See below.
    x0 : array_like
        Start (r0, r1, r2).
    free : sequence of bool
    lower, upper : array_like, optional
    accept : callable, optional
    max_iterations : int
    tol : float
    scale : array_like, optional
    constraints : callable, optional
    join : tuple, optional

    Returns
    -------
    MinimaxResult

    Notes
    -----

    ``evaluator``: a :class:`aqm_tuner.cost.PsiEvaluator` (or anything with
    ``evaluate(x)`` -> PsiResult, ``derivatives(x, peaks)``,
    ``peak_derivatives(x, peaks)``, ``limit_derivatives(x)`` and optionally
    ``merge_peaks(peaks)``; the peaks are whatever ``evaluate`` reports in
    ``peak_omegas``).  ``lower``/``upper``: bounds (trial points are
    clipped).  ``accept(x) -> bool``: the stability guard; rejected points count
    as failed steps.  Stops when the predicted decrease is below ``tol * Psi``.
    ``scale``: the size of each coordinate's range (the steps are computed in
    x / scale, so that the Levenberg-Marquardt term treats the coordinates
    alike: r1 and r2 grow with the window W0 while r0 does not).
    ``constraints(x) -> (c, J)``: values c (m,) and gradients J (m, 3) of smooth
    constraints c(x) <= 0 that are linearised in each sub-problem (the decay
    constraint: the real parts of the rightmost roots plus sigma); ``accept``
    remains the guard of every accepted step.  ``join = (x_best, psi_best)``:
    stop as soon as an accepted iterate is within 1e-3 (in units of ``scale``)
    of x_best with Psi within 1e-6 of psi_best (another start's optimum: this
    start has reached it).
    """
    free = np.asarray(free, bool)
    S = np.ones(3) if scale is None else np.asarray(scale, float)
    Sf = S[free]
    merge = getattr(evaluator, "merge_peaks", merge_frequencies)
    x = np.asarray(x0, dtype=float).copy()
    lo = np.full(3, -np.inf) if lower is None else np.asarray(lower, float)
    hi = np.full(3, np.inf) if upper is None else np.asarray(upper, float)
    R = evaluator.evaluate(x, relative_floor=0.2)
    n_eval = 1
    F = R.psi
    memory = np.zeros(0)
    lam_prev = None
    omegas_prev = None
    mu = None
    converged = False
    stalled = False
    it = 0
    # the peaks' and the limit's derivatives at x (x and R are unchanged after a rejected step)
    at_x = None
    for it in range(1, max_iterations + 1):
        if at_x is None:
            om0 = merge(R.peak_omegas)
            at_x = (om0, *evaluator.peak_derivatives(x, om0), evaluator.limit_derivatives(x))
        om, f, G, H, lim = at_x
        if memory.size:
            fm, Gm, Hm = evaluator.derivatives(x, memory)
            f, G, H = np.append(f, fm), np.vstack([G, Gm]), np.concatenate([H, Hm])
            om = np.append(om, memory)
        if lim is not None and np.isfinite(lim[0]):
            f = np.append(f, lim[0])
            G = np.vstack([G, lim[1][None, :]])
            H = np.concatenate([H, lim[2][None, :, :]])
        Gf = G[:, free] * Sf[None, :]
        Hf = H[:, free][:, :, free] * Sf[None, :, None] * Sf[None, None, :]
        # multipliers of the previous QP carried to the matching peaks, else the max peak
        lam = np.zeros(len(f))
        if lam_prev is not None and omegas_prev is not None:
            for w_, l_ in zip(omegas_prev, lam_prev):
                j = np.argmin(np.abs(om - w_)) if om.size and np.isfinite(w_) else len(f) - 1
                lam[j] += l_
        if lam.sum() <= 0:
            lam[np.argmax(f)] = 1.0
        lam /= lam.sum()
        B = np.tensordot(lam, Hf, axes=1)
        scale = max(1e-12, float(np.max(np.abs(Gf))) ** 2 / max(F, 1e-300))
        B = _pd(B, 1e-8 * max(scale, float(np.max(np.abs(B)))))
        if mu is None:
            mu = 1e-3 * float(np.max(np.abs(np.diag(B))))
        if constraints is not None:
            cv, cJ = constraints(x)
            cJ = np.atleast_2d(cJ)[:, free] * Sf[None, :] if len(cv) else np.zeros((0, Sf.size))
        else:
            cv, cJ = np.zeros(0), np.zeros((0, Sf.size))
        A = np.vstack([Gf, cJ])
        h = np.concatenate([f, cv])
        while True:
            Bm = B + mu * np.eye(B.shape[0])
            Binv = np.linalg.inv(Bm)
            M = A @ Binv @ A.T
            z = simplex_qp(M, h, n_simplex=len(f),
                           start=np.concatenate([lam, np.zeros(len(cv))]))
            l = z[:len(f)]
            d = -Binv @ (A.T @ z)
            model = float(np.max(f + Gf @ d) + 0.5 * d @ Bm @ d)
            pred = F - model
            if 0 <= pred <= tol * F:
                converged = True
                break
            if pred < 0:          # numerical failure of the sub-problem: damp and retry
                mu *= 6.0
                if mu > 1e12 * max(1.0, float(np.max(np.abs(np.diag(B))))):
                    stalled = True
                    break
                continue
            xt = x.copy()
            xt[free] += Sf * d
            xt = np.clip(xt, lo, hi)
            Rt = evaluator.evaluate(xt, relative_floor=0.2)
            n_eval += 1
            actual = F - Rt.psi
            ok = actual >= 0.1 * pred and (accept is None or accept(xt))
            if ok:
                memory = np.zeros(0)
                x, R, F = xt, Rt, Rt.psi
                at_x = None
                if join is not None and F <= join[1] * (1 + 1e-6) \
                        and np.linalg.norm((x - join[0]) / S) < 1e-3:
                    return MinimaxResult(x=x, psi=R, iterations=it, evaluations=n_eval,
                                         converged=True, joined=True)
                lam_prev, omegas_prev = l, np.append(om, np.inf) if lim is not None else om
                mu = max(mu / 4.0, 1e-12 * float(np.max(np.abs(np.diag(B)))))
                break
            # learn the new peaks of the rejected point, damp the step
            new = merge(np.concatenate([memory, Rt.peak_omegas]))
            grew = new.size > memory.size
            memory = new
            mu *= 6.0
            if mu > 1e12 * max(1.0, float(np.max(np.abs(np.diag(B))))):
                stalled = True
                break
            if grew:              # re-linearise with the rejected point's peaks as well
                break
        if converged or stalled:
            break
    return MinimaxResult(x=x, psi=R, iterations=it, evaluations=n_eval, converged=converged)
