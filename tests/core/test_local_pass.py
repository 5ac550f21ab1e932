"""The local pass (issue 5): methods A-F at surface points against exact values, each other and
the shared Cycles reference. Scenes are small; every tolerance is stated where it is used."""
import threading

import numpy as np
import pytest

from core import form_factors as ff
from core.local_pass import allocation, fits, interpolation, point_form_factors, shading, shadows
from core import solver
from core.geometry import polygon_normals_areas
from core.hierarchy import ELEMENT, FULLY_VISIBLE
from core.local_pass import LocalPass, shade_points
from core.sampling import points_on_polygons, rank_among_equal, sequence_offsets, z_order_ranks
from core.scene import LAMP_POINT, Lamps, Scene, SceneError, Sky
from core.settings import Cancelled, LocalPassSettings, SolverSettings
from tools import scenes

FAST = SolverSettings(refine_tolerance=1e-3, min_element_area=1e-3, visibility_rays=16)


# ------------------------------------------------------------------------------ scenes
def room(rho=0.5, block=True, lamp=False, emitter=True, subdivide=1, emitter_z=0.99):
    """A closed 1 m box (inward faces), a 0.3 m emitter just below the ceiling (facing down),
    optionally a block standing on the floor (the occluder) and a point lamp."""
    parts = [Scene.from_polygons(scenes.box_faces([0, 0, 0], [1, 1, 1], inward=True,
                                                  subdivide=subdivide), reflectance=rho)]
    if block:
        parts.append(Scene.from_polygons(scenes.box_faces([0.3, 0.35, 0], [0.6, 0.65, 0.4],
                                                          inward=False), reflectance=rho))
    if emitter:
        z = emitter_z
        q = np.array([[[0.35, 0.35, z], [0.35, 0.65, z], [0.65, 0.65, z], [0.65, 0.35, z]]])
        parts.append(Scene.from_polygons(q, reflectance=rho, emission=30.0))
    sc = Scene.concat(parts)
    if lamp:
        sc.lamps = Lamps().add(LAMP_POINT, position=(0.8, 0.2, 0.8), intensity=(2.0, 2.0, 2.0))
    return sc


def points_on(sc, polys, rng, n_each, margin=0.0):
    """Random points on polygons ``polys`` (front side): points (N, 3), normals, polygon ids."""
    normal, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    p = np.repeat(np.asarray(polys), n_each)
    s = margin + (1 - 2 * margin) * rng.random(len(p))
    t = margin + (1 - 2 * margin) * rng.random(len(p))
    x = points_on_polygons(sc.poly_vertices[p], sc.poly_nverts[p], s, t)
    return x, normal[p], p


def floor_polys(sc):
    n, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    z = sc.poly_vertices[:, :, 2]
    return np.nonzero((n[:, 2] > 0.99) & (np.abs(z).max(axis=1) < 1e-12))[0]


def floor_polygon_at(sc, x):
    """The floor polygon (its bounds) under each point x (N, 3)."""
    v = sc.poly_vertices
    p = np.full(len(x), -1)
    for f in floor_polys(sc):
        inside = ((x[:, 0] >= v[f, :, 0].min()) & (x[:, 0] <= v[f, :, 0].max())
                  & (x[:, 1] >= v[f, :, 1].min()) & (x[:, 1] <= v[f, :, 1].max()))
        p[inside & (p < 0)] = f
    assert (p >= 0).all()
    return p


def penumbra_grid(sc):
    """A 16 x 16 grid (row by row) of floor points 12 cm square beside the block of
    :func:`room`, where the emitter is partly hidden: points, normals, floor polygons."""
    g = np.linspace(0.0, 0.12, 16)
    X, Y = np.meshgrid(0.62 + g, 0.3 + g)
    x = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    return x, n, floor_polygon_at(sc, x)


@pytest.fixture(scope="module")
def lit_room():
    sc = room(rho=0.5, block=True, lamp=True)
    return sc, solver.solve(sc, FAST)


@pytest.fixture(scope="module")
def direct_room():
    """All light is direct: reflectance 0 everywhere, an area emitter and a lamp, a block."""
    sc = room(rho=0.0, block=True, lamp=True)
    return sc, solver.solve(sc, FAST)


def shade(sol, x, n, p, method, rays=16, seed=1, **kw):
    return shade_points(sol, x, n, p, LocalPassSettings(method=method, rays=rays, seed=seed, **kw))


# ------------------------------------------------------------------------------ A and B
def test_form_factor_kernels_agree_with_the_general_routine():
    """The local pass's fast kernels against core.form_factors.point_to_polygon (clipping by
    Sutherland-Hodgman, the reference routine) on 20k random (point, polygon) pairs, triangles
    and quads, each with the point in front of the polygon: ``lambert_unclipped`` where every
    vertex is above the point's horizon, ``lambert_horizon_clipped`` where the horizon crosses
    the polygon (including vertices exactly on it). Within 1e-12 absolute and 1e-9 relative."""
    rng = np.random.default_rng(5)
    m = 20_000
    # A convex quad or triangle: a random frame, vertices on an ellipse at sorted angles.
    ang = np.sort(rng.uniform(0, 2 * np.pi, (m, 4)), axis=1)
    tri = rng.random(m) < 0.5
    ang[tri, 3] = ang[tri, 2]
    e1 = rng.normal(size=(m, 3)); e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(e1, rng.normal(size=(m, 3))); e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    ns = np.cross(e1, e2)
    c = rng.normal(size=(m, 3)) * 2
    rad = rng.uniform(0.1, 1.5, (m, 2))
    V = (c[:, None] + (rad[:, :1] * np.cos(ang))[..., None] * e1[:, None]
         + (rad[:, 1:] * np.sin(ang))[..., None] * e2[:, None])
    # the point in front of the polygon, its normal random (some snapped so that the horizon
    # passes exactly through vertex 0)
    x = c + ns * rng.uniform(0.01, 2, (m, 1)) + rng.normal(size=(m, 3)) * 0.5
    x = np.where((np.einsum("mi,mi->m", x - V[:, 0], ns) > 1e-3)[:, None], x, c + ns)
    n = rng.normal(size=(m, 3))
    snap = rng.random(m) < 0.2
    r0 = V[snap, 0] - x[snap]
    n[snap] -= (np.einsum("mi,mi->m", n[snap], r0) / np.einsum("mi,mi->m", r0, r0))[:, None] * r0
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ref = ff.point_to_polygon(x, n, V, np.where(tri, 3, 4), poly_normals=ns)
    R = V.transpose(2, 1, 0) - x.T[:, None]
    d = np.einsum("im,ikm->km", n.T, R)
    above = (d >= 0).all(axis=0)
    cut = ~above & (d > 0).any(axis=0)
    assert above.sum() > 3000 and cut.sum() > 3000 and (snap & cut).sum() > 500
    got = np.zeros(m)
    got[above] = point_form_factors.lambert_unclipped(R[:, :, above], n.T[:, above])
    got[cut] = point_form_factors.lambert_horizon_clipped(R[:, :, cut], n.T[:, cut], d[:, cut])
    err = np.abs(got - ref)
    assert np.all(err <= 1e-12 + 1e-9 * ref), (err.max(), np.argmax(err))
    # Padded triangles through the three-edge sum: the same values, bit for bit (the skipped
    # edge 2 -> 3 has length 0, and edge 3 -> 0 is edge 2 -> 0).
    t = above & tri
    assert t.sum() > 1500
    three = point_form_factors.lambert_unclipped(R[:, :, t], n.T[:, t], triangles=True)
    assert np.array_equal(three, got[t])
    # ... and the target points of shadow rays: the same points, inside the triangle.
    VT = np.ascontiguousarray(V.transpose(2, 1, 0))
    fan0 = shadows.fan_share(np.stack([
        0.5 * np.linalg.norm(np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]), axis=1),
        0.5 * np.linalg.norm(np.cross(V[:, 2] - V[:, 0], V[:, 3] - V[:, 0]), axis=1)], 1))
    idx = np.nonzero(tri)[0]
    u1, u2 = rng.random(len(idx)), rng.random(len(idx))
    general = shadows.fan_points(VT, fan0, idx, u1, u2)
    fast = shadows.fan_points(VT, fan0, idx, u1, u2, triangles=True)
    assert np.allclose(fast, general, rtol=0, atol=1e-12)
    bary = np.linalg.lstsq(np.stack([V[idx[0], 1] - V[idx[0], 0], V[idx[0], 2] - V[idx[0], 0]], 1),
                           fast[0] - V[idx[0], 0], rcond=None)[0]
    assert bary.min() >= -1e-12 and bary.sum() <= 1 + 1e-12
    # Quads: the same points as sample_convex (which finds the fan shares itself).
    q = np.nonzero(~tri)[0]
    u1, u2 = rng.random(len(q)), rng.random(len(q))
    assert np.allclose(shadows.fan_points(VT, fan0, q, u1, u2), shadows.sample_convex(V[q], u1, u2)[0],
                       rtol=0, atol=1e-12)


