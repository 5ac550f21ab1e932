"""The global pass's links against ray gathers (issue 29): the visibility estimator, coincident
polygons, clusters received by orientation, slopes handed to children, and the link audit on a
cluttered room, all before any row is rescaled."""
import numpy as np
import pytest

from core import solver
from core.clusters import ClusterReception
from core.form_factors import point_to_polygon
from core.geometry import polygon_normals_areas, triangle_solid_angle
from core.hierarchy import CLUSTER, ELEMENT, PRIMARY, Hierarchy, Sides
from core.link_audit import LeafGather, chain_links, sample_leaves
from core.sampling import polygon_solid_angle_samples, spherical_triangle_directions
from core.scene import Scene
from core.settings import SolverSettings
from core.visibility import RayCaster
from tools import scenes


def leaves(sol):
    nd = sol.nodes
    return np.nonzero((nd.kind[: nd.n] == ELEMENT) & (nd.child_start[: nd.n] < 0))[0]


# ------------------------------------------------------------------------------ sampling
def test_spherical_triangle_directions_are_uniform_in_solid_angle():
    """Arvo's sampler: every direction inside the triangle, and each of its four midpoint
    sub-triangles takes its share of the solid angle (within 4 standard deviations)."""
    a, b, c = (np.array(v, float) / np.linalg.norm(v) for v in
               ([1, 0.2, 0.1], [0.1, 1, 0.3], [0.2, 0.3, 1]))
    N = 200_000
    rng = np.random.default_rng(0)
    d = spherical_triangle_directions(np.tile(a, (N, 1)), np.tile(b, (N, 1)),
                                      np.tile(c, (N, 1)), rng.random(N), rng.random(N))

    def inside(x, y, z):
        return ((d @ np.cross(x, y)) * (z @ np.cross(x, y)) >= -1e-12) \
            & ((d @ np.cross(y, z)) * (x @ np.cross(y, z)) >= -1e-12) \
            & ((d @ np.cross(z, x)) * (y @ np.cross(z, x)) >= -1e-12)

    assert inside(a, b, c).all()
    m = lambda x, y: (x + y) / np.linalg.norm(x + y)
    ab, bc, ca = m(a, b), m(b, c), m(c, a)
    total = triangle_solid_angle(a, b, c)
    for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)):
        share = triangle_solid_angle(*t) / total
        got = inside(*t).mean()
        assert abs(got - share) < 4 * np.sqrt(share * (1 - share) / N), (got, share)


@pytest.mark.parametrize("near", [False, True])
def test_solid_angle_samples_estimate_the_point_form_factor(near):
    """The weights of polygon_solid_angle_samples over pi average to the exact point form
    factor, for a far polygon (sampled by area) and one whose edge passes 1e-3 from the point
    (where area samples' kernel cos cos / r^2 has no bounded variance; these weights do)."""
    rng = np.random.default_rng(1)
    x = np.zeros(3)
    n = np.array([0.0, 0.0, 1.0])
    if near:
        V = np.array([[0.001, -1, 0], [0.001, 1, 0], [0.001, 1, 2], [0.001, -1, 2]], float)
    else:
        V = np.array([[10, 0, 5], [10, 0.01, 5], [10, 0.01, 5.01], [10, 0, 5.01]], float)
    pn, _ = polygon_normals_areas(V[None], np.array([4]))
    if pn[0] @ (x - V[0]) < 0:
        V = V[[0, 3, 2, 1]]
        pn = -pn
    N = 200_000
    y, w = polygon_solid_angle_samples(np.tile(x, (N, 1)), np.tile(n, (N, 1)),
                                       np.tile(V, (N, 1, 1)), np.full(N, 4), np.tile(pn, (N, 1)),
                                       rng.random(N), rng.random(N))
    exact = point_to_polygon(x[None], n[None], V[None], np.array([4]), poly_normals=pn)[0]
    est = w.mean() / np.pi
    sd = w.std() / np.pi / np.sqrt(N)
    assert exact > 0
    assert abs(est - exact) < 4 * sd + 1e-12, (est, exact, sd)
    assert np.abs((y - V[0]) @ pn[0]).max() < 1e-12          # the points lie on the polygon
    if near:
        assert w.max() <= 2 * np.pi                           # bounded: omega cos <= 2 pi


