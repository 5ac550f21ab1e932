"""core.bake: UV rasterisation (exact texel counts, conservative coverage, one triangle per
texel), texel points on the surface, analytic lightmap values under a point lamp (methods B and
C, with a hard shadow), textures, gutter dilation, progress and cancel. No bpy."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from core import bake, solver
from core.scene import Lamps, Scene, SceneError
from core.settings import Cancelled, LocalPassSettings, SolverSettings
from tools import scenes

LAMP = np.array([0.2, 0.1, 1.0])
INTENSITY = 5.0
RHO = 0.6
ISLAND = (0.1, 0.9)                  # the floor's UV island: [0.1, 0.9]^2
FLOOR = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
TRIS = [[0, 1, 2], [0, 2, 3]]


def floor_uv(p):
    """Lightmap UV of floor points (..., 3): x, y in [-1, 1] -> [0.1, 0.9]."""
    a, b = ISLAND
    return a + (np.asarray(p)[..., :2] + 1.0) / 2.0 * (b - a)


def uv_to_floor(uv):
    a, b = ISLAND
    xy = (np.asarray(uv) - a) / (b - a) * 2.0 - 1.0
    return np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1)


def texel_centres_uv(R):
    col, row = np.meshgrid(np.arange(R), np.arange(R))
    return np.stack([(col + 0.5) / R, 1.0 - (row + 0.5) / R], axis=-1)      # (R, R, 2)


def point_lamp_radiance(p):
    """rho E / pi with E = I cos(theta) / d^2 = I h / d^3 on the floor z = 0."""
    d = LAMP - np.asarray(p)
    dist = np.linalg.norm(d, axis=-1)
    return RHO * INTENSITY * d[..., 2] / dist ** 3 / np.pi


@pytest.fixture(scope="module")
def floor_solution():
    # a floor alone: no interreflection, so B = rho E exactly; plus a black, one-sided blocker
    # (reflects nothing, casts a hard shadow of the point lamp) over the floor's -x half
    blocker = np.array([[-0.6, -0.3, 0.5], [-0.2, -0.3, 0.5], [-0.2, 0.3, 0.5], [-0.6, 0.3, 0.5]])
    sc = Scene.from_polygons(np.stack([FLOOR, blocker]), reflectance=np.array([RHO, 0.0]),
                             lamps=Lamps().add(0, position=LAMP, intensity=INTENSITY))
    return solver.solve(sc, SolverSettings())


@pytest.fixture(scope="module")
def open_floor_solution():
    """The floor and the lamp alone: every texel is lit."""
    sc = Scene.from_polygons(FLOOR[None], reflectance=RHO,
                             lamps=Lamps().add(0, position=LAMP, intensity=INTENSITY))
    return solver.solve(sc, SolverSettings())


def floor_mesh():
    tri_pos = FLOOR[TRIS]
    return floor_uv(tri_pos), tri_pos, np.tile([0.0, 0.0, 1.0], (2, 3, 1)), np.zeros(2, np.int64)


def shadowed(p):
    """Floor points whose segment to the lamp crosses the blocker (z = 0.5), and a band of
    half a texel-size around its shadow's outline (excluded from exact comparisons)."""
    t = 0.5 / LAMP[2]
    q = p + t * (LAMP - p)          # where the segment crosses z = 0.5
    inside = (q[..., 0] > -0.6) & (q[..., 0] < -0.2) & (q[..., 1] > -0.3) & (q[..., 1] < 0.3)
    m = 0.05
    near = ((q[..., 0] > -0.6 - m) & (q[..., 0] < -0.2 + m) & (q[..., 1] > -0.3 - m)
            & (q[..., 1] < 0.3 + m)) & ~((q[..., 0] > -0.6 + m) & (q[..., 0] < -0.2 - m)
                                         & (q[..., 1] > -0.3 + m) & (q[..., 1] < 0.3 - m))
    return inside, near


