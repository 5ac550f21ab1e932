"""Shadow rays from surface points to link sources: V(x, src) by rays.

A shadow ray goes from x to a random point of the source drawn by *power*: a leaf of the source
with probability area times radiosity over the source's (:meth:`ShadowRays.leaves_by_power`),
then uniform in it, so that the share of rays that pass is the share of the source's light that
reaches x. A source that crosses x's horizon is sampled uniformly in the *part above it* (the
source clipped by x's tangent plane): the form factor already excludes the part below, and rays
aimed there would hit x's own surface and bias the visibility low. Clusters take one of their
polygons by power and a leaf of it the same way; lamps a point of the lamp's disc; sky cells a
direction in the cell above the horizon, each ray weighted by its share of the cell's
cosine-weighted solid angle (the cells are large). Ray origins step off the surface along the
normal and into the point's own leaf (a point on the edge it shares with a perpendicular wall
would otherwise shoot along that wall's plane).
"""
from __future__ import annotations

import numpy as np

from .. import form_factors as ff
from .. import lamps as lamp_mod
from ..hierarchy import CLUSTER, ELEMENT, LAMP, SKY


def clip_polygons(Q, d):
    """Clip convex polygons (m, K, 3) to ``d >= 0`` (d (m, K) per vertex); Sutherland-Hodgman.

    Returns the clipped polygons (m, K + 1, 3), compacted to the front and padded by repeating the
    last vertex (zero-length edges, zero-area fan triangles), and their vertex counts (m,).
    """
    m, K, _ = Q.shape
    ins = d >= 0
    Qn = np.roll(Q, -1, axis=1)
    dn = np.roll(d, -1, axis=1)
    cross = ins != np.roll(ins, -1, axis=1)
    t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
    cand = np.empty((m, 2 * K, 3))
    cand[:, 0::2] = Q
    cand[:, 1::2] = Q + t[..., None] * (Qn - Q)
    valid = np.empty((m, 2 * K), bool)
    valid[:, 0::2] = ins
    valid[:, 1::2] = cross
    # Compact the valid candidates to the front in order (a scatter by running count, which is
    # cheaper than a stable sort of each row), then pad by repeating the last one.
    cnt = valid.sum(axis=1)
    r, col = np.nonzero(valid)
    src = np.zeros((m, 2 * K), np.int64)
    src[r, (np.cumsum(valid, axis=1) - 1)[r, col]] = col
    take = np.minimum(np.arange(K + 1)[None], np.maximum(cnt - 1, 0)[:, None])
    idx = np.take_along_axis(src, take, axis=1)
    return np.take_along_axis(cand, idx[..., None], axis=1), cnt


def sample_convex(Q, u1, u2):
    """Uniform points on convex polygons (m, K, 3) (padded by repeated vertices) for uniform
    (u1, u2) in [0, 1)^2: a fan triangle chosen by area with u1 (rescaled), then uniform inside
    it. Stratification of (u1, u2) carries over. Returns points (m, 3) and polygon areas (m,)."""
    a = Q[:, 1:-1] - Q[:, :1]
    b = Q[:, 2:] - Q[:, :1]
    area = 0.5 * np.linalg.norm(np.cross(a, b), axis=2)            # (m, K-2)
    cum = np.cumsum(area, axis=1)
    tot = cum[:, -1]
    x = u1 * tot
    i = np.minimum((cum <= x[:, None]).sum(axis=1), area.shape[1] - 1)
    prev = np.where(i > 0, np.take_along_axis(cum, np.maximum(i - 1, 0)[:, None], 1)[:, 0], 0.0)
    ai = np.take_along_axis(area, i[:, None], 1)[:, 0]
    w = np.clip(np.where(ai > 0, (x - prev) / np.where(ai > 0, ai, 1.0), 0.5), 0.0, 1.0)
    s = np.sqrt(w)
    p0 = Q[:, 0]
    p1 = np.take_along_axis(Q, (i + 1)[:, None, None].repeat(3, 2), 1)[:, 0]
    p2 = np.take_along_axis(Q, (i + 2)[:, None, None].repeat(3, 2), 1)[:, 0]
    y = (1 - s)[:, None] * p0 + (s * (1 - u2))[:, None] * p1 + (s * u2)[:, None] * p2
    return y, tot