# ---------------------------------------------------------------------------- visibility
def test_a_ray_sees_one_of_two_coincident_polygons():
    """Two unit squares in the plane z = 1 facing down, one over the other (a decal), and a
    point below: every ray towards either one meets exactly one of them first, so their
    transfers add up to one square's, not two (the open-segment test saw both)."""
    sq = np.array([[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]], float)       # faces -z
    sc = Scene.from_polygons(np.stack([sq, sq]), reflectance=0.5)
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.offset_scale)
    rng = np.random.default_rng(2)
    N = 4000
    o = np.column_stack([rng.uniform(0.2, 0.8, N), rng.uniform(0.2, 0.8, N), np.zeros(N)])
    t = np.column_stack([rng.uniform(0.05, 0.95, N), rng.uniform(0.05, 0.95, N), np.ones(N)])
    a = caster.sees(o, t, np.zeros(N, np.int64))
    b = caster.sees(o, t, np.ones(N, np.int64))
    assert np.all(a ^ b)
    # a wall in between blocks both
    wall = np.array([[[0, 0, 0.5], [1, 0, 0.5], [1, 1, 0.5], [0, 1, 0.5]]], float)
    sc2 = Scene.from_polygons(np.concatenate([sq[None], wall]), reflectance=0.5, two_sided=True)
    c2 = RayCaster(sc2.poly_vertices, sc2.poly_nverts, scene_size=sc2.offset_scale)
    assert not c2.sees(o, t, np.zeros(N, np.int64)).any()