# ------------------------------------------------------------------------------ rasterising
def test_two_triangle_square_covers_exact_texel_count():
    R = 37
    a, b = 0.123, 0.871
    sq = np.array([[a, a], [b, a], [b, b], [a, b]])
    uv = sq[TRIS]
    centres = ((np.arange(R) + 0.5) / R)
    n_c = int(((centres >= a) & (centres <= b)).sum())
    t = bake.rasterize_uv(uv, R, conservative=False)
    assert len(t.index) == n_c ** 2 == len(np.unique(t.index))
    assert not t.conservative.any()
    # each triangle takes the centres on its side of the diagonal; the diagonal goes to one
    u = (t.cols + 0.5) / R
    v = 1.0 - (t.rows + 0.5) / R
    below = (u - a) > (v - a) + 1e-12           # triangle 0 is (a,a) (b,a) (b,b): below u = v
    above = (u - a) < (v - a) - 1e-12
    assert np.all(t.triangle[below] == 0) and np.all(t.triangle[above] == 1)
    # conservative: every texel whose square overlaps the open square (a, b)^2
    lo, hi = int(np.floor(a * R)), int(np.ceil(b * R)) - 1
    tc = bake.rasterize_uv(uv, R)
    assert len(tc.index) == (hi - lo + 1) ** 2
    assert tc.conservative.sum() == (hi - lo + 1) ** 2 - n_c ** 2
    assert set(t.index) <= set(tc.index)
    cov = tc.coverage
    assert cov[lo:hi + 1][:, lo:hi + 1].all() and cov.sum() == (hi - lo + 1) ** 2


def test_rasterising_matches_brute_force_on_random_triangles():
    rng = np.random.default_rng(11)
    R = 48
    uv = rng.uniform(-0.05, 1.05, (40, 3, 2))
    uv[::5] *= 0.05                              # a few tiny triangles
    uv[1] = [[0.2, 0.2], [0.6, 0.6], [0.4, 0.4]]   # degenerate: covers nothing
    t = bake.rasterize_uv(uv, R, conservative=False)
    c = texel_centres_uv(R).reshape(-1, 2)
    # brute force: point in triangle by signs of the three edge functions, every triangle
    A, B, C = uv[:, 0], uv[:, 1], uv[:, 2]

    def edge(P, Q, x):
        return ((Q[:, 0] - P[:, 0])[None] * (x[:, 1:2] - P[:, 1][None])
                - (Q[:, 1] - P[:, 1])[None] * (x[:, 0:1] - P[:, 0][None]))
    e = np.stack([edge(A, B, c), edge(B, C, c), edge(C, A, c)])        # (3, R*R, T)
    inside = ((e >= 0).all(0) | (e <= 0).all(0)) & (np.abs(e).sum(0) > 0)
    inside[:, 1] = False
    expect = np.nonzero(inside.any(axis=1))[0]
    np.testing.assert_array_equal(t.index, expect)
    assert inside[t.index, t.triangle].all()          # the chosen triangle does contain it
    # conservative coverage: a superset, and every texel with a sample of a dense 4 x 4 grid in
    # a triangle is in it; no texel is further than half a diagonal from its triangle
    tc = bake.rasterize_uv(uv, R)
    assert set(expect) <= set(tc.index)
    k = 4                                        # k x k samples per texel
    pts = (np.stack(np.meshgrid(np.arange(R * k), np.arange(R * k)), -1).reshape(-1, 2)
           + 0.5) / (R * k)
    pu = np.stack([pts[:, 0], 1.0 - pts[:, 1]], 1)
    e = np.stack([edge(A, B, pu), edge(B, C, pu), edge(C, A, pu)])
    ins = (((e > 0).all(0) | (e < 0).all(0))).any(axis=1)
    tex_of = (pts[:, 1] * R).astype(int) * R + (pts[:, 0] * R).astype(int)
    assert set(np.unique(tex_of[ins])) <= set(tc.index)
    # points of conservative texels lie on their triangle's boundary, within 0.71 texels
    cons = tc.conservative
    q = np.einsum("ki,kij->kj", tc.bary[cons], uv[tc.triangle[cons]])
    centre = texel_centres_uv(R).reshape(-1, 2)[tc.index[cons]]
    assert np.all(np.linalg.norm((q - centre) * R, axis=1) <= np.sqrt(0.5) + 1e-9)
    assert np.all(tc.bary >= 0) and np.allclose(tc.bary.sum(axis=1), 1.0)


