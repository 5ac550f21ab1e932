"""Images from a solution: coverage by camera rays, the local pass once per visible surface.

``render_image(solution, camera, settings)`` returns an (H, W, 3) float32 image of linear radiance
``B / pi`` (Cycles' units) with a box pixel filter one pixel wide (as the shared references), and
statistics.

Coverage and shading are decoupled
----------------------------------
1. **Coverage** -- ``samples_per_pixel`` stratified camera rays per pixel find *what* each pixel
   sees: a key per sample (polygon and side, or the world). Only Embree's first-hit query runs
   here, no float64 refinement.
2. **Edges** -- a pixel is an edge pixel when its samples disagree *or any of its 8 neighbours
   saw something else* (an edge that runs close to a pixel border is missed by the pixel's own
   samples but not by its neighbours'). Keys that differ only across a *smooth seam* (two
   facets of one smooth-shaded surface, or two coplanar flat polygons of one surface,
   :func:`smooth_seams`) do not make an edge: the shading is continuous there (counted as
   edges, a smooth sphere's facets would be 40 % of its edge pixels, roomfront's coplanar seams
   25 %), and a pixel whose samples saw three keys or more always is one.
   A pixel across a seam is shaded at its centre, on the polygon its centre's ray hits. Edge
   pixels are resampled with :data:`EDGE_SAMPLES` rays.
   Each (pixel, key) pair is a *group*. Its share of the pixel is, where possible, **exact**: the
   polygon is projected onto the film and clipped against the pixel square (a convex polygon
   clipped by a square); the exact area is used when every sample that falls inside that
   projection (more than :data:`EXACT_MARGIN` pixels from its outline) hits that polygon, i.e.
   nothing occludes it within the pixel. The remaining share of the pixel goes to the other groups
   in proportion to their samples. The bright edge of an emitter against a dark ceiling -- the
   largest per-pixel error by far with sampled coverage -- is thus exact.
3. **Shading** -- one local-pass evaluation per group (:func:`core.local_pass.shade_points`), at
   the point of the polygon seen through the group's film centroid (the pixel centre for interior
   pixels; the exact clipped region's centroid, or the mean of the group's samples), computed
   exactly in float64 by intersecting that camera ray with the polygon's plane and clamped into
   the polygon. Textured materials use the mean texture reflectance over the group's samples.
   Each group's share is also its weight in E's and F's ray budget under the uncertainty
   allocation (:data:`PIXEL_WEIGHTED_DRAWS`): on average ``rays`` per pixel, not per group.
4. **Compose** -- pixel = sum over its groups of share x radiance; world samples see the sky.

A pixel inside one polygon costs one local-pass evaluation however many samples found it.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np

from . import sky as sky_mod
from .geometry import inverse_parametric, polygon_point, shading_normals
from .local_pass import shade_points, shading_normals_key, texture_reflectance
from .camera import camera_rays, pixel_samples, project
from .sampling import z_order_ranks
from .settings import LocalPassSettings, check_cancel, in_order, report, worker_threads
from .hierarchy import index_ranges
from .visibility import RayCaster

#: Camera samples per edge pixel (a 4 x 4 jittered grid): they find the polygons and decide
#: occlusion; unoccluded polygons get their exact share, so few are needed (on the Cornell box
#: 16 and 64 differ from 1024 by 0.35 % and 0.22 % RMS of the image mean).
EDGE_SAMPLES = 16

#: Camera samples of edge pixels whose remaining share is split among two or more groups by
#: their samples alone (an occluded polygon beside the world, say): a 16 x 16 grid.
MIXED_SAMPLES = 256
#: E and F under the uncertainty allocation: the groups of an edge pixel share its ray budget
#: in proportion to their coverage x their leaf's spread (``weights`` of
#: :func:`core.local_pass.shade_points`). False: each group draws as a whole pixel would.
PIXEL_WEIGHTED_DRAWS = True

#: Candidate groups clipped against their pixel at once (bounds the temporaries).
CLIP_BLOCK = 1 << 13

#: Samples closer than this (in pixels) to a projected polygon's outline are not used to decide
#: whether the polygon is occluded within a pixel (Embree's float32 hits near an edge may land on
#: either side).
EXACT_MARGIN = 1e-3

#: Camera samples traced per batch (bounds memory: ~100 bytes per sample).
SAMPLE_BATCH = 1 << 20
#: Streams of :func:`core.sampling.keyed_uniform` for the camera samples: the coverage pass,
#: the edge pixels' samples and the mixed pixels' denser ones.
COVERAGE_STREAM, EDGE_STREAM, MIXED_STREAM = 0x636F76, 0x656467, 0x6D6978


# ------------------------------------------------------------------------------ coverage
class _Tracer:
    """First hits of camera rays as keys: -1 the world, else 2 * polygon + (back side seen)."""

    def __init__(self, solution, camera):
        sc = solution.scene
        caster = getattr(solution, "_camera_caster", None)
        if caster is None:
            caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_camera_visible,
                               scene_size=sc.offset_scale)
            solution._camera_caster = caster
        self.caster = caster
        normal = getattr(solution, "_poly_normals", None)
        if normal is None:
            normal, _ = sc.poly_normals_areas()
            solution._poly_normals = normal
        self.normal = normal
        self.scene = sc
        self.camera = camera
        self.textured = (sc.poly_uv is not None
                         and any(t is not None for t in sc.material_texture))

    def trace(self, u, v, texture=True):
        """Keys (N,), directions (N, 3), and texture reflectance (N, 3) or None for film samples
        (None too unless ``texture``)."""
        o, d = camera_rays(self.camera, u, v)
        _, poly, tri, b1, b2 = self.caster.intersect(o, d)
        hit = poly >= 0
        back = np.zeros(len(u), bool)
        back[hit] = np.einsum("ij,ij->i", self.normal[poly[hit]], d[hit]) > 0
        key = np.where(hit, 2 * poly + back, -1)
        rho = None
        if self.textured and texture:
            rho = np.zeros((len(u), 3))
            sc = self.scene
            p = poly[hit]
            first = tri[hit] < self.caster.n_first
            uvp = sc.poly_uv[p]
            a = uvp[:, 0]
            b = np.where(first[:, None], uvp[:, 1], uvp[:, 2])
            c = np.where(first[:, None], uvp[:, 2], uvp[:, 3])
            uv = a + b1[hit][:, None] * (b - a) + b2[hit][:, None] * (c - a)
            r, has = texture_reflectance(sc, p, uv)
            rho[hit] = np.where(has[:, None], r, sc.poly_reflectance[p])
        return key, d, rho


#: What two facets must share, besides an edge and their corner normals, to meet at a seam.
_SEAM_ATTRS = ("poly_material", "poly_object", "poly_two_sided", "poly_emits_back",
               "poly_reflectance", "poly_emission")


def smooth_seams(scene):
    """Sorted codes ``lo * (2P + 2) + hi`` of the key pairs (lo < hi) that meet at a *smooth
    seam*: two polygons sharing an edge (both vertices at bitwise equal positions; no third
    polygon on it) with equal shading normals at both ends (smooth shading), the same
    orientation and the same material, object, reflectance, emission and sidedness; the front
    keys pair and so do the back keys.

    Shading is continuous across such a seam -- it is no more a discontinuity than an element
    boundary inside a polygon -- so a pixel that straddles one needs no exact coverage: the
    facets of a smooth-shaded sphere are not edges. With flat shading (no
    ``poly_vertex_normals``) each corner's normal is its polygon's, so the seams are the edges
    between coplanar polygons of one surface: a wall or a table top built of several quads."""
    vn = getattr(scene, "poly_vertex_normals", None)
    P = int(scene.n_polygons)
    if P < 2:
        return np.zeros(0, np.int64)
    normal, _ = scene.poly_normals_areas()
    if vn is None:
        vn = np.repeat(np.asarray(normal, np.float64)[:, None, :], 4, axis=1)
    V = np.ascontiguousarray(scene.poly_vertices, np.float64).reshape(-1, 3) + 0.0   # -0 -> +0
    _, vid = np.unique(V, axis=0, return_inverse=True)
    vid = vid.reshape(P, 4)
    nv = np.asarray(scene.poly_nverts)
    # the edges (corner i, corner i + 1 mod nverts) of every polygon
    corner = np.arange(4)
    nxt = (corner[None] + 1) % nv[:, None]
    real = corner[None] < nv[:, None]
    pe, ce = np.nonzero(real)
    ne = nxt[pe, ce]
    va, vb = vid[pe, ce], vid[pe, ne]
    proper = va != vb                                  # a repeated vertex is no edge
    pe, ce, ne, va, vb = pe[proper], ce[proper], ne[proper], va[proper], vb[proper]
    swap = va > vb
    ca, cb = np.where(swap, ne, ce), np.where(swap, ce, ne)     # corners at the lower / higher id
    code = np.minimum(va, vb) * np.int64(vid.max() + 1) + np.maximum(va, vb)
    order = np.argsort(code, kind="stable")
    code, pe, ca, cb = code[order], pe[order], ca[order], cb[order]
    # Consecutive records share the edge. An edge of three or more polygons (a wall standing
    # on the line between two floor quads) is no seam: seen edge-on, the wall would hide
    # nothing in a pixel and yet divide its light.
    _, cinv, ccount = np.unique(code, return_inverse=True, return_counts=True)
    same = np.nonzero((code[1:] == code[:-1]) & (ccount[cinv[1:]] == 2))[0]
    if not len(same):
        return np.zeros(0, np.int64)
    p, q = pe[same], pe[same + 1]
    ok = p != q
    vn = np.asarray(vn, np.float64)
    for c_p, c_q in ((ca[same], ca[same + 1]), (cb[same], cb[same + 1])):
        ok &= np.abs(vn[p, c_p] - vn[q, c_q]).max(axis=1) <= 1e-5
    ok &= np.einsum("ij,ij->i", normal[p], normal[q]) > 0
    for attr in _SEAM_ATTRS:
        a = np.asarray(getattr(scene, attr))
        eq = a[p] == a[q]
        ok &= eq.reshape(len(p), -1).all(axis=1)
    p, q = p[ok], q[ok]
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    base = np.int64(2 * P + 2)
    codes = np.concatenate([(2 * lo) * base + 2 * hi, (2 * lo + 1) * base + 2 * hi + 1])
    return np.unique(codes)


def _seam_key(scene):
    """A digest of the scene arrays :func:`smooth_seams` reads besides the geometry."""
    hsh = hashlib.blake2b(shading_normals_key(scene).encode(), digest_size=16)
    for attr in _SEAM_ATTRS:
        hsh.update(np.ascontiguousarray(getattr(scene, attr)).tobytes())
    return hsh.hexdigest()


def _seam(a, b, seams, base):
    """True where keys a, b (equal shapes, a != b expected) meet at a smooth seam."""
    if not len(seams):
        return np.zeros(a.shape, bool)
    code = np.minimum(a, b) * base + np.maximum(a, b)
    pos = np.minimum(np.searchsorted(seams, code), len(seams) - 1)
    return (seams[pos] == code) & (a >= 0) & (b >= 0)


def _edge_pixels(kmin, kmax, W, H, seams=None, base=None, many=None):
    """Pixels whose samples disagree or whose 8 neighbours' (min, max) keys differ from theirs.

    ``seams`` (sorted pair codes, :func:`smooth_seams`; ``base`` the code's base): keys that
    differ only across a smooth seam do not make an edge. ``many`` (H * W,) bool: pixels whose
    samples saw more than two keys (always edges: kmin and kmax alone do not say what is
    between)."""
    a = kmin.reshape(H, W); b = kmax.reshape(H, W)
    use = seams is not None and len(seams) > 0

    def differ(x, y):
        d = x != y
        if use and d.any():
            i = np.nonzero(d)
            d[i] = ~_seam(x[i], y[i], seams, base)
        return d

    edge = differ(a, b)
    mm = None
    if many is not None:
        mm = many.reshape(H, W)
        edge |= mm
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            ys = slice(max(dy, 0), H + min(dy, 0)); yd = slice(max(-dy, 0), H + min(-dy, 0))
            xs = slice(max(dx, 0), W + min(dx, 0)); xd = slice(max(-dx, 0), W + min(-dx, 0))
            diff = differ(a[ys, xs], a[yd, xd]) | differ(b[ys, xs], b[yd, xd])
            if mm is not None:
                # a neighbour that saw three keys or more: the middle one (an occluder's
                # sliver, say) may reach into this pixel although kmin and kmax agree
                diff |= mm[ys, xs]
            edge[yd, xd] |= diff
    return np.nonzero(edge.ravel())[0]


def _clip_square(px, py, U, V, nv, lines=None):
    """Exact area and centroid of pixel squares clipped by convex projected polygons.

    px, py (G,) pixel corners; U, V (G, 4) projected vertices (triangles repeat vertex 2);
    ``lines``: their :func:`_edge_lines` if the caller has them. Returns area (G,) in pixels
    and centroid (G, 2). A polygon covering the whole square or lying inside it needs no
    clipping; the others: Sutherland-Hodgman of the square against each polygon edge, in
    fixed-size arrays (at most 8 vertices: a square cut by 4 lines).
    """
    G = len(px)
    lines = _edge_lines(U, V) if lines is None else lines
    if G > CLIP_BLOCK:
        # in blocks: bounds the (G, 16) temporaries below
        out = [_clip_square(px[s:s + CLIP_BLOCK], py[s:s + CLIP_BLOCK], U[s:s + CLIP_BLOCK],
                            V[s:s + CLIP_BLOCK], nv[s:s + CLIP_BLOCK],
                            tuple(x[s:s + CLIP_BLOCK] for x in lines))
               for s in range(0, G, CLIP_BLOCK)]
        return np.concatenate([a for a, _ in out]), np.concatenate([c for _, c in out])
    # A polygon that covers the whole square (all four corners inside): area 1, centre (the
    # edge pixels of a small occluder in front of a large wall); only the others are clipped.
    cx4 = np.stack([px, px + 1, px + 1, px], axis=1)
    cy4 = np.stack([py, py, py + 1, py + 1], axis=1)
    full = (_inside_distance(U, V, nv, cx4, cy4, lines) >= 0).all(axis=1)
    # A polygon inside the square (a far small one): its own area and centroid.
    within = ~full & ((U >= px[:, None]) & (U <= px[:, None] + 1)
                      & (V >= py[:, None]) & (V <= py[:, None] + 1)).all(axis=1)
    if full.any() or within.any():
        area = np.ones(G)
        cen = np.stack([px + 0.5, py + 0.5], axis=1)
        w = np.nonzero(within)[0]
        if len(w):
            area[w], cen[w] = _polygon_area_centroid(U[w], V[w], px[w], py[w])
        rest = np.nonzero(~full & ~within)[0]
        if len(rest):
            area[rest], cen[rest] = _clip_square(px[rest], py[rest], U[rest], V[rest], nv[rest],
                                                 tuple(x[rest] for x in lines))
        return area, cen
    # Orientation of the projected polygon.
    sa = 0.5 * (U * np.roll(V, -1, axis=1) - np.roll(U, -1, axis=1) * V).sum(axis=1)
    sgn = np.where(sa >= 0, 1.0, -1.0)
    K = 8
    # x and y in separate (G, K) arrays: numpy's inner loops then run along K, not along 2
    X = np.empty((G, K)); Y = np.empty((G, K))
    X[:, 0], X[:, 1], X[:, 2], X[:, 3] = px, px + 1, px + 1, px
    Y[:, 0], Y[:, 1], Y[:, 2], Y[:, 3] = py, py, py + 1, py + 1
    X[:, 4:] = X[:, 3:4]; Y[:, 4:] = Y[:, 3:4]  # padding repeats the last vertex
    nq = np.full(G, 4)                          # real vertices; slots >= nq are padding
    slot = np.arange(K)[None]
    rows = np.arange(G)
    for i in range(4):
        j = (i + 1) % 4
        ax, ay = U[:, i], V[:, i]
        ex, ey = U[:, j] - ax, V[:, j] - ay
        # Triangles repeat vertex 2 in slot 3: edge 2 -> 3 has zero length and is skipped.
        degenerate = (ex == 0) & (ey == 0)
        d = sgn[:, None] * (ex[:, None] * (Y - ay[:, None]) - ey[:, None] * (X - ax[:, None]))
        d = np.where(degenerate[:, None], 1.0, d)
        ins = d >= 0
        Xn, Yn = np.roll(X, -1, axis=1), np.roll(Y, -1, axis=1)
        dn = np.roll(d, -1, axis=1)
        cross = ins != np.roll(ins, -1, axis=1)
        t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
        CX = np.empty((G, 2 * K)); CY = np.empty((G, 2 * K))
        CX[:, 0::2] = X; CX[:, 1::2] = X + t * (Xn - X)
        CY[:, 0::2] = Y; CY[:, 1::2] = Y + t * (Yn - Y)
        valid = np.empty((G, 2 * K), bool)
        # A padding slot repeats the last real vertex: it emits no vertex of its own; only the
        # closing edge (last slot -> slot 0) can cross, and it emits that crossing.
        valid[:, 0::2] = ins & (slot < nq[:, None])
        valid[:, 1::2] = cross
        # Compact the valid vertices to the front (in order), pad with the last valid one:
        # each valid slot goes to its rank among the valid ones (a scatter, not a sort).
        rank = np.cumsum(valid, axis=1) - 1
        nq = np.minimum(rank[:, -1] + 1, K)
        r, c = np.nonzero(valid & (rank < K))
        X = np.zeros((G, K)); Y = np.zeros((G, K))
        X[r, rank[r, c]] = CX[r, c]; Y[r, rank[r, c]] = CY[r, c]
        pad = slot >= nq[:, None]
        last = np.maximum(nq - 1, 0)
        X = np.where(pad, X[rows, last][:, None], X)
        Y = np.where(pad, Y[rows, last][:, None], Y)
        # Consecutive duplicates (zero-length edges) are harmless for the shoelace sums below.
    return _polygon_area_centroid(X, Y, px, py)


def _polygon_area_centroid(x, y, px, py):
    """|Area| and centroid (G, 2) of polygons with vertices x, y (G, k) (repeated vertices
    allowed); the pixel centre (px + 0.5, py + 0.5) where the area is 0."""
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cr = x * yn - xn * y
    A = 0.5 * cr.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = ((x + xn) * cr).sum(axis=1) / (6 * A)
        cy = ((y + yn) * cr).sum(axis=1) / (6 * A)
    ok = np.abs(A) > 0
    cen = np.stack([np.where(ok, cx, px + 0.5), np.where(ok, cy, py + 0.5)], 1)
    return np.abs(A), cen


_NEXT = [1, 2, 3, 0]


def _edge_lines(U, V):
    """The edges of projected convex polygons (M, 4) as lines: (a, b, c) (M, 4) each, with
    ``a x + b y + c`` the signed distance (pixels, > 0 inside) from edge i; a zero-length edge
    (a triangle's repeated vertex) gets (0, 0, +inf), never the nearest."""
    Un, Vn = U[:, _NEXT], V[:, _NEXT]
    sa = 0.5 * (U * Vn - Un * V).sum(axis=1)
    sgn = np.where(sa >= 0, 1.0, -1.0)[:, None]
    ex, ey = Un - U, Vn - V
    L = np.hypot(ex, ey)
    ok = L > 0
    s = np.where(ok, sgn / np.where(ok, L, 1.0), 0.0)
    return -s * ey, s * ex, np.where(ok, s * (ey * U - ex * V), np.inf)


def _inside_distance(U, V, nv, qx, qy, lines=None):
    """Signed distance (pixels, > 0 inside) of points from projected convex polygons (M, 4):
    qx, qy (M,) one point per polygon, or (M, k) k points per polygon (each polygon's edge
    lines, :func:`_edge_lines`, are formed once for its k points; ``lines``: the caller's)."""
    a, b, c = _edge_lines(U, V) if lines is None else lines
    if np.ndim(qx) == 2:
        a, b, c = a[:, :, None], b[:, :, None], c[:, :, None]
    dist = None
    for i in range(4):
        d = a[:, i] * qx + b[:, i] * qy + c[:, i]
        dist = d if dist is None else np.minimum(dist, d)
    return dist


# ------------------------------------------------------------------------------ the renderer
def render_image(solution, camera, settings: LocalPassSettings | None = None, *, pixels=None,
                 progress=None, cancel=None):
    """Render ``camera``'s view: ((H, W, 3) float32 linear radiance, stats). See the module doc.

    ``pixels``: optional flat pixel indices (row-major) or an (H, W) bool mask; only those pixels
    are shaded (the others stay 0), e.g. a region or a sparse grid for a quick error estimate.
    Coverage is still found for the whole image (it is cheap and edges need neighbours).
    """
    settings = settings or LocalPassSettings()
    camera.validate()                   # a camera passed in directly is checked like a scene's
    threads = worker_threads(settings.threads)
    seed = int(settings.seed) + 7919
    t0 = time.perf_counter()
    W, H = int(camera.width), int(camera.height)
    npx = W * H
    spp = max(int(settings.samples_per_pixel), 1)
    tr = _Tracer(solution, camera)
    sc = solution.scene
    report(progress, "camera rays", 0.0)

    # 1. coverage -------------------------------------------------------------------------
    kmin = np.empty(npx, np.int64); kmax = np.empty(npx, np.int64)
    three = np.zeros(npx, bool)                   # pixels whose samples saw 3 or more keys
    found_pix, found_key = [], []
    sky_sum = np.zeros((npx, 3)) if not sc.sky.is_black else None
    rho_sum = np.zeros((npx, 3)) if tr.textured else None
    # Blocks of pixels, at least one per thread (numpy and Embree release the GIL); samples are
    # keyed by pixel, so the blocks do not change them; blocks write disjoint slices of the
    # per-pixel arrays.
    step = max(min(SAMPLE_BATCH // spp, -(-npx // threads)), 1)
    cstarts = list(range(0, npx, step))

    def cover(bi):
        check_cancel(cancel)
        s = cstarts[bi]
        block = np.arange(s, min(s + step, npx))
        u, v, pix = pixel_samples(W, H, spp, (seed, COVERAGE_STREAM), block)
        key, d, rho = tr.trace(u, v)
        k2 = key.reshape(-1, spp)
        kmin[block] = k2.min(axis=1); kmax[block] = k2.max(axis=1)
        # Pixels whose samples hit more than one key: all their keys (kmin / kmax keep only
        # the extremes), so that an edge pixel's neighbours offer every polygon they saw.
        many = np.nonzero((k2 != k2[:, :1]).any(axis=1))[0]
        fp = fk = None
        if len(many):
            ks = np.sort(k2[many], axis=1)
            first = np.ones(ks.shape, bool)
            first[:, 1:] = ks[:, 1:] != ks[:, :-1]
            three[block[many]] = first.sum(axis=1) > 2
            fp = np.repeat(block[many], spp)[first.ravel()]
            fk = ks.ravel()[first.ravel()]
        local = pix - s
        if sky_sum is not None:
            miss = key < 0
            if miss.any():
                L = sky_mod.radiance(sc.sky, d[miss])
                for c in range(3):
                    sky_sum[block, c] += np.bincount(local[miss], weights=L[:, c],
                                                     minlength=len(block))
        if rho_sum is not None:
            for c in range(3):
                rho_sum[block, c] += np.bincount(local, weights=rho[:, c], minlength=len(block))
        return fp, fk

    res_cov = []
    for i, res in enumerate(in_order(cover, len(cstarts), threads)):
        res_cov.append(res)
        report(progress, "camera rays", (i + 1) / len(cstarts))
    for fp, fk in res_cov:
        if fp is not None:
            found_pix.append(fp); found_key.append(fk)
    found = (np.concatenate(found_pix) if found_pix else np.zeros(0, np.int64),
             np.concatenate(found_key) if found_key else np.zeros(0, np.int64))
    t_cov = time.perf_counter() - t0

    # 2. edges ----------------------------------------------------------------------------
    t = time.perf_counter()
    # Cached per solution, keyed by what the seams depend on beyond the solved geometry: a
    # cached solution is reused with newly gathered shading normals and materials.
    seam_key = _seam_key(sc)
    cached = getattr(solution, "_smooth_seams", None)
    if cached is None or cached[0] != seam_key:
        cached = (seam_key, smooth_seams(sc))
        solution._smooth_seams = cached
    seams = cached[1]
    edge = _edge_pixels(kmin, kmax, W, H, seams, np.int64(2 * sc.n_polygons + 2), three)
    wanted = np.ones(npx, bool)
    if pixels is not None:
        pm = np.asarray(pixels)
        if pm.dtype == bool:
            wanted = pm.reshape(-1).copy()
        else:
            wanted = np.zeros(npx, bool); wanted[pm.reshape(-1)] = True
    is_edge = np.zeros(npx, bool); is_edge[edge] = True
    edge = edge[wanted[edge]]
    inner = np.nonzero(~is_edge & wanted)[0]
    # Interior pixels: one group each, at the pixel centre. One that straddles a seam (two
    # keys) takes the polygon its centre's ray hits: with the other one the point would be
    # clamped onto the seam, up to half a pixel from the centre (in a steep gradient a 2 x
    # error on roomfront's ceiling).
    ikey = kmin[inner].copy()
    split = np.nonzero(kmax[inner] != ikey)[0]
    if len(split):
        cp = inner[split]
        kc, _, _ = tr.trace((cp % W + 0.5) / W, (cp // W + 0.5) / H)
        ikey[split] = np.where(kc == kmax[cp], kc, ikey[split])
    g_pix = [inner]
    g_key = [ikey]
    g_w = [np.ones(len(inner))]
    g_film = [np.stack([inner % W + 0.5, inner // W + 0.5], 1)]
    g_sky = [sky_sum[inner] / spp] if sky_sum is not None else None
    g_rho = [rho_sum[inner] / spp] if rho_sum is not None else None
    n_exact = 0
    n_edge_samples = 0
    n_mixed = 0
    if len(edge):
        es = EDGE_SAMPLES if EDGE_SAMPLES > spp else spp
        # Batches of edge pixels, at least one per thread (numpy and Embree release the GIL).
        # Samples are keyed by pixel, and a pixel's candidate keys come from every edge pixel
        # around it (the keys their samples see, traced first), never from the batch alone:
        # the image depends neither on the batches nor on the threads.
        estep = max(min(SAMPLE_BATCH // es, -(-len(edge) // threads)), 1)
        starts = list(range(0, len(edge), estep))

        def edge_keys(bi):
            check_cancel(cancel)
            px_ = edge[starts[bi]:starts[bi] + estep]
            u, v, pix = pixel_samples(W, H, es, (seed, EDGE_STREAM), px_)
            key, _, _ = tr.trace(u, v, texture=False)
            base = np.int64(2 * sc.n_polygons + 2)
            gk = np.unique(pix * base + (key + 1))
            return gk // base, gk % base - 1

        seen = list(in_order(edge_keys, len(starts), threads))
        seen = (np.concatenate([a for a, _ in seen]), np.concatenate([b for _, b in seen]))
        lists = [found, seen]

        def batch(bi):
            check_cancel(cancel)
            res = _edge_groups(tr, edge[starts[bi]:starts[bi] + estep], es,
                               (seed, EDGE_STREAM), W, H, kmin, kmax, lists)
            results = [res]
            mixed = 0
            if len(res["mixed"]) and MIXED_SAMPLES > es:
                # Resample the pixels whose shares rest on samples alone, more densely.
                res2 = _edge_groups(tr, res["mixed"], MIXED_SAMPLES, (seed, MIXED_STREAM), W,
                                    H, kmin, kmax, lists)
                drop = np.isin(res["pix"], res["mixed"])
                for k_ in ("pix", "key", "w", "film", "sky", "rho"):
                    if res[k_] is not None:
                        res[k_] = res[k_][~drop]
                results.append(res2)
                mixed = len(res["mixed"])
            return results, mixed

        done = []
        for i, res in enumerate(in_order(batch, len(starts), threads)):
            done.append(res)
            report(progress, "edges", (i + 1) / len(starts))
        for results, mixed in done:
            n_mixed += mixed
            for r_ in results:
                n_exact += r_["exact"]
                n_edge_samples += r_["samples"]
                g_pix.append(r_["pix"]); g_key.append(r_["key"]); g_w.append(r_["w"])
                g_film.append(r_["film"])
                if g_sky is not None:
                    g_sky.append(r_["sky"])
                if g_rho is not None:
                    g_rho.append(r_["rho"])
    g_pix = np.concatenate(g_pix); g_key = np.concatenate(g_key); g_w = np.concatenate(g_w)
    g_film = np.concatenate(g_film)
    t_edge = time.perf_counter() - t

    # 3. shading --------------------------------------------------------------------------
    img = np.zeros((npx, 3))
    if g_sky is not None:
        gs = np.concatenate(g_sky)
        miss = g_key < 0
        for c in range(3):
            img[:, c] += np.bincount(g_pix[miss], weights=g_w[miss] * gs[miss, c], minlength=npx)
    poly = g_key // 2
    back = (g_key % 2) == 1
    surf = g_key >= 0
    # The back of a one-sided polygon (the inside of a closed mesh) carries no light.
    has_back = solution.hierarchy.sides.back_side[np.maximum(poly, 0)] >= 0
    dark = surf & back & ~has_back
    shade = np.nonzero(surf & ~dark)[0]
    # Numbered in Z order on the film: the local pass spreads the random offsets of
    # consecutive points evenly (core.sampling.sequence_offsets), so neighbouring pixels
    # take complementary samples and their errors cancel in any block of them.
    zseq = z_order_ranks(g_pix[shade] % W, g_pix[shade] // W)
    pts, nrm = _film_points(tr, camera, g_film[shade], poly[shade], back[shade])
    rho_override = np.concatenate(g_rho)[shade] if g_rho is not None else None
    t = time.perf_counter()
    res = shade_points(solution, pts, nrm, poly[shade], settings, reflectance=rho_override,
                       sequence=zseq,
                       weights=np.minimum(g_w[shade], 1.0) if PIXEL_WEIGHTED_DRAWS else None,
                       progress=progress, cancel=cancel)
    t_shade = time.perf_counter() - t
    rad = res.radiosity / np.pi * g_w[shade, None]
    for c in range(3):
        img[:, c] += np.bincount(g_pix[shade], weights=rad[:, c], minlength=npx)
    stats = dict(res.stats)
    npr = int(wanted.sum())
    stats.update(width=W, height=H, samples_per_pixel=spp, edge_pixels=int(len(edge)),
                 pixels_shaded=npr,
                 edge_samples=int(n_edge_samples), exact_coverage_groups=int(n_exact),
                 mixed_pixels=int(n_mixed),
                 camera_rays=int(npx * spp + n_edge_samples), shading_points=int(len(shade)),
                 dark_backface_groups=int(dark.sum()),
                 shadow_rays_per_pixel=res.stats["shadow_rays"] / max(npr, 1),
                 links_per_pixel=res.stats["pairs"] / max(npr, 1),
                 seconds_camera=t_cov, seconds_edges=t_edge, seconds_shade=t_shade,
                 seconds=time.perf_counter() - t0)
    report(progress, "render", 1.0)
    return img.reshape(H, W, 3).astype(np.float32), stats


def _edge_groups(tr, pixels, es, samples_key, W, H, kmin, kmax, found=()):
    """Groups (pixel, key) of edge pixels with their shares, film centroids, sky and texture.

    ``samples_key`` (seed, stream) keys the pixels' ``es`` samples (:func:`core.camera.pixel_samples`). The
    candidate keys of a pixel are those its samples hit plus those found in it and its 8
    neighbours: a sliver of a polygon too thin for any sample still gets its exact area when
    nothing occludes it, and the rest of a pixel no sample saw goes to the others (by their
    projected area; the world counts as behind everything). ``found``: lists of (pixels, keys)
    sorted by pixel, here every key of the coverage samples of pixels that saw more than one
    (kmin and kmax alone lose the middle ones: a bright emitter's sliver between two other
    polygons went missing from its neighbour's candidates, and that pixel came out dark) and
    every key the edge pixels' own samples saw: what a pixel's candidates are does not depend
    on which pixels share its batch."""
    sc = tr.scene
    u, v, pix = pixel_samples(W, H, es, samples_key, pixels)
    key, d, rho = tr.trace(u, v)
    base = np.int64(2 * sc.n_polygons + 2)
    gk = pix * base + (key + 1)
    # Neighbour keys as extra candidates: what the coverage pass and the edge samples saw there.
    lists = [f for f in found if f is not None and len(f[0])]
    py, px = pixels // W, pixels % W
    extra = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            qy, qx = py + dy, px + dx
            inside = (qy >= 0) & (qy < H) & (qx >= 0) & (qx < W)
            q = np.where(inside, qy * W + qx, 0)
            for kk in (kmin, kmax):
                k2 = np.where(inside, kk[q], -2)
                keep = k2 >= -1                     # surfaces and the world
                extra.append(pixels[keep] * base + (k2[keep] + 1))
            for fp, fk in lists:
                a = np.searchsorted(fp, q, side="left")
                b = np.where(inside, np.searchsorted(fp, q, side="right"), a)
                n_ = b - a
                if n_.any():
                    idx = index_ranges(a, b)
                    extra.append(np.repeat(pixels, n_) * base + (fk[idx] + 1))
    ug = np.unique(np.concatenate([gk] + extra))
    inv = np.searchsorted(ug, gk)
    G = len(ug)
    cnt = np.bincount(inv, minlength=G).astype(np.float64)
    gpix = ug // base
    gkey = ug % base - 1
    U = u * W; V = v * H
    has = cnt > 0
    cs = np.where(has, cnt, 1.0)
    mean_u = np.where(has, np.bincount(inv, weights=U, minlength=G) / cs, gpix % W + 0.5)
    mean_v = np.where(has, np.bincount(inv, weights=V, minlength=G) / cs, gpix // W + 0.5)
    film = np.stack([mean_u, mean_v], 1)
    share = cnt / float(es)
    # Exact coverage of unoccluded polygons.
    cand = np.nonzero(gkey >= 0)[0]
    exact = np.zeros(G, bool)
    if len(cand):
        p = gkey[cand] // 2
        Up, Vp, front = project(tr.camera, sc.poly_vertices[p])
        ok = front.all(axis=1)
        px = (gpix[cand] % W).astype(np.float64); py = (gpix[cand] // W).astype(np.float64)
        lines = _edge_lines(Up, Vp)                # once, for the clipping and the test below
        area, cen = _clip_square(px, py, Up, Vp, sc.poly_nverts[p], lines)
        # Occlusion test: every sample of the pixel deep inside the projection hits the polygon.
        # Pairs (sample, candidate group of the same pixel): samples are grouped by pixel.
        pstart = np.searchsorted(pix, gpix[cand])          # first sample of each candidate's pixel
        si = pstart[:, None] + np.arange(es)[None]          # (candidates, es) its pixel's samples
        dist = _inside_distance(Up, Vp, sc.poly_nverts[p], U[si], V[si], lines)
        bad = (dist > EXACT_MARGIN) & (key[si] != gkey[cand][:, None])
        occluded = bad.any(axis=1)
        good = ok & ~occluded & np.isfinite(area)
        exact[cand[good]] = True
        ex_area = np.zeros(G); ex_area[cand[good]] = area[good]
        cen_g = film.copy(); cen_g[cand] = cen
        pid = np.unique(gpix, return_inverse=True)[1]
        P = pid.max() + 1
        # Exact areas that overfill a pixel overlap in projection: the nearer polygon occludes
        # the farther one where no sample showed it. Compare depths along one ray per pixel,
        # through the centroid of its smallest exact group (inside the overlap, typically), and
        # demote the deepest until the areas fit.
        for _ in range(8):
            sum_exact = np.bincount(pid, weights=np.where(exact, ex_area, 0.0), minlength=P)
            over = sum_exact > 1.0 + 1e-6
            if not over.any():
                break
            co = np.nonzero(exact & over[pid])[0]
            am = np.full(P, np.inf)
            np.minimum.at(am, pid[co], ex_area[co])
            small = co[ex_area[co] <= am[pid[co]]]
            ref_film = np.zeros((P, 2))
            ref_film[pid[small]] = cen_g[small]
            rf = ref_film[pid[co]]
            o, dr = camera_rays(tr.camera, rf[:, 0] / W, rf[:, 1] / H)
            pc = gkey[co] // 2
            nn = tr.normal[pc]
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = np.einsum("ij,ij->i", nn, sc.poly_vertices[pc, 0] - o) \
                    / np.einsum("ij,ij->i", nn, dr)
            tt = np.where(np.isfinite(tt), tt, np.inf)
            dm = np.full(P, -np.inf)
            np.maximum.at(dm, pid[co], tt)
            exact[co[tt >= dm[pid[co]]]] = False
        # Per pixel: exact groups take their area; the rest share the remainder by samples.
        sum_exact = np.bincount(pid, weights=np.where(exact, ex_area, 0.0), minlength=P)
        # The remainder goes to the other groups by their samples; where none of them was
        # sampled (a thin strip of an occluded polygon), by their projected areas.
        proj = np.zeros(G); proj[cand] = np.where(np.isfinite(area), area, 0.0)
        proj[gkey < 0] = 1.0                       # the world: behind everything
        wt = np.where(exact, 0.0, cnt)
        n_other = np.bincount(pid, weights=wt, minlength=P)
        wt = np.where(n_other[pid] > 0, wt, np.where(exact, 0.0, proj))
        n_other = np.bincount(pid, weights=wt, minlength=P)
        rem = 1.0 - sum_exact
        fallback = rem < -1e-6
        share_ex = np.where(exact, ex_area, 0.0)
        share_ot = np.where(exact, 0.0,
                            np.where(n_other[pid] > 0, wt / np.where(n_other[pid] > 0,
                                                                     n_other[pid], 1.0), 0.0)
                            * np.maximum(rem[pid], 0.0))
        # No other group: normalise the exact ones (adjacent polygons tiling the pixel).
        only = (n_other[pid] == 0) & (sum_exact[pid] > 0)
        share_ex = np.where(only, share_ex / np.where(only, sum_exact[pid], 1.0), share_ex)
        new = share_ex + share_ot
        share = np.where(fallback[pid], share, new)
        exact &= ~fallback[pid]
        film = np.where(exact[:, None], cen_g, film)
    sky = None
    if not sc.sky.is_black:
        sky = np.zeros((G, 3))
        miss = key < 0
        if miss.any():
            L = sky_mod.radiance(sc.sky, d[miss])
            for c in range(3):
                sky[:, c] = np.bincount(inv[miss], weights=L[:, c], minlength=G)
        sky /= cs[:, None]
        lone = (gkey < 0) & ~has                    # the world, unsampled: the pixel centre's
        if lone.any():
            _, dc = camera_rays(tr.camera, (gpix[lone] % W + 0.5) / W, (gpix[lone] // W + 0.5) / H)
            sky[lone] = sky_mod.radiance(sc.sky, dc)
    rho_g = None
    if rho is not None:
        rho_g = np.stack([np.bincount(inv, weights=rho[:, c], minlength=G) for c in range(3)], 1)
        rho_g /= cs[:, None]
        rho_g[~has] = sc.poly_reflectance[np.maximum(gkey[~has], 0) // 2]
    keep = share > 0
    # Pixels whose remainder is shared by two or more sampled groups (e.g. an occluded polygon
    # and the world): their shares are only as good as the samples.
    pid_all = np.unique(gpix, return_inverse=True)[1]
    n_sampled = np.bincount(pid_all, weights=(~exact & keep & (cnt > 0)), minlength=len(pixels))
    mixed = np.unique(gpix)[n_sampled > 1]
    return {"pix": gpix[keep], "key": gkey[keep], "w": share[keep], "film": film[keep],
            "sky": None if sky is None else sky[keep], "rho": None if rho_g is None else rho_g[keep],
            "exact": int((exact & keep).sum()), "samples": int(len(u)), "mixed": mixed}


def _film_points(tr, camera, film, poly, back):
    """Points of ``poly`` seen through film positions (pixels), clamped into the polygon, and
    their normals facing the camera. float64 ray-plane intersection."""
    sc = tr.scene
    o, d = camera_rays(camera, film[:, 0] / camera.width, film[:, 1] / camera.height)
    n = tr.normal[poly]
    v0 = sc.poly_vertices[poly, 0]
    den = np.einsum("ij,ij->i", n, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("ij,ij->i", n, v0 - o) / den
    p = o + d * t[:, None]
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        p[bad] = sc.poly_vertices[poly[bad]].mean(axis=1)
    p, s, t = clamp_to_polygons(sc.poly_vertices[poly], sc.poly_nverts[poly], p, params=True)
    vn = getattr(sc, "poly_vertex_normals", None)
    if vn is not None:
        # Smooth shading: the vertex normals interpolated like the position (bilinear on quads,
        # barycentric on triangles); the local pass fits its form factors over this same field.
        # (kept on the geometric normal's side, the side being shaded)
        n = shading_normals(np.asarray(vn, np.float64)[poly], sc.poly_nverts[poly], s, t, n)
    nrm = np.where(back[:, None], -n, n)
    return p, nrm


def clamp_to_polygons(verts, nverts, p, params=False):
    """The points of the polygons (N, 4, 3) nearest (in parameter space) to p (N, 3): points on
    the plane inside the polygon stay where they are (to round-off). With ``params`` also their
    parameters (s, t) (bilinear for quads, barycentric weights of vertices 1 and 2 for
    triangles)."""
    s, t = inverse_parametric(verts, nverts, p, clip=False)
    tri = nverts == 3
    s = np.clip(s, 0.0, 1.0); t = np.clip(t, 0.0, 1.0)
    st = s + t
    over = tri & (st > 1)
    s = np.where(over, s / np.where(over, st, 1.0), s)
    t = np.where(over, t / np.where(over, st, 1.0), t)
    q = polygon_point(verts, nverts, s, t)
    return (q, s, t) if params else q
