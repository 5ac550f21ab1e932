"""The global pass (issue 4): furnace, power balance, leaks, brute-force agreement, scaling,
shaft culling, two-sided surfaces, persistence. Scenes are small; tolerances are stated."""
import numpy as np
import pytest

from core import solver
from core.hierarchy import CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, Solution
from core.scene import Lamps, Scene, SceneError
from core.settings import SolverSettings
from tools import scenes


def leaves(sol):
    nd = sol.nodes
    return np.nonzero((nd.kind[: nd.n] == ELEMENT) & (nd.child_start[: nd.n] < 0))[0]


@pytest.mark.parametrize("rho", [0.5, 0.9])
def test_furnace_every_leaf_is_E_over_one_minus_rho(rho):
    """With the closed rooms' normalisation (a safety net, off by default): every leaf exact.
    At rho = 0.99 ``test_hard_cases`` checks the same safety net (closed room with one emitter,
    a black polygon elsewhere, rows above 1)."""
    sol = solver.solve(scenes.furnace_box(rho=rho, emission=1.0, subdivide=2),
                       SolverSettings(iteration_tolerance=1e-4, max_iterations=5000,
                                      row_normalisation=True))
    B = sol.B[leaves(sol)]
    expected = 1.0 / (1.0 - rho)
    assert np.all(np.abs(B / expected - 1) < 5e-3), (B.min(), B.max(), expected)
    assert sol.stats["converged"], sol.stats["residual"]
    assert sol.stats["residual"] < 1e-4
    assert sol.stats["iterations"] > 1
    assert sol.stats["row_correction"]["applied"]


@pytest.mark.parametrize("rho, mean, worst", [(0.5, 1e-3, 0.015), (0.9, 0.01, 0.07),
                                             (0.99, 0.06, 0.08)])
def test_furnace_without_normalisation(rho, mean, worst):
    """Without any rescaling, the links alone: no leaf's row more than 5 % off the whole
    hemisphere (measured at most 2.2 / 4.7 / 2.0 %: the elements along the box's edges, where
    the linear slope a receiver hands its children does not follow the point form factor's
    log-type rise), the area-weighted mean radiosity within ``mean`` of E / (1 - rho) and every
    leaf within ``worst`` (measured: mean +0.03 / +0.6 / -4.9 %, worst 1.2 / 5.9 / 6.5 %; at
    rho = 0.99 the rows kept below 1 / rho take what the edge rows have too much, 100 times
    over; issue 29 asks for 0.5 %)."""
    sol = solver.solve(scenes.furnace_box(rho=rho, emission=1.0, subdivide=2),
                       SolverSettings(iteration_tolerance=1e-4, max_iterations=5000))
    lf = leaves(sol)
    B = sol.B[lf].mean(axis=1) * (1.0 - rho)
    a = sol.nodes.area[lf]
    assert abs((B * a).sum() / a.sum() - 1) < mean
    assert np.all(np.abs(B - 1) < worst), (B.min(), B.max())
    rc = sol.stats["row_correction"]
    assert not rc["applied"] and rc["share_over_5pct"] == 0.0 and rc["max"] < 0.05, rc
    assert sol.stats["converged"]


def _last_pass(monkeypatch, sc, tol, **settings):
    """Solve ``sc`` at iteration tolerance ``tol``; return the solution and ``run(start,
    tolerance)``, which iterates its final links again (``_iterate`` with the arguments of the
    solver's last call) from ``start`` (default: where the last refinement pass's iteration
    started) to ``tolerance`` (default 1e-13: converged) and returns B."""
    import dataclasses
    calls = []
    real = solver._iterate
    monkeypatch.setattr(solver, "_iterate", lambda *a: calls.append(a) or real(*a))
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-3, iteration_tolerance=tol,
                                          **settings))
    # with two passes or more the last call settles the final links from the converged B;
    # iterate them from where the last pass started instead
    h, links, fixed, settings, _, _, _, escape, *dark = calls[-1]
    B0 = calls[-2][6] if len(calls) > 1 else calls[-1][6]

    def run(start=B0, tolerance=1e-13, full=False):
        s = dataclasses.replace(settings, iteration_tolerance=tolerance, max_iterations=5000)
        out = real(h, links, fixed, s, None, None, start, escape, *dark)
        return out if full else out[0]
    return sol, run


def _errors(sol, B, ref):
    """Mean and worst leaf error of B against ref, relative to ref's mean radiosity."""
    lf = leaves(sol)
    a = sol.nodes.area[lf]
    got, want = B[lf].sum(axis=1), ref[lf].sum(axis=1)
    mean = (want * a).sum() / a.sum()
    err = np.abs(got - want)
    return (err * a).sum() / a.sum() / mean, err.max() / mean


@pytest.mark.parametrize("mirror", [False, True])
def test_stopping_rule_bounds_the_error_at_every_leaf(monkeypatch, mirror):
    """The iteration stops with its remaining error (against the same pass iterated to 1e-13)
    below ``iteration_tolerance`` area-weighted and below ``MAX_NORM_FACTOR`` times it at the
    worst leaf, both relative to the mean radiosity (times 2: the bound is an estimate where
    the row bound does not prove contraction). Cornell box at a coarse refinement (rho <= 0.8,
    the row bound proves contraction); ``mirror``: its tall block made white (rho = 1) and the
    closed rooms' normalisation on (which leaves closed rows uncapped), so the row bound
    reaches 1 and the observed rate of decay stands for the contraction."""
    sc = scenes.cornell_box()
    if mirror:
        # the blocks are the two five-quad objects; the tall one reaches higher
        objs = [o for o in np.unique(sc.poly_object) if (sc.poly_object == o).sum() == 5]
        tall = max(objs, key=lambda o: sc.poly_vertices[sc.poly_object == o, :, 2].max())
        sc.poly_reflectance[sc.poly_object == tall] = 1.0
    tol = 1e-4
    sol, run = _last_pass(monkeypatch, sc, tol, row_normalisation=mirror)
    mean_err, worst = _errors(sol, sol.B, run())
    assert mean_err < 2 * tol
    assert worst < 2 * solver.MAX_NORM_FACTOR * tol, worst
    assert sol.stats["converged"]
    # converged by either bound: nothing to warn about
    assert not any("iteration" in w for w in sol.stats["warnings"]), sol.stats["warnings"]


