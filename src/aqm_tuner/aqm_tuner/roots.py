"""Rightmost characteristic roots of a retarded quasi-polynomial.

A quasi-polynomial ``chi(s) = sum_k p_k(s) exp(-s h_k)`` (``h_0 = 0 < h_1 < ...``)
is given as a list ``[(h_k, coeffs_k), ...]`` with coefficients in descending
powers of s (numpy.polyval order).  It is *retarded* when ``deg p_0 = n`` and
``deg p_k < n`` for k >= 1: the highest derivative of the delay equation

    y^(n)(t) = -(1/c_n) sum_k sum_i p_{k,i} y^(i)(t - h_k)

is not delayed.  Then only finitely many roots lie in any right half plane
Re s > -gamma, and their real parts are what decides stability.

Two independent methods:

* :func:`rightmost_roots` discretises the infinitesimal generator of the delay
  equation by Chebyshev collocation on [-h_max, 0] (Breda, Maset, Vermiglio,
  SIAM J. Sci. Comput. 27, 2005), takes the eigenvalues with the largest real
  parts and polishes each by Newton's method on chi itself, so the returned
  roots are roots of chi to machine precision, not of the discretisation.
* :func:`count_rhp_roots` counts the roots in Re s > 0 by the argument
  principle on the boundary of the half disc |s| <= rho, Re s >= 0, where rho
  is a proven bound on the modulus of any root with Re s >= 0
  (:func:`rhp_root_bound`).

Pure numpy; thread-safe (no module state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = [
    "QuasiPolynomial",
    "rightmost_roots",
    "polish_roots",
    "ROOT_BACKWARD_ERROR",
    "spectral_abscissa",
    "rhp_root_bound",
    "count_rhp_roots",
]


@dataclass(frozen=True)
class QuasiPolynomial:
    """chi(s) = sum_k polyval(coeffs_k, s) exp(-s delays_k); delay-free term first."""

    delays: tuple
    coeffs: tuple

    @classmethod
    def from_terms(cls, terms) -> "QuasiPolynomial":
        terms = sorted(((float(h), np.trim_zeros(np.asarray(c, float), "f")) for h, c in terms),
                       key=lambda t: t[0])
        if not terms or terms[0][0] != 0.0:
            raise ValueError("the quasi-polynomial needs a delay-free term")
        if any(h < 0 for h, _ in terms):
            raise ValueError("delays must be >= 0")
        n = terms[0][1].size - 1
        if n < 1 or any(c.size - 1 >= n for _, c in terms[1:]):
            raise ValueError("not retarded: every delayed term must have lower degree than the "
                             "delay-free term")
        return cls(tuple(h for h, _ in terms), tuple(c for _, c in terms))

    @property
    def degree(self) -> int:
        return self.coeffs[0].size - 1

    @property
    def max_delay(self) -> float:
        return self.delays[-1]

    def __call__(self, s):
        s = np.asarray(s, dtype=complex)
        out = np.zeros_like(s)
        for h, c in zip(self.delays, self.coeffs):
            out = out + np.polyval(c, s) * np.exp(-h * s)
        return out

    @cached_property
    def _derivative_terms(self):
        """(h_k, p_k, p_k', |p_k|) per term: chi' and the terms' size without recomputing."""
        return tuple((h, c, np.polyder(c) if c.size > 1 else np.zeros(1), np.abs(c))
                     for h, c in zip(self.delays, self.coeffs))

    def value_and_terms(self, s):
        """chi(s), as :meth:`__call__`, and the terms' (h_k, p_k', p_k(s), exp(-s h_k)) for
        :meth:`derivative_from` (Newton needs chi' at the same s: the same values, once)."""
        s = np.asarray(s, dtype=complex)
        out = np.zeros_like(s)
        terms = []
        for h, c, dc, _ in self._derivative_terms:
            pc, e = np.polyval(c, s), np.exp(-h * s)
            terms.append((h, dc, pc, e))
            out = out + pc * e
        return out, terms

    @staticmethod
    def derivative_from(s, terms):
        """chi'(s), as :meth:`derivative`, from :meth:`value_and_terms` at the same s."""
        s = np.asarray(s, dtype=complex)
        out = np.zeros_like(s)
        for h, dc, pc, e in terms:
            out = out + (np.polyval(dc, s) - h * pc) * e
        return out

    def derivative(self, s):
        """chi'(s) = sum_k (p_k'(s) - h_k p_k(s)) exp(-s h_k)."""
        return self.derivative_from(s, self.value_and_terms(s)[1])

    def magnitude(self, s):
        """sum_k sum_i |c_{k,i}| |s|^i |exp(-s h_k)|: the size of chi's terms at s, the
        scale of the rounding error of chi(s) (its backward-error denominator)."""
        s = np.asarray(s, dtype=complex)
        a = np.abs(s)
        out = np.zeros(s.shape)
        for h, _, _, m in self._derivative_terms:
            out = out + np.polyval(m, a) * np.exp(-h * s.real)
        return out


def _cheb(N: int):
    """Chebyshev points x_j = cos(j pi / N) and the differentiation matrix (Trefethen)."""
    j = np.arange(N + 1)
    x = np.cos(np.pi * j / N)
    c = np.where((j == 0) | (j == N), 2.0, 1.0) * (-1.0) ** j
    X = x[:, None] - x[None, :]
    Dm = np.outer(c, 1.0 / c) / (X + np.eye(N + 1))
    Dm = Dm - np.diag(Dm.sum(axis=1))
    return x, Dm


def _lagrange_row(x: np.ndarray, t: float) -> np.ndarray:
    """Weights w with sum_j w_j f(x_j) = interpolant of f at t (barycentric)."""
    N = x.size - 1
    j = np.arange(N + 1)
    wb = np.where((j == 0) | (j == N), 0.5, 1.0) * (-1.0) ** j
    d = t - x
    hit = np.abs(d) < 1e-14
    if hit.any():
        out = np.zeros(N + 1)
        out[np.argmax(hit)] = 1.0
        return out
    q = wb / d
    return q / q.sum()


def _generator_matrix(qp: QuasiPolynomial, N: int) -> np.ndarray:
    """Collocation matrix of the infinitesimal generator, size n (N + 1)."""
    n = qp.degree
    lead = qp.coeffs[0][0]
    h = qp.max_delay
    # companion blocks: x = (y, y', ..., y^(n-1)), x' = A0 x(t) + sum_k A_k x(t - h_k)
    blocks = []
    for k, c in enumerate(qp.coeffs):
        A = np.zeros((n, n))
        if k == 0:
            A[:-1, 1:] = np.eye(n - 1)
        # last row: y^(n) = -(1/lead) sum_i p_{k,i} y^(i); coeffs descending -> ascending
        asc = c[::-1] if k else c[::-1][:n]
        A[-1, :asc.size] -= asc / lead
        blocks.append(A)
    x, Dm = _cheb(N)
    M = np.zeros((n * (N + 1), n * (N + 1)))
    # rows j >= 1: derivative of the state function at theta_j = h (x_j - 1) / 2
    M[n:, :] = np.kron((2.0 / h) * Dm[1:, :], np.eye(n))
    # row 0: the delay equation at theta = 0
    for hk, A in zip(qp.delays, blocks):
        w = _lagrange_row(x, 1.0 - 2.0 * hk / h)
        M[:n, :] += np.kron(w[None, :], A)
    return M


#: a Newton iterate is a root of chi when |chi(s)| is this small against chi's terms at s
ROOT_BACKWARD_ERROR = 1e-12


def _newton(qp: QuasiPolynomial, s0: np.ndarray, iterations: int = 30, deflate=()):
    """Polish approximate roots by Newton on chi; returns (roots, converged mask).

    An iterate has converged when the last step is at rounding level, or when its
    backward error |chi(s)| / (size of chi's terms at s) and that of the iterate before
    are at most :data:`ROOT_BACKWARD_ERROR`: at a (nearly) multiple root chi' is tiny, so the
    step f / f' stays far above rounding level in relative terms while chi(s) itself
    is already zero to machine precision; such a root must not be dropped (it is
    often the rightmost one, e.g. the double real root on the line Re s = -sigma of
    a decay-constrained optimum).  ``deflate``: known roots r; Newton then runs on
    chi(s) / prod (s - r), which does not converge to them (the step is
    chi / (chi' - chi sum 1 / (s - r))); convergence is still judged on chi.
    """
    s = np.array(s0, dtype=complex)
    small = np.zeros(s.shape, bool)
    tiny = np.zeros(s.shape, bool)
    known = np.asarray(deflate, dtype=complex)
    for it in range(iterations + 1):
        f, terms = qp.value_and_terms(s)
        # a tiny residual counts from the second iterate on that has it: one more step
        # from such a point lands on a simple root to rounding level
        was, tiny = tiny, np.abs(f) <= ROOT_BACKWARD_ERROR * qp.magnitude(s)
        ok = small | (tiny & was)
        if ok.all() or it == iterations:
            break
        df = qp.derivative_from(s, terms)
        if known.size:
            with np.errstate(divide="ignore", invalid="ignore"):
                df = df - f * np.sum(1.0 / (s[..., None] - known), axis=-1)
        with np.errstate(invalid="ignore"):           # a non-finite start stays non-finite
            step = np.where(df != 0, f / np.where(df != 0, df, 1.0), 0.0)
        s = s - step
        small = np.abs(step) <= 1e-13 * np.maximum(1.0, np.abs(s))
    return s, ok


def _real_at_rounding(roots: np.ndarray) -> np.ndarray:
    """Imaginary parts at rounding level made 0."""
    return np.where(np.abs(roots.imag) < 1e-10 * np.maximum(1, np.abs(roots)), roots.real, roots)


def _distinct_upper(roots: np.ndarray) -> list:
    """Finite roots in the closed upper half plane (imaginary parts at rounding level
    made 0; a root Newton reached in the lower half plane as its conjugate, also a root of
    the real chi), sorted by decreasing real part, near-duplicates (two starts that polish
    to one root) merged.

    (Near a double real root an upper-half-plane start can converge to the lower one of the
    nearly real pair: dropping it lost the rightmost root of a decay-constrained optimum,
    where such a pair sits on the line Re s = -sigma.)"""
    roots = _real_at_rounding(roots[np.isfinite(roots)])
    roots = np.where(roots.imag < 0, np.conj(roots), roots)
    out: list[complex] = []
    for r in roots[np.argsort(-roots.real)]:
        if all(abs(r - q) > 1e-8 * max(1.0, abs(r)) for q in out):
            out.append(complex(r))
    return out


def _same_root(r: complex, q: complex) -> bool:
    return abs(r - q) <= 1e-8 * max(1.0, abs(r))


def polish_roots(terms, s0) -> np.ndarray:
    """Roots of chi reached by Newton's method from the points s0 (e.g. the roots of a
    nearby quasi-polynomial: tracking roots along a path of gains).

    Parameters
    ----------
    terms : QuasiPolynomial or list of (delay, coeffs)
    s0 : array_like of complex
        Starting points.

    Returns
    -------
    ndarray of complex
        [1/s]; the distinct converged roots in the closed upper half plane, sorted by
        decreasing real part.  Nothing is said about roots no start was near.

    Notes
    -----
    A start that fails, or that reaches a root an earlier start reached (two real
    roots that have just collided into a complex pair: Newton from a real point stays
    real), or a complex start that reached a real root (a pair that has just split
    into two real roots: the other one), is tried once more from
    the start moved off the real axis, with Newton deflated by the roots found so
    far (and their conjugates), so that it converges to another root.
    """
    qp = terms if isinstance(terms, QuasiPolynomial) else QuasiPolynomial.from_terms(terms)
    s0 = np.atleast_1d(np.asarray(s0, dtype=complex))
    roots, ok = _newton(qp, s0)
    roots = _real_at_rounding(roots)
    found: list[complex] = []
    retry = []
    for start, r, k in zip(s0, roots, ok):
        r = complex(r.real, abs(r.imag))
        if k and np.isfinite(r) and not any(_same_root(r, q) for q in found):
            found.append(r)
            if abs(start.imag) > 1e-10 * max(1.0, abs(start)) and r.imag == 0:
                retry.append(start)          # a pair that split: its other real root
        else:
            retry.append(start)
    for start in retry:
        known = found + [q.conjugate() for q in found if q.imag != 0]
        nudge = complex(start.real, abs(start.imag) + 1e-3 * (1.0 + abs(start)))
        r, k = _newton(qp, np.array([nudge]), deflate=known)
        r = complex(_real_at_rounding(r)[0])
        r = complex(r.real, abs(r.imag))
        if k[0] and np.isfinite(r) and not any(_same_root(r, q) for q in found):
            found.append(r)
    return np.array(_distinct_upper(np.array(found, dtype=complex)), dtype=complex)


def rightmost_roots(terms, count: int = 8, N: int | None = None):
    """The rightmost roots of chi (upper half plane and real), sorted by real part.

    Parameters
    ----------
    terms : QuasiPolynomial or list of (delay, coeffs)
    count : int
        How many.
    N : int, optional
        Chebyshev degree of the collocation (default 24).

    Returns
    -------
    ndarray of complex
        [1/s]; every entry is a Newton-polished root of chi itself (the last Newton
        step at rounding level, or the backward error at most
        :data:`ROOT_BACKWARD_ERROR`, which keeps multiple and nearly multiple roots).
    """
    qp = terms if isinstance(terms, QuasiPolynomial) else QuasiPolynomial.from_terms(terms)
    if qp.max_delay == 0.0:
        roots = np.roots(np.sum([np.pad(c, (qp.degree + 1 - c.size, 0)) for c in qp.coeffs],
                                axis=0))
        return np.sort_complex(roots[roots.imag >= -1e-12])[::-1][:count]
    if N is None:
        N = 24
    ev = np.linalg.eigvals(_generator_matrix(qp, N))
    ev = ev[ev.imag >= -1e-9]
    ev = ev[np.argsort(-ev.real)][: 3 * count]
    roots, ok = _newton(qp, ev)
    return np.array(_distinct_upper(roots[ok])[:count], dtype=complex)


def spectral_abscissa(terms, N: int | None = None) -> float:
    """max Re s over the roots of chi (< 0: exponentially stable).

    Parameters
    ----------
    terms : QuasiPolynomial or list of (delay, coeffs)
    N : int, optional

    Returns
    -------
    float
        [1/s].
    """
    r = rightmost_roots(terms, count=4, N=N)
    return float(np.max(r.real)) if r.size else -math.inf


def rhp_root_bound(terms) -> float:
    """rho such that every root with Re s >= 0 has |s| < rho.

    Parameters
    ----------
    terms : QuasiPolynomial or list of (delay, coeffs)

    Returns
    -------
    float
        [1/s].

    Notes
    -----

    In Re s >= 0, |exp(-s h)| <= 1, so a root satisfies
    |p_0(s)| <= sum_{k>=1} |p_k(s)|; with |p_0(s)| >= |c_n| rho^n - sum_{i<n} |c_i| rho^i
    this fails for every |s| >= rho once
    |c_n| rho^n > sum_i (|c_{0,i}| + sum_k |c_{k,i}|) rho^i  (i < n),
    which holds for all larger rho as soon as it holds at rho >= 1 (Cauchy bound).
    """
    qp = terms if isinstance(terms, QuasiPolynomial) else QuasiPolynomial.from_terms(terms)
    n = qp.degree
    mag = np.zeros(n)
    for k, c in enumerate(qp.coeffs):
        asc = np.abs(c[::-1])
        if k == 0:
            lead = asc[n]
            asc = asc[:n]
        mag[:asc.size] += asc
    # Cauchy: rho = 1 + max_i mag_i / |c_n| bounds the roots of |c_n| x^n - sum mag_i x^i
    return 1.0 + float(np.max(mag)) / lead


def count_rhp_roots(terms, points_per_unit: float = 40.0) -> int:
    """Number of roots with Re s > 0 by the argument principle (with multiplicity).

    Parameters
    ----------
    terms : QuasiPolynomial or list of (delay, coeffs)
    points_per_unit : float
        Contour sampling density.

    Returns
    -------
    int
        -1 when the phase cannot be resolved.

    Raises
    ------
    ValueError
        When a root lies on (or extremely near) the imaginary axis.

    Notes
    -----

    The contour: the imaginary axis from -j rho to j rho (symmetry: only
    [0, j rho] is sampled) and the half circle |s| = rho, Re s >= 0.  A root on
    the imaginary axis makes the count ill-defined: ValueError; -1 when the
    phase cannot be resolved even on a 50x finer sampling.
    """
    qp = terms if isinstance(terms, QuasiPolynomial) else QuasiPolynomial.from_terms(terms)
    rho = rhp_root_bound(qp)
    h = qp.max_delay
    # sampling: resolve the exp(-j w h) oscillation and the polynomial growth
    n_axis = int(max(400, points_per_unit * rho * (1.0 + h)))
    w = np.linspace(0.0, rho, n_axis)
    theta = np.linspace(np.pi / 2, 0.0, int(max(400, 8 * qp.degree * (1 + rho * h))))
    s = np.concatenate([1j * w, rho * np.exp(1j * theta[1:])])
    v = qp(s)
    if np.any(np.abs(v[: n_axis]) < 1e-12 * np.max(np.abs(v))):
        raise ValueError("a root lies on (or extremely near) the imaginary axis")
    dphi = np.angle(v[1:] / v[:-1])
    if np.max(np.abs(dphi)) > np.pi / 2:
        return count_rhp_roots(qp, points_per_unit * 4) if points_per_unit < 2000 else -1
    # The sampled path 0 -> j rho -> rho is the upper half of the clockwise contour
    # around the half disc; by conjugate symmetry (chi(conj s) = conj chi(s)) the
    # lower half adds the same phase change, and a clockwise contour around n roots
    # changes the phase by -2 pi n:  n = -2 total / (2 pi).
    total = dphi.sum()
    return int(round(-total / np.pi))