# -------------------------------------------------------------------- cluster reception
def test_a_cluster_hands_a_two_sided_wall_its_light_on_the_lit_side():
    """A two-sided wall (two sides in one cluster) lit from its front: the front side takes the
    whole share, the back (whose normal points away) none, and the shares average to 1 by area
    for any direction, so the cluster receives the same power."""
    wall = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]], float)   # faces +z
    sc = Scene.from_polygons(wall, reflectance=0.5, two_sided=True)
    sides = Sides(sc)
    h = Hierarchy(sc, sides)
    root = h.root
    assert h.nodes.kind[root] == CLUSTER
    rng = np.random.default_rng(3)
    w = rng.normal(size=(50, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    rec = ClusterReception(h, np.full(50, root), w)
    front, back = sides.front_side[0], sides.back_side[0]
    sf = rec.share(np.arange(50), np.full(50, front))
    sb = rec.share(np.arange(50), np.full(50, back))
    np.testing.assert_allclose(0.5 * (sf + sb), 1.0, rtol=1e-12)
    up = ClusterReception(h, np.array([root]), np.array([[0.0, 0.0, 1.0]]))
    assert up.share(np.array([0]), np.array([front]))[0] == pytest.approx(2.0)
    assert up.share(np.array([0]), np.array([back]))[0] == pytest.approx(0.0, abs=1e-12)


def shelf_room():
    """An 8 x 8 x 3 m room whose x = 0 wall glows, and in its far corner a shelf of four planks
    (1 x 0.4 x 0.02 m, 8 cm apart): the planks' inner faces see the room only through the
    gaps, and the room's walls light the shelf as one cluster."""
    room = scenes.box_faces([0, 0, 0], [8, 8, 3], inward=True, subdivide=2)
    parts = [room] + [scenes.box_faces([6.5, 6.0, z], [7.5, 6.4, z + 0.02], inward=False)
                      for z in (0.5, 0.6, 0.7, 0.8)]
    verts = np.concatenate(parts)
    em = np.zeros((len(verts), 3))
    em[:len(room)][np.isclose(room[:, :, 0], 0).all(axis=1)] = 5.0
    return Scene.from_polygons(verts, reflectance=0.6, emission=em), len(room)


def test_a_receiving_cluster_hands_each_side_the_light_that_reaches_it():
    """The light that the shelf receives as a cluster, per group of its faces (the top plank's
    top, the inner planks' tops, the bottoms, the edges), against 4,096 cosine rays from each
    leaf (the radiosity of the leaves they hit in those links' sources), summed over six
    seeds. The links' own rays hand the light to the faces they started from, so the faces
    hidden between the planks get what the gaps let in: each group's share of the shelf's
    light within 6 % of the rays' (measured 0.976-1.040), the shelf's total within 8 %
    (1.046). By orientation alone the top takes 0.63 of its share and the hidden inner tops
    1.90, which the last assertion checks the test can tell apart."""
    from core.hierarchy import ReceptionSamples
    sc, n_room = shelf_room()
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.offset_scale)
    groups = ("top", "inner tops", "bottoms", "edges")
    stored = {"rays": np.zeros(4), "orientation": np.zeros(4)}
    rays = np.zeros(4)
    for seed in range(6):
        sol = solver.solve(sc, SolverSettings(row_normalisation=False, refine_tolerance=2e-3,
                                              seed=seed, threads=1))
        assert sol.stats["reception_samples"] > 0
        nd = sol.nodes
        lf = leaves(sol)
        shelf = lf[sol.hierarchy.sides.polygon[nd.side[lf]] >= n_room]
        nz = nd.normal[shelf, 2]
        z = nd.centroid[shelf, 2]
        group = np.select([(nz > 0.9) & (z > 0.81), nz > 0.9, nz < -0.9], [0, 1, 2], 3)
        a = nd.area[shelf]
        for how in ("rays", "orientation"):
            if how == "orientation":
                sol.reception = ReceptionSamples()
            g = LeafGather(sol, caster, shelf, rays=4096, rng=np.random.default_rng(seed))
            m = (nd.kind[sol.links.recv[g.link]] == CLUSTER) & (g.kind >= 1) & (g.kind <= 2)
            st = np.bincount(g.owner[m], weights=g.stored_light[m], minlength=len(shelf))
            stored[how] += np.bincount(group, weights=st * a, minlength=4)
            if how == "rays":
                ry = np.bincount(g.owner[m], weights=g.ray_light[m], minlength=len(shelf))
                rays += np.bincount(group, weights=ry * a, minlength=4)
    assert np.all(rays > 0)
    total = stored["rays"].sum() / rays.sum()
    assert total == pytest.approx(1.0, abs=0.08)
    ratio = stored["rays"] / rays / total
    assert np.all(np.abs(ratio - 1) < 0.06), dict(zip(groups, ratio.round(3)))
    by_orientation = stored["orientation"] / rays / total
    assert by_orientation[0] < 0.8 and by_orientation[1] > 1.4, \
        dict(zip(groups, by_orientation.round(3)))


def test_a_saved_solution_keeps_where_its_clusters_hand_their_light(tmp_path):
    """Solution.reception survives save and load bit for bit, and the link audit's transfer
    to the shelf's leaves (which reads it) is the same from the file."""
    from core.hierarchy import Solution
    sc, n_room = shelf_room()
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-3, threads=1))
    assert len(sol.reception) > 100
    sol.save(tmp_path / "s.npz")
    back = Solution.load(tmp_path / "s.npz", sc)
    for k in ("link", "side", "share"):
        np.testing.assert_array_equal(getattr(back.reception, k), getattr(sol.reception, k))
    lf = leaves(sol)
    shelf = lf[sol.hierarchy.sides.polygon[sol.nodes.side[lf]] >= n_room]
    owner, link = chain_links(sol, shelf)
    np.testing.assert_array_equal(solver.leaf_transfer(back, shelf[owner], link),
                                  solver.leaf_transfer(sol, shelf[owner], link))


# ------------------------------------------------------------------------------- the audit
def cluttered_room(seed=0):
    """A 4 x 4 x 2.5 m room whose x = 0 wall glows, with a row of five chairs (a seat, a back and
    four legs of thin boxes each) between it and the far wall x = 4."""
    rng = np.random.default_rng(seed)
    room = scenes.box_faces([0, 0, 0], [4, 4, 2.5], inward=True, subdivide=2)
    parts = [room]
    for i in range(5):
        y0 = 0.3 + 0.75 * i
        x0 = 1.8 + rng.uniform(-0.2, 0.2)
        parts.append(scenes.box_faces([x0, y0, 0.45], [x0 + 0.45, y0 + 0.45, 0.5], inward=False))
        parts.append(scenes.box_faces([x0 + 0.4, y0, 0.5], [x0 + 0.45, y0 + 0.45, 1.0],
                                      inward=False))
        for lx, ly in ((0, 0), (0.4, 0), (0, 0.4), (0.4, 0.4)):
            parts.append(scenes.box_faces([x0 + lx, y0 + ly, 0.0],
                                          [x0 + lx + 0.05, y0 + ly + 0.05, 0.45], inward=False))
    verts = np.concatenate(parts)
    em = np.zeros((len(verts), 3))
    em[:len(room)][np.isclose(room[:, :, 0], 0).all(axis=1)] = 5.0
    return Scene.from_polygons(verts, reflectance=0.6, emission=em)