def test_the_slowest_mode_is_extrapolated_away_within_the_same_bound(monkeypatch):
    """A closed furnace at rho = 0.97 converges at about 0.97 a step: plain Jacobi takes
    181 steps to 1e-4. With the dominant mode extrapolated (``DominantMode``) the iteration
    stops at least 5 times sooner (measured 23 steps) and still within the stopping rule's
    bound of the converged solution (the plain iteration to 1e-11): area-weighted below the
    tolerance, the worst leaf below MAX_NORM_FACTOR times it (both times 2, as for the plain
    rule; measured 7e-8 and 8e-8 against the plain rule's 9.8e-5 and 1.0e-4)."""
    tol = 1e-4
    sol, run = _last_pass(monkeypatch, scenes.furnace_box(rho=0.97, emission=1.0, subdivide=1), tol)
    fast = run(tolerance=tol, full=True)
    monkeypatch.setattr(solver, "MODE_MIN_RATE", 2.0)       # never extrapolate
    plain = run(tolerance=tol, full=True)
    ref = run(tolerance=1e-11)
    assert plain[3] > 150, plain[3]
    assert fast[3] * 5 <= plain[3], (fast[3], plain[3])
    for B in (fast[0], plain[0]):
        mean_err, worst = _errors(sol, B, ref)
        assert mean_err < 2 * tol, mean_err
        assert worst < 2 * solver.MAX_NORM_FACTOR * tol, worst
    assert fast[4] < tol and not fast[5], fast[4:6]


def test_a_mode_that_flips_sign_is_not_extrapolated(monkeypatch):
    """Two facing plates 0.05 apart (rho = 0.99, one emitting): the error swaps between them,
    the operator's eigenvalues come in pairs +-q, and the changes' norms shrink at one steady
    rate while their direction flips. Extrapolating that as one mode diverges (measured: 5000
    steps and 339 % off without the direction test); ``DominantMode`` leaves it to the plain
    iteration: the same steps (56) and the plain rule's error."""
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    sc = Scene.from_polygons(np.stack([a, a[[0, 3, 2, 1]] + [0, 0, 0.05]]), reflectance=0.99,
                             emission=[0.0, 1.0])
    tol = 1e-4
    sol, run = _last_pass(monkeypatch, sc, tol)
    got = run(tolerance=tol, full=True)
    monkeypatch.setattr(solver, "MODE_MIN_RATE", 2.0)       # never extrapolate
    plain = run(tolerance=tol, full=True)
    ref = run(tolerance=1e-11)
    assert got[3] == plain[3] and np.array_equal(got[0], plain[0]), (got[3], plain[3])
    mean_err, worst = _errors(sol, got[0], ref)
    assert mean_err < 2 * tol and worst < 2 * solver.MAX_NORM_FACTOR * tol, (mean_err, worst)


def test_an_iteration_stopped_by_its_limit_says_so_and_what_to_raise():
    """Two iterations cannot meet a 1e-6 tolerance on the Cornell box: the solution says it
    did not converge, and the warning names the setting that would let it."""
    sol = solver.solve(scenes.cornell_box(), SolverSettings(refine_tolerance=3e-2, max_iterations=2,
                                                            iteration_tolerance=1e-6))
    assert not sol.stats["converged"]
    said = [w for w in sol.stats["warnings"] if "iteration" in w]
    assert len(said) == 1 and "raise Max Iterations" in said[0], sol.stats["warnings"]


def test_stopping_rule_sees_an_error_confined_to_a_small_area(monkeypatch):
    """A start that is wrong on 0.26 % of the area only (a narrow white tube, rho = 0.99, open
    at the top, standing in the Cornell box; its radiosity 10x too high, everything else 2 %):
    the leaf-wise bound keeps iterating until the worst leaf is below MAX_NORM_FACTOR *
    tolerance = 1 % of the mean radiosity (times 2: the bound is an estimate), and never stops
    with a larger error than the area-weighted bound alone (which let the worst leaf be 4.3 %
    off when the tube's rows were near 1; with the tube's links handing its rim and floor their
    own shares, both now stop within 0.4 %)."""
    sc = scenes.cornell_box()
    lo, hi = sc.poly_vertices.reshape(-1, 3).min(0), sc.poly_vertices.reshape(-1, 3).max(0)
    size = hi - lo
    c = lo + size * [0.2, 0.5, 0.0]
    w = 0.01 * size[0]
    q = scenes.box_faces(c - [w, w, 0], c + [w, w, 0.2 * size[2]], inward=True)
    q = q[q[:, :, 2].min(axis=1) < c[2] + 0.2 * size[2] - 1e-9 * size[2]]   # open at the top
    n_box = sc.n_polygons
    sc = Scene.concat([sc, Scene.from_polygons(q, reflectance=0.99)])
    tol = 1e-4
    sol, run = _last_pass(monkeypatch, sc, tol)
    nd = sol.nodes
    tube = sol.hierarchy.sides.polygon[nd.side[:nd.n]] >= n_box
    start = sol.B.copy() * 1.02
    start[tube] *= 10.0
    ref = run(start)
    lf = leaves(sol)
    a = nd.area[lf]
    assert 1e-3 < a[tube[lf]].sum() / a.sum() < 5e-3

    def worst(factor):
        monkeypatch.setattr(solver, "MAX_NORM_FACTOR", factor)
        return _errors(sol, run(start, tol), ref)[1]

    leafwise = worst(100.0)
    assert leafwise < 2 * 100.0 * tol
    assert worst(1e12) >= leafwise


def test_power_balance_closed_box_one_emitter():
    rho = 0.7
    sc = scenes.box_with_emitter(rho=rho, emission=10.0, subdivide=2)
    sol = solver.solve(sc, SolverSettings())
    lf = leaves(sol)
    A = sol.nodes.area[lf]
    mean_B = (sol.B[lf] * A[:, None]).sum(0) / A.sum()
    sides = sol.hierarchy.sides
    mean_E = (sides.emission * sides.area[:, None]).sum(0) / sides.area.sum()
    np.testing.assert_allclose(mean_B, mean_E / (1 - rho), rtol=5e-3)
    en = sol.stats["energy"]
    # Closed: everything emitted is absorbed (within the iteration tolerance's bound).
    assert abs(en["absorbed"] / en["emitted_by_surfaces"] - 1) < 1e-2


def test_two_rooms_do_not_leak():
    sol = solver.solve(scenes.two_rooms(wall_thickness=0.05), SolverSettings())
    sc = sol.scene
    lf = leaves(sol)
    nd = sol.nodes
    poly = sol.hierarchy.sides.polygon[nd.side[lf]]
    room = sc.poly_object[poly]
    H = sol.H_down[lf].mean(axis=1)
    A = nd.area[lf]
    lit = (H * A)[room == 0].sum() / A[room == 0].sum()
    dark = (H * A)[room == 1].sum() / A[room == 1].sum()
    assert lit > 0
    assert dark < 1e-3 * lit, (dark, lit)


