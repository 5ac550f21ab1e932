"""View importance (core.importance) and refinement for the camera's image (SolverSettings.importance).

The scene that needs it: a 1 m box on a ground plane 400 m wide under a sun, the shared
classroom's situation (a 10 m room on a 220 m floor triangle). Refining for the whole scene
spends the budget on the ground; refining for a camera that looks at the box resolves its shadow.
"""
from __future__ import annotations

import numpy as np
import pytest

from core import solver
from core.hierarchy import ELEMENT, Hierarchy, Sides
from core.importance import ViewImportance
from core.local_pass import shade_points
from core.scene import LAMP_SUN, Camera, Lamps, Scene
from core.settings import LocalPassSettings, SolverSettings
from core.visibility import RayCaster
from tools import scenes
from tools.scenes import box_faces, look_at

SUN = np.array([-1.0, 0.3, -1.0]) / np.linalg.norm([-1.0, 0.3, -1.0])   # direction of travel


def _box_on_ground(half_ground=200.0, camera=None):
    ground = np.array([[[-half_ground, -half_ground, 0], [half_ground, -half_ground, 0],
                        [half_ground, half_ground, 0], [-half_ground, half_ground, 0]]])
    box = np.asarray(box_faces((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0), inward=False))
    box = np.delete(box, 4, axis=0)          # the bottom face lies on the ground
    v = np.concatenate([ground, box])
    lamps = Lamps().add(LAMP_SUN, direction=SUN, intensity=(3.0, 3.0, 3.0), angle=0.01)
    obj = np.r_[0, np.ones(len(box), int)]
    return Scene.from_polygons(v, reflectance=0.5, lamps=lamps, obj=obj,
                               object_names=["ground", "box"], camera=camera)


def _camera_at_box():
    # 6 m away, looking down at the box and the ground behind it, where the shadow falls.
    return Camera(matrix_world=look_at((-4.0, -4.0, 3.5), (1.0, 0.2, 0.0)), width=64, height=48,
                  half_width=0.5, half_height=0.375)


def _shadow_points(n=50):
    """Ground points inside the box's sun shadow (computed from the sun direction)."""
    rng = np.random.default_rng(3)
    # a point at height z on the box top edge casts to ground along SUN: shift = z * SUN_xy / -SUN_z
    shift = SUN[:2] / -SUN[2]
    c = np.stack([rng.uniform(-0.35, 0.35, n), rng.uniform(-0.35, 0.35, n)], 1) + 0.6 * shift
    return np.c_[c, np.zeros(n)]


def _ground_value(sol, pts):
    res = shade_points(sol, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), np.zeros(len(pts), int),
                       LocalPassSettings(method="A"))
    return res.radiosity[:, 0]


def test_film_samples_measure_the_share_of_the_image_and_the_area_it_covers():
    # Orthographic camera 4 m x 4 m face-on to a 1 m x 1 m quad: 1/16 of the film sees it, and
    # the image is spread over exactly that quad's area.
    quad = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    cam = Camera(kind="ORTHO", matrix_world=look_at((0.5, 0.5, 5.0), (0.5, 0.5, 0.0), up=(0, 1, 0)),
                 width=64, height=64, half_width=2.0, half_height=2.0)
    sc = Scene.from_polygons(quad, emission=1.0, camera=cam)
    h = Hierarchy(sc, Sides(sc))
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, scene_size=sc.size)
    view = ViewImportance(h, cam, caster, np.random.default_rng(0), samples=1 << 14)
    assert view.hit_share == pytest.approx(1 / 16, rel=0.02)
    assert view.effective_area == pytest.approx(1.0, rel=0.02)
    h.split_elements(h.side_root[:1])
    W = view.direct(h)
    nd = h.nodes
    kids = np.arange(nd.child_start[h.side_root[0]], nd.child_start[h.side_root[0]] + 4)
    # every node's W times its area is its share of the film, and children add up to the parent
    assert (W[kids] * nd.area[kids]).sum() == pytest.approx(view.hit_share, rel=1e-12)
    assert W[h.side_root[0]] * nd.area[h.side_root[0]] == pytest.approx(view.hit_share, rel=1e-12)
    assert W[h.root] * nd.area[h.root] == pytest.approx(view.hit_share, rel=1e-12)
    # the four quarters of the quad are each seen by a quarter of those samples
    assert np.allclose(W[kids] * nd.area[kids], view.hit_share / 4, rtol=0.05)