@pytest.fixture(scope="module")
def clutter_solution():
    return solver.solve(cluttered_room(), SolverSettings(row_normalisation=False))


def test_far_wall_rows_match_a_ray_gather_behind_the_chairs(clutter_solution):
    """Issue 29: every leaf of the far wall, seen past the chairs, against 4,096 cosine rays from
    its points: the row of its links and its ancestors' (slopes and orientation included, no
    rescaling) within 7 % of the share of its hemisphere that the rays find covered, 2 % on
    average; and no more than 0.5 % of the rays' hits in no link's source. Measured: 0.959 to
    1.061, mean 1.006, the extremes on leaves along the floor and ceiling edges. A receiver
    that hands every leaf its average irradiance gives 0.83-1.33 here."""
    sol = clutter_solution
    nd = sol.nodes
    lf = leaves(sol)
    far = lf[np.isclose(nd.centroid[lf, 0], 4.0) & (nd.normal[lf, 0] < -0.9)]
    assert len(far) > 50
    caster = RayCaster(sol.scene.poly_vertices, sol.scene.poly_nverts,
                       scene_size=sol.scene.offset_scale)
    g = LeafGather(sol, caster, far, rays=4096, rng=np.random.default_rng(1))
    stored, _ = g.row_sums()
    ratio = stored / g.covered
    assert np.all(np.abs(ratio - 1) < 0.07), (ratio.min(), ratio.max())
    assert abs(ratio.mean() - 1) < 0.02, ratio.mean()
    assert g.uncovered.mean() < 0.005, g.uncovered.mean()


def test_cluttered_room_links_agree_with_rays_by_kind(clutter_solution):
    """Per link kind, the summed stored F V of leaves sampled by area over the rays' estimate,
    within 4 % (element-element) and 10 % (cluster links); and the light the element links
    bring (F V times the source's radiosity) over the radiosity of the leaves the rays hit
    within 4 % (measured 1.001)."""
    sol = clutter_solution
    caster = RayCaster(sol.scene.poly_vertices, sol.scene.poly_nverts,
                       scene_size=sol.scene.offset_scale)
    rng = np.random.default_rng(4)
    g = LeafGather(sol, caster, sample_leaves(sol, 200, rng), rays=2048, rng=rng)
    s = g.summary()
    assert s["kinds"]["element-element"]["ratio"] == pytest.approx(1.0, abs=0.04)
    assert s["kinds"]["cluster-element"]["ratio"] == pytest.approx(1.0, abs=0.10)
    assert s["kinds"]["element-element"]["light_ratio"] == pytest.approx(1.0, abs=0.04)
    assert s["doubly_covered"] == 0.0
    assert sol.stats["row_correction"]["applied"] is False


def test_chain_links_are_the_leaf_and_its_ancestors_links():
    sol = solver.solve(scenes.box_with_emitter(subdivide=2), SolverSettings())
    lf = leaves(sol)[:20]
    owner, link = chain_links(sol, lf)
    nd = sol.nodes
    for i, L in enumerate(lf):
        anc = []
        x = L
        while x >= 0:
            anc.append(x)
            x = nd.parent[x]
        want = np.sort(np.nonzero(np.isin(sol.links.recv, anc))[0])
        np.testing.assert_array_equal(np.sort(link[owner == i]), want)


# ------------------------------------------------------------- what refinement keeps
def slatted_screen():
    """A glowing unit square at x = 0 facing a receiving one at x = 1, with a screen of eight
    horizontal slats (0.1 deep, 0.1 high, 0.025 apart) half way: about a fifth of the
    transfer gets through, spread thinly over every pair of elements. Only the receiver
    reflects, so its irradiance is the emitter's transfer alone."""
    def quad(x, flip):
        q = np.array([[x, 0, 0], [x, 1, 0], [x, 1, 1], [x, 0, 1]], float)
        return q[::-1] if flip else q
    parts = [quad(0.0, False)[None], quad(1.0, True)[None]]
    for i in range(8):
        z = i / 8
        parts.append(scenes.box_faces([0.45, -0.2, z + 0.0125], [0.55, 1.2, z + 0.1125],
                                      inward=False))
    verts = np.concatenate(parts)
    em = np.zeros((len(verts), 3))
    em[0] = 1.0
    rho = np.zeros((len(verts), 3))
    rho[1] = 0.5
    return Scene.from_polygons(verts, reflectance=rho, emission=em)


