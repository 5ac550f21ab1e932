"""Blender glue: operators (``solve``, ``bake``), the service they share (``pipeline``), the job
runner (``jobs``), the command line (``cli``) and the render engine (``engine``).

Only this package, ``ui`` and the root ``__init__`` import bpy; ``core`` never does.
``operators/gather.py`` turns the depsgraph into a :class:`core.scene.Scene`.
"""
from . import bake, cli, engine, solve  # noqa: F401

classes = solve.classes + bake.classes


def register():
    import bpy
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    import bpy
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
