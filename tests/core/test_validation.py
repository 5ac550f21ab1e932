"""Input validation: Scene.validate() and shade_points reject what the core cannot solve.

Each bad input once produced NaN pixels, a silent wrong answer or a bare IndexError (review,
section 3); now it is a :class:`SceneError` naming the problem. Scenes are the Cornell box at a
tiny resolution with loose solver settings (a solve takes well under a second).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

from core import solver
from core.local_pass import shade_points
from core.scene import LAMP_POINT, LAMP_SPOT, LAMP_SUN, Lamps, Scene, SceneError, Sky
from core.settings import LocalPassSettings, SolverSettings
from tools import scenes

LOOSE = SolverSettings(refine_tolerance=1e-2, min_element_area=1e-3, visibility_rays=4,
                       refine_passes=1, iteration_tolerance=1e-6)
FLOOR = 0                                   # the Cornell box's floor polygon
FLOOR_POINT = np.array([[0.45, -0.1, 0.0]])
UP = np.array([[0.0, 0.0, 1.0]])


def box():
    return scenes.cornell_box(8, 8)


def with_lamp(**kw):
    sc = box()
    args = dict(position=(0.2, -0.2, 0.4), intensity=1.0, name="Key")
    args.update(kw)
    sc.lamps = Lamps().add(args.pop("kind", LAMP_POINT), **args)
    return sc


@pytest.fixture(scope="module")
def solution():
    return solver.solve(box(), LOOSE)


# ------------------------------------------------------------------ valid scenes still pass
def test_cornell_box_and_lamps_pass_validation():
    sc = box()
    sc.validate()
    assert sc.warnings == []
    sc = with_lamp()
    sc.lamps = sc.lamps.add(LAMP_SPOT, position=(0.3, -0.3, 0.5), direction=(0, 0, -1),
                            spot_size=0.8, spot_blend=0.2, radius=0.01, name="Spot")
    sc.lamps = sc.lamps.add(LAMP_SUN, direction=(0.1, 0.2, -1), angle=0.01, name="Sun")
    sc.sky = Sky(np.full((4, 8, 3), 0.1))
    sc.validate()
    assert sc.warnings == []


def test_valid_scene_solves_converged(solution):
    assert solution.stats["converged"]
    assert np.all(np.isfinite(solution.B))


# ------------------------------------------------------------------ lamps
@pytest.mark.parametrize("field,value,match", [
    ("intensity", np.inf, r"NaN or infinite lamp intensity for 'Key' \(lamp 0\)"),
    ("intensity", np.nan, r"NaN or infinite lamp intensity for 'Key'"),
    ("position", np.nan, r"NaN or infinite lamp position for 'Key' \(lamp 0\)"),
    ("position", -np.inf, r"NaN or infinite lamp position"),
    ("radius", np.nan, r"NaN or infinite lamp radius"),
    ("spot_blend", np.nan, r"NaN or infinite lamp spot_blend"),
])
def test_non_finite_lamp_fields_are_errors(field, value, match):
    sc = with_lamp()
    a = getattr(sc.lamps, field)
    if a.ndim == 2:
        a[0, 0] = value
    else:
        a[0] = value
    with pytest.raises(SceneError, match=match):
        sc.validate()


def test_infinite_lamp_is_rejected_by_the_solver():
    with pytest.raises(SceneError, match="NaN or infinite lamp intensity"):
        solver.solve(with_lamp(intensity=np.inf), LOOSE)


@pytest.mark.parametrize("intensity", [-2.0, (1.0, -0.1, 1.0)])
def test_negative_lamp_intensity_is_an_error(intensity):
    with pytest.raises(SceneError, match=r"negative intensity for 'Key' \(lamp 0\)"):
        with_lamp(intensity=intensity).validate()


@pytest.mark.parametrize("field,match", [
    ("radius", "negative radius"), ("angle", "negative sun angle"),
    ("spot_size", "negative spot size")])
def test_negative_lamp_sizes_are_errors(field, match):
    sc = with_lamp()
    getattr(sc.lamps, field)[0] = -0.1
    with pytest.raises(SceneError, match=match + r" for 'Key'"):
        sc.validate()


@pytest.mark.parametrize("kind", [LAMP_SPOT, LAMP_SUN])
@pytest.mark.parametrize("direction,match", [
    ((0.0, 0.0, 0.0), "must be a unit vector, its length is 0"),
    ((0.0, 0.0, -2.0), "must be a unit vector, its length is 2"),
    ((np.nan, 0.0, -1.0), "NaN or infinite lamp direction")])
def test_bad_lamp_directions_are_errors(kind, direction, match):
    sc = with_lamp(kind=kind)
    sc.lamps.direction[0] = direction
    with pytest.raises(SceneError, match=match):
        sc.validate()


def test_a_point_lamp_ignores_its_direction_length():
    sc = with_lamp()
    sc.lamps.direction[0] = 0.0              # unused by point lamps
    sc.validate()


def test_unknown_lamp_kind_is_an_error():
    sc = with_lamp()
    sc.lamps.kind[0] = 7
    with pytest.raises(SceneError, match=r"unknown lamp kind \[7\] for 'Key'"):
        sc.validate()


def test_lamp_arrays_of_the_wrong_length_are_an_error():
    sc = with_lamp()
    sc.lamps.radius = np.zeros(2)
    with pytest.raises(SceneError, match="lamp arrays disagree: radius"):
        sc.validate()


def test_unnamed_lamps_are_named_by_index():
    sc = with_lamp()
    sc.lamps = sc.lamps.add(LAMP_POINT, intensity=-1.0)
    sc.lamps.name = []
    with pytest.raises(SceneError, match=r"negative intensity for lamp 1"):
        sc.validate()


# ------------------------------------------------------------------ sky
@pytest.mark.parametrize("radiance,match", [
    (np.array([np.nan, 0.1, 0.1]), r"NaN or infinite radiance in the world \(sky\) colour"),
    (np.array([0.1, np.inf, 0.1]), r"NaN or infinite radiance in the world \(sky\) colour"),
    (np.array([-0.5, -0.5, -0.5]), r"negative radiance in the world \(sky\) colour"),
])
def test_bad_constant_sky_is_an_error(radiance, match):
    sc = box()
    sc.sky = Sky(radiance)
    with pytest.raises(SceneError, match=match):
        sc.validate()


def test_bad_sky_map_is_an_error_with_the_pixel_count():
    sc = box()
    m = np.full((4, 8, 3), 0.2)
    m[1, 2, 0] = np.nan
    sc.sky = Sky(m)
    with pytest.raises(SceneError, match=r"NaN or infinite radiance in the world \(sky\) map "
                                         r"in 1 of 32 pixels"):
        sc.validate()
    m[1, 2, 0] = -1.0
    m[3, 3, 1] = -0.5
    with pytest.raises(SceneError, match=r"negative radiance in the world \(sky\) map in 2 of "
                                         r"32 pixels \(min -1\)"):
        sc.validate()


def test_sky_of_the_wrong_shape_is_an_error():
    sc = box()
    sc.sky = Sky(np.zeros((4, 8)))
    with pytest.raises(SceneError, match=r"colour \(3,\) or an equirectangular map"):
        sc.validate()


def test_nan_sky_with_no_other_light_names_the_sky_not_no_light():
    sc = box()
    sc.poly_emission[:] = 0.0
    sc.sky = Sky(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(SceneError, match="NaN or infinite radiance in the world"):
        sc.validate()


# ------------------------------------------------------------------ polygons
@pytest.mark.parametrize("n", [5, 2, 0])
def test_vertex_counts_other_than_3_or_4_are_errors(n):
    sc = box()
    sc.poly_nverts[FLOOR] = n
    with pytest.raises(SceneError, match=rf"polygons must have 3 or 4 vertices \(poly_nverts\): "
                                         rf"1 polygon in floor has {n}"):
        sc.validate()


def test_reflectance_above_one_warns_once_and_still_solves():
    sc = box()
    sc.poly_reflectance[sc.poly_object == sc.object_names.index("short")] = 1.7
    sc.validate()
    sc.validate()
    want = "reflectance above 1 in material 'material' (5 polygons) is clipped to 1"
    assert [w for w in sc.warnings if "reflectance" in w] == [
        want + ": a surface cannot reflect more light than it receives"]
    sol = solver.solve(sc, LOOSE)           # validates again: still one warning
    assert sum("reflectance above 1" in w for w in sc.warnings) == 1
    assert sum("reflectance above 1" in w for w in sol.stats["warnings"]) == 1
    assert np.all(np.isfinite(sol.B))


def test_reflectance_warning_names_the_materials():
    sc = box()
    sc.material_names = ["white", "red"]
    sc.material_texture = [None, None]
    sc.poly_material[:] = 0
    sc.poly_material[sc.poly_object == sc.object_names.index("red")] = 1
    sc.poly_reflectance[:] = 1.2
    sc.validate()
    assert any("in materials 'red', 'white'" in w for w in sc.warnings)


def test_reflectance_of_exactly_one_does_not_warn():
    sc = box()
    sc.poly_reflectance[FLOOR] = 1.0
    sc.validate()
    assert sc.warnings == []


# ------------------------------------------------------------------ camera
@pytest.mark.parametrize("change,match", [
    (lambda c: c.matrix_world.__setitem__((0, 3), np.nan), "camera's matrix .* NaN or infinite"),
    (lambda c: c.matrix_world.__setitem__((1, 1), np.inf), "camera's matrix .* NaN or infinite"),
    (lambda c: c.matrix_world.__setitem__((slice(0, 3), 0), 0.0), "zero axis"),
    (lambda c: setattr(c, "matrix_world", np.eye(3)), "must be 4 x 4"),
    (lambda c: setattr(c, "width", 0), r"image width must be a whole number of pixels >= 1"),
    (lambda c: setattr(c, "height", -3), r"image height must be a whole number of pixels >= 1"),
    (lambda c: setattr(c, "width", 2.5), r"image width must be a whole number"),
    (lambda c: setattr(c, "half_width", 0.0), r"film size \(half_width\) must be finite and "
                                              r"positive"),
    (lambda c: setattr(c, "half_height", -0.1), r"film size \(half_height\)"),
    (lambda c: setattr(c, "half_height", np.nan), r"film size \(half_height\)"),
    (lambda c: setattr(c, "shift_x", np.nan), r"camera's shift_x is NaN or infinite"),
    (lambda c: setattr(c, "kind", "PANO"), r"camera kind must be 'PERSP' or 'ORTHO'"),
])
def test_bad_cameras_are_errors(change, match):
    sc = box()
    sc.camera.matrix_world = sc.camera.matrix_world.copy()
    change(sc.camera)
    with pytest.raises(SceneError, match=match):
        sc.validate()
    with pytest.raises(SceneError, match=match):
        sc.camera.validate()


def test_render_image_checks_the_camera_it_is_given():
    from core import render
    sc = box()
    sol = solver.solve(sc, LOOSE)
    cam = copy.copy(sc.camera)
    cam.width = cam.height = 8
    cam.matrix_world = np.full((4, 4), np.nan)
    with pytest.raises(SceneError, match="camera"):
        render.render_image(sol, cam)


def test_scene_without_camera_passes():
    sc = box()
    sc.camera = None
    sc.validate()


# ------------------------------------------------------------------ the solver's converged flag
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_solver_does_not_report_converged_for_non_finite_radiosity(monkeypatch):
    """Bypassing validation, an infinite lamp gives B = inf/NaN; the relative change is then 0,
    which used to read as converged."""
    monkeypatch.setattr(Scene, "validate", lambda self: None)
    sol = solver.solve(with_lamp(intensity=np.inf), LOOSE)
    assert not np.all(np.isfinite(sol.B))
    assert sol.stats["converged"] is False


# ------------------------------------------------------------------ shade_points indices
@pytest.mark.parametrize("method", ["A", "F"])
def test_polygon_minus_one_is_no_polygon_zero_light(solution, method):
    st = LocalPassSettings(method=method, rays=4)
    x = np.concatenate([FLOOR_POINT, FLOOR_POINT, FLOOR_POINT])
    n = np.concatenate([UP, UP, UP])
    both = shade_points(solution, x, n, np.array([FLOOR, -1, FLOOR]), st)
    assert both.radiosity.shape == (3, 3) and both.irradiance.shape == (3, 3)
    np.testing.assert_array_equal(both.radiosity[1], 0.0)
    np.testing.assert_array_equal(both.irradiance[1], 0.0)
    assert both.stats["points_without_polygon"] == 1
    # The other points are what they are on their own, with the same sampling sequence index.
    alone = shade_points(solution, x[[0, 2]], n[[0, 2]], np.array([FLOOR, FLOOR]), st,
                         sequence=[0, 2])
    np.testing.assert_array_equal(both.radiosity[[0, 2]], alone.radiosity)
    np.testing.assert_array_equal(both.irradiance[[0, 2]], alone.irradiance)
    # -1 does not wrap to the last polygon (the light)
    assert np.all(both.radiosity[0] < 5.0)


def test_only_points_on_no_polygon(solution):
    r = shade_points(solution, FLOOR_POINT, UP, np.array([-1]), LocalPassSettings(method="F"))
    np.testing.assert_array_equal(r.radiosity, 0.0)
    np.testing.assert_array_equal(r.irradiance, 0.0)


@pytest.mark.parametrize("index", [999, 16, -2])
def test_polygon_index_out_of_range_is_an_error(solution, index):
    P = solution.scene.n_polygons
    with pytest.raises(SceneError, match=rf"polygon index {index} is out of range: the scene has "
                                         rf"{P} polygons"):
        shade_points(solution, FLOOR_POINT, UP, np.array([index]), LocalPassSettings())


def test_polygon_count_must_match_points(solution):
    with pytest.raises(SceneError, match="2 points but 1 polygon indices"):
        shade_points(solution, np.concatenate([FLOOR_POINT] * 2), np.concatenate([UP] * 2),
                     np.array([FLOOR]), LocalPassSettings())
