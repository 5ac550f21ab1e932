"""operators/gather.py: what a Blender scene gathers to (geometry, materials, lamps, camera,
world, bad input), checked against values computed independently from the bpy data.

Light units against Cycles renders are in test_gather_units.py.
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
bpy.utils.expose_bundled_modules()

from conftest import ext_module  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CORNELL = REPO.parent / "shared" / "scenes" / "cornell_box" / "cornell_box.blend"
BLENDER5 = bpy.app.version >= (5, 0, 0)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def G(ext):
    return ext_module("operators.gather")


@pytest.fixture
def core_scene(ext):
    return ext_module("core.scene")


@pytest.fixture
def fresh(ext):
    """An empty file: no objects, no world."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


# ----------------------------------------------------------------------------- builders
def use_nodes(idblock):
    """Node trees are always on in 5.x (``use_nodes`` is deprecated there)."""
    if not BLENDER5:
        idblock.use_nodes = True


def mesh_object(name, verts, faces, mat=None, *, collection=None, uv=None):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(f) for f in faces])
    if uv is not None:
        layer = me.uv_layers.new(name="UVMap")
        layer.uv.foreach_set("vector", np.asarray(uv, np.float32).ravel())
    if mat is not None:
        me.materials.append(mat)
    me.update()
    ob = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def plane(name="Plane", size=2.0, z=0.0, mat=None, down=False, uv=False):
    h = size / 2
    v = [(-h, -h, z), (h, -h, z), (h, h, z), (-h, h, z)]
    f = [(0, 3, 2, 1)] if down else [(0, 1, 2, 3)]
    uvs = [(0, 0), (0, 1), (1, 1), (1, 0)] if down else [(0, 0), (1, 0), (1, 1), (0, 1)]
    return mesh_object(name, v, f, mat, uv=uvs if uv else None)


def cube(name="Cube", size=1.0, center=(0, 0, 0), mat=None, inward=False):
    """A closed cube with outward faces (``inward``: reversed faces)."""
    h = size / 2
    c = np.asarray(center, float)
    v = [c + np.array([x, y, z]) * h for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)]
    f = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    if inward:
        f = [tuple(reversed(x)) for x in f]
    return mesh_object(name, v, f, mat)


def principled(name, base=(0.8, 0.8, 0.8), emission=None, strength=1.0, backfacing=False):
    mat = bpy.data.materials.new(name)
    use_nodes(mat)
    nt = mat.node_tree
    p = nt.nodes.get("Principled BSDF")
    p.inputs["Base Color"].default_value = (*base, 1.0)
    p.inputs["Roughness"].default_value = 1.0
    p.inputs["Specular IOR Level"].default_value = 0.0
    if emission is not None:
        p.inputs["Emission Color"].default_value = (*emission, 1.0)
        p.inputs["Emission Strength"].default_value = strength
        if backfacing:        # the shared scenes' one-sided emitter: s * (1 - Backfacing)
            geo = nt.nodes.new("ShaderNodeNewGeometry")
            sub = nt.nodes.new("ShaderNodeMath")
            sub.operation = "SUBTRACT"
            sub.inputs[0].default_value = 1.0
            mul = nt.nodes.new("ShaderNodeMath")
            mul.operation = "MULTIPLY"
            mul.inputs[1].default_value = strength
            nt.links.new(geo.outputs["Backfacing"], sub.inputs[1])
            nt.links.new(sub.outputs[0], mul.inputs[0])
            nt.links.new(mul.outputs[0], p.inputs["Emission Strength"])
    return mat


def emission_material(name, color=(1, 1, 1), strength=1.0):
    mat = bpy.data.materials.new(name)
    use_nodes(mat)
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    out = nt.nodes.get("Material Output") or nt.nodes.new("ShaderNodeOutputMaterial")
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Color"].default_value = (*color, 1.0)
    em.inputs["Strength"].default_value = strength
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    return mat


def add_lamp(kind, location=(0, 0, 2), rotation=(0, 0, 0), name=None, **props):
    ld = bpy.data.lights.new(name or kind.title(), kind)
    for k, v in props.items():
        setattr(ld, k, v)
    ob = bpy.data.objects.new(name or kind.title(), ld)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = location
    ob.rotation_euler = rotation
    return ob


def sun(energy=1.0):
    return add_lamp("SUN", energy=energy)


def set_world(color=None, strength=1.0):
    sc = bpy.context.scene
    w = bpy.data.worlds.new("World")
    use_nodes(w)
    bg = w.node_tree.nodes.get("Background")
    if color is not None:
        bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = strength
    sc.world = w
    return w


def gradient_world(ground, sky, linear=False):
    """Texture Coordinate (Generated = direction) -> Z -> mix(ground, sky) -> Background.

    ``linear=False``: a step at the horizon (the shared roomfront scene's world);
    ``linear=True``: the factor is Z itself (clamped), a smooth sky gradient.
    """
    w = set_world()
    nt = w.node_tree
    bg = nt.nodes.get("Background")
    tc = nt.nodes.new("ShaderNodeTexCoord")
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    nt.links.new(tc.outputs["Generated"], sep.inputs[0])
    if linear:
        nt.links.new(sep.outputs["Z"], mix.inputs["Factor"])
    else:
        gt = nt.nodes.new("ShaderNodeMath")
        gt.operation = "GREATER_THAN"
        gt.inputs[1].default_value = 0.0
        nt.links.new(sep.outputs["Z"], gt.inputs[0])
        nt.links.new(gt.outputs[0], mix.inputs["Factor"])
    mix.inputs["A"].default_value = (*ground, 1.0)
    mix.inputs["B"].default_value = (*sky, 1.0)
    for s in mix.outputs:
        if s.identifier == "Result_Color":
            nt.links.new(s, bg.inputs["Color"])
    return w


def camera(location=(0, 0, 5), rotation=(0, 0, 0), kind="PERSP", **props):
    cd = bpy.data.cameras.new("Camera")
    cd.type = kind
    for k, v in props.items():
        setattr(cd, k, v)
    ob = bpy.data.objects.new("Camera", cd)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = location
    ob.rotation_euler = rotation
    bpy.context.scene.camera = ob
    return ob


def fingerprint() -> str:
    """A hash of the file's datablocks and their data, to show gathering changes nothing.

    The depsgraph is evaluated first: Blender itself updates ``matrix_world`` there."""
    bpy.context.evaluated_depsgraph_get()
    h = hashlib.sha1()
    for attr in ("objects", "meshes", "materials", "images", "scenes", "worlds", "cameras",
                 "lights", "collections", "node_groups", "textures", "curves", "volumes"):
        coll = getattr(bpy.data, attr, None)
        if coll is None:
            continue
        h.update(f"{attr}:{sorted(x.name for x in coll)}".encode())
    for me in bpy.data.meshes:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        cv = np.empty(len(me.loops), np.int32)
        me.loops.foreach_get("vertex_index", cv)
        h.update(co.tobytes())
        h.update(cv.tobytes())
        h.update(str([l.name for l in me.uv_layers]).encode())
        h.update(str(len(me.loop_triangles)).encode())
    for ob in bpy.data.objects:
        h.update(np.array(ob.matrix_world, np.float64).tobytes())
        h.update(f"{ob.hide_render}{ob.hide_viewport}{[m.name for m in ob.modifiers]}".encode())
    for m in bpy.data.materials:
        nt = m.node_tree
        if nt is not None:
            h.update(f"{m.name}{len(nt.nodes)}{len(nt.links)}".encode())
    for w in bpy.data.worlds:
        if w.node_tree is not None:
            h.update(f"{w.name}{len(w.node_tree.nodes)}{len(w.node_tree.links)}".encode())
        h.update(str(w.users).encode())
    for im in bpy.data.images:
        h.update(f"{im.name}{im.is_dirty}{tuple(im.size)}".encode())
    for s in bpy.data.scenes:
        h.update(f"{s.name}{s.camera.name if s.camera else None}{s.world.name if s.world else None}"
                 f"{s.render.engine}{s.frame_current}".encode())
    return h.hexdigest()


def normals_areas(scene):
    return scene.poly_normals_areas()


# ----------------------------------------------------------------------------- Cornell box
@pytest.fixture
def cornell(ext):
    if not CORNELL.exists():
        pytest.skip(f"{CORNELL} is not present")
    bpy.ops.wm.open_mainfile(filepath=str(CORNELL))
    return bpy.context.scene


