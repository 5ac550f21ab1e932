"""Ray casting through Embree (embreex), in large batches.

This is the only module that talks to Embree. Geometry is handed to Embree in float32 *relative
to the scene's centre* (float32 only at this boundary); every caller works in float64 and passes
ray segments, which are shortened at both ends by a scene-relative epsilon so that a ray leaving a
surface does not hit that surface and a ray aimed at a source polygon does not hit the source.
"""
from __future__ import annotations

import numpy as np

from .geometry import triangulate

#: Rays per Embree call: large enough to amortise the call, small enough to bound memory.
RAY_CHUNK = 1 << 21

#: Ray offset as a fraction of the scene's size (``Scene.offset_scale``: the bounding-box
#: diagonal of a compact scene). float32 resolves about 6e-8 of the coordinate magnitude, so
#: 1e-5 of the scene size is well above round-off while far below any feature the solver
#: resolves (its minimum element is ~1e-3 of the scene size).
RAY_EPSILON_REL = 1e-5
#: ... but never below this many float32 steps at the geometry farthest from the centre: a
#: room with an object kilometres away sits where float32 resolves only ~0.5 mm, and an offset
#: below that lets rays hit the surface they leave (measured: a Cornell box 5 km from the
#: centre renders 6 % dark at 10 um, right at 1 mm).
FLOAT32_GUARD_STEPS = 2.0


