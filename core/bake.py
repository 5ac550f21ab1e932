"""Lightmaps: the local pass at the texel centres of a UV map, dilated into the gutters.

``bake_lightmap(solution, tri_uv, tri_positions, tri_normals, tri_polygons, resolution, settings)``
returns an (R, R, 3) float32 image of linear radiance ``B / pi`` (Cycles' units, what the render
gives), row 0 at the top (``v = 1``), column 0 at ``u = 0``.

Texel ``(row, col)`` has its centre at ``u = (col + 0.5) / R``, ``v = 1 - (row + 0.5) / R``
(Blender's bake and image conventions). The steps:

1. **Rasterise** the UV triangles (:func:`rasterize_uv`), vectorised: the texels of every
   triangle's bounding box are numbered in one flat range of candidates (a chunked
   ``np.repeat``: a candidate's triangle is found by ``np.searchsorted`` on the cumulative box
   sizes), processed :data:`RASTER_CHUNK` candidates at a time (so one huge triangle is fine
   too), each chunk tested at once with edge-distance arithmetic in float64.

   * A texel whose **centre** lies in a triangle is covered by it.
   * **Conservative** (default): a texel whose centre lies in no triangle but whose square
     overlaps one (texels straddling an island border or a UV seam) is covered too; its point
     is the triangle's point nearest (in UV) to the texel centre. Without this, bilinear
     lookups just inside an island border would blend in dilated (extrapolated) texels.
   * A texel covered by several triangles (a shared edge through its centre, overlapping UVs,
     several conservative candidates) takes **one**: the triangle its centre lies deepest in
     (the largest distance from the centre to the triangle's nearest edge, in texels); centre
     coverage always beats conservative coverage, and among conservative candidates the
     nearest triangle wins. Exact ties go to the lowest triangle index.

2. **Points** (:func:`texel_points`): the barycentric interpolation of the triangle's corner
   positions (float64), pulled towards the triangle's centroid by :data:`INSET_REL` of the scene
   size (a texel on an island border shared with a perpendicular wall is then a point of its own
   face) and lifted off the surface along the triangle's geometric normal by
   :data:`OFFSET_REL` of the scene size (shadow rays never start below the surface). The
   geometric normal is oriented to the side the corner normals point to (a mirroring transform
   flips the winding but not the normals). Normals: the corner normals interpolated and
   normalised (smooth shading); the geometric normal where they degenerate or point away.

3. **Shade** every covered texel in one :func:`core.local_pass.shade_points` call (the local
   pass chunks by itself). Textured materials get their texture coordinates from the core
   scene's own UV (``Scene.poly_uv``), not from the lightmap UV. Negative estimates (the
   control-variate estimators E and F can undershoot in full shadow when every ray is
   blocked) are clamped to 0: a lightmap holds no negative light.

4. **Dilate** (:func:`dilate`) ``margin`` rings of texels into the gutters: each ring's texels
   take the mean of their already filled 8-neighbours, so that bilinear and mip-mapped lookups
   near an island never read black. Texels further than ``margin`` from every island stay 0.
   This is plain numpy on purpose (OpenImageIO's push-pull would make the lightmap depend on
   whether OpenImageIO is importable in the calling process).

UVs outside [0, 1] are clipped to the map (no wrapping, no UDIM tiles).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .geometry import inverse_parametric
from .local_pass import shade_points
from .sampling import z_order_ranks
from .scene import SceneError
from .settings import LocalPassSettings, check_cancel, report

#: Candidate (triangle, texel) pairs tested per chunk (bounds memory: ~150 bytes per pair).
RASTER_CHUNK = 1 << 19

#: A texel centre this close (in texels) outside a triangle's edge counts as inside: a centre on
#: an edge shared by two triangles is never lost to round-off (the deeper of the two takes it).
EDGE_TOLERANCE = 1e-9
#: A texel whose centre lies at least this deep (in texels) inside two or more triangles is an
#: *overlap* of the UV map (faces sharing texels), not a shared edge: two triangles that only
#: share an edge cannot both hold a centre this far from it.
OVERLAP_DEPTH = 0.25

#: Texel points are lifted off the surface by this fraction of the scene size along the
#: geometric normal (the ray caster's own offset is 1e-5 of the scene size as well).
OFFSET_REL = 1e-5

#: Texel points are pulled towards their triangle's centroid by this fraction of the scene size
#: (at most half-way), like the vertex bake's corner points.
INSET_REL = 1e-6

#: Share of the progress bar each step takes.
_PROGRESS = {"texels": (0.0, 0.1), "shade": (0.1, 0.85), "dilate": (0.95, 0.05)}


def _progress(progress, phase, f):
    a, w = _PROGRESS[phase]
    report(progress, phase, a + w * min(max(f, 0.0), 1.0))


# ------------------------------------------------------------------------------ rasterising
@dataclass
class Texels:
    """The covered texels of a lightmap (K of them), sorted by texel index.

    index : (K,) int64 flat texel index ``row * R + col`` (row 0 at the top, v = 1)
    triangle : (K,) int64 index of the triangle that covers the texel
    bary : (K, 3) float64 barycentric weights of the triangle's corners at the texel's point
        (>= 0, summing to 1): the texel centre, or the triangle's nearest point to it
    conservative : (K,) bool, the texel's centre lies in no triangle (its square overlaps one)
    resolution : R
    overlapping : the number of texels whose centre lies :data:`OVERLAP_DEPTH` deep in two or
        more triangles (overlapping UVs: each such texel shows one of the faces)
    """

    index: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    conservative: np.ndarray
    resolution: int
    overlapping: int = 0

    @property
    def coverage(self) -> np.ndarray:
        """(R, R) bool, True at covered texels (row 0 at the top)."""
        m = np.zeros(self.resolution * self.resolution, bool)
        m[self.index] = True
        return m.reshape(self.resolution, self.resolution)

    @property
    def rows(self) -> np.ndarray:
        return self.index // self.resolution

    @property
    def cols(self) -> np.ndarray:
        return self.index % self.resolution


def uv_to_texel_space(uv, resolution):
    """UV (..., 2) to texel coordinates (..., 2): x = u R (columns), y = (1 - v) R (rows down)."""
    uv = np.asarray(uv, np.float64)
    return np.stack([uv[..., 0] * resolution, (1.0 - uv[..., 1]) * resolution], axis=-1)


def _barycentric_setup(P):
    """Per triangle (n, 3, 2) in texel space: the gradients g (n, 3, 2) and offsets c (n, 3) of
    the barycentric weights ``w_i(q) = g_i . q + c_i``, the distances h (n, 3) from each vertex to
    its opposite edge, and the doubled signed area (n,)."""
    A, B, C = P[:, 0], P[:, 1], P[:, 2]
    area2 = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
    inv = 1.0 / np.where(area2 != 0, area2, 1.0)
    g = np.empty(P.shape)
    c = np.empty(P.shape[:2])
    h = np.empty(P.shape[:2])
    for i in range(3):
        # w_i is the edge function of the edge (j, k) opposite vertex i, over the doubled area.
        Pj, Pk = P[:, (i + 1) % 3], P[:, (i + 2) % 3]
        ex, ey = Pk[:, 0] - Pj[:, 0], Pk[:, 1] - Pj[:, 1]
        g[:, i, 0] = -ey * inv
        g[:, i, 1] = ex * inv
        c[:, i] = (ey * Pj[:, 0] - ex * Pj[:, 1]) * inv
        L = np.hypot(ex, ey)
        h[:, i] = np.abs(area2) / np.where(L > 0, L, 1.0)
    return g, c, h, area2


def _nearest_on_triangle(P, q):
    """The point of each triangle (n, 3, 2) nearest to q (n, 2), and its distance (n,)."""
    best = np.full(len(q), np.inf)
    out = np.empty_like(q)
    for i in range(3):
        a, b = P[:, i], P[:, (i + 1) % 3]
        e = b - a
        ee = np.einsum("ij,ij->i", e, e)
        t = np.clip(np.einsum("ij,ij->i", q - a, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        p = a + t[:, None] * e
        d = np.hypot(*(p - q).T)
        better = d < best
        out[better] = p[better]
        best = np.minimum(best, d)
    return out, best


def _best_per_texel(tex, score, tri):
    """One candidate per texel: the highest score, ties to the lowest triangle index.

    Candidates arrive in increasing triangle order, so a stable sort by texel keeps that order
    within each texel's run.
    """
    o = np.argsort(tex, kind="stable")
    tex, score, tri = tex[o], score[o], tri[o]
    n = len(tex)
    starts = np.flatnonzero(np.r_[True, tex[1:] != tex[:-1]])
    if len(starts) == n:                       # no texel has two candidates
        return tex, score, tri
    run = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
    top = np.maximum.reduceat(score, starts)
    pos = np.where(score == top[run], np.arange(n), n)
    pick = np.minimum.reduceat(pos, starts)
    return tex[pick], score[pick], tri[pick]


def rasterize_uv(tri_uv, resolution: int, *, conservative: bool = True, progress=None,
                 cancel=None) -> Texels:
    """The texels covered by UV triangles (T, 3, 2) on an R x R map (see the module docstring).

    Triangles with a zero or non-finite UV area cover nothing.
    """
    R = int(resolution)
    if R < 1:
        raise SceneError(f"lightmap resolution must be at least 1, got {resolution}")
    uv = np.asarray(tri_uv, np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2):
        raise SceneError(f"triangle UVs must be (T, 3, 2), got {uv.shape}")
    P = uv_to_texel_space(uv, R)
    g, c, h, area2 = _barycentric_setup(P)
    ok = np.isfinite(P).all(axis=(1, 2)) & (area2 != 0) & np.isfinite(area2)
    lo = np.where(ok[:, None], P.min(axis=1), 0.0)
    hi = np.where(ok[:, None], P.max(axis=1), 0.0)
    if conservative:        # texels whose square overlaps the bounding box (strictly)
        c0 = np.floor(lo) ; c1 = np.ceil(hi) - 1
    else:                   # texels whose centre lies in the bounding box
        c0 = np.ceil(lo - 0.5); c1 = np.floor(hi - 0.5)
    c0 = np.clip(c0, 0, R - 1).astype(np.int64)
    c1 = np.clip(c1, -1, R - 1).astype(np.int64)
    nx = np.where(ok, np.maximum(c1[:, 0] - c0[:, 0] + 1, 0), 0)
    ny = np.where(ok, np.maximum(c1[:, 1] - c0[:, 1] + 1, 0), 0)
    # a box entirely outside the map clips to an empty range
    off_map = (hi[:, 0] <= 0) | (lo[:, 0] >= R) | (hi[:, 1] <= 0) | (lo[:, 1] >= R)
    count = np.where(off_map, 0, nx * ny)
    cum = np.cumsum(count)
    start = cum - count
    total = int(cum[-1]) if len(cum) else 0

    # Signed distances (in texels) of a point q from the triangle's three edge lines, > 0 inside:
    # d_i(q) = w_i(q) h_i = gd_i . q + cd_i; the square of half-width 1/2 around q reaches
    # max d_i = d_i(q) + reach_i.
    gd = g * h[..., None]
    gdx, gdy = np.ascontiguousarray(gd[..., 0]), np.ascontiguousarray(gd[..., 1])
    cd = c * h
    reach = 0.5 * (np.abs(gdx) + np.abs(gdy))
    # per triangle, gathered once per candidate: distances at the box's first texel centre,
    # their steps along x and y, and the square's reach
    d0 = gdx * (c0[:, :1] + 0.5) + gdy * (c0[:, 1:] + 0.5) + cd
    table = np.ascontiguousarray(np.concatenate([d0, gdx, gdy, reach], axis=1).T)   # (12, T)

    best_score = np.full(R * R, -np.inf)
    best_tri = np.full(R * R, -1, np.int64)
    pending_tex, pending_tri = [], []          # conservative candidates of uncovered texels
    deep_tex = []                              # texels whose centre lies deep in a triangle
    for s in range(0, total, RASTER_CHUNK):
        check_cancel(cancel)
        _progress(progress, "texels", s / max(total, 1))
        k = np.arange(s, min(s + RASTER_CHUNK, total), dtype=np.int64)
        t = np.searchsorted(cum, k, side="right")
        off = k - start[t]
        nxt = nx[t]
        oy = off // nxt
        ox = off - oy * nxt
        tab = np.take(table, t, axis=1)                                  # (12, n)
        fx = ox.astype(np.float64); fy = oy.astype(np.float64)
        d = [tab[i] + tab[3 + i] * fx + tab[6 + i] * fy for i in range(3)]
        depth = np.minimum(np.minimum(d[0], d[1]), d[2])
        inside = depth >= -EDGE_TOLERANCE
        tex = (c0[t, 1] + oy) * R + (c0[t, 0] + ox)
        if inside.any():
            deep_tex.append(tex[depth >= OVERLAP_DEPTH])
            tx, sc, tk = _best_per_texel(tex[inside], depth[inside], t[inside])
            # earlier chunks hold lower triangle indices: only a strictly better score replaces
            better = sc > best_score[tx]
            best_score[tx[better]] = sc[better]
            best_tri[tx[better]] = tk[better]
        if conservative:
            over = ~inside & (d[0] + tab[9] > 0) & (d[1] + tab[10] > 0) & (d[2] + tab[11] > 0)
            over[over] = best_tri[tex[over]] < 0
            if over.any():
                pending_tex.append(tex[over])
                pending_tri.append(t[over])
    if pending_tex:
        # texels no centre lies in: the nearest overlapping triangle (in texels) takes them
        tex = np.concatenate(pending_tex)
        tk = np.concatenate(pending_tri)
        free = best_tri[tex] < 0
        tex, tk = tex[free], tk[free]
        if len(tex):
            q = np.stack([tex % R + 0.5, tex // R + 0.5], axis=1).astype(np.float64)
            _, dist = _nearest_on_triangle(P[tk], q)
            tx, sc, tk = _best_per_texel(tex, -dist, tk)
            best_score[tx] = sc
            best_tri[tx] = tk
    _progress(progress, "texels", 1.0)
    overlapping = 0
    if deep_tex:
        _, n_deep = np.unique(np.concatenate(deep_tex), return_counts=True)
        overlapping = int(np.count_nonzero(n_deep > 1))

    index = np.nonzero(best_tri >= 0)[0]
    tri = best_tri[index]
    q = np.stack([index % R + 0.5, index // R + 0.5], axis=1).astype(np.float64)
    cons = best_score[index] < -EDGE_TOLERANCE
    if cons.any():
        p, _ = _nearest_on_triangle(P[tri[cons]], q[cons])
        q[cons] = p
    w = g[tri, :, 0] * q[:, :1] + g[tri, :, 1] * q[:, 1:] + c[tri]
    w = np.maximum(w, 0.0)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    return Texels(index=index, triangle=tri, bary=w, conservative=cons, resolution=R,
                  overlapping=overlapping)


# ------------------------------------------------------------------------------ points
def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0), n[..., 0]


def texel_points(texels: Texels, tri_positions, tri_normals, scene_size: float):
    """World points and normals of covered texels.

    Returns ``(points (K, 3), normals (K, 3), surface (K, 3))``: ``surface`` is the point on the
    triangle (after the inset), ``points`` that point lifted by ``OFFSET_REL * scene_size``
    along the oriented geometric normal (what is shaded), ``normals`` the unit shading normals.
    """
    X = np.asarray(tri_positions, np.float64)[texels.triangle]        # (K, 3, 3)
    N = np.asarray(tri_normals, np.float64)[texels.triangle]
    w = texels.bary
    p = np.einsum("ki,kij->kj", w, X)
    cen = X.mean(axis=1)
    to_c, dist = _unit(cen - p)
    p = p + to_c * np.minimum(INSET_REL * scene_size, 0.5 * dist)[:, None]
    ng, ln = _unit(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]))
    nsum = N.sum(axis=1)
    flip = np.einsum("ij,ij->i", ng, nsum) < 0
    ng = np.where(flip[:, None], -ng, ng)
    ns, lns = _unit(np.einsum("ki,kij->kj", w, N))
    bad = (lns < 1e-6) | (np.einsum("ij,ij->i", ns, ng) <= 0)
    bad &= ln > 0
    ns = np.where(bad[:, None], ng, ns)
    pts = p + ng * (OFFSET_REL * scene_size)
    return pts, ns, p


def texture_uv(scene, polygons, points):
    """Texture coordinates (N, 2) of points on core polygons from ``scene.poly_uv``, or None.

    Interpolated linearly over the polygon's triangles (0, 1, 2) and, for quads, (0, 2, 3), the
    way the renderer does for the triangles Embree hits.
    """
    if scene.poly_uv is None or not any(t is not None for t in scene.material_texture):
        return None
    V = scene.poly_vertices[polygons]
    U = scene.poly_uv[polygons]
    nv = scene.poly_nverts[polygons]
    tri = np.full(len(polygons), 3, np.int8)
    s1, t1 = inverse_parametric(V[:, [0, 1, 2, 2]], tri, points, clip=False)
    uv = U[:, 0] + s1[:, None] * (U[:, 1] - U[:, 0]) + t1[:, None] * (U[:, 2] - U[:, 0])
    second = (nv == 4) & (s1 + t1 > 1.0)
    if second.any():
        i = np.nonzero(second)[0]
        s2, t2 = inverse_parametric(V[i][:, [0, 2, 3, 3]], tri[i], points[i], clip=False)
        uv[i] = U[i, 0] + s2[:, None] * (U[i, 2] - U[i, 0]) + t2[:, None] * (U[i, 3] - U[i, 0])
    return uv


# ------------------------------------------------------------------------------ dilation
_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]


def dilate(image, mask, margin: int, *, cancel=None):
    """Grow ``image`` (H, W, C) from its ``mask`` (H, W) texels by ``margin`` rings.

    Each ring's texels (unfilled, with at least one filled 8-neighbour) take the mean of those
    neighbours. Returns (float32 image, filled mask). Texels beyond ``margin`` stay as they are.
    Work per ring: boolean shifts over the map, arithmetic only on the ring's texels.
    """
    img = np.asarray(image)
    H, W = img.shape[:2]
    C = img.shape[2] if img.ndim == 3 else 1
    # padded by one texel so that neighbours never leave the array; the pad is never filled.
    # float32 storage (the result's precision); each ring's means are summed in float64
    pimg = np.zeros((H + 2, W + 2, C), np.float32)
    pimg[1:-1, 1:-1] = img.reshape(H, W, C)
    pf = np.zeros((H + 2, W + 2), bool)
    pf[1:-1, 1:-1] = np.asarray(mask, bool)
    for _ in range(max(int(margin), 0)):
        check_cancel(cancel)
        core = pf[1:-1, 1:-1]
        near = np.zeros((H, W), bool)
        for dy, dx in _NEIGHBOURS:
            near |= pf[1 + dy:H + 1 + dy, 1 + dx:W + 1 + dx]
        ys, xs = np.nonzero(near & ~core)
        if not len(ys):
            break
        ys = ys + 1; xs = xs + 1
        acc = np.zeros((len(ys), C))
        cnt = np.zeros(len(ys))
        for dy, dx in _NEIGHBOURS:
            f = pf[ys + dy, xs + dx]
            cnt += f
            acc += pimg[ys + dy, xs + dx] * f[:, None]
        pimg[ys, xs] = acc / cnt[:, None]
        pf[ys, xs] = True
    out = np.ascontiguousarray(pimg[1:-1, 1:-1])
    return (out if img.ndim == 3 else out[..., 0]), pf[1:-1, 1:-1].copy()


# ------------------------------------------------------------------------------ the bake
@dataclass
class LightmapBake:
    """Everything :func:`bake_lightmap` computed (``return_details=True``)."""

    image: np.ndarray                 # (R, R, 3) float32 radiance, dilated
    coverage: np.ndarray              # (R, R) bool, texels shaded by the local pass
    filled: np.ndarray                # (R, R) bool, coverage plus the dilated gutter
    texels: Texels
    points: np.ndarray                # (K, 3) shaded points (lifted off the surface)
    normals: np.ndarray               # (K, 3)
    stats: dict = field(default_factory=dict)


def bake_lightmap(solution, tri_uv, tri_positions, tri_normals, tri_polygons, resolution: int,
                  settings: LocalPassSettings | None = None, *, margin: int = 4,
                  conservative: bool = True, progress=None, cancel=None,
                  return_details: bool = False):
    """An (R, R, 3) float32 lightmap of radiance ``B / pi``, row 0 at the top (v = 1).

    tri_uv (T, 3, 2) lightmap UVs of each triangle's corners, tri_positions (T, 3, 3) world
    positions, tri_normals (T, 3, 3) world corner (shading) normals, tri_polygons (T,) the core
    polygon each triangle lies on (-1: dropped, covers nothing). ``margin`` texels of gutter are
    dilated (see the module docstring). ``return_details=True`` returns a
    :class:`LightmapBake` (coverage mask, texel points, statistics) instead of the image.
    Raises :class:`core.settings.Cancelled` when ``cancel`` is set.
    """
    t0 = time.perf_counter()
    settings = settings or LocalPassSettings()
    R = int(resolution)
    uv = np.asarray(tri_uv, np.float64)
    X = np.asarray(tri_positions, np.float64)
    N = np.asarray(tri_normals, np.float64)
    poly = np.asarray(tri_polygons, np.int64).reshape(-1)
    T = len(poly)
    if uv.shape != (T, 3, 2) or X.shape != (T, 3, 3) or N.shape != (T, 3, 3):
        raise SceneError(f"lightmap triangles disagree: uv {uv.shape}, positions {X.shape}, "
                         f"normals {N.shape}, polygons ({T},); want (T, 3, 2), (T, 3, 3) x 2, (T,)")
    if int(margin) < 0:
        raise SceneError(f"lightmap margin must be >= 0, got {margin}")
    sc = solution.scene
    keep = np.nonzero((poly >= 0) & (poly < sc.n_polygons) & np.isfinite(X).all(axis=(1, 2)))[0]
    check_cancel(cancel)
    tex = rasterize_uv(uv[keep], R, conservative=conservative, progress=progress, cancel=cancel)
    tex.triangle = keep[tex.triangle]                 # indices into the caller's triangles
    t_raster = time.perf_counter() - t0

    pts, nrm, _ = texel_points(tex, X, N, sc.offset_scale)
    tpoly = poly[tex.triangle]
    img = np.zeros((R * R, 3), np.float32)
    shade_stats = {}
    t = time.perf_counter()
    if len(pts):
        sub = None
        if progress is not None:
            top = [0.0]                        # keep the bar monotonic whatever the local pass reports

            def sub(ph, f):
                top[0] = max(top[0], f)
                _progress(progress, "shade", top[0])
        # texels numbered in Z order: neighbouring texels take complementary samples
        res = shade_points(solution, pts, nrm, tpoly, settings, uv=texture_uv(sc, tpoly, pts),
                           sequence=z_order_ranks(tex.cols, tex.rows), progress=sub,
                           cancel=cancel)
        B = np.asarray(res.radiosity, np.float64)
        negative = B < 0
        img[tex.index] = np.maximum(B, 0.0) / np.pi
        shade_stats = dict(res.stats or {})
        shade_stats["texels_clamped"] = int(negative.any(axis=1).sum())
    t_shade = time.perf_counter() - t
    check_cancel(cancel)

    t = time.perf_counter()
    _progress(progress, "dilate", 0.0)
    coverage = tex.coverage
    image, filled = dilate(img.reshape(R, R, 3), coverage, margin, cancel=cancel)
    _progress(progress, "dilate", 1.0)
    if not return_details:
        return image
    stats = dict(shade_stats)
    stats.update(resolution=R, triangles=int(T), triangles_used=int(len(keep)),
                 texels_covered=int(len(tex.index)),
                 texels_conservative=int(tex.conservative.sum()),
                 texels_overlapping=int(tex.overlapping),
                 texels_dilated=int(filled.sum() - coverage.sum()), margin=int(margin),
                 bake_seconds={"raster": t_raster, "shade": t_shade,
                               "dilate": time.perf_counter() - t,
                               "total": time.perf_counter() - t0})
    return LightmapBake(image=image, coverage=coverage, filled=filled, texels=tex, points=pts,
                        normals=nrm, stats=stats)