def test_cornell_box_polygon_means_match_brute_force():
    """Per-polygon mean radiosity of the hierarchical solution against an all-pairs solve of a
    fine uniform mesh (256 elements per polygon, 4096 in all, every pair with an order-2
    receiver quadrature of the exact point-to-polygon factor, 4 kernel-weighted visibility rays
    per pair, a dense direct solve): every polygon within 2 %, the issue's goal.

    Measured (refine_tolerance 2e-5, 87k links): every polygon within 1.3 % (the ceiling is
    the farthest, 1.3 % dark), the whole box's mean within 0.5 %. The reference itself: with
    64 elements per polygon its block faces differ from this one by up to 3 %, from order 2 to
    3 by at most 0.03 %. The reference's 16M pairs take ~3 min and 2 GB, so it is stored
    (tests/core/data/cornell_box_brute_force.npz, with the fingerprint of the scene it was made
    from: a changed Cornell box fails until it is regenerated by ``python -m
    tests.core.brute_force``); the brute-force solver itself is tested live at a coarse level
    (test_brute_force_reference_is_reproducible)."""
    from tests.core.brute_force import cornell_reference
    sc = scenes.cornell_box()
    ref, sides = cornell_reference()
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-5))
    ours = sol.B[sol.hierarchy.side_root]
    lum_ref = ref.mean(axis=1)
    rel = np.abs(ours.mean(axis=1) - lum_ref) / lum_ref
    print("per-polygon relative difference:", np.round(rel, 4))
    assert rel.max() < 0.02, rel
    A = sides.area
    tot = abs((ours.mean(1) * A).sum() / (lum_ref * A).sum() - 1)
    assert tot < 0.005, tot


def test_brute_force_reference_is_reproducible():
    """The stored Cornell reference is what tests/core/brute_force.py computes: recomputed live
    at 64 elements per polygon (levels=3) the per-polygon means agree with the stored
    256-element ones within the mesh error between those levels (measured: 0.2-0.6 % on the
    walls, up to 5.9 % on the blocks' faces; bound 7 %), and the whole box's mean within 1 %.
    (At 16 elements the blocks are off by up to 9.5 %.)"""
    from tests.core.brute_force import CORNELL_PARAMS, cornell_reference, solve_brute_force
    ref, sides = cornell_reference()
    coarse, _ = solve_brute_force(scenes.cornell_box(), **dict(CORNELL_PARAMS, levels=3))
    rel = np.abs(coarse.mean(1) - ref.mean(1)) / ref.mean(1)
    print("levels 3 against the stored levels 4:", np.round(rel, 4))
    assert rel.max() < 0.07, rel
    A = sides.area
    assert abs((coarse.mean(1) * A).sum() / (ref.mean(1) * A).sum() - 1) < 0.01


def _grid_scene(n_side, seed=0):
    """A closed room with a field of small floating quads: about 6 + n_side^2 * 6 polygons."""
    rng = np.random.default_rng(seed)
    room = scenes.box_faces(np.zeros(3), np.full(3, 10.0), inward=True, subdivide=4)
    parts = [Scene.from_polygons(room, reflectance=0.6,
                                 emission=np.where(room[:, :, 2].mean(1) > 9.99, 5.0, 0.0))]
    c = rng.uniform(1, 9, (n_side * n_side, 3))
    s = rng.uniform(0.05, 0.2, (len(c), 1))
    boxes = [scenes.box_faces(ci - si, ci + si, inward=False) for ci, si in zip(c, s)]
    parts.append(Scene.from_polygons(np.concatenate(boxes), reflectance=0.5))
    return Scene.concat(parts)


def test_links_per_polygon_stay_bounded_as_the_scene_grows():
    """About 0.5k, 1k and 2k polygons (coarse settings to keep the test short; the benchmark's
    scaling table goes to 16k and the classroom): links per polygon must not grow with the
    scene (clustering: O(n) links). Measured: 60, 55 and 49 links per polygon (4k: 42, 8k: 24).
    Bound stated: < 70, and each larger scene no higher than the one before."""
    settings = SolverSettings(refine_tolerance=1e-2, min_element_area=1e-4, refine_passes=1,
                              visibility_rays=4)
    per = []
    for n_side in (9, 13, 18):         # ~0.5k, ~1k and ~2k polygons
        sc = _grid_scene(n_side)
        sol = solver.solve(sc, settings)
        per.append(sol.stats["links"] / sc.n_polygons)
        _assert_one_link_per_chain(sol)
    assert max(per) < 70, per
    assert all(b <= a for a, b in zip(per, per[1:])), per


def _assert_one_link_per_chain(sol):
    """No (receiver, source) pair is linked twice along one ancestor chain of either end."""
    nd = sol.nodes
    L = sol.links
    # Ancestors of each receiver (including itself) paired with ancestors of each source.
    def chain(x):
        out = [x]
        p = nd.parent[x]
        while np.any(p >= 0):
            out.append(np.where(p >= 0, p, -1))
            p = np.where(p >= 0, nd.parent[np.maximum(p, 0)], -1)
        return np.stack(out, 1)
    m = np.int64(nd.n)
    key = np.sort(L.recv.astype(np.int64) * m + L.src)
    assert np.all(np.diff(key) > 0), "duplicate links"
    rc = chain(L.recv)
    sc_ = chain(L.src)
    for a in range(rc.shape[1]):
        for b in range(sc_.shape[1]):
            if a == 0 and b == 0:
                continue
            ra, sb = rc[:, a], sc_[:, b]
            ok = (ra >= 0) & (sb >= 0)
            pair = ra[ok].astype(np.int64) * m + sb[ok]
            at = np.minimum(np.searchsorted(key, pair), len(key) - 1)
            hits = pair[key[at] == pair]
            assert not len(hits), f"link and an ancestor link on one chain: {divmod(hits[:3], m)}"


def test_no_occluder_all_surface_links_fully_visible_no_rays():
    # Two facing parallel squares, one emitting: nothing can occlude.
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    b = a[[0, 3, 2, 1]] + [0, 0, 1]
    sc = Scene.from_polygons(np.stack([a, b]), reflectance=0.5, emission=[0.0, 5.0])
    sol = solver.solve(sc, SolverSettings())
    surf = (sol.nodes.kind[sol.links.src] == ELEMENT) & (sol.nodes.kind[sol.links.recv] == ELEMENT)
    assert surf.sum() > 0
    assert np.all(sol.links.flags[surf] & FULLY_VISIBLE)
    assert sol.stats["rays"] == 0
    assert np.all(sol.links.V[surf] == 1)


def test_neighbours_behind_an_end_do_not_occlude_its_shaft():
    """A convex tent (two faces meeting at a ridge) under a large emitter: nothing lies between
    them, but each face's box shaft contains the other face (its ridge vertices are shared).
    The other face lies behind this face's plane, where no light-carrying segment goes, so the
    shaft is still empty (shafts.cull's end planes): every surface link is fully visible and no
    ray is cast. Without the end planes none of the tent's links was (and on cornell_sphere's
    tessellated sphere 0.8 % of surface links, against 40.7 % with them)."""
    left = np.array([[0, 0, 0], [0.5, 0, 0.2], [0.5, 1, 0.2], [0, 1, 0]], float)
    right = np.array([[0.5, 0, 0.2], [1, 0, 0], [1, 1, 0], [0.5, 1, 0.2]], float)
    light = np.array([[-1, -1, 2], [-1, 2, 2], [2, 2, 2], [2, -1, 2]], float)
    sc = Scene.from_polygons(np.stack([left, right, light]), reflectance=0.5,
                             emission=[0.0, 0.0, 5.0])
    sol = solver.solve(sc, SolverSettings())
    nd, L = sol.nodes, sol.links
    surf = (nd.kind[L.src] == ELEMENT) & (nd.kind[L.recv] == ELEMENT)
    poly = sol.hierarchy.sides.polygon[nd.side]
    tent = surf & (poly[L.recv] <= 1)
    assert tent.sum() > 0
    assert np.all(L.flags[surf] & FULLY_VISIBLE)
    assert sol.stats["rays"] == 0


