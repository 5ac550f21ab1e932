"""The shading driver: points to located leaves, sampling groups, chunks on threads, results.

:func:`shade_points` is the entry point (renderer, lightmap and vertex bakes). It locates each
point on its side and leaf, builds the form-factor fits for the leaves reached
(:meth:`LocalPass.prepare`), orders the points by the sampling sequence, cuts them into sampling
groups of about :data:`GROUP_PAIRS` (point, link) pairs and runs chunks of whole groups on the
threads (:meth:`LocalPass.chunk_irradiance`). What several points share (a leaf's CDF, the
exact form factors' means, the rays' numbering along a source) is a group's, and every random
number a point gets comes from the seed, its sequence index and its group: the image is the
same bits for any ``threads`` and ``chunk_pairs``.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np

from ..sampling import keyed_uniform, rank_among_equal
from ..scene import SceneError
from ..settings import (LocalPassSettings, SolverSettings, check_cancel, in_order, report,
                        validate_local, worker_threads)
from .allocation import RayAllocation
from .estimators import ChunkEstimators
from .fits import FormFactorFits
from .hidden import HiddenTransfer
from .interpolation import Interpolation
from .links import OPEN_TOLERANCE, LinkChains
from .point_form_factors import PointFormFactors
from .shadows import ShadowRays, fan_share

#: Largest chunk in pairs regardless of ``settings.chunk_pairs`` (several chunks feed the threads).
MAX_CHUNK_PAIRS = 1 << 20
#: Sampling groups: the points, in the order of the sampling sequence, are cut into runs of
#: about this many (point, link) pairs (plus E's and F's draws; C's and D's pairs x rays), a
#: function of the points and the solution only. What a leaf's points share (its CDF, its
#: exact form factors' means, its use of the fits) and the rays' numbering along a source are
#: a group's, and a chunk holds whole groups: so the results depend neither on the chunks nor
#: on the threads.
GROUP_PAIRS = 1 << 19
#: The stream of :func:`core.sampling.keyed_uniform` that gives each group its offset.
GROUP_STREAM = 0x6C6F63


@dataclass
class ShadeResult:
    """Radiosity (N, 3) and irradiance (N, 3) at the points, and statistics."""

    radiosity: np.ndarray
    irradiance: np.ndarray
    stats: dict = field(default_factory=dict)


def _same_normal(a, b):
    """Whether unit normals a and b (N, 3) agree (to 1e-9 in the cosine)."""
    return np.einsum("ij,ij->i", a, b) > 1.0 - 1e-9


class LocalPass(LinkChains, FormFactorFits, PointFormFactors, ShadowRays, RayAllocation,
                Interpolation, ChunkEstimators, HiddenTransfer):
    """Per-solution state of the local pass: the ray caster, the links by receiver, node tables
    for the kernels (component-major vertices, fan-triangle shares, frames), the virtual links
    and the form-factor fits. Each mixin is one concept of the pass; this class holds the state
    they share and drives the shading (:meth:`shade`)."""

    def __init__(self, solution):
        self.sol = solution
        h = solution.hierarchy
        self.h = h
        sc = solution.scene
        self.caster = getattr(solution, "_caster", None)
        if self.caster is None:
            from ..visibility import RayCaster
            self.caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow,
                                    scene_size=sc.offset_scale)
            solution._caster = self.caster
        self.order, self.start = solution.links_by_receiver()
        # rays per link of the global pass's visibility (a k x k grid): the sample size behind
        # the stored V, for ray_allocation='uncertainty'
        try:
            grid = SolverSettings.from_json(solution.settings_json).visibility_grid
        except (TypeError, ValueError, AttributeError):
            grid = SolverSettings().visibility_grid
        self.visibility_rays = grid ** 2
        nd = h.nodes
        n = nd.n
        self.kind = nd.kind[:n].copy()
        self.lum = solution.B.mean(axis=1)
        # Cluster sources show each leaf their projected radiosity towards it (core.clusters).
        self._box_centre = 0.5 * (nd.lo[:n] + nd.hi[:n])
        self._radiosity_moments = h.projection.radiosity_moments(solution.B[:n])
        self.size = np.linalg.norm(nd.hi[:n] - nd.lo[:n], axis=1)
        # Component-major copies for the form-factor kernels' gathers: (3, 4, n), (3, n).
        self._verts_cm = np.ascontiguousarray(nd.verts[:n].transpose(2, 1, 0))
        self._normal_cm = np.ascontiguousarray(nd.normal[:n].T)
        # Shadow-ray targets: the vertices lifted by the ray epsilon along the element's
        # normal, so that points sampled on them lie just above its surface.
        self._verts_lifted_cm = self._verts_cm + self.caster.epsilon * self._normal_cm[:, None, :]
        # Padded triangles (vertex 3 repeats vertex 2): Lambert's sum takes three edges.
        self._triangle = (nd.nverts[:n] == 3) & (nd.verts[:n, 3] == nd.verts[:n, 2]).all(axis=1)
        # Element nodes' power, area times the mean channel of their radiosity (a floor of
        # 1e-9 of the brightest keeps unlit sources sampled by area): shadow rays aim at a
        # source's leaves by it (:meth:`leaves_by_power`), cluster rays at its sides by their
        # roots' (the side's area-mean radiosity).
        lum = np.maximum(self.lum, 0.0)
        floor = 1e-9 * float(lum.max(initial=0.0)) + 1e-300
        self.power = nd.area[:n] * (lum + floor)
        roots = h.side_root[h.side_order]
        self.cum_side_power = np.cumsum(
            np.where(roots >= 0, self.power[np.maximum(roots, 0)], 0.0))
        # Areas of the two fan triangles (0, 1, 2) and (0, 2, 3) of every node polygon.
        vv = nd.verts[:n]
        self.tri_area = np.stack([
            0.5 * np.linalg.norm(np.cross(vv[:, 1] - vv[:, 0], vv[:, 2] - vv[:, 0]), axis=1),
            0.5 * np.linalg.norm(np.cross(vv[:, 2] - vv[:, 0], vv[:, 3] - vv[:, 0]), axis=1)], 1)
        # Share of fan triangle (0, 1, 2) in each polygon's area, for sampling points uniformly
        # (:func:`core.local_pass.shadows.fan_points`) on element nodes, the leaves that shadow
        # rays aim at (a cluster's too).
        self._fan0 = fan_share(self.tri_area)
        self._has_area = self.tri_area.sum(axis=1) > 0
        self.variation = self.subtree_variation()
        self.open_scale = self.irradiance_scale()
        self.open_tolerance = OPEN_TOLERANCE
        # Frames of element nodes (centre, e1, e2 in the plane, size) for the form-factor fits.
        e1 = vv[:, 1] - vv[:, 0]
        e1 = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
        self.frames = (nd.centroid[:n].copy(), e1, np.cross(nd.normal[:n], e1),
                       np.maximum(self.size, 1e-300))
        self._virtual = None
        self._hidden = None
        self._walk = None
        self._fit_keys = np.zeros(0, np.int64)
        self._fit_coef = np.zeros((0, 6))
        self._fit_ok = np.zeros(0, bool)
        self.field_side = self.smooth_sides()

    def shade(self, points, normals, polygons, settings: LocalPassSettings, *, uv=None,
              reflectance=None, sequence=None, weights=None, progress=None,
              cancel=None) -> ShadeResult:
        t0 = time.perf_counter()
        validate_local(settings)
        method = str(settings.method).upper()
        points = np.asarray(points, np.float64).reshape(-1, 3)
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        polygons = np.asarray(polygons, np.int64).reshape(-1)
        N = len(points)
        if weights is not None:
            weights = _check_weights(weights, N)
        sol = self.sol
        sides = self.h.sides
        side, leaf = self.locate(points, normals, polygons)
        ok = leaf >= 0
        rho = np.zeros((N, 3))
        rho[ok] = sides.rho[side[ok]]
        tex = texture_reflectance(sol.scene, polygons, uv)
        textured = np.zeros(N, bool)
        if tex is not None:
            rho = np.where(tex[1][:, None], tex[0], rho)
            textured = tex[1]
        if reflectance is not None:
            rho = np.where(ok[:, None], np.asarray(reflectance, np.float64).reshape(-1, 3), 0.0)
            textured = ok.copy()
        emission = np.zeros((N, 3))
        emission[ok] = sides.emission[side[ok]]
        irradiance = np.zeros((N, 3))
        stats = {"method": method, "points": int(N), "shadow_rays": 0, "pairs": 0,
                 "pairs_interpolated": 0, "pairs_fast_ff": 0, "pairs_clipped_ff": 0, "chunks": 0}
        t_locate = time.perf_counter() - t0
        phase = {"links": 0.0, "form_factors": 0.0, "rays": 0.0, "sum": 0.0}
        if method in ("A", "A_SMOOTH"):
            irradiance[ok] = sol.H_down[leaf[ok]]           # the stored leaf irradiance
            if method == "A_SMOOTH":
                irradiance[ok] = self.smooth_irradiance(points[ok], side[ok], leaf[ok])
        else:
            seq = np.arange(N) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
            if len(seq) != N:
                raise ValueError(f"sequence has {len(seq)} indices for {N} points")
            threads = worker_threads(settings.threads)
            # the located points in the order of the sampling sequence (ties: in the order given)
            idx = np.nonzero(ok)[0]
            idx = idx[np.argsort(seq[idx], kind="stable")]
            # Points whose normal is the one the fits assume there (the leaf's, or on smooth
            # sides the shading field's) can use them; the others take exact form factors.
            on_fit = np.zeros(N, bool)
            on_fit[idx] = _same_normal(normals[idx], self.field_normals(side[idx], points[idx]))
            t = time.perf_counter()
            ulv, upos, ucnt = np.unique(leaf[idx], return_inverse=True, return_counts=True)
            upos = upos.reshape(-1)
            self.prepare(ulv, cancel, counts=ucnt, threads=threads)
            phase["prepare_fits"] = time.perf_counter() - t
            # the entries reaching each leaf: a point's (point, link) pairs
            chain = self.chain_walk(ulv)
            cost = np.bincount(chain[0], minlength=len(ulv)).astype(np.int64)[upos]
            if method in ("C", "D"):
                cost = cost * max(int(settings.rays), 1)      # C and D hold rays x pairs
            draws = np.zeros(N, np.int64)
            if method in ("E", "F"):
                wts = None if weights is None else weights[idx]
                draws[idx] = self.point_draws(leaf[idx], ulv, ucnt, settings, method, chain, wts)
                stats["draws_per_point_max"] = int(draws.max()) if N else 0
                # E and F hold draws besides pairs (up to MAX_DRAW_SHARE x rays for a point)
                cost = cost + draws[idx]
            # E's and F's CDF offsets are numbered along the points of each leaf, all of them
            leaf_rank = rank_among_equal(upos, len(ulv))
            group, gstart, gcost = sampling_groups(cost, GROUP_PAIRS)
            budget = max(min(int(settings.chunk_pairs), MAX_CHUNK_PAIRS), 1)
            chunks = [(int(gstart[g0]), int(gstart[g1])) for g0, g1
                      in chunk_ranges(gcost, budget, threads)]
            stats["chunks"] = len(chunks)
            stats["sampling_groups"] = len(gcost)
            # one origin per render for the sampling sequence (see sequence_offsets), and one
            # offset per sampling group for the rays' targets
            origin = np.random.default_rng([int(settings.seed), 0, 1]).random(3)
            gshift = keyed_uniform(int(settings.seed), GROUP_STREAM,
                                   np.arange(2 * len(gcost))).reshape(-1, 2)

            def work(ci):
                check_cancel(cancel)
                a, b = chunks[ci]
                sel = idx[a:b]
                return sel, self.chunk_irradiance(points[sel], normals[sel], leaf[sel], on_fit[sel],
                                              method, settings, origin, draws[sel], group[a:b],
                                              leaf_rank[a:b], gshift)

            for ci, (sel, res) in enumerate(in_order(work, len(chunks), threads)):
                self._collect(irradiance, stats, phase, sel, res)
                report(progress, "shade", (ci + 1) / len(chunks))
                check_cancel(cancel)
        # Untextured points of method A return the stored leaf radiosity exactly.
        radiosity = emission + rho * irradiance
        if method == "A":
            plain = ok & ~textured
            radiosity[plain] = sol.B[leaf[plain]]
        stats["seconds"] = time.perf_counter() - t0
        stats["seconds_phases"] = {"locate": t_locate, **phase}
        if self._walk is not None and method not in ("A", "A_SMOOTH"):
            stats["walk_entries"] = int(len(self._walk["v"]))
            stats["walk_fitted_share"] = (float(self._walk["fitted"].mean())
                                          if len(self._walk["v"]) else 0.0)
        stats["links_per_point"] = stats["pairs"] / max(N, 1)
        stats["shadow_rays_per_point"] = stats["shadow_rays"] / max(N, 1)
        stats["unlocated_points"] = int((~ok).sum())
        report(progress, "shade", 1.0)
        return ShadeResult(radiosity, irradiance, stats)

    @staticmethod
    def _collect(irradiance, stats, phase, sel, res):
        chunk_irradiance, nrays, npairs, nff, times = res
        irradiance[sel] = chunk_irradiance
        stats["pairs_exact"] = stats.get("pairs_exact", 0) + int(nff.get("pairs_fast_ff", 0)
                                                                 + nff.get("pairs_clipped_ff", 0))
        stats["shadow_rays"] += int(nrays)
        stats["pairs"] += int(npairs)
        for k, v in nff.items():
            stats[k] = stats.get(k, 0) + int(v)
        for k, v in times.items():
            phase[k] += v

def texture_reflectance(scene, polygons, uv):
    """(rho (N, 3), has_texture (N,)) from material textures at ``uv`` (nearest texel, repeat),
    or None when there is no uv or no texture."""
    if uv is None or not any(t is not None for t in scene.material_texture):
        return None
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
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
        xi = np.clip((u * Wt).astype(np.int64), 0, Wt - 1)
        yi = np.clip(((1 - v) * Ht).astype(np.int64), 0, Ht - 1)
        out[sel] = np.clip(tex[yi, xi, :3], 0, 1)
        has[sel] = True
    return out, has


def sampling_groups(cost, size):
    """Sampling groups of points in the order of the sampling sequence (see
    :data:`GROUP_PAIRS`): each point's group (n,) (0, 1, ..., non-decreasing), the groups'
    first points (G + 1,) (the last entry n) and their costs (G,). A group starts at the point
    before which the running ``cost`` (n,) crosses a multiple of ``size``, so it holds about
    ``size`` and exceeds it by less than one point's cost; the groups depend on the costs alone."""
    cost = np.asarray(cost, np.int64)
    n = len(cost)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)
    raw = (np.cumsum(cost) - cost) // max(int(size), 1)
    brk = np.ones(n, bool)
    brk[1:] = raw[1:] != raw[:-1]
    group = np.cumsum(brk) - 1
    first = np.flatnonzero(brk)
    return group, np.append(first, n), np.add.reduceat(cost, first)

