"""Scenes built in code: boxes, rooms, the Cornell box from its published numbers.

Used by the tests, the benchmarks and the demo (when the shared ``.blend`` files are absent);
not part of the extension's zip. Import it as ``tools.scenes`` with the repository root on
``sys.path``.
"""
from __future__ import annotations

import numpy as np

from core.scene import Camera, Lamps, Scene, Sky


def box_faces(lo, hi, inward=True, subdivide=1):
    """The 6 faces of an axis-aligned box as quads (6 n^2, 4, 3), normals inward or outward."""
    lo = np.asarray(lo, float); hi = np.asarray(hi, float)
    quads = []
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        for side, val in ((0, lo[axis]), (1, hi[axis])):
            g = np.linspace(0, 1, subdivide + 1)
            for i in range(subdivide):
                for j in range(subdivide):
                    q = np.zeros((4, 3))
                    q[:, axis] = val
                    ua = lo[a] + (hi[a] - lo[a]) * np.array([g[i], g[i + 1], g[i + 1], g[i]])
                    ub = lo[b] + (hi[b] - lo[b]) * np.array([g[j], g[j], g[j + 1], g[j + 1]])
                    q[:, a] = ua; q[:, b] = ub
                    # Winding (a, b) gives normal +axis; inward for the low face, flip the high.
                    outward_positive = side == 1
                    if outward_positive == inward:
                        q = q[[0, 3, 2, 1]]
                    quads.append(q)
    return np.array(quads)


def uv_sphere(n_lat=8, n_lon=16, radius=0.5, center=(0.0, 0.0, 0.0)):
    """A UV sphere, outward: polygons (n_lat * n_lon, 4, 3) (quads; the pole rings are
    triangles repeating their last vertex, one shared vertex at each pole), their vertex
    counts (N,) and smooth corner normals (N, 4, 3)."""
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)

    def P(i, j):
        if i in (0, n_lat):
            return np.array([0.0, 0.0, 1.0 if i == 0 else -1.0])
        return np.array([np.sin(th[i]) * np.cos(ph[j % n_lon]),
                         np.sin(th[i]) * np.sin(ph[j % n_lon]), np.cos(th[i])])

    nrms = []
    for i in range(n_lat):
        for j in range(n_lon):
            c = [P(i, j), P(i + 1, j), P(i + 1, j + 1), P(i, j + 1)]
            if i == 0:
                c = [c[0], c[1], c[2], c[2]]
            elif i == n_lat - 1:
                c = [c[0], c[1], c[3], c[3]]
            nrms.append(np.array(c))
    nrms = np.array(nrms)
    nverts = np.where((nrms[:, 2] == nrms[:, 3]).all(axis=1), 3, 4)
    return nrms * radius + np.asarray(center, float), nverts, nrms


def furnace_box(rho=0.5, emission=1.0, subdivide=2, size=1.0, offset=(0, 0, 0)):
    """A closed box (inward faces) with uniform reflectance and uniform emission."""
    q = box_faces(np.zeros(3) + offset, np.full(3, size) + offset, inward=True, subdivide=subdivide)
    return Scene.from_polygons(q, reflectance=rho, emission=emission)


def box_with_emitter(rho=0.5, emission=10.0, size=1.0, subdivide=2):
    """Closed box with uniform rho; only the ceiling's central quad emits (front side)."""
    q = box_faces(np.zeros(3), np.full(3, size), inward=True, subdivide=subdivide)
    cz = q[:, :, 2].mean(axis=1)
    top = np.isclose(cz, size)
    c = q[:, :, :2].mean(axis=1)
    centre = top & (np.abs(c - size / 2).max(axis=1) < size / (2 * subdivide) + 1e-9)
    if not centre.any():
        centre = top
    em = np.where(centre, emission, 0.0)
    return Scene.from_polygons(q, reflectance=rho, emission=em)