def test_neighbours_a_little_in_front_of_an_end_do_not_occlude_its_shaft():
    """A tessellated surface is not exactly convex: on cornell_sphere a triangle's neighbours
    rise 1e-6 to 2e-5 of the scene size in front of its plane, inside the boxes' shaft of every
    link to it. Here a slightly concave fold (each face's far edge 1e-5 of the size above the
    other's plane) under an emitter, turned off the axes so that the elements' boxes are loose
    as on the sphere: only rays grazing a face could touch the other, and the convex hull of
    the link's two polygons (shafts.hull_outside) proves every link empty -- all surface links
    fully visible, no ray cast. Without the hull test none of the 92 links from the emitter
    was (1 % of the surface links; 2,560 rays)."""
    a, b = 0.5, 0.35
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    k = 1e-5 * 2.0
    left = np.array([[0, 0, k], [0.5, 0, 0], [0.5, 1, 0], [0, 1, k]], float)
    right = np.array([[0.5, 0, 0], [1, 0, k], [1, 1, k], [0.5, 1, 0]], float)
    light = np.array([[-1, -1, 2], [-1, 2, 2], [2, 2, 2], [2, -1, 2]], float)
    sc = Scene.from_polygons(np.stack([left, right, light]) @ (ry @ rx).T, reflectance=0.5,
                             emission=[0.0, 0.0, 5.0])
    sol = solver.solve(sc, SolverSettings())
    nd, L = sol.nodes, sol.links
    surf = (nd.kind[L.src] == ELEMENT) & (nd.kind[L.recv] == ELEMENT)
    poly = sol.hierarchy.sides.polygon[nd.side]
    from_light = surf & (poly[L.src] == 2) & (poly[L.recv] <= 1)
    assert from_light.sum() > 0
    assert np.all(L.flags[surf] & FULLY_VISIBLE)
    assert sol.stats["rays"] == 0


def _random_hull_cases(m=3000, seed=11):
    """(A, B, V, mid): random triangles and quads (padded), 20 % of the V moved onto the
    segment between A's and B's centroids (certainly inside the hull)."""
    rng = np.random.default_rng(seed)

    def polygons(centre, radius, quad):
        ang = np.sort(rng.uniform(0, 2 * np.pi, (m, 4)), axis=1)
        ang[~quad, 3] = ang[~quad, 2]
        e1 = rng.normal(size=(m, 3)); e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(e1, rng.normal(size=(m, 3))); e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
        return (centre[:, None] + radius[:, None, None] * (np.cos(ang)[..., None] * e1[:, None]
                                                            + np.sin(ang)[..., None] * e2[:, None]))

    A = polygons(np.zeros((m, 3)), rng.uniform(0.2, 1, m), rng.random(m) < 0.5)
    B = polygons(rng.normal(size=(m, 3)) * 2, rng.uniform(0.2, 1, m), rng.random(m) < 0.5)
    V = polygons(rng.normal(size=(m, 3)) * 1.5, rng.uniform(0.05, 0.6, m), rng.random(m) < 0.5)
    mid = rng.random(m) < 0.2
    cA, cB = A.mean(axis=1), B.mean(axis=1)
    V[mid] += (0.5 * (cA + cB) - V.mean(axis=1))[mid][:, None]
    return A, B, V, mid


def _segments_crossing(A, B, V, n, seed=5):
    """(m, n) bool: which of n segments between random points of A and of B cross polygon V
    (ray-triangle test on V's fan triangles)."""
    rng = np.random.default_rng(seed)

    def sample(P):
        # uniform enough: barycentric points of the fan triangles (0, 1, 2), (0, 2, 3)
        i = rng.integers(0, 2, (len(P), n))
        u, v = rng.random((len(P), n)), rng.random((len(P), n))
        f = u + v > 1
        u, v = np.where(f, 1 - u, u), np.where(f, 1 - v, v)
        p1 = np.take_along_axis(P, (1 + i)[..., None].repeat(3, 2), 1)
        p2 = np.take_along_axis(P, (2 + i)[..., None].repeat(3, 2), 1)
        return P[:, :1] + u[..., None] * (p1 - P[:, :1]) + v[..., None] * (p2 - P[:, :1])

    o, t = sample(A), sample(B)
    d = t - o
    crossed = np.zeros((len(A), n), bool)
    for a, b in ((1, 2), (2, 3)):                       # V's fan triangles (0, a, b)
        v0, v1, v2 = (V[:, q][:, None] for q in (0, a, b))
        e1, e2 = v1 - v0, v2 - v0
        pv = np.cross(d, e2)
        det = np.einsum("mnk,mnk->mn", e1 + 0 * pv, pv)
        ok = np.abs(det) > 1e-14
        det = np.where(ok, det, 1.0)
        s = o - v0
        u = np.einsum("mnk,mnk->mn", s, pv) / det
        q = np.cross(s, e1)
        w = np.einsum("mnk,mnk->mn", d, q) / det
        tt = np.einsum("mnk,mnk->mn", e2 + 0 * q, q) / det
        crossed |= ok & (u > 1e-9) & (w > 1e-9) & (u + w < 1 - 1e-9) & (tt > 1e-9) & (tt < 1 - 1e-9)
    return crossed


