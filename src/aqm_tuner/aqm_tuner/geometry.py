"""Planar geometry for the stability regions: half-plane clipping and segment arrangements.

Points are (x, y) = (r2, r0).  Polygons are (n, 2) arrays of vertices in
counter-clockwise order, not closed (the last vertex is not repeated).
Pure numpy.  Membership of points in a polygon is
:meth:`matplotlib.path.Path.contains_points` (used where a polygon may be
non-convex; the design path needs none and does not import matplotlib).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "clip_halfplane",
    "next_vertices",
    "polygon_area",
    "polygon_centroid",
    "interior_point",
    "is_convex",
    "faces_of_segments",
    "intersect_convex",
]


def clip_halfplane(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """The part of a convex polygon where ``a x + b y + c >= 0`` (Sutherland-Hodgman).

    Parameters
    ----------
    poly : ndarray, shape (n, 2)
    a, b, c : float

    Returns
    -------
    ndarray, shape (m, 2)
    """
    if len(poly) == 0:
        return poly
    v = poly @ np.array([a, b]) + c
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        vp, vq = v[i], v[(i + 1) % n]
        if vp >= 0:
            out.append(p)
        if (vp >= 0) != (vq >= 0):
            t = vp / (vp - vq)
            out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 2)


def intersect_convex(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Intersection of two convex counter-clockwise polygons (P clipped by Q's edges).

    Parameters
    ----------
    P, Q : ndarray, shape (n, 2)

    Returns
    -------
    ndarray, shape (m, 2)
        Empty when they do not meet.
    """
    out = np.asarray(P, float)
    n = len(Q)
    for k in range(n):
        (x0, y0), (x1, y1) = Q[k], Q[(k + 1) % n]
        # left of the directed edge: -(y1 - y0) x + (x1 - x0) y + c >= 0
        a, b = -(y1 - y0), (x1 - x0)
        out = clip_halfplane(out, a, b, -(a * x0 + b * y0))
        if len(out) == 0:
            break
    return out


def next_vertices(a: np.ndarray) -> np.ndarray:
    """The vertices (rows) shifted by one: row i holds row i + 1, the last the first.
    ``np.roll(a, -1, axis=0)``'s values, without its general-axis bookkeeping (which cost
    more than the arithmetic on these few vertices: the design calls it ~400 times)."""
    return np.concatenate((a[1:], a[:1]))


