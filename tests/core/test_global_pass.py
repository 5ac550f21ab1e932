"""The global pass (issue 4): furnace, power balance, leaks, brute-force agreement, scaling,
shaft culling, two-sided surfaces, persistence. Scenes are small; tolerances are stated."""
import numpy as np
import pytest

from core import scenes, solver
from core.hierarchy import CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, Solution
from core.scene import Lamps, Scene, SceneError
from core.settings import SolverSettings


def leaves(sol):
    nd = sol.nodes
    return np.nonzero((nd.kind[: nd.n] == ELEMENT) & (nd.child_start[: nd.n] < 0))[0]


@pytest.mark.parametrize("rho", [0.5, 0.9, 0.99])
def test_furnace_every_leaf_is_E_over_one_minus_rho(rho):
    sol = solver.solve(scenes.furnace_box(rho=rho, emission=1.0, subdivide=2),
                       SolverSettings(iteration_tolerance=1e-4, max_iterations=5000))
    B = sol.B[leaves(sol)]
    expected = 1.0 / (1.0 - rho)
    assert np.all(np.abs(B / expected - 1) < 5e-3), (B.min(), B.max(), expected)
    assert sol.stats["converged"], sol.stats["residual"]
    assert sol.stats["residual"] < 1e-4
    assert sol.stats["iterations"] > 1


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
    3 by at most 0.03 %. About 2 min and 2 GB, most of it the reference's 16M pairs."""
    from tests.core.brute_force import solve_brute_force
    sc = scenes.cornell_box()
    ref, sides = solve_brute_force(sc, levels=4, rays=4, seed=3, order=2)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-5))
    ours = sol.B[sol.hierarchy.side_root]
    lum_ref = ref.mean(axis=1)
    rel = np.abs(ours.mean(axis=1) - lum_ref) / lum_ref
    print("per-polygon relative difference:", np.round(rel, 4))
    assert rel.max() < 0.02, rel
    A = sides.area
    tot = abs((ours.mean(1) * A).sum() / (lum_ref * A).sum() - 1)
    assert tot < 0.005, tot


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
    """About 1k, 4k and 16k polygons (coarse settings to keep the test short; the benchmark
    times the solve up to the classroom): links per polygon must not grow with the scene
    (clustering: O(n) links). Measured: 58, 43 and 14 links per polygon. Bound stated: < 70,
    and each larger scene no higher than the one before."""
    settings = SolverSettings(refine_tolerance=1e-2, min_element_area=1e-4, refine_passes=1,
                              visibility_rays=4)
    per = []
    for n_side in (13, 26, 52):        # ~1k, ~4k and ~16k polygons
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
    key = set(zip(L.recv.tolist(), L.src.tolist()))
    assert len(key) == len(L), "duplicate links"
    rc = chain(L.recv)
    sc_ = chain(L.src)
    for a in range(rc.shape[1]):
        for b in range(sc_.shape[1]):
            if a == 0 and b == 0:
                continue
            ra, sb = rc[:, a], sc_[:, b]
            ok = (ra >= 0) & (sb >= 0)
            hits = [k for k in zip(ra[ok].tolist(), sb[ok].tolist()) if k in key]
            assert not hits, f"link and an ancestor link on one chain: {hits[:3]}"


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
    assert back.stats["links"] == sol.stats["links"]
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
