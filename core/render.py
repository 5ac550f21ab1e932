"""Images from a solution: camera rays through Embree, the local pass at every hit, a box filter.

``render_image(solution, camera, settings)`` shoots ``samples_per_pixel`` stratified camera rays
per pixel (perspective or orthographic, :class:`core.scene.Camera`), finds the first camera-visible
polygon in one Embree batch, refines each hit in float64 against its triangle, shades all hits at
once with :func:`core.local_pass.shade_points`, and averages the samples of a pixel (a box filter
1 pixel wide, as the shared references use). Pixels hold radiance ``B / pi`` (linear, Cycles'
units); rays that escape see the world's radiance.
"""
from __future__ import annotations

import time

import numpy as np

from . import sky as sky_mod
from .local_pass import shade_points
from .settings import LocalPassSettings, check_cancel, report
from .visibility import RayCaster


def camera_rays(camera, u, v):
    """World-space rays for film positions u, v in [0, 1] (u right, v down from the top row).

    Returns origins (N, 3) and unit directions (N, 3).
    """
    x = (2 * u - 1) * camera.half_width + camera.shift_x
    y = (1 - 2 * v) * camera.half_height + camera.shift_y
    M = np.asarray(camera.matrix_world, np.float64)
    R = M[:3, :3]
    R = R / np.linalg.norm(R, axis=0, keepdims=True)
    eye = M[:3, 3]
    if camera.kind == "ORTHO":
        local_o = np.stack([x, y, np.zeros_like(x)], axis=1)
        o = local_o @ R.T + eye
        d = np.broadcast_to(-R[:, 2], o.shape).copy()
        o = o + d * camera.clip_start
    else:
        local_d = np.stack([x, y, -np.ones_like(x)], axis=1)
        d = local_d @ R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(eye, d.shape).copy()
    return o, d


def pixel_samples(width, height, spp, rng, pixels=None):
    """Stratified film samples: u, v (P*spp,) and the pixel index of each sample.

    ``pixels`` restricts sampling to those pixel indices (default: all). Samples are a jittered
    k x k grid (k = ceil(sqrt(spp))), of which the first spp strata are used.
    """
    k = int(np.ceil(np.sqrt(spp)))
    if pixels is None:
        pixels = np.arange(width * height)
    pix = np.repeat(pixels, spp)
    j = np.tile(np.arange(spp), len(pixels))
    sx = (j % k + rng.random(len(j))) / k
    sy = (j // k % k + rng.random(len(j))) / k
    px = pix % width
    py = pix // width
    return (px + sx) / width, (py + sy) / height, pix


class CameraHits:
    """The first hits of camera rays: positions, shading normals, polygons, uv, escaped rays."""

    def merge(self, keep, other):
        """These hits for the samples ``keep`` (mask over all samples) followed by ``other``."""
        out = CameraHits.__new__(CameraHits)
        kh = keep[self.hit]
        out.hit = np.concatenate([self.hit[keep], other.hit])
        out.t = np.concatenate([self.t[kh], other.t])
        out.points = np.concatenate([self.points[kh], other.points])
        out.polygons = np.concatenate([self.polygons[kh], other.polygons])
        out.normals = np.concatenate([self.normals[kh], other.normals])
        out.uv = None if self.uv is None else np.concatenate([self.uv[kh], other.uv])
        return out

    def __init__(self, solution, origins, directions):
        sc = solution.scene
        caster = getattr(solution, "_camera_caster", None)
        if caster is None:
            caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_camera_visible,
                               scene_size=sc.size)
            solution._camera_caster = caster
        t, poly, tri, b1, b2 = caster.intersect(origins, directions)
        hit = poly >= 0
        self.hit = hit
        ti = tri[hit]
        t64, c1, c2 = caster.refine_hits(origins[hit], directions[hit], ti)
        self.t = t64
        self.points = origins[hit] + directions[hit] * t64[:, None]
        self.polygons = poly[hit]
        normal = getattr(solution, "_poly_normals", None)
        if normal is None:
            normal, _ = sc.poly_normals_areas()
            solution._poly_normals = normal
        n = normal[self.polygons]
        facing = np.einsum("ij,ij->i", n, directions[hit]) < 0
        self.normals = np.where(facing[:, None], n, -n)
        self.uv = None
        if sc.poly_uv is not None:
            # Interpolate the polygon's vertex uv on the hit triangle.
            first = ti < caster.n_first
            uvp = sc.poly_uv[self.polygons]
            a = uvp[:, 0]
            b = np.where(first[:, None], uvp[:, 1], uvp[:, 2])
            c = np.where(first[:, None], uvp[:, 2], uvp[:, 3])
            self.uv = a + c1[:, None] * (b - a) + c2[:, None] * (c - a)