def test_importance_is_the_adjoint_of_the_solution():
    # M = sum_r A_r W_r B_r (what the film sees) equals sum_s A_s E_s Y_s (what the emitters
    # send, weighted by importance) for the discrete system of the links. An open grey scene
    # (a lamp quad over a floor beside a wall), so that no row is normalised (that is not in
    # the adjoint) and one reflectance serves every channel.
    quads = np.array([
        [[-0.5, -0.5, 1.0], [-0.5, 0.5, 1.0], [0.5, 0.5, 1.0], [0.5, -0.5, 1.0]],    # emitter, down
        [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]],                            # floor, up
        [[-1, -1, 0], [-1, 1, 0], [-1, 1, 1.5], [-1, -1, 1.5]],                      # wall, +x
    ], float)
    cam = Camera(matrix_world=look_at((3.0, 0.5, 1.2), (-0.5, 0.0, 0.3)), width=48, height=32,
                 half_width=0.6, half_height=0.4)
    sc = Scene.from_polygons(quads, reflectance=[0.0, 0.6, 0.6], emission=[5.0, 0.0, 0.0],
                             camera=cam)
    sol = solver.solve(sc, SolverSettings(importance="camera", refine_tolerance=1e-3,
                                          iteration_tolerance=1e-7))
    st = sol.stats["importance"]
    h, nd = sol.hierarchy, sol.nodes
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow, scene_size=sc.size)
    view = ViewImportance(h, sc.camera, caster, np.random.default_rng(5))
    W = view.direct(h)
    g = solver._gathered_importance(h, sol.links, W)
    n = nd.n
    leaf = (nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0)
    A = nd.area[:n]
    M_film = float(np.sum((W * A)[leaf] * sol.B[:n, 0][leaf]))
    M_emit = float(np.sum((A * (W + g))[leaf] * nd.emission[:n, 0][leaf]))
    assert M_emit == pytest.approx(M_film, rel=2e-3)
    # the gathered importance is what makes them agree: most of the image is reflected light
    assert float(np.sum((A * W)[leaf] * nd.emission[:n, 0][leaf])) < 0.4 * M_film
    assert st["image_radiosity"] > 0 and 0.2 < st["hit_share"] <= 1


@pytest.fixture(scope="module")
def box_on_ground_solutions():
    sc = _box_on_ground(camera=_camera_at_box())
    kw = dict(refine_tolerance=2e-4, visibility_rays=16)
    return sc, solver.solve(sc, SolverSettings(importance="camera", **kw)), \
        solver.solve(sc, SolverSettings(importance="scene", **kw))


def test_refining_for_the_camera_resolves_a_small_shadow_on_a_huge_plane(box_on_ground_solutions):
    sc, cam_sol, scene_sol = box_on_ground_solutions
    lit = _ground_value(cam_sol, np.array([[-3.0, 2.0, 0.0], [2.0, -3.0, 0.0]]))
    # the lit ground's stored radiosity is the sun's: rho E cos (no sky, the box is small)
    assert lit == pytest.approx(0.5 * 3.0 * -SUN[2], rel=0.05)
    shadow = _ground_value(cam_sol, _shadow_points())
    # in the shadow only light reflected by the box arrives: well under a fifth of the sun's
    assert shadow.mean() < 0.2 * lit.mean()
    # refined for the whole scene, the 400 m plane's elements are far larger than the shadow
    assert _ground_value(scene_sol, _shadow_points()).mean() > 0.5 * lit.mean()


def test_refining_for_the_camera_leaves_the_unseen_ground_coarse(box_on_ground_solutions):
    sc, cam_sol, scene_sol = box_on_ground_solutions
    eye, target = np.array([-4.0, -4.0, 3.5]), np.array([1.0, 0.2, 0.0])
    forward = (target - eye) * [1, 1, 0]
    forward /= np.linalg.norm(forward)

    def ground_leaves(sol):
        nd = sol.nodes
        n = nd.n
        leaf = (nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0)
        on_ground = sol.hierarchy.sides.polygon[np.maximum(nd.side[:n], 0)] == 0
        near = np.linalg.norm(nd.centroid[:n, :2], axis=1) < 3
        behind = (nd.centroid[:n] - eye) @ forward < -10      # 10 m behind the camera
        return nd.area[:n], leaf & on_ground & near, leaf & on_ground & behind
    area, near, behind = ground_leaves(cam_sol)
    # where the camera looks, elements of a few square centimetres (the shadow's edges)...
    assert area[near].min() < 0.05
    # ...behind it, where only light that reaches the box matters, a thousand times larger
    assert area[behind].min() > 1000 * area[near].min()
    assert behind.sum() < 300
    # the image is spread over the box and the ground near it, not the 160,000 m2 plane
    assert cam_sol.stats["importance"]["effective_area"] < 200
    assert scene_sol.stats["importance"] is None


def test_camera_importance_without_a_camera_falls_back_with_a_warning():
    sc = _box_on_ground()
    sol = solver.solve(sc, SolverSettings(importance="camera", refine_tolerance=1e-2))
    assert sol.stats["importance"] is None
    assert any("no camera" in w for w in sol.stats["warnings"])


def test_an_unknown_importance_is_a_clear_error():
    from core.scene import SceneError
    with pytest.raises(SceneError, match="importance"):
        solver.solve(_box_on_ground(), SolverSettings(importance="view"))
