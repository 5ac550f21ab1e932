"""The local pass: irradiance at arbitrary surface points by reusing the links (methods A-F).

For a point x on leaf element e (Lischinski, Tampieri & Greenberg 1993; the optimised local
pass paper, section 3)::

    B(x) = E(x) + rho(x) H(x),   H(x) = sum over the links of e AND of every ancestor of e of
                                         B_src * FF(x, src) * V(x, src)

=======  ==================================================================================
method   FF(x, src)                          V(x, src)
=======  ==================================================================================
A        (none: B(x) = the leaf's stored radiosity, rho(x) E(x) applied for textures)
B        exact point-to-polygon (clusters:   the link's stored V
         bounded isotropic estimate; lamps:
         cos/d^2; sky cells: Lambert at
         infinity)
C        as B                                 ``rays`` shadow rays to every link's source
D        as B                                 rays (as C) for primary sources, stored V else
E        as B                                 a budget of ``rays`` rays per point, importance-
                                              sampled over the links (below)
F        as B                                 as E over the links not flagged fully visible;
                                              fully visible links use V = 1 and get no ray
=======  ==================================================================================

E and F (paper eq. 5). The links of a leaf are ordered and given the discrete distribution
``p_i = (1 - u) C_i / D + u / n`` with ``C_i = B_src,i F_i V_i`` from the *stored* link values,
``D = sum_i C_i`` -- the irradiance stored at the node, the paper's denominator (for F the sum over
the non-fully-visible links only) -- and a uniform share ``u`` so that no link has probability 0.
N = ``rays`` links are drawn per point (inverse CDF by ``np.searchsorted`` on prefix sums); a drawn
link casts one ray to a random point of its source. The estimate is the control-variate form

    H(x) = sum_i B_i FF_i(x) V_i  +  (1/N) sum_j B_kj FF_kj(x) (v_j - V_kj) / p_kj

which is unbiased for the ray-traced visibility whatever the stored V, and reduces to the paper's
figure 2 -- "a link that gets no ray keeps its stored visibility" -- for links that draw no ray,
while a link that draws its expected share ``N p_i`` of rays gets exactly the fraction of its rays
that passed.

Memory: (point, link) pairs are built per chunk of points so that a chunk holds at most
``settings.chunk_pairs`` pairs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import form_factors as ff
from . import lamps as lamp_mod
from .geometry import polygon_normals_areas
from .hierarchy import CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, PRIMARY, SKY, _ranges
from .sampling import pick_by_area, points_on_polygons
from .scene import SceneError
from .settings import METHODS, LocalPassSettings, check_cancel, report
from .sky import sample_cell_directions
from .visibility import RayCaster


@dataclass
class ShadeResult:
    """Radiosity (N, 3) and irradiance (N, 3) at the points, and statistics."""

    radiosity: np.ndarray
    irradiance: np.ndarray
    stats: dict = field(default_factory=dict)


class LocalPass:
    """Per-solution state of the local pass (the ray caster, the link lists per leaf)."""

    def __init__(self, solution):
        self.sol = solution
        h = solution.hierarchy
        self.h = h
        sc = solution.scene
        self.caster = getattr(solution, "_caster", None)
        if self.caster is None:
            self.caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow,
                                    scene_size=sc.size)
            solution._caster = self.caster
        self.order, self.start = solution.links_by_receiver()
        sides = h.sides
        self.cum_side_area = np.cumsum(sides.area[h.side_order])
        self._chains = {}

    # ------------------------------------------------------------------ locate
    def locate(self, points, normals, polygons):
        """Side and leaf element of each point: (side (N,), leaf (N,)). -1 where none."""
        h = self.h
        sides = h.sides
        side = sides.side_for(polygons, normals)
        ok = side >= 0
        leaf = np.full(len(points), -1, np.int64)
        if ok.any():
            sd = side[ok]
            s, t = inverse_parametric(sides.verts[sd], sides.nverts[sd], points[ok])
            leaf[ok] = h.locate(sd, s, t)
        return side, leaf

    def chain_links(self, leaves):
        """Links received by each leaf and its ancestors: (owner position (M,), link (M,)).

        Walks all leaves up the hierarchy one level per step (depth ~ 10-20 steps).
        """
        nd = self.h.nodes
        cur = leaves.copy()
        pos = np.arange(len(leaves))
        owners, links = [], []
        while len(cur):
            a, b = self.start[cur], self.start[cur + 1]
            li = _ranges(a, b)
            owners.append(np.repeat(pos, b - a))
            links.append(self.order[li])
            par = nd.parent[cur]
            keep = par >= 0
            cur, pos = par[keep], pos[keep]
        if not owners:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        o = np.concatenate(owners); l = np.concatenate(links)
        srt = np.argsort(o, kind="stable")
        return o[srt], l[srt]

    # ------------------------------------------------------------------ shading
    def shade(self, points, normals, polygons, settings: LocalPassSettings, *, uv=None,
              progress=None, cancel=None) -> ShadeResult:
        t0 = time.perf_counter()
        method = settings.method.upper()
        if method not in METHODS and method != "A_SMOOTH":
            raise SceneError(f"unknown local-pass method {settings.method!r}; use one of A-F")
        if method in "CDEF" and settings.rays < 1:
            raise SceneError("the local pass needs at least 1 ray per point for methods C-F")
        points = np.asarray(points, np.float64)
        normals = np.asarray(normals, np.float64)
        polygons = np.asarray(polygons, np.int64)
        N = len(points)
        sol = self.sol
        nd = self.h.nodes
        side, leaf = self.locate(points, normals, polygons)
        ok = leaf >= 0
        sides = self.h.sides
        rho = np.zeros((N, 3))
        rho[ok] = sides.rho[side[ok]]
        tex_rho = _texture_reflectance(sol.scene, polygons, uv)
        if tex_rho is not None:
            rho = np.where(tex_rho[1][:, None], tex_rho[0], rho)
        E = np.zeros((N, 3))
        E[ok] = sides.emission[side[ok]]
        H = np.zeros((N, 3))
        stats = {"method": method, "points": int(N), "shadow_rays": 0, "pairs": 0}
        if method in ("A", "A_SMOOTH"):
            H[ok] = sol.H_down[leaf[ok]]
            if method == "A_SMOOTH":
                H[ok] = self._smooth_irradiance(points[ok], side[ok], leaf[ok])
        else:
            rng = np.random.default_rng(settings.seed)
            idx = np.nonzero(ok)[0]
            # Sort by leaf so that chunks share leaves' link lists.
            idx = idx[np.argsort(leaf[idx], kind="stable")]
            pos = 0
            while pos < len(idx):
                check_cancel(cancel)
                report(progress, "shade", pos / max(len(idx), 1))
                # Chunk: grow until the pair budget is reached.
                chunk = self._next_chunk(idx, pos, leaf, settings.chunk_pairs)
                sel = idx[pos:pos + chunk]
                pos += chunk
                Hc, nrays, npairs = self._shade_chunk(points[sel], normals[sel], leaf[sel],
                                                      method, settings, rng)
                H[sel] = Hc
                stats["shadow_rays"] += int(nrays)
                stats["pairs"] += int(npairs)
        B = E + rho * H
        stats["seconds"] = time.perf_counter() - t0
        stats["links_per_point"] = stats["pairs"] / max(N, 1)
        stats["shadow_rays_per_point"] = stats["shadow_rays"] / max(N, 1)
        stats["unlocated_points"] = int((~ok).sum())
        report(progress, "shade", 1.0)
        return ShadeResult(B, H, stats)

    def _next_chunk(self, idx, pos, leaf, budget):
        """Number of points from ``idx[pos:]`` whose pairs fit in ``budget``."""
        n_links = self._leaf_link_counts(leaf[idx[pos:pos + 65536]])
        cum = np.cumsum(n_links)
        k = int(np.searchsorted(cum, budget, side="right"))
        return max(k, 1)

    def _leaf_link_counts(self, leaves):
        nd = self.h.nodes
        cnt = np.zeros(len(leaves), np.int64)
        cur = leaves.copy(); pos = np.arange(len(leaves))
        while len(cur):
            cnt[pos] += self.start[cur + 1] - self.start[cur]
            par = nd.parent[cur]; keep = par >= 0
            cur, pos = par[keep], pos[keep]
        return cnt

    def _shade_chunk(self, x, n, leaves, method, settings, rng):
        sol = self.sol
        nd = self.h.nodes
        links = sol.links
        ul, inv = np.unique(leaves, return_inverse=True)
        lo, ll = self.chain_links(ul)               # pairs (unique leaf, link), sorted by leaf
        per_leaf = np.bincount(lo, minlength=len(ul))
        leaf_start = np.concatenate([[0], np.cumsum(per_leaf)])
        # (point, link) pairs.
        cnt = per_leaf[inv]
        pp = np.repeat(np.arange(len(x)), cnt)
        li = ll[_ranges(leaf_start[inv], leaf_start[inv] + cnt)]
        M = len(li)
        H = np.zeros((len(x), 3))
        if M == 0:
            return H, 0, 0
        src = links.src[li]
        Bs = sol.B[src]
        Vst = links.V[li]
        flags = links.flags[li]
        FF = self.point_form_factors(x[pp], n[pp], src, li)
        V = Vst.copy()
        nrays = 0
        if method in ("C", "D"):
            sel = np.arange(M) if method == "C" else np.nonzero(flags & PRIMARY)[0]
            R = settings.rays
            # Fully visible links need no ray in C either? C recomputes every visibility (paper).
            if len(sel):
                rep = np.repeat(sel, R)
                blocked = self.shadow_rays(x[pp[rep]], n[pp[rep]], src[rep], rng)
                V[sel] = 1.0 - blocked.reshape(-1, R).mean(axis=1)
                nrays = len(rep)
            contrib = Bs * (FF * V)[:, None]
        elif method == "B":
            contrib = Bs * (FF * V)[:, None]
        else:  # E, F
            sampled = np.ones(M, bool) if method == "E" else (flags & FULLY_VISIBLE) == 0
            if method == "F":
                V = np.where(sampled, Vst, 1.0)
            lum = Bs.mean(axis=1)
            # Importance from the stored link values (paper eq. 5); the denominator is the
            # stored irradiance of the node chain (sum of C_i over the sampled links).
            Ci = np.where(sampled, lum * links.F[li] * Vst, 0.0)
            # Per point: prefix sums over its pairs (pairs are contiguous per point).
            pstart = np.concatenate([[0], np.cumsum(cnt)])
            nsamp = np.bincount(pp, weights=sampled.astype(float), minlength=len(x))
            D = np.bincount(pp, weights=Ci, minlength=len(x))
            u = settings.uniform_share
            has = nsamp > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                p = np.where(sampled,
                             np.where(D[pp] > 0, (1 - u) * Ci / np.where(D[pp] > 0, D[pp], 1), 0)
                             + np.where(D[pp] > 0, u, 1.0) / np.maximum(nsamp[pp], 1), 0.0)
            base = Bs * (FF * V)[:, None]
            contrib = base
            Np = settings.rays
            pts_with = np.nonzero(has)[0]
            if len(pts_with):
                cdf = np.cumsum(p)
                # Offset of each point's block in the global cumulative array.
                before = np.where(pstart[:-1] > 0, cdf[np.maximum(pstart[:-1] - 1, 0)], 0.0)
                total = cdf[np.maximum(pstart[1:] - 1, 0)] - before
                pr = np.repeat(pts_with, Np)
                r = before[pr] + rng.random(len(pr)) * total[pr]
                k = np.searchsorted(cdf, r, side="right")
                k = np.clip(k, pstart[pr], pstart[pr + 1] - 1)
                # Guard against landing on a zero-probability pair at the block edge.
                k = np.where(p[k] > 0, k, _nearest_positive(p, k, pstart[pr], pstart[pr + 1]))
                blocked = self.shadow_rays(x[pr], n[pr], src[k], rng)
                nrays = len(k)
                v = 1.0 - blocked
                pk = p[k]
                w = np.where(pk > 0, (v - V[k]) / (Np * np.where(pk > 0, pk, 1.0)), 0.0)
                corr = Bs[k] * (FF[k] * w)[:, None]
                # Add the correction to the pair it belongs to.
                contrib = base.copy()
                for c in range(3):
                    contrib[:, c] += np.bincount(k, weights=corr[:, c], minlength=M)
        for c in range(3):
            H[:, c] = np.bincount(pp, weights=contrib[:, c], minlength=len(x))
        return H, nrays, M

    # ------------------------------------------------------------------ pieces
    def point_form_factors(self, x, n, src, link_idx):
        """FF(x, src) (M,) for each (point, link source) pair, by source kind."""
        sol = self.sol
        nd = self.h.nodes
        kind = nd.kind[src]
        F = np.zeros(len(src))
        m = kind == ELEMENT
        if m.any():
            s = src[m]
            F[m] = ff.point_to_polygon(x[m], n[m], nd.verts[s], nd.nverts[s],
                                       poly_normals=nd.normal[s])
        m = kind == CLUSTER
        if m.any():
            s = src[m]
            f, _ = ff.cluster_form_factor(x[m], n[m], np.zeros(m.sum()), np.zeros(m.sum(), bool),
                                          nd.centroid[s], nd.normal[s], nd.area[s],
                                          np.ones(m.sum(), bool),
                                          src_radius=0.5 * np.linalg.norm(nd.hi[s] - nd.lo[s], axis=1),
                                          recv_radius=np.zeros(m.sum()))
            F[m] = f
        m = kind == LAMP
        if m.any():
            F[m] = lamp_mod.irradiance_factor(sol.scene.lamps, sol.lamp_index[src[m]], x[m], n[m],
                                              sol.scene.size)
        m = kind == SKY
        if m.any():
            F[m] = ff.directions_to_polygon_at_infinity(n[m], sol.sky_corners[sol.sky_index[src[m]]])
        return F

    def shadow_rays(self, x, n, src, rng):
        """One shadow ray per row from x (offset along n) to a random point of ``src``: blocked (M,)."""
        sol = self.sol
        h = self.h
        nd = h.nodes
        c = self.caster
        eps = c.epsilon
        o = x + n * eps
        M = len(src)
        blocked = np.zeros(M, bool)
        kind = nd.kind[src]
        u1 = rng.random(M); u2 = rng.random(M)
        m = kind == ELEMENT
        if m.any():
            s = src[m]
            tgt = points_on_polygons(nd.verts[s], nd.nverts[s], u1[m], u2[m]) + nd.normal[s] * eps
            blocked[m] = c.segment_blocked(o[m], tgt)
        m = kind == CLUSTER
        if m.any():
            s = src[m]
            side_pos = pick_by_area(rng, self.cum_side_area, nd.side_start[s], nd.side_end[s], 1)[:, 0]
            side = h.side_order[side_pos]
            sd = h.sides
            tgt = points_on_polygons(sd.verts[side], sd.nverts[side], u1[m], u2[m]) + sd.normal[side] * eps
            blocked[m] = c.segment_blocked(o[m], tgt)
        m = kind == LAMP
        if m.any():
            li = sol.lamp_index[src[m]]
            _, d, tfar = lamp_mod.shadow_targets(sol.scene.lamps, li, o[m], u1[m], u2[m], h.size)
            tfar = np.where(np.isfinite(tfar), tfar - 2 * eps, 8 * h.size)
            blocked[m] = c.ray_blocked(o[m], d, tfar)
        m = kind == SKY
        if m.any():
            d = sample_cell_directions(sol.sky_corners[sol.sky_index[src[m]]], u1[m], u2[m])
            blocked[m] = c.ray_blocked(o[m], d, np.full(int(m.sum()), 8 * h.size))
        return blocked

    def _smooth_irradiance(self, x, side, leaf):
        """Method A, smooth variant: irradiance interpolated bilinearly between the leaf values
        sampled at the leaf's own centre and its neighbours' (inverse-distance weights over the
        leaves of the same side within one leaf size)."""
        sol = self.sol
        nd = self.h.nodes
        H = sol.H_down
        # Weighted mean of the leaf and the leaves touching it on the same side: approximate the
        # neighbours by the leaves containing x +- half a leaf size along the side's two axes.
        sides = self.h.sides
        v = nd.verts[leaf]
        e1 = v[:, 1] - v[:, 0]
        e2 = v[:, -1] - v[:, 0]
        acc = np.zeros((len(x), 3)); wsum = np.zeros(len(x))
        cen = nd.centroid[leaf]
        for a, b in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
            q = x + 0.5 * a * e1 + 0.5 * b * e2
            s, t = inverse_parametric(sides.verts[side], sides.nverts[side], q)
            inside = (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
            lf = self.h.locate(side, s, t)
            d = np.linalg.norm(nd.centroid[lf] - x, axis=1)
            w = np.where(inside, 1.0 / (d + 1e-3 * np.sqrt(nd.area[leaf]) + 1e-300), 0.0)
            acc += w[:, None] * H[lf]
            wsum += w
        del cen
        return acc / np.maximum(wsum, 1e-300)[:, None]


def _nearest_positive(p, k, lo, hi):
    """For draws that hit a zero-probability pair, step back to the previous positive pair."""
    out = k.copy()
    bad = p[out] <= 0
    for _ in range(64):
        if not bad.any():
            break
        out[bad] = np.maximum(out[bad] - 1, lo[bad])
        bad = p[out] <= 0
    return out


def inverse_parametric(verts, nverts, p):
    """Parametric (s, t) of points p (N, 3) on their polygons (N, 4, 3).

    Triangles: barycentric weights of vertices 1 and 2 (least squares in the plane). Quads: the
    inverse of the bilinear map, by Newton's method from the parallelogram guess (3 steps: planar
    convex quads converge to round-off). Clipped to [0, 1].
    """
    v0 = verts[:, 0]
    e1 = verts[:, 1] - v0
    e2 = verts[:, 2] - v0
    e3 = verts[:, 3] - v0
    r = p - v0
    # Triangle / parallelogram guess: solve r = s e1 + t e2 (tri) or r = s e1 + t e3 (quad).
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
        q = np.nonzero(quad)[0]
        V = verts[q]
        ss, tt = s[q].copy(), t[q].copy()
        for _ in range(4):
            P = ((1 - ss) * (1 - tt))[:, None] * V[:, 0] + (ss * (1 - tt))[:, None] * V[:, 1] \
                + (ss * tt)[:, None] * V[:, 2] + ((1 - ss) * tt)[:, None] * V[:, 3]
            ds = (1 - tt)[:, None] * (V[:, 1] - V[:, 0]) + tt[:, None] * (V[:, 2] - V[:, 3])
            dt = (1 - ss)[:, None] * (V[:, 3] - V[:, 0]) + ss[:, None] * (V[:, 2] - V[:, 1])
            res = p[q] - P
            g11 = np.einsum("ij,ij->i", ds, ds); g12 = np.einsum("ij,ij->i", ds, dt)
            g22 = np.einsum("ij,ij->i", dt, dt)
            h1 = np.einsum("ij,ij->i", res, ds); h2 = np.einsum("ij,ij->i", res, dt)
            dd = g11 * g22 - g12 * g12
            dd = np.where(np.abs(dd) > 0, dd, 1e-300)
            ss = ss + (g22 * h1 - g12 * h2) / dd
            tt = tt + (g11 * h2 - g12 * h1) / dd
        s[q], t[q] = ss, tt
    return np.clip(s, 0, 1), np.clip(t, 0, 1)


def _texture_reflectance(scene, polygons, uv):
    """(rho (N, 3), has_texture (N,)) from material textures at ``uv``, or None."""
    if uv is None or not any(t is not None for t in scene.material_texture):
        return None
    mat = scene.poly_material[polygons]
    out = np.zeros((len(polygons), 3)); has = np.zeros(len(polygons), bool)
    for m, tex in enumerate(scene.material_texture):
        if tex is None:
            continue
        sel = np.nonzero(mat == m)[0]
        if not len(sel):
            continue
        Ht, Wt = tex.shape[:2]
        u = np.mod(uv[sel, 0], 1.0); v = np.mod(uv[sel, 1], 1.0)
        x = np.clip((u * Wt).astype(np.int64), 0, Wt - 1)
        y = np.clip(((1 - v) * Ht).astype(np.int64), 0, Ht - 1)
        out[sel] = np.clip(tex[y, x, :3], 0, 1)
        has[sel] = True
    return out, has


def shade_points(solution, points, normals, polygons, settings: LocalPassSettings | None = None, *,
                 uv=None, progress=None, cancel=None) -> ShadeResult:
    """Radiosity and irradiance at surface points (see the module docstring).

    points (N, 3) on the surfaces, normals (N, 3) of the side being shaded, polygons (N,) index
    into ``solution.scene``; uv (N, 2) texture coordinates for textured materials.
    """
    lp = getattr(solution, "_local_pass", None)
    if lp is None:
        lp = LocalPass(solution)
        solution._local_pass = lp
    return lp.shade(points, normals, polygons, settings or LocalPassSettings(), uv=uv,
                    progress=progress, cancel=cancel)