def test_least_squares_operator_is_the_pseudo_inverse():
    """The fits' batched normal-equation solve against np.linalg.pinv: random full-rank 9 x 6
    and 13 x 6 designs within 1e-9 (relative to the operator's size); a rank-deficient design
    (two equal columns) and an all-zero one fall back to the pseudo-inverse itself."""
    rng = np.random.default_rng(3)
    for K in (9, 13):
        A = rng.normal(size=(500, K, 6))
        A[7, :, 5] = A[7, :, 4]
        A[11] = 0.0
        X = fits.least_squares_operator(A)
        P = np.linalg.pinv(A)
        assert X.shape == (500, 6, K)
        scale = np.abs(P).max(axis=(1, 2))
        assert np.all(np.abs(X - P).max(axis=(1, 2)) <= 1e-9 * np.maximum(scale, 1.0))


def test_inverse_parametric_inverts_the_polygon_map():
    """(s, t) of points made by the forward map (bilinear on quads, barycentric on triangles)
    come back to 1e-9 of the parameter range: parallelograms (no Newton step), quads twisted by
    1 % and by 30 % of their size (Newton), triangles; sizes from 1e-3 to 1e3 at offsets of 1e3
    (the round-off of the coordinates, relative to the size, is 1e-13 at worst)."""
    from core.geometry import polygon_point
    rng = np.random.default_rng(8)
    N = 3000
    unit = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    for twist in (0.0, 0.01, 0.3):
        size = 10.0 ** rng.uniform(-3, 3, N)
        R, _ = np.linalg.qr(rng.normal(size=(N, 3, 3)))
        local = unit[None].repeat(N, 0)
        aspect = rng.uniform(0.3, 1.0, N)
        local[:, 1, 0] = aspect                                  # rectangles of any aspect ...
        local[:, 3, 0] = rng.uniform(-0.3, 0.3, N)               # ... sheared ...
        local[:, 2] = local[:, 1] + local[:, 3]
        local[:, 2, :2] += (twist * aspect)[:, None] * rng.uniform(-1, 1, (N, 2))  # ... twisted
        verts = np.einsum("nij,nkj->nki", R, local) * size[:, None, None] \
            + rng.uniform(-1e3, 1e3, (N, 1, 3))
        nv = np.where(rng.random(N) < 0.2, 3, 4)
        s, t = rng.random(N), rng.random(N)
        tri = nv == 3
        s[tri], t[tri] = 0.5 * s[tri], 0.5 * t[tri]              # inside the triangle
        p = polygon_point(verts, nv, s, t)
        s2, t2 = interpolation.inverse_parametric(verts, nv, p)
        assert np.abs(s2 - s).max() < 1e-9 and np.abs(t2 - t).max() < 1e-9, twist


