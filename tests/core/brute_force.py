"""A brute-force radiosity reference for tests: every pair of a fine uniform mesh, many rays.

Independent of the hierarchy: each polygon is split into n x n sub-quads (or 4^k sub-triangles),
all pairs get an element-to-element form factor (core.form_factors, high order) and a visibility
from stratified rays, and the linear system (I - rho F V) B = E is solved directly.
"""
from pathlib import Path

import numpy as np

from core import form_factors as ff
from core.geometry import polygon_normals_areas
from core.hierarchy import Hierarchy, Sides
from core.sampling import points_on_polygons, shuffled, stratified_2d
from core.visibility import RayCaster

#: Element pairs per chunk (bounds the reference's memory).
CHUNK = 1 << 20


def uniform_mesh(scene, levels):
    """Split every side into 4**levels elements with the hierarchy's own quadtree rule."""
    sides = Sides(scene)
    h = Hierarchy(scene, sides)
    cur = h.side_root.copy()
    for _ in range(levels):
        h.split_elements(cur)
        kids, _ = h.children(cur)
        cur = kids
    nd = h.nodes
    return sides, nd.verts[cur].copy(), nd.nverts[cur].copy(), nd.side[cur].copy()


def solve_brute_force(scene, levels=2, rays=16, seed=0, order=4):
    """Per-side mean radiosity (S, 3) of the brute-force solution."""
    sides, verts, nverts, side = uniform_mesh(scene, levels)
    n = len(verts)
    normal, area = polygon_normals_areas(verts, nverts)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i = i.ravel(); j = j.ravel()
    keep = sides.polygon[side[i]] != sides.polygon[side[j]]
    i, j = i[keep], j[keep]
    caster = RayCaster(scene.poly_vertices, scene.poly_nverts, scene.poly_casts_shadow)
    rng = np.random.default_rng(seed)
    k = int(np.sqrt(rays))
    R = k * k
    keep_i, keep_j, FV = [], [], []
    # In chunks of pairs: a 256-element-per-polygon Cornell box has 16M of them.
    for c0 in range(0, len(i), CHUNK):
        ci, cj = i[c0:c0 + CHUNK], j[c0:c0 + CHUNK]
        F, _ = ff.element_to_element(verts[ci], nverts[ci], verts[cj], nverts[cj],
                                     recv_normals=normal[ci], src_normals=normal[cj], order=order)
        m = F > 0
        ci, cj, F = ci[m], cj[m], F[m]
        u, v = stratified_2d(rng, len(ci), k)
        a, b = shuffled(rng, *stratified_2d(rng, len(ci), k))
        ri = np.repeat(ci, R); rj = np.repeat(cj, R)
        p0 = points_on_polygons(verts[ri], nverts[ri], u.ravel(), v.ravel())
        q0 = points_on_polygons(verts[rj], nverts[rj], a.ravel(), b.ravel())
        # V is the unblocked share of the transfer, V = int int K v / int int K with the
        # point-to-point kernel K = cos cos / r^2 (0 for pairs behind either end): the factor
        # the unoccluded F is multiplied by. (Counting the rays uniformly instead is biased low
        # where a pair is partly hidden: long grazing paths are blocked more often.)
        dv = q0 - p0
        r2 = np.maximum(np.einsum("ij,ij->i", dv, dv), 1e-300)
        cos_r = np.maximum(np.einsum("ij,ij->i", normal[ri], dv), 0.0)
        cos_s = np.maximum(-np.einsum("ij,ij->i", normal[rj], dv), 0.0)
        kern = (cos_r * cos_s / (r2 * r2)).reshape(-1, R)
        p = p0 + normal[ri] * caster.epsilon
        q = q0 + normal[rj] * caster.epsilon
        open_ = ~caster.segment_blocked(p, q).reshape(-1, R)
        kw = kern.sum(axis=1)
        V = np.where(kw > 0, (kern * open_).sum(axis=1) / np.where(kw > 0, kw, 1.0), 0.0)
        keep_i.append(ci); keep_j.append(cj); FV.append(F * V)
    i, j, FV = np.concatenate(keep_i), np.concatenate(keep_j), np.concatenate(FV)
    rho = sides.rho[side]
    E = sides.emission[side]
    B = np.zeros((n, 3))
    for c in range(3):
        K = np.zeros((n, n))
        np.add.at(K, (i, j), FV)
        A = np.eye(n) - rho[:, c][:, None] * K
        B[:, c] = np.linalg.solve(A, E[:, c])
    S = len(sides)
    w = np.bincount(side, weights=area, minlength=S)
    mean = np.stack([np.bincount(side, weights=area * B[:, c], minlength=S) for c in range(3)], 1)
    return mean / np.maximum(w, 1e-300)[:, None], sides


# ------------------------------------------------------------------ the stored Cornell reference
#: The 256-element-per-polygon reference of the code-built Cornell box takes ~3 min and 2 GB,
#: too long to recompute on every test run: it is stored (32 x 3 numbers) with the fingerprint
#: of the scene and the parameters it was computed from. Regenerate (and commit the file) with
#:     .venv/py311/bin/python -m tests.core.brute_force
CORNELL_REFERENCE = Path(__file__).parent / "data" / "cornell_box_brute_force.npz"
CORNELL_PARAMS = dict(levels=4, rays=4, seed=3, order=2)


def scene_fingerprint(scene):
    """SHA-256 of what the radiosity depends on: geometry, reflectance, emission, flags."""
    import hashlib
    h = hashlib.sha256()
    for a in (scene.poly_vertices, scene.poly_nverts, scene.poly_reflectance, scene.poly_emission,
              scene.poly_emits_back, scene.poly_two_sided, scene.poly_casts_shadow):
        a = np.asarray(a)
        h.update(np.round(a, 12).tobytes() if a.dtype.kind == "f" else a.astype(np.int64).tobytes())
    return h.hexdigest()


def cornell_reference():
    """(per-side mean radiosity (S, 3), sides) of the stored reference; raises if it was made
    from another scene or other parameters than ``tools.scenes.cornell_box()`` and
    :data:`CORNELL_PARAMS` now give."""
    from tools import scenes
    sc = scenes.cornell_box()
    with np.load(CORNELL_REFERENCE) as z:
        B, fp, params = z["B"], str(z["fingerprint"]), str(z["params"])
    if fp != scene_fingerprint(sc) or params != repr(sorted(CORNELL_PARAMS.items())):
        raise AssertionError(f"{CORNELL_REFERENCE.name} was made from another Cornell box or other "
                             f"parameters: regenerate it with python -m tests.core.brute_force")
    return B, Sides(sc)


def _write_cornell_reference():
    import time
    from tools import scenes
    sc = scenes.cornell_box()
    t = time.perf_counter()
    B, _ = solve_brute_force(sc, **CORNELL_PARAMS)
    CORNELL_REFERENCE.parent.mkdir(exist_ok=True)
    np.savez(CORNELL_REFERENCE, B=B, fingerprint=scene_fingerprint(sc),
             params=repr(sorted(CORNELL_PARAMS.items())))
    print(f"wrote {CORNELL_REFERENCE} in {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    _write_cornell_reference()