def test_cornell_box_gathers_16_quads_with_a_front_only_emitter(G, cornell):
    before = fingerprint()
    s, warnings = G.gather_scene(bpy.context)
    assert fingerprint() == before
    assert warnings == []
    assert s.n_polygons == 16 and np.all(s.poly_nverts == 4)
    names = [s.object_names[o] for o in s.poly_object]
    light = np.array([n == "Light" for n in names])
    assert light.sum() == 1
    mat_light = bpy.data.materials["Light"]
    radiance = np.array(mat_light["gi_radiance"], float)
    np.testing.assert_allclose(radiance, (17, 12, 4), rtol=1e-6)
    np.testing.assert_allclose(s.poly_emission[light][0], np.pi * radiance, rtol=1e-5)
    assert not s.poly_emits_back[light][0]
    assert np.all(s.poly_emission[~light] == 0)
    # the walls emit nothing (Principled, emission strength 0), so nothing emits from the back
    assert not s.poly_emits_back.any()
    nrm, area = normals_areas(s)
    np.testing.assert_allclose(nrm[light][0], (0, 0, -1), atol=1e-6)      # faces down
    # reflectances: the materials' own record of the data (custom property gi_reflectance)
    for i, n in enumerate(names):
        mat = bpy.data.objects[n].material_slots[0].material
        np.testing.assert_allclose(s.poly_reflectance[i], np.array(mat["gi_reflectance"]),
                                   rtol=1e-6, err_msg=n)
    # geometry: the areas of Blender's own polygons, in world space
    dg = bpy.context.evaluated_depsgraph_get()
    for i, n in enumerate(names):
        ob = bpy.data.objects[n].evaluated_get(dg)
        assert np.all(np.array(ob.matrix_world) == np.eye(4))
    total = sum(p.area for ob in bpy.data.objects if ob.type == "MESH" for p in ob.data.polygons)
    np.testing.assert_allclose(area.sum(), total, rtol=1e-5)
    # the camera: 35 mm lens, 25 mm sensor -> film half extent 25/35/2 at distance 1
    cam = s.camera
    assert (cam.width, cam.height) == (256, 256)
    np.testing.assert_allclose(cam.half_width, 12.5 / 35, rtol=1e-6)
    np.testing.assert_allclose(s.sky.radiance, 0)


def test_gathered_scene_saves_and_loads_identically(G, core_scene, cornell, tmp_path):
    s, _ = G.gather_scene(bpy.context)
    path = tmp_path / "cornell.npz"
    s.save(path)
    t = core_scene.Scene.load(path)
    for n in ("poly_vertices", "poly_nverts", "poly_reflectance", "poly_emission",
              "poly_emits_back", "poly_two_sided", "poly_camera_visible", "poly_casts_shadow",
              "poly_object", "poly_material"):
        a, b = getattr(s, n), getattr(t, n)
        assert a.dtype == b.dtype and np.array_equal(a, b), n
    assert t.object_names == s.object_names and t.material_names == s.material_names
    assert t.content_hash() == s.content_hash()
    np.testing.assert_array_equal(t.camera.matrix_world, s.camera.matrix_world)
    assert (t.camera.kind, t.camera.width, t.camera.half_width) == \
        (s.camera.kind, s.camera.width, s.camera.half_width)


# ----------------------------------------------------------------------------- geometry
def _tri_equiv(s):
    return int((s.poly_nverts == 3).sum() + 2 * (s.poly_nverts == 4).sum())


def _blender_area(ob):
    """Area of an object's evaluated mesh in world space, from Blender's loop triangles."""
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    me = ev.to_mesh()
    M = np.array(ev.matrix_world)
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(float) @ M[:3, :3].T + M[:3, 3]
    me.calc_loop_triangles()
    tv = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tv)
    t = co[tv.reshape(-1, 3)]
    ntri = len(me.loop_triangles)
    ev.to_mesh_clear()
    a = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    return a.sum(), ntri


def test_array_and_subdivision_modifiers(G, fresh):
    sun()
    flat = plane("Flat", 1.0)
    sub = flat.modifiers.new("Sub", "SUBSURF")
    sub.levels = 2
    arr = flat.modifiers.new("Arr", "ARRAY")
    arr.count = 3
    arr.relative_offset_displace = (1.5, 0, 0)
    box = cube("Box", 1.0, (0, 5, 0))
    bs = box.modifiers.new("Sub", "SUBSURF")
    bs.levels = 1
    before = fingerprint()
    s, _ = G.gather_scene(bpy.context)
    assert fingerprint() == before
    names = np.array([s.object_names[o] for o in s.poly_object])
    _, area = normals_areas(s)
    f = names == "Flat"
    # a flat plane subdivided stays planar: 3 copies x 16 quads, kept as quads
    assert f.sum() == 48 and np.all(s.poly_nverts[f] == 4)
    a_flat, _ = _blender_area(flat)
    np.testing.assert_allclose(area[f].sum(), a_flat, rtol=1e-6)
    # the cube's Catmull-Clark quads bulge: 24 non-planar quads -> 48 triangles
    b = names == "Box"
    a_box, nt_box = _blender_area(box)
    assert nt_box == 48
    assert b.sum() == 48 and np.all(s.poly_nverts[b] == 3)
    np.testing.assert_allclose(area[b].sum(), a_box, rtol=1e-6)
    # positions: the array's third copy is offset by 2 x 1.5 x (its width)
    xs = s.poly_vertices[f][..., 0]
    lo_x, hi_x = xs.min(), xs.max()
    dg = bpy.context.evaluated_depsgraph_get()
    ev = flat.evaluated_get(dg).data
    co = np.empty(len(ev.vertices) * 3, np.float32)
    ev.vertices.foreach_get("co", co)
    np.testing.assert_allclose([lo_x, hi_x], [co[0::3].min(), co[0::3].max()], atol=1e-6)