def edge_depth(tri, q):
    """Brute force: signed distance (> 0 inside) of points q (N, 2) from the nearest edge line
    of one counter-clockwise triangle (3, 2)."""
    d = []
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        e = b - a
        d.append((e[0] * (q[:, 1] - a[1]) - e[1] * (q[:, 0] - a[0])) / np.hypot(*e))
    return np.min(d, axis=0)


def test_overlapping_triangles_one_per_texel_deepest_or_lowest():
    R = 16
    big = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    t = bake.rasterize_uv(np.array([big, big]), R, conservative=False)
    assert len(t.index) == R * (R + 1) // 2 and np.all(t.triangle == 0)   # tie: lowest index
    # two triangles overlapping in a band: each texel of the overlap goes to the triangle its
    # centre is deeper in (distance to the nearest edge, brute force here)
    other = np.array([[0.3, 0.1], [1.0, 0.6], [0.3, 0.9]])
    t = bake.rasterize_uv(np.array([big, other]), R, conservative=False)
    assert len(t.index) == len(np.unique(t.index))
    q = texel_centres_uv(R).reshape(-1, 2)[t.index]
    db, do = edge_depth(big, q), edge_depth(other, q)
    both = (db > 1e-9) & (do > 1e-9)
    assert both.sum() > 10
    np.testing.assert_array_equal(t.triangle[both], np.where(do[both] > db[both], 1, 0))
    assert (t.triangle[both] == 0).any() and (t.triangle[both] == 1).any()


def test_overlapping_uvs_are_counted_shared_edges_are_not():
    R = 16
    big = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    other = np.array([[0.3, 0.1], [1.0, 0.6], [0.3, 0.9]])
    # the count is the texels whose centre lies OVERLAP_DEPTH texels deep in both (brute force)
    q = texel_centres_uv(R).reshape(-1, 2)
    deep = bake.OVERLAP_DEPTH / R
    want = int(((edge_depth(big, q) >= deep) & (edge_depth(other, q) >= deep)).sum())
    assert want > 10
    assert bake.rasterize_uv(np.array([big, other]), R).overlapping == want
    # a square's two triangles share the diagonal, and texel centres on it: no overlap
    sq = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    assert bake.rasterize_uv(sq[TRIS], R).overlapping == 0
    assert bake.rasterize_uv(sq[TRIS], 15, conservative=False).overlapping == 0


def test_bad_input_is_a_scene_error(floor_solution):
    uv, pos, nrm, poly = floor_mesh()
    with pytest.raises(SceneError):
        bake.rasterize_uv(uv, 0)
    with pytest.raises(SceneError, match="disagree"):
        bake.bake_lightmap(floor_solution, uv[:1], pos, nrm, poly, 8, LocalPassSettings())
    with pytest.raises(SceneError, match="margin"):
        bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, 8, LocalPassSettings(), margin=-1)