def test_sampling_groups_and_chunks_are_balanced_over_the_threads(lit_room):
    """The points (in sequence order) fall into sampling groups of about GROUP_PAIRS pairs each
    that depend on the costs alone; chunks of whole groups cover every group once in order,
    as many as the budget needs rounded up to a multiple of the threads (at most one per
    group), none over the budget by more than one group's pairs."""
    sc, sol = lit_room
    x, n, p = points_on(sc, floor_polys(sc), np.random.default_rng(15), 40)
    lp = LocalPass(sol)
    _, leaf = lp.locate(x, n, p)
    leaf = leaf[leaf >= 0]
    ul, inv = np.unique(leaf, return_inverse=True)
    lp.prepare(ul)
    lo, _ = lp.chain_walk(ul)
    per_point = np.bincount(lo, minlength=len(ul))[inv]
    total = int(per_point.sum())
    size = max(total // 40, 1)
    group, gstart, gcost = shading.sampling_groups(per_point, size)
    assert gstart[0] == 0 and gstart[-1] == len(leaf) and np.all(np.diff(gstart) > 0)
    assert np.array_equal(np.diff(group[np.r_[0, gstart[1:-1]]]), np.ones(len(gcost) - 1))
    assert gcost.sum() == total and gcost.max() <= size + per_point.max()
    # (each group holds at most size + one point's pairs, so there are at least this many)
    assert len(gcost) >= total // (size + per_point.max())
    # a group's points do not depend on the points after it
    g2, s2, _ = shading.sampling_groups(per_point[:gstart[5] + 3], size)
    assert np.array_equal(s2[:6], gstart[:6])
    for threads in (1, 2, 3):
        for budget in (total // 7, total // 3, 500, total, 10 * total):
            ch = shading.chunk_ranges(gcost, budget, threads)
            assert ch[0][0] == 0 and ch[-1][1] == len(gcost)
            assert all(a < b for a, b in ch) and all(ch[i][1] == ch[i + 1][0]
                                                     for i in range(len(ch) - 1))
            pairs = np.array([gcost[a:b].sum() for a, b in ch])
            want = -(-max(-(-total // budget), 1) // threads) * threads
            assert len(ch) == min(want, len(gcost))
            assert pairs.max() <= total / len(ch) + gcost.max()
            assert pairs.max() <= max(budget, total / len(ch)) + gcost.max()


def test_rays_to_an_element_touching_the_horizon_are_not_clipped(monkeypatch):
    """A wall element standing on the floor touches a floor point's horizon (its bottom
    vertices lie on it): it is sampled whole, without clipping, and in an empty room every ray
    from the floor gets through. An element that really crosses the horizon (a tilted one
    reaching below the floor plane) is clipped, and every ray lands above the horizon; elements
    wholly below it get no ray (``valid`` False)."""
    sc = room(rho=0.5, block=False)
    sol = solver.solve(sc, FAST)
    lp = LocalPass(sol)
    nd = lp.h.nodes
    el = np.nonzero((lp.kind == ELEMENT) & (nd.child_start[:nd.n] < 0))[0]
    # leaves of the wall x = 0 that touch the floor (min z = 0)
    wall = el[(np.abs(nd.verts[el, :, 0]).max(axis=1) < 1e-12)
              & (np.abs(nd.verts[el, :, 2].min(axis=1)) < 1e-12)]
    assert len(wall) >= 1
    calls = []
    real = shadows.clip_polygons
    monkeypatch.setattr(shadows, "clip_polygons", lambda Q, d: calls.append(len(Q)) or real(Q, d))
    G = 64
    x = np.column_stack([np.full(G, 0.02), np.linspace(0.1, 0.9, G), np.zeros(G)])
    n = np.tile([0.0, 0.0, 1.0], (G, 1))
    src = np.resize(wall, G)
    R = 16
    u1, u2 = allocation.stratified_pairs(np.random.default_rng(0), G, R)
    blocked, valid, w = lp.shadow_rays(x, n, src, u1, u2, rows=np.repeat(np.arange(G), R))
    assert valid.all() and not blocked.any() and np.all(w == 1.0)
    assert sum(calls) == 0
    # the same points lifted 0.3 m, their horizon tilted by 60 degrees
    # about the y axis: the wall's elements now cross it and are clipped
    n2 = np.tile([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)], (G, 1))
    x2 = x + [0.0, 0.0, 0.3]
    tall = el[np.abs(nd.verts[el, :, 0]).max(axis=1) < 1e-12]
    src2 = np.resize(tall, G)
    d = np.einsum("gki,gi->gk", nd.verts[src2] - x2[:, None], n2)
    crossing = (d.min(axis=1) < -0.01) & (d.max(axis=1) > 0.01)
    assert crossing.sum() >= 4
    calls.clear()
    seen = []
    cast = lp.caster.segment_blocked
    monkeypatch.setattr(lp.caster, "segment_blocked",
                        lambda o, t: seen.append((o.copy(), t.copy())) or cast(o, t))
    blocked, valid, w = lp.shadow_rays(x2, n2, src2, u1, u2, rows=np.repeat(np.arange(G), R))
    assert sum(calls) >= crossing.sum()
    assert valid.reshape(G, R)[crossing].all()
    o, t = seen[0]
    assert len(t) == valid.sum()
    # rays are cast for valid samples only, in order
    rows = np.repeat(np.arange(G), R)[valid]
    height = np.einsum("mi,mi->m", t - x2[rows], n2[rows])
    assert height.min() >= 0.0


def smooth_cylinder_room(segments=12):
    """The lit room with a smooth-shaded 12-sided cylinder (r 0.15, h 0.5) on the floor: its
    quads carry radial corner normals (``poly_vertex_normals``), the room's are flat."""
    a = np.linspace(0, 2 * np.pi, segments + 1)
    c, r, h = np.array([0.7, 0.6]), 0.15, 0.5
    ring = np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], 1)
    quads, normals = [], []
    for i in range(segments):
        (x0, y0), (x1, y1) = ring[i], ring[i + 1]
        quads.append([[x0, y0, 0], [x1, y1, 0], [x1, y1, h], [x0, y0, h]])
        n0 = np.array([np.cos(a[i]), np.sin(a[i]), 0.0])
        n1 = np.array([np.cos(a[i + 1]), np.sin(a[i + 1]), 0.0])
        normals.append([n0, n1, n1, n0])
    base = room(rho=0.5, block=True, lamp=True)
    cyl = Scene.from_polygons(np.array(quads, float), reflectance=0.5)
    sc = Scene.concat([base, cyl])
    from core.geometry import flat_corner_normals
    vn = flat_corner_normals(sc.poly_vertices, sc.poly_nverts)
    vn[base.n_polygons:] = normals
    sc.poly_vertex_normals = vn
    return sc, np.arange(base.n_polygons, sc.n_polygons)


def test_smooth_shaded_points_use_form_factor_fits_over_the_normal_field(monkeypatch):
    """On smooth sides the fits are made with the shading-normal field, so points with those
    normals (what the renderer gives) need exact form factors only where a fit failed; a point
    with another normal takes exact ones. Against every pair exact (fits disabled), method B at
    2,400 points of the cylinder: within 3e-3 relative per point (fits accepted at 1e-3 of each
    link; measured 1.7e-3), with a share of the pairs interpolated (measured 27 %, near field
    all round in this small room; flat-shaded, the same points get 41 %; off the field: 0)."""
    from core.geometry import shading_normals
    sc, cyl = smooth_cylinder_room()
    sol = solver.solve(sc, FAST)
    rng = np.random.default_rng(3)
    p = np.repeat(cyl, 200)
    s, t = rng.random(len(p)), rng.random(len(p))
    x = points_on_polygons(sc.poly_vertices[p], sc.poly_nverts[p], s, t)
    geo, _ = polygon_normals_areas(sc.poly_vertices[p], sc.poly_nverts[p])
    n = shading_normals(sc.poly_vertex_normals[p], sc.poly_nverts[p], s, t, geo)
    assert np.mean(np.einsum("ij,ij->i", n, geo) < 1 - 1e-6) > 0.99   # tilted: not the face's
    # a fresh solution object per run, so no fit is reused across the runs below
    fitted = shade(sol, x, n, p, "B")
    assert fitted.stats["pairs_interpolated"] > 0.2 * fitted.stats["pairs"], fitted.stats
    monkeypatch.setattr(fits, "INTERP_TOLERANCE", None)
    exact = shade(solver.solve(sc, FAST), x, n, p, "B")
    assert exact.stats["pairs_interpolated"] == 0
    H, He = fitted.irradiance.mean(1), exact.irradiance.mean(1)
    rel = np.abs(H - He) / He
    print("fitted against exact on the smooth cylinder: max rel", rel.max(),
          "interpolated share", fitted.stats["pairs_interpolated"] / fitted.stats["pairs"])
    assert np.all(He > 0) and rel.max() < 3e-3, rel.max()
    monkeypatch.undo()
    # Normals off the field (here the faces' own) match no fit there: all pairs exact.
    off = shade(sol, x, geo, p, "B")
    assert off.stats["pairs_interpolated"] == 0


def test_method_A_returns_the_stored_leaf_radiosity(lit_room):
    sc, sol = lit_room
    x, n, p = points_on(sc, np.arange(sc.n_polygons), np.random.default_rng(0), 5)
    res = shade(sol, x, n, p, "A")
    _, leaf = LocalPass(sol).locate(x, n, p)
    assert np.all(leaf >= 0)
    np.testing.assert_array_equal(res.radiosity, sol.B[leaf])
    assert res.stats["shadow_rays"] == 0 and res.stats["pairs"] == 0


def test_method_A_smooth_is_continuous_where_A_jumps(lit_room):
    sc, sol = lit_room
    f = floor_polys(sc)[0]
    v = sc.poly_vertices[f]
    # A line across the floor, sampled finely: A is piecewise constant with jumps at leaf edges;
    # the smooth variant's largest step is a fraction of A's.
    t = np.linspace(0.05, 0.95, 400)
    x = v[0] + t[:, None] * (v[2] - v[0])
    n = np.tile([0.0, 0, 1], (len(t), 1))
    p = np.full(len(t), f)
    a = shade(sol, x, n, p, "A").radiosity.mean(axis=1)
    s = shade(sol, x, n, p, "A_SMOOTH").radiosity.mean(axis=1)
    assert np.all(np.isfinite(s))
    jump_a = np.abs(np.diff(a)).max()
    jump_s = np.abs(np.diff(s)).max()
    assert jump_a > 0
    assert jump_s < 0.5 * jump_a, (jump_s, jump_a)
    # Same overall level (a box filter of A): within 10 % on the mean.
    assert abs(s.mean() / a.mean() - 1) < 0.1


def test_direct_light_equals_the_exact_form_factor_to_the_whole_emitter():
    """rho = 0 and no occluder: H(x) = E FF(x, emitter) exactly, however the refinement split the
    emitter into elements and spread the links over x's leaf and its ancestors (the links of a
    leaf's chain cover every source exactly once). Also at points on polygon edges and corners.
    Tolerance 2e-3 relative: the quadratic form-factor fits are accepted at 1e-3 of each entry.
    The emitter lies in the ceiling's plane so that no wall element straddles its plane (the
    stored visibility of such links is below 1, which B and F would keep)."""
    sc = room(rho=0.0, block=False, emitter_z=1.0)
    sol = solver.solve(sc, FAST)
    em = np.nonzero(sc.poly_emission.max(axis=1) > 0)[0][0]
    rng = np.random.default_rng(3)
    walls = [i for i in range(6)]
    x, n, p = points_on(sc, walls, rng, 40)
    # corners and edge points of the floor and walls
    fl = floor_polys(sc)[0]
    fv = sc.poly_vertices[fl]
    edge_pts = np.concatenate([fv, 0.5 * (fv + np.roll(fv, -1, axis=0))])
    x = np.concatenate([x, edge_pts]); n = np.concatenate([n, np.tile([0.0, 0, 1], (8, 1))])
    p = np.concatenate([p, np.full(8, fl)])
    exact = ff.point_to_polygon(x, n, np.repeat(sc.poly_vertices[[em]], len(x), 0),
                                np.repeat(sc.poly_nverts[[em]], len(x)))
    E = sc.poly_emission[em]
    for method in "BCDEF":
        res = shade(sol, x, n, p, method, rays=4)
        H = res.irradiance
        assert np.all(np.isfinite(H))
        np.testing.assert_allclose(H, exact[:, None] * E[None], rtol=2e-3, atol=1e-9 * E.max(),
                                   err_msg=method)


def test_point_lamp_and_sky_through_every_method():
    """A floor under a point lamp and a constant sky, nothing else: H = I cos / d^2 + pi L for
    every method (the sky's cells cover the hemisphere exactly once). With a plate between the
    lamp and part of the floor, C-F see the lamp's shadow there and B cannot."""
    floor = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    I, L = 3.0, 0.2
    lamp = Lamps().add(LAMP_POINT, position=(0.5, 0.5, 1.0), intensity=(I, I, I))
    sc = Scene.from_polygons(floor, reflectance=0.0, lamps=lamp, sky=Sky(np.full(3, L)))
    sol = solver.solve(sc, FAST)
    rng = np.random.default_rng(5)
    x, n, p = points_on(sc, [0], rng, 30)
    d = np.array([0.5, 0.5, 1.0]) - x
    r2 = (d * d).sum(axis=1)
    expected = I * d[:, 2] / np.sqrt(r2) / r2 + np.pi * L
    for method in "BCDEF":
        H = shade(sol, x, n, p, method, rays=8).irradiance
        np.testing.assert_allclose(H[:, 0], expected, rtol=2e-3, err_msg=method)
    # A plate at z = 0.5 over the floor's left half: the lamp's umbra is x < ~0.5 - margin.
    plate = np.array([[[-1.0, -1, 0.5], [-1, 2, 0.5], [0.48, 2, 0.5], [0.48, -1, 0.5]]])
    sc2 = Scene.concat([sc, Scene.from_polygons(plate, reflectance=0.0, two_sided=True)])
    sc2.lamps, sc2.sky = lamp, Sky(np.zeros(3))
    sol2 = solver.solve(sc2, FAST)
    shadow = np.array([[0.2, 0.5, 0.0], [0.3, 0.2, 0.0]])
    lit = np.array([[0.8, 0.5, 0.0], [0.7, 0.8, 0.0]])
    q = np.concatenate([shadow, lit])
    nq = np.tile([0.0, 0, 1], (4, 1))
    for method in "CDEF":
        H = shade(sol2, q, nq, np.zeros(4, int), method, rays=8).irradiance[:, 0]
        dd = np.array([0.5, 0.5, 1.0]) - q
        rr = (dd * dd).sum(axis=1)
        assert np.all(H[:2] == 0.0), (method, H)
        np.testing.assert_allclose(H[2:], (I * dd[:, 2] / np.sqrt(rr) / rr)[2:], rtol=1e-9)


# ------------------------------------------------------------------------------ C, D
def test_C_recomputes_visibility_and_B_keeps_the_stored_one(direct_room):
    sc, sol = direct_room
    fl = floor_polys(sc)
    x, n, p = points_on(sc, fl, np.random.default_rng(7), 60)
    b = shade(sol, x, n, p, "B").irradiance.mean(axis=1)
    c = shade(sol, x, n, p, "C", rays=64).irradiance.mean(axis=1)
    # Under the block (its footprint) no light arrives: C knows, B only where stored V says so.
    under = (x[:, 0] > 0.31) & (x[:, 0] < 0.59) & (x[:, 1] > 0.36) & (x[:, 1] < 0.64)
    assert under.any()
    assert np.all(c[under] == 0.0)
    assert np.abs(b - c).max() > 0.05 * c.max()       # B's stored V differs somewhere


def test_D_equals_C_when_all_light_is_direct(direct_room):
    sc, sol = direct_room
    rng = np.random.default_rng(8)
    x, n, p = points_on(sc, np.arange(sc.n_polygons - 1), rng, 12)
    c = shade(sol, x, n, p, "C", rays=9, seed=4)
    d = shade(sol, x, n, p, "D", rays=9, seed=4)
    np.testing.assert_allclose(d.irradiance, c.irradiance, rtol=1e-12, atol=0)
    assert d.stats["shadow_rays"] < c.stats["shadow_rays"]
    assert np.any(d.irradiance != shade(sol, x, n, p, "B").irradiance)


# ------------------------------------------------------------------------------ E, F
def test_E_and_F_are_unbiased_estimates_of_C(lit_room):
    """Mean of 160 seeds of E and F (8 rays per point, both ray allocations) against C with 1024
    rays per link, at
    points near the block where visibility is partial. Tolerance: 4.5 standard errors of the
    difference (E/F's sample variance over the seeds and C's binomial variance)."""
    sc, sol = lit_room
    rng = np.random.default_rng(11)
    fl = floor_polys(sc)
    x, n, p = points_on(sc, fl, rng, 200)
    near = (np.abs(x[:, 0] - 0.45) < 0.3) & (np.abs(x[:, 1] - 0.5) < 0.3) \
        & ~((np.abs(x[:, 0] - 0.45) < 0.15) & (np.abs(x[:, 1] - 0.5) < 0.15))
    x, n, p = x[near][:24], n[near][:24], p[near][:24]
    assert len(x) == 24
    R = 1024
    C = shade(sol, x, n, p, "C", rays=R, seed=3).irradiance.mean(axis=1)
    # C's own standard error: per link V is a binomial mean of R rays (an upper bound: p = 1/2).
    lp = LocalPass(sol)
    _, leaf = lp.locate(x, n, p)
    lo, ll = lp.chain_links(np.arange(len(leaf)) * 0 + leaf)
    se_c = np.zeros(len(x))
    Bsrc = sol.B[sol.links.src[ll]].mean(axis=1)
    Fp, _ = lp.point_form_factors(x, n, lo, sol.links.src[ll])
    np.add.at(se_c, lo, (Bsrc * Fp) ** 2 * 0.25 / R)
    se_c = np.sqrt(se_c)
    Bm = shade(sol, x, n, p, "B").irradiance.mean(axis=1)
    # the last: draws shared by weights (as an edge pixel's groups by coverage), 8 per unit
    wts = np.where(np.arange(len(x)) % 3 == 0, 0.2, 1.0)
    for method, alloc, w in (("E", "contribution", None), ("F", "contribution", None),
                             ("E", "uncertainty", None), ("F", "uncertainty", None),
                             ("F", "uncertainty", wts)):
        runs = np.array([shade_points(sol, x, n, p, LocalPassSettings(
            method=method, rays=8, seed=s, ray_allocation=alloc), weights=w)
            .irradiance.mean(axis=1) for s in range(160)])
        mean = runs.mean(axis=0)
        se = runs.std(axis=0, ddof=1) / np.sqrt(len(runs))
        z = np.abs(mean - C) / np.sqrt(se ** 2 + se_c ** 2 + 1e-30)
        assert np.all(z < 4.5), (method, alloc, z.max(), mean, C)
        assert (runs.std(axis=0) > 0).any()
    # The test has power: the stored-visibility answer (B) is many standard errors off C.
    assert (np.abs(Bm - C) / np.maximum(se_c, 1e-12)).max() > 20


def test_z_order_ranks_number_aligned_blocks_consecutively():
    """Every aligned 4 x 4 block of a 16 x 16 grid gets 16 consecutive ranks, whatever order
    the pixels come in; equal coordinates keep their order."""
    ix, iy = np.tile(np.arange(16), 16), np.repeat(np.arange(16), 16)
    order = np.random.default_rng(3).permutation(256)
    r = z_order_ranks(ix[order], iy[order])
    assert sorted(r) == list(range(256))
    blk = (iy[order] // 4) * 4 + ix[order] // 4
    for b in range(16):
        rb = np.sort(r[blk == b])
        assert rb[-1] - rb[0] == 15
    assert list(z_order_ranks(np.array([2, 0, 2]), np.array([1, 0, 1]))) == [1, 0, 2]


def test_sequence_offsets_are_uniform_and_spread():
    """For any index the offset is uniform over the random origin (so estimates stay unbiased);
    for one origin, 16 consecutive indices fall in 16 different sixteenths of [0, 1) (1D) and
    cover every quarter of [0, 1)^2 (2D)."""
    origins = np.random.default_rng(4).random((4000, 2))
    for idx in (0, 7, 123456):
        o1 = np.array([sequence_offsets(o[:1], [idx])[0, 0] for o in origins[:1000]])
        o2 = np.array([sequence_offsets(o, [idx], [17])[0] for o in origins[:1000]])
        for v in (o1, o2[:, 0], o2[:, 1]):
            counts = np.bincount((v * 10).astype(int), minlength=10)
            # binomial(1000, 0.1): sd 9.5; 4 sd
            assert np.all(np.abs(counts - 100) < 38), counts
    o = origins[0]
    one = sequence_offsets(o[:1], np.arange(100, 116))[:, 0]
    assert len(np.unique((one * 16).astype(int))) >= 13
    two = sequence_offsets(o, np.arange(100, 116))
    assert len(np.unique((two[:, 0] * 2).astype(int) * 2 + (two[:, 1] * 2).astype(int))) == 4


def test_rank_among_equal_counts_along_each_label():
    keys = np.array([2, 0, 2, 2, 0, 1])
    assert list(rank_among_equal(keys, 3)) == [0, 0, 1, 2, 1, 0]
    # the same with labels beyond the radix sort's 16 bits
    assert list(rank_among_equal(keys * 40_000, 80_001)) == [0, 0, 1, 2, 1, 0]
    rng = np.random.default_rng(3)
    k = rng.integers(0, 50, 10_000)
    r = rank_among_equal(k, 50)
    for lab in (0, 17, 49):
        assert list(r[k == lab]) == list(range(int((k == lab).sum())))
    assert len(rank_among_equal(np.zeros(0, np.int64), 0)) == 0
    # counted within groups (non-decreasing): the count restarts in each
    g = np.array([0, 0, 0, 1, 1, 1])
    assert list(rank_among_equal(keys, 3, g)) == [0, 0, 1, 0, 0, 0]
    assert list(rank_among_equal(keys * 40_000, 80_001, g)) == [0, 0, 1, 0, 0, 0]
    gk = np.repeat(np.arange(5), 40)
    rg = rank_among_equal(k[:200], 50, gk)
    for grp in range(5):
        m = gk == grp
        assert np.array_equal(rg[m], rank_among_equal(k[:200][m], 50))


def test_neighbours_in_the_sampling_sequence_cancel_errors(lit_room):
    """A 16 x 16 grid of floor points beside the block, where the emitter is partly hidden,
    shaded with 48 seeds numbered in Z order and numbered at random: the points' own spread is
    the same (within 10 %), but the means of 4 x 4 blocks spread less in Z order: at least
    10 % for C1 (measured 28 %), 8 % for F4 (measured 18 %). F4's gain depends on the solution
    its rays are spread over: over solver seeds 1-6 it is 10-23 % (C1's 25-28 %), so the
    bound sits below the least of them."""
    sc, sol = lit_room
    x, n, p = penumbra_grid(sc)
    ix, iy = np.tile(np.arange(16), 16), np.repeat(np.arange(16), 16)
    blk = (iy // 4) * 4 + ix // 4
    z = z_order_ranks(ix, iy)
    scrambled = np.random.default_rng(5).permutation(len(x))
    for method, rays in (("F", 4), ("C", 1)):
        spread = {}
        for name, seq in (("z", z), ("scrambled", scrambled)):
            runs = np.array([shade_points(sol, x, n, p, LocalPassSettings(
                method=method, rays=rays, seed=s), sequence=seq).irradiance.mean(axis=1)
                for s in range(48)])
            blocks = np.stack([np.bincount(blk, weights=r) / 16 for r in runs])
            spread[name] = (runs.std(axis=0).mean(), blocks.std(axis=0).mean())
        assert spread["z"][0] > 0
        assert 0.9 < spread["z"][0] / spread["scrambled"][0] < 1.1, (method, spread)
        assert spread["z"][1] < {"F": 0.92, "C": 0.9}[method] * spread["scrambled"][1], \
            (method, spread)


def test_uncertainty_allocation_shares_the_budget_over_points(lit_room):
    """With ``ray_allocation='uncertainty'`` E's and F's draws per point follow the spread of
    the point's leaf's light (:meth:`LocalPass.point_draws`): over penumbra points beside the
    block and points in the open far from it, the mean is the budget (within 5 %), every point
    draws at least once, and penumbra points draw at least 1.5 x as often as open ones
    (measured with 16 rays: E 16.2 against 9.6, F 16.5 against 6.5). The paper's allocation
    draws exactly ``rays`` everywhere."""
    sc, sol = lit_room
    xp, n_p, pp = penumbra_grid(sc)
    rng = np.random.default_rng(8)
    xf, nf, pf = points_on(sc, floor_polys(sc), rng, 60)
    far = np.hypot(xf[:, 0] - 0.45, xf[:, 1] - 0.5) > 0.4
    xf, nf, pf = xf[far][:256], nf[far][:256], pf[far][:256]
    x, n, p = np.vstack([xp, xf]), np.vstack([n_p, nf]), np.concatenate([pp, pf])
    lp = LocalPass(sol)
    _, leaf = lp.locate(x, n, p)
    ul, cnt = np.unique(leaf, return_counts=True)
    for method in ("E", "F"):
        st = LocalPassSettings(method=method, rays=16, ray_allocation="uncertainty")
        res = lp.shade(x, n, p, st)
        d = lp.point_draws(leaf, ul, cnt, st, method)
        assert d.min() >= 1
        assert d.mean() == pytest.approx(16, rel=0.05)
        pen, opn = d[:len(xp)].mean(), d[len(xp):].mean()
        assert pen > 1.5 * opn and opn < 16, (method, pen, opn)
        assert res.stats["draws"] == d.sum()
        fixed = LocalPassSettings(method=method, rays=16)
        assert np.all(lp.point_draws(leaf, ul, cnt, fixed, method) == 16)
        assert lp.shade(x, n, p, fixed).stats["draws"] == 16 * len(x)
    # The budget is the paper's: over points on every surface (some with nothing to sample),
    # the draws actually made match the paper's allocation's within 3 % (measured 1.2 %; exactly
    # at 1 ray).
    xa, na, pa = points_on(sc, np.arange(len(sc.poly_nverts)), rng, 12)
    for method in ("E", "F"):
        for rays in (1, 4, 16):
            made = {a: lp.shade(xa, na, pa, LocalPassSettings(
                method=method, rays=rays, ray_allocation=a)).stats["draws"]
                for a in ("contribution", "uncertainty")}
            if rays == 1:
                assert made["uncertainty"] == made["contribution"], (method, made)
            else:
                assert made["uncertainty"] == pytest.approx(made["contribution"], rel=0.03), \
                    (method, rays, made)


def test_uncertainty_allocation_shares_the_budget_by_weight(lit_room):
    """Points with ``weights`` (an edge pixel's groups, by coverage): the budget is ``rays`` per
    unit of weight (the draws of the points with something to sample sum to 16 x their weights
    within 5 %; measured E +1.1 %, F +2.9 %), a point's draws go as its weight (the same
    penumbra points at weight 1/4 draw a quarter as often, within 15 %, measured 0.251 and
    0.250; rounding and the floor of 1 move it), a point of weight 0 still draws once, weights
    of 1 draw as no weights and weights of 1/2 half as often (within 10 %, measured +6 %: more
    points sit at the floor of 1); weights outside [0, 1], NaN or of the wrong length are
    refused."""
    sc, sol = lit_room
    xp, n_p, pp = penumbra_grid(sc)
    x, n, p = np.vstack([xp, xp]), np.vstack([n_p, n_p]), np.concatenate([pp, pp])
    w = np.concatenate([np.ones(len(xp)), np.full(len(xp), 0.25)])
    w[0] = 0.0
    lp = LocalPass(sol)
    _, leaf = lp.locate(x, n, p)
    ul, cnt = np.unique(leaf, return_counts=True)
    for method in ("E", "F"):
        st = LocalPassSettings(method=method, rays=16, ray_allocation="uncertainty")
        res = lp.shade(x, n, p, st, weights=w)               # (prepares the walk)
        d = lp.point_draws(leaf, ul, cnt, st, method, weights=w)
        assert d.min() >= 1 and d[0] == 1
        assert d[1:].sum() == pytest.approx(16 * w[1:].sum(), rel=0.05), (method, d.sum())
        k = len(xp)
        assert d[k + 1:].sum() == pytest.approx(0.25 * d[1:k].sum(), rel=0.15), method
        # without weights the classes are the leaves: equal draws on a leaf, and the same
        # draws as weights of 1 (classes of (leaf, weight) pairs); weights of 1/2 everywhere
        # halve the budget (rays per unit of weight)
        d0 = lp.point_draws(leaf, ul, cnt, st, method)
        assert all(len(np.unique(d0[leaf == u])) == 1 for u in ul)
        assert np.array_equal(d0, lp.point_draws(leaf, ul, cnt, st, method,
                                                 weights=np.ones(len(x))))
        dh = lp.point_draws(leaf, ul, cnt, st, method, weights=np.full(len(x), 0.5))
        assert dh.sum() == pytest.approx(0.5 * d0.sum(), rel=0.1)       # measured +6 %: floors of 1
        assert res.stats["draws"] == d.sum()
        # the paper's allocation ignores weights: exactly rays per point
        fixed = LocalPassSettings(method=method, rays=16)
        assert shade_points(sol, x, n, p, fixed, weights=w).stats["draws"] == 16 * len(x)
    for bad in (w[:-1], np.where(w == 1, -1.0, w), np.where(w == 1, np.nan, w), w + 0.5):
        with pytest.raises(ValueError, match="weights"):
            shade_points(sol, x, n, p, st, weights=bad)
    # checked against all the points, before those on no polygon (-1) are set aside
    p_none = p.copy(); p_none[-1] = -1
    with pytest.raises(ValueError, match=f"weights must be {len(x)} values"):
        shade_points(sol, x, n, p_none, st, weights=w[:-1])


def test_uncertainty_allocation_lowers_F_s_noise_at_equal_rays(lit_room):
    """F with 8 rays at a 16 x 16 grid of floor points beside the block, 48 seeds: rays by
    contribution x a ray's standard deviation spread the points' values at least 20 % less than
    the paper's rays by contribution (measured 24.5 % less), around the same mean (within 1 %).
    The standard deviation is Laplace's over the global pass's nominal ray count per link
    (``LocalPass.ray_spread``), not over each link's effective count of solid-angle-weighted
    rays, which would tell the allocation more."""
    sc, sol = lit_room
    x, n, p = penumbra_grid(sc)
    spread, mean = {}, {}
    for alloc in ("contribution", "uncertainty"):
        runs = np.array([shade(sol, x, n, p, "F", rays=8, seed=s, ray_allocation=alloc)
                         .irradiance.mean(axis=1) for s in range(48)])
        spread[alloc], mean[alloc] = runs.std(axis=0).mean(), runs.mean()
    assert spread["uncertainty"] < 0.8 * spread["contribution"], spread
    assert mean["uncertainty"] == pytest.approx(mean["contribution"], rel=0.01)
    with pytest.raises(SceneError, match="ray allocation"):
        shade(sol, x[:4], n[:4], p[:4], "F", ray_allocation="visibility")


def test_E_casts_exactly_N_rays_per_point(lit_room):
    """Every point that receives light through some link (all but the block's bottom face,
    which faces the floor it stands on) draws exactly N times; every draw casts a ray except the
    rare draws on a link whose source faces away from that point (its plane crosses the leaf),
    which need none. The hidden pairs' draws (:mod:`core.local_pass.hidden`) come on top."""
    sc, sol = lit_room
    nrm, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    bottom = (nrm[:, 2] < -0.99) & (np.abs(sc.poly_vertices[:, :, 2]).max(axis=1) < 1e-12)
    polys = np.nonzero(~bottom)[0][:-1]
    x, n, p = points_on(sc, polys, np.random.default_rng(12), 6)
    for N in (1, 7, 16):
        res = shade(sol, x, n, p, "E", rays=N)
        st = res.stats
        assert st["draws"] == N * len(x)
        hidden = st.get("hidden_rays", 0)
        assert st["shadow_rays"] == st["draws"] - st["draws_without_ray"] + hidden
        assert st["draws_without_ray"] <= 0.02 * st["draws"]
        f = shade(sol, x, n, p, "F", rays=N)
        assert 0 < f.stats["shadow_rays"] - f.stats.get("hidden_rays", 0) <= N * len(x)


def test_without_occluders_F_casts_no_ray_and_equals_B():
    """A closed box whose ceiling emits: nothing between any two surfaces."""
    sc = scenes.box_with_emitter(rho=0.6, emission=10.0, subdivide=1)
    sol = solver.solve(sc, FAST)
    fv = (sol.links.flags & FULLY_VISIBLE) > 0
    assert fv.all()                          # shaft culling proved every link unoccluded
    x, n, p = points_on(sc, np.arange(sc.n_polygons), np.random.default_rng(13), 20)
    b = shade(sol, x, n, p, "B")
    f = shade(sol, x, n, p, "F", rays=16)
    assert f.stats["shadow_rays"] == 0
    np.testing.assert_array_equal(f.radiosity, b.radiosity)
    e = shade(sol, x, n, p, "E", rays=16)
    assert e.stats["shadow_rays"] == 16 * len(x)
    # ... and E's rays all pass, so E equals B too (up to the round-off of the correction).
    np.testing.assert_allclose(e.radiosity, b.radiosity, rtol=1e-12)


# ------------------------------------------------------------------------------ boundaries
def test_points_on_edges_and_element_boundaries_are_finite_and_continuous():
    """The shared edge of the floor and a wall, a polygon corner and leaf-element boundaries:
    values at the boundary equal the limit from inside (approached to 1e-9 of the box size) and
    do not jump across leaf edges. No occluder, so C equals B (V = 1 everywhere)."""
    sc = scenes.box_with_emitter(rho=0.5, emission=10.0, subdivide=1)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-4, min_element_area=1e-3))
    fl = floor_polys(sc)[0]
    up = np.array([0.0, 0, 1])
    # the floor-wall edge y = 0 at x = 0.37, approached from inside the floor
    base = np.array([0.37, 0.0, 0.0])
    deltas = np.array([0.0, 1e-9, 1e-7, 1e-5, 1e-3])
    x = base + deltas[:, None] * np.array([0, 1.0, 0])
    n = np.tile(up, (len(x), 1))
    p = np.full(len(x), fl)
    for method in "BCF":
        H = shade(sol, x, n, p, method, rays=4).irradiance.mean(axis=1)
        assert np.all(np.isfinite(H)) and np.all(H > 0)
        np.testing.assert_allclose(H[0], H[1], rtol=1e-6)        # the edge is the limit
        np.testing.assert_allclose(H[:4], H[0], rtol=1e-3)
    # the corner (0, 0, 0)
    Hc = shade(sol, np.zeros((1, 3)), up[None], [fl], "B").irradiance
    Hc2 = shade(sol, np.full((1, 3), 1e-8) * [1, 1, 0], up[None], [fl], "B").irradiance
    assert np.all(np.isfinite(Hc)) and np.allclose(Hc, Hc2, rtol=1e-5)
    # leaf boundaries of the floor: points at +- 1e-9 across every leaf edge midpoint
    nd = sol.hierarchy.nodes
    side = sol.hierarchy.sides.front_side[fl]
    leaves = np.nonzero((nd.kind[: nd.n] == ELEMENT) & (nd.child_start[: nd.n] < 0)
                        & (nd.side[: nd.n] == side))[0]
    assert len(leaves) > 4
    v = nd.verts[leaves]
    mids = 0.5 * (v + np.roll(v, -1, axis=1)).reshape(-1, 3)
    inside = (mids[:, 0] > 1e-6) & (mids[:, 0] < 1 - 1e-6) & (mids[:, 1] > 1e-6) & (mids[:, 1] < 1 - 1e-6)
    mids = mids[inside]
    cen = np.repeat(nd.centroid[leaves], 4, axis=0)[inside]
    into = (cen - mids) / np.linalg.norm(cen - mids, axis=1, keepdims=True)
    a, b = mids + 1e-9 * into, mids - 1e-9 * into
    nn = np.tile(up, (len(a), 1))
    pp = np.full(len(a), fl)
    # Across a leaf edge the two leaves gather through different link lists (sources at other
    # levels of their hierarchies, opened to other depths), which may differ by the opening
    # tolerance; no jump beyond 0.5 %, and the point on the edge takes one side's value (to the
    # form-factor fits' tolerance, 1e-3: each call decides from its own points where to fit).
    for method in "BC":
        Ha = shade(sol, a, nn, pp, method, rays=4).irradiance
        Hb = shade(sol, b, nn, pp, method, rays=4).irradiance
        Hm = shade(sol, mids, nn, pp, method, rays=4).irradiance
        assert np.all(np.isfinite(Hm)) and np.all(Hm > 0)
        np.testing.assert_allclose(Ha, Hb, rtol=5e-3)
        near = np.minimum(np.abs(Hm - Ha), np.abs(Hm - Hb)).max(axis=1) / Hm.max(axis=1)
        assert near.max() < 2e-3


# ------------------------------------------------------------------------------ textures
def test_texture_reflectance_is_used_at_the_point():
    sc = room(rho=0.5, block=False)
    fl = floor_polys(sc)[0]
    tex = np.zeros((2, 2, 3)); tex[0, 0] = 0.9; tex[1, 1] = 0.9; tex[0, 1] = 0.1; tex[1, 0] = 0.1
    sc.material_names = ["walls", "floor"]
    sc.material_texture = [None, tex]
    sc.poly_material = np.zeros(sc.n_polygons, np.int32); sc.poly_material[fl] = 1
    sc.poly_uv = np.zeros((sc.n_polygons, 4, 2))
    sc.poly_uv[fl] = [[0, 0], [1, 0], [1, 1], [0, 1]]
    sc.poly_reflectance[fl] = 0.5                       # the texture's mean
    sol = solver.solve(sc, FAST)
    x = np.array([[0.4, 0.4, 0.0]] * 2)
    n = np.tile([0.0, 0, 1], (2, 1))
    uv = np.array([[0.25, 0.25], [0.75, 0.25]])         # bottom-left texel 0.1, bottom-right 0.9
    for method in "ABF":
        r = shade_points(sol, x, n, [fl, fl], LocalPassSettings(method=method), uv=uv)
        H = r.irradiance
        if method in "AB":                      # deterministic: the same point, the same H
            np.testing.assert_allclose(H[0], H[1], rtol=1e-12)
        np.testing.assert_allclose(r.radiosity[:, 0], [0.1 * H[0, 0], 0.9 * H[1, 0]], rtol=1e-12)
        # without uv the material's mean reflectance is used
        r0 = shade_points(sol, x[:1], n[:1], [fl], LocalPassSettings(method=method))
        np.testing.assert_allclose(r0.radiosity[0], 0.5 * r0.irradiance[0], rtol=1e-12)


# ------------------------------------------------------------------------------ plumbing
def test_statistics_errors_and_cancel(lit_room):
    sc, sol = lit_room
    x, n, p = points_on(sc, floor_polys(sc), np.random.default_rng(14), 30)
    r = shade(sol, x, n, p, "F")
    st = r.stats
    for k in ("method", "points", "pairs", "shadow_rays", "links_per_point",
              "shadow_rays_per_point", "seconds", "seconds_phases", "chunks"):
        assert k in st
    assert st["points"] == len(x) and st["pairs"] > 0
    assert st["shadow_rays_per_point"] == st["shadow_rays"] / len(x)
    assert set(st["seconds_phases"]) >= {"locate", "links", "form_factors", "rays", "sum"}
    with pytest.raises(SceneError):
        shade(sol, x, n, p, "Z")
    with pytest.raises(SceneError):
        shade(sol, x, n, p, "C", rays=0)
    with pytest.raises(SceneError, match="seed must be 0 or more"):
        shade(sol, x, n, p, "F", seed=-1)
    with pytest.raises(ValueError, match="sequence has 3 indices"):
        shade_points(sol, x, n, p, LocalPassSettings(method="F"), sequence=[0, 1, 2])
    ev = threading.Event(); ev.set()
    with pytest.raises(Cancelled):
        shade_points(sol, x, n, p, LocalPassSettings(method="C"), cancel=ev)
    with pytest.raises(SceneError, match="threads must be 0"):
        shade(sol, x, n, p, "F", threads=-1)
    # chunking and threads do not change the answer (tests/core/test_threads.py: every method)
    old = shading.GROUP_PAIRS
    try:
        shading.GROUP_PAIRS = 2000
        small = shade(sol, x, n, p, "F", chunk_pairs=50, threads=2)
        assert small.stats["chunks"] > 1 and small.stats["sampling_groups"] > 1
        one = shade(sol, x, n, p, "F", threads=1)
        assert one.stats["chunks"] == 1
    finally:
        shading.GROUP_PAIRS = old
    np.testing.assert_array_equal(one.irradiance, small.irradiance)


# ------------------------------------------------------------------------------ the reference
def test_cornell_box_against_the_cycles_reference(shared_dir, capsys):
    """Method C (16 rays per link) on the Cornell box renders within 2 % relative RMSE per pixel
    of the converged Cycles reference (which has 0.7 % noise of its own). For speed the image is
    rendered on every 4th 4x4 block (1/16 of the pixels, 4096 pixels, all over the image): the
    estimate of the full image's error on that sample. Every method's error is printed."""
    path = shared_dir / "scenes" / "cornell_box" / "REF_cornell_box.exr"
    if not path.is_file():
        pytest.skip("no Cornell box reference")
    try:
        import bpy                       # OpenImageIO comes with Blender (core never imports it)
        bpy.utils.expose_bundled_modules()
    except (ImportError, AttributeError):
        pass
    oiio = pytest.importorskip("OpenImageIO")
    inp = oiio.ImageInput.open(str(path))
    ref = np.asarray(inp.read_image(0, 0, 0, 3, "float"), np.float64)
    inp.close()
    from core import render
    sc = scenes.cornell_box(ref.shape[1], ref.shape[0])
    # The global solution limits C (its indirect light was 2-4 % low at the default tolerance):
    # a finer one.
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-5))
    H, W = ref.shape[:2]
    mask = np.zeros((H, W), bool)
    for by in range(0, H // 4, 4):
        for bx in range(0, W // 4, 4):
            mask[4 * by:4 * by + 4, 4 * bx:4 * bx + 4] = True
    out = {}
    bmask = mask[::4, ::4]
    blocks = lambda z: z.reshape(H // 4, 4, W // 4, 4, 3).mean(axis=(1, 3))[bmask]
    for method, rays in (("A", 1), ("B", 1), ("C", 16), ("D", 16), ("E", 16), ("F", 16)):
        img, st = render.render_image(sol, sc.camera, LocalPassSettings(method=method, rays=rays),
                                      pixels=mask)
        img = img.astype(np.float64)
        rr = float(np.sqrt(((img[mask] - ref[mask]) ** 2).mean()) / ref.mean())
        r4 = float(np.sqrt(((blocks(img) - blocks(ref)) ** 2).mean()) / ref.mean())
        out[method] = (rr, r4, st["shadow_rays_per_pixel"])
    with capsys.disabled():
        print("\nCornell box vs Cycles (1/16 of the pixels): method rrmse rrmse_4x4 rays/pixel")
        for m, (rr, r4, rays) in out.items():
            print(f"  {m}: {rr:.4f} {r4:.4f} {rays:.0f}")
    assert out["C"][0] <= 0.02, out
    assert all(np.isfinite(v[0]) for v in out.values())


def test_shadow_rays_measure_the_share_of_a_source_s_light_that_arrives(lit_room):
    """A shadow ray aims at a source's leaves by their power (area times radiosity,
    ``LocalPass.leaves_by_power``), so the share of rays that pass is the share of the source's
    *light* that reaches the point, ``sum_l A_l B_l V_l / sum_l A_l B_l``, the visibility the
    global pass stores too. Here: the left wall (lit unevenly by the ceiling emitter) seen from
    the floor beside the block, which hides part of it. Reference: every leaf of the wall, 1,024
    random rays each, weighted by its power; tolerance 4.5 standard errors of the difference
    (20,000 rays). The share of the wall's *area* that is seen differs by more than 10."""
    sc, sol = lit_room
    lp = LocalPass(sol)
    h = sol.hierarchy
    nd = h.nodes
    normal, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    wall = int(np.nonzero((normal[:, 0] > 0.99)
                          & (np.abs(sc.poly_vertices[:, :, 0]).max(axis=1) < 1e-12))[0][0])
    root = int(h.side_root[h.sides.front_side[wall]])
    leaves, todo = [], [root]
    while todo:
        k = todo.pop()
        if nd.child_start[k] < 0:
            leaves.append(k)
        else:
            todo.extend(range(nd.child_start[k], nd.child_start[k] + nd.child_count[k]))
    leaves = np.array(leaves)
    assert len(leaves) >= 16
    power = nd.area[leaves] * sol.B[leaves].mean(axis=1)
    share = power / power.sum()
    rng = np.random.default_rng(5)
    # the leaves are drawn by their share of the power, and u stays uniform
    M = 20000
    drawn, u = lp.leaves_by_power(np.full(M, root), rng.random(M))
    freq = np.bincount(drawn, minlength=nd.n)[leaves] / M
    assert np.all(np.abs(freq - share) < 4.5 * np.sqrt(share * (1 - share) / M) + 1e-12)
    assert abs(u.mean() - 0.5) < 4.5 * np.sqrt(1 / 12 / M)
    x = np.array([[0.45, 0.8, 0.0]])
    nx = np.array([[0.0, 0.0, 1.0]])
    eps = lp.caster.epsilon
    k = 1024
    y = points_on_polygons(np.repeat(nd.verts[leaves], k, axis=0),
                           np.repeat(nd.nverts[leaves], k), rng.random(k * len(leaves)),
                           rng.random(k * len(leaves))) \
        + np.repeat(nd.normal[leaves], k, axis=0) * eps
    open_ = ~lp.caster.segment_blocked(np.repeat(x + nx * eps, len(y), axis=0), y)
    v_leaf = open_.reshape(len(leaves), k).mean(axis=1)
    v_light = float((share * v_leaf).sum())
    se_ref = float(np.sqrt((share ** 2 * v_leaf * (1 - v_leaf) / k).sum()))
    v_area = float((nd.area[leaves] * v_leaf).sum() / nd.area[leaves].sum())
    blocked, valid, weight = lp.shadow_rays(x, nx, np.array([root]), rng.random(M),
                                            rng.random(M), rows=np.zeros(M, np.int64))
    assert valid.all()
    v = float(np.mean(1.0 - weight * blocked))
    se = np.sqrt(v * (1 - v) / M)
    assert abs(v - v_light) < 4.5 * np.hypot(se, se_ref), (v, v_light, v_area)
    assert abs(v_area - v_light) > 10 * np.hypot(se, se_ref), (v_area, v_light)