def chunk_ranges(cost, budget, threads=1):
    """[start, end) ranges of consecutive sampling groups (:func:`sampling_groups`), about
    equal in ``cost`` (n,) per group (their (point, link) pairs, plus E's and F's draws), as
    many as ``budget`` per chunk needs rounded up to a multiple of ``threads`` (every thread
    has work, and the last round keeps them all busy), at most one per group; a chunk
    exceeds ``budget`` by less than one group's cost."""
    n = len(cost)
    if n == 0:
        return []
    cum = np.cumsum(np.asarray(cost, np.int64))
    total = int(cum[-1])
    t = max(int(threads), 1)
    k = max(-(-total // max(int(budget), 1)), 1)
    k = min(-(-k // t) * t, n)
    if k <= 1:
        return [(0, n)]
    # chunk i ends at the first group where the running count reaches (i + 1) / k of it
    reach = -(-total * np.arange(1, k + 1, dtype=np.int64) // k)
    ends = np.unique(np.minimum(np.searchsorted(cum, reach, side="left") + 1, n))
    ends[-1] = n
    starts = np.concatenate([[0], ends[:-1]])
    return [(int(s), int(e)) for s, e in zip(starts, ends)]


def shading_normals_key(scene):
    """A digest of the scene's shading normals (``poly_vertex_normals``, or flat)."""
    vn = getattr(scene, "poly_vertex_normals", None)
    if vn is None:
        return "flat"
    return hashlib.blake2b(np.ascontiguousarray(vn, np.float64).tobytes(),
                           digest_size=16).hexdigest()


def _check_weights(weights, n):
    """ValueError unless ``weights`` has n values in [0, 1] (NaN fails)."""
    w = np.asarray(weights, np.float64).reshape(-1)
    if len(w) != n or not np.all((w >= 0) & (w <= 1)):
        raise ValueError(f"weights must be {n} values in [0, 1], one per point (got {len(w)}"
                         + (")" if len(w) != n else ", some outside [0, 1] or NaN)"))
    return w


def shade_points(solution, points, normals, polygons, settings: LocalPassSettings | None = None, *,
                 uv=None, reflectance=None, sequence=None, weights=None, progress=None,
                 cancel=None) -> ShadeResult:
    """Radiosity and irradiance at surface points (see :mod:`core.local_pass`).

    points (N, 3) on the surfaces, normals (N, 3) of the side being shaded (the back side of a
    two-sided polygon when it points against the polygon's normal), polygons (N,) index into
    ``solution.scene``, or -1 for a point on no polygon (as in the bake API: a dropped triangle,
    an unmapped corner), which gets zero radiosity and irradiance, like a point on a dropped
    (zero-area) polygon; any other index outside [0, P) raises :class:`SceneError`. uv (N, 2)
    texture coordinates for textured materials, or reflectance (N, 3) to use instead of the
    material's (e.g. a texture averaged over a pixel);
    sequence (N,) int: each point's index in the sampling sequence of
    :func:`core.sampling.sequence_offsets` (default: its index in the arrays). Number points
    close on the film or in the lightmap consecutively (Z order,
    :func:`core.sampling.z_order_ranks`) and their errors cancel locally.
    weights (N,) in [0, 1]: each point's share of the value it is averaged into (an edge
    pixel's coverage share; default 1): under ``ray_allocation='uncertainty'`` E's and F's budget is
    ``rays`` per unit of weight, shared in proportion to weight x the leaf's spread
    (:meth:`LocalPass.point_draws`); ignored otherwise.

    Returns a :class:`ShadeResult`; ``stats`` holds the method, points, pairs (point, link)
    and how their form factors were found (``pairs_interpolated`` through the fits,
    ``pairs_fast_ff`` / ``pairs_clipped_ff`` exactly), shadow rays, E/F's ``draws`` and
    ``draws_without_ray``, per-point means, the walk's size and fitted share, and seconds per
    phase (``seconds_phases``: locate, prepare_fits, links, form_factors, rays, sum; the last four
    summed over the worker threads). With points on no polygon (-1), the statistics are those
    of the other points, and ``points_without_polygon`` counts them.
    """
    P = solution.scene.n_polygons
    poly = np.asarray(polygons, np.int64).reshape(-1)
    n_points = np.asarray(points).reshape(-1, 3).shape[0]
    if len(poly) != n_points:
        raise SceneError(f"shade_points: {n_points} points but {len(poly)} polygon indices")
    if weights is not None:
        weights = _check_weights(weights, n_points)
    bad = (poly < -1) | (poly >= P)
    if bad.any():
        raise SceneError(f"shade_points: polygon index {int(poly[bad][0])} is out of range: the "
                         f"scene has {P} polygons (indices 0 to {P - 1}; -1 for no polygon)")
    lp = getattr(solution, "_local_pass", None)
    nk = shading_normals_key(solution.scene)
    # A reused solution may take newly gathered shading normals (smooth <-> flat edits): the
    # fits depend on them, so the cached local pass is rebuilt when they changed.
    if lp is None or lp.sol is not solution or getattr(lp, "normals_key", None) != nk:
        lp = LocalPass(solution)
        lp.normals_key = nk
        solution._local_pass = lp
    none = poly < 0
    if not none.any():
        return lp.shade(points, normals, polygons, settings or LocalPassSettings(), uv=uv,
                        reflectance=reflectance, sequence=sequence, weights=weights,
                        progress=progress, cancel=cancel)
    # Points on no polygon: shade the others (each keeping its index in the sampling sequence)
    # and give these zeros.
    on = np.nonzero(~none)[0]

    def rows(a, width):
        return None if a is None else np.asarray(a).reshape(-1, width)[on]

    seq = np.arange(n_points) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
    res = lp.shade(rows(points, 3), rows(normals, 3), poly[on], settings or LocalPassSettings(),
                   uv=rows(uv, 2), reflectance=rows(reflectance, 3), sequence=seq[on],
                   weights=None if weights is None else weights[on],
                   progress=progress, cancel=cancel)
    radiosity = np.zeros((n_points, 3), np.asarray(res.radiosity).dtype)
    irradiance = np.zeros((n_points, 3), np.asarray(res.irradiance).dtype)
    radiosity[on] = res.radiosity
    irradiance[on] = res.irradiance
    stats = dict(res.stats or {})
    stats["points_without_polygon"] = int(none.sum())
    return ShadeResult(radiosity=radiosity, irradiance=irradiance, stats=stats)