def polygon_area(poly: np.ndarray) -> float:
    """Signed area (> 0 for counter-clockwise vertices).

    Parameters
    ----------
    poly : ndarray, shape (n, 2)

    Returns
    -------
    float
        The shoelace formula's area; 0 for fewer than three vertices.
    """
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, next_vertices(y)) - np.dot(next_vertices(x), y))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid (inside for convex polygons); vertex mean when degenerate.

    Parameters
    ----------
    poly : ndarray, shape (n, 2)
        Vertices in either orientation.

    Returns
    -------
    ndarray, shape (2,)
        (x, y) of the centroid; the mean of the vertices when the area is 0
        (fewer than three vertices, or all on one line).
    """
    A = polygon_area(poly)
    if abs(A) < 1e-300:
        return poly.mean(axis=0)
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = next_vertices(x), next_vertices(y)
    cross = x * yn - xn * y
    return np.array([np.sum((x + xn) * cross), np.sum((y + yn) * cross)]) / (6.0 * A)


def is_convex(poly: np.ndarray) -> bool:
    """True when the polygon's vertices all turn the same way (a convex polygon).

    Parameters
    ----------
    poly : array_like, shape (n, 2)
        Vertices in either orientation; collinear neighbours are allowed (a turn
        within 1e-12 of the largest edge coordinate squared counts as straight).

    Returns
    -------
    bool
        False for fewer than three vertices.
    """
    poly = np.asarray(poly, dtype=float)
    if len(poly) < 3:
        return False
    edges = next_vertices(poly) - poly
    turn = edges[:, 0] * next_vertices(edges[:, 1]) - edges[:, 1] * next_vertices(edges[:, 0])
    scale = 1e-12 * float(np.max(np.abs(edges))) ** 2
    return bool(np.all(turn >= -scale) or np.all(turn <= scale))


def interior_point(poly: np.ndarray) -> np.ndarray:
    """A point well inside a simple polygon: the middle of its widest horizontal chord.

    Parameters
    ----------
    poly : ndarray, shape (n, 2)

    Returns
    -------
    ndarray, shape (2,)
        Several horizontal lines are tried; for convex polygons this is close to
        the centre of the largest inscribed horizontal segment.
    """
    ymin, ymax = poly[:, 1].min(), poly[:, 1].max()
    best, best_w = None, -1.0
    px, py = poly[:, 0], poly[:, 1]
    qx, qy = next_vertices(px), next_vertices(py)
    for f in (0.5, 0.3, 0.7, 0.15, 0.85, 0.4, 0.6):
        y = ymin + f * (ymax - ymin)
        cond = (py > y) != (qy > y)
        if not cond.any():
            continue
        xs = np.sort(px[cond] + (y - py[cond]) * (qx[cond] - px[cond]) / (qy[cond] - py[cond]))
        for i in range(0, len(xs) - 1, 2):
            w = xs[i + 1] - xs[i]
            if w > best_w:
                best_w, best = w, np.array([0.5 * (xs[i] + xs[i + 1]), y])
    return polygon_centroid(poly) if best is None else best


def _segment_intersections(P: np.ndarray, Q: np.ndarray, ids: np.ndarray):
    """All proper intersections between segments P[i]-Q[i] of different pieces.

    Segments that are consecutive in the same piece (sharing an endpoint) are
    skipped.  Returns (i, j, t_i, t_j, point) arrays.
    """
    n = len(P)
    if n < 2:
        e = np.zeros(0)
        return e.astype(int), e.astype(int), e, e, np.zeros((0, 2))
    lo = np.minimum(P, Q)
    hi = np.maximum(P, Q)
    # candidate pairs: chunks of consecutive segments with overlapping bounding boxes
    size = 16
    nc = (n + size - 1) // size
    cid = np.arange(n) // size
    clo = np.full((nc, 2), np.inf)
    chi = np.full((nc, 2), -np.inf)
    np.minimum.at(clo, cid, lo)
    np.maximum.at(chi, cid, hi)
    A, B = np.triu_indices(nc)
    ov = ((clo[A, 0] <= chi[B, 0]) & (clo[B, 0] <= chi[A, 0])
          & (clo[A, 1] <= chi[B, 1]) & (clo[B, 1] <= chi[A, 1]))
    A, B = A[ov], B[ov]
    members = [np.arange(c * size, min(n, (c + 1) * size)) for c in range(nc)]
    Is, Js = [], []
    for a, b in zip(A, B):
        ia, ib = np.meshgrid(members[a], members[b], indexing="ij")
        ia, ib = ia.ravel(), ib.ravel()
        k = ia < ib
        Is.append(ia[k])
        Js.append(ib[k])
    I = np.concatenate(Is) if Is else np.zeros(0, int)
    J = np.concatenate(Js) if Js else np.zeros(0, int)
    keep = ((lo[I, 0] <= hi[J, 0]) & (lo[J, 0] <= hi[I, 0])
            & (lo[I, 1] <= hi[J, 1]) & (lo[J, 1] <= hi[I, 1]))
    I, J = I[keep], J[keep]
    # neighbours along one polyline share an endpoint: not an intersection
    adjacent = (ids[I, 0] == ids[J, 0]) & (np.abs(ids[I, 1] - ids[J, 1]) == 1)
    I, J = I[~adjacent], J[~adjacent]
    d1 = Q[I] - P[I]
    d2 = Q[J] - P[J]
    den = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    w = P[J] - P[I]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * d2[:, 1] - w[:, 1] * d2[:, 0]) / den
        u = (w[:, 0] * d1[:, 1] - w[:, 1] * d1[:, 0]) / den
    ok = (den != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    I, J, t, u = I[ok], J[ok], t[ok], u[ok]
    pts = P[I] + t[:, None] * d1[ok]
    return I, J, t, u, pts


def faces_of_segments(pieces: list[np.ndarray], tol: float = 1e-10):
    """Bounded faces of the arrangement of polylines (a half-edge traversal).

    Parameters
    ----------
    pieces : list of ndarray
        (m_k, 2) polylines; a closed loop repeats its first point.  Coordinates
        should be scaled to O(1).
    tol : float
        Vertices closer than this are merged.

    Returns
    -------
    (faces, edges) : (list of ndarray, list of list)
        The counter-clockwise polygons of the bounded faces (dangling edges
        removed) and, for each face, the (piece index, segment index) pairs of
        its edges.
    """
    P_list, Q_list, id_list = [], [], []
    for k, pl in enumerate(pieces):
        pl = np.asarray(pl, float)
        if len(pl) < 2:
            continue
        P_list.append(pl[:-1])
        Q_list.append(pl[1:])
        id_list.append(np.column_stack([np.full(len(pl) - 1, k), np.arange(len(pl) - 1)]))
    if not P_list:
        return [], []
    P = np.vstack(P_list)
    Q = np.vstack(Q_list)
    ids = np.vstack(id_list)
    n = len(P)
    I, J, t, u, pts = _segment_intersections(P, Q, ids)
    # split points on each segment: endpoints (t = 0, 1) plus intersections
    seg_idx = np.concatenate([np.arange(n), np.arange(n), I, J])
    seg_t = np.concatenate([np.zeros(n), np.ones(n), t, u])
    seg_pt = np.vstack([P, Q, pts, pts])
    # merge vertices closer than tol (sort-and-sweep on rounded coordinates)
    key = np.round(seg_pt / tol).astype(np.int64)
    _, vid = np.unique(key, axis=0, return_inverse=True)
    vid = vid.ravel()
    nv = vid.max() + 1
    vert = np.zeros((nv, 2))
    vert[vid] = seg_pt
    # edges: consecutive split points along each segment
    order = np.lexsort((seg_t, seg_idx))
    s_sorted, v_sorted = seg_idx[order], vid[order]
    same = s_sorted[1:] == s_sorted[:-1]
    ea, eb = v_sorted[:-1][same], v_sorted[1:][same]
    eseg = s_sorted[:-1][same]
    nz = ea != eb
    ea, eb, eseg = ea[nz], eb[nz], eseg[nz]
    # undirected unique edges
    lo_, hi_ = np.minimum(ea, eb), np.maximum(ea, eb)
    _, first = np.unique(lo_ * nv + hi_, return_index=True)
    ea, eb, eseg = ea[first], eb[first], eseg[first]
    m = len(ea)
    if m == 0:
        return [], []
    # half-edges h = 2e (a->b) and 2e+1 (b->a)
    hsrc = np.empty(2 * m, int)
    hdst = np.empty(2 * m, int)
    hsrc[0::2], hdst[0::2] = ea, eb
    hsrc[1::2], hdst[1::2] = eb, ea
    d = vert[hdst] - vert[hsrc]
    ang = np.arctan2(d[:, 1], d[:, 0])
    # at each vertex, outgoing half-edges sorted by angle
    out_order = np.lexsort((ang, hsrc))
    pos = np.empty(2 * m, int)
    pos[out_order] = np.arange(2 * m)
    start = np.searchsorted(hsrc[out_order], np.arange(nv))
    count = np.bincount(hsrc, minlength=nv)
    twin = np.arange(2 * m) ^ 1
    # next(h): at v = dst(h), the outgoing edge just clockwise of twin(h) -> face on the left
    tw = twin
    v = hdst
    p = pos[tw] - start[v]
    prev_pos = start[v] + (p - 1) % count[v]
    nxt = out_order[prev_pos]
    seen = np.zeros(2 * m, bool)
    faces, face_edges = [], []
    for h0 in range(2 * m):
        if seen[h0]:
            continue
        cyc = []
        h = h0
        while not seen[h]:
            seen[h] = True
            cyc.append(h)
            h = nxt[h]
        cyc = np.array(cyc)
        poly = vert[hsrc[cyc]]
        if polygon_area(poly) <= tol:
            continue
        # drop dangling spikes a -> b -> a
        keep_h = list(cyc)
        changed = True
        while changed and len(keep_h) > 2:
            changed = False
            for i in range(len(keep_h)):
                if keep_h[(i + 1) % len(keep_h)] == twin[keep_h[i]]:
                    j = (i + 1) % len(keep_h)
                    for idx in sorted((i, j), reverse=True):
                        keep_h.pop(idx)
                    changed = True
                    break
        if len(keep_h) < 3:
            continue
        keep_h = np.array(keep_h)
        poly = vert[hsrc[keep_h]]
        segs = ids[eseg[keep_h // 2]]
        faces.append(poly)
        face_edges.append([tuple(x) for x in segs])
    return faces, face_edges
