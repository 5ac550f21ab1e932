"""How fast the gatherer reads a big scene: ~1M triangles through modifiers.

    .venv/py311/bin/python bench/bench_gather.py [--grid 500] [--count 2] [--repeat 3]

Scene: a subdivided grid (``--grid`` x ``--grid`` quads) with an Array modifier (``--count``),
so the default is 500k planar quads = 1M triangles; plus a displaced copy (its quads are not
planar, so the loop-triangle path runs too) of a quarter of the size. Prints the wall and CPU
time of each ``gather_scene`` call (CPU time is the honest number on a shared machine) and the
polygon counts.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _package():
    """The repository as a package (it is the extension), without registering it."""
    name = "radiosity_bench"
    if name not in sys.modules:
        pkg = types.ModuleType(name)
        pkg.__path__ = [str(REPO)]
        sys.modules[name] = pkg
    return importlib.import_module(f"{name}.operators.gather")


def build(grid: int, count: int):
    import bpy
    import numpy as np
    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=grid + 1, y_subdivisions=grid + 1, size=10.0)
    flat = bpy.context.object
    flat.name = "FlatGrid"
    arr = flat.modifiers.new("Array", "ARRAY")
    arr.count = count
    arr.relative_offset_displace = (1.0, 0.0, 0.0)
    half = max(2, grid // 2)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=half + 1, y_subdivisions=half + 1, size=10.0,
                                    location=(0.0, 12.0, 0.0))
    bumpy = bpy.context.object
    bumpy.name = "BumpyGrid"
    me = bumpy.data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    rng = np.random.default_rng(1)
    co[:, 2] = rng.uniform(0.0, 0.05, len(co))
    me.vertices.foreach_set("co", co.ravel())
    me.update()
    mat = bpy.data.materials.new("Grey")
    mat.diffuse_color = (0.5, 0.5, 0.5, 1.0)
    flat.data.materials.append(mat)
    bumpy.data.materials.append(mat)
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sc.collection.objects.link(sun)
    return sc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=500)
    ap.add_argument("--count", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    import bpy
    import numpy as np
    gather = _package()
    t0 = time.perf_counter()
    build(args.grid, args.count)
    dg = bpy.context.evaluated_depsgraph_get()
    print(f"scene built and evaluated in {time.perf_counter() - t0:.2f} s "
          f"(bpy {bpy.app.version_string})")
    for i in range(args.repeat):
        t, c = time.perf_counter(), time.process_time()
        scene, warnings = gather.gather_scene(bpy.context)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        nv = scene.poly_nverts
        tris_equiv = int((nv == 3).sum() + 2 * (nv == 4).sum())
        print(f"run {i + 1}: gather_scene {dt:.2f} s wall, {dc:.2f} s CPU: {scene.n_polygons} polygons "
              f"({int((nv == 4).sum())} quads, {int((nv == 3).sum())} triangles, "
              f"{tris_equiv} triangles equivalent), {tris_equiv / dt / 1e6:.2f} M tri/s")
    del dg
    return 0


if __name__ == "__main__":
    sys.exit(main())