def two_rooms(wall_thickness=0.1, emission=10.0, rho=0.6):
    """Two 1 x 1 x 1 rooms side by side along x separated by a solid wall; light in room 0."""
    t = wall_thickness
    r0 = box_faces([0, 0, 0], [1, 1, 1], inward=True)
    r1 = box_faces([1 + t, 0, 0], [2 + t, 1, 1], inward=True)
    q = np.concatenate([r0, r1])
    cz = q[:, :, 2].mean(axis=1)
    cx = q[:, :, 0].mean(axis=1)
    light = np.isclose(cz, 1) & (cx < 1)
    # A smaller emitter in room 0's ceiling, just below it.
    lq = np.array([[[0.4, 0.4, 0.999], [0.4, 0.6, 0.999], [0.6, 0.6, 0.999], [0.6, 0.4, 0.999]]])
    s = Scene.from_polygons(np.concatenate([q, lq]), reflectance=rho,
                            emission=np.concatenate([np.zeros(len(q)), [emission]]),
                            obj=np.concatenate([np.where(cx < 1 + t / 2, 0, 1), [2]]),
                            object_names=["Room0", "Room1", "Light"])
    del light
    return s


# Cornell box (Cornell University's published data, mm -> m, Y-up -> Z-up: (x, y, z) -> (x, -z, y)).
_CB = {
    "floor": [[552.8, 0, 0], [0, 0, 0], [0, 0, 559.2], [549.6, 0, 559.2]],
    "ceiling": [[556.0, 548.8, 0], [556.0, 548.8, 559.2], [0, 548.8, 559.2], [0, 548.8, 0]],
    "back": [[549.6, 0, 559.2], [0, 0, 559.2], [0, 548.8, 559.2], [556.0, 548.8, 559.2]],
    "green": [[0, 0, 559.2], [0, 0, 0], [0, 548.8, 0], [0, 548.8, 559.2]],
    "red": [[552.8, 0, 0], [549.6, 0, 559.2], [556.0, 548.8, 559.2], [556.0, 548.8, 0]],
    "light": [[343.0, 548.3, 227.0], [343.0, 548.3, 332.0], [213.0, 548.3, 332.0], [213.0, 548.3, 227.0]],
    "short": [
        [[130.0, 165.0, 65.0], [82.0, 165.0, 225.0], [240.0, 165.0, 272.0], [290.0, 165.0, 114.0]],
        [[290.0, 0, 114.0], [290.0, 165.0, 114.0], [240.0, 165.0, 272.0], [240.0, 0, 272.0]],
        [[130.0, 0, 65.0], [130.0, 165.0, 65.0], [290.0, 165.0, 114.0], [290.0, 0, 114.0]],
        [[82.0, 0, 225.0], [82.0, 165.0, 225.0], [130.0, 165.0, 65.0], [130.0, 0, 65.0]],
        [[240.0, 0, 272.0], [240.0, 165.0, 272.0], [82.0, 165.0, 225.0], [82.0, 0, 225.0]]],
    "tall": [
        [[423.0, 330.0, 247.0], [265.0, 330.0, 296.0], [314.0, 330.0, 456.0], [472.0, 330.0, 406.0]],
        [[423.0, 0, 247.0], [423.0, 330.0, 247.0], [472.0, 330.0, 406.0], [472.0, 0, 406.0]],
        [[472.0, 0, 406.0], [472.0, 330.0, 406.0], [314.0, 330.0, 456.0], [314.0, 0, 456.0]],
        [[314.0, 0, 456.0], [314.0, 330.0, 456.0], [265.0, 330.0, 296.0], [265.0, 0, 296.0]],
        [[265.0, 0, 296.0], [265.0, 330.0, 296.0], [423.0, 330.0, 247.0], [423.0, 0, 247.0]]],
}
WHITE = (0.725, 0.71, 0.68)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.091)
LIGHT_RADIANCE = (17.0, 12.0, 4.0)