@pytest.mark.parametrize("tolerance", [1e-3, 3e-4])
def test_transfer_through_a_slatted_screen_is_unbiased_over_seeds(tolerance):
    """Issue 29: the receiver's irradiance, averaged over 32 seeds of the visibility rays,
    within three standard errors (and 5 %) of a brute-force gather of 2M cosine rays.

    A pair whose 16 rays all agree is kept where one whose rays disagree is split; if the
    kept pair kept those rays' verdict, a pair a tenth visible would be kept dark nine times
    in ten and split (not kept bright) the tenth. Measured with that: 0.61 (1e-3) and 0.55
    (3e-4) of the truth; with a second, independent draw for the kept pairs' V: 1.01 and
    1.00, 0.2 standard errors off."""
    sc = slatted_screen()
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.offset_scale)
    rng = np.random.default_rng(0)
    N = 2_000_000
    p = np.stack([np.full(N, 1.0 - 1e-6), rng.random(N), rng.random(N)], axis=1)
    from core.sampling import cosine_directions
    d = cosine_directions(np.tile([-1.0, 0.0, 0.0], (N, 1)), rng.random(N), rng.random(N))
    _, poly, *_ = caster.intersect(p, d)
    reference = np.mean(poly == 0)
    H = []
    for seed in range(32):
        sol = solver.solve(sc, SolverSettings(seed=seed, refine_tolerance=tolerance,
                                              refine_passes=1, threads=1))
        nd = sol.nodes
        lf = leaves(sol)
        rec = lf[np.isclose(nd.centroid[lf, 0], 1.0)]
        H.append(np.sum(sol.H_down[rec, 0] * nd.area[rec]) / nd.area[rec].sum())
    mean, se = np.mean(H), np.std(H) / np.sqrt(len(H))
    assert abs(mean - reference) < 3 * se + 1e-3 * reference, (mean, se, reference)
    assert mean == pytest.approx(reference, rel=0.05)


def test_a_later_pass_weighs_the_rays_that_decided_each_link(refiners):
    """A partly hidden link's V weighs its own rays by the radiosity where they arrive
    (``Refiner.reweigh_visibility``, ``Refiner.remeasure``), not a fresh set: a pass drops the
    pairs whose rays were all blocked, so the kept pairs' rays are on average above the kept
    pairs' true visibility by what the dropped ones lose, and fresh rays for the kept pairs
    alone lose the dropped pairs' light (roomfront's links and dropped pairs against 256 rays
    each: stored 0.987 of the true transfer with fresh rays, 0.994 with the same). The final
    links' V, effective ray count and Vg are the same bits as their rays weighted by the
    radiosity the solver last weighed them with, whichever round and draw measured them; with
    an even radiosity the same rays give V = Vg, the stored Vg."""
    sol = solver.solve(slatted_screen(), SolverSettings(refine_tolerance=3e-4, refine_passes=2,
                                                        threads=1))
    ref = refiners[0]
    lk = sol.links
    ks = sol.nodes.kind[lk.src]
    part = np.nonzero(((ks == ELEMENT) | (ks == CLUSTER)) & (lk.V > 0) & (lk.V < 1)
                      & np.isfinite(ref.link_neff))[0]
    codes = ref.link_stream[part]
    assert len(part) > 100 and len(np.unique(codes)) > 3          # several rounds and draws
    assert len(np.unique(codes >> 32)) == 2                       # and both passes
    assert np.any(codes & 0xFF == 1)                              # second draws among them
    assert ref.radiance is not None and np.ptp(ref.radiance) > 0
    V, n_eff, Vg = ref.reweigh_visibility(lk.recv[part], lk.src[part], codes)
    np.testing.assert_array_equal(V, lk.V[part])
    np.testing.assert_array_equal(Vg, lk.Vg[part])
    np.testing.assert_array_equal(n_eff, ref.link_neff[part])
    ref.radiance = np.ones(sol.nodes.n)
    V, n_eff, Vg = ref.reweigh_visibility(lk.recv[part], lk.src[part], codes)
    np.testing.assert_array_equal(Vg, lk.Vg[part])
    np.testing.assert_allclose(V, Vg, rtol=1e-12)
    assert np.any(V != lk.V[part])                  # the solved light weighed them