# ------------------------------------------------------------------------------ points
def test_texel_points_lie_on_the_surface():
    # a tilted quad, two triangles, with a mirror-like winding (corner normals point the other
    # way than the winding): the lift follows the corner normals
    rng = np.random.default_rng(2)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    quad = (np.array([[0, 0, 0], [3, 0, 0], [3, 2, 0], [0, 2, 0]], float) @ Q.T) + [5, -2, 1]
    n_geo = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    n_geo /= np.linalg.norm(n_geo)
    tri_pos = quad[TRIS]
    uvq = np.array([[0.07, 0.06], [0.97, 0.06], [0.97, 0.66], [0.07, 0.66]])
    tri_uv = uvq[TRIS]
    size = 20.0
    for sign in (1.0, -1.0):
        nrm = np.tile(sign * n_geo, (2, 3, 1))
        t = bake.rasterize_uv(tri_uv, 40)
        pts, nn, surf = bake.texel_points(t, tri_pos, nrm, size)
        dist = (surf - quad[0]) @ n_geo
        assert np.abs(dist).max() < 1e-12 * size
        lift = np.broadcast_to(sign * n_geo * bake.OFFSET_REL * size, pts.shape)
        np.testing.assert_allclose(pts - surf, lift, rtol=0, atol=1e-13 * size)
        np.testing.assert_allclose(nn, np.broadcast_to(sign * n_geo, nn.shape), atol=1e-12)
        # inside the quad: the UV of each point (affine map back) is in the island, and for
        # centre-covered texels it is the texel centre up to the inset (1e-6 of the size)
        e1, e2 = quad[1] - quad[0], quad[3] - quad[0]
        s = (surf - quad[0]) @ e1 / (e1 @ e1)
        r = (surf - quad[0]) @ e2 / (e2 @ e2)
        assert s.min() >= 0 and s.max() <= 1 and r.min() >= 0 and r.max() <= 1
        uv_back = np.stack([0.07 + 0.9 * s, 0.06 + 0.6 * r], 1)
        centre = texel_centres_uv(40).reshape(-1, 2)[t.index]
        c = ~t.conservative
        inset_uv = bake.INSET_REL * size * 0.3           # world -> uv: 0.9 / 3 = 0.6 / 2 = 0.3
        assert np.abs(uv_back[c] - centre[c]).max() < inset_uv * (1 + 1e-6) + 1e-12
        assert (~c).sum() > 40
        assert np.abs(uv_back[~c] - centre[~c]).max() < np.sqrt(0.5) / 40 + 1e-12


# ------------------------------------------------------------------------------ shading
@pytest.mark.parametrize("method", ["B", "C"])
def test_point_lamp_lightmap_is_analytic(floor_solution, method):
    R = 40
    uv, pos, nrm, poly = floor_mesh()
    st = LocalPassSettings(method=method, rays=4)
    d = bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, R, st, margin=3,
                           return_details=True)
    img = d.image
    assert img.shape == (R, R, 3) and img.dtype == np.float32
    assert np.array_equal(d.coverage, d.texels.coverage)
    rows, cols = d.texels.rows, d.texels.cols
    # the point each texel stands for: its centre clamped to the island (conservative texels)
    cuv = texel_centres_uv(R)[rows, cols]
    p = uv_to_floor(np.clip(cuv, *ISLAND))
    expect = point_lamp_radiance(p)
    got = img[rows, cols]
    assert np.allclose(got[:, 0], got[:, 1]) and np.allclose(got[:, 0], got[:, 2])
    inside, near = shadowed(p)
    lit = ~inside & ~near
    assert lit.sum() > 0.8 * len(p) and inside.sum() > 20
    # lifted 1e-5 of the scene size: d changes by ~3e-5 relative, E by ~1e-4 at most
    # The local pass fits point form factors per leaf (measured error <= 1e-3 relative).
    np.testing.assert_allclose(got[lit, 0], expect[lit], rtol=2e-3)
    umbra = inside & ~near
    if method == "C":                                   # shadow rays from every texel
        assert np.all(got[umbra] == 0.0)
    else:                           # the stored visibility of the leaf the texel lies on
        assert np.all(got[umbra, 0] <= expect[umbra] * (1 + 2e-4))
        assert got[umbra, 0].sum() < 0.1 * expect[umbra].sum()
    assert d.stats["texels_covered"] == len(rows) and d.stats["texels_conservative"] > 0
    # the lightmap is the same when baked again (same seed) and the default returns the image
    again = bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, R, st, margin=3)
    np.testing.assert_array_equal(again, img)


