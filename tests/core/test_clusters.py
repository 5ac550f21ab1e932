"""Clusters seen from a direction (core.clusters): the quadratic clamped cosine, projected area
and projected radiosity, and what they change in a solve. Tolerances are stated per test."""
import numpy as np
import pytest

from core import solver
from core.clusters import ProjectedRadiosity, normal_moments
from core.form_factors import cluster_cosine, clamped_cosine_series
from core.hierarchy import CLUSTER, ELEMENT, LAMP, Hierarchy, Sides
from core.local_pass import LocalPass
from core.scene import Lamps, Scene
from core.settings import SolverSettings
from core.visibility import RayCaster


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_the_quadratic_clamped_cosine_is_exact_face_on_and_behind_and_keeps_the_mean():
    rng = np.random.default_rng(0)
    n = unit(rng.normal(size=(1000, 3)))
    w = unit(rng.normal(size=(1000, 3)))
    x = np.einsum("ij,ij->i", n, w)
    q = np.einsum("ij,ij->i", clamped_cosine_series(w), normal_moments(n))
    np.testing.assert_allclose(q, 1 / 8 + x / 2 + 3 / 8 * x * x, atol=1e-12)
    # exact face-on and behind
    np.testing.assert_allclose(np.einsum("ij,ij->i", clamped_cosine_series(n), normal_moments(n)),
                               1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", clamped_cosine_series(-n), normal_moments(n)),
                               0.0, atol=1e-12)
    # isotropic contents (200k random normals) show a quarter of their area every way (the
    # sampling error of the moments is ~1e-3)
    iso = normal_moments(unit(rng.normal(size=(200000, 3)))).mean(axis=0)
    k = clamped_cosine_series(w) @ iso
    assert np.abs(k - 0.25).max() < 5e-3, np.abs(k - 0.25).max()


@pytest.mark.parametrize("name, normals, first_over_second", [
    ("flat one-sided patch", [[0, 0, 1]], 2.9),
    ("two-sided patch", [[0, 0, 1], [0, 0, -1]], 3.1),
    ("floor and wall (an L)", [[0, 0, 1], [1, 0, 0]], 2.3),
])
def test_second_order_projected_area_is_closer_than_the_first(name, normals, first_over_second):
    """Exact projected area per unit area, ``mean_i max(n_i . w, 0)`` over equal-area faces,
    against the first-order model (mean normal) and the second (normal moments), over 4,000
    random directions: the second order's RMS error is below the first's by the stated factor
    (measured 3.0, 3.2, 2.4) and below 0.05 of the area. A two-sided patch face-on shows
    exactly half its (two-sided) area; the first order saw a quarter whatever its
    orientation."""
    rng = np.random.default_rng(1)
    w = unit(rng.normal(size=(4000, 3)))
    N = np.asarray(normals, float)
    exact = np.maximum(w @ N.T, 0.0).mean(axis=1)
    M = np.tile(normal_moments(N).mean(axis=0), (len(w), 1))
    e1 = np.sqrt(np.mean((cluster_cosine(M[:, 1:4], w) - exact) ** 2))
    e2 = np.sqrt(np.mean((cluster_cosine(None, w, M) - exact) ** 2))
    assert e2 * first_over_second < e1, (name, e1, e2)
    assert e2 < 0.05, (name, e2)
    if name.startswith("two-sided"):
        z = np.array([[0.0, 0.0, 1.0]])
        np.testing.assert_allclose(cluster_cosine(None, z, M[:1]), 0.5, atol=1e-12)
        np.testing.assert_allclose(cluster_cosine(M[:1, 1:4], z), 0.25, atol=1e-12)


def test_projected_radiosity_of_a_sheet_lit_on_one_side():
    """A two-sided sheet of 4 quads, front sides at radiosity 1, backs at 0: as one cluster it
    shows the front's radiosity towards the front (exactly: the quadratic is exact face-on and
    behind), the back's towards the back, and its mean edge-on."""
    q = np.array([[[x, y, 0], [x + 1, y, 0], [x + 1, y + 1, 0], [x, y + 1, 0]]
                  for x in (0, 1) for y in (0, 1)], float)
    sc = Scene.from_polygons(q, two_sided=True)
    h = Hierarchy(sc, Sides(sc))
    nd = h.nodes
    assert nd.kind[h.root] == CLUSTER
    B = np.zeros((nd.n, 3))
    B[h.side_root[~h.sides.is_back]] = 1.0
    B[h.root] = 0.5
    w = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], unit([1.0, 0, 1])])
    pr = ProjectedRadiosity(h.projection, np.full(4, h.root), w)(B)
    np.testing.assert_allclose(pr[:3, 0], [1.0, 0.0, 0.5], atol=1e-12)
    # at 45 degrees: q(c) / (q(c) + q(-c)) with c = cos 45
    c = np.sqrt(0.5)
    qq = lambda x: 1 / 8 + x / 2 + 3 / 8 * x * x  # noqa: E731
    np.testing.assert_allclose(pr[3], qq(c) / (qq(c) + qq(-c)), atol=1e-12)


