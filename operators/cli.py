"""``blender -b scene.blend -c radiosity <solve|render|bake-vertex|bake-lightmaps> [options]``.

Registered with ``bpy.utils.register_cli_command``; :func:`main` takes the argument list after
the command name and returns the process exit code (0 ok, 1 error, 2 bad usage, 130
cancelled). Progress goes to stdout, errors to stderr. It calls the same service
(:func:`pipeline.run`) as the buttons, with an explicit scene, not ``bpy.ops``.
"""
from __future__ import annotations

import argparse
import os
import sys

import bpy

from . import pipeline

COMMAND = "radiosity"
SUBCOMMANDS = {"solve": "solve", "render": "solve_and_render", "bake-vertex": "bake_vertex",
               "bake-lightmaps": "bake_lightmaps"}
_handles = []


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):          # no sys.exit inside Blender: report and return 2
        raise _UsageError(f"{self.prog}: error: {message}")


def _at_least(low, what=""):
    """An argparse type: an integer >= ``low``; the error names the bound (argparse puts the
    option's name in front)."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be {what or low} or more, got {text}")
        return v
    return parse


def _positive(text):
    """A float above 0 (tolerances, areas, budgets)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number above 0, got {text}")
    return v


#: Image suffixes ``--output`` may end in: then it names the file, not the folder.
_IMAGE_SUFFIXES = {".exr": "write_exr", ".png": "write_png"}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="blender -b FILE.blend -c radiosity",
                description="Hierarchical radiosity: solve, render, or bake a .blend headless.",
                epilog="Settings not given come from the scene's Radiosity panel. Example: "
                       "blender -b room.blend -c radiosity render --method F --rays 32 "
                       "--output /tmp/out --png")
    p.add_argument("command", choices=list(SUBCOMMANDS),
                   help="solve: global pass only (fills the solution cache); render: solve if "
                        "needed and render the camera; bake-vertex: colour attribute "
                        "'Radiosity' on the meshes; bake-lightmaps: lightmaps of the enabled "
                        "objects")
    p.add_argument("--scene", help="scene name (default: the file's active scene)")
    p.add_argument("--threads", type=_at_least(0, "0 (one per core)"), metavar="N",
                   help="worker threads of both passes, 0 for one per core (default: the "
                        "scene's Render > Performance > Threads)")
    g = p.add_argument_group("local pass")
    g.add_argument("--method", choices=["A", "A_SMOOTH", "B", "C", "D", "E", "F"])
    g.add_argument("--rays", type=_at_least(1), help="rays per point (E, F) or per link (C, D)")
    g.add_argument("--ray-allocation", choices=("contribution", "uncertainty"),
                   help="how E and F share their rays among the links: by contribution (the "
                   "paper) or by contribution times the visibility's uncertainty, which also "
                   "shares them over the points (--rays is then their mean)")
    g.add_argument("--spp", type=_at_least(1), dest="samples_per_pixel",
                   help="samples per pixel")
    g.add_argument("--seed", type=_at_least(0))
    g = p.add_argument_group("global pass")
    g.add_argument("--refine-tolerance", type=_positive)
    g.add_argument("--min-element-area", type=_positive)
    g.add_argument("--refine-for", dest="importance", choices=("camera", "scene"),
                   help="refine for the camera's view or the whole scene (default: the "
                   "scene's setting; Automatic is the camera for renders, the scene for bakes)")
    g.add_argument("--visibility-rays", type=_at_least(1))
    g.add_argument("--iteration-tolerance", type=_positive)
    g.add_argument("--memory-budget-mb", type=_positive)
    g.add_argument("--no-cache", action="store_true", help="do not read or write the solution "
                   "cache file (memory only)")
    g = p.add_argument_group("output")
    g.add_argument("--output", help="output folder (default: the scene's Output Folder), or "
                   "an image file ending in .exr or .png: then only that file is written")
    g.add_argument("--name", help="rendered image file name without extension")
    g.add_argument("--png", action="store_true", help="also write a PNG (view transform)")
    g.add_argument("--no-exr", action="store_true", help="do not write the EXR")
    g = p.add_argument_group("baking")
    which = g.add_mutually_exclusive_group()
    which.add_argument("--objects", nargs="+", metavar="NAME",
                       help="objects to bake (default: vertex: every rendered mesh; lightmaps: "
                            "the objects with Bake Lightmap enabled)")
    which.add_argument("--all", action="store_true",
                       help="bake every mesh the render sees (lightmaps: whether or not Bake "
                            "Lightmap is enabled)")
    g.add_argument("--lightmap-resolution", type=_at_least(1),
                   help="override every lightmap's size")
    g.add_argument("--create-uv", action="store_true", help="create a 'Lightmap' UV map with "
                   "Lightmap Pack on objects that have none")
    g.add_argument("--lightmap-hdr", action="store_true", help="also save lightmaps as .hdr")
    g.add_argument("--lightmap-png", action="store_true", help="also save lightmaps as PNG")
    g.add_argument("--save", action="store_true", help="save the .blend after baking (keeps "
                   "the colour attributes and lightmap images)")
    return p


