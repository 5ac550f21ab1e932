"""Hierarchical refinement: build the links of the global pass, level by level, on whole arrays.

Starting from the root cluster's self-link (and a link from every lamp and sky cell to the root),
each round takes the whole array of candidate pairs (receiver, source) and

1. estimates the form factor F and its uncertainty dF (:mod:`core.form_factors` for surfaces and
   clusters, :mod:`core.lamps` and :mod:`core.sky` for primary sources);
2. applies the **power oracle** (Hanrahan et al. 1991 "BF refinement", in the power form used by
   RenderPark): the power a link could carry in error is ``rho_r * B_s * dF * A_r``; a link whose
   error exceeds ``refine_tolerance * total emitted power`` is split;
3. splits the larger splittable end (clusters open into their children; elements split into 4
   quadtree children, never below ``min_element_area * total area``; lamps and sky cells never);
4. for pairs that would be accepted, computes visibility (:func:`link_visibility`): shaft culling
   first (empty shaft -> *fully visible*, no rays, inherited by children), else stratified rays,
   and where every ray got through, a second, deeper shaft search;
   a link whose visibility is uncertain and could carry more than the threshold in error is
   split too (that is what refines shadow boundaries): rays that disagree (0 < V < 1) make the
   whole transfer uncertain, rays that all agree (V = 0 or 1) but prove nothing leave one ray's
   share of it (:meth:`Refiner.visibility_uncertainty`); a pair whose rays all agreed, where a
   disagreement would have split it, keeps the V of a second, independent set of rays (so that
   what is kept does not depend on the verdict that kept it); a link whose rays were all
   blocked is dropped, and kept aside for the next pass to revisit
   (:meth:`Refiner.revisit_dropped`); from the second pass on, each ray towards a surface or
   cluster weighs by the solved radiosity where it arrives (:attr:`Refiner.radiance`), so V is
   the share of the source's light that gets through, not of its form factor;
5. appends accepted links and loops with the children pairs of the split ones.

Pairs that cannot exchange light (each behind the other's plane, one-sided) get F = 0 and are
dropped. The memory budget is checked before every round: hitting it accepts every remaining
candidate as it is and records a warning.
"""
from __future__ import annotations

import threading

import numpy as np

from . import form_factors as ff
from . import quadrature
from . import lamps as lamp_mod
from .hierarchy import CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, PRIMARY, SKY
from .sampling import (keyed_rows, keyed_strata, pair_keys, pick_by_area_at, points_on_polygons,
                       points_on_polygons_grid, polygon_solid_angle_samples, row_uniforms)
from .settings import check_cancel, in_order, report, worker_threads
from .shafts import cull


#: Bytes per candidate link held while a refinement round runs (arrays plus temporaries).
BYTES_PER_LINK = 64

#: A link from a primary source to a cluster receiver is opened unless its error is below this
#: fraction of the refinement threshold.
PRIMARY_CLUSTER_SHARE = 1e-3

#: Shaft-culling search budgets (nodes overlapping a shaft at one step) for links from primary
#: sources and for the others. A budget of 4 proves none of cornell_sphere's 16k links
#: between surfaces empty (8: 50 %, 16: 65 %), and every link left unproven takes
#: rays of E and F's budget away from the partly visible ones (F32's noise in 4 x 4 blocks
#: 0.46 % of the mean with 4, 0.40 % with 8 or 16). The search is paid in the global pass:
#: the benchmark's 1k-polygon procedural room solved in 26 s with 4, 34 s with 8, 56 s with 16.
MAX_FRONTIER_PRIMARY = 16
MAX_FRONTIER_OTHER = 8
#: Budget of the second search, for links whose visibility rays all got through (with every
#: separating axis of :func:`core.shafts.hull_outside`). These are the only links left that can
#: be proven, and each one left unproven takes E and F's rays: on roomfront it raised the
#: fully visible share from 24 % to 44 % (16: 35 %, 64: 45 %) and cut F32's noise in 4 x 4
#: blocks from 0.51 % to 0.43 % of the mean, for 20 % more global-pass time (the 1k procedural
#: room: +15 %); on cornell_sphere 73 % -> 80 %, on the Cornell box (every axis) 70 % -> 72 %.
MAX_FRONTIER_UNBLOCKED = 32

#: Visibility rays per chunk (each ray holds ~0.3 kB of temporaries).
VISIBILITY_CHUNK = 1 << 20

#: Candidate pairs per chunk of a round's estimates, visibility and stored form factors: the
#: unit of work of the refiner's threads (:meth:`Refiner._chunked`). No result depends on it.
REFINE_CHUNK = 1 << 13

#: The stream of :func:`core.sampling.keyed_rows` that visibility rays draw from, keyed by
#: (pass, round) and the pair: a pair's rays do not depend on the chunks or threads that
#: measure it. Each ray's numbers: receiver jitter u, v, source jitter u, v, the source
#: strata's shuffle, the side of a receiving cluster, the side of a source cluster.
VISIBILITY_STREAM = 0x766973

#: Receiver quadrature order of element-to-element estimates during refinement.
REFINE_ORDER = 2
#: Largest receiver quadrature order for near element pairs during refinement.
REFINE_ORDER_NEAR = 5