class RayCaster:
    """Shadow and primary rays against a set of polygons.

    Parameters
    ----------
    verts : (P, 4, 3) float64 padded polygons, nverts : (P,) int
    mask : (P,) bool or None, which polygons take part (e.g. ``poly_casts_shadow``)
    scene_size : float, the length that ray offsets are relative to (``Scene.offset_scale``)
    """

    def __init__(self, verts: np.ndarray, nverts: np.ndarray, mask=None, scene_size=None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        verts = np.asarray(verts, np.float64)
        idx = np.arange(len(verts)) if mask is None else np.nonzero(mask)[0]
        tris, owner = triangulate(verts[idx], np.asarray(nverts)[idx])
        self.tri_polygon = idx[owner].astype(np.int64)
        #: Triangles below this index are (v0, v1, v2) of their polygon, the rest (v0, v2, v3).
        self.n_first = len(idx)
        self.tri_vertices = tris
        if len(verts):
            lo, hi = verts.reshape(-1, 3).min(0), verts.reshape(-1, 3).max(0)
        else:
            lo = hi = np.zeros(3)
        self.center = 0.5 * (lo + hi)
        self.size = float(scene_size) if scene_size else float(max(np.linalg.norm(hi - lo), 1e-30))
        reach = float(np.abs(verts.reshape(-1, 3) - self.center).max()) if len(verts) else 0.0
        self.epsilon = max(RAY_EPSILON_REL * self.size,
                           FLOAT32_GUARD_STEPS * reach * float(np.finfo(np.float32).eps))
        self.rays_cast = 0
        self._scene = None
        if len(tris):
            self._scene = rtcore_scene.EmbreeScene()
            v = (tris - self.center).reshape(-1, 3).astype(np.float32)
            f = np.arange(len(v), dtype=np.int32).reshape(-1, 3)
            self._mesh = TriangleMesh(self._scene, v, f)

    # ------------------------------------------------------------------ shadow rays
    def segment_blocked(self, origins: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """True where something lies strictly between ``origins`` and ``targets`` (both (N, 3)).

        The segment is shortened by ``epsilon`` at both ends.
        """
        origins = np.asarray(origins, np.float64)
        u = np.subtract(np.asarray(targets, np.float64), origins)
        length = np.sqrt(np.einsum("ij,ij->i", u, u))
        u *= np.divide(1.0, length, out=np.zeros_like(length), where=length > 0)[:, None]
        o = u * self.epsilon
        o += origins
        length -= 2 * self.epsilon
        return self.ray_blocked(o, u, length)

    def ray_blocked(self, origins: np.ndarray, directions: np.ndarray, tfar=None) -> np.ndarray:
        """True where the ray ``origins + t * directions``, 0 < t < tfar, hits a polygon.

        ``directions`` must be unit vectors; ``tfar`` None means infinity. Rays with tfar <= 0
        are never blocked.
        """
        n = len(origins)
        out = np.zeros(n, bool)
        if self._scene is None or n == 0:
            return out
        self.rays_cast += n
        if tfar is None:
            tfar = np.full(n, 1e30)
        tfar = np.asarray(tfar, np.float64)
        live = tfar > 0
        for s in range(0, n, RAY_CHUNK):
            e = min(s + RAY_CHUNK, n)
            sel = live[s:e]
            if not sel.any():
                continue
            everyone = bool(sel.all())
            oc, dc, tc = origins[s:e], directions[s:e], tfar[s:e]
            if not everyone:
                oc, dc, tc = oc[sel], dc[sel], tc[sel]
            # one pass each into float32 (Embree's boundary), relative to the scene's centre
            o = np.empty(oc.shape, np.float32)
            np.subtract(oc, self.center, out=o, casting="unsafe")
            d = dc.astype(np.float32)
            t = np.minimum(tc, 1e30).astype(np.float32)
            res = np.asarray(self._scene.run(o, d, dists=t, query="OCCLUDED")) != -1
            if res.any():
                res[res] = self._confirm(o[res], d[res], t[res])
            blk = np.zeros(e - s, bool)
            blk[sel] = res
            out[s:e] = blk
        return out

    def _confirm(self, o, d, t, passes=2):
        """Re-check occluded float32 rays, ignoring hits closer than ``epsilon`` to the origin.

        embreex's ``run`` has no tnear: a point closer to a wall than float32 resolves lands on
        (or behind) the wall and the wall is reported at t ~ 0. Such rays are continued from
        just past that hit, at most ``passes`` times. They are rare (137 of 1.4 million
        occluded shadow rays on roomfront): an occlusion query over [0, epsilon] finds them,
        far cheaper than a first-hit query for every occluded ray.
        """
        blocked = np.ones(len(o), bool)
        eps = np.float32(self.epsilon)
        near0 = np.asarray(self._scene.run(o, d, dists=np.full(len(o), eps, np.float32),
                                           query="OCCLUDED")) != -1
        if not near0.any():
            return blocked
        idx = np.nonzero(near0)[0]
        o, d, t = o[idx], d[idx], t[idx]
        for _ in range(passes):
            r = self._scene.run(o, d, output=1)
            th = np.asarray(r["tfar"], np.float32)
            near = (np.asarray(r["primID"]) >= 0) & (th < eps)
            if not near.any():
                break
            # Continue the near-hit rays from just past the hit, pushed off the hit triangle's
            # plane to the side the ray leaves towards: a ray grazing a wall would otherwise stay
            # within float32 resolution of it and hit it again.
            step = th[near] + eps
            ng = np.asarray(r["Ng"], np.float64)[near]
            ngn = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-30)
            side = np.sign(np.einsum("ij,ij->i", ngn, d[near])).astype(np.float32)
            side = np.where(side == 0, np.float32(1), side)
            o2 = o[near] + d[near] * step[:, None] + (ngn * (side * eps)[:, None]).astype(np.float32)
            t2 = t[near] - step
            live = t2 > 0
            sub = np.asarray(self._scene.run(o2[live], d[near][live], dists=t2[live],
                                             query="OCCLUDED")) != -1 if live.any() else np.zeros(0, bool)
            still = np.zeros(int(near.sum()), bool)
            still[live] = sub
            ni = np.nonzero(near)[0]
            blocked[idx[ni[~still]]] = False
            keep = still
            idx, o, d, t = idx[ni[keep]], o2[keep], d[near][keep], t2[keep]
            if not len(idx):
                break
        return blocked

    def sees(self, origins: np.ndarray, targets: np.ndarray, polygons: np.ndarray) -> np.ndarray:
        """True where the first surface met on the way from ``origins`` to ``targets`` (both
        (N, 3); each target lies on polygon ``polygons[i]``) is that polygon, or nothing.

        A shadow test of the open segment would find two coincident polygons (a box face
        flush with another object's face, a decal on a wall) both visible, and their light
        counted twice; a ray meets one of them first, as Cycles' rays do. The ray starts
        ``epsilon`` off the origin and reaches ``epsilon`` past the target; a hit closer to the
        origin than float32 resolves is skipped as in :meth:`ray_blocked`."""
        origins = np.asarray(origins, np.float64)
        u = np.subtract(np.asarray(targets, np.float64), origins)
        length = np.sqrt(np.einsum("ij,ij->i", u, u))
        u *= np.divide(1.0, length, out=np.zeros_like(length), where=length > 0)[:, None]
        n = len(origins)
        out = np.ones(n, bool)
        if self._scene is None or n == 0:
            return out
        self.rays_cast += n
        eps = self.epsilon
        polygons = np.asarray(polygons, np.int64)
        for s in range(0, n, RAY_CHUNK):
            e = min(s + RAY_CHUNK, n)
            o = np.empty((e - s, 3), np.float32)
            np.subtract(origins[s:e] + u[s:e] * eps, self.center, out=o, casting="unsafe")
            d = u[s:e].astype(np.float32)
            t = np.maximum(length[s:e], 0.0).astype(np.float32)      # = (L - eps) + eps
            r = self._scene.run(o, d, dists=t, output=1)
            prim = np.asarray(r["primID"]).astype(np.int64)
            th = np.asarray(r["tfar"], np.float32)
            hit = prim >= 0
            poly = np.where(hit, self.tri_polygon[np.maximum(prim, 0)], -1)
            ok = ~hit | (poly == polygons[s:e])
            # Hits within float32 resolution of the origin: continue from just past them once.
            near = hit & ~ok & (th < np.float32(eps))
            if near.any():
                i = np.nonzero(near)[0]
                step = th[i] + np.float32(eps)
                r2 = self._scene.run(o[i] + d[i] * step[:, None], d[i],
                                     dists=np.maximum(t[i] - step, np.float32(0)), output=1)
                p2 = np.asarray(r2["primID"]).astype(np.int64)
                h2 = p2 >= 0
                ok[i] = ~h2 | (np.where(h2, self.tri_polygon[np.maximum(p2, 0)], -1)
                               == polygons[s:e][i])
            out[s:e] = ok
        return out

    # ------------------------------------------------------------------ primary rays
    def intersect(self, origins: np.ndarray, directions: np.ndarray, tnear=0.0):
        """First hits of rays: (t (N,), polygon (N,) or -1, triangle (N,) or -1, b1, b2).

        ``b1, b2`` are Embree's barycentrics on the hit triangle (weights of its vertices 1 and 2).
        ``t`` is in the units of ``directions`` (unit vectors give metres); misses get t = inf.
        """
        n = len(origins)
        t_out = np.full(n, np.inf)
        tri_out = np.full(n, -1, np.int64)
        b1 = np.zeros(n)
        b2 = np.zeros(n)
        if self._scene is None or n == 0:
            return t_out, tri_out.copy(), tri_out, b1, b2
        self.rays_cast += n
        for s in range(0, n, RAY_CHUNK):
            e = min(s + RAY_CHUNK, n)
            o = (origins[s:e] + directions[s:e] * tnear - self.center).astype(np.float32)
            d = directions[s:e].astype(np.float32)
            r = self._scene.run(o, d, output=1)
            prim = np.asarray(r["primID"]).astype(np.int64)
            hit = prim >= 0
            tri_out[s:e] = prim
            t_out[s:e] = np.where(hit, np.asarray(r["tfar"], np.float64) + tnear, np.inf)
            b1[s:e] = np.asarray(r["u"], np.float64)
            b2[s:e] = np.asarray(r["v"], np.float64)
        poly = np.where(tri_out >= 0, self.tri_polygon[np.maximum(tri_out, 0)], -1)
        return t_out, poly, tri_out, b1, b2

    def refine_hits(self, origins, directions, tri):
        """Recompute hit distances and barycentrics in float64 against the hit triangles.

        Embree works in float32; the local pass wants hit points accurate to float64 so that the
        point lies on its polygon. Returns (t, b1, b2) for rays with ``tri >= 0``.
        """
        v = self.tri_vertices[tri]                 # (N, 3, 3)
        e1 = v[:, 1] - v[:, 0]
        e2 = v[:, 2] - v[:, 0]
        p = np.cross(directions, e2)
        det = np.einsum("ij,ij->i", e1, p)
        det = np.where(np.abs(det) > 0, det, 1e-300)
        s = origins - v[:, 0]
        b1 = np.einsum("ij,ij->i", s, p) / det
        q = np.cross(s, e1)
        b2 = np.einsum("ij,ij->i", directions, q) / det
        t = np.einsum("ij,ij->i", e2, q) / det
        return t, b1, b2