def _overrides(a) -> dict:
    ov = {}
    for k in ("method", "rays", "ray_allocation", "samples_per_pixel", "seed", "threads",
              "refine_tolerance", "min_element_area", "visibility_rays", "iteration_tolerance",
              "memory_budget_mb", "lightmap_resolution", "importance"):
        v = getattr(a, k)
        if v is not None:
            ov[k] = v
    if a.output:
        ov["output_dir"] = a.output
    if a.name:
        ov["output_name"] = a.name
    if a.png:
        ov["write_png"] = True
    if a.no_exr:
        ov["write_exr"] = False
    suffix = os.path.splitext(a.output or "")[1].lower()
    if suffix in _IMAGE_SUFFIXES and a.command == "render":
        # `--output out/frame.png` names the file: its folder, its name, and only that format
        folder, file = os.path.split(a.output)
        ov["output_dir"] = folder or "."
        ov["output_name"] = os.path.splitext(file)[0]
        ov["write_exr"] = ov["write_png"] = False
        ov[_IMAGE_SUFFIXES[suffix]] = True
    if a.no_cache:
        ov["cache_to_file"] = False
    if a.lightmap_hdr:
        ov["lightmap_hdr"] = True
    if a.lightmap_png:
        ov["lightmap_png"] = True
    return ov


def main(argv) -> int:
    from ..core.scene import SceneError
    from ..core.settings import Cancelled
    from .jobs import printing_sink

    parser = build_parser()
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    try:
        a = parser.parse_args(argv)
    except _UsageError as e:
        parser.print_usage(sys.stderr)
        print(e, file=sys.stderr)
        return 2
    except SystemExit as e:            # --help inside a sub-command
        return int(e.code or 0)
    if a.output and a.command != "render" \
            and os.path.splitext(a.output)[1].lower() in _IMAGE_SUFFIXES:
        print(f"radiosity: error: --output {a.output} names an image file, but {a.command} "
              f"writes several files: give --output a folder", file=sys.stderr)
        return 2
    scene = bpy.data.scenes.get(a.scene) if a.scene else bpy.context.scene
    if scene is None:
        print(f"radiosity: error: no scene named {a.scene!r}", file=sys.stderr)
        return 2
    operation = SUBCOMMANDS[a.command]
    if a.save and operation not in ("bake_vertex", "bake_lightmaps"):
        print(f"radiosity: error: --save is for bake-vertex and bake-lightmaps (a {a.command} "
              f"writes its image to the output folder, not into the .blend)", file=sys.stderr)
        return 2
    if a.all and operation not in ("bake_vertex", "bake_lightmaps"):
        print(f"radiosity: error: --all is for bake-vertex and bake-lightmaps (a {a.command} "
              f"takes the whole scene)", file=sys.stderr)
        return 2
    print(f"radiosity: {a.command} on scene {scene.name!r} of "
          f"{bpy.data.filepath or '(unsaved file)'}", flush=True)
    created = []                                 # (object, UV map) made by --create-uv
    try:
        objects = a.objects
        if a.all:
            objects = pipeline.rendered_mesh_names(bpy.context, scene)
            if not objects:
                raise SceneError(f"--all: the render sees no mesh in scene {scene.name!r}")
        pipeline.check_bake_targets(scene, operation, objects)
        if a.create_uv and operation == "bake_lightmaps":
            from .bake import create_lightmap_uv
            for ob in pipeline.lightmap_objects_to_bake(bpy.context, scene, objects):
                if pipeline.lightmap_uv_name(ob) is None:
                    old_setting = ob.radiosity_lightmap.uv_map
                    uv = create_lightmap_uv(bpy.context, ob)
                    created.append((ob.name, uv, old_setting))
                    print(f"radiosity: created UV map {uv!r} on {ob.name}")
        stats = pipeline.run(bpy.context, scene, operation, objects=objects,
                             overrides=_overrides(a), progress_sink=printing_sink("radiosity"))
    except Cancelled:
        _remove_uv_maps(created)
        print("radiosity: cancelled", file=sys.stderr)
        return 130
    except (SceneError, ValueError) as e:
        _remove_uv_maps(created)
        print(f"radiosity: error: {e}", file=sys.stderr)
        return 1
    except Exception as e:
        _remove_uv_maps(created)
        import traceback
        traceback.print_exc()
        print(f"radiosity: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    for w in pipeline.warnings_to_report(stats):
        print(f"radiosity: warning: {w}")
    print("radiosity: " + pipeline.format_summary(stats))
    for f in stats.get("files", []):
        print(f"radiosity: wrote {f}")
    if a.save:
        if not bpy.data.filepath:
            print("radiosity: error: --save needs a saved .blend", file=sys.stderr)
            return 1
        bpy.ops.wm.save_mainfile()
        print(f"radiosity: saved {bpy.data.filepath}")
    elif operation == "bake_vertex":
        print("radiosity: note: the colour attributes live in this Blender session only and "
              "nothing was written to disk: add --save to keep them in the .blend")
    elif operation == "bake_lightmaps":
        print("radiosity: note: the .blend was not saved, so its objects do not reference the "
              "lightmap files above: add --save to keep them")
    return 0


def _remove_uv_maps(created) -> None:
    """A bake that fails or is cancelled leaves the meshes as they were: the UV maps that
    --create-uv made are removed again, and each object's lightmap UV setting restored."""
    from .bake import remove_created_uv_maps
    for name, uv in remove_created_uv_maps(created):
        print(f"radiosity: removed UV map {uv!r} from {name} again")


def register():
    _handles.append(bpy.utils.register_cli_command(COMMAND, main))


def unregister():
    while _handles:
        bpy.utils.unregister_cli_command(_handles.pop())