def test_collection_instances_use_their_world_matrices(G, fresh):
    sun()
    col = bpy.data.collections.new("Props")
    # a triangle and a quad, both in the collection (not linked to the scene)
    mesh_object("Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)], collection=col)
    mesh_object("Quad", [(2, 0, 0), (3, 0, 0), (3, 1, 0), (2, 1, 0)], [(0, 1, 2, 3)],
                collection=col)
    empties = []
    for i, (loc, scale) in enumerate((((0, 0, 0), 1.0), ((10, 0, 0), 2.0), ((0, 10, 3), 0.5))):
        e = bpy.data.objects.new(f"Inst{i}", None)
        e.instance_type = "COLLECTION"
        e.instance_collection = col
        e.location = loc
        e.scale = (scale,) * 3
        bpy.context.scene.collection.objects.link(e)
        empties.append(e)
    hidden = bpy.data.objects.new("InstHidden", None)
    hidden.instance_type = "COLLECTION"
    hidden.instance_collection = col
    hidden.hide_render = True
    bpy.context.scene.collection.objects.link(hidden)
    s, _ = G.gather_scene(bpy.context)
    assert s.n_polygons == 6
    assert int((s.poly_nverts == 3).sum()) == 3 and int((s.poly_nverts == 4).sum()) == 3
    _, area = normals_areas(s)
    # each instance: a 0.5 m^2 triangle plus a 1 m^2 quad, times scale^2
    assert sorted(np.round(area, 9)) == sorted(np.round(
        [0.5 * k * k for k in (1, 2, 0.5)] + [1.0 * k * k for k in (1, 2, 0.5)], 9))
    assert len(set(s.object_names)) == len(s.object_names) == 6
    assert all("/" in n for n in s.object_names)         # "Inst1/Tri" etc.
    # world positions: the quad of Inst1 spans x in [10 + 2*2, 10 + 2*3]
    q1 = [i for i, o in enumerate(s.poly_object) if s.object_names[o].startswith("Inst1/Quad")]
    np.testing.assert_allclose(s.poly_vertices[q1[0]][:, 0].min(), 14.0, atol=1e-6)
    np.testing.assert_allclose(s.poly_vertices[q1[0]][:, 0].max(), 16.0, atol=1e-6)
    q2 = [i for i, o in enumerate(s.poly_object) if s.object_names[o].startswith("Inst2/Quad")]
    np.testing.assert_allclose(s.poly_vertices[q2[0]][:, 2], 3.0, atol=1e-6)
    assert s.gather_source.object_is_instance == [True] * 6


def test_negative_scale_keeps_normals_outward(G, fresh):
    sun()
    a = cube("Mirrored", 1.0, (0, 0, 0))
    a.scale = (-1.0, 1.0, 1.0)
    b = cube("Flat", 1.0, (3, 0, 0))
    b.scale = (1.0, -2.0, 0.5)
    s, _ = G.gather_scene(bpy.context)
    nrm, area = normals_areas(s)
    cen = s.poly_vertices.mean(axis=1)
    for name, c in (("Mirrored", (0, 0, 0)), ("Flat", (3, 0, 0))):
        sel = np.array([s.object_names[o] == name for o in s.poly_object])
        out = np.einsum("ij,ij->i", nrm[sel], cen[sel] - np.array(c, float))
        assert np.all(out > 0), name            # every face still faces outwards
        assert not s.poly_two_sided[sel].any()  # closed: one-sided
    # Blender's own evaluated normals, transformed by the inverse transpose, agree
    M = np.array(a.matrix_world)
    me = a.data
    pn = np.empty(len(me.polygons) * 3, np.float32)
    me.polygons.foreach_get("normal", pn)
    world_n = pn.reshape(-1, 3) @ np.linalg.inv(M[:3, :3])
    world_n /= np.linalg.norm(world_n, axis=1)[:, None]
    sel = np.array([s.object_names[o] == "Mirrored" for o in s.poly_object])
    face = s.gather_source.poly_face[sel]
    np.testing.assert_allclose(nrm[sel], world_n[face], atol=1e-6)
    np.testing.assert_allclose(area[sel].sum(), 6.0, rtol=1e-6)


def test_ngons_nonplanar_concave_and_zero_area_faces(G, fresh):
    sun()
    pent = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 6)[:-1]]
    verts = pent + [(3, 0, 0), (4, 0, 0), (4, 1, 0.3), (3, 1, 0),     # non-planar quad (5..8)
                    (6, 0, 0), (8, 0, 0), (6.5, 0.5, 0), (6, 2, 0),   # concave planar quad
                    (10, 0, 0), (11, 0, 0), (11, 1, 0), (10, 1, 0),   # planar convex quad
                    (13, 0, 0), (14, 0, 0), (15, 0, 0),               # collinear triangle
                    (16, 0, 0), (17, 0, 0), (17, 1, 0)]               # quad with a repeated corner
    faces = [tuple(range(5)), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19),
             (20, 21, 21, 22)]
    # (20, 21, 21, 22) is not allowed by from_pydata; use a vertex at the same place instead
    verts.append((17, 0, 0))
    faces[-1] = (20, 21, 23, 22)
    ob = mesh_object("Shapes", verts, faces)
    before = fingerprint()
    s, warnings = G.gather_scene(bpy.context)
    assert fingerprint() == before
    face = s.gather_source.poly_face
    nv = s.poly_nverts
    counts = {f: (int(((face == f) & (nv == 3)).sum()), int(((face == f) & (nv == 4)).sum()))
              for f in range(6)}
    assert counts[0] == (3, 0)          # pentagon -> 3 triangles
    assert counts[1] == (2, 0)          # non-planar quad -> 2 triangles
    assert counts[2] == (2, 0)          # concave quad -> 2 triangles
    assert counts[3] == (0, 1)          # planar convex quad kept
    assert counts[4] == (0, 0)          # zero-area triangle dropped
    assert counts[5] == (1, 0)          # repeated corner: the degenerate half dropped
    _, area = normals_areas(s)
    me = ob.data
    for f in (0, 2, 3, 5):
        np.testing.assert_allclose(area[face == f].sum(), me.polygons[f].area, rtol=1e-5)
    a_np, _ = _blender_area(ob)
    np.testing.assert_allclose(area.sum(), a_np, rtol=1e-6)
    assert any("2 zero-area face(s) dropped" in w for w in warnings)


def test_closed_meshes_are_one_sided_unless_seen_from_inside(G, fresh):
    sun()
    cube("Closed", 1.0, (0, 0, 0))
    plane("Open", 1.0, z=-3)
    cube("Room", 10.0, (20, 0, 0))                 # outward normals, the camera inside
    camera(location=(20, 0, 0))
    cube("LampRoom", 4.0, (0, 20, 0))              # outward normals, a lamp inside
    add_lamp("POINT", (0, 20, 0))
    cube("Inward", 1.0, (0, -5, 0), inward=True)   # inward normals, seen from outside
    cube("InwardRoom", 6.0, (-20, 0, 0), inward=True)    # inward, lamp inside, camera out
    add_lamp("POINT", (-20, 0, 0), name="P2")
    mirrored = cube("MirroredRoom", 6.0, (0, 0, 0))      # a negative scale keeps it outward:
    mirrored.location = (0, 0, 40)                       # the lamp inside makes it two-sided
    mirrored.scale = (-1.0, 1.0, 1.0)
    add_lamp("POINT", (0, 0, 40), name="P3")
    s, _ = G.gather_scene(bpy.context)
    names = ("Closed", "Open", "Room", "LampRoom", "Inward", "InwardRoom", "MirroredRoom")
    by = {n: s.poly_two_sided[np.array([s.object_names[o] == n for o in s.poly_object])]
          for n in names}
    assert all(len(v) == (1 if n == "Open" else 6) for n, v in by.items())
    assert not by["Closed"].any()
    assert by["Open"].all()
    assert by["Room"].all() and by["LampRoom"].all() and by["Inward"].all()
    assert by["InwardRoom"].all()                # the camera and other lamps see its back
    assert by["MirroredRoom"].all()


def test_inward_room_holding_camera_and_lamps_stays_one_sided(G, fresh):
    cube("Room", 6.0, (0, 0, 0), inward=True)
    cube("Box", 1.0, (1, 1, -2.0))                # outward, everything outside it
    camera(location=(-2, -2, 1))
    add_lamp("POINT", (0, 0, 2.5))
    s, _ = G.gather_scene(bpy.context)
    assert not s.poly_two_sided.any()


def test_hidden_and_unsupported_objects_are_skipped(G, fresh):
    sun()
    plane("Visible")
    h = plane("HiddenRender", z=1)
    h.hide_render = True
    col = bpy.data.collections.new("NoRender")
    bpy.context.scene.collection.children.link(col)
    col.hide_render = True
    mesh_object("InHiddenCollection", [(0, 0, 2), (1, 0, 2), (0, 1, 2)], [(0, 1, 2)],
                collection=col)
    vol = bpy.data.objects.new("Smoke", bpy.data.volumes.new("Smoke"))
    bpy.context.scene.collection.objects.link(vol)
    n_unsupported = 1
    if hasattr(bpy.data, "pointclouds"):
        pc = bpy.data.objects.new("Points", bpy.data.pointclouds.new("Points"))
        bpy.context.scene.collection.objects.link(pc)
        n_unsupported += 1
    s, warnings = G.gather_scene(bpy.context)
    assert s.object_names == ["Visible"]
    msg = [w for w in warnings if "cannot use" in w]
    assert len(msg) == 1 and "1 volume" in msg[0]
    if n_unsupported == 2:
        assert "1 point cloud" in msg[0]


def test_objects_hidden_in_viewport_but_rendered_are_reported(G, fresh):
    sun()
    plane("Shown")
    p = plane("EyeHidden", z=1)
    p.hide_set(True)
    s, warnings = G.gather_scene(bpy.context)
    assert s.object_names == ["Shown"]
    assert any("EyeHidden" in w and "hidden in the viewport" in w for w in warnings)


def test_curves_and_text_gather_through_their_evaluated_mesh(G, fresh):
    sun()
    cu = bpy.data.curves.new("Txt", "FONT")
    cu.body = "Hi"
    ob = bpy.data.objects.new("Txt", cu)
    bpy.context.scene.collection.objects.link(ob)
    s, _ = G.gather_scene(bpy.context)
    assert s.object_names == ["Txt"] and s.n_polygons > 4
    a_ref, _ = _blender_area(ob)
    _, area = normals_areas(s)
    np.testing.assert_allclose(area.sum(), a_ref, rtol=1e-6)