def test_the_local_pass_gathers_the_light_of_hidden_pairs():
    """The pairs refinement dropped because all their rays were blocked stay in the solution
    (``Solution.hidden``) and E and F gather their light at the point
    (:mod:`core.local_pass.hidden`). Behind the slatted screen a quarter of the receiver's
    light comes through such pairs: F32 at 64 points on the receiver, averaged over 16
    solution seeds, against 40k cosine rays per point. Measured: 1.014 of the truth
    (standard error 0.016; F64 over 32 seeds: 0.991, 0.008), and 0.75 without the hidden
    pairs, whose light F's fresh rays for the kept links do not make up for."""
    from core.hierarchy import HiddenPairs
    from core.local_pass import shade_points
    from core.sampling import cosine_directions
    from core.settings import LocalPassSettings
    sc = slatted_screen()
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.offset_scale)
    g = (np.arange(8) + 0.5) / 8
    yy, zz = np.meshgrid(g, g)
    P = np.stack([np.full(64, 1.0), yy.ravel(), zz.ravel()], axis=1)
    normals = np.tile([-1.0, 0.0, 0.0], (64, 1))
    poly = np.ones(64, np.int64)
    rng = np.random.default_rng(0)
    K = 40_000
    truth = np.empty(64)
    for i in range(64):
        d = cosine_directions(np.tile(normals[i], (K, 1)), rng.random(K), rng.random(K))
        _, hit, *_ = caster.intersect(np.tile(P[i] - [1e-6, 0.0, 0.0], (K, 1)), d)
        truth[i] = np.mean(hit == 0)
    with_hidden, without = [], []
    for seed in range(16):
        sol = solver.solve(sc, SolverSettings(seed=seed, refine_tolerance=3e-4, refine_passes=1,
                                              threads=1))
        assert len(sol.hidden) > 50 and sol.stats["hidden_pairs"] == len(sol.hidden)
        if seed == 0:
            # a pair's source is primary as the refiner saw it: the emitter, or a cluster
            # holding it; D (primary light only) draws among those pairs
            nd = sol.nodes
            src = sol.hidden.src.astype(np.int64)
            first = np.nonzero(sol.hierarchy.side_order == sol.hierarchy.sides.front_side[0])[0][0]
            holds = np.where(nd.kind[src] == CLUSTER,
                             (nd.side_start[src] <= first) & (first < nd.side_end[src]),
                             sol.hierarchy.sides.polygon[np.maximum(nd.side[src], 0)] == 0)
            np.testing.assert_array_equal((sol.hidden.flags & PRIMARY) > 0, holds)
            assert holds.any()
            d = shade_points(sol, P, normals, poly,
                             LocalPassSettings(method="D", rays=8, seed=seed, threads=1))
            assert d.stats["hidden_rays"] > 0
        ls = LocalPassSettings(method="F", rays=32, seed=seed, threads=1)
        r = shade_points(sol, P, normals, poly, ls)
        assert r.stats["hidden_rays"] > 0
        with_hidden.append(r.irradiance[:, 0].mean())
        sol.hidden = HiddenPairs()
        del sol._local_pass
        without.append(shade_points(sol, P, normals, poly, ls).irradiance[:, 0].mean())
    ratio = np.mean(with_hidden) / truth.mean()
    se = np.std(with_hidden) / np.sqrt(len(with_hidden)) / truth.mean()
    assert abs(ratio - 1.0) < 0.04 and se < 0.02, (ratio, se)
    assert np.mean(without) / truth.mean() < 0.8, np.mean(without) / truth.mean()


def test_dropped_pairs_come_back_for_every_reason_a_kept_link_would_be_split():
    """A pair dropped because its rays were all blocked is revisited by a later pass wherever
    a kept link with the same numbers would be split there: its form factor's own uncertainty
    dF or its unoccluded transfer F above the threshold. Kept links are split for either
    reason; dropped pairs that came back only for a fraction of F lost the light of every
    pair that a few rays had wrongly found dark (the classroom's cluster pairs)."""
    from types import SimpleNamespace
    from core.refinement import Refiner
    ref = Refiner.__new__(Refiner)
    ref.h = SimpleNamespace(nodes=SimpleNamespace(area=np.ones(4)))
    ref.rho_max, ref.bmax, ref.weight = np.ones(4), np.ones(4), None
    ref.dropped_r = np.array([0, 1, 2])
    ref.dropped_s = np.array([3, 3, 3])
    ref.dropped_F = np.array([0.5, 2.0, 0.5])
    ref.dropped_dF = np.array([2.0, 0.5, 0.5])
    r, s = ref.revisit_dropped(1.0)
    np.testing.assert_array_equal(r, [0, 1])
    np.testing.assert_array_equal(s, [3, 3])
    np.testing.assert_array_equal(ref.dropped_r, [2])
    assert len(ref.dropped_F) == len(ref.dropped_dF) == 1


