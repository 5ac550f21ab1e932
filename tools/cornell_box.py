"""The Cornell box built in Blender from the same numbers as ``shared/scenes/cornell_box``.

Used by ``make demo`` when ``../shared/scenes/cornell_box/cornell_box.blend`` is absent. Cornell's
published data (mm -> m, Y-up rotated to Z-up: (x, y, z) -> (x, -z, y)), the light lowered
0.5 mm under the ceiling, one-sided emission ``17 x (1 - Backfacing)`` with colour
(1, 12/17, 4/17), Lambertian Principled materials, camera at (0.278, 0.8, 0.273) looking along
-Y with a 35 mm lens on a 25 mm sensor, 256 x 256 pixels, black world.
"""
from __future__ import annotations

import math

WHITE = (0.725, 0.71, 0.68)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.091)
LIGHT_REFLECTANCE = (0.78, 0.78, 0.78)
LIGHT_RADIANCE = (17.0, 12.0, 4.0)

OBJECTS = {
    "Floor": ("White", [[(0.5528, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, -0.5592, 0.0),
                         (0.5496, -0.5592, 0.0)]]),
    "Ceiling": ("White", [[(0.556, 0.0, 0.5488), (0.556, -0.5592, 0.5488),
                           (0.0, -0.5592, 0.5488), (0.0, 0.0, 0.5488)]]),
    "BackWall": ("White", [[(0.5496, -0.5592, 0.0), (0.0, -0.5592, 0.0),
                            (0.0, -0.5592, 0.5488), (0.556, -0.5592, 0.5488)]]),
    "RightWall_Green": ("Green", [[(0.0, -0.5592, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.5488),
                                   (0.0, -0.5592, 0.5488)]]),
    "LeftWall_Red": ("Red", [[(0.5528, 0.0, 0.0), (0.5496, -0.5592, 0.0),
                              (0.556, -0.5592, 0.5488), (0.556, 0.0, 0.5488)]]),
    "ShortBlock": ("White", [
        [(0.29, -0.114, 0.165), (0.29, -0.114, 0.0), (0.13, -0.065, 0.0), (0.13, -0.065, 0.165)],
        [(0.13, -0.065, 0.165), (0.13, -0.065, 0.0), (0.082, -0.225, 0.0),
         (0.082, -0.225, 0.165)],
        [(0.082, -0.225, 0.165), (0.082, -0.225, 0.0), (0.24, -0.272, 0.0),
         (0.24, -0.272, 0.165)],
        [(0.24, -0.272, 0.165), (0.29, -0.114, 0.165), (0.13, -0.065, 0.165),
         (0.082, -0.225, 0.165)],
        [(0.24, -0.272, 0.165), (0.24, -0.272, 0.0), (0.29, -0.114, 0.0), (0.29, -0.114, 0.165)],
    ]),
    "TallBlock": ("White", [
        [(0.314, -0.456, 0.33), (0.314, -0.456, 0.0), (0.472, -0.406, 0.0), (0.472, -0.406, 0.33)],
        [(0.265, -0.296, 0.33), (0.265, -0.296, 0.0), (0.314, -0.456, 0.0), (0.314, -0.456, 0.33)],
        [(0.423, -0.247, 0.33), (0.423, -0.247, 0.0), (0.265, -0.296, 0.0), (0.265, -0.296, 0.33)],
        [(0.314, -0.456, 0.33), (0.472, -0.406, 0.33), (0.423, -0.247, 0.33),
         (0.265, -0.296, 0.33)],
        [(0.472, -0.406, 0.33), (0.472, -0.406, 0.0), (0.423, -0.247, 0.0), (0.423, -0.247, 0.33)],
    ]),
    "Light": ("Light", [[(0.343, -0.227, 0.5483), (0.343, -0.332, 0.5483),
                         (0.213, -0.332, 0.5483), (0.213, -0.227, 0.5483)]]),
}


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


def build(bpy):
    """Replace the current file's content with the Cornell box; returns the scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mats = {n: _principled(bpy, n, c)[0] for n, c in (("White", WHITE), ("Red", RED),
                                                        ("Green", GREEN))}
    light, b = _principled(bpy, "Light", LIGHT_REFLECTANCE)
    peak = max(LIGHT_RADIANCE)
    b.inputs["Emission Color"].default_value = (*(c / peak for c in LIGHT_RADIANCE), 1.0)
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
    for name, (mat, quads) in OBJECTS.items():
        me = bpy.data.meshes.new(name)
        verts = [v for q in quads for v in q]
        me.from_pydata(verts, [], [tuple(range(4 * i, 4 * i + 4)) for i in range(len(quads))])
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