def test_textured_floor_uses_scene_uv(floor_solution):
    """A 2 x 1 texture on the floor (left texel 0.2, right 0.8): each lightmap texel is the
    texture's reflectance times E / pi (texture UV from the core scene, not the lightmap UV)."""
    sc = floor_solution.scene
    tex_scene = Scene(**{k: np.copy(getattr(sc, k)) for k in (
        "poly_vertices", "poly_nverts", "poly_reflectance", "poly_emission", "poly_emits_back",
        "poly_two_sided", "poly_camera_visible", "poly_casts_shadow", "poly_object")},
        poly_material=np.array([0, 1], np.int32), material_names=["floor", "blocker"],
        object_names=list(sc.object_names), lamps=sc.lamps,
        material_texture=[np.array([[[0.2] * 3, [0.8] * 3]]), None],
        poly_uv=np.array([[[0, 0], [1, 0], [1, 1], [0, 1]]] * 2, float))
    tex_scene.poly_reflectance[0] = 0.5
    sol = solver.solve(tex_scene, SolverSettings())
    uv, pos, nrm, poly = floor_mesh()
    R = 24
    d = bake.bake_lightmap(sol, uv, pos, nrm, poly, R, LocalPassSettings(method="C", rays=1),
                           margin=0, return_details=True)
    rows, cols = d.texels.rows, d.texels.cols
    p = uv_to_floor(np.clip(texel_centres_uv(R)[rows, cols], *ISLAND))
    inside, near = shadowed(p)
    lit = ~inside & ~near & (np.abs(p[:, 0]) > 0.05)
    rho = np.where(p[:, 0] < 0, 0.2, 0.8)
    expect = point_lamp_radiance(p) / RHO * rho
    np.testing.assert_allclose(d.image[rows, cols, 0][lit], expect[lit], rtol=2e-3)
    assert (p[lit, 0] < 0).sum() > 20 and (p[lit, 0] > 0).sum() > 20


def test_enclosed_floor_is_black_and_no_texel_is_negative():
    """A block standing on the floor under an area light (the Blender tests' room): the floor
    under the block is enclosed, so black; estimators that can undershoot there (F's control
    variate with every ray blocked) are clamped, never negative."""
    box = scenes.box_faces((0.3, -0.2, 0.0), (0.7, 0.2, 0.4), inward=False)
    box = box[np.einsum("ij,j->i", np.cross(box[:, 1] - box[:, 0], box[:, 2] - box[:, 0]),
                        (0, 0, 1.0)) > -1e-12]                 # no bottom face
    light = np.array([[[-0.3, -0.3, 1.5], [-0.3, 0.3, 1.5], [0.3, 0.3, 1.5], [0.3, -0.3, 1.5]]])
    polys = np.concatenate([FLOOR[None], box, light])
    emission = np.zeros((len(polys), 3)); emission[-1] = 10.0 * np.pi
    refl = np.full(len(polys), 0.7); refl[-1] = 0.0
    sol = solver.solve(Scene.from_polygons(polys, reflectance=refl, emission=emission),
                       SolverSettings(refine_tolerance=5e-3, min_element_area=2e-3,
                                      visibility_rays=4))
    uv, pos, nrm, poly = floor_mesh()
    R = 32
    p_all = None
    for method, rays in (("C", 4), ("F", 1), ("F", 4), ("E", 2)):
        d = bake.bake_lightmap(sol, uv, pos, nrm, poly, R, LocalPassSettings(method=method,
                               rays=rays), margin=2, return_details=True)
        assert d.image.min() >= 0.0, (method, rays)
        if p_all is None:
            rows, cols = d.texels.rows, d.texels.cols
            p_all = uv_to_floor(np.clip(texel_centres_uv(R)[rows, cols], *ISLAND))
            under = ((p_all[:, 0] > 0.3 + 0.02) & (p_all[:, 0] < 0.7 - 0.02)
                     & (np.abs(p_all[:, 1]) < 0.2 - 0.02))
            assert under.sum() >= 16
        got = d.image[rows, cols, 0]
        if method == "C":               # every ray from under the block is blocked
            assert np.all(got[under] == 0.0)
        assert np.median(got[~under]) > 0.05


# ------------------------------------------------------------------------------ gutters
def chebyshev_distance(mask):
    """Brute force: distance (in texels, max-norm) from every texel to the nearest True one."""
    ys, xs = np.nonzero(mask)
    gy, gx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    d = np.maximum(np.abs(gy[..., None] - ys), np.abs(gx[..., None] - xs))
    return d.min(axis=-1)


