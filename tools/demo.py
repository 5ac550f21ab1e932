#!/usr/bin/env python3
"""``make demo``: the Cornell box, solved and rendered headless exactly as the button does.

Opens ``../shared/scenes/cornell_box/cornell_box.blend`` (or builds the same box in code when it
is absent), enables this folder as a real Blender extension (an extension repository in a
temporary, isolated Blender user folder), runs ``bpy.ops.radiosity.solve_and_render()`` and
writes ``out/cornell_box.exr`` and ``out/cornell_box.png``. Prints elements, links, rays, time and
the relative RMSE against ``REF_cornell_box.exr`` (``shared/tools/score.py``'s definition).
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BLEND = SHARED / "scenes" / "cornell_box" / "cornell_box.blend"
REFERENCE = SHARED / "scenes" / "cornell_box" / "REF_cornell_box.exr"
OUT = REPO / "out"
PACKAGE = "bl_ext.demo_repo.radiosity"


def enable_extension():
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="radiosity-demo-"))
    import bpy
    import addon_utils
    folder = tempfile.mkdtemp(prefix="radiosity-demo-repo-")
    os.symlink(str(REPO), os.path.join(folder, "radiosity"))
    bpy.context.preferences.extensions.repos.new(name="Demo", module="demo_repo",
                                                 custom_directory=folder, source='USER')
    addon_utils.extensions_refresh(ensure_wheels=True, addon_modules_pending=[PACKAGE])
    mod = addon_utils.enable(PACKAGE, default_set=True, handle_error=None)
    if mod is None:
        raise SystemExit("could not enable the extension")
    return mod


def rendered_pixels(bpy):
    """The image "Radiosity Render" as (H, W, 3) float64, row 0 at the top (the same values
    that went into out/cornell_box.exr)."""
    import numpy as np
    img = bpy.data.images["Radiosity Render"]
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1, :, :3].astype(np.float64)


def score(image):
    """shared/tools/score.py's metrics of ``image`` against the Cycles reference."""
    spec = importlib.util.spec_from_file_location("score", SHARED / "tools" / "score.py")
    sc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sc)
    return sc.score(image, sc.read_rgb(str(REFERENCE)))


def main() -> int:
    t_start = time.perf_counter()
    os.environ.setdefault("RADIOSITY_CACHE_DIR", str(OUT / "cache"))
    import bpy
    bpy.utils.expose_bundled_modules()
    print(f"Blender {bpy.app.version_string}, Python {sys.version.split()[0]}")
    mod = enable_extension()
    print(f"extension enabled as {mod.__name__}")
    pipeline = importlib.import_module(PACKAGE + ".operators.pipeline")

    if BLEND.is_file():
        bpy.ops.wm.open_mainfile(filepath=str(BLEND))
        print(f"opened {BLEND}")
    else:
        sys.path.insert(0, str(REPO))
        from tools import cornell_box, scenes
        cornell_box.build(bpy, scenes)
        print(f"{BLEND} not found: built the Cornell box in code")
    scene = bpy.context.scene
    s = scene.radiosity
    OUT.mkdir(exist_ok=True)
    s.output_dir = str(OUT) + os.sep
    s.output_name = "cornell_box"
    s.write_exr = True
    s.write_png = True
    print(f"settings: method {s.method}, {s.rays} rays per point, {s.samples_per_pixel} "
          f"samples per pixel, {scene.render.resolution_x}x{scene.render.resolution_y} pixels")

    t = time.perf_counter()
    try:
        result = bpy.ops.radiosity.solve_and_render()      # exactly what the button runs
    except RuntimeError as e:                              # the operator's error report
        print(f"Solve and Render failed: {str(e).strip()}")
        return 1
    wall = time.perf_counter() - t
    st = s.stats()
    print(f"result {sorted(result)} in {wall:.2f} s")
    print(f"  polygons {st.get('polygons')}, elements {st.get('elements')}, links "
          f"{st.get('links')}, global rays {st.get('rays')}")
    if st.get("rays_per_pixel") is not None:
        print(f"  shadow rays per pixel {st['rays_per_pixel']:.2f}")
    print(f"  seconds per phase {json.dumps(st.get('seconds'))}; total "
          f"{st.get('total_seconds')} s")
    for f in st.get("files", []):
        print(f"  wrote {f}")
    if REFERENCE.is_file():
        e = score(rendered_pixels(bpy))
        print(f"  relative RMSE vs {REFERENCE.name}: {100 * e['rrmse']:.2f} % "
              f"(4x4 blocks {100 * e['rrmse_4x4']:.2f} %, bias {100 * e['bias']:+.2f} %)")
    else:
        print("  (no reference image: error not measured)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