@pytest.mark.parametrize("hull", ["boxes", "none", "side faces", "exact"])
def test_cull_over_the_hierarchy_equals_testing_every_polygon(hull):
    """shafts.cull walks the cluster hierarchy, drops whole clusters by their boxes and tests
    the planes in stages; with no search budget its answer must be the one of testing every
    polygon against every plane of every shaft directly. On the Cornell box (600 random pairs
    of its solution's elements: near, far, across the blocks), with the box shaft alone (as for
    lamps and sky cells, where it decides) and with both variants of the hull test; the shafts
    found empty and not empty must both occur. The box is turned off the axes, so that its
    elements' boxes are solid and their shafts need from 2 to 10 edge planes. ``boxes``: shafts
    added between 600 random small boxes inside the room, and no end planes (as for a lamp):
    the box shaft alone decides, in both of cull's plane stages."""
    from core import shafts
    cb = scenes.cornell_box()
    R, _ = np.linalg.qr(np.random.default_rng(4).normal(size=(3, 3)))
    sc = Scene.from_polygons(cb.poly_vertices @ R.T, cb.poly_nverts, cb.poly_reflectance,
                             cb.poly_emission)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=3e-3))
    h, nd = sol.hierarchy, sol.nodes
    rng = np.random.default_rng(21)
    el = np.nonzero(nd.kind[: nd.n] == ELEMENT)[0]
    rr, ss = rng.choice(el, 600), rng.choice(el, 600)
    keep = nd.side[rr] != nd.side[ss]
    rr, ss = rr[keep], ss[keep]
    N = len(rr)
    args = (nd.lo[rr], nd.hi[rr], nd.lo[ss], nd.hi[ss], nd.side[rr], nd.side[ss])
    kw = dict(a_plane=(nd.normal[rr], nd.verts[rr, 0]), b_plane=(nd.normal[ss], nd.verts[ss, 0]))
    if hull == "boxes":
        # the element pairs' shafts (2 to 10 edge planes) and as many between random solid
        # boxes (6 each), without end planes: the median count is 6, the shafts with more
        # go through cull's second stage
        lo, hi = nd.lo[h.root], nd.hi[h.root]
        corner = lo + rng.random((2 * N, 3)) * (hi - lo)
        ext = rng.random((2 * N, 3)) * 0.05 * (hi - lo)
        args = (np.concatenate([args[0], corner[:N]]), np.concatenate([args[1], corner[:N] + ext[:N]]),
                np.concatenate([args[2], corner[N:]]), np.concatenate([args[3], corner[N:] + ext[N:]]),
                np.concatenate([args[4], np.full(N, -1)]), np.concatenate([args[5], np.full(N, -1)]))
        rr, ss = np.concatenate([rr, rr]), np.concatenate([ss, ss])      # (only their sides)
        N = 2 * N
        kw = {}
    if hull not in ("none", "boxes"):
        kw.update(a_poly=(nd.verts[rr], np.ones(N, bool)), b_poly=(nd.verts[ss], np.ones(N, bool)),
                  all_axes=hull == "exact")
    empty = shafts.cull(h, *args, max_frontier=np.full(N, 10 ** 9), **kw)
    # every shaft against every front side that casts shadows, except its ends' polygons
    c = h.center
    tol = shafts.PLANE_TOLERANCE_REL * h.size
    sd = h.sides
    occ = np.nonzero(~sd.is_back & h.scene.poly_casts_shadow[sd.polygon])[0]
    S, O = np.repeat(np.arange(N), len(occ)), np.tile(occ, N)
    ex_a = np.where(args[4] >= 0, sd.polygon[np.maximum(args[4], 0)], -1)
    ex_b = np.where(args[5] >= 0, sd.polygon[np.maximum(args[5], 0)], -1)
    own = (sd.polygon[O] == ex_a[S]) | (sd.polygon[O] == ex_b[S])
    S, O = S[~own], O[~own]
    V = sd.verts[O] - c
    u_lo = np.minimum(args[0], args[2])[S] - c - tol
    u_hi = np.maximum(args[1], args[3])[S] - c + tol
    out = (V <= u_lo[:, None] + 2 * tol).all(axis=1).any(axis=1) \
        | (V >= u_hi[:, None] - 2 * tol).all(axis=1).any(axis=1)
    pn, po = shafts.shaft_planes(*(a[S] - c for a in args[:4]))
    n_edge = (np.abs(pn[:, 6:]).sum(axis=2) > 0).sum(axis=1)
    assert n_edge.min() <= 4 and n_edge.max() >= 8
    planes = [(pn[:, k], po[:, k]) for k in range(6, 18)]
    for nrm, p in ((nd.normal[rr[S]], nd.verts[rr[S], 0]), (nd.normal[ss[S]], nd.verts[ss[S], 0])):
        if hull != "boxes":
            planes.append((-nrm, -np.einsum("ij,ij->i", nrm, p - c)))
    for n, o in planes:
        used = np.abs(n).sum(axis=1) > 0
        out |= used & (np.einsum("mki,mi->mk", V, n) - o[:, None] > -tol).all(axis=1)
    if hull not in ("none", "boxes"):
        rest = np.nonzero(~out)[0]
        out[rest] = shafts.hull_outside(nd.verts[rr[S[rest]]] - c, nd.verts[ss[S[rest]]] - c,
                                        V[rest], np.full(len(rest), tol), hull == "exact")
    expected = np.ones(N, bool)
    expected[S[~out]] = False
    assert 10 <= expected.sum() <= N - 10, expected.sum()
    np.testing.assert_array_equal(empty, expected)


def test_hull_outside_never_clears_a_polygon_that_a_segment_crosses():
    """shafts.hull_outside on 3,000 random (A, B, V) triples of triangles and quads, with the
    hull's side faces only and with every separating axis: wherever it says V lies outside
    hull(A u B), none of 400 segments between random points of A and B crosses V. Both clear V
    in a good share of the cases, never where V straddles the segment between the centroids;
    every axis clears a superset of what the side faces do, and more (measured: 77.8 % against
    76.4 %, 41 cases more). Every axis is exact: where it does not clear V, V meets the hull,
    and one of 400 segments is seen crossing V in 93.1 % of those cases (86.7 % where the side
    faces alone do not clear V); the rest meet the hull in slivers that 400 segments miss."""
    from core.shafts import hull_outside
    A, B, V, mid = _random_hull_cases()
    m = len(A)
    side = hull_outside(A, B, V, np.full(m, 1e-9), all_axes=False)
    every = hull_outside(A, B, V, np.full(m, 1e-9))
    for out in (side, every):
        assert 0.2 < out.mean() < 0.9
        assert not out[mid].any()
        idx = np.nonzero(out)[0]
        crossed = _segments_crossing(A[idx], B[idx], V[idx], 400)
        assert not crossed.any(), int(crossed.any(axis=1).sum())
    assert np.all(every[side])
    assert (every & ~side).sum() >= 20, (every.mean(), side.mean())
    rest = np.nonzero(~every)[0]
    seen = _segments_crossing(A[rest], B[rest], V[rest], 400).any(axis=1)
    assert seen.mean() > 0.9, seen.mean()
    rest = np.nonzero(~side)[0]
    assert _segments_crossing(A[rest], B[rest], V[rest], 400).any(axis=1).mean() < 0.9