# ----------------------------------------------------------------------------- materials
def test_principled_diffuse_emission_and_backfacing(G, fresh):
    mats = {
        "Base": principled("Base", (0.2, 0.4, 0.6)),
        "Glow": principled("Glow", (0.1, 0.1, 0.1), emission=(1.0, 0.5, 0.25), strength=4.0),
        "Front": principled("Front", (0.5, 0.5, 0.5), emission=(0.2, 0.4, 1.0), strength=3.0,
                            backfacing=True),
        "Emit": emission_material("Emit", (0.5, 1.0, 0.25), 2.0),
    }
    d = bpy.data.materials.new("Diffuse")
    use_nodes(d)
    nt = d.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    db = nt.nodes.new("ShaderNodeBsdfDiffuse")
    db.inputs["Color"].default_value = (0.3, 0.6, 0.9, 1)
    nt.links.new(db.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    mats["Diffuse"] = d
    for i, (k, m) in enumerate(mats.items()):
        plane(k, 1.0, z=i, mat=m)
    plane("NoMaterial", 1.0, z=10)
    s, warnings = G.gather_scene(bpy.context)
    assert warnings == []

    def props(name):
        i = [j for j, o in enumerate(s.poly_object) if s.object_names[o] == name][0]
        return s.poly_reflectance[i], s.poly_emission[i], s.poly_emits_back[i]

    r, e, b = props("Base")
    np.testing.assert_allclose(r, (0.2, 0.4, 0.6), rtol=1e-6)
    assert np.all(e == 0)
    assert not b                                # emits nothing, so not from the back either
    r, e, b = props("Glow")
    np.testing.assert_allclose(r, 0.1, rtol=1e-6)
    np.testing.assert_allclose(e, np.pi * 4.0 * np.array([1.0, 0.5, 0.25]), rtol=1e-6)
    assert b                                    # plain emission: both faces
    r, e, b = props("Front")
    np.testing.assert_allclose(e, np.pi * 3.0 * np.array([0.2, 0.4, 1.0]), rtol=1e-6)
    assert not b                                # s * (1 - Backfacing): front only
    r, e, b = props("Emit")
    np.testing.assert_allclose(r, 0.0)
    np.testing.assert_allclose(e, np.pi * 2.0 * np.array([0.5, 1.0, 0.25]), rtol=1e-6)
    assert b
    r, e, b = props("Diffuse")
    np.testing.assert_allclose(r, (0.3, 0.6, 0.9), rtol=1e-6)
    assert np.all(e == 0) and not b
    r, e, b = props("NoMaterial")
    np.testing.assert_allclose(r, 0.8)
    assert np.all(e == 0) and not b


def test_material_without_nodes_uses_the_viewport_colour(G, fresh):
    m = bpy.data.materials.new("Plain")
    m.diffuse_color = (0.25, 0.5, 0.75, 1)
    if BLENDER5:
        # 5.x renders the node tree whatever use_nodes says; an empty tree renders black
        m.node_tree.nodes.clear()
    else:
        m.use_nodes = False
    plane("P", mat=m)
    sun()
    s, warnings = G.gather_scene(bpy.context)
    if BLENDER5:
        np.testing.assert_allclose(s.poly_reflectance[0], 0.0)
        assert any("Plain" in w and "black" in w for w in warnings)
    else:
        np.testing.assert_allclose(s.poly_reflectance[0], (0.25, 0.5, 0.75), rtol=1e-6)


def test_unsupported_node_tree_warns_once_naming_the_material(G, fresh):
    m = bpy.data.materials.new("Shiny")
    use_nodes(m)
    m.diffuse_color = (0.1, 0.2, 0.3, 1)
    nt = m.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    g = nt.nodes.new("ShaderNodeBsdfGlossy" if "ShaderNodeBsdfGlossy" in dir(bpy.types)
                     else "ShaderNodeBsdfAnisotropic")
    g.inputs["Color"].default_value = (0.6, 0.5, 0.4, 1)
    nt.links.new(g.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    noise = principled("Noisy", (0.5, 0.5, 0.5))
    tex = noise.node_tree.nodes.new("ShaderNodeTexNoise")
    noise.node_tree.links.new(tex.outputs["Color"],
                              noise.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    noise.diffuse_color = (0.3, 0.4, 0.5, 1.0)
    # emission strength through a Light Path node: the socket's own value is kept
    lp_mat = principled("LightPathGlow", (0.2, 0.2, 0.2), emission=(1, 1, 1), strength=7.0)
    lp = lp_mat.node_tree.nodes.new("ShaderNodeLightPath")
    lp_mat.node_tree.links.new(lp.outputs["Is Camera Ray"],
                               lp_mat.node_tree.nodes["Principled BSDF"].inputs["Emission Strength"])
    for i in range(3):
        plane(f"P{i}", 1.0, z=i, mat=m)
    plane("N", 1.0, z=5, mat=noise)
    plane("L", 1.0, z=6, mat=lp_mat)
    sun()
    s, warnings = G.gather_scene(bpy.context)
    k = {s.object_names[o]: i for i, o in enumerate(s.poly_object)}
    np.testing.assert_allclose(s.poly_reflectance[k["N"]], (0.3, 0.4, 0.5), rtol=1e-6)
    np.testing.assert_allclose(s.poly_emission[k["L"]], np.pi * 7.0, rtol=1e-6)
    lpw = [w for w in warnings if "'LightPathGlow'" in w]
    assert len(lpw) == 1 and "Emission Strength uses its own value" in lpw[0]
    shiny = [w for w in warnings if "'Shiny'" in w]
    assert len(shiny) == 1 and "approximated as diffuse" in shiny[0]
    np.testing.assert_allclose(s.poly_reflectance[0], (0.6, 0.5, 0.4), rtol=1e-6)
    noisy = [w for w in warnings if "'Noisy'" in w]
    assert len(noisy) == 1 and "Noise" in noisy[0]


def test_image_texture_mean_colour_and_uvs(G, fresh):
    w, h = 4, 2
    # byte image, sRGB: Image.pixels holds the encoded values; the gatherer linearises them
    img = bpy.data.images.new("Checker", w, h, alpha=True, float_buffer=False)
    enc = np.zeros((h, w, 4), np.float32)
    enc[..., 3] = 1
    enc[0, :, :3] = [0.2, 0.4, 0.6]          # bottom row (Blender stores rows bottom-up)
    enc[1, :, :3] = [0.9, 0.8, 0.0]          # top row
    img.pixels.foreach_set(enc.ravel())
    stored = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(stored)           # what Blender kept (8-bit quantised)
    stored = stored.reshape(h, w, 4)[..., :3].astype(np.float64)
    lin = np.where(stored <= 0.04045, stored / 12.92, ((stored + 0.055) / 1.055) ** 2.4)
    m = principled("Textured")
    nt = m.node_tree
    tn = nt.nodes.new("ShaderNodeTexImage")
    tn.image = img
    nt.links.new(tn.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
    # float image: pixels are linear already
    fimg = bpy.data.images.new("Linear", 2, 2, alpha=True, float_buffer=True)
    fpx = np.array([[0.1, 0.2, 0.3, 1], [0.5, 0.5, 0.5, 1], [0.9, 0.0, 0.1, 1], [0.3, 0.3, 0.9, 1]],
                   np.float32)
    fimg.pixels.foreach_set(fpx.ravel())
    mf = principled("FloatTex")
    tf = mf.node_tree.nodes.new("ShaderNodeTexImage")
    tf.image = fimg
    mf.node_tree.links.new(tf.outputs["Color"], mf.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    plane("T", 2.0, mat=m, uv=True)
    plane("F", 2.0, z=1, mat=mf, uv=True)
    plane("U", 2.0, z=2, mat=principled("Untextured"), uv=True)
    sun()
    before = fingerprint()
    s, warnings = G.gather_scene(bpy.context)
    assert fingerprint() == before
    assert warnings == []
    it = s.material_names.index("Textured")
    tex = s.material_texture[it]
    assert tex.shape == (h, w, 3)
    np.testing.assert_allclose(tex[0], lin[1], rtol=1e-6)      # row 0 = the top row
    np.testing.assert_allclose(tex[1], lin[0], rtol=1e-6)
    i = s.object_names.index("T")
    k = int(np.nonzero(s.poly_object == i)[0][0])
    np.testing.assert_allclose(s.poly_reflectance[k], lin.reshape(-1, 3).mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(s.poly_uv[k], [(0, 0), (1, 0), (1, 1), (0, 1)], atol=1e-6)
    jf = s.material_names.index("FloatTex")
    kf = int(np.nonzero(s.poly_object == s.object_names.index("F"))[0][0])
    np.testing.assert_allclose(s.poly_reflectance[kf], fpx[:, :3].mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(s.material_texture[jf][1, 0], fpx[0, :3], rtol=1e-6)   # bottom-left
    assert s.material_texture[s.material_names.index("Untextured")] is None


# ----------------------------------------------------------------------------- lamps
def test_lamps_become_core_lamps_and_area_polygons(G, fresh):
    plane("Floor", 4.0)
    add_lamp("POINT", (1, 2, 3), name="P", energy=100.0, color=(1.0, 0.5, 0.25),
             shadow_soft_size=0.1)
    add_lamp("SPOT", (0, 0, 4), (0.3, 0, 0), name="S", energy=50.0, spot_size=math.radians(60),
             spot_blend=0.4)
    add_lamp("SUN", (0, 0, 9), (math.radians(30), 0, 0), name="Sun", energy=3.0,
             angle=math.radians(5))
    sq = add_lamp("AREA", (0, 0, 2), (math.pi, 0, 0), name="Sq", energy=20.0, shape="SQUARE",
                  size=0.5)
    sq.scale = (2.0, 1.0, 1.0)
    add_lamp("AREA", (3, 0, 2), name="Rect", energy=20.0, shape="RECTANGLE", size=0.8,
             size_y=0.2)
    add_lamp("AREA", (-3, 0, 2), name="Disk", energy=20.0, shape="DISK", size=0.6)
    add_lamp("AREA", (0, 3, 2), name="Ell", energy=20.0, shape="ELLIPSE", size=0.8, size_y=0.4,
             exposure=1.0)
    add_lamp("AREA", (0, -3, 2), name="Raw", energy=20.0, shape="SQUARE", size=0.5,
             normalize=False)
    s, warnings = G.gather_scene(bpy.context)
    L = s.lamps
    assert L.name == ["P", "S", "Sun"] or sorted(L.name) == ["P", "S", "Sun"]
    k = {n: i for i, n in enumerate(L.name)}
    cs = ext_module("core.scene")
    p = k["P"]
    assert L.kind[p] == cs.LAMP_POINT
    np.testing.assert_allclose(L.position[p], (1, 2, 3), atol=1e-6)
    np.testing.assert_allclose(L.intensity[p], 100 / (4 * np.pi) * np.array([1, 0.5, 0.25]),
                               rtol=1e-6)
    np.testing.assert_allclose(L.radius[p], 0.1, rtol=1e-6)
    sp = k["S"]
    assert L.kind[sp] == cs.LAMP_SPOT
    np.testing.assert_allclose(L.intensity[sp], 50 / (4 * np.pi), rtol=1e-6)
    np.testing.assert_allclose(L.direction[sp], (0, math.sin(0.3), -math.cos(0.3)), atol=1e-6)
    np.testing.assert_allclose([L.spot_size[sp], L.spot_blend[sp]], [math.radians(60), 0.4],
                               rtol=1e-6)
    su = k["Sun"]
    assert L.kind[su] == cs.LAMP_SUN
    np.testing.assert_allclose(L.intensity[su], 3.0, rtol=1e-6)
    np.testing.assert_allclose(L.angle[su], math.radians(5), rtol=1e-6)
    np.testing.assert_allclose(L.direction[su], (0, 0.5, -math.sqrt(3) / 2), atol=1e-6)

    nrm, area = normals_areas(s)
    expect = {"Sq": (1.0 * 0.5, (0, 0, 1), 20.0), "Rect": (0.8 * 0.2, (0, 0, -1), 20.0),
              "Disk": (math.pi * 0.09, (0, 0, -1), 20.0),
              "Ell": (math.pi * 0.4 * 0.2, (0, 0, -1), 40.0), "Raw": (0.25, (0, 0, -1), 20.0)}
    for name, (a, n, power) in expect.items():
        sel = np.array([s.object_names[o] == name for o in s.poly_object])
        assert sel.any(), name
        np.testing.assert_allclose(area[sel].sum(), a, rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(nrm[sel], np.broadcast_to(n, nrm[sel].shape), atol=1e-6)
        exitance = s.poly_emission[sel][0]
        if name == "Raw":          # Normalize off: L = P / pi, exitance P
            np.testing.assert_allclose(exitance, power, rtol=1e-6)
        else:                      # L = P / (pi A): total emitted power = exitance x area = P
            np.testing.assert_allclose(exitance * a, power, rtol=1e-6, err_msg=name)
        assert not s.poly_emits_back[sel].any() and not s.poly_two_sided[sel].any()
        assert not s.poly_camera_visible[sel].any() and not s.poly_casts_shadow[sel].any()
        np.testing.assert_allclose(s.poly_reflectance[sel], 0)


# ----------------------------------------------------------------------------- camera
def _project(cam, p):
    """World points (N, 3) -> normalised view coordinates (x, y in [0, 1]) and depth."""
    Minv = np.linalg.inv(cam.matrix_world)
    q = p @ Minv[:3, :3].T + Minv[:3, 3]
    depth = -q[:, 2]
    if cam.kind == "PERSP":
        x, y = q[:, 0] / depth, q[:, 1] / depth
    else:
        x, y = q[:, 0], q[:, 1]
    u = (x - (cam.shift_x - cam.half_width)) / (2 * cam.half_width)
    v = (y - (cam.shift_y - cam.half_height)) / (2 * cam.half_height)
    return np.stack([u, v, depth], axis=1)


@pytest.mark.parametrize("kind,fit,res,pct,aspect,shift", [
    ("PERSP", "AUTO", (64, 32), 100, (1, 1), (0, 0)),
    ("PERSP", "AUTO", (30, 60), 50, (1, 1), (0.1, -0.2)),
    ("PERSP", "HORIZONTAL", (40, 64), 100, (1, 2), (0.05, 0.1)),
    ("PERSP", "VERTICAL", (64, 40), 75, (3, 2), (-0.1, 0.0)),
    ("ORTHO", "AUTO", (50, 20), 100, (1, 1), (0.2, 0.1)),
    ("ORTHO", "VERTICAL", (20, 50), 100, (2, 1), (0.0, 0.3)),
])
def test_camera_projects_like_blender(G, fresh, kind, fit, res, pct, aspect, shift):
    from bpy_extras.object_utils import world_to_camera_view
    sc = fresh
    sc.render.resolution_x, sc.render.resolution_y = res
    sc.render.resolution_percentage = pct
    sc.render.pixel_aspect_x, sc.render.pixel_aspect_y = aspect
    cam = camera((1.0, -4.0, 2.5), (math.radians(70), 0.2, math.radians(10)), kind,
                 lens=42.0, sensor_width=30.0, sensor_height=20.0, sensor_fit=fit,
                 shift_x=shift[0], shift_y=shift[1], ortho_scale=5.0, clip_start=0.05,
                 clip_end=250.0)
    cam.scale = (2.0, 2.0, 2.0)                 # scale must not change the projection
    ob = cube("Target", 2.0, (0.5, 1.0, 1.0))
    sun()
    s, _ = G.gather_scene(bpy.context)
    c = s.camera
    assert c.kind == kind
    assert (c.width, c.height) == (res[0] * pct // 100, res[1] * pct // 100)
    np.testing.assert_allclose([c.clip_start, c.clip_end], [0.05, 250.0], rtol=1e-6)
    R = c.matrix_world[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    pts = s.poly_vertices[s.poly_object == s.object_names.index("Target")].reshape(-1, 3)
    mine = _project(c, pts)
    import mathutils
    ref = np.array([tuple(world_to_camera_view(sc, cam, mathutils.Vector(p))) for p in pts])
    np.testing.assert_allclose(mine[:, :2], ref[:, :2], atol=1e-5)
    np.testing.assert_allclose(mine[:, 2], ref[:, 2], rtol=1e-5)     # depth along the view axis
    assert G.gather_camera(sc).half_width == c.half_width


def test_gather_camera_errors(G, fresh, core_scene):
    with pytest.raises(core_scene.SceneError, match="no active camera"):
        G.gather_camera(fresh)
    camera(kind="PANO")
    with pytest.raises(core_scene.SceneError, match="panoramic|pano"):
        G.gather_camera(fresh)


# ----------------------------------------------------------------------------- world
def test_constant_world_is_exact(G, fresh):
    plane()
    set_world((0.2, 0.3, 0.4), strength=2.5)
    s, _ = G.gather_scene(bpy.context)
    assert s.sky.is_constant
    np.testing.assert_allclose(s.sky.radiance, 2.5 * np.array([0.2, 0.3, 0.4]), rtol=1e-6)


def test_world_without_nodes_and_black_world(G, fresh, core_scene):
    plane()
    if not BLENDER5:
        w = bpy.data.worlds.new("Old")
        w.use_nodes = False
        w.color = (0.1, 0.2, 0.3)
        fresh.world = w
        s, _ = G.gather_scene(bpy.context)
        np.testing.assert_allclose(s.sky.radiance, (0.1, 0.2, 0.3), rtol=1e-6)
    set_world((0, 0, 0))
    with pytest.raises(core_scene.SceneError, match="no light"):
        G.gather_scene(bpy.context)


def test_gradient_world_renders_to_a_map_and_cleans_up(G, fresh):
    plane()
    ground, sky = (0.1, 0.09, 0.07), (0.9, 1.0, 1.1)
    gradient_world(ground, sky)
    before = fingerprint()
    n_before = {a: len(getattr(bpy.data, a)) for a in ("scenes", "worlds", "objects", "cameras",
                                                       "images")}
    s, _ = G.gather_scene(bpy.context, world_resolution=32)
    assert fingerprint() == before
    assert {a: len(getattr(bpy.data, a)) for a in n_before} == n_before
    m = s.sky.radiance
    assert m.shape == (16, 32, 3)
    # row 0 is the zenith: the upper half is the sky colour, the lower half the ground colour
    np.testing.assert_allclose(m[:8].reshape(-1, 3).mean(axis=0), sky, rtol=1e-4)
    np.testing.assert_allclose(m[8:].reshape(-1, 3).mean(axis=0), ground, rtol=1e-4)


def test_world_render_keeps_the_users_render_result(G, fresh, tmp_path):
    plane()
    sc = fresh
    sc.render.engine = "CYCLES"
    sc.cycles.samples = 1
    sc.cycles.device = "CPU"
    sc.render.resolution_x = sc.render.resolution_y = 8
    camera()
    set_world((1.0, 0.0, 0.0))                    # the user's render: a red world behind
    bpy.ops.render.render()                       # the user's own render
    rr = bpy.data.images["Render Result"]
    slots = [sl.name for sl in rr.render_slots]
    active = rr.render_slots.active_index
    gradient_world((0.1, 0.1, 0.1), (0.5, 0.6, 0.7))
    before = fingerprint()
    s, _ = G.gather_scene(bpy.context, world_resolution=16)
    assert s.sky.radiance.shape == (8, 16, 3)
    assert fingerprint() == before
    assert [sl.name for sl in rr.render_slots] == slots
    assert rr.render_slots.active_index == active
    # Render Result still holds the user's image (8 x 8, red), not the world map (16 x 8)
    import OpenImageIO as oiio
    path = str(tmp_path / "user.exr")
    sc.render.image_settings.file_format = "OPEN_EXR"
    rr.save_render(path, scene=sc)
    inp = oiio.ImageInput.open(path)
    px = np.asarray(inp.read_image(format=oiio.FLOAT))
    inp.close()
    assert px.shape[:2] == (8, 8)
    assert px[0, 0, 0] > 0.3 and px[0, 0, 1] < 0.01 and px[0, 0, 2] < 0.01


def test_world_maps_are_cached_and_never_rendered_off_the_main_thread(G, fresh, monkeypatch):
    import threading
    W = ext_module("operators.gather_world")
    W._MAP_CACHE.clear()
    calls = []
    real = W.render_world_map
    monkeypatch.setattr(W, "render_world_map",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    plane()
    w = gradient_world((0.1, 0.1, 0.1), (0.4, 0.5, 0.6))
    G.gather_scene(bpy.context, world_resolution=16)
    G.gather_scene(bpy.context, world_resolution=16)
    assert len(calls) == 1                       # the second gather reused the map
    mix = next(n for n in w.node_tree.nodes if n.type == "MIX")
    next(sk for sk in mix.inputs if sk.identifier == "B_Color").default_value = (1, 0, 0, 1)
    s, _ = G.gather_scene(bpy.context, world_resolution=16)
    assert len(calls) == 2                       # an edited world is rendered again
    np.testing.assert_allclose(s.sky.radiance[0].mean(axis=0), (1, 0, 0), atol=1e-4)
    # from another thread (a render engine's): no render, the viewport colour and a warning
    w.color = (0.05, 0.06, 0.07)
    next(sk for sk in mix.inputs if sk.identifier == "B_Color").default_value = (0, 1, 0, 1)
    got = {}
    warnings = []
    t = threading.Thread(target=lambda: got.setdefault(
        "sky", W.gather_world(bpy.context.scene, 16, warnings)))
    t.start()
    t.join()
    assert len(calls) == 2
    np.testing.assert_allclose(got["sky"].radiance, (0.05, 0.06, 0.07), rtol=1e-6)
    assert any("render thread" in x for x in warnings)


def test_world_map_orientation_follows_the_sky_convention(G, fresh):
    """World colour = 0.5 + 0.5 * direction: each map pixel must hold its own direction."""
    plane()
    w = set_world()
    nt = w.node_tree
    tc = nt.nodes.new("ShaderNodeTexCoord")
    vm = nt.nodes.new("ShaderNodeVectorMath")
    vm.operation = "MULTIPLY_ADD"
    vm.inputs[1].default_value = (0.5, 0.5, 0.5)
    vm.inputs[2].default_value = (0.5, 0.5, 0.5)
    nt.links.new(tc.outputs["Generated"], vm.inputs[0])
    nt.links.new(vm.outputs[0], nt.nodes["Background"].inputs["Color"])
    s, _ = G.gather_scene(bpy.context, world_resolution=32)
    m = s.sky.radiance
    H, W = m.shape[:2]
    i, j = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    v = 1 - (i + 0.5) / H
    u = (j + 0.5) / W
    lat, phi = (v - 0.5) * np.pi, (0.5 - u) * 2 * np.pi
    d = np.stack([np.cos(lat) * np.cos(phi), np.cos(lat) * np.sin(phi), np.sin(lat)], -1)
    # the pixel holds the mean direction over its cell; centres differ by < 1/2 cell
    assert np.abs((m * 2 - 1) - d).max() < 0.1


# ----------------------------------------------------------------------------- bad input
def test_bad_input_messages_leave_the_file_unchanged(G, fresh, core_scene):
    SceneError = core_scene.SceneError
    before = fingerprint()
    with pytest.raises(SceneError, match="empty"):
        G.gather_scene(bpy.context)
    assert fingerprint() == before

    plane("Lonely")
    camera()
    before = fingerprint()
    with pytest.raises(SceneError, match="no light"):
        G.gather_scene(bpy.context)
    assert fingerprint() == before

    sun()
    bad = plane("Broken", z=2)
    bad.data.vertices[1].co = (float("nan"), 0.0, 2.0)
    before = fingerprint()
    with pytest.raises(SceneError, match="Broken"):
        G.gather_scene(bpy.context)
    bpy.data.objects.remove(bad)

    inf = plane("Infinite", z=3)
    inf.scale = (float("inf"), 1.0, 1.0)
    before = fingerprint()
    with pytest.raises(SceneError, match="Infinite"):
        G.gather_scene(bpy.context)
    assert fingerprint() == before
    bpy.data.objects.remove(inf)

    zero = mesh_object("Flat", [(0, 0, 5), (1, 0, 5), (2, 0, 5)], [(0, 1, 2)])
    for ob in list(bpy.data.objects):
        if ob.type == "MESH" and ob != zero:
            bpy.data.objects.remove(ob)
    before = fingerprint()
    with pytest.raises(SceneError, match="no mesh faces"):
        G.gather_scene(bpy.context)
    assert fingerprint() == before


def test_report_callback_receives_each_warning(G, fresh):
    got = []
    mesh_object("Degenerate", [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0)], [(0, 1, 2), (0, 1, 3)])
    sun()
    s, warnings = G.gather_scene(bpy.context, report=lambda lv, msg: got.append((lv, msg)))
    assert warnings and got == [({"WARNING"}, w) for w in warnings]
    assert s.warnings == warnings
    assert s.n_polygons == 1


def test_gather_another_scene_and_from_a_depsgraph(G, fresh):
    other = bpy.data.scenes.new("Other")
    me = bpy.data.meshes.new("Tri")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    ob = bpy.data.objects.new("Tri", me)
    other.collection.objects.link(ob)
    ob.modifiers.new("Arr", "ARRAY").count = 4
    l = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    other.collection.objects.link(l)
    s, _ = G.gather_scene(bpy.context, other)
    assert s.n_polygons == 4 and len(s.lamps) == 1
    assert bpy.context.scene.name != "Other"
    plane("Here")
    sun()
    dg = bpy.context.evaluated_depsgraph_get()
    s2, _ = G.gather_scene(dg)
    assert s2.object_names == ["Here"]


# ----------------------------------------------------------------------------- more inputs
def test_geometry_node_instances(G, fresh):
    sun()
    src = mesh_object("Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)],
                      principled("Red", (0.6, 0.1, 0.1)))
    host = mesh_object("Host", [(0, 0, 0)], [])
    ng = bpy.data.node_groups.new("Scatter", "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    ng.nodes.new("NodeGroupInput")
    out = ng.nodes.new("NodeGroupOutput")
    line = ng.nodes.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = 4
    line.inputs["Offset"].default_value = (0.0, 0.0, 2.0)
    iop = ng.nodes.new("GeometryNodeInstanceOnPoints")
    info = ng.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = src
    ng.links.new(line.outputs["Mesh"], iop.inputs["Points"])
    ng.links.new(info.outputs["Geometry"], iop.inputs["Instance"])
    ng.links.new(iop.outputs["Instances"], out.inputs[0])
    host.modifiers.new("GN", "NODES").node_group = ng
    s, _ = G.gather_scene(bpy.context)
    assert s.n_polygons == 5                     # the source triangle + 4 instances of it
    z = np.sort(s.poly_vertices[:, 0, 2])
    np.testing.assert_allclose(z, [0, 0, 2, 4, 6], atol=1e-6)
    np.testing.assert_allclose(s.poly_reflectance, np.broadcast_to((0.6, 0.1, 0.1), (5, 3)),
                               rtol=1e-6)
    _, area = normals_areas(s)
    np.testing.assert_allclose(area, 0.5, rtol=1e-6)
    assert len(set(s.object_names)) == 5


def test_modifiers_that_differ_in_render_are_reported(G, fresh):
    sun()
    ob = cube("Smooth")
    m = ob.modifiers.new("Sub", "SUBSURF")
    m.levels, m.render_levels = 1, 3
    s, warnings = G.gather_scene(bpy.context)
    assert any("Smooth" in w and "viewport and render" in w for w in warnings)
    assert _tri_equiv(s) == 48                  # the viewport's level 1 (24 quads, split)


def test_mix_shader_and_light_colour_factors(G, fresh):
    m = bpy.data.materials.new("Mixed")
    use_nodes(m)
    nt = m.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    a = nt.nodes.new("ShaderNodeBsdfDiffuse")
    a.inputs["Color"].default_value = (1.0, 0.0, 0.0, 1)
    b = nt.nodes.new("ShaderNodeEmission")
    b.inputs["Color"].default_value = (0.0, 1.0, 0.0, 1)
    b.inputs["Strength"].default_value = 2.0
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.25
    nt.links.new(a.outputs[0], mix.inputs[1])
    nt.links.new(b.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    plane("P", mat=m)
    warm = add_lamp("POINT", (0, 0, 2), name="Warm", energy=10.0, color=(1.0, 0.5, 0.5),
                    exposure=2.0)
    warm.data.use_temperature = True
    warm.data.temperature = 3000.0
    s, warnings = G.gather_scene(bpy.context)
    assert warnings == []
    np.testing.assert_allclose(s.poly_reflectance[0], (0.75, 0, 0), rtol=1e-6)
    np.testing.assert_allclose(s.poly_emission[0], np.pi * 0.25 * 2.0 * np.array([0, 1, 0]),
                               rtol=1e-6)
    tc = np.array(warm.data.temperature_color)
    np.testing.assert_allclose(s.lamps.intensity[0],
                               10.0 * 4.0 / (4 * np.pi) * np.array([1.0, 0.5, 0.5]) * tc,
                               rtol=1e-6)


def test_texture_through_a_mapping_uses_its_mean_and_warns(G, fresh):
    img = bpy.data.images.new("Tex", 2, 2, alpha=False, float_buffer=True)
    px = np.array([[0.2, 0.2, 0.2, 1], [0.4, 0.4, 0.4, 1], [0.6, 0.6, 0.6, 1], [0.8, 0.8, 0.8, 1]],
                  np.float32)
    img.pixels.foreach_set(px.ravel())
    m = principled("Mapped")
    nt = m.node_tree
    tn = nt.nodes.new("ShaderNodeTexImage")
    tn.image = img
    mp = nt.nodes.new("ShaderNodeMapping")
    tc = nt.nodes.new("ShaderNodeTexCoord")
    nt.links.new(tc.outputs["UV"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], tn.inputs["Vector"])
    nt.links.new(tn.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
    plane("P", mat=m, uv=True)
    sun()
    s, warnings = G.gather_scene(bpy.context)
    np.testing.assert_allclose(s.poly_reflectance[0], 0.5, rtol=1e-6)
    assert s.material_texture[0] is None and s.poly_uv is None
    assert any("'Mapped'" in w and "mean colour" in w for w in warnings)


# ----------------------------------------------------------------------------- smooth shading
def uv_sphere(name, segments=128, rings=64, radius=1.0, smooth=True):
    """A UV sphere (bmesh, no operator context needed) centred on its origin."""
    import bmesh
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=radius)
    bm.to_mesh(me)
    bm.free()
    if smooth:
        me.shade_smooth()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _of(s, name):
    return np.array([s.object_names[o] == name for o in s.poly_object])


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_smooth_sphere_gathers_radial_normals_in_world_space(G, fresh):
    """A 128 x 64 UV sphere of radius 1, shade_smooth, scaled 1.5, rotated and moved: every
    corner normal is (p - centre) / radius within 1e-3 (Blender's vertex normals of this sphere
    are radial to 4e-4), while the flat face normals are not (they are off by ~1e-2 and more,
    so the test tells smooth from flat)."""
    sun()
    ob = uv_sphere("Ball")
    ob.scale = (1.5, 1.5, 1.5)
    ob.rotation_euler = (0.3, -0.7, 1.1)
    ob.location = (2.0, -1.0, 0.5)
    cube("Box", 1.0, (-3, 0, 0))                       # a flat object next to it
    s, warnings = G.gather_scene(bpy.context)
    assert warnings == []
    vn = s.poly_vertex_normals
    assert vn is not None and vn.shape == (s.n_polygons, 4, 3) and vn.dtype == np.float64
    s.validate()
    ball = _of(s, "Ball")
    assert ball.sum() == 128 * 64
    p = s.poly_vertices[ball]
    c = np.array([2.0, -1.0, 0.5])
    np.testing.assert_allclose(np.linalg.norm(p - c, axis=2), 1.5, rtol=1e-5)
    expected = (p - c) / 1.5
    err = np.abs(vn[ball] - expected).max()
    assert err < 1e-3, err
    np.testing.assert_allclose(np.linalg.norm(vn, axis=2), 1.0, atol=1e-12)
    nrm, _ = normals_areas(s)
    flat_err = np.abs(nrm[ball][:, None] - expected).max()
    assert flat_err > 1e-2, flat_err
    # the flat cube: its own face normal in all four slots
    box = _of(s, "Box")
    np.testing.assert_allclose(vn[box], np.repeat(nrm[box][:, None], 4, axis=1), atol=1e-12)
    # triangles (the pole fans) repeat slot 2 in slot 3, like their vertices
    tri = ball & (s.poly_nverts == 3)
    assert tri.sum() == 2 * 128
    np.testing.assert_array_equal(vn[tri][:, 3], vn[tri][:, 2])


def test_smooth_normals_of_a_non_uniformly_scaled_sphere_are_the_ellipsoids(G, fresh):
    """Scale (1.3, 1.0, 0.8) and a rotation: the surface is the ellipsoid
    |S^-1 R^T (x - c)| = 1, whose normal at x is R S^-2 R^T (x - c) (normalised), computed here
    from the world positions and the object's rotation and scale alone. Within 1e-3 (the mesh
    normals' 4e-4 grows by at most the scale ratio 1.6)."""
    from mathutils import Euler
    sun()
    ob = uv_sphere("Egg")
    scale = np.array([1.3, 1.0, 0.8])
    ob.scale = tuple(scale)
    ob.rotation_euler = (0.4, 0.2, -0.9)
    ob.location = (0.0, 1.0, 2.0)
    s, _ = G.gather_scene(bpy.context)
    R = np.array(Euler((0.4, 0.2, -0.9)).to_matrix())
    x = s.poly_vertices - np.array([0.0, 1.0, 2.0])
    local = x @ R                                      # R^T x, row-wise
    np.testing.assert_allclose(np.linalg.norm(local / scale, axis=2), 1.0, rtol=1e-5)
    expected = _unit((local / scale ** 2) @ R.T)
    err = np.abs(s.poly_vertex_normals - expected).max()
    assert err < 1e-3, err
    # the same points' plain radial direction (no inverse transpose) is far off
    assert np.abs(_unit(x) - expected).max() > 0.05


def test_mirrored_smooth_objects_keep_their_normals_on_the_front(G, fresh):
    """Negative scales reverse the winding (the vertices are permuted) and the normals must
    follow: each corner normal is on the front side of its polygon and points outwards. A
    smooth cube's corner normals are exactly (+-1, +-1, +-1)/sqrt(3) in object space, so in
    world space they are M^-T of that (normalised); the mirrored sphere's are radial."""
    sun()
    ball = uv_sphere("Mirror")
    ball.scale = (-1.2, 1.2, 1.2)
    box = cube("Box", 2.0, (0, 0, 0))
    box.data.shade_smooth()
    box.scale = (1.0, -2.0, 0.5)
    box.location = (5.0, 0.0, 0.0)
    s, _ = G.gather_scene(bpy.context)
    vn = s.poly_vertex_normals
    nrm, _ = normals_areas(s)
    front = np.einsum("pkj,pj->pk", vn, nrm)
    # the scaled cube's corner normals are (1, 1/2, 2)/2.29 up to signs: cos >= 0.5/2.29
    assert np.all(front > 0.2), front.min()
    sel = _of(s, "Mirror")
    p = s.poly_vertices[sel]
    err = np.abs(vn[sel] - p / 1.2).max()
    assert err < 1e-3, err
    sel = _of(s, "Box")
    p = s.poly_vertices[sel] - np.array([5.0, 0, 0])
    sign = np.sign(p / np.array([1.0, -2.0, 0.5]))      # object-space corner (+-1, +-1, +-1)
    np.testing.assert_allclose(np.abs(sign), 1.0)
    expected = _unit(sign / np.array([1.0, -2.0, 0.5]))  # M^-T of a diagonal M
    np.testing.assert_allclose(vn[sel], expected, atol=1e-6)
    assert np.all(np.einsum("pkj,pkj->pk", vn[sel], p) > 0)   # outwards
    assert not s.poly_two_sided[sel].any()


def test_flat_meshes_gather_no_normals(G, fresh):
    """A flat cube has none; so have a smooth cube whose edges are all sharp and a smooth flat
    plane. The plane's normals live on its vertices (Blender's normals domain is not FACE), so
    there the 'corner normal differs from the face normal' test decides, not the cheap domain
    check. Making the cube smooth again brings the normals back."""
    sun()
    cube("Flat")
    s, _ = G.gather_scene(bpy.context)
    assert s.poly_vertex_normals is None
    pl = plane("Smooth plane", 1.0, z=-2)
    pl.data.shade_smooth()
    assert pl.data.normals_domain != "FACE"
    s, _ = G.gather_scene(bpy.context)
    assert s.poly_vertex_normals is None
    ob = cube("Sharp", 1.0, (3, 0, 0))
    me = ob.data
    me.shade_smooth()
    sharp = (me.attributes.get("sharp_edge")
             or me.attributes.new("sharp_edge", "BOOLEAN", "EDGE"))
    sharp.data.foreach_set("value", np.ones(len(me.edges), bool))
    me.update()
    s, _ = G.gather_scene(bpy.context)
    assert s.poly_vertex_normals is None
    sharp.data.foreach_set("value", np.zeros(len(me.edges), bool))    # smooth again
    me.update()
    s, _ = G.gather_scene(bpy.context)
    assert s.poly_vertex_normals is not None
    nrm, _ = normals_areas(s)
    flat = ~_of(s, "Sharp")
    np.testing.assert_allclose(s.poly_vertex_normals[flat],
                               np.repeat(nrm[flat][:, None], 4, axis=1), atol=1e-12)
    cos = np.einsum("pkj,pj->pk", s.poly_vertex_normals[~flat], nrm[~flat])
    np.testing.assert_allclose(cos, 1 / np.sqrt(3), atol=1e-6)


def test_smooth_normals_follow_the_vertices_through_split_faces(G, fresh):
    """A smooth cone with 7-gon caps and a smooth mesh with a non-planar quad: those faces are
    split along Blender's loop triangles, and every gathered corner still carries the normal of
    the vertex it sits on (a mesh without sharp edges: corner normal = vertex normal)."""
    import bmesh
    sun()
    me = bpy.data.meshes.new("Cone")
    bm = bmesh.new()
    bmesh.ops.create_cone(bm, cap_ends=True, cap_tris=False, segments=7, radius1=1.0,
                          radius2=0.5, depth=1.0)
    bm.to_mesh(me)
    bm.free()
    me.shade_smooth()
    cone = bpy.data.objects.new("Cone", me)
    bpy.context.scene.collection.objects.link(cone)
    cone.location = (0, 0, 3)
    roof = mesh_object("Roof", [(0, 0, 0), (1, 0, 0), (1, 1, 0.4), (0, 1, 0), (2, 0, 0.2),
                                (2, 1, 0)], [(0, 1, 2, 3), (1, 4, 5, 2)])
    roof.data.shade_smooth()
    s, _ = G.gather_scene(bpy.context)
    vn = s.poly_vertex_normals
    for ob, off in ((cone, np.array([0, 0, 3.0])), (roof, np.zeros(3))):
        m = ob.data
        co = np.empty(len(m.vertices) * 3, np.float32)
        m.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3).astype(float) + off
        vnorm = np.array([v.normal for v in m.vertices], float)
        sel = _of(s, ob.name)
        p = s.poly_vertices[sel].reshape(-1, 3)
        d = np.linalg.norm(p[:, None] - co[None], axis=2)
        nearest = d.argmin(axis=1)
        assert np.all(d.min(axis=1) < 1e-6)
        np.testing.assert_allclose(vn[sel].reshape(-1, 3), vnorm[nearest], atol=1e-6,
                                   err_msg=ob.name)
    assert (s.poly_nverts[_of(s, "Cone")] == 3).sum() == 2 * 5      # two 7-gons, 5 triangles each
    assert (s.poly_nverts[_of(s, "Roof")] == 3).sum() == 4          # both quads non-planar


def test_backward_custom_normals_fall_back_to_the_face_normal(G, fresh):
    """Custom normals are used as given, except one pointing behind its face (more than 90
    degrees from it), which becomes the face's own normal."""
    sun()
    ob = plane("Custom", 2.0)
    me = ob.data
    given = _unit(np.array([[0.6, 0.0, 0.8], [0.3, -0.2, -0.9], [0.0, 0.0, 1.0],
                            [0.0, 0.6, 0.8]]))
    me.normals_split_custom_set([tuple(n) for n in given])
    me.update()
    got = np.empty(len(me.loops) * 3, np.float32)
    me.corner_normals.foreach_get("vector", got)
    got = got.reshape(-1, 3)
    assert got[1, 2] < 0                                # Blender keeps the backward normal
    s, _ = G.gather_scene(bpy.context)
    assert s.n_polygons == 1 and s.poly_nverts[0] == 4
    vn = s.poly_vertex_normals[0]
    np.testing.assert_allclose(vn[[0, 2, 3]], got[[0, 2, 3]], atol=1e-6)
    np.testing.assert_allclose(vn[[0, 3]], given[[0, 3]], atol=2e-3)   # custom-normal encoding
    np.testing.assert_allclose(vn[1], (0, 0, 1), atol=1e-12)


def test_vertex_normals_save_load_and_leave_the_solution_key_alone(G, core_scene, fresh,
                                                                   tmp_path):
    sun()
    ob = uv_sphere("Ball", 32, 16)
    ob.location = (0, 0, 1)
    s, _ = G.gather_scene(bpy.context)
    assert s.poly_vertex_normals is not None
    path = tmp_path / "smooth.npz"
    s.save(path)
    t = core_scene.Scene.load(path)
    assert t.poly_vertex_normals.dtype == np.float64
    np.testing.assert_array_equal(t.poly_vertex_normals, s.poly_vertex_normals)
    # shading normals do not change the global solution: same content hash as flat shading
    ob.data.shade_flat()
    f, _ = G.gather_scene(bpy.context)
    assert f.poly_vertex_normals is None
    np.testing.assert_array_equal(f.poly_vertices, s.poly_vertices)
    assert f.content_hash() == s.content_hash() == t.content_hash()
