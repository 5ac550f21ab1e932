"""Polygon helpers shared by every module: normals, areas, centroids, bounds, triangulation,
parametric coordinates of points on polygons.

Polygons are padded (N, 4, 3) float64 arrays with a vertex count (N,) of 3 or 4 (see
:mod:`core.scene`).
"""
from __future__ import annotations

import numpy as np


def polygon_normals_areas(verts: np.ndarray, nverts: np.ndarray):
    """Unit normals (N, 3) and areas (N,) by Newell's method, relative to vertex 0.

    Degenerate polygons get area 0 and normal (0, 0, 0).
    """
    r = verts - verts[:, :1]                    # relative to v0: exact under translation
    # For a triangle slot 3 repeats slot 2, so the (v2, v3) and (v3, v0) terms reduce properly.
    c = np.cross(r[:, 1], r[:, 2]) + np.cross(r[:, 2], r[:, 3])
    c = np.where((nverts == 3)[:, None], np.cross(r[:, 1], r[:, 2]), c)
    n2 = np.linalg.norm(c, axis=1)
    area = 0.5 * n2
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(n2[:, None] > 0, c / np.where(n2 > 0, n2, 1)[:, None], 0.0)
    return normal, area


def flat_corner_normals(verts: np.ndarray, nverts: np.ndarray) -> np.ndarray:
    """(N, 4, 3): each polygon's own unit normal in all four corner slots (flat shading in the
    layout of ``Scene.poly_vertex_normals``)."""
    return np.repeat(polygon_normals_areas(verts, nverts)[0][:, None], 4, axis=1)


def polygon_centroids(verts: np.ndarray, nverts: np.ndarray) -> np.ndarray:
    """Area centroids (N, 3) of triangles and convex quads."""
    tri = (verts[:, 0] + verts[:, 1] + verts[:, 2]) / 3.0
    # Quad: area-weighted mean of the centroids of triangles (0,1,2) and (0,2,3).
    t2 = (verts[:, 0] + verts[:, 2] + verts[:, 3]) / 3.0
    a1 = 0.5 * np.linalg.norm(np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0]), axis=1)
    a2 = 0.5 * np.linalg.norm(np.cross(verts[:, 2] - verts[:, 0], verts[:, 3] - verts[:, 0]), axis=1)
    w = a1 + a2
    quad = np.where(w[:, None] > 0, (tri * a1[:, None] + t2 * a2[:, None]) / np.where(w > 0, w, 1)[:, None],
                    verts.mean(axis=1))
    return np.where((nverts == 3)[:, None], tri, quad)


# Component-major vectors: (3, N) arrays whose rows x, y, z are contiguous, so that every
# product is one pass over contiguous memory (an einsum or np.cross over (N, 3) rows costs 2-10x
# more); the visibility rays' sampling (:mod:`core.sampling`) runs on these.
def dot_cm(a, b):
    """Dot products of component-major vectors (3, ...)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross_cm(a, b):
    """Cross products of component-major vectors (3, ...)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def unit_cm(v):
    """Component-major vectors (3, ...) scaled to unit length; zero vectors stay zero."""
    n = np.sqrt(dot_cm(v, v))
    return v / np.where(n > 0, n, 1.0)


def triangle_solid_angle_cm(a, b, c):
    """:func:`triangle_solid_angle` of component-major corners (3, ...)."""
    la, lb, lc = np.sqrt(dot_cm(a, a)), np.sqrt(dot_cm(b, b)), np.sqrt(dot_cm(c, c))
    num = np.abs(dot_cm(a, cross_cm(b, c)))
    den = la * lb * lc + dot_cm(a, b) * lc + dot_cm(a, c) * lb + dot_cm(b, c) * la
    return 2.0 * np.arctan2(num, den)


def triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Solid angle (...) of the triangles whose corners are at ``a, b, c`` (..., 3) relative to
    the viewpoint (any lengths): van Oosterom and Strackee's ``tan(omega / 2) = |a . (b x c)| /
    (|a||b||c| + (a . b)|c| + (a . c)|b| + (b . c)|a|)``, with atan2 so that a denominator at or
    below 0 (omega >= pi) is exact too; 0 for a degenerate triangle or one seen edge-on."""
    return triangle_solid_angle_cm(*(np.moveaxis(np.asarray(x, np.float64), -1, 0)
                                     for x in (a, b, c)))


def polygon_bounds(verts: np.ndarray):
    """Axis-aligned bounds (N, 3), (N, 3); padding vertices repeat real ones so they are harmless."""
    return verts.min(axis=1), verts.max(axis=1)


def triangulate(verts: np.ndarray, nverts: np.ndarray):
    """Split polygons into triangles: returns (T, 3, 3) vertices and (T,) owning polygon index."""
    quads = np.nonzero(nverts == 4)[0]
    tris = np.concatenate([verts[:, [0, 1, 2]], verts[quads][:, [0, 2, 3]]])
    owner = np.concatenate([np.arange(len(verts)), quads])
    return tris, owner


def planarity_error(verts: np.ndarray, nverts: np.ndarray) -> np.ndarray:
    """Distance of quad vertex 3 from the plane of vertices 0-2, relative to the quad's size."""
    n, _ = polygon_normals_areas(verts, nverts)
    d = np.abs(np.einsum("ij,ij->i", verts[:, 3] - verts[:, 0], n))
    size = np.linalg.norm(verts.max(axis=1) - verts.min(axis=1), axis=1)
    return np.where(nverts == 4, d / np.where(size > 0, size, 1), 0.0)


