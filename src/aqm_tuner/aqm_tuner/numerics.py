"""Small vectorised scalar solvers: bracketed roots and one-dimensional extrema.

Each works on arrays of independent problems at once (one numpy call per
iteration for all of them).  Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["refine_roots", "golden_min", "sign_brackets", "parabola_vertex",
           "unwrapped_phase_change"]


def refine_roots(f, lo, hi, flo, fhi, iterations: int = 60):
    """Vectorised Illinois (modified regula falsi) on brackets with f(lo) f(hi) <= 0.

    Parameters
    ----------
    f : callable
        Vectorised: f(x) for an array x of one point per bracket.
    lo, hi, flo, fhi : array_like
        Bracket ends and f there (a bracket given as hi < lo is turned round).
    iterations : int

    Returns
    -------
    ndarray
        The roots.  Stops when every bracket is below 1e-13 relative or |f| is
        below 1e-14 of its values at the bracket ends (rounding level for the
        functions used here).

    Raises
    ------
    ValueError
        For a bracket whose ends have the same sign (no root is bracketed), or
        non-finite ends.
    """
    lo, hi, flo, fhi = (np.array(v, dtype=float) for v in (lo, hi, flo, fhi))
    if lo.size == 0:
        return lo
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("refine_roots: bracket ends must be finite")
    bad = np.signbit(flo) == np.signbit(fhi)
    bad &= (flo != 0) & (fhi != 0)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"refine_roots: bracket [{lo.flat[k]!r}, {hi.flat[k]!r}] does not bracket "
                         f"a root (f = {flo.flat[k]!r}, {fhi.flat[k]!r})")
    back = hi < lo
    if np.any(back):
        lo, hi = np.where(back, hi, lo), np.where(back, lo, hi)
        flo, fhi = np.where(back, fhi, flo), np.where(back, flo, fhi)
    ftol = 1e-14 * np.maximum(np.abs(flo), np.abs(fhi))
    side = np.zeros(lo.shape, int)
    x = 0.5 * (lo + hi)
    for _ in range(iterations):
        x = (lo * fhi - hi * flo) / (fhi - flo)
        x = np.where(np.isfinite(x) & (x > lo) & (x < hi), x, 0.5 * (lo + hi))
        fx = f(x)
        left = np.signbit(fx) == np.signbit(flo)   # root in [x, hi]
        lo = np.where(left, x, lo)
        flo = np.where(left, fx, flo)
        hi = np.where(left, hi, x)
        fhi = np.where(left, fhi, fx)
        fhi = np.where(left & (side == 1), 0.5 * fhi, fhi)
        flo = np.where(~left & (side == -1), 0.5 * flo, flo)
        side = np.where(left, 1, -1)
        if np.all(((hi - lo) <= 1e-13 * np.abs(x)) | (np.abs(fx) <= ftol)):
            break
    return x


def parabola_vertex(wa, wb, wc, a, b, c):
    """The vertex of the parabola through three samples.

    Parameters
    ----------
    wa, wb, wc : array_like
        Abscissae, wa < wb < wc.
    a, b, c : array_like
        Values there.

    Returns
    -------
    (offset, value) : ndarrays
        Offset of the vertex from wb, clipped to [wa - wb, wc - wb], and the
        parabola's value there; non-finite where the samples are collinear.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = (b - a) / (wb - wa)
        s2 = (c - b) / (wc - wb)
        A = (s2 - s1) / (wc - wa)                  # quadratic coefficient
        slope_b = s1 + A * (wb - wa)               # derivative at wb
        delta = np.clip(-slope_b / (2 * A), wa - wb, wc - wb)
        return delta, b + slope_b * delta + A * delta * delta


