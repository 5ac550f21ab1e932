"""Light units of the gathered scene against Cycles itself.

Each test builds a white diffuse plane (albedo 0.8, 2 x 2 m) lit by one source, seen from above by
an orthographic camera that frames it exactly (32 x 32 px), renders it with Cycles (CPU, box
filter 1 px, Standard view, no denoising, no adaptive sampling) and compares the mean pixel with
the prediction computed *from the gathered core scene alone*: irradiance E at 4 x 4 points per
pixel (the camera's rays through the pixel, from the gathered Camera), pixel = rho E / pi. The
prediction uses the measured Cycles conventions recorded in ``operators/gather.py``; agreement is
asserted within 2 % in the mean (most sources agree to 1e-4).
"""
from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
bpy.utils.expose_bundled_modules()

from test_gather import (G, add_lamp, camera, emission_material, ext_module, fresh,  # noqa: E402,F401
                         gradient_world, plane, principled, set_world)

RES = 32
SUB = 4                  # prediction points per pixel side
ALBEDO = 0.8
TOL = 0.02               # the bound on the mean


# ----------------------------------------------------------------------------- Cycles
def render_cycles(samples=128, seed=1):
    """Render the current scene with Cycles; (H, W, 3) float32 linear, row 0 at the top."""
    import OpenImageIO as oiio
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    c = sc.cycles
    c.device = "CPU"
    c.samples = samples
    c.seed = seed
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.max_bounces = 8
    c.diffuse_bounces = 8
    c.glossy_bounces = 0
    c.transmission_bounces = 0
    c.volume_bounces = 0
    c.caustics_reflective = c.caustics_refractive = False
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    r = sc.render
    assert (r.resolution_x, r.resolution_y, r.resolution_percentage) == (RES, RES, 100)
    r.film_transparent = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    vs = sc.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    d = tempfile.mkdtemp(prefix="radiosity-units-")
    path = os.path.join(d, "cycles.exr")
    r.filepath = path
    try:
        bpy.ops.render.render(write_still=True)
        inp = oiio.ImageInput.open(path)
        img = np.asarray(inp.read_image(format=oiio.FLOAT))
        inp.close()
    finally:
        if os.path.exists(path):
            os.remove(path)
        os.rmdir(d)
    return img.reshape(RES, RES, -1)[..., :3]


def white_floor():
    return plane("Floor", 2.0, mat=principled("White", (ALBEDO,) * 3))


def top_camera():
    """An orthographic camera framing the floor exactly, RES x RES pixels."""
    r = bpy.context.scene.render
    r.resolution_x = r.resolution_y = RES
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    return camera((0, 0, 5), (0, 0, 0), "ORTHO", ortho_scale=2.0, clip_start=0.01, clip_end=50)


# ----------------------------------------------------------------------------- prediction
def floor_points(cam):
    """(RES, RES, SUB*SUB, 3) points of the floor (z = 0) seen through each pixel."""
    assert cam.kind == "ORTHO"
    W, H = cam.width, cam.height
    f = (np.arange(SUB) + 0.5) / SUB
    cols = (np.arange(W)[:, None] + f[None]).ravel() / W          # (W*SUB,)
    rows = (np.arange(H)[:, None] + f[None]).ravel() / H
    x = cam.shift_x - cam.half_width + 2 * cam.half_width * cols
    y = cam.shift_y + cam.half_height - 2 * cam.half_height * rows   # row 0 at the top
    X, Y = np.meshgrid(x, y)
    M = cam.matrix_world
    o = X[..., None] * M[:3, 0] + Y[..., None] * M[:3, 1] + M[:3, 3]
    d = -M[:3, 2]
    t = -o[..., 2] / d[2]
    p = o + t[..., None] * d
    return p.reshape(H, SUB, W, SUB, 3).transpose(0, 2, 1, 3, 4).reshape(H, W, SUB * SUB, 3)