def test_links_that_no_ray_found_blocked_get_a_deeper_shaft_search(monkeypatch):
    """Shaft culling gives up when a shaft overlaps more than a few nodes at one step; links
    whose visibility rays then all get through are searched again with a larger budget
    (refinement.MAX_FRONTIER_UNBLOCKED) and every axis of the hull test. With a first budget of
    0 (nothing proven, every link ray-cast), two facing squares still end with every surface
    link fully visible; without the second search none is. Under a blocker, links with a
    blocked ray are not searched again, and stay not fully visible."""
    from core import refinement
    monkeypatch.setattr(refinement, "MAX_FRONTIER_PRIMARY", 0)
    monkeypatch.setattr(refinement, "MAX_FRONTIER_OTHER", 0)
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    b = a[[0, 3, 2, 1]] + [0, 0, 1]
    sc = Scene.from_polygons(np.stack([a, b]), reflectance=0.5, emission=[0.0, 5.0])

    def surface_flags(sol):
        nd, L = sol.nodes, sol.links
        surf = (nd.kind[L.src] == ELEMENT) & (nd.kind[L.recv] == ELEMENT)
        assert surf.sum() > 0
        return (L.flags[surf] & FULLY_VISIBLE) > 0, L.V[surf]

    sol = solver.solve(sc, SolverSettings())
    fv, V = surface_flags(sol)
    assert sol.stats["rays"] > 0
    assert fv.all() and np.all(V == 1)
    monkeypatch.setattr(refinement, "MAX_FRONTIER_UNBLOCKED", 0)
    sol0 = solver.solve(sc, SolverSettings())
    fv0, V0 = surface_flags(sol0)
    assert not fv0.any() and np.all(V0 == 1)
    monkeypatch.setattr(refinement, "MAX_FRONTIER_UNBLOCKED", 32)
    blocker = np.array([[0.3, 0.3, 0.5], [0.7, 0.3, 0.5], [0.7, 0.7, 0.5], [0.3, 0.7, 0.5]])
    sc = Scene.from_polygons(np.stack([a, b, blocker]), reflectance=0.5, emission=[0, 5.0, 0],
                             two_sided=[False, False, True])
    sol = solver.solve(sc, SolverSettings())
    nd, L = sol.nodes, sol.links
    surf = (nd.kind[L.src] == ELEMENT) & (nd.kind[L.recv] == ELEMENT)
    fv = (L.flags & FULLY_VISIBLE) > 0
    assert np.all(L.V[surf & fv] == 1)
    assert (surf & (L.V < 1)).any() and not (fv & (L.V < 1)).any()
    assert (surf & fv).any()          # the floor's edges see the light past the blocker


def test_blocker_makes_links_not_fully_visible():
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    b = a[[0, 3, 2, 1]] + [0, 0, 1]
    blocker = np.array([[0.3, 0.3, 0.5], [0.7, 0.3, 0.5], [0.7, 0.7, 0.5], [0.3, 0.7, 0.5]])
    sc = Scene.from_polygons(np.stack([a, b, blocker]), reflectance=0.5, emission=[0, 5.0, 0],
                             two_sided=[False, False, True])
    sol = solver.solve(sc, SolverSettings())
    nd = sol.nodes
    L = sol.links
    poly = lambda x: sol.hierarchy.sides.polygon[nd.side[x]]
    floor_from_light = (nd.kind[L.recv] == ELEMENT) & (nd.kind[L.src] == ELEMENT)
    floor_from_light &= (poly(L.recv) == 0) & (poly(L.src) == 1)
    # Floor elements under the blocker's centre are linked through it: not fully visible.
    centre = np.abs(nd.centroid[L.recv][:, :2] - 0.5).max(axis=1) < 0.15
    sel = floor_from_light & centre
    assert sel.any()
    assert not np.any(L.flags[sel] & FULLY_VISIBLE)
    assert sol.stats["rays"] > 0
    # And the floor under the blocker is darker than the floor's edge.
    lf = leaves(sol)
    on_floor = poly(lf) == 0
    c = np.abs(nd.centroid[lf][:, :2] - 0.5).max(axis=1)
    H = sol.H_down[lf].mean(1)
    assert H[on_floor & (c < 0.1)].mean() < H[on_floor & (c > 0.4)].mean()