def golden_min(f, lo, hi, iterations: int = 40):
    """Vectorised golden-section minimisation.

    Parameters
    ----------
    f : callable
        Vectorised.
    lo, hi : array_like
        Intervals.
    iterations : int

    Returns
    -------
    (x, f(x)) : ndarrays
    """
    gr = (math.sqrt(5) - 1) / 2
    a, b = np.array(lo, float), np.array(hi, float)
    c = b - gr * (b - a)
    d = a + gr * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iterations):
        left = fc < fd
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        c_new = b - gr * (b - a)
        d_new = a + gr * (b - a)
        c, d = c_new, d_new
        fc, fd = f(c), f(d)
    x = 0.5 * (a + b)
    return x, f(x)


def sign_brackets(f, w: np.ndarray, values=None):
    """Brackets of the sign changes of f on the grid w, including close pairs of roots.

    Parameters
    ----------
    f : callable
        Vectorised function.
    w : ndarray
        Ascending grid.
    values : ndarray, optional
        f(w) if already computed.

    Returns
    -------
    (lo, hi, f(lo), f(hi)) : ndarrays, ascending

    Notes
    -----
    A close pair (f touching zero between grid points) shows as a local
    minimum of |f| without a sign change; the extremum is located and, when it
    is of the other sign, the pair becomes two brackets.
    """
    v = f(w) if values is None else values
    s = np.signbit(v)
    k = np.nonzero(s[1:] != s[:-1])[0]
    lo, hi, flo, fhi = list(w[k]), list(w[k + 1]), list(v[k]), list(v[k + 1])
    av = np.abs(v)
    m = np.nonzero((av[1:-1] < av[:-2]) & (av[1:-1] < av[2:])
                   & (s[1:-1] == s[:-2]) & (s[1:-1] == s[2:]))[0] + 1
    if m.size:
        # only where the parabola through the three samples comes close to zero
        _, vv = parabola_vertex(w[m - 1], w[m], w[m + 1], v[m - 1], v[m], v[m + 1])
        m = m[~(np.abs(vv) > 0.3 * av[m]) | (np.signbit(vv) != s[m])]
    if m.size:
        sign = np.where(s[m], -1.0, 1.0)
        # minimise sign * f in each suspicious interval, one shared vectorised search
        xm, fm = golden_min(lambda x: sign * f(x), w[m - 1], w[m + 1])
        flip = fm < 0
        for i in np.nonzero(flip)[0]:
            j = m[i]
            fx = sign[i] * fm[i]
            lo += [w[j - 1], xm[i]]
            hi += [xm[i], w[j + 1]]
            flo += [v[j - 1], fx]
            fhi += [fx, v[j + 1]]
    order = np.argsort(lo)
    return (np.array(lo)[order], np.array(hi)[order], np.array(flo)[order],
            np.array(fhi)[order])


def unwrapped_phase_change(phi_at, w, values, depth: int = 5) -> float:
    """The total change of arg phi along the samples, subdividing large steps.

    Parameters
    ----------
    phi_at : callable
        phi at an array of abscissae (complex).
    w : ndarray
        Ascending abscissae of the samples.
    values : ndarray
        phi(w).
    depth : int
        Levels of subdivision (33 points each) of an interval whose phase step is
        pi/3 or more.

    Returns
    -------
    float
        [rad]; nan when some interval is still unresolved after ``depth`` levels.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.angle(values[1:] / values[:-1])
    big = ~(np.abs(d) < np.pi / 3)
    total = float(np.sum(d[~big]))
    for k in np.nonzero(big)[0]:
        pieces = [(w[k], w[k + 1])]
        for _ in range(depth):
            nxt = []
            for (p, q) in pieces:
                ws = np.linspace(p, q, 33)
                ph = phi_at(ws)
                with np.errstate(divide="ignore", invalid="ignore"):
                    dd = np.angle(ph[1:] / ph[:-1])
                bad = ~(np.abs(dd) < np.pi / 3)
                total += float(np.sum(dd[~bad]))
                nxt += [(ws[i], ws[i + 1]) for i in np.nonzero(bad)[0]]
            pieces = nxt
            if not pieces:
                break
        if pieces:
            return math.nan
    return total