def lamp_irradiance(lamps, p, n=np.array([0.0, 0.0, 1.0]), soft_falloff=None):
    """Irradiance (..., 3) from the core Lamps on points p with normal n (no occluders).

    Point/spot: ``I cos / d^2`` (``/(d^2 + r^2)`` where ``soft_falloff`` is given: Cycles'
    soft falloff, which Lamps cannot express yet); spot: times Cycles' smoothstep mask.
    """
    cs = ext_module("core.scene")
    E = np.zeros(p.shape[:-1] + (3,))
    for k in range(len(lamps)):
        I = lamps.intensity[k]
        if lamps.kind[k] == cs.LAMP_SUN:
            E += I * max(0.0, float(-lamps.direction[k] @ n))
            continue
        d = lamps.position[k] - p
        d2 = np.einsum("...i,...i->...", d, d)
        dn = d / np.sqrt(d2)[..., None]
        cos = np.maximum(dn @ n, 0.0)
        r2 = lamps.radius[k] ** 2 if soft_falloff else 0.0
        e = cos / (d2 + r2)
        if lamps.kind[k] == cs.LAMP_SPOT:
            ch = math.cos(lamps.spot_size[k] / 2)
            ca = (-dn) @ lamps.direction[k]
            blend = lamps.spot_blend[k]
            if blend > 0:
                t = np.clip((ca - ch) / ((1 - ch) * blend), 0, 1)
                e = e * t * t * (3 - 2 * t)
            else:
                e = e * (ca > ch)
        E += e[..., None] * I
    return E


def _triangle_rule(m):
    """Barycentric (s, t) of the centroids of the m^2 equal sub-triangles of a triangle."""
    up = [((i + 1 / 3) / m, (j + 1 / 3) / m) for i in range(m) for j in range(m - i)]
    down = [((i + 2 / 3) / m, (j + 2 / 3) / m) for i in range(m) for j in range(m - i - 1)]
    return np.array(up + down)


def polygon_irradiance(scene, p, n=np.array([0.0, 0.0, 1.0]), m=16):
    """Irradiance (..., 3) on points p from every emitting polygon (numerical quadrature over
    its triangles, m^2 equal-area cells each)."""
    geom = ext_module("core.geometry")
    E = np.zeros(p.shape[:-1] + (3,))
    emit = np.nonzero(scene.poly_emission.max(axis=1) > 0)[0]
    if len(emit) == 0:
        return E
    nrm, _ = scene.poly_normals_areas()
    st = _triangle_rule(m)
    tris, owner = geom.triangulate(scene.poly_vertices[emit], scene.poly_nverts[emit])
    for tri, k in zip(tris, emit[owner]):
        a = 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
        if a == 0:
            continue
        q = tri[0] + st[:, :1] * (tri[1] - tri[0]) + st[:, 1:] * (tri[2] - tri[0])
        dA = a / len(q)
        L = scene.poly_emission[k] / np.pi
        for qq in q:
            d = qq - p
            d2 = np.einsum("...i,...i->...", d, d)
            dn = d / np.sqrt(d2)[..., None]
            cr = np.maximum(dn @ n, 0.0)
            ce = -(dn @ nrm[k])                       # > 0: the receiver is in front
            ce = np.where(ce > 0, ce, -ce if scene.poly_emits_back[k] else 0.0)
            E += (L * dA) * (cr * ce / d2)[..., None]
    return E


def sky_irradiance_up(sky):
    """Irradiance (3,) on an unoccluded upward surface from the gathered Sky."""
    if sky.is_constant:
        return np.pi * sky.radiance
    m = sky.radiance
    H, W = m.shape[:2]
    lat_hi = np.pi / 2 - np.arange(H) * np.pi / H            # row 0 at the zenith
    lat_lo = lat_hi - np.pi / H
    # integral of cos(theta) = sin(lat) over each cell, upper hemisphere only
    s_hi, s_lo = np.sin(lat_hi), np.sin(np.maximum(lat_lo, 0.0))
    w = np.where(lat_hi > 0, 0.5 * (s_hi ** 2 - s_lo ** 2), 0.0) * (2 * np.pi / W)
    return np.einsum("h,hwc->c", w, m)


def predicted_pixels(scene, E):
    """rho E / pi averaged over each pixel's points."""
    floor = np.array([scene.object_names[o] == "Floor" for o in scene.poly_object])
    rho = scene.poly_reflectance[floor][0]
    return rho * E.mean(axis=2) / np.pi


def check(cycles, pred, tol=TOL):
    c, p = cycles.mean(axis=(0, 1)), pred.reshape(-1, 3).mean(axis=0)
    ratio = c / np.where(p > 0, p, 1)
    print(f"Cycles mean {np.round(c, 5)}, predicted {np.round(p, 5)}, ratio {np.round(ratio, 5)}")
    np.testing.assert_allclose(c, p, rtol=tol)
    return ratio