def test_open_plane_is_lit_on_both_sides_closed_box_only_outside():
    plane = np.array([[[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]], float)
    lamps = Lamps().add(0, position=(0, 0, 1), intensity=10).add(0, position=(0, 0, -1),
                                                                  intensity=5)
    sc = Scene.from_polygons(plane, reflectance=0.5, two_sided=True, lamps=lamps)
    sol = solver.solve(sc, SolverSettings())
    sides = sol.hierarchy.sides
    assert len(sides) == 2
    lf = leaves(sol)
    back = sides.is_back[sol.nodes.side[lf]]
    H_front = sol.H_down[lf][~back].mean()
    H_back = sol.H_down[lf][back].mean()
    assert H_front > 0 and H_back > 0
    # Point lamps 1 m away, intensities 10 and 5: the ratio of irradiance is 2.
    assert abs(H_front / H_back - 2) < 0.05
    # A closed box is modelled one-sided: its sides are exactly its faces.
    box = scenes.furnace_box(subdivide=1)
    assert len(solver.solve(box, SolverSettings(refine_passes=1)).hierarchy.sides) == 6


def test_point_lamp_irradiance_on_a_plane_is_inverse_square():
    plane = np.array([[[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]]])
    sc = Scene.from_polygons(plane, reflectance=0.5,
                             lamps=Lamps().add(0, position=(0, 0, 2.0), intensity=8.0))
    sol = solver.solve(sc, SolverSettings())
    lf = leaves(sol)
    np.testing.assert_allclose(sol.H_down[lf].mean(), 8.0 / 4.0, rtol=2e-3)


def test_statistics_and_energy_are_reported():
    sol = solver.solve(scenes.cornell_box(), SolverSettings())
    st = sol.stats
    for k in ("elements", "links", "links_by_kind", "fully_visible_share", "rays", "iterations",
              "residual", "seconds", "peak_memory_mb", "energy"):
        assert k in st
    assert st["links"] == sum(st["links_by_kind"].values())
    assert 0 < st["fully_visible_share"] < 1
    assert st["seconds"]["total"] >= st["seconds"]["refine"]
    e = st["energy"]
    # The Cornell box is open at the front: some light escapes, none is created.
    assert 0 < e["absorbed"] <= e["emitted_by_surfaces"] * 1.001


def test_solution_save_load_round_trip(tmp_path):
    sc = scenes.cornell_box()
    sol = solver.solve(sc, SolverSettings(refine_passes=1))
    p = tmp_path / "sol.npz"
    sol.save(p)
    back = Solution.load(p, sc)
    np.testing.assert_array_equal(back.B, sol.B)
    np.testing.assert_array_equal(back.links.recv, sol.links.recv)
    for k in ("F", "V", "grad", "sgrad"):                   # every bit, as in memory
        np.testing.assert_array_equal(getattr(back.links, k), getattr(sol.links, k))
    assert back.stats["links"] == sol.stats["links"]
    assert len(sol.hidden) > 0
    for k in ("recv", "src", "F", "flags"):                   # the pairs found hidden too
        np.testing.assert_array_equal(getattr(back.hidden, k), getattr(sol.hidden, k))
    # stored deflated: the file is well below the arrays' size in memory
    import zipfile
    with zipfile.ZipFile(p) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
        raw = sum(i.file_size for i in z.infolist())
    assert p.stat().st_size < 0.6 * raw, (p.stat().st_size, raw)
    other = scenes.cornell_box()
    other.poly_reflectance[0] = 0.1
    with pytest.raises(SceneError, match="different scene"):
        Solution.load(p, other)


def test_bad_settings_and_scenes_give_clear_errors():
    sc = scenes.cornell_box()
    with pytest.raises(SceneError, match="minimum element"):
        solver.solve(sc, SolverSettings(min_element_area=-1))
    with pytest.raises(SceneError, match="visibility rays"):
        solver.solve(sc, SolverSettings(visibility_rays=0))
    with pytest.raises(SceneError, match="seed must be 0 or more"):
        solver.solve(sc, SolverSettings(seed=-1))
    dark = scenes.furnace_box(emission=0.0)
    with pytest.raises(SceneError, match="no light"):
        solver.solve(dark)
    nan = scenes.cornell_box()
    nan.poly_vertices[3, 1, 0] = np.nan
    with pytest.raises(SceneError, match="NaN"):
        solver.solve(nan)


def test_memory_budget_stops_refinement_with_a_warning():
    sol = solver.solve(scenes.cornell_box(), SolverSettings(memory_budget_mb=0.5))
    assert any("memory budget" in w for w in sol.stats["warnings"])
    assert np.all(np.isfinite(sol.B))


def test_soft_falloff_lamp_factor():
    from core import lamps as lamp_mod
    L = Lamps().add(0, position=(0, 0, 1.0), intensity=1.0, radius=0.5, soft_falloff=True)
    L = L.add(0, position=(0, 0, 1.0), intensity=1.0, radius=0.5, soft_falloff=False)
    p = np.zeros((2, 3)); n = np.tile([0.0, 0, 1], (2, 1))
    f = lamp_mod.irradiance_factor(L, np.array([0, 1]), p, n)
    np.testing.assert_allclose(f, [1 / (1 + 0.25), 1.0], rtol=1e-12)


def test_a_lamp_box_sends_its_light_from_its_elements_not_as_a_cluster():
    """An open-topped lamp box (4 sides and a bottom, 0.25 m, two-sided, emitting from the outer
    faces only) 2.25 m above a 4 m floor, solved coarsely (refine_tolerance 2e-3). Linked to the
    floor as clusters, the box's one radiosity and its visibility over all its faces (the unlit
    insides included) gave the floor 11 % too little direct light and single elements 49 % too
    little; light from a cluster that holds emitters is now opened down to its elements. The
    floor's irradiance is compared with the exact point-to-polygon direct light from the outer
    faces at each leaf's centroid (the indirect light the lamp reflects back is below 1 %)."""
    from core import form_factors as ff
    floor = np.array([[[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]], float)
    box = scenes.box_faces((-0.125, -0.125, 2.25), (0.125, 0.125, 2.5), inward=False)
    box = box[~np.isclose(box[:, :, 2].mean(axis=1), 2.5)]            # open top
    q = np.concatenate([floor, box])
    em = np.r_[0.0, np.full(len(box), 1000.0)]
    sc = Scene.from_polygons(q, reflectance=0.5, emission=em, two_sided=True)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-3))
    h = sol.hierarchy; nd = h.nodes; n = nd.n; sd = h.sides
    leaf = np.nonzero((nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0))[0]
    fl = leaf[(sd.polygon[nd.side[leaf]] == 0) & ~sd.is_back[nd.side[leaf]]]
    H = (sol.B[fl] - nd.emission[fl])[:, 0] / 0.5
    nrm, _ = sc.poly_normals_areas()
    m = len(fl)
    exact = np.zeros(m)
    for p in range(1, len(q)):
        exact += 1000.0 * ff.point_to_polygon(
            nd.centroid[fl], np.tile([0.0, 0.0, 1.0], (m, 1)), np.repeat(q[p][None], m, 0),
            np.full(m, 4), poly_normals=np.repeat(nrm[p][None], m, 0))
    A = nd.area[fl]
    ratio = (A * H).sum() / (A * exact).sum()
    assert abs(ratio - 1) < 0.05, ratio
    assert np.abs(H / exact - 1).max() < 0.15, np.abs(H / exact - 1).max()


def test_a_cluster_that_emits_everywhere_still_sends_as_a_cluster():
    """The rule above opens clusters that hold emitters *and* unlit faces. A closed emissive
    sphere (512 one-sided facets, all emitting) in a room is a cluster whose projected area is
    what the isotropic model assumes, so far walls keep receiving its light through cluster
    links (opening them all made a 2,048-facet sphere's solve 2.2x slower for the same links)."""
    from core.hierarchy import CLUSTER
    sph, nv, _ = scenes.uv_sphere(16, 32, radius=0.3, center=(2, 2, 1.5))
    room = scenes.box_faces((0, 0, 0), (4, 4, 3), inward=True, subdivide=2)
    q = np.concatenate([sph, room])
    sc = Scene.from_polygons(q, nverts=np.r_[nv, np.full(len(room), 4)], reflectance=0.6,
                             emission=np.r_[np.full(len(sph), 50.0), np.zeros(len(room))])
    sol = solver.solve(sc, SolverSettings())
    h = sol.hierarchy; nd = h.nodes; L = sol.links
    cl = np.nonzero(nd.kind[:nd.n] == CLUSTER)[0]
    # clusters made of sphere facets only
    poly_of_side = h.sides.polygon
    only_sphere = np.array([(poly_of_side[h.side_order[nd.side_start[c]:nd.side_end[c]]]
                             < len(sph)).all() for c in cl])
    sphere_clusters = cl[only_sphere]
    sent = np.isin(L.src, sphere_clusters)
    assert sent.sum() > 100, int(sent.sum())
    # and the room is lit: every wall leaf gets light
    leaf = (nd.kind[:nd.n] == ELEMENT) & (nd.child_start[:nd.n] < 0)
    walls = leaf & (poly_of_side[nd.side[:nd.n]] >= len(sph))
    assert (sol.B[walls] > 0).all()


def test_row_caps_keep_every_leaf_contracting():
    """Rows far above 1 (a leaf whose hierarchy covers its hemisphere several times over: the
    classroom's pass for the camera had rows up to 4.7 at rho 0.999) are capped so that
    rho * row * scale stays at MAX_CONTRACTION: the iteration's max-norm then contracts, where
    any floor under the scale (0.5 let such a row keep a gain of 2.3) makes it diverge. Rows
    below the bound are left as they are."""
    class Rows:
        def __init__(self, rows):
            self.rows = np.asarray(rows, float)
            self.recv = np.zeros(3, np.int64)

        def deliver(self, factor):
            return self.rows[:, None] * factor[0]

    rows = [0.5, 0.9, 1.2, 2.5, 4.7]
    rho = np.array([[0.9] * 3, [0.999] * 3, [0.5] * 3, [0.999] * 3, [0.999] * 3])
    row, normalised, capped = solver._row_scales(
        Rows(rows), np.zeros(5, bool), rho, np.ones(5))
    np.testing.assert_allclose(row, rows)
    gain = rho.max(axis=1) * row * capped
    assert gain.max() <= solver.MAX_CONTRACTION * (1 + 1e-12)
    np.testing.assert_allclose(capped[:3], 1.0)
    np.testing.assert_allclose(gain[3:], solver.MAX_CONTRACTION)
    np.testing.assert_allclose(normalised, capped)
    # closed (every ray of the side met a radiating surface): normalised to the hemisphere
    _, normalised, _ = solver._row_scales(Rows(rows), np.ones(5, bool), rho, np.ones(5))
    np.testing.assert_allclose(row * normalised, [0.8, 1.0, 1.0, 1.0, 1.0])