def polygon_point(verts: np.ndarray, nverts: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at parametric (s, t) in [0, 1]^2 on each polygon (N,) -> (N, 3).

    Quads: bilinear ``(1-s)(1-t) v0 + s(1-t) v1 + s t v2 + (1-s) t v3``. Triangles: barycentric
    ``v0 + s (v1 - v0) + t (v2 - v0)`` (callers keep s + t <= 1).
    """
    return polygon_point_grid(verts, nverts, np.asarray(s)[:, None], np.asarray(t)[:, None])[:, 0]


def polygon_point_grid(verts: np.ndarray, nverts: np.ndarray, s: np.ndarray,
                       t: np.ndarray) -> np.ndarray:
    """:func:`polygon_point` for R parameters per polygon: verts (M, 4, 3), s and t (M, R) ->
    (M, R, 3). The polygon's terms are formed once, not once per point."""
    # One expression for both: p = v0 + s e1 + t e2 + s t e3, with e2 = v2 - v0 and e3 = 0 for
    # triangles, e2 = v3 - v0 and e3 = v0 - v1 + v2 - v3 for quads (the bilinear map expanded).
    tri = (nverts == 3)[:, None]
    v0 = verts[:, 0]
    e1 = verts[:, 1] - v0
    e2 = np.where(tri, verts[:, 2], verts[:, 3]) - v0
    e3 = np.where(tri, 0.0, v0 - verts[:, 1] + verts[:, 2] - verts[:, 3])
    s = s[:, :, None]; t = t[:, :, None]
    return v0[:, None] + s * e1[:, None] + t * (e2[:, None] + s * e3[:, None])


def shading_normals(corner_normals: np.ndarray, nverts: np.ndarray, s: np.ndarray, t: np.ndarray,
                    geometric: np.ndarray) -> np.ndarray:
    """Smooth-shading normals (N, 3) at parametric (s, t) of polygons (N,): the corner normals
    (N, 4, 3) interpolated like the position (:func:`polygon_point`: bilinear on quads,
    barycentric on triangles) and normalised; the geometric normal (N, 3) where they vanish or
    point to its other side (the side being shaded is the geometric normal's)."""
    q = np.asarray(corner_normals, np.float64)
    tri = (nverts == 3)[:, None]
    s = s[:, None]; t = t[:, None]
    sm = np.where(tri, (1 - s - t) * q[:, 0] + s * q[:, 1] + t * q[:, 2],
                  (1 - s) * (1 - t) * q[:, 0] + s * (1 - t) * q[:, 1] + s * t * q[:, 2]
                  + (1 - s) * t * q[:, 3])
    ln = np.linalg.norm(sm, axis=1, keepdims=True)
    sm = np.where(ln > 0, sm / np.where(ln > 0, ln, 1.0), geometric)
    return np.where((np.einsum("ij,ij->i", sm, geometric) > 0)[:, None], sm, geometric)


def inverse_parametric(verts, nverts, p, clip=True):
    """Parametric (s, t) of points p (N, 3) on their polygons (N, 4, 3).

    Triangles: barycentric weights of vertices 1 and 2 (least squares in the plane). Quads: the
    inverse of the bilinear map, by Newton's method from the parallelogram guess (at most 4 steps:
    planar convex quads converge to round-off; parallelograms take none). Clipped to [0, 1]
    unless ``clip`` is False.
    """
    v0 = verts[:, 0]
    e1 = verts[:, 1] - v0
    e2 = verts[:, 2] - v0
    e3 = verts[:, 3] - v0
    r = p - v0
    quad = nverts == 4
    b = np.where(quad[:, None], e3, e2)
    a11 = np.einsum("ij,ij->i", e1, e1); a12 = np.einsum("ij,ij->i", e1, b)
    a22 = np.einsum("ij,ij->i", b, b)
    r1 = np.einsum("ij,ij->i", r, e1); r2 = np.einsum("ij,ij->i", r, b)
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) > 0, det, 1e-300)
    s = (a22 * r1 - a12 * r2) / det
    t = (a11 * r2 - a12 * r1) / det
    if quad.any():
        # P(s, t) = v0 + s e1 + t e3 + s t w, w the quad's twist (0 for a parallelogram, where
        # the guess above is already exact: those take no Newton step).
        w = e2 - e1 - e3
        tw = np.einsum("ij,ij->i", w, w)
        q = np.nonzero(quad & (tw > 1e-24 * (a11 + a22)))[0]
        ss, tt = s[q], t[q]
        A, Bq, W, rq = (np.ascontiguousarray(a[q].T) for a in (e1, e3, w, r))   # (3, m)
        for _ in range(4):
            ds = A + tt * W
            dt = Bq + ss * W
            res = rq - ss * A - tt * Bq - (ss * tt) * W
            g11 = (ds * ds).sum(axis=0); g12 = (ds * dt).sum(axis=0)
            g22 = (dt * dt).sum(axis=0)
            h1 = (res * ds).sum(axis=0); h2 = (res * dt).sum(axis=0)
            dd = g11 * g22 - g12 * g12
            dd = np.where(np.abs(dd) > 0, dd, 1e-300)
            step_s = (g22 * h1 - g12 * h2) / dd
            step_t = (g11 * h2 - g12 * h1) / dd
            ss = ss + step_s
            tt = tt + step_t
            # Newton's error after a step is of the order of the step squared: a step below
            # 1e-9 everywhere leaves round-off.
            if np.abs(step_s).max(initial=0.0) + np.abs(step_t).max(initial=0.0) < 1e-9:
                break
        s[q], t[q] = ss, tt
    if not clip:
        return s, t
    return np.clip(s, 0, 1), np.clip(t, 0, 1)