def gather():
    g = ext_module("operators.gather")
    s, warnings = g.gather_scene(bpy.context)
    return s, warnings


# ----------------------------------------------------------------------------- lamps
@pytest.mark.parametrize("radius,soft", [(0.0, True), (0.3, False)])
def test_point_light(fresh, radius, soft):
    white_floor()
    top_camera()
    add_lamp("POINT", (0.3, -0.2, 1.5), energy=40.0, color=(1.0, 0.8, 0.6),
             shadow_soft_size=radius, use_soft_falloff=soft)
    s, _ = gather()
    pred = predicted_pixels(s, lamp_irradiance(s.lamps, floor_points(s.camera)))
    img = render_cycles(samples=16)
    ratio = check(img, pred)
    assert np.all(np.abs(ratio - 1) < 2e-3)             # measured: exact to ~1e-5
    # per pixel too: the pattern, not just the mean
    np.testing.assert_allclose(img, pred, rtol=0.01, atol=1e-4)


def test_point_light_soft_falloff_is_d2_plus_r2(fresh):
    """Soft Falloff (the default) with a radius: E = I cos / (d^2 + r^2), not I cos / d^2."""
    white_floor()
    top_camera()
    add_lamp("POINT", (0, 0, 0.8), energy=20.0, shadow_soft_size=0.4, use_soft_falloff=True)
    s, _ = gather()
    pts = floor_points(s.camera)
    soft = predicted_pixels(s, lamp_irradiance(s.lamps, pts, soft_falloff=True))
    plain = predicted_pixels(s, lamp_irradiance(s.lamps, pts))
    img = render_cycles(samples=64)
    check(img, soft, tol=5e-3)
    assert img.mean() < 0.9 * plain.mean()             # the point formula is ~14 % too bright here
    # The gathered lamp carries the flag the core's lamp factor uses (core/lamps.py).
    assert bool(s.lamps.soft_falloff[0])


def test_spot_light(fresh):
    white_floor()
    top_camera()
    add_lamp("SPOT", (0.1, 0.0, 1.2), (0.25, 0.0, 0.0), energy=60.0,
             spot_size=math.radians(70), spot_blend=0.5)
    s, _ = gather()
    pred = predicted_pixels(s, lamp_irradiance(s.lamps, floor_points(s.camera)))
    img = render_cycles(samples=32)
    check(img, pred, tol=5e-3)
    np.testing.assert_allclose(img, pred, atol=0.02 * pred.max())


def test_sun_light(fresh):
    white_floor()
    top_camera()
    add_lamp("SUN", (0, 0, 3), (math.radians(35), 0.0, math.radians(20)), energy=2.5,
             angle=math.radians(8), color=(0.9, 1.0, 0.8))
    s, _ = gather()
    pred = predicted_pixels(s, lamp_irradiance(s.lamps, floor_points(s.camera)))
    img = render_cycles(samples=16)
    ratio = check(img, pred)
    assert np.all(np.abs(ratio - 1) < 2e-3)


@pytest.mark.parametrize("shape,size,size_y,scale", [
    ("SQUARE", 0.5, 0.5, (1.0, 1.0, 1.0)),
    ("RECTANGLE", 0.8, 0.3, (1.5, 0.5, 1.0)),
    ("DISK", 0.6, 0.6, (1.0, 1.0, 1.0)),
    ("ELLIPSE", 0.8, 0.4, (1.0, 1.0, 1.0)),
])
def test_area_light(fresh, shape, size, size_y, scale):
    white_floor()
    top_camera()
    ob = add_lamp("AREA", (0.1, 0.1, 1.0), (0.2, 0.0, 0.0), energy=30.0, shape=shape, size=size,
                  size_y=size_y, color=(1.0, 0.9, 0.7))
    ob.scale = scale
    s, _ = gather()
    lamp = np.array([s.object_names[o] == "Area" for o in s.poly_object])
    assert lamp.any() and not s.poly_camera_visible[lamp].any()
    pred = predicted_pixels(s, polygon_irradiance(s, floor_points(s.camera)))
    img = render_cycles(samples=128)
    check(img, pred)


# ----------------------------------------------------------------------------- emissive meshes
def _emitter(mat, facing_down):
    ob = plane("Emitter", 0.6, z=1.0, mat=mat, down=facing_down)
    ob.visible_camera = False          # the camera looks through it at the floor
    return ob