def test_progress_of_a_camera_solve_moves_one_way_and_names_each_pass():
    """The global pass reports one fraction that never goes back, over both passes of a
    camera solve, and each report says which stage and pass it is in."""
    seen = []
    solver.solve(scenes.cornell_box(), SolverSettings(importance="camera"),
                 progress=lambda phase, f: seen.append((phase, f)))
    fractions = [f for _, f in seen]
    assert all(b >= a for a, b in zip(fractions, fractions[1:])), seen
    assert fractions[-1] == 1.0 and fractions[0] == 0.0
    stages = list(dict.fromkeys(p for p, _ in seen))
    assert stages.index("refine (pass 1 of 2)") < stages.index("iterate (pass 1 of 2)") \
        < stages.index("refine (pass 2 of 2)") < stages.index("iterate (pass 2 of 2) coverage"), \
        stages
    # refinement's own reports advance with its work within the pass, not in fixed steps
    first = [f for p, f in seen if p == "refine (pass 1 of 2)"]
    assert len(set(first)) >= 4, first


def test_partly_hidden_links_store_the_share_of_the_source_s_light(refiners):
    """From the second pass on, a visibility ray towards a surface weighs by the radiosity where
    it arrives (``Refiner.radiance``): V is the share of the source's light that reaches the
    receiver, not the share of its form factor, so a source lit where the receiver sees it
    sends what it sends. An element of the right wall at the block's height, towards the left
    wall (lit unevenly by the ceiling emitter; the block hides its lower middle): 8 independent
    draws of 32 x 32 rays against a brute force of 200,000 uniform (point, point) pairs weighted by ``cos cos / r^2`` times the wall leaf's
    radiosity; tolerance 4.5 standard errors of the difference. The unweighted share differs
    by more than 7 (measured: 0.705 weighted, 0.669 unweighted, standard error 0.0037); the
    same rays' unweighted share (``Vg``, kept beside V) matches the unweighted brute force."""
    from core.geometry import inverse_parametric
    from core.sampling import points_on_polygons

    parts = [Scene.from_polygons(scenes.box_faces([0, 0, 0], [1, 1, 1], inward=True),
                                 reflectance=0.5),
             Scene.from_polygons(scenes.box_faces([0.3, 0.35, 0], [0.6, 0.65, 0.4],
                                                  inward=False), reflectance=0.5),
             Scene.from_polygons(np.array([[[0.35, 0.35, 0.99], [0.35, 0.65, 0.99],
                                            [0.65, 0.65, 0.99], [0.65, 0.35, 0.99]]]),
                                 reflectance=0.5, emission=30.0)]
    sc = Scene.concat(parts)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=1e-3, min_element_area=1e-3,
                                          refine_passes=2))
    ref = refiners[0]
    assert ref.radiance is not None
    h = sol.hierarchy
    nd = h.nodes
    sd = h.sides
    n_poly, _ = sc.poly_normals_areas()
    v = sc.poly_vertices
    def face(axis, sign, at):
        return int(np.nonzero((n_poly[:, axis] * sign > 0.99)
                              & (np.abs(v[:, :, axis] - at).max(axis=1) < 1e-12))[0][0])

    wall, facing = face(0, 1, 0.0), face(0, -1, 1.0)         # the left wall, the right one
    src = int(h.side_root[sd.front_side[wall]])
    fs = sd.front_side[facing]
    s, t = inverse_parametric(sd.verts[[fs]], sd.nverts[[fs]], np.array([[1.0, 0.5, 0.3]]))
    recv = int(h.locate(np.array([fs]), s, t)[0])
    ref.radiance = sol.B.mean(axis=1)
    out = [ref._ray_visibility(np.array([recv]), np.array([src]), k=32, draw=i)
           for i in range(8)]
    draws = np.array([o[0][0] for o in out])
    geometric = np.array([o[4][0] for o in out])          # Vg: the same rays, unweighted
    V_light = float(draws.mean())
    se = float(draws.std(ddof=1) / np.sqrt(len(draws)))
    se_g = float(geometric.std(ddof=1) / np.sqrt(len(geometric)))
    # brute force: uniform points on both ends, the wall's leaves by locate
    rng = np.random.default_rng(3)
    N = 200_000
    x = points_on_polygons(np.repeat(nd.verts[[recv]], N, axis=0), np.repeat(nd.nverts[[recv]], N),
                           rng.random(N), rng.random(N))
    ws = sd.front_side[wall]
    y = points_on_polygons(np.repeat(sd.verts[[ws]], N, axis=0), np.repeat(sd.nverts[[ws]], N),
                           rng.random(N), rng.random(N))
    ys, yt = inverse_parametric(np.repeat(sd.verts[[ws]], N, axis=0),
                                np.repeat(sd.nverts[[ws]], N), y)
    b = sol.B[h.locate(np.full(N, ws), ys, yt)].mean(axis=1)
    d = y - x
    r2 = np.einsum("ij,ij->i", d, d)
    K = np.maximum(-d[:, 0], 0.0) * np.maximum(-d[:, 0], 0.0) / (r2 * r2)   # cos x cos / r^2
    eps = ref.caster.epsilon
    open_ = ref.caster.sees(x - [eps, 0, 0], y, np.full(N, wall))
    def share(w):
        return float((w * open_).sum() / w.sum()), w
    V_ref, w = share(K * b)
    # the ratio estimator's standard error (delta method)
    z = w * (open_ - V_ref)
    se_ref = float(np.sqrt((z * z).sum()) / w.sum())
    V_area, _ = share(K)
    assert abs(V_light - V_ref) < 4.5 * np.hypot(se, se_ref), (V_light, V_ref, V_area, se)
    assert abs(V_area - V_ref) > 7 * np.hypot(se, se_ref), (V_area, V_ref, se, se_ref)
    # the geometric share, which rows are compared with the covered hemisphere by
    z = K * (open_ - V_area)
    se_area = float(np.sqrt((z * z).sum()) / K.sum())
    assert abs(geometric.mean() - V_area) < 4.5 * np.hypot(se_g, se_area), \
        (geometric.mean(), V_area)
    # and the solution keeps both: the links that rays found partly hidden differ
    lk = sol.links
    ks = nd.kind[lk.src]
    part = ((ks == ELEMENT) | (ks == CLUSTER)) & (lk.V > 0) & (lk.V < 1)
    assert part.sum() > 100 and np.mean(lk.V[part] != lk.Vg[part]) > 0.5
    fully = (lk.flags & FULLY_VISIBLE) > 0
    assert fully.any() and np.all(lk.V[fully] == 1) and np.all(lk.Vg[fully] == 1)