def cubes_behind_a_screen():
    """The slatted screen with, in place of the receiving square, 27 small cubes (6 cm, a
    3 x 3 x 3 grid) that only the glowing square lights: at a coarse tolerance they receive
    as a cluster. Returns the scene and the index of the cubes' first polygon."""
    q = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], float)
    parts = [q[None]]
    for i in range(8):
        z = i / 8
        parts.append(scenes.box_faces([0.45, -0.2, z + 0.0125], [0.55, 1.2, z + 0.1125],
                                      inward=False))
    first = sum(len(p) for p in parts)
    for a in range(3):
        for b in range(3):
            for c in range(3):
                o = np.array([0.9 + 0.1 * a, 0.3 + 0.15 * b, 0.3 + 0.15 * c])
                parts.append(scenes.box_faces(o, o + 0.06, inward=False))
    verts = np.concatenate(parts)
    em = np.zeros((len(verts), 3))
    em[0] = 1.0
    rho = np.zeros((len(verts), 3))
    rho[first:] = 0.5
    return Scene.from_polygons(verts, reflectance=rho, emission=em), first


def test_direct_transfer_to_a_cluster_behind_a_screen_is_unbiased_over_seeds():
    """Issue 29: the power the cubes take directly from the glowing square (their links'
    F V times the emitter's share of each source's radiosity, summed over their leaves),
    averaged over 16 seeds, within three standard errors (and 5 %) of a brute-force gather
    of 100k cosine rays from every cube face. At tolerance 1e-2 most of it arrives through
    links received by clusters. Measured with the closed-form cluster F times the rays'
    V = sum w open / sum w: 1.18 of the truth (19 standard errors); with F from the same
    rays (F V = sum w open / (pi R)): 1.007 +- 0.010."""
    from core.solver import leaf_transfer
    from core.transport import PullPlan
    from core.sampling import cosine_directions
    sc, first = cubes_behind_a_screen()
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.offset_scale)
    normals, areas = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    rng = np.random.default_rng(0)
    N = 100_000
    reference = 0.0
    for i in range(first, sc.n_polygons):
        v = sc.poly_vertices[i]
        u1, u2 = rng.random(N), rng.random(N)
        x = v[0] + u1[:, None] * (v[1] - v[0]) + u2[:, None] * (v[3] - v[0])
        nn = np.tile(normals[i], (N, 1))
        d = cosine_directions(nn, rng.random(N), rng.random(N))
        _, poly, *_ = caster.intersect(x + nn * 1e-6, d)
        reference += areas[i] * np.mean(poly == 0)
    P = []
    for seed in range(16):
        sol = solver.solve(sc, SolverSettings(seed=seed, refine_tolerance=1e-2, refine_passes=1,
                                              threads=1))
        nd = sol.nodes
        n = nd.n
        lf = leaves(sol)
        cubes = lf[sol.hierarchy.sides.polygon[nd.side[lf]] >= first]
        # the emitter's radiosity alone, pulled up the hierarchy as the solver pulls B
        inner = ((nd.kind[:n] == ELEMENT) & (nd.child_start[:n] >= 0)) | (nd.kind[:n] == CLUSTER)
        B = np.zeros((n, 3))
        B[lf] = nd.emission[lf]
        B = PullPlan(sol.hierarchy.ancestors_levels(), nd.parent[:n], nd.area[:n]).pull(B, inner)
        owner, link = chain_links(sol, cubes)
        fv = leaf_transfer(sol, cubes[owner], link)
        H = np.bincount(owner, weights=fv * B[sol.links.src[link], 0], minlength=len(cubes))
        P.append(np.sum(H * nd.area[cubes]))
    mean, se = np.mean(P), np.std(P) / np.sqrt(len(P))
    assert sol.stats["links_by_kind"]["cluster-surface"] > 500
    assert abs(mean - reference) < 3 * se + 1e-3 * reference, (mean / reference, se / reference)
    assert mean == pytest.approx(reference, rel=0.05)