def fan_share(tri_area):
    """(N,) share of fan triangle (0, 1, 2) in the area of padded polygons whose two fan
    triangles have areas ``tri_area`` (N, 2); 1 for triangles and degenerate polygons."""
    tot = tri_area.sum(axis=1)
    return np.where(tot > 0, tri_area[:, 0] / np.where(tot > 0, tot, 1.0), 1.0)


def fan_points(VT, fan0, idx, u1, u2, triangles=False):
    """Uniform points (M, 3) on padded convex polygons ``idx`` (M,) of a component-major vertex
    table VT (3, 4, N) for uniform (u1, u2): u1 picks fan triangle (0, 1, 2) or (0, 2, 3) by its
    share ``fan0`` of the area and, rescaled, the point inside it with u2 (as
    :func:`sample_convex`, with the shares precomputed). ``triangles``: every polygon is a
    padded triangle (share 1), so u1 stays in fan triangle (0, 1, 2) and vertex 3 is not read."""
    out = np.empty((len(idx), 3))
    if triangles:
        sq = np.sqrt(u1)
        c1 = sq * (1.0 - u2)
        c2 = sq * u2
        a0 = 1.0 - sq
        for k in range(3):
            Vk = VT[k]
            out[:, k] = a0 * Vk[0, idx] + c1 * Vk[1, idx] + c2 * Vk[2, idx]
        return out
    f = fan0[idx]
    second = u1 >= f
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(second, (u1 - f) / (1.0 - f), u1 / f)
    w = np.clip(np.where(np.isfinite(w), w, 0.5), 0.0, 1.0)
    sq = np.sqrt(w)
    c1 = sq * (1.0 - u2)
    c2 = sq * u2
    a0 = 1.0 - sq
    # Fan triangle (0, 1, 2) or (0, 2, 3): three vertex gathers, from the flattened table.
    n = VT.shape[2]
    flat = VT.reshape(3, -1)
    j1 = idx + n * (1 + second)
    j2 = j1 + n
    for k in range(3):
        Fk = flat[k]
        out[:, k] = a0 * Fk[idx] + c1 * Fk[j1] + c2 * Fk[j2]
    return out