def test_emission_shader_mesh_emits_from_both_faces(fresh):
    white_floor()
    top_camera()
    _emitter(emission_material("Glow", (1.0, 0.7, 0.4), 5.0), facing_down=False)  # faces UP
    s, _ = gather()
    em = np.array([s.object_names[o] == "Emitter" for o in s.poly_object])
    assert s.poly_emits_back[em].all()
    np.testing.assert_allclose(s.poly_emission[em][0], np.pi * 5.0 * np.array([1.0, 0.7, 0.4]),
                               rtol=1e-6)
    pred = predicted_pixels(s, polygon_irradiance(s, floor_points(s.camera)))
    assert pred.mean() > 0.1
    img = render_cycles(samples=128)
    check(img, pred)


@pytest.mark.parametrize("facing_down", [True, False])
def test_backfacing_emitter_emits_from_its_front_only(fresh, facing_down):
    white_floor()
    top_camera()
    mat = principled("Panel", (0.0, 0.0, 0.0), emission=(0.5, 1.0, 0.8), strength=6.0,
                     backfacing=True)
    _emitter(mat, facing_down)
    s, _ = gather()
    em = np.array([s.object_names[o] == "Emitter" for o in s.poly_object])
    assert not s.poly_emits_back[em].any()
    pred = predicted_pixels(s, polygon_irradiance(s, floor_points(s.camera)))
    img = render_cycles(samples=128)
    if facing_down:
        assert pred.mean() > 0.1
        check(img, pred)
    else:                                    # its back faces the floor: no light at all
        assert pred.max() == 0.0
        assert img.max() < 1e-3


# ----------------------------------------------------------------------------- world
def test_constant_world(fresh):
    white_floor()
    top_camera()
    set_world((0.3, 0.5, 0.7), strength=1.5)
    s, _ = gather()
    E = np.broadcast_to(sky_irradiance_up(s.sky), (RES, RES, SUB * SUB, 3))
    pred = predicted_pixels(s, E)
    img = render_cycles(samples=128)
    check(img, pred)


def test_sky_ground_gradient_world(fresh):
    """A smooth gradient, colour = mix(ground, sky, clamp(z)): the floor's irradiance is the
    integral of the gathered map over the upper hemisphere (numerically, from the map)."""
    white_floor()
    top_camera()
    ground, sky = np.array([0.1, 0.08, 0.05]), np.array([0.6, 0.8, 1.2])
    gradient_world(tuple(ground), tuple(sky), linear=True)
    s, _ = gather()
    assert s.sky.radiance.shape == (32, 64, 3)
    E_map = sky_irradiance_up(s.sky)
    # analytic: L = g + (s - g) cos(theta) above the horizon -> E = pi g + 2 pi / 3 (s - g)
    E_exact = np.pi * ground + 2 * np.pi / 3 * (sky - ground)
    np.testing.assert_allclose(E_map, E_exact, rtol=0.01)
    pred = predicted_pixels(s, np.broadcast_to(E_map, (RES, RES, SUB * SUB, 3)))
    img = render_cycles(samples=256)
    check(img, pred)


def test_area_light_is_invisible_to_camera_and_casts_no_shadow(fresh):
    """Between the camera and the floor, facing the camera, under a tilted sun: Cycles shows
    neither the lamp nor its shadow (the floor is uniformly sunlit), as gathered."""
    white_floor()
    top_camera()
    add_lamp("SUN", (0, 0, 3), (math.radians(30), 0, 0), energy=math.pi)
    lamp = add_lamp("AREA", (0, 0, 1.0), (math.pi, 0, 0), name="Panel", energy=2.0,
                    shape="SQUARE", size=0.6)                   # faces up, at the camera
    s, _ = gather()
    sel = np.array([s.object_names[o] == "Panel" for o in s.poly_object])
    assert not s.poly_camera_visible[sel].any() and not s.poly_casts_shadow[sel].any()
    assert lamp.visible_camera is False
    # the panel's light goes up, away from the floor: only the sun lights it, unshadowed
    E = lamp_irradiance(s.lamps, floor_points(s.camera)) + \
        polygon_irradiance(s, floor_points(s.camera))
    pred = predicted_pixels(s, E)
    np.testing.assert_allclose(pred, ALBEDO * math.cos(math.radians(30)), rtol=1e-6)
    img = render_cycles(samples=16)
    np.testing.assert_allclose(img, pred, rtol=1e-3)           # every pixel: no lamp, no shadow