#: Samples per pixel where a pixel's first samples see more than one polygon (or the world).
EDGE_SAMPLES = 256


def render_image(solution, camera, settings: LocalPassSettings | None = None, *, progress=None,
                 cancel=None):
    """Render ``camera``'s view: ((H, W, 3) float32 linear radiance, stats).

    Coverage and shading are decoupled: ``samples_per_pixel`` camera rays per pixel find what the
    pixel sees (cheap Embree rays); pixels whose samples disagree (an edge) are resampled with
    :data:`EDGE_SAMPLES` rays. Then the samples of a pixel that hit the same polygon side are
    shaded once, at their mean position (and mean uv), weighted by their share of the pixel -- a
    box filter one pixel wide, as the shared references use. A pixel inside one polygon costs one
    local-pass evaluation; edges are antialiased by all the samples.
    """
    settings = settings or LocalPassSettings()
    t0 = time.perf_counter()
    W, H = int(camera.width), int(camera.height)
    spp = max(int(settings.samples_per_pixel), 1)
    rng = np.random.default_rng(settings.seed + 7919)
    report(progress, "camera rays", 0.0)
    check_cancel(cancel)
    u, v, pix = pixel_samples(W, H, spp, rng)
    o, d = camera_rays(camera, u, v)
    hits = CameraHits(solution, o, d)
    key = _sample_keys(solution, hits, len(u))
    # Edge pixels: their samples do not all share one key.
    kmin = np.full(W * H, np.iinfo(np.int64).max); kmax = np.full(W * H, -2, np.int64)
    np.minimum.at(kmin, pix, key); np.maximum.at(kmax, pix, key)
    edge = np.nonzero(kmin != kmax)[0]
    weight = np.full(len(u), 1.0 / spp)
    if len(edge) and EDGE_SAMPLES > spp:
        check_cancel(cancel)
        keep = ~np.isin(pix, edge)
        u2, v2, pix2 = pixel_samples(W, H, EDGE_SAMPLES, rng, edge)
        o2, d2 = camera_rays(camera, u2, v2)
        hits2 = CameraHits(solution, o2, d2)
        key2 = _sample_keys(solution, hits2, len(u2))
        hits = hits.merge(keep, hits2)
        d = np.concatenate([d[keep], d2]); pix = np.concatenate([pix[keep], pix2])
        key = np.concatenate([key[keep], key2])
        weight = np.concatenate([weight[keep], np.full(len(u2), 1.0 / EDGE_SAMPLES)])
    t_cam = time.perf_counter() - t0
    img = np.zeros((W * H, 3))
    miss = ~hits.hit
    if miss.any():
        L = sky_mod.radiance(solution.scene.sky, d[miss]) * weight[miss, None]
        for c in range(3):
            img[:, c] += np.bincount(pix[miss], weights=L[:, c], minlength=W * H)
    hp = pix[hits.hit]
    hw = weight[hits.hit]
    gkey = hp * np.int64(2 * (solution.scene.n_polygons + 1)) + key[hits.hit]
    uk, first, grp = np.unique(gkey, return_index=True, return_inverse=True)
    G = len(uk)
    wsum = np.bincount(grp, weights=hw, minlength=G)

    def mean(a):
        return np.stack([np.bincount(grp, weights=a[:, c] * hw, minlength=G)
                         for c in range(a.shape[1])], 1) / wsum[:, None]

    gp = mean(hits.points)
    gn = hits.normals[first]
    gpoly = hits.polygons[first]
    guv = mean(hits.uv) if hits.uv is not None else None
    res = shade_points(solution, gp, gn, gpoly, settings, uv=guv, progress=progress,
                       cancel=cancel)
    rad = res.radiosity / np.pi * wsum[:, None]
    for c in range(3):
        img[:, c] += np.bincount(hp[first], weights=rad[:, c], minlength=W * H)
    stats = dict(res.stats)
    stats.update(width=W, height=H, samples_per_pixel=spp, edge_pixels=int(len(edge)),
                 camera_rays=int(len(pix)), shading_points=int(G),
                 shadow_rays_per_pixel=res.stats["shadow_rays"] / (W * H),
                 links_per_pixel=res.stats["pairs"] / (W * H),
                 seconds_camera=t_cam, seconds_shade=res.stats["seconds"],
                 seconds=time.perf_counter() - t0)
    return img.reshape(H, W, 3).astype(np.float32), stats


def _sample_keys(solution, hits, n):
    """Per camera sample: -1 for the world, else 2 * polygon + (1 if its back side is seen)."""
    key = np.full(n, -1, np.int64)
    back = np.einsum("ij,ij->i", hits.normals, solution._poly_normals[hits.polygons]) < 0
    key[hits.hit] = 2 * hits.polygons + back
    return key
