#!/usr/bin/env python3
"""The paper's Table 1 on the shared scenes: methods A-F of the local pass.

    .venv/py311/bin/python bench/bench_local_pass.py                     # all three scenes
    .venv/py311/bin/python bench/bench_local_pass.py --scenes cornell_box --methods BF
    .venv/py311/bin/python bench/bench_local_pass.py --tolerance 5e-5 --rays-c 16

For each scene (``cornell_box``, ``cornell_sphere``, ``roomfront`` of ``../shared/scenes``):

1. the scene: ``cornell_box`` is built in code (:func:`tools.scenes.cornell_box`, the shared
   scene's numbers and camera); the others are gathered from their ``.blend`` with
   ``operators/gather.py: gather_scene`` in a subprocess that imports bpy (cached as
   ``out/bench-local-pass/<scene>.npz``; ``--regather`` redoes it);
2. the global pass, ``core.solver.solve`` (``SolverSettings`` defaults unless ``--tolerance``);
3. per method: a render at **512 x 512** for the timing (the camera's film is kept, so pixels are
   not square when the reference is not) and a render at the **reference's resolution** for the
   errors of ``../shared/tools/score.py`` (rrmse, rrmse_4x4, p99, bias) against
   ``REF_<scene>.exr``. Rays: 16 per point for D, E, F (the paper's), ``--rays-c`` per link for C.
   C casts rays x links per pixel (hundreds to thousands): it is rendered on every
   ``--subset``-th pixel in x and y, its time scaled to the full image (marked as estimated) and
   its error taken on that sample of pixels (no 4x4 blocks); every method's error on the same
   sample is reported too (``rrmse_sample``, ``bias_sample``), the comparison to make with C.
4. ``--extra F:64 F:256 C:1``: more settings, for "F at least 3x faster than C at equal or lower
   error".

Prints a Markdown table per scene (seconds, shadow rays per pixel, links per pixel, errors) and
writes every number to ``out/bench-local-pass/results.json``. The machine has 2 cores shared
with others: timings vary; the load average is recorded.
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OUT = REPO / "out" / "bench-local-pass"
sys.path.insert(0, str(REPO))

from core import render, solver  # noqa: E402
from core.scene import Scene  # noqa: E402
from core.settings import LocalPassSettings, SolverSettings, worker_threads  # noqa: E402
from tools import scenes  # noqa: E402

SCENES = ("cornell_box", "cornell_sphere", "roomfront")

_GATHER = r"""
import sys, types, importlib
sys.path.insert(0, sys.argv[1])
import bpy
bpy.utils.expose_bundled_modules()
pkg = types.ModuleType("radiosity_bench_lp"); pkg.__path__ = [sys.argv[1]]
sys.modules["radiosity_bench_lp"] = pkg
gather = importlib.import_module("radiosity_bench_lp.operators.gather")
bpy.ops.wm.open_mainfile(filepath=sys.argv[2])
scene, warnings = gather.gather_scene(bpy.context.evaluated_depsgraph_get(), bpy.context.scene)
scene.save(sys.argv[3])
"""

_READ = r"""
import sys
import bpy
bpy.utils.expose_bundled_modules()
import numpy as np
import OpenImageIO as oiio
inp = oiio.ImageInput.open(sys.argv[1])
np.save(sys.argv[2], np.asarray(inp.read_image(0, 0, 0, 3, "float"), np.float64))
inp.close()
"""


def load_score():
    spec = importlib.util.spec_from_file_location("score", SHARED / "tools" / "score.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def load_scene(name, regather=False):
    if name == "cornell_box":
        return scenes.cornell_box()
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.npz"
    if regather or not path.is_file():
        blend = SHARED / "scenes" / name / f"{name}.blend"
        subprocess.run([sys.executable, "-c", _GATHER, str(REPO), str(blend), str(path)],
                       check=True, stdout=subprocess.DEVNULL)
    return Scene.load(path)


def load_reference(name):
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"REF_{name}.npy"
    if not path.is_file():
        exr = SHARED / "scenes" / name / f"REF_{name}.exr"
        subprocess.run([sys.executable, "-c", _READ, str(exr), str(path)], check=True,
                       stdout=subprocess.DEVNULL)
    return np.load(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--methods", default="ABCDEF")
    ap.add_argument("--rays", type=int, default=16, help="rays per point for D (per link), E, F")
    ap.add_argument("--rays-c", type=int, default=4, help="rays per link for C")
    ap.add_argument("--extra", nargs="*", default=[],
                    help="more method:rays settings, e.g. F:64 F:256 C:1 (for F against C)")
    ap.add_argument("--subset", type=int, default=4,
                    help="C (and --extra C) render every k-th pixel in x and y (1/k^2 of them); "
                         "seconds are scaled by k^2 and marked as estimated, errors are those of "
                         "the sample; 1 renders every pixel")
    ap.add_argument("--size", type=int, default=512, help="timing render is size x size")
    ap.add_argument("--tolerance", type=float, default=None, help="SolverSettings.refine_tolerance")
    ap.add_argument("--no-timing", action="store_true", help="only the reference-size renders")
    ap.add_argument("--no-error", action="store_true", help="only the timing renders")
    ap.add_argument("--regather", action="store_true")
    a = ap.parse_args(argv)
    score = load_score()
    results = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "load_average": os.getloadavg(),
               "threads": worker_threads(LocalPassSettings().threads), "scenes": {}}
    for name in a.scenes:
        sc = load_scene(name, a.regather)
        ref = load_reference(name)
        st_kw = {} if a.tolerance is None else {"refine_tolerance": a.tolerance}
        t = time.perf_counter()
        sol = solver.solve(sc, SolverSettings(**st_kw))
        t_solve = time.perf_counter() - t
        rec = {"polygons": int(sc.n_polygons), "links": int(sol.stats["links"]),
               "leaves": int(sol.stats["leaf_elements"]), "seconds_solve": t_solve,
               "fully_visible_share": float(sol.stats["fully_visible_share"]), "methods": {}}
        cam_t = copy.copy(sc.camera)
        cam_t.width = cam_t.height = a.size
        cam_e = copy.copy(sc.camera)
        cam_e.width, cam_e.height = ref.shape[1], ref.shape[0]
        runs = [(m, a.rays_c if m == "C" else a.rays) for m in a.methods]
        runs += [(e.split(":")[0], int(e.split(":")[1])) for e in a.extra]
        for m, rays in runs:
            s = LocalPassSettings(method=m, rays=rays)
            label = m if (m, rays) in runs[:len(a.methods)] else f"{m}{rays}"
            row = {"rays_setting": rays if m in "CDEF" else None}
            k = a.subset if m == "C" else 1
            if not a.no_timing:
                mask = None
                if k > 1:
                    mask = np.zeros((a.size, a.size), bool); mask[k // 2::k, k // 2::k] = True
                img, st = render.render_image(sol, cam_t, s, pixels=mask)
                f = (a.size * a.size) / st["pixels_shaded"]
                row.update(seconds=st["seconds"] if k == 1 else
                           st["seconds_camera"] + st["seconds_edges"] + f * st["seconds_shade"],
                           seconds_estimated=k > 1,
                           shadow_rays_per_pixel=st["shadow_rays_per_pixel"],
                           links_per_pixel=st["links_per_pixel"],
                           seconds_camera=st["seconds_camera"], seconds_edges=st["seconds_edges"],
                           seconds_shade=st["seconds_shade"] * f,
                           phases={kk: float(v) for kk, v in st["seconds_phases"].items()})
            if not a.no_error:
                mask = None
                if k > 1:
                    mask = np.zeros(ref.shape[:2], bool); mask[k // 2::k, k // 2::k] = True
                img, st = render.render_image(sol, cam_e, s, pixels=mask)
                if mask is None:
                    sc_ = score.score(img.astype(np.float64), ref)
                else:
                    sc_ = {}
                # the error on C's pixel sample too, so that every method compares with C
                smask = np.zeros(ref.shape[:2], bool)
                smask[a.subset // 2::a.subset, a.subset // 2::a.subset] = True
                d = img.astype(np.float64)[smask] - ref[smask]
                sc_["rrmse_sample"] = float(np.sqrt((d ** 2).mean()) / ref.mean())
                sc_["bias_sample"] = float(img[smask].mean() / ref[smask].mean() - 1)
                row.update({kk: float(v) for kk, v in sc_.items()})
                row["error_on_pixel_sample"] = mask is not None
                row["seconds_at_reference_size"] = st["seconds"]
                if a.no_timing:
                    row.update(shadow_rays_per_pixel=st["shadow_rays_per_pixel"],
                               links_per_pixel=st["links_per_pixel"])
            rec["methods"][label] = row
            print(f"  {name} {m}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items()
                                                if isinstance(v, float)), flush=True)
        results["scenes"][name] = rec
        print_table(name, rec, a)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "results.json", "w") as f:
        json.dump(results, f, indent=1)
    return results


def print_table(name, rec, a):
    print(f"\n### {name}: {rec['polygons']} polygons, {rec['links']} links, {rec['leaves']} leaves, "
          f"solve {rec['seconds_solve']:.1f} s, fully visible {100 * rec['fully_visible_share']:.1f} %\n")
    ms = list(rec["methods"])
    def line(label, key, fmt):
        vals = [rec["methods"][m].get(key) for m in ms]
        return f"| {label} | " + " | ".join("-" if v is None else fmt.format(v) for v in vals) + " |"
    print("| | " + " | ".join(ms) + " |")
    print("|---|" + "---|" * len(ms))
    print(line(f"seconds ({a.size}x{a.size}; * = from 1/{a.subset}^2 of the pixels)", "seconds",
               "{:.1f}").replace("| ", "| ", 1))
    est = [m for m in ms if rec["methods"][m].get("seconds_estimated")]
    if est:
        print(f"(estimated from a pixel sample: {', '.join(est)}; their rrmse too)")
    print(line("shadow rays / pixel", "shadow_rays_per_pixel", "{:.0f}"))
    print(line("links / pixel", "links_per_pixel", "{:.0f}"))
    print(line("rrmse", "rrmse", "{:.4f}"))
    print(line("rrmse 4x4", "rrmse_4x4", "{:.4f}"))
    print(line("bias", "bias", "{:+.4f}"))
    print(line(f"rrmse on 1/{a.subset}^2 of the pixels", "rrmse_sample", "{:.4f}"))
    print(line(f"bias on 1/{a.subset}^2 of the pixels", "bias_sample", "{:+.4f}"))
    print()


if __name__ == "__main__":
    main()