class ShadowRays:
    """Shadow rays of the local pass (a mixin of :class:`core.local_pass.LocalPass`)."""

    def leaves_by_power(self, nodes, u):
        """A leaf element under each element node (M,), chosen by uniform u (M,) with
        probability ``A_leaf B_leaf / (A_node B_node)`` (:attr:`power`: area times the mean
        channel of the solution's radiosity, pulled up by area), descending one level at a
        time; returns the leaves (M,) and u rescaled to each leaf's own share (uniform again).

        A ray aimed at a point so drawn and then uniform in its leaf passes with probability
        the share of the source's *light* that reaches the receiving point: the transfer of a
        source lit unevenly (a floor between desks, lit where the desks do not hide it) is
        ``F B V`` with V that share, the visibility the global pass stores
        (:meth:`core.refinement.Refiner._ray_visibility_chunk`)."""
        nd = self.h.nodes
        node = np.array(nodes, np.int64)
        u = np.array(u, np.float64)
        live = np.nonzero(nd.child_start[node] >= 0)[0]
        while len(live):
            first = nd.child_start[node[live]]
            p = self.power[first[:, None] + np.arange(4)]             # (L, 4) quadtree children
            cum = np.cumsum(p, axis=1)
            x = u[live] * cum[:, 3]
            j = np.minimum((cum <= x[:, None]).sum(axis=1), 3)
            r = np.arange(len(live))
            prev = np.where(j > 0, cum[r, np.maximum(j - 1, 0)], 0.0)
            pj = p[r, j]
            u[live] = np.clip(np.where(pj > 0, (x - prev) / np.where(pj > 0, pj, 1.0), 0.5),
                              0.0, 1.0)
            node[live] = first + j
            live = live[nd.child_start[node[live]] >= 0]
        return node, u

    def shadow_rays(self, x, n, src, u1, u2, inward=None, rows=None):
        """Shadow rays from points x (G, 3) (offset along n, and along ``inward`` if given: unit
        tangents into the point's own element) towards sources ``src`` (G,): one ray per sample
        (u1, u2) (M,), ray j from the pair ``rows[j]`` (default: one ray per pair, M = G). The
        pair's part (source clipped to x's horizon, its fan triangles) is worked out once for
        all its rays.

        Returns (blocked (M,), valid (M,), weight (M,)); ``valid`` is False where no part of the
        source lies above x's horizon (no ray is cast; the caller keeps the stored visibility).
        ``weight`` is the ray's share of the source's cosine-weighted solid angle relative to its
        mean (1 for surfaces, lamps and clusters, whose rays count equally as in the paper; for the
        large sky cells the density of the chord-polygon samples varies across the cell): the mean
        of ``weight * unblocked`` is an unbiased estimate of the cell's visibility.
        """
        sol = self.sol
        h = self.h
        nd = h.nodes
        c = self.caster
        eps = c.epsilon
        M = len(u1)
        rows = np.arange(M) if rows is None else np.asarray(rows)
        og = x + n * eps if inward is None else x + (n + inward) * eps          # (G, 3)
        blocked = np.zeros(M, bool)
        valid = np.ones(M, bool)
        weight = np.ones(M)
        kind_g = self.kind[src]
        is_el = kind_g == ELEMENT
        only_elements = bool(is_el.all())            # the common case: no gathers per kind
        kind = None if only_elements else kind_g[rows]
        eg = np.arange(len(src)) if only_elements else np.nonzero(is_el)[0]
        m = np.arange(M) if only_elements else np.nonzero(kind == ELEMENT)[0]
        if len(m):
            s = src[eg]
            ng = n if only_elements else n[eg]
            xg = x if only_elements else x[eg]
            # The element above x's horizon: the element itself (its two fan triangles, areas
            # precomputed) or, where it crosses the horizon, the clipped polygon (<= 5 vertices,
            # fan triangles (0, j+1, j+2), zero-area ones where fewer). Bounding sphere first.
            hc = np.einsum("gi,gi->g", nd.centroid[s] - xg, ng) - 2 * eps
            unc = np.nonzero(hc <= self.size[s])[0]
            okg = self._has_area[s]
            clipped = np.zeros(len(eg), bool)
            Pc = None
            if len(unc):
                Qu = nd.verts[s[unc]]
                d = np.einsum("gki,gi->gk", Qu, ng[unc]) \
                    - (np.einsum("gi,gi->g", xg[unc], ng[unc]) + 2 * eps)[:, None]
                # Clipped only where a vertex lies clearly below x's horizon. An element that
                # merely touches it (a wall's element on the floor it stands on: vertices at
                # d = -2 eps) is sampled whole; the rays towards its band of width 4 eps
                # along the horizon, a share ~eps / size of its area, may graze the floor. On
                # cornell_sphere 90 % of the clipped pairs were such touching ones.
                cl = (d < -2 * eps).any(axis=1)
                unc, d, Qu = unc[cl], d[cl], Qu[cl]
            if len(unc):
                Pc, cc = clip_polygons(Qu, d)                                   # (u, 5, 3)
                area = 0.5 * np.linalg.norm(
                    np.cross(Pc[:, 1:4] - Pc[:, :1], Pc[:, 2:5] - Pc[:, :1]), axis=2)
                okg[unc] = (cc >= 3) & (area.sum(axis=1) > 0)
                clipped[unc] = True
            if only_elements:
                gr = rows
            else:
                at = np.full(len(kind_g), -1, np.int64)
                at[eg] = np.arange(len(eg))
                gr = at[rows[m]]
            rc = clipped[gr]
            # Unclipped (most): the element's own two fan triangles, shares precomputed, on
            # the vertex table lifted by eps along each element's normal (above its surface).
            # Computed for every ray (the few clipped ones are overwritten below): cheaper
            # than gathering the unclipped ones' numbers and scattering their targets.
            target, uu = self.leaves_by_power(s[gr], u1 if only_elements else u1[m])
            tgt = fan_points(self._verts_lifted_cm, self._fan0, target, uu,
                              u2 if only_elements else u2[m], bool(self._triangle[target].all()))
            # Clipped: a fan triangle (0, i+1, i+2) of the clipped polygon by area with u1
            # (rescaled), then uniform inside it; lifted by eps along the element's normal.
            j = np.nonzero(rc)[0]
            if len(j):
                pos = np.full(len(eg), -1, np.int64)
                pos[unc] = np.arange(len(unc))
                g_ = gr[j]
                cl_ = pos[g_]
                cg = np.cumsum(area, axis=1)[cl_]
                xu = u1[m[j]] * cg[:, 2]
                i = np.minimum((cg[:, 0] <= xu).astype(np.int64) + (cg[:, 1] <= xu), 2)
                ri = np.arange(len(j))
                prev = np.where(i > 0, cg[ri, np.maximum(i - 1, 0)], 0.0)
                ai = area[cl_, i]
                w = np.clip(np.where(ai > 0, (xu - prev) / np.where(ai > 0, ai, 1.0), 0.5),
                            0.0, 1.0)
                sq = np.sqrt(w)
                uu = u2[m[j]]
                a0, a1, a2 = (1 - sq), sq * (1 - uu), sq * uu
                P0 = Pc[cl_, 0]
                P1 = Pc[cl_, i + 1]
                P2 = Pc[cl_, i + 2]
                tgt[j] = a0[:, None] * P0 + a1[:, None] * P1 + a2[:, None] * P2 \
                    + eps * self._normal_cm[:, s[g_]].T
            ok = okg[gr]
            pair = rows if only_elements else eg[gr]                 # each ray's (point, source)
            b = np.zeros(len(m), bool)
            if ok.all():
                b = c.segment_blocked(og[pair], tgt)
            elif ok.any():
                b[ok] = c.segment_blocked(og[pair[ok]], tgt[ok])
            blocked[m] = b
            valid[m] = ok
        if only_elements or not (kind != ELEMENT).any():
            return blocked, valid, weight
        # other sources, per ray: gather the pair of each ray (never for the element rays)
        m = np.nonzero(kind == CLUSTER)[0]
        if len(m):
            pm = rows[m]
            s = src[pm]
            # u1 picks one of the cluster's sides by power (area times radiosity), its
            # remainder a leaf of that side by power, and what remains the point on it.
            cum = self.cum_side_power
            a, b = nd.side_start[s], nd.side_end[s]
            base = np.where(a > 0, cum[np.maximum(a - 1, 0)], 0.0)
            xpos = base + u1[m] * (cum[b - 1] - base)
            pos = np.clip(np.searchsorted(cum, xpos, side="right"), a, b - 1)
            lo_ = np.where(pos > 0, cum[np.maximum(pos - 1, 0)], 0.0)
            wid = cum[pos] - lo_
            uu = np.clip(np.where(wid > 0, (xpos - lo_) / np.where(wid > 0, wid, 1.0), 0.5), 0, 1)
            side = h.side_order[pos]
            target, uu = self.leaves_by_power(h.side_root[side], uu)
            tgt = fan_points(self._verts_lifted_cm, self._fan0, target, uu, u2[m])
            blocked[m] = c.segment_blocked(og[pm], tgt)
        m = np.nonzero(kind == LAMP)[0]
        if len(m):
            pm = rows[m]
            li = sol.lamp_index[src[pm]]
            om = og[pm]
            _, dd, tfar = lamp_mod.shadow_targets(sol.scene.lamps, li, om, u1[m], u2[m], h.size)
            tfar = np.where(np.isfinite(tfar), tfar - 2 * eps, 8 * h.size)
            blocked[m] = c.ray_blocked(om, dd, tfar)
        m = np.nonzero(kind == SKY)[0]
        if len(m):
            pm = rows[m]
            nm = n[pm]
            cor = sol.sky_corners[sol.sky_index[src[pm]]]           # (k, 4, 3) directions
            d = np.einsum("mi,mki->mk", nm, cor) - 1e-9
            Qc, cc = clip_polygons(cor, d)
            y, area = sample_convex(Qc, u1[m], u2[m])
            ok = (cc >= 3) & (area > 0)
            ly = np.maximum(np.linalg.norm(y, axis=1), 1e-300)
            dirs = y / ly[:, None]
            b = np.zeros(len(m), bool)
            if ok.any():
                b[ok] = c.ray_blocked(og[pm[ok]], dirs[ok], np.full(int(ok.sum()), 8 * h.size))
            blocked[m] = b
            valid[m] = ok
            # A cell is large: the ray's share of the cell's cosine-weighted solid angle,
            # cos_x dOmega/dA over its mean pi FF / A (uniform points on the chord polygon).
            nq = np.cross(Qc[:, 1] - Qc[:, 0], Qc[:, 2] - Qc[:, 0])
            nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-300)
            dom = np.abs(np.einsum("ij,ij->i", nq, dirs)) / (ly * ly)
            cosx = np.maximum(np.einsum("ij,ij->i", nm, dirs), 0.0)
            fcell = ff.directions_to_polygon_at_infinity(nm, cor)
            with np.errstate(divide="ignore", invalid="ignore"):
                wsky = np.where(fcell > 0, cosx * dom * area / (np.pi * fcell), 0.0)
            weight[m] = np.where(ok & np.isfinite(wsky), wsky, 0.0)
        return blocked, valid, weight
