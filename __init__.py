"""Radiosity: hierarchical radiosity with the link-reusing local pass, as a Blender extension.

Blender installs this folder as ``bl_ext.<repository>.radiosity``; every import inside it is
relative. ``core`` is pure numpy + embreex and never imports bpy; ``operators`` and ``ui`` are
the Blender side. Register order: properties, operators, panels, CLI command, render engine;
unregister in reverse.
"""
from . import operators, ui
from .operators import cli, engine

_modules = (ui.properties, operators, ui.panels, cli, engine)


def register():
    for m in _modules:
        m.register()


def unregister():
    from .operators import jobs
    if jobs.current is not None:       # a job outliving its operator: stop it first
        jobs.current.cancel.set()
        jobs.current.join(5.0)
        jobs.current = None
    for m in reversed(_modules):
        m.unregister()