def test_gutter_is_filled_within_margin(open_floor_solution):
    # the floor in two islands (one per triangle) far apart, so gutters surround both
    uv, pos, nrm, poly = floor_mesh()
    uv = uv.copy()
    uv[0] = (uv[0] - 0.1) * 0.45 + [0.05, 0.02]
    uv[1] = (uv[1] - 0.1) * 0.45 + [0.5, 0.55]
    R, margin = 32, 3
    d = bake.bake_lightmap(open_floor_solution, uv, pos, nrm, poly, R,
                           LocalPassSettings(method="B"), margin=margin, return_details=True)
    img = d.image[..., 0]
    dist = chebyshev_distance(d.coverage)
    ring = (dist >= 1) & (dist <= margin)
    assert ring.sum() > 50
    assert np.all(img[ring] > 0)                       # no black texel within the margin
    assert np.all(img[dist > margin] == 0)             # and nothing beyond it
    np.testing.assert_array_equal(d.filled, dist <= margin)
    # dilated values are means of neighbours: within the range of the covered values
    lo, hi = img[d.coverage].min(), img[d.coverage].max()
    assert img[ring].min() >= lo * (1 - 1e-6) and img[ring].max() <= hi * (1 + 1e-6)
    # a gutter texel next to exactly one covered texel copies it
    cov = d.coverage
    pad = np.pad(cov, 1)
    nb = sum(np.roll(np.roll(pad, dy, 0), dx, 1)[1:-1, 1:-1]
             for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)
    one = (~cov) & (nb == 1)
    assert one.any()
    y, x = np.argwhere(one)[0]
    win = cov[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]
    src = np.argwhere(win)[0] + [max(y - 1, 0), max(x - 1, 0)]
    assert img[y, x] == img[tuple(src)]


def test_dilate_margin_zero_and_full_coverage():
    img = np.zeros((5, 6, 3)); m = np.zeros((5, 6), bool)
    img[2, 3] = (1.0, 2.0, 3.0); m[2, 3] = True
    out, filled = bake.dilate(img, m, 0)
    np.testing.assert_array_equal(out, img)
    np.testing.assert_array_equal(filled, m)
    out, filled = bake.dilate(img, m, 10)
    assert filled.all() and np.allclose(out, (1.0, 2.0, 3.0))
    out, filled = bake.dilate(img, m, 1)
    assert filled.sum() == 9 and np.allclose(out[1:4, 2:5], (1.0, 2.0, 3.0))


# ------------------------------------------------------------------------------ protocol
def test_progress_and_cancel(floor_solution):
    uv, pos, nrm, poly = floor_mesh()
    seen = []
    bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, 16, LocalPassSettings(method="B"),
                       progress=lambda ph, f: seen.append((ph, f)))
    fr = [f for _, f in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0 and fr[0] == 0.0
    assert {"texels", "shade", "dilate"} <= {ph for ph, _ in seen}
    ev = threading.Event(); ev.set()
    with pytest.raises(Cancelled):
        bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, 16, LocalPassSettings(), cancel=ev)
    # cancelled while shading (the event is set by the first shading progress report)
    ev = threading.Event()

    def cb(ph, f):
        if ph == "shade":
            ev.set()
    with pytest.raises(Cancelled):
        bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, 64, LocalPassSettings(), cancel=ev,
                           progress=cb)


def test_dropped_triangles_cover_nothing(floor_solution):
    uv, pos, nrm, poly = floor_mesh()
    poly = poly.copy(); poly[1] = -1
    d = bake.bake_lightmap(floor_solution, uv, pos, nrm, poly, 16, LocalPassSettings(method="B"),
                           margin=0, return_details=True)
    assert np.all(d.texels.triangle == 0)
    full = bake.rasterize_uv(uv, 16)
    assert 0 < d.coverage.sum() < full.coverage.sum()
    assert np.all(d.image[~d.coverage] == 0) and np.all(d.image[d.coverage] > 0)
