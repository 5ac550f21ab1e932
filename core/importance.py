"""View importance: how much each element of the hierarchy matters to one camera's image.

Smits, Arvo & Salesin 1992 ("An importance-driven radiosity algorithm") refine where the *image*
would change, not where the scene's power would. The image's mean radiosity is a linear
measurement of the solution, ``M = sum_r A_r W_r B_r``, with ``W_r`` the share of the film that
sees element r per unit of its area (``sum_r A_r W_r`` = share of film samples that hit a surface).
Its adjoint, the importance ``Y``, solves the radiosity equation with ``W`` as emission and the
reflectance at the *source*:

    Y_s = W_s + sum_r F_sr rho_r Y_r

(derivation: ``M = w^T (I - K)^-1 E = y^T E`` with ``K_rs = rho_r F_rs``, ``y = A Y`` and
reciprocity ``A_r F_rs = A_s F_sr``). A link r <- s with form-factor uncertainty ``dF`` changes the
image by ``rho_r B_s dF A_r Y_r``, which is what the refinement oracle weighs against a share of
``M`` (:mod:`core.solver`). ``Y`` of a receiver node is the area-weighted mean of its leaves'.

This module measures the direct term ``W`` from film samples traced through the scene's camera;
the solver computes the gathered term from the links it has.

A scene whose ground plane is 220 m wide around a 10 m room (the shared classroom) is where this
matters: power-relative thresholds spend everything on the sunlit ground outside the window.
"""
from __future__ import annotations

import numpy as np

from .camera import camera_frame, camera_rays
from .geometry import inverse_parametric

#: Film samples traced to measure the direct importance (a jittered grid with the film's aspect).
IMPORTANCE_SAMPLES = 1 << 16


class ViewImportance:
    """Film samples of one camera located on the polygon sides they see.

    Attributes: ``side``, ``s``, ``t`` (H,) of the samples that hit a side; ``n_film`` the number
    of film samples (hits and misses); ``effective_area`` the area the image is spread over,
    ``(sum W A)^2 / sum W^2 A`` (the seen area for a uniformly seen surface; a far ground seen at
    grazing angles through a window, whose samples each cover a large footprint, adds little).
    """

    def __init__(self, hierarchy, camera, caster, rng, samples=IMPORTANCE_SAMPLES):
        W, H = max(int(camera.width), 1), max(int(camera.height), 1)
        ny = max(1, int(round(np.sqrt(samples * H / W))))
        nx = max(1, int(round(samples / ny)))
        u = ((np.arange(nx)[None, :] + rng.random((ny, nx))) / nx).ravel()
        v = ((np.arange(ny)[:, None] + rng.random((ny, nx))) / ny).ravel()
        o, d = camera_rays(camera, u, v)
        t, poly, _, _, _ = caster.intersect(o, d)
        sides = hierarchy.sides
        hit = np.nonzero(poly >= 0)[0]
        side = sides.side_for(poly[hit], -d[hit])
        ok = side >= 0
        hit, side = hit[ok], side[ok]
        p = o[hit] + t[hit, None] * d[hit]
        s, tt = inverse_parametric(sides.verts[side], sides.nverts[side], p)
        self.side, self.s, self.t = side, s, tt
        self.n_film = nx * ny
        # Footprint of each sample on its surface: film cell solid angle (perspective) or film
        # cell area (orthographic), divided by the cosine at the surface.
        cell = (2 * camera.half_width / nx) * (2 * camera.half_height / ny)
        cos_s = np.abs(np.einsum("ij,ij->i", sides.normal[side], d[hit]))
        cos_s = np.maximum(cos_s, 1e-3)
        if camera.kind == "ORTHO":
            foot = cell / cos_s
        else:
            R, _ = camera_frame(camera)
            cos_a = np.abs(d[hit] @ R[:, 2])
            foot = t[hit] ** 2 * cell * cos_a ** 3 / cos_s
        foot = foot[np.isfinite(foot) & (foot > 0)]
        self.effective_area = float(len(foot) ** 2 / np.sum(1.0 / foot)) if len(foot) else 0.0

    @property
    def hit_share(self):
        return len(self.side) / max(self.n_film, 1)

    def locate(self, hierarchy):
        """Current leaf of every sample (the hierarchy grows during refinement)."""
        return hierarchy.locate(self.side, self.s, self.t)

    def direct(self, hierarchy):
        """Direct importance ``W`` (n_nodes,): film share per unit area of every element and
        cluster (a node counts the samples of all its descendants)."""
        nd = hierarchy.nodes
        n = nd.n
        node = self.locate(hierarchy)
        cnt = np.zeros(n)
        while len(node):
            cnt += np.bincount(node, minlength=n)
            node = nd.parent[node]
            node = node[node >= 0]
        return self._density(cnt, nd.area[:n])

    def direct_of_new_leaves(self, hierarchy, new):
        """``W`` of freshly created leaf elements ``new`` (their samples are relocated)."""
        nd = hierarchy.nodes
        leaf = self.locate(hierarchy)
        cnt = np.bincount(leaf, minlength=nd.n)[new].astype(np.float64)
        return self._density(cnt, nd.area[new])

    def _density(self, cnt, area):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(area > 0, cnt / (self.n_film * np.where(area > 0, area, 1.0)), 0.0)