def _panel_scene(z_receiver):
    """A point lamp 1 m above a two-sided 6 x 6 m sheet of 8 x 8 quads (rho 0.8), a 2 x 2 m
    one-sided receiver facing down at height ``z_receiver`` above it and a 2 x 2 m floor facing
    up 4 m below it, which nothing lit can see."""
    xs = np.linspace(-3, 3, 9)
    sheet = np.array([[[xs[i], xs[j], 1], [xs[i + 1], xs[j], 1], [xs[i + 1], xs[j + 1], 1],
                       [xs[i], xs[j + 1], 1]] for i in range(8) for j in range(8)], float)
    z = z_receiver
    recv = np.array([[[-1, -1, z], [-1, 1, z], [1, 1, z], [1, -1, z]]], float)
    floor = np.array([[[-1, -1, -3], [1, -1, -3], [1, 1, -3], [-1, 1, -3]]], float)
    q = np.concatenate([recv, floor, sheet])
    two = np.r_[False, False, np.ones(len(sheet), bool)]
    return Scene.from_polygons(q, reflectance=0.8, two_sided=two,
                               lamps=Lamps().add(0, position=(0, 0, 2), intensity=100.0))


def test_a_cluster_sends_the_radiosity_of_the_faces_it_shows():
    """The sheet above is lit on its top only. Solved coarsely (refine tolerance 2e-3), the
    receiver 8 m above gets the sheet's light through cluster links. Its irradiance from
    surfaces (its lamp links taken out) must be within 10 % of a gather of the solution's own
    leaf radiosities along 4,096 cosine-distributed rays per receiving leaf: the clusters'
    projected area and projected radiosity carry the light of the faces they show. With the
    first-order area and the clusters' mean radiosity it was 20 % low (0.80). The floor below,
    which sees only the sheet's dark underside, must get nothing (below 1e-3 of the sheet
    top's irradiance): the lit top's light must not be sent downwards."""
    sc = _panel_scene(9.0)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-3))
    h = sol.hierarchy; nd = h.nodes; n = nd.n; sd = h.sides; L = sol.links
    leaf = np.nonzero((nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0))[0]
    pol = sd.polygon[nd.side[leaf]]
    rl = leaf[pol == 0]
    lp = LocalPass(sol)
    lo, ll = lp.chain_links(rl)
    src = L.src[ll]
    assert (nd.kind[src] == CLUSTER).sum() >= 10, np.bincount(nd.kind[src])
    lamp = nd.kind[src] == LAMP
    H = sol.H_down[rl, 0] - np.bincount(lo[lamp], weights=(L.F * L.V)[ll[lamp]]
                                        * sol.B[src[lamp], 0], minlength=len(rl))
    # gather
    rng = np.random.default_rng(0)
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow, scene_size=sc.size)
    R = 4096
    x = np.repeat(nd.centroid[rl], R, axis=0)
    u1, u2 = rng.random(len(x)), rng.random(len(x))
    r, ph = np.sqrt(u1), 2 * np.pi * u2
    d = np.stack([r * np.cos(ph), r * np.sin(ph), -np.sqrt(1 - u1)], axis=1)
    t, poly, _, _, _ = caster.intersect(x + np.array([0, 0, -caster.epsilon]), d)
    hit = np.nonzero(poly >= 0)[0]
    side, lf = lp.locate(x[hit] + t[hit, None] * d[hit], -d[hit], poly[hit])
    faces = (lf >= 0) & (np.einsum("ij,ij->i", sd.normal[np.maximum(side, 0)], -d[hit]) > 0)
    Bh = np.zeros(len(x))
    Bh[hit[faces]] = sol.B[lf[faces], 0]
    gather = Bh.reshape(len(rl), R).mean(axis=1)
    A = nd.area[rl]
    ratio = (A * H).sum() / (A * gather).sum()
    print(f"surface irradiance over the gather: {ratio:.3f}")
    assert abs(ratio - 1) < 0.10, ratio
    # the floor under the sheet
    fl = leaf[pol == 1]
    top = leaf[(pol >= 2) & ~sd.is_back[nd.side[leaf]]]
    H_top = (nd.area[top] * sol.H_down[top, 0]).sum() / nd.area[top].sum()
    H_floor = (nd.area[fl] * sol.H_down[fl, 0]).sum() / nd.area[fl].sum()
    assert H_floor < 1e-3 * H_top, (H_floor, H_top)