def _to_blender(p):
    p = np.asarray(p, float) / 1000.0
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def cornell_box(width=256, height=256) -> Scene:
    """The Cornell box from Cornell's numbers, with the shared scene's camera and materials.

    The Y-up to Z-up rotation (x, y, z) -> (x, -z, y) mirrors nothing, but the data's faces are
    wound for a left-handed frame; each quad's winding is fixed so its normal faces the box's
    interior (the light faces down).
    """
    groups = []
    for name, rho in (("floor", WHITE), ("ceiling", WHITE), ("back", WHITE), ("red", RED),
                      ("green", GREEN), ("short", WHITE), ("tall", WHITE), ("light", (0.78,) * 3)):
        q = np.asarray(_CB[name], float)
        q = q[None] if q.ndim == 2 else q
        groups.append((name, _to_blender(q), rho))
    verts = np.concatenate([g[1] for g in groups])
    names = [g[0] for g in groups]
    obj = np.concatenate([[i] * len(g[1]) for i, g in enumerate(groups)])
    rho = np.concatenate([[g[2]] * len(g[1]) for g in groups])
    centre = np.array([0.278, -0.28, 0.274])
    # Orient each quad: room surfaces face the centre; block faces face away from their block.
    n = np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0])
    c = verts.mean(axis=1)
    want = centre - c
    for i, g in enumerate(groups):
        if g[0] in ("short", "tall"):
            m = obj == i
            bc = verts[m].reshape(-1, 3).mean(axis=0)
            want[m] = c[m] - bc
            top = np.isclose(c[m][:, 2], verts[m][:, :, 2].max())
            want[np.nonzero(m)[0][top]] = [0, 0, 1]
    flip = np.einsum("ij,ij->i", n, want) < 0
    verts[flip] = verts[flip][:, [0, 3, 2, 1]]
    em = np.zeros((len(verts), 3))
    light = obj == names.index("light")
    em[light] = np.pi * np.asarray(LIGHT_RADIANCE)
    cam = Camera(kind="PERSP", matrix_world=_look_matrix(np.array([0.278, 0.8, 0.273]),
                                                         np.array([0.0, -1.0, 0.0]),
                                                         np.array([0.0, 0.0, 1.0])),
                 width=width, height=height, half_width=12.5 / 35.0, half_height=12.5 / 35.0)
    return Scene.from_polygons(verts, reflectance=rho, emission=em, obj=obj, object_names=names,
                               camera=cam)


def _look_matrix(eye, forward, up):
    f = forward / np.linalg.norm(forward)
    r = np.cross(f, up); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    m = np.eye(4)
    m[:3, 0] = r; m[:3, 1] = u; m[:3, 2] = -f; m[:3, 3] = eye
    return m


def look_at(eye, target, up=(0, 0, 1)):
    """Camera-to-world matrix of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, float)
    return _look_matrix(eye, np.asarray(target, float) - eye, np.asarray(up, float))


def random_scene(rng, n_boxes=3, n_planes=2, n_lamps=1):
    """A small random scene of boxes (closed, outward), open planes (two-sided) and lamps."""
    parts = []
    for _ in range(n_boxes):
        lo = rng.uniform(-1, 1, 3); hi = lo + rng.uniform(0.05, 0.8, 3)
        parts.append(Scene.from_polygons(box_faces(lo, hi, inward=False),
                                         reflectance=rng.uniform(0, 0.95, 3)))
    for _ in range(n_planes):
        c = rng.uniform(-1, 1, 3)
        a = rng.normal(size=3); a /= np.linalg.norm(a)
        b = np.cross(a, rng.normal(size=3)); b /= np.linalg.norm(b)
        s = rng.uniform(0.2, 1.0)
        q = np.array([c - s * a - s * b, c + s * a - s * b, c + s * a + s * b, c - s * a + s * b])
        em = rng.uniform(0, 5) if rng.random() < 0.5 else 0.0
        parts.append(Scene.from_polygons(q[None], reflectance=rng.uniform(0, 0.95, 3), emission=em,
                                         two_sided=True, emits_back=bool(rng.random() < 0.5)))
    sc = Scene.concat(parts)
    lamps = Lamps()
    for _ in range(n_lamps):
        kind = int(rng.integers(0, 3))
        lamps = lamps.add(kind, position=rng.uniform(-1.5, 1.5, 3), direction=rng.normal(size=3),
                          intensity=rng.uniform(0.1, 10, 3), radius=rng.uniform(0, 0.1),
                          angle=rng.uniform(0, 0.1), spot_size=rng.uniform(0.3, 3.0),
                          spot_blend=rng.uniform(0, 1))
    sc.lamps = lamps
    if rng.random() < 0.3:
        sc.sky = Sky(rng.uniform(0, 1, 3))
    return sc