def _glow_square(name, center, hide=False, collection=None):
    # 0.5 m squares centred on multiples of 0.5 m: edges on pixel borders (8 px per metre)
    ob = plane(name, 0.5, mat=emission_material(name + "Glow", (1, 1, 1), 1.0))
    ob.location = center
    ob.hide_render = hide
    if collection is not None:
        bpy.context.scene.collection.objects.unlink(ob)
        collection.objects.link(ob)
    return ob


def test_instances_of_objects_hidden_from_render_match_cycles(fresh):
    """Vertex and collection instances of an object hidden from rendering do not render;
    geometry-node instances of it do. Emissive squares seen from above: the covered fraction of
    the image (radiance 1 on black) must match the gathered camera-visible emitters."""
    top_camera()
    bpy.context.scene.camera.data.ortho_scale = 4.0
    _glow_square("Plain", (-1.5, 1.5, 0), hide=True)                     # hidden: nothing
    child = _glow_square("Child", (0, 0, 0), hide=True)                  # vertex instances
    me = bpy.data.meshes.new("Points")
    me.from_pydata([(-1.5, -1.5, 0), (-0.5, -1.5, 0)], [], [])
    par = bpy.data.objects.new("Points", me)
    bpy.context.scene.collection.objects.link(par)
    par.instance_type = "VERTS"
    child.parent = par
    col = bpy.data.collections.new("Props")                              # collection instance
    _glow_square("InColHidden", (0.5, 1.5, 0), hide=True, collection=col)
    _glow_square("InColShown", (1.5, 1.5, 0), collection=col)
    inst = bpy.data.objects.new("Inst", None)
    inst.instance_type = "COLLECTION"
    inst.instance_collection = col
    bpy.context.scene.collection.objects.link(inst)
    src = _glow_square("Scattered", (0, 0, 0), hide=True)                # geometry nodes
    host = bpy.data.objects.new("Host", bpy.data.meshes.new("Host"))
    bpy.context.scene.collection.objects.link(host)
    ng = bpy.data.node_groups.new("Scatter", "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    ng.nodes.new("NodeGroupInput")
    out = ng.nodes.new("NodeGroupOutput")
    line = ng.nodes.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = 2
    line.inputs["Start Location"].default_value = (0.5, -0.5, 0.0)
    line.inputs["Offset"].default_value = (1.0, 0.0, 0.0)
    iop = ng.nodes.new("GeometryNodeInstanceOnPoints")
    info = ng.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = src
    ng.links.new(line.outputs["Mesh"], iop.inputs["Points"])
    ng.links.new(info.outputs["Geometry"], iop.inputs["Instance"])
    ng.links.new(iop.outputs["Instances"], out.inputs[0])
    host.modifiers.new("GN", "NODES").node_group = ng
    s, _ = gather()
    assert s.n_polygons == 3                  # InColShown + 2 geometry-node instances
    _, area = s.poly_normals_areas()
    seen = s.poly_camera_visible & (s.poly_emission.max(axis=1) > 0)
    view = (2 * s.camera.half_width) * (2 * s.camera.half_height)
    radiance = s.poly_emission[seen][:, 0] / np.pi
    predicted = float((radiance * area[seen]).sum() / view)
    img = render_cycles(samples=16)
    print(f"covered: Cycles {img[..., 0].mean():.5f}, gathered {predicted:.5f}")
    np.testing.assert_allclose(img[..., 0].mean(), predicted, rtol=TOL)


def test_exposure_temperature_and_unnormalized_area(fresh):
    """Light colour x 2^exposure x temperature colour; an area light with Normalize off has
    radiance P / pi whatever its size."""
    white_floor()
    top_camera()
    p = add_lamp("POINT", (0.2, 0.1, 1.4), energy=8.0, color=(1.0, 0.6, 0.4), exposure=1.5)
    p.data.use_temperature = True
    p.data.temperature = 4000.0
    add_lamp("AREA", (-0.3, 0.0, 0.9), energy=3.0, shape="RECTANGLE", size=0.4, size_y=0.2,
             normalize=False)
    s, _ = gather()
    pts = floor_points(s.camera)
    pred = predicted_pixels(s, lamp_irradiance(s.lamps, pts) + polygon_irradiance(s, pts))
    img = render_cycles(samples=128)
    check(img, pred)
