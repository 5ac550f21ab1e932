"""The Cornell box built in Blender from the same numbers as ``shared/scenes/cornell_box``.

Used by ``make demo`` when ``../shared/scenes/cornell_box/cornell_box.blend`` is absent. Cornell's
published data (mm -> m, Y-up rotated to Z-up: (x, y, z) -> (x, -z, y)), the light lowered
0.5 mm under the ceiling, one-sided emission ``17 x (1 - Backfacing)`` with colour
(1, 12/17, 4/17), Lambertian Principled materials, camera at (0.278, 0.8, 0.273) looking along
-Y with a 35 mm lens on a 25 mm sensor, 256 x 256 pixels, black world.
"""
from __future__ import annotations

import math

#: Blender object name and material of each group of ``tools.scenes.cornell_box()``.
OBJECTS = {"floor": ("Floor", "White"), "ceiling": ("Ceiling", "White"),
           "back": ("BackWall", "White"), "green": ("RightWall_Green", "Green"),
           "red": ("LeftWall_Red", "Red"), "short": ("ShortBlock", "White"),
           "tall": ("TallBlock", "White"), "light": ("Light", "Light")}
LIGHT_REFLECTANCE = (0.78, 0.78, 0.78)


def _principled(bpy, name, color):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    b = mat.node_tree.nodes["Principled BSDF"]
    b.inputs["Base Color"].default_value = (*color, 1.0)
    b.inputs["Roughness"].default_value = 1.0
    b.inputs["Metallic"].default_value = 0.0
    if "Specular IOR Level" in b.inputs:
        b.inputs["Specular IOR Level"].default_value = 0.0
    mat.diffuse_color = (*color, 1.0)
    return mat, b


def build(bpy, scenes):
    """Replace the current file's content with the Cornell box; returns the scene.

    ``scenes`` is the :mod:`tools.scenes` module: the geometry, colours and light are its
    numbers (one source of truth for the box built in code).
    """
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mats = {n: _principled(bpy, n, c)[0] for n, c in (("White", scenes.WHITE), ("Red", scenes.RED),
                                                        ("Green", scenes.GREEN))}
    light, b = _principled(bpy, "Light", LIGHT_REFLECTANCE)
    radiance = scenes.LIGHT_RADIANCE
    peak = max(radiance)
    b.inputs["Emission Color"].default_value = (*(c / peak for c in radiance), 1.0)
    b.inputs["Emission Strength"].default_value = peak
    nt = light.node_tree
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    sub = nt.nodes.new("ShaderNodeMath")
    sub.operation = 'SUBTRACT'
    sub.inputs[0].default_value = 1.0
    mul = nt.nodes.new("ShaderNodeMath")
    mul.operation = 'MULTIPLY'
    mul.inputs[1].default_value = peak
    nt.links.new(geo.outputs["Backfacing"], sub.inputs[1])
    nt.links.new(sub.outputs[0], mul.inputs[0])
    nt.links.new(mul.outputs[0], b.inputs["Emission Strength"])
    mats["Light"] = light
    box = scenes.cornell_box()
    for i, group in enumerate(box.object_names):
        name, mat = OBJECTS[group]
        quads = box.poly_vertices[box.poly_object == i]
        me = bpy.data.meshes.new(name)
        verts = [tuple(v) for q in quads for v in q]
        me.from_pydata(verts, [], [tuple(range(4 * k, 4 * k + 4)) for k in range(len(quads))])
        me.materials.append(mats[mat])
        me.update()
        ob = bpy.data.objects.new(name, me)
        scene.collection.objects.link(ob)
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 35.0
    cam_data.sensor_width = 25.0
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0.278, 0.8, 0.273)
    cam.rotation_euler = (math.pi / 2, 0.0, math.pi)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x = scene.render.resolution_y = 256
    scene.render.resolution_percentage = 100
    world = bpy.data.worlds.new("World")
    world.color = (0.0, 0.0, 0.0)
    scene.world = world
    scene.view_settings.view_transform = 'Standard'
    return scene