class Refiner:
    """Holds what refinement needs between rounds: hierarchy, links, ray caster, budget."""

    def __init__(self, hierarchy, links, caster, settings, *, progress=None, cancel=None):
        self.h = hierarchy
        self.links = links
        self.caster = caster
        self.settings = settings
        self.seed = int(settings.seed)
        self.threads = worker_threads(settings.threads)
        # The pass and round the random streams are keyed by (the solver sets the pass).
        self.pass_index = 0
        self.round = 0
        self._count_lock = threading.Lock()
        self.progress = progress
        self.cancel = cancel
        nd = hierarchy.nodes
        self.total_area = float(hierarchy.sides.area.sum())
        self.min_area = settings.min_element_area * self.total_area
        self.rays = 0
        self.shaft_tests = 0
        self.warnings = []
        self.budget_hit = False
        self.link_dF = np.zeros(0)
        # Source "radiosity" for primary nodes (fixed) is stored by the solver in B; refinement
        # reads the per-node maximum channel through `bmax`.
        self.bmax = np.zeros(nd.n)
        self.rho_max = np.zeros(nd.n)
        # Per node (n,): the radiosity (mean over channels) that weighs visibility rays towards
        # surface and cluster sources by what they would see where they arrive (None: unweighted).
        self.radiance = None
        # View importance (None: refine for the whole scene). ``weight`` (n_nodes,) multiplies
        # every error estimate of a link by its receiver's importance Y = W + gathered
        # (:mod:`core.importance`); new elements take their own W and their parent's gathered.
        self.view = None
        self.dropped_r = np.zeros(0, np.int64)
        self.dropped_s = np.zeros(0, np.int64)
        self.dropped_F = np.zeros(0)
        self.dropped_dF = np.zeros(0)
        self.link_neff = np.zeros(0)
        # Per link (int64): which rays measured its V (:meth:`ray_stream_code`), so that a
        # later pass can weigh the same rays by radiosity (:meth:`reweigh_visibility`).
        self.link_stream = np.zeros(0, np.int64)
        self.weight = None
        self.gathered = None

    # ------------------------------------------------------------------ estimates
    def estimate(self, recv, src):
        """F (M,), dF (M,) and the slope of F over element receivers G (M, 3) (0 where not
        measured: cluster ends, sky cells) for candidate pairs."""
        h = self.h
        nd = h.nodes
        M = len(recv)
        F = np.zeros(M)
        dF = np.zeros(M)
        G = np.zeros((M, 3))
        kr = nd.kind[recv]
        ks = nd.kind[src]
        # Surfaces <-> surfaces.
        m = (kr == ELEMENT) & (ks == ELEMENT)
        if m.any():
            r, s = recv[m], src[m]
            F[m], dF[m], G[m] = ff.element_to_element(
                nd.verts[r], nd.nverts[r], nd.verts[s], nd.nverts[s], recv_normals=nd.normal[r],
                src_normals=nd.normal[s], order=self._refine_order(r, s), gradient=True)
        # Any cluster end (surface or cluster source).
        m = ((kr == CLUSTER) & ((ks == CLUSTER) | (ks == ELEMENT))) | ((kr == ELEMENT) & (ks == CLUSTER))
        if m.any():
            r, s = recv[m], src[m]
            rc = nd.kind[r] == CLUSTER
            sc = nd.kind[s] == CLUSTER
            # Box centres with half the box diagonals: radii that really bound each end, as the
            # upper bound requires (an element's area centroid is not its box centre).
            f, fu = ff.cluster_form_factor(
                0.5 * (nd.lo[r] + nd.hi[r]), nd.normal[r], nd.area[r], rc,
                0.5 * (nd.lo[s] + nd.hi[s]), nd.normal[s], nd.area[s], sc,
                src_radius=0.5 * np.linalg.norm(nd.hi[s] - nd.lo[s], axis=1),
                recv_radius=0.5 * np.linalg.norm(nd.hi[r] - nd.lo[r], axis=1),
                src_moments=h.normal_moments(s), recv_moments=h.normal_moments(r))
            F[m] = f
            # A cluster estimate is an approximation even when bounds agree: keep it refinable.
            dF[m] = np.maximum(np.maximum(fu - f, 0.0), f)
        # Lamps.
        m = ks == LAMP
        if m.any():
            F[m], dF[m], G[m] = self._lamp_estimate(recv[m], src[m])
        m = ks == SKY
        if m.any():
            F[m], dF[m] = self._sky_estimate(recv[m], src[m])
        return F, dF, G

    def _refine_order(self, r, s):
        """Receiver quadrature order per element pair: :data:`REFINE_ORDER` for far pairs, more
        for near ones (:func:`core.quadrature.auto_order`, capped at :data:`REFINE_ORDER_NEAR`).
        At order 2 a near pair's F and its spread dF are both wrong, and the oracle accepts it:
        two nearly parallel planes a few centimetres apart got F = 0.03 instead of 0.11."""
        nd = self.h.nodes
        o = quadrature.auto_order(nd.verts[r], nd.nverts[r], nd.verts[s], nd.nverts[s])
        return np.clip(np.where(o == quadrature.GRADED, REFINE_ORDER_NEAR, o), REFINE_ORDER,
                       REFINE_ORDER_NEAR)

    def source_slopes(self, recv, src):
        """Per accepted element pair (M, 3): how the transfer changes across the source, to
        first order. By reciprocity the share of a part of the source with centroid c and area
        a in what the receiver takes from it is ``(a / A_r) F(c -> r)``, and the slope of the
        point value ``F(y -> r)`` over the source comes from the reverse pair (its spread's
        slope, :func:`core.form_factors.element_to_element`), scaled by ``A_s / A_r``: the
        receiver takes ``F B_s + slope . M1_s`` with M1_s the source's first moment of
        radiosity about its centroid (:class:`core.transport.Transport`). 0 for other pairs."""
        nd = self.h.nodes
        out = np.zeros((len(recv), 3))
        m = np.nonzero((nd.kind[recv] == ELEMENT) & (nd.kind[src] == ELEMENT))[0]
        if not len(m):
            return out
        r, s = recv[m], src[m]
        # the reverse pair at the refinement's orders (its slope only; the forward F is kept)
        _, _, g = ff.element_to_element(nd.verts[s], nd.nverts[s], nd.verts[r], nd.nverts[r],
                                        recv_normals=nd.normal[s], src_normals=nd.normal[r],
                                        order=self._refine_order(s, r), gradient=True)
        out[m] = g * (nd.area[s] / np.maximum(nd.area[r], 1e-300))[:, None]
        return out

    def accurate_form_factors(self, recv, src, F, G):
        """The stored form factor of accepted element pairs (in place in F (M,)): at the
        refinement's orders a pair that touches along an edge is off by up to 1 % (order 5;
        the oracle needs only its spread), so touching pairs take the graded rule
        (:func:`core.quadrature.graded_receiver_quadrature`) and the others
        :func:`core.quadrature.auto_order`'s, once, when they become links; their slopes G
        (M, 3) with them."""
        nd = self.h.nodes
        m = np.nonzero((nd.kind[recv] == ELEMENT) & (nd.kind[src] == ELEMENT))[0]
        if not len(m):
            return
        r, s = recv[m], src[m]
        o = quadrature.auto_order(nd.verts[r], nd.nverts[r], nd.verts[s], nd.nverts[s])
        redo = np.nonzero((o == quadrature.GRADED) | (o > REFINE_ORDER_NEAR))[0]
        if len(redo):
            r, s = r[redo], s[redo]
            F[m[redo]], _, G[m[redo]] = ff.element_to_element(
                nd.verts[r], nd.nverts[r], nd.verts[s], nd.nverts[s], recv_normals=nd.normal[r],
                src_normals=nd.normal[s], order=o[redo], gradient=True)

    def _quadrature(self, nodes, k=3):
        """k*k receiver points per element (N, k*k, 3) at cell centres of the parameter square."""
        nd = self.h.nodes
        g = (np.arange(k) + 0.5) / k
        s, t = np.meshgrid(g, g, indexing="ij")
        M = len(nodes)
        s = np.broadcast_to(s.ravel(), (M, k * k)); t = np.broadcast_to(t.ravel(), (M, k * k))
        p = points_on_polygons_grid(nd.verts[nodes], nd.nverts[nodes], s, t)
        return p, np.repeat(nodes, k * k)

    def _lamp_estimate(self, recv, src):
        h = self.h
        nd = h.nodes
        lamps = h.scene.lamps
        li = self.lamp_index[src]
        F = np.zeros(len(recv)); dF = np.zeros(len(recv)); G = np.zeros((len(recv), 3))
        el = nd.kind[recv] == ELEMENT
        if el.any():
            r = recv[el]
            pts, rep = self._quadrature(r)
            K = pts.shape[1]
            f = lamp_mod.irradiance_factor(lamps, np.repeat(li[el], K), pts.reshape(-1, 3),
                                           nd.normal[rep], h.size).reshape(-1, K)
            F[el] = f.mean(axis=1)
            # (the k x k cell centres weigh alike: the area each stands for, up to the map's
            # twist)
            G[el] = ff._linear_fit(pts, np.ones(f.shape), f, F[el], nd.normal[r], nd.verts[r],
                                   upper=np.inf)
            dF[el] = np.abs(f - F[el][:, None]).max(axis=1)
            # Points between quadrature nodes may be brighter (a lamp close to a surface):
            # the spread between the centre and the corners bounds that too.
            cen = lamp_mod.irradiance_factor(lamps, li[el], nd.centroid[r], nd.normal[r], h.size)
            dF[el] = np.maximum(dF[el], np.abs(cen - F[el]))
        cl = ~el
        if cl.any():
            r = recv[cl]
            l = li[cl]
            sun = lamps.kind[l] == 2
            c = nd.centroid[r]
            rad = 0.5 * np.linalg.norm(nd.hi[r] - nd.lo[r], axis=1)
            d = np.linalg.norm(lamps.position[l] - c, axis=1)
            near = np.maximum(d - rad, 1e-3 * h.size)
            F[cl] = np.where(sun, 0.25, 0.25 / np.maximum(d, 1e-300) ** 2)
            dF[cl] = np.where(sun, 1.0, 1.0 / near ** 2)
        return F, dF, G

    def _sky_estimate(self, recv, src):
        h = self.h
        nd = h.nodes
        ci = self.sky_index[src]
        F = np.zeros(len(recv)); dF = np.zeros(len(recv))
        el = nd.kind[recv] == ELEMENT
        if el.any():
            F[el] = ff.directions_to_polygon_at_infinity(nd.normal[recv[el]], self.sky_corners[ci[el]])
        cl = ~el
        if cl.any():
            om = self.sky_solid[ci[cl]]
            F[cl] = om / (4 * np.pi)
            dF[cl] = om / np.pi
        return F, dF

    # ------------------------------------------------------------------ visibility
    def link_visibility(self, recv, src, inherited_fv):
        """Visibility V (M,) in [0, 1], the fully-visible flag (M,), the effective number of
        rays behind V (M,; inf where shaft culling proved it), the rays' form factor and its
        standard error (M,; nan where no rays) and the geometric visibility Vg (M,) for
        accepted pairs (:meth:`_ray_visibility`)."""
        h = self.h
        nd = h.nodes
        M = len(recv)
        V = np.ones(M)
        Vg = np.ones(M)
        n_eff = np.full(M, np.inf)
        F_rays = np.full(M, np.nan)
        F_se = np.full(M, np.nan)
        fv = inherited_fv.copy()
        todo = np.nonzero(~fv)[0]
        if not len(todo):
            return V, fv, n_eff, F_rays, F_se, Vg
        # Shaft culling for links whose ends are surfaces or primary sources.
        kr, ks = nd.kind[recv], nd.kind[src]
        shaftable = (kr == ELEMENT) & ((ks == ELEMENT) | (ks == LAMP) | (ks == SKY))
        t = todo[shaftable[todo]]
        if len(t):
            # Proving a shaft empty pays off where the local pass would spend rays; the search
            # budget per link is MAX_FRONTIER_PRIMARY or MAX_FRONTIER_OTHER nodes.
            limit = np.where(self.is_primary[src[t]], MAX_FRONTIER_PRIMARY, MAX_FRONTIER_OTHER)
            empty = self._shaft_empty(recv[t], src[t], limit)
            fv[t[empty]] = True
            todo = np.setdiff1d(todo, t[empty], assume_unique=True)
        if len(todo):
            V[todo], n_eff[todo], F_rays[todo], F_se[todo], Vg[todo] = self._ray_visibility(
                recv[todo], src[todo])
            # A second, deeper search where every ray got through, with the exact hull test:
            # the only links that can still be proven, and the ones whose rays in E and F
            # would be spent for nothing. A link with a blocked ray is partly hidden, and is
            # not searched again.
            again = todo[(V[todo] >= 1.0) & shaftable[todo]]
            if len(again):
                empty = self._shaft_empty(recv[again], src[again],
                                          np.full(len(again), MAX_FRONTIER_UNBLOCKED),
                                          all_axes=True)
                fv[again[empty]] = True
                n_eff[again[empty]] = np.inf
        return V, fv, n_eff, F_rays, F_se, Vg

    def _shaft_empty(self, rr, ss, limit, all_axes=False):
        """Shaft culling (:func:`core.shafts.cull`) of links from receiver elements ``rr`` to
        sources ``ss`` (elements, lamps or sky cells), with a search budget ``limit`` (M,)."""
        h = self.h
        nd = h.nodes
        b_lo, b_hi = self._source_boxes(rr, ss)
        ex_b = np.where(nd.kind[ss] == ELEMENT, nd.side[ss], -1)
        # The ends' planes bound the shaft too (see shafts.cull): the receiver's always,
        # the source's when it is a surface element (lamps and sky have none).
        se = (nd.kind[ss] == ELEMENT)[:, None]
        b_plane = (np.where(se, nd.normal[ss], 0.0), np.where(se, nd.verts[ss, 0], 0.0))
        empty = cull(h, nd.lo[rr], nd.hi[rr], b_lo, b_hi, nd.side[rr], ex_b,
                     max_frontier=limit, a_plane=(nd.normal[rr], nd.verts[rr, 0]),
                     b_plane=b_plane, a_poly=(nd.verts[rr], np.ones(len(rr), bool)),
                     b_poly=(nd.verts[ss], se[:, 0]), all_axes=all_axes)
        with self._count_lock:
            self.shaft_tests += len(rr)
        return empty

    def _source_boxes(self, recv, src):
        """Boxes of the far end of each link: elements' bounds, a lamp's point (+ radius), or the
        receiver's box swept to beyond the scene along the sun's or a sky cell's directions."""
        h = self.h
        nd = h.nodes
        lo = nd.lo[src].copy(); hi = nd.hi[src].copy()
        ks = nd.kind[src]
        far = 4.0 * h.size
        m = ks == LAMP
        if m.any():
            lamps = h.scene.lamps
            li = self.lamp_index[src[m]]
            sun = lamps.kind[li] == 2
            p = lamps.position[li]
            rad = lamps.radius[li][:, None]
            # Sun: the receiver's box moved far towards the sun, widened by the sun's cone.
            toward = -lamps.direction[li]
            spread = far * np.tan(0.5 * lamps.angle[li])[:, None]
            s_lo = nd.lo[recv[m]] + toward * far - spread
            s_hi = nd.hi[recv[m]] + toward * far + spread
            lo[m] = np.where(sun[:, None], s_lo, p - rad)
            hi[m] = np.where(sun[:, None], s_hi, p + rad)
        m = ks == SKY
        if m.any():
            c = self.sky_corners[self.sky_index[src[m]]] * far           # (k, 4, 3)
            rl, rh = nd.lo[recv[m]], nd.hi[recv[m]]
            lo[m] = rl + c.min(axis=1)
            hi[m] = rh + c.max(axis=1)
        return lo, hi

    def _source_polygons(self, nodes, rows, first, R):
        """The polygon each of R visibility rays aims at, for source nodes (M,): the element
        itself, or a side of a cluster chosen by area with numbers ``first`` to ``first + R``
        of the pairs' keyed rows ``rows`` (M,) (:func:`core.sampling.row_uniforms`). Returns
        verts (M, R, 4, 3), nverts (M, R), normals (M, R, 3), the inverse of each polygon's
        probability (M, R), the scene polygon it belongs to (M, R) and its side (M, R)."""
        h = self.h
        nd = h.nodes
        M = len(nodes)
        verts = np.repeat(nd.verts[nodes][:, None], R, axis=1)
        nverts = np.repeat(nd.nverts[nodes][:, None], R, axis=1)
        normals = np.repeat(nd.normal[nodes][:, None], R, axis=1)
        inv_p = np.ones((M, R))
        sd = h.sides
        sides = np.repeat(nd.side[nodes][:, None], R, axis=1)
        poly = sd.polygon[np.maximum(sides, 0)]
        cl = nd.kind[nodes] == CLUSTER
        if cl.any():
            c = nodes[cl]
            sides_idx = pick_by_area_at(row_uniforms(rows[cl], first, R), self.cum_side_area,
                                        nd.side_start[c], nd.side_end[c])
            side = h.side_order[sides_idx]
            sides[cl] = side
            poly[cl] = sd.polygon[side]
            verts[cl] = sd.verts[side]
            nverts[cl] = sd.nverts[side]
            normals[cl] = sd.normal[side]
            inv_p[cl] = nd.area[c][:, None] / np.maximum(sd.area[side], 1e-300)
        return verts, nverts, normals, inv_p, poly, sides

    def _end_points(self, nodes, u, v, rows, first):
        """Sample points (M, R, 3), their normals (M, R, 3) and the sides they lie on (M, R;
        -1 on elements) on link ends for stratified (u, v) (M, R).

        Elements: points on the element. Clusters: points on the cluster's sides, chosen by area
        with numbers ``first`` to ``first + R`` of the pairs' keyed rows ``rows`` (M,). Lamps
        and sky cells are handled by the caller.
        """
        h = self.h
        nd = h.nodes
        M, R = u.shape
        pts = np.zeros((M, R, 3)); nrm = np.zeros((M, R, 3))
        sides = np.full((M, R), -1, np.int64)
        el = nd.kind[nodes] == ELEMENT
        if el.any():
            e = nodes[el]
            pts[el] = points_on_polygons_grid(nd.verts[e], nd.nverts[e], u[el], v[el])
            nrm[el] = np.repeat(nd.normal[nodes[el]][:, None], R, axis=1)
        cl = nd.kind[nodes] == CLUSTER
        if cl.any():
            c = nodes[cl]
            sides_idx = pick_by_area_at(row_uniforms(rows[cl], first, R), self.cum_side_area,
                                        nd.side_start[c], nd.side_end[c])
            side = h.side_order[sides_idx].ravel()
            sd = h.sides
            p = points_on_polygons(sd.verts[side], sd.nverts[side], u[cl].ravel(), v[cl].ravel())
            pts[cl] = p.reshape(-1, R, 3)
            nrm[cl] = sd.normal[side].reshape(-1, R, 3)
            sides[cl] = side.reshape(-1, R)
        return pts, nrm, sides

    def ray_stream_code(self, draw=0):
        """The (pass, round, draw) that keys the visibility rays measured now, as one int64."""
        return (int(self.pass_index) << 32) | (int(self.round) << 8) | int(draw)

    def _stream_of(self, code):
        p, r, d = int(code) >> 32, (int(code) >> 8) & 0xFFFFFF, int(code) & 0xFF
        stream = (VISIBILITY_STREAM, p, r)
        return stream if d == 0 else stream + (d,)

    def _stream_groups(self, codes):
        """(positions, stream) for each distinct code of ``codes`` (M,) (:attr:`link_stream`):
        the links whose rays one stream drew, to measure again together."""
        order = np.argsort(codes, kind="stable")
        bounds = np.flatnonzero(np.diff(codes[order])) + 1
        for group in np.split(order, bounds):
            if len(group):
                yield group, self._stream_of(codes[group[0]])

    def _ray_visibility(self, recv, src, k=None, draw=0, stream=None):
        """Visibility by stratified rays, in chunks of :data:`VISIBILITY_CHUNK` rays (bounded
        memory, a cancel check per chunk); ``k`` x ``k`` rays per pair (default the settings').
        ``draw`` numbers independent sets of rays for the same pair and round. Returns V, its
        effective number of rays, the rays' form factor and its standard error, and Vg, the
        share of the unoccluded form factor that gets through (V weighs by the source's
        radiosity where the rays arrive, :attr:`radiance`; without it the two are equal), all
        (M,)."""
        k = self.settings.visibility_grid if k is None else k
        if stream is None:
            stream = self._stream_of(self.ray_stream_code(draw))
        per = max(VISIBILITY_CHUNK // (k * k), 1)
        if len(recv) <= per:
            return self._ray_visibility_chunk(recv, src, k, stream)
        out = np.empty((5, len(recv)))
        for s in range(0, len(recv), per):
            check_cancel(self.cancel)
            out[:, s:s + per] = self._ray_visibility_chunk(recv[s:s + per], src[s:s + per], k,
                                                           stream)
        return out[0], out[1], out[2], out[3], out[4]

    def _visibility_rays(self, recv, src, k, stream):
        """The visibility rays of pairs (M,) from ``stream``, ray by ray (each (M, R)): the
        side each starts from on a receiving cluster (-1 elsewhere), its weight as a sample
        of the unoccluded transfer (0 where it carries no light), the source's radiosity
        where it arrives (:attr:`radiance`; 1 without one), whether it was blocked, and
        which pairs have a surface or cluster source (M,). :meth:`_ray_visibility_chunk`
        reduces them to V; :meth:`reception_samples` to where the light lands."""
        h = self.h
        nd = h.nodes
        M = len(recv)
        R = k * k
        # Every number a pair's rays use is keyed by (seed, pass, round, pair, number), and a
        # second draw by the draw's number too (:meth:`_stream_of`).
        rows = keyed_rows(self.seed, stream, pair_keys(recv, src))
        u, v, ps, pt = keyed_strata(rows, k)
        o, on, origin_side = self._end_points(recv, u, v, rows, 5 * R)
        eps = self.caster.epsilon
        origin = o + on * eps
        ks = nd.kind[src]
        blocked = np.zeros((M, R), bool)
        # A ray counts only where it carries light: its end lies above the receiving point's
        # horizon (sky cells, lamps). The form factor already clips the rest; counting those
        # rays as blocked would lower V for every link that straddles a horizon.
        valid = np.ones((M, R), bool)
        weight = np.ones((M, R))
        radiance = np.ones((M, R))
        surf = (ks == ELEMENT) | (ks == CLUSTER)
        if surf.any():
            # Each ray goes from a point on the receiver to a direction uniform in the solid
            # angle of a source polygon (the source element, or a side of the source cluster
            # chosen by area), weighted by the receiving cosine times that solid angle over the
            # polygon's probability (:func:`core.sampling.polygon_solid_angle_samples`): the
            # weights sample the unoccluded transfer and V = sum w open / sum w is the share of
            # it that gets through, the factor the form factor is multiplied by. The weights
            # stay bounded next to a shared edge or corner, where the point-to-point kernel
            # cos cos / r^2 diverges, so near pairs need no clamp (clamping it biased V low
            # wherever short, open paths meet long, blocked ones). A receiving point behind a
            # one-sided source, or a source below its horizon, weighs 0.
            sv, snv, sn, inv_p, spoly, sside = self._source_polygons(src[surf], rows[surf],
                                                                     6 * R, R)
            m = int(surf.sum())
            y, w = polygon_solid_angle_samples(
                o[surf].reshape(-1, 3), on[surf].reshape(-1, 3), sv.reshape(-1, 4, 3),
                snv.ravel(), sn.reshape(-1, 3), ps[surf].ravel(), pt[surf].ravel())
            weight[surf] = (w * inv_p.ravel()).reshape(m, R)
            if self.radiance is not None:
                radiance[surf] = self._radiance_at(src[surf], sside, y.reshape(m, R, 3))
            blocked[surf] = ~self.caster.sees(origin[surf].reshape(-1, 3), y,
                                              spoly.ravel()).reshape(-1, R)
        lm = ks == LAMP
        if lm.any():
            li = np.repeat(self.lamp_index[src[lm]], R)
            p = origin[lm].reshape(-1, 3)
            tgt, d, tfar = lamp_mod.shadow_targets(h.scene.lamps, li, p, ps[lm].ravel(),
                                                   pt[lm].ravel(), h.size)
            tfar = np.where(np.isfinite(tfar), tfar - 2 * eps, 8 * h.size)
            valid[lm] = (np.einsum("ik,ik->i", on[lm].reshape(-1, 3), d) > 0).reshape(-1, R)
            blocked[lm] = self.caster.ray_blocked(p, d, tfar).reshape(-1, R)
        sk = ks == SKY
        if sk.any():
            from .sky import sample_cell_directions
            ci = np.repeat(self.sky_index[src[sk]], R)
            d = sample_cell_directions(self.sky_corners[ci], ps[sk].ravel(), pt[sk].ravel())
            p = origin[sk].reshape(-1, 3)
            valid[sk] = (np.einsum("ik,ik->i", on[sk].reshape(-1, 3), d) > 0).reshape(-1, R)
            blocked[sk] = self.caster.ray_blocked(p, d, np.full(len(p), 8 * h.size)).reshape(-1, R)
        with self._count_lock:
            self.rays += M * R
        weight = np.where(valid, weight, 0.0)
        return origin_side, weight, radiance, blocked, surf

    def _ray_visibility_chunk(self, recv, src, k, stream):
        R = k * k
        _, weight, radiance, blocked, surf = self._visibility_rays(recv, src, k, stream)
        w_all = weight.sum(axis=1)
        # V weighs each ray by the source's radiosity where it arrives too: what gets through
        # is then the share of the transfer, not of the unoccluded form factor, and a source
        # whose lit parts are the ones the receiver sees (a floor lit between desks that also
        # hide its shadowed parts) sends what it sends. Without a radiosity, or where the rays'
        # ends are all dark, the share of the form factor.
        open_share = 1.0 - blocked.mean(axis=1)
        Vg = np.where(w_all > 0, np.where(blocked, 0.0, weight).sum(axis=1)
                      / np.where(w_all > 0, w_all, 1.0), open_share)
        wv = weight * radiance
        wv_all = wv.sum(axis=1)
        lit = wv_all > 0
        wv = np.where(lit[:, None], wv, weight)
        wv_all = np.where(lit, wv_all, w_all)
        w_open = np.where(blocked, 0.0, wv).sum(axis=1)
        # How many rays the weighted share rests on: (sum w)^2 / sum w^2, R for equal weights,
        # about 1 when one short path outweighs the rest (Kish's effective sample size).
        w2 = np.einsum("mr,mr->m", wv, wv)
        n_eff = np.where(w2 > 0, wv_all * wv_all / np.where(w2 > 0, w2, 1.0), 0.0)
        # No ray above both horizons: fall back to the unweighted share of open rays.
        V = np.where(wv_all > 0, w_open / np.where(wv_all > 0, wv_all, 1.0), open_share)
        # The rays to surface and cluster sources sample the unoccluded transfer too: the mean
        # weight over pi is an unbiased estimate of the area-averaged form factor.
        F_rays = np.where(surf, w_all / (np.pi * R), np.nan)
        F_se = np.where(surf, weight.std(axis=1) / (np.pi * np.sqrt(R)), np.nan)
        return V, np.where(w_all > 0, n_eff, float(R)), F_rays, F_se, Vg

    def _radiance_at(self, src, sides, y):
        """:attr:`radiance` (M, R) where rays towards sources ``src`` (M,) arrive: at points y
        (M, R, 3) on ``sides`` (M, R), in the leaf that holds them (a leaf source's own)."""
        nd = self.h.nodes
        out = np.repeat(self.radiance[src][:, None], y.shape[1], axis=1)
        inner = np.nonzero(nd.child_start[src] >= 0)[0]
        if len(inner):
            leaf = self.h.leaves_at(sides[inner].ravel(), y[inner].reshape(-1, 3))
            out[inner] = self.radiance[leaf].reshape(len(inner), -1)
        return out

    def reweigh_visibility(self, recv, src, codes):
        """V (M,), its effective number of rays (M,) and Vg (M,) of existing links, by the
        same rays that measured them (``codes`` (M,), :attr:`link_stream`), now weighted by
        :attr:`radiance`.

        The same rays, not fresh ones: a pass dropped the pairs whose rays were all blocked
        and kept the others with their rays' V, which on average is then above the kept
        pairs' true visibility by what the dropped ones lose. Fresh rays for the kept pairs
        alone took that share away and left the dropped pairs' light missing (roomfront's
        links and dropped pairs: 0.987 of their true transfer, 0.994 with the same rays).
        Weighing the same rays keeps every
        pair's estimate a function of the rays that decided its fate."""
        V = np.empty(len(recv))
        n_eff = np.empty(len(recv))
        Vg = np.empty(len(recv))
        done = 0
        for group, stream in self._stream_groups(codes):
            report(self.progress, "visibility", done / max(len(recv), 1))
            done += len(group)
            out = self._chunked(lambda r, s: self._ray_visibility(r, s, stream=stream),
                                recv[group], src[group])
            V[group], n_eff[group], Vg[group] = out[0], out[1], out[4]
        return V, n_eff, Vg

    def reception_samples(self, recv, src, codes):
        """Where the light of links received by clusters lands on the clusters' sides, by
        the rays that measured each link's V (``codes`` (M,), :attr:`link_stream`), weighted
        as V weighs them (:attr:`radiance`).

        A link's rays start on its receiving cluster's sides, chosen by area; the open ones
        carry the light that gets through. Handing each open ray's share of that light to the
        side it started from, over the side's share of the cluster's area, gives every side
        the transfer that reaches it, in expectation: its orientation towards the source, its
        distance from it and how much of the cluster's own contents stands in between (a seat
        under a desk, the inside of a drawer) all count, where the orientation alone
        (:class:`core.clusters.ClusterReception`) lit every side turned the same way alike.

        Returns (link (K,) positions in ``recv``, side (K,) side indices, share (K,)): the
        side's irradiance from the link is ``share`` times the cluster's, ``F V B_s``; per
        link ``sum(share * A_side) = A_cluster``. Links whose open rays all weigh nothing have
        no samples (the orientation hands their light out)."""
        h = self.h
        nd = h.nodes
        k = self.settings.visibility_grid
        R = k * k
        area = h.sides.area
        out_link, out_side, out_share = [], [], []
        for group, stream in self._stream_groups(codes):

            def landed(r, s, stream=stream):
                side, weight, radiance, blocked, _ = self._visibility_rays(r, s, k, stream)
                wv = weight * radiance
                lit = wv.sum(axis=1) > 0
                wv = np.where(lit[:, None], wv, weight)
                wv = np.where(blocked | (side < 0), 0.0, wv)
                total = wv.sum(axis=1, keepdims=True)
                frac = np.where(total > 0, wv / np.where(total > 0, total, 1.0), 0.0)
                return side, frac

            per = max(VISIBILITY_CHUNK // R, 1)
            for a in range(0, len(group), per):
                check_cancel(self.cancel)
                g = group[a:a + per]
                side, frac = self._chunked(landed, recv[g], src[g])
                link = np.repeat(g, R)
                side, frac = side.ravel(), frac.ravel()
                keep = frac > 0
                out_link.append(link[keep]); out_side.append(side[keep])
                out_share.append(frac[keep] * nd.area[recv[link[keep]]] / area[side[keep]])
        if not out_link:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        link = np.concatenate(out_link)
        side = np.concatenate(out_side)
        share = np.concatenate(out_share)
        # one entry per (link, side): several rays of a link often start on the same side
        key = link * len(area) + side
        uniq, inv = np.unique(key, return_inverse=True)
        return uniq // len(area), uniq % len(area), np.bincount(inv, weights=share)

    # ------------------------------------------------------------------ the loop
    def splittable(self, nodes):
        nd = self.h.nodes
        kind = nd.kind[nodes]
        return (kind == CLUSTER) | ((kind == ELEMENT) & (nd.area[nodes] * 0.25 >= self.min_area))

    def refine(self, recv, src, inherited_fv, threshold):
        """Refine candidate pairs until every pair is accepted or dropped; append links."""
        h = self.h
        nd = h.nodes
        links = self.links
        rounds = 0
        h.projection                    # built once here, not raced for by the threads
        examined = 0
        growth = 1.0
        while len(recv):
            check_cancel(self.cancel)
            rounds += 1
            self.round = rounds
            # Work done: pairs examined against those examined plus what the pending ones are
            # expected to spawn, at the last round's rate of growth (at most 0.8: 5 pairs
            # each), so the fraction moves with the work, not with the rounds.
            expected = len(recv) / (1.0 - min(growth, 0.8))
            report(self.progress, "refine", examined / (examined + expected))
            # Cluster self-links open into all pairs of children.
            selfl = recv == src
            if selfl.any():
                c = recv[selfl]
                kids, owner = h.children(c)
                cnt = np.bincount(owner, minlength=len(c))
                # All ordered pairs within each group.
                start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
                pr = np.repeat(kids, np.repeat(cnt, cnt))
                grp = np.repeat(np.arange(len(c)), cnt * cnt)
                local = np.arange(len(pr)) - np.repeat(np.concatenate([[0], np.cumsum(cnt * cnt)[:-1]]), cnt * cnt)
                ps = kids[start[grp] + local % cnt[grp]]
                keep = (pr != ps) | (nd.kind[pr] == CLUSTER)
                new_r, new_s = pr[keep], ps[keep]
                recv = np.concatenate([recv[~selfl], new_r])
                src = np.concatenate([src[~selfl], new_s])
                inherited_fv = np.concatenate([inherited_fv[~selfl], np.zeros(len(new_r), bool)])
                continue
            F, dF, G = self._chunked(self.estimate, recv, src)
            examined += len(recv)
            # A zero estimate with a positive bound (a cluster whose centre is behind the other
            # end) may still exchange light: keep it so that it is opened.
            live = (F > 0) | (dF > 0)
            recv, src, inherited_fv, F, dF = recv[live], src[live], inherited_fv[live], F[live], dF[live]
            G = G[live]
            if not len(recv):
                break
            scale = self.transfer_scale(recv, src)
            err = scale * dF
            can_r = self.splittable(recv)
            can_s = self.splittable(src)
            over_budget = bool(self._over_budget(len(recv)))
            may_split = not over_budget
            split = (err > threshold) & (can_r | can_s) & may_split
            # Light from a primary source (lamp, sky, emitter) is never received by a cluster
            # unless negligible: an isotropic cluster pushes what it receives to all its
            # contents, including surfaces the light cannot reach -- a leak through walls.
            to_cluster = self.is_primary[src] & (nd.kind[recv] == CLUSTER) \
                & (err > PRIMARY_CLUSTER_SHARE * threshold) & may_split
            split |= to_cluster
            # Nor is it sent by a cluster that also holds unlit faces: the cluster's one
            # radiosity and its visibility over all its contents smear a lamp's light over
            # directions it does not shine in (its unlit inside, its back faces). roomfront's
            # open lamp box, linked to the floor as clusters, gave the floor 25 % too little
            # direct light. A cluster that emits everywhere (an emissive sphere: its projected
            # area is what the isotropic cluster assumes) keeps sending as a cluster: opening
            # it made a 2,048-polygon glowing sphere's solve 2.2x slower for nothing.
            from_cluster = self.is_primary[src] & ~self.all_emit[src] \
                & (nd.kind[src] == CLUSTER) & (err > PRIMARY_CLUSTER_SHARE * threshold) & may_split
            split |= from_cluster
            accept = ~split
            # Visibility of would-be links; partially visible bright links are split instead.
            ai = np.nonzero(accept)[0]
            V, fv, n_eff, F_rays, F_se, Vg = self._chunked(self.link_visibility, recv[ai],
                                                           src[ai], inherited_fv[ai])
            # A pair with a cluster end keeps the rays' estimate of its form factor, the mean
            # weight over pi: with V = sum w open / sum w from the same rays, F V is then
            # sum w open / (pi R), an unbiased estimate of the transfer. The clusters' closed
            # form is not (it sees a near cluster through its box centre and misses what lies
            # above the receiver's horizon beside it), and times the ratio V it is biased low
            # wherever a few heavy rays decide V: between clusters in clutter, whose rays rest
            # on 2-3 of 16 (Kish), the classroom's pairs took 0.73 of their transfer by 1,024
            # rays. An element receiver's F is at most 1; a receiving cluster's at most the
            # closed form's upper bound, which its sides' shares (:mod:`core.clusters`) are
            # made for. Where that estimate's own standard error could carry more than the
            # threshold (a small side of the cluster close by, drawn by area), the pair is
            # opened instead.
            code = np.full(len(ai), self.ray_stream_code(0), np.int64)
            kr_ai = nd.kind[recv[ai]]
            use = (((kr_ai == ELEMENT) & (nd.kind[src[ai]] == CLUSTER)) | (kr_ai == CLUSTER)) \
                & np.isfinite(F_rays)
            cap = np.where(kr_ai == CLUSTER, F[ai] + dF[ai], 1.0)
            F[ai[use]] = np.minimum(F_rays[use], cap[use])
            unsure = use & (scale[ai] * np.nan_to_num(F_se) > threshold)
            unblocked = scale[ai] * F[ai]
            splittable = (can_r[ai] | can_s[ai]) & may_split
            partial = ((unblocked * self.visibility_uncertainty(V, n_eff) > threshold) | unsure) \
                & splittable
            # Rays that all agree let a pair through that a single disagreeing ray would have
            # split: kept with those rays' V, a pair that is a tenth visible is kept as 0 (and
            # dropped) nine times in ten and split, not kept, the tenth, and one that is nine
            # tenths visible the other way round; in clutter, where most pairs are a little
            # visible, the accepted links lose light (the link audit's uncovered share). Such
            # pairs keep the V of a second, independent set of rays instead: its expectation
            # does not depend on the decision the first set made, so what the accepted links
            # carry is the true transfer on average.
            chosen = ~partial & splittable & np.isfinite(n_eff) & ((V <= 0) | (V >= 1)) \
                & (unblocked > threshold)
            if chosen.any():
                c = np.nonzero(chosen)[0]
                V2, n2, F2, _, Vg2 = self._chunked(
                    lambda r, s: self._ray_visibility(r, s, draw=1), recv[ai[c]], src[ai[c]])
                V[c], n_eff[c], Vg[c] = V2, n2, Vg2
                code[c] = self.ray_stream_code(1)
                # (F V from the same draw, where F is the rays' estimate: see above)
                u2 = use[c] & np.isfinite(F2)
                F[ai[c[u2]]] = np.minimum(F2[u2], cap[c[u2]])
            # Pairs dropped that way are kept aside: a later pass, with solved radiosity or the
            # camera's importance, may find them worth splitting (see :meth:`revisit_dropped`).
            gone = ~partial & (V <= 0) & (can_r[ai] | can_s[ai])
            if gone.any():
                g = ai[gone]
                self.dropped_r = np.concatenate([self.dropped_r, recv[g]])
                self.dropped_s = np.concatenate([self.dropped_s, src[g]])
                self.dropped_F = np.concatenate([self.dropped_F, F[g]])
                self.dropped_dF = np.concatenate([self.dropped_dF, dF[g]])
            split[ai[partial]] = True
            ok = ~partial & (V > 0) & (F[ai] > 0)
            acc = ai[ok]
            Fa, Ga = F[acc], G[acc]
            self._chunked(self.accurate_form_factors, recv[acc], src[acc], Fa, Ga)
            F[acc], G[acc] = Fa, Ga
            flags = np.where(fv[ok], FULLY_VISIBLE, 0) | np.where(self.is_primary[src[acc]], PRIMARY, 0)
            slopes, = self._chunked(lambda r, s: (self.source_slopes(r, s),), recv[acc], src[acc])
            links.extend(recv[acc], src[acc], F[acc], V[ok], flags, G[acc], slopes, Vg=Vg[ok])
            self.link_dF = np.concatenate([self.link_dF, dF[acc]])
            self.link_neff = np.concatenate([self.link_neff, n_eff[ok]])
            self.link_stream = np.concatenate([self.link_stream, code[ok]])
            # Split: the larger splittable end.
            si = np.nonzero(split)[0]
            if not len(si):
                break
            r, s = recv[si], src[si]
            ar = np.where(can_r[si], nd.area[r], -1.0)
            as_ = np.where(can_s[si], nd.area[s], -1.0)
            # A source cluster containing a light source is opened first (RenderPark's rule).
            # Equal areas split the receiver (a relative margin keeps round-off from choosing).
            split_src = (as_ > ar * (1 + 1e-9)) | from_cluster[si]
            fvi = inherited_fv[si]
            # If the pair was tested and found fully visible, the children inherit it.
            tested_fv = np.zeros(len(si), bool)
            if len(ai):
                pos = np.searchsorted(ai, si)
                hit = (pos < len(ai)) & (ai[np.minimum(pos, len(ai) - 1)] == si)
                tested_fv[hit] = fv[pos[hit]]
            fvi = fvi | tested_fv
            h.split_elements(np.concatenate([r[~split_src], s[split_src]]))
            self._grow_node_arrays()
            kr, orr = h.children(r[~split_src])
            ks_, os_ = h.children(s[split_src])
            rr = np.concatenate([kr, r[split_src][os_]])
            ss = np.concatenate([s[~split_src][orr], ks_])
            ff_ = np.concatenate([fvi[~split_src][orr], fvi[split_src][os_]])
            growth = len(rr) / max(len(recv), 1)
            recv, src, inherited_fv = rr, ss, ff_
        return rounds

    def _chunked(self, work, *arrays):
        """``work(*arrays)`` on consecutive chunks of :data:`REFINE_CHUNK` pairs (rows of every
        array), on :attr:`threads` threads, and its outputs (a tuple of arrays per chunk, or
        None for work done in place on the arrays' views) joined in order.

        Every step it is given works pair by pair (a pair's numbers, random ones included,
        depend on that pair alone), so the result is the same bits for any chunk size and
        thread count. The heavy parts (numpy on arrays of thousands of pairs, Embree) release
        the GIL; a chunk that size also stays in cache better than a whole round."""
        n = len(arrays[0])
        if n <= REFINE_CHUNK:
            return work(*arrays)
        starts = range(0, n, REFINE_CHUNK)

        def part(i):
            s = starts[i]
            return work(*(a[s:s + REFINE_CHUNK] for a in arrays))

        parts = list(in_order(part, len(starts), self.threads))
        if parts[0] is None:
            return None
        return tuple(np.concatenate(p) for p in zip(*parts))

    def transfer_scale(self, recv, src):
        """What a link's form-factor error is multiplied by in the oracle (M,): the power it
        moves per unit of form factor, ``rho_r B_s A_r``, times the receiver's view importance
        when refining for a camera. Every error the refiner and the solver's later passes weigh
        goes through this."""
        scale = self.rho_max[recv] * self.bmax[src] * self.h.nodes.area[recv]
        return scale if self.weight is None else scale * self.weight[recv]

    @staticmethod
    def visibility_uncertainty(V, n_eff):
        """How much of a link's unoccluded transfer its visibility estimate may be off by (M,).

        0 where shaft culling proved the link fully visible (``n_eff`` inf); 1 where rays
        disagreed (0 < V < 1: a shadow boundary crosses the link); where all rays agreed but
        nothing proved it, Laplace's rule of succession over the ``n_eff`` effective rays,
        ``1 / (n_eff + 2)``: a whole floor triangle 220 m wide has V = 1 towards the sun by 16
        rays, although the 10 m room standing on it is dark; and the rays between two clusters
        in a cluttered room are often all blocked where a tenth of the transfer gets through --
        the more so when most of them join points below the other end's horizon and weigh
        nothing, leaving one or two that count."""
        proven = ~np.isfinite(n_eff)
        ne = np.where(proven, 0.0, n_eff)
        return np.where(proven, 0.0, np.where((V > 0) & (V < 1), 1.0, 1.0 / (ne + 2.0)))

    def revisit_dropped(self, threshold):
        """Pairs an earlier pass dropped because none of their rays got through that a kept
        link with the same numbers would now be split for: with the current radiosity and
        importance, their form factor's uncertainty dF or their unoccluded transfer exceeds
        ``threshold``. (recv, src), removed from the dropped list. Bringing back fewer (only
        those whose hidden share, a fraction of F, exceeds it) makes the verdict of a few rays
        final for the dark pairs while the lit ones are measured again, and loses light."""
        r, s = self.dropped_r, self.dropped_s
        if not len(r):
            return r, s
        back = self.transfer_scale(r, s) * np.maximum(self.dropped_F, self.dropped_dF) > threshold
        self.dropped_r, self.dropped_s, self.dropped_F = r[~back], s[~back], self.dropped_F[~back]
        self.dropped_dF = self.dropped_dF[~back]
        return r[back], s[back]

    def _over_budget(self, pending):
        # What is held (node table with its spare capacity, links) plus this round's
        # candidates and their temporaries.
        used = self.h.nodes.nbytes() + self.links.nbytes() + len(self.link_dF) * 8 \
            + len(self.dropped_r) * 32 + pending * BYTES_PER_LINK * 4
        if used > self.settings.memory_budget_mb * 2 ** 20:
            if not self.budget_hit:
                self.budget_hit = True
                self.warnings.append(
                    f"refinement stopped at the memory budget ({self.settings.memory_budget_mb:.0f} MB): "
                    f"{len(self.links)} links, {self.h.nodes.n} nodes; raise the budget or the "
                    f"minimum element size")
            return True
        return False

    def _grow_node_arrays(self):
        """Extend per-node refinement state to newly created nodes (children inherit)."""
        nd = self.h.nodes
        n_old = len(self.bmax)
        if nd.n == n_old:
            return
        new = np.arange(n_old, nd.n)
        par = nd.parent[new]
        self.bmax = np.concatenate([self.bmax, self.bmax[par]])
        self.rho_max = np.concatenate([self.rho_max, self.rho_max[par]])
        self.is_primary = np.concatenate([self.is_primary, self.is_primary[par]])
        self.all_emit = np.concatenate([self.all_emit, self.all_emit[par]])
        if self.weight is not None:
            self.gathered = np.concatenate([self.gathered, self.gathered[par]])
            self.weight = np.concatenate(
                [self.weight, self.view.direct_of_new_leaves(self.h, new) + self.gathered[new]])
        if self.radiance is not None:
            self.radiance = np.concatenate([self.radiance, self.radiance[par]])
