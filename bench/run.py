#!/usr/bin/env python3
"""Speed against error: the product (global + local pass) and Cycles on the shared scenes.

    make bench                                   # = .venv/py311/bin/python bench/run.py
    .venv/py313/bin/python bench/run.py          # the same with Blender 5.3's Cycles
    .venv/py311/bin/python bench/run.py --quick  # one scene, a few settings, ~3 min
    .venv/py311/bin/python bench/run.py --report-only   # redo the reports from latest.json

For every scene of ``../shared/scenes`` (cornell_box, cornell_sphere, roomfront, classroom):

* the **global pass** (``core.solver.solve``, default ``SolverSettings`` refined for the camera, as
  Solve and Render does): seconds per
  phase, elements, links by kind, fully visible share, rays, peak memory;
* the **local pass** (``core.render.render_image``) for methods A-F at 4, 16 and 64 rays per
  point (A and B cast no rays, so they run once, ``rays = null``; C also at 1 ray per link, and
  then F at 32 and 48 rays, the budgets where F's error crosses C's, and F with
  ``ray_allocation='uncertainty'`` at 8, 16, 24, 32, 48, 56, 64, 72, 80 and 96; C1 and those F
  settings also render a second time with another seed, for their noise, and then C1 and, per
  allocation, the F with the fewest rays at or below C1's noise render three more times,
  alternated: the *head-to-head* timing of the comparison at equal noise),
  default 4 camera samples per pixel: seconds, shadow rays per pixel and the errors of
  ``../shared/tools/score.py`` (imported by path: rrmse, rrmse_4x4, p99) against
  ``REF_<scene>.exr``; and F (or E) against C at equal error;
* **Cycles** in the same run, from the .blend's own render settings (resolution, box filter 1 px,
  diffuse-only light paths) with CPU, 16 / 64 / 256 samples, no denoising, no adaptive sampling,
  seed 12345 (the references used seeds 1 and 2, so the noise is independent); a discarded
  1-sample render first, so process start-up is not in the timings;
* the **scaling** of the global pass (time and peak memory against polygon count) on procedural
  rooms of 1k, 4k, 16k and 64k polygons, plus the classroom.

Each piece runs in its own subprocess (one at a time, never in parallel): the gather and Cycles
workers import bpy, the radiosity workers do not, so their peak resident memory is the
solver's and not Blender's. Workers stream JSON lines, so a worker that is stopped keeps what it
measured.

Time budget (``--budget-minutes``, default 38): the budget is split into blocks (one per scene
and one for the scaling table; time a block does not use passes on to the next). Inside a block
a setting whose predicted time (from the same method at fewer rays, or Cycles at fewer samples)
does not fit is **skipped**, and a solve or render that overruns its deadline is cancelled
through the core's ``cancel`` protocol: both are recorded with a ``status`` other than "ok",
never hidden. Order inside a scene: Cycles; solve; A, B, then F and E at 4, 16, 64 rays; C at
1 ray per link (the cheapest C); F at 32, 48, and F (uncertainty) at 8 to 96; the head-to-head;
D at 4, 16, 64; C at 4, 16, 64.

Writes ``bench/results/latest.json`` (``{"machine", "date", "records": [...], ...}``; each record
has exactly the issue's fields plus ``status``, ``allocation`` (E and F: "contribution" or
"uncertainty") and ``noise_4x4`` (where measured); ``head_to_head``: per scene its settings'
seconds; ``pictures``: per scene of COMPARE_SCENES the setting whose image is kept),
``latest.md`` (tables), ``error_vs_time.png`` (log-log), ``compare_<scene>.png`` (the most
accurate product image beside the Cycles reference, for COMPARE_SCENES), the full report in
``bench/README.md`` between ``<!-- bench:start -->`` and ``<!-- bench:end -->``, and in
``README.md`` a short table between ``<!-- results:start -->`` and ``<!-- results:end -->`` and
the comparison pictures between ``<!-- picture:start -->`` and ``<!-- picture:end -->``.
``--quick`` writes to ``out/bench-quick/`` and leaves both READMEs alone.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import importlib.util
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RADIOSITY_SHARED", REPO.parent / "shared"))
SCENES_DIR = SHARED / "scenes"
SCORE_PY = SHARED / "tools" / "score.py"
RESULTS = REPO / "bench" / "results"
README = REPO / "README.md"
BENCH_README = REPO / "bench" / "README.md"
LOG = REPO / "out" / "bench-workers.log"          # Blender's chatter goes here, not committed
#: Generated sections: the full report in bench/README.md; the short results table and the
#: comparison pictures in README.md.
MARK_START, MARK_END = "<!-- bench:start -->", "<!-- bench:end -->"
RESULTS_START, RESULTS_END = "<!-- results:start -->", "<!-- results:end -->"
PICTURE_START, PICTURE_END = "<!-- picture:start -->", "<!-- picture:end -->"

SCENES = ("cornell_box", "cornell_sphere", "roomfront", "classroom")
METHODS = ("A", "B", "C", "D", "E", "F")
RAYS = (4, 16, 64)
CYCLES_SPP = (16, 64, 256)
#: C also at these rays per link, run before D: the cheapest C settings, for the comparison of
#: F (and E) against C at equal error (issue 5: F at least 3x faster than C).
C_EXTRA_RAYS = (1,)
#: F also at these budgets, when C runs, right after C's cheapest: between 16 and 64 rays F's
#: error crosses C's, and the comparison at equal error takes the fastest F at or below it.
F_EXTRA_RAYS = (32, 48)
#: F also with ``ray_allocation='uncertainty'`` (rays in proportion to a link's contribution
#: times a ray's standard deviation, not the paper's contribution alone, and shared over the
#: points by the same measure) at these budgets (means per point), after the extra F
#: settings. Shown as e.g. "F16u". 56 and 72: roomfront's F crosses C1's noise between 64
#: and 80, and a coarser grid would compare C with an F noisier than it needs to be.
F_UNCERTAINTY_RAYS = (8, 16, 24, 32, 48, 56, 64, 72, 80, 96)
#: Settings rendered a second time with another seed, for their noise (``noise_4x4``: the rms of
#: the 4x4-block means of the two images' difference over sqrt(2), over the reference's mean),
#: when the first render took at most NOISE_MAX_SECONDS: C and F estimate the same value, so
#: equal noise is equal expected error, and the comparison at equal noise does not hang on
#: ties near the global pass's error floor.
NOISE_SETTINGS = {("C", 1, None), ("F", 32, None), ("F", 48, None)} | {
    ("F", r, "uncertainty") for r in F_UNCERTAINTY_RAYS}
NOISE_MAX_SECONDS = 15.0
#: After the noise settings: C1 and, per allocation, the F with the fewest rays at or below
#: C1's noise render this many more times, alternated, so that a slow spell of the shared
#: machine hits both sides of the comparison at equal noise alike (it moved single ratios by
#: up to 40 %: the Cornell box 4.3x and 2.6x, roomfront 2.4x and 3.8x in two runs).
HEAD_TO_HEAD_ROUNDS = 3
#: Scenes whose most accurate product image (lowest rrmse_4x4) the radiosity worker keeps, for
#: ``compare_<scene>.png``: the product beside the Cycles reference, shown in README.md.
COMPARE_SCENES = ("cornell_box", "roomfront")
#: Tone mapping of the comparison pictures, the same for both images: the exposure puts the
#: reference's COMPARE_PERCENTILE-th percentile of luminance at COMPARE_KEY, then the sRGB
#: transfer function of the clamped values.
COMPARE_PERCENTILE = 95.0
COMPARE_KEY = 0.8
#: Comparison pictures narrower than this (pixels, both images) are enlarged by a whole factor.
COMPARE_MIN_WIDTH = 640
CYCLES_SEED = 12345
SCALING_SIZES = (1000, 4000, 16000, 64000)
#: Share of the budget per block (renormalised over the blocks still to run).
#: The classroom's global pass, refined for the camera, takes most of its block.
WEIGHTS = {"cornell_box": 0.8, "cornell_sphere": 1.2, "roomfront": 1.2, "classroom": 4.0,
           "scaling": 0.8}
RECORD_KEYS = ("scene", "renderer", "method", "rays", "spp", "width", "height", "seconds_global",
               "seconds_local", "seconds_total", "shadow_rays_per_pixel", "rrmse", "rrmse_4x4",
               "p99", "status", "allocation", "noise_4x4", "seconds_local_repeat", "threads")


# ================================================================================ helpers
def load_score():
    """``../shared/tools/score.py`` as a module (the errors are computed by its ``score``)."""
    spec = importlib.util.spec_from_file_location("shared_score", SCORE_PY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Deadline:
    """The core's cancel protocol (``is_set()``) driven by a wall-clock deadline."""

    def __init__(self, t_end: float):
        self.t_end = t_end

    def is_set(self) -> bool:
        return time.time() > self.t_end


class Out:
    """JSON-lines output of a worker (flushed per line, so a killed worker keeps its lines)."""

    def __init__(self, path):
        self.f = open(path, "a", buffering=1)

    def __call__(self, kind, **data):
        data["type"] = kind
        data["load"] = list(os.getloadavg())
        data["time"] = time.time()
        self.f.write(json.dumps(data) + "\n")
        self.f.flush()


def record(scene, renderer, **kw):
    r = {k: None for k in RECORD_KEYS}
    # every renderer runs on all the machine's cores (Cycles' Auto-Detect, the core's threads=0)
    r.update(scene=scene, renderer=renderer, status="ok", threads=os.cpu_count())
    r.update(kw)
    return r


def error_fields(s):
    return {"rrmse": s["rrmse"], "rrmse_4x4": s["rrmse_4x4"], "p99": s["p99"]}


def _exc(e):
    return f"{type(e).__name__}: {str(e).strip()}"[:500]


def core_modules():
    """The repository's ``core`` package (bpy-free), imported as a top-level package."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    import core.render
    import core.scene
    import core.settings
    import core.solver
    return core


def extension_package():
    """The repository as a package (it is the extension), without registering it in Blender."""
    name = "radiosity_bench"
    if name not in sys.modules:
        pkg = types.ModuleType(name)
        pkg.__path__ = [str(REPO)]
        sys.modules[name] = pkg
    return importlib.import_module(f"{name}.operators.gather")


# ================================================================================ workers
def worker_gather(a, out):
    """bpy: gather the .blend into a core Scene (npz), the reference into .npy, the settings."""
    import bpy
    import numpy as np
    bpy.utils.expose_bundled_modules()
    score = load_score()
    gather = extension_package()
    blend = SCENES_DIR / a.scene / f"{a.scene}.blend"
    t = time.perf_counter()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    sc = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    scene, warnings = gather.gather_scene(dg, sc)
    scene.save(os.path.join(a.work, f"{a.scene}.npz"))
    secs = time.perf_counter() - t
    ref = score.read_rgb(str(SCENES_DIR / a.scene / f"REF_{a.scene}.exr"))
    np.save(os.path.join(a.work, f"REF_{a.scene}.npy"), ref)
    c, r = sc.cycles, sc.render
    out("gather", scene=a.scene, seconds=secs, polygons=int(scene.n_polygons),
        warnings=list(warnings or []), width=int(ref.shape[1]), height=int(ref.shape[0]),
        bpy_version=bpy.app.version_string,
        blend_cycles={"samples": c.samples, "pixel_filter_type": c.pixel_filter_type,
                      "filter_width": c.filter_width, "max_bounces": c.max_bounces,
                      "diffuse_bounces": c.diffuse_bounces, "glossy_bounces": c.glossy_bounces,
                      "transmission_bounces": c.transmission_bounces,
                      "volume_bounces": c.volume_bounces,
                      "transparent_max_bounces": c.transparent_max_bounces,
                      "caustics_reflective": c.caustics_reflective,
                      "caustics_refractive": c.caustics_refractive,
                      "sample_clamp_direct": c.sample_clamp_direct,
                      "sample_clamp_indirect": c.sample_clamp_indirect,
                      "resolution": [r.resolution_x, r.resolution_y, r.resolution_percentage],
                      "view_transform": sc.view_settings.view_transform})


def worker_cycles(a, out):
    """bpy: Cycles at each sample count, timed around ``bpy.ops.render.render``; scored."""
    import bpy
    bpy.utils.expose_bundled_modules()
    score = load_score()
    bpy.ops.wm.open_mainfile(filepath=str(SCENES_DIR / a.scene / f"{a.scene}.blend"))
    sc = bpy.context.scene
    c = sc.cycles
    sc.render.engine = "CYCLES"
    c.device = "CPU"
    c.use_denoising = False
    c.use_adaptive_sampling = False
    c.seed = CYCLES_SEED
    c.use_animated_seed = False
    c.time_limit = 0.0
    # The .blend stores these (SOURCE.md); set them anyway so the run does not depend on it.
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    sc.render.resolution_percentage = 100
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    ref = score.read_rgb(str(SCENES_DIR / a.scene / f"REF_{a.scene}.exr"))
    W, H = sc.render.resolution_x, sc.render.resolution_y
    c.samples = 1
    bpy.ops.render.render()                       # warm-up, discarded
    deadline = a.deadline
    done = []                                     # (spp, seconds)
    for spp in a.spp:
        rec = dict(spp=spp, width=W, height=H)
        if done:
            pred = predict(done, spp)
            if time.time() + pred > deadline:
                out("record", **record(a.scene, "cycles", **rec, status=(
                    f"skipped: predicted {pred:.0f} s, {max(deadline - time.time(), 0):.0f} s "
                    "left in this scene's Cycles budget")))
                continue
        c.samples = spp
        t = time.perf_counter()
        bpy.ops.render.render()
        secs = time.perf_counter() - t
        path = os.path.join(a.work, f"cycles_{a.scene}_{spp}.exr")
        bpy.data.images["Render Result"].save_render(path)
        s = score.score(score.read_rgb(path), ref)
        done.append((spp, secs))
        out("record", **record(a.scene, "cycles", **rec, seconds_total=secs, **error_fields(s)),
            bias=s["bias"])


def worker_radiosity(a, out):
    """No bpy: solve, then the local pass for each (method, rays), scored against the ref."""
    import numpy as np
    core = core_modules()
    from core.render import render_image
    from core.scene import Scene
    from core.settings import Cancelled, LocalPassSettings, SolverSettings
    from core.solver import solve
    score = load_score()
    scene = Scene.load(os.path.join(a.work, f"{a.scene}.npz"))
    ref = np.load(os.path.join(a.work, f"REF_{a.scene}.npy"))
    cam = scene.camera
    W, H = int(cam.width), int(cam.height)
    spp_default = LocalPassSettings().samples_per_pixel
    t_start = time.time()
    solve_end = t_start + a.solve_share * (a.deadline - t_start)
    # Refined for the camera, as Solve and Render does (the operator's Automatic setting).
    settings = SolverSettings(importance="camera")
    from core.settings import worker_threads
    base = dict(polygons=int(scene.n_polygons), settings=json.loads(settings.to_json()),
                threads=worker_threads(settings.threads))
    t = time.perf_counter()
    try:
        sol = solve(scene, settings, cancel=Deadline(solve_end))
    except Cancelled:
        secs = time.perf_counter() - t
        out("global", scene=a.scene, status=f"timeout: the solve was cancelled after {secs:.0f} s "
            f"(this scene's solve budget)", seconds={"total": secs},
            peak_memory_mb={"total": _maxrss_mb()}, **base)
        return
    except Exception as e:                                   # the core failed: say how
        out("global", scene=a.scene, status=f"error: {_exc(e)}",
            traceback=traceback.format_exc()[-4000:], **base)
        return
    st = sol.stats
    seconds_global = float(st["seconds"].get("total", time.perf_counter() - t))
    keep = ("polygons", "sides", "elements", "leaf_elements", "clusters", "links",
            "links_by_kind", "fully_visible_share", "fully_visible_links", "rays",
            "shaft_tests", "iterations", "residual", "converged", "error_bound", "energy",
            "seconds", "peak_memory_mb")
    # The link audit (bench/audit_links.py): the stored links against a ray gather, before any
    # row is rescaled; and how much the solver's row normalisation corrects (or would).
    try:
        sys.path.insert(0, str(REPO / "bench"))
        from audit_links import audit_solution
        audit = audit_solution(sol)
    except Exception as e:                                   # the audit must not cost the run
        audit = {"status": f"error: {_exc(e)}"}
    out("global", scene=a.scene, status="ok",
        **{**base, **{k: st[k] for k in keep if k in st}},
        row_correction=st.get("row_correction"), audit=audit,
        warnings=[str(w)[:300] for w in st.get("warnings", [])][:20])
    agreement = {}                                 # method A and F64's images, per polygon
    kept_error = None                              # rrmse_4x4 of the image kept for COMPARE_SCENES
    plan = local_plan(a.methods, a.rays)
    # the head-to-head timing runs after the last noise setting, before D and the costly C
    last_noise = max((i for i, it in enumerate(plan)
                      if (it[0], it[1], it[2] if len(it) > 2 else None) in NOISE_SETTINGS),
                     default=None)
    noise_runs = {}                                 # (method, rays, alloc) -> (noise, s, ls)
    local_start = time.time()
    cap = max(0.4 * (a.deadline - local_start), 20.0)
    measured = {}                                  # method -> [(rays, seconds), ...]
    ray_cost = {}                                  # method -> [(shadow rays, seconds), ...]
    base_pairs = {}                                # B's time and (point, link) pairs
    for i_item, item in enumerate(plan):
        if last_noise is not None and i_item == last_noise + 1:
            head_to_head(a, sol, cam, noise_runs, out)
        m, r = item[:2]
        alloc = item[2] if len(item) > 2 else None
        rec = dict(method=m, rays=r, spp=spp_default, width=W, height=H,
                   seconds_global=seconds_global,
                   allocation=(alloc or "contribution") if m in "EF" else None)
        left = a.deadline - time.time()
        pred = None
        if r is not None and any(x > 0 for x, _ in measured.get(m, [])):
            pred = predict(measured[m], r)      # for D/E/F through B's time at 0 rays
        elif m == "C" and r is not None:
            pred = predict_rays(ray_cost, base_pairs, r)
        if left < 3 or (pred is not None and pred > min(left, cap)):
            why = (f"predicted {pred:.0f} s" if pred is not None else "no time") + \
                f", {max(left, 0):.0f} s left in this scene's budget (cap {cap:.0f} s per render)"
            out("record", **record(a.scene, "radiosity", **rec, status="skipped: " + why))
            continue
        ls = LocalPassSettings(method=m, rays=r if r is not None else LocalPassSettings().rays,
                               ray_allocation=alloc or "contribution")
        t = time.perf_counter()
        try:
            img, rs = render_image(sol, cam, ls, cancel=Deadline(time.time() + min(left, cap)))
        except Cancelled:
            secs = time.perf_counter() - t
            out("record", **record(a.scene, "radiosity", **rec, status=(
                f"timeout: cancelled after {secs:.0f} s (per-render cap {min(left, cap):.0f} s)")))
            measured.setdefault(m, []).append((r or 1, secs * 1.5))    # at least that slow
            continue
        except Exception as e:
            out("record", **record(a.scene, "radiosity", **rec, status=f"error: {_exc(e)}"),
                traceback=traceback.format_exc()[-4000:])
            continue
        secs = time.perf_counter() - t
        if r is not None:
            measured.setdefault(m, []).append((r, secs))
            ray_cost.setdefault(m, []).append((float(rs.get("shadow_rays", 0)), secs))
        elif m == "B":
            base_pairs.update(seconds=secs, pairs=float(rs.get("pairs", 0)))
            # B is D/E/F without rays: their time at 0 rays, for affine predictions.
            for k in "DEF":
                measured.setdefault(k, []).insert(0, (0, secs))
        img = np.asarray(img, np.float64)
        if (m == "A" and r is None) or (m == "F" and r == AGREEMENT_RAYS and alloc is None):
            agreement[m] = img
            if len(agreement) == 2:
                out("agreement", scene=a.scene, **polygon_agreement(sol, cam, agreement["A"],
                                                                    agreement["F"]))
        if a.keep_images:
            np.save(os.path.join(a.work, f"radiosity_{a.scene}_{_setting(rec)}.npy"),
                    img.astype(np.float32))
        s = score.score(img, ref)
        if (m, r, alloc) in NOISE_SETTINGS and secs <= NOISE_MAX_SECONDS \
                and a.deadline - time.time() > 3 * secs:
            ls2 = dataclasses.replace(ls, seed=ls.seed + 1)
            try:
                t2 = time.perf_counter()
                img2 = np.asarray(render_image(sol, cam, ls2, cancel=Deadline(
                    time.time() + min(a.deadline - time.time(), cap)))[0], np.float64)
                # the same work with another seed: a second timing of the setting
                rec["seconds_local_repeat"] = time.perf_counter() - t2
                rec["noise_4x4"] = noise_4x4(img, img2, ref)
                noise_runs[(m, r, alloc)] = (rec["noise_4x4"],
                                             min(secs, rec["seconds_local_repeat"]), ls)
            except Exception as e:        # cancelled or failed: the record keeps its errors
                rec["noise_status"] = f"not measured: {_exc(e)}"
        out("record", **record(a.scene, "radiosity", **rec, seconds_local=secs,
                               seconds_total=seconds_global + secs,
                               shadow_rays_per_pixel=float(rs.get("shadow_rays_per_pixel", 0.0)),
                               **error_fields(s)),
            bias=s["bias"], render_stats={k: v for k, v in rs.items() if isinstance(v, (int, float, str))})
        if a.scene in COMPARE_SCENES and (kept_error is None or s["rrmse_4x4"] < kept_error):
            # the most accurate image so far (the first of equals, as the report's min picks)
            kept_error = s["rrmse_4x4"]
            name = f"product_{a.scene}.npy"
            np.save(os.path.join(a.work, name), img.astype(np.float32))
            out("image", scene=a.scene, method=m, rays=r, allocation=rec["allocation"],
                rrmse_4x4=s["rrmse_4x4"], seconds_total=seconds_global + secs, file=name)
        del img
    if last_noise is not None and last_noise == len(plan) - 1:
        head_to_head(a, sol, cam, noise_runs, out)


#: Method F's rays in the per-polygon comparison of A and F.
AGREEMENT_RAYS = 64
#: Polygons the comparison counts: those whose pixel centres number at least this many.
AGREEMENT_MIN_PIXELS = 100


def polygon_agreement(sol, cam, img_a, img_f):
    """Per polygon covering at least AGREEMENT_MIN_PIXELS pixel centres, its mean radiance in
    method A's image against method F's: the solution's stored radiosity against the local
    pass's gather through the same links (they disagree wherever a leaf's links are short).
    Returns the worst relative difference, the polygon (and object) it is on, the count, and
    the share of those polygons within 2 %."""
    import numpy as np
    from core.camera import camera_rays
    from core.visibility import RayCaster
    sc = sol.scene
    W, H = int(cam.width), int(cam.height)
    py, px = np.mgrid[0:H, 0:W]
    o, d = camera_rays(cam, ((px + 0.5) / W).ravel(), ((py + 0.5) / H).ravel())
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_camera_visible,
                       scene_size=sc.offset_scale)
    _, poly, _, _, _ = caster.intersect(o, d)
    em = sc.poly_emission.max(axis=1) > 0
    ok = (poly >= 0) & ~em[np.maximum(poly, 0)]
    a = img_a.mean(axis=2).ravel()
    f = img_f.mean(axis=2).ravel()
    cnt = np.bincount(poly[ok], minlength=sc.n_polygons)
    sa = np.bincount(poly[ok], weights=a[ok], minlength=sc.n_polygons)
    sf = np.bincount(poly[ok], weights=f[ok], minlength=sc.n_polygons)
    big = np.nonzero((cnt >= AGREEMENT_MIN_PIXELS) & (sf > 0))[0]
    if not len(big):
        return {"polygons": 0}
    rel = sa[big] / sf[big] - 1
    w = int(np.argmax(np.abs(rel)))
    p = int(big[w])
    names = getattr(sc, "object_names", None)
    obj = int(sc.poly_object[p]) if getattr(sc, "poly_object", None) is not None else None
    return {"polygons": int(len(big)), "worst": float(rel[w]), "worst_polygon": p,
            "worst_object": (names[obj] if names and obj is not None and obj < len(names)
                             else obj), "worst_pixels": int(cnt[p]),
            "within_2pct": float(np.mean(np.abs(rel) <= 0.02)),
            "mean_abs": float(np.mean(np.abs(rel)))}


def head_to_head_picks(noise_runs):
    """The settings of the head-to-head timing: C1 first, then per allocation the E or F
    with the fewest rays whose noise is at or below C1's (fewest rays, not fastest: a render's
    time is what is being measured again). [] without C1's noise."""
    c = noise_runs.get(("C", 1, None))
    if c is None:
        return []
    picks = [("C", 1, None)]
    for alloc in (None, "uncertainty"):
        quiet = [k for k, v in noise_runs.items()
                 if k[0] in "EF" and k[2] == alloc and v[0] <= c[0]]
        if quiet:
            picks.append(min(quiet, key=lambda k: (k[1], k[0] == "E")))
    return picks if len(picks) > 1 else []


def head_to_head(a, sol, cam, noise_runs, out):
    """Render :func:`head_to_head_picks` ``HEAD_TO_HEAD_ROUNDS`` more times, alternated
    (the same seed and work as their first render), and write their seconds."""
    from core.render import render_image
    picks = head_to_head_picks(noise_runs)
    if not picks:
        return
    need = HEAD_TO_HEAD_ROUNDS * sum(noise_runs[k][1] for k in picks)
    left = a.deadline - time.time()
    entries = [{"method": k[0], "rays": k[1], "allocation": k[2] or "contribution",
                "noise_4x4": noise_runs[k][0], "seconds": []} for k in picks]
    if need > 0.5 * left:
        out("headtohead", scene=a.scene, entries=entries,
            status=f"skipped: predicted {need:.0f} s, {max(left, 0):.0f} s left")
        return
    try:
        for _ in range(HEAD_TO_HEAD_ROUNDS):
            for k, e in zip(picks, entries):
                t = time.perf_counter()
                render_image(sol, cam, noise_runs[k][2], cancel=Deadline(a.deadline))
                e["seconds"].append(time.perf_counter() - t)
    except Exception as e:                  # cancelled at the deadline, or failed: say so
        out("headtohead", scene=a.scene, entries=entries, status=f"stopped: {_exc(e)}")
        return
    out("headtohead", scene=a.scene, entries=entries, status="ok")


def noise_4x4(img1, img2, ref):
    """Noise of one image in 4x4-block means, as a share of the reference's mean: the rms of
    the blocks of (img1 - img2) / sqrt(2), for two renders that differ only in their seed."""
    import numpy as np
    d = (np.asarray(img1, np.float64) - np.asarray(img2, np.float64)) / np.sqrt(2.0)
    b = load_score().block_mean(d)                  # score.py's own 4x4 blocks
    return float(np.sqrt(np.mean(b ** 2)) / np.mean(ref))


def local_plan(methods, rays):
    """The local-pass settings [(method, rays or None)] of a scene in priority order: A, B; the
    paper's best, F and E, at every budget; the cheapest C (C_EXTRA_RAYS), F at the budgets
    between (F_EXTRA_RAYS) and F with the uncertainty allocation (F_UNCERTAINTY_RAYS, as
    (method, rays, "uncertainty")) for the comparison at equal error; D; C (rays to every link,
    the most expensive) last."""
    plan = [(m, None) for m in "AB" if m in methods]
    plan += [(m, r) for r in rays for m in "FE" if m in methods]
    if "C" in methods:
        plan += [("C", r) for r in C_EXTRA_RAYS if r not in rays]
        if "F" in methods:
            plan += [("F", r) for r in F_EXTRA_RAYS if r not in rays]
            plan += [("F", r, "uncertainty") for r in F_UNCERTAINTY_RAYS]
    plan += [("D", r) for r in rays if "D" in methods]
    plan += [("C", r) for r in rays if "C" in methods]
    return plan


def predict(points, x):
    """Time at ``x`` (rays or samples) from measured (x, seconds): affine through the last two
    points (slope >= 0), or proportional through the origin from one point (an upper bound when
    there is a fixed cost)."""
    if len(points) >= 2:
        (x0, t0), (x1, t1) = points[-2], points[-1]
        slope = max((t1 - t0) / (x1 - x0), 0.0) if x1 != x0 else 0.0
        return max(t1 + slope * (x - x1), t1)
    x0, t0 = points[-1]
    return t0 * x / x0


def predict_rays(ray_cost, base, rays):
    """Time of method C at ``rays`` per link: B's time (the same form factors, no rays) plus
    ``rays`` x B's (point, link) pairs shadow rays at the cost per ray measured between two ray
    budgets of D, E or F (the median over those methods). None when not measured yet."""
    slopes = []
    for pts in ray_cost.values():
        if len(pts) >= 2:
            (r0, t0), (r1, t1) = pts[0], pts[-1]
            if r1 > r0:
                slopes.append(max(t1 - t0, 0.0) / (r1 - r0))
    if not slopes or not base.get("pairs"):
        return None
    slopes.sort()
    return base["seconds"] + slopes[len(slopes) // 2] * rays * base["pairs"]


def _maxrss_mb():
    """This worker's peak resident memory in MiB (None where the platform does not say)."""
    core_modules()
    from core.process_memory import peak_resident_mb
    return peak_resident_mb()


def procedural_room(n_polygons: int, seed: int = 1):
    """A closed 12 x 12 x 3 m room lit by a ceiling panel, filled with a grid of boxes of random
    size and height (5 outward quads each, no bottom): ``7 + 5 k`` polygons, k boxes."""
    import numpy as np
    from core.scene import Scene
    from tools.scenes import box_faces
    rng = np.random.default_rng(seed)
    k = max(1, (n_polygons - 7) // 5)
    room = box_faces([0, 0, 0], [12, 12, 3], inward=True)
    light = np.array([[[5, 5, 2.99], [5, 7, 2.99], [7, 7, 2.99], [7, 5, 2.99]]], float)  # faces down
    g = int(np.ceil(np.sqrt(k)))
    cell = 11.0 / g
    ij = np.stack(np.unravel_index(np.arange(k), (g, g)), 1)
    lo = np.zeros((k, 3))
    lo[:, :2] = 0.5 + ij * cell + rng.uniform(0.05, 0.25, (k, 2)) * cell
    size = np.empty((k, 3))
    size[:, :2] = rng.uniform(0.3, 0.65, (k, 2)) * cell
    size[:, 2] = rng.uniform(0.2, 1.8, k)
    boxes = []
    for b in range(k):
        q = box_faces(lo[b], lo[b] + size[b], inward=False)
        boxes.append(q[np.abs(q[:, :, 2].mean(1) - lo[b, 2]) > 1e-9])   # drop the bottom
    verts = np.concatenate([room, light] + boxes)
    n = len(verts)
    rho = np.tile([0.7, 0.7, 0.7], (n, 1))
    rho[6:7] = 0.78
    rho[7:] = rng.uniform(0.2, 0.8, (n - 7, 3))
    em = np.zeros((n, 3))
    em[6] = 20.0
    return Scene.from_polygons(verts, reflectance=rho, emission=em)


def worker_scaling(a, out):
    """No bpy: the global pass on one procedural room of about ``a.size`` polygons."""
    core_modules()
    from core.settings import Cancelled, SolverSettings
    from core.solver import solve
    scene = procedural_room(a.size)
    t = time.perf_counter()
    base = dict(scene=f"procedural room {a.size}", polygons=int(scene.n_polygons))
    try:
        sol = solve(scene, SolverSettings(), cancel=Deadline(a.deadline))
    except Cancelled:
        secs = time.perf_counter() - t
        out("scaling", **base, status=f"timeout: cancelled after {secs:.0f} s",
            seconds={"total": secs}, peak_memory_mb=_maxrss_mb())
        return
    except Exception as e:
        out("scaling", **base, status=f"error: {_exc(e)}", seconds={"total": time.perf_counter() - t},
            traceback=traceback.format_exc()[-4000:])
        return
    st = sol.stats
    out("scaling", **base, status="ok", elements=st["elements"], links=st["links"],
        rays=st["rays"], seconds=st["seconds"], peak_memory_mb=_maxrss_mb(),
        converged=st.get("converged"))


WORKERS = {"gather": worker_gather, "cycles": worker_cycles, "radiosity": worker_radiosity,
           "scaling": worker_scaling}


# ================================================================================ driver
class Run:
    def __init__(self, args):
        self.args = args
        self.work = Path(tempfile.mkdtemp(prefix="radiosity-bench-"))
        LOG.parent.mkdir(exist_ok=True)
        self.log = open(LOG, "w")
        self.lines = []

    def worker(self, kind, deadline, **kw):
        """Run one worker subprocess until it ends or ``deadline`` (+ grace) passes."""
        jl = self.work / f"{kind}-{kw.get('scene', kw.get('size', ''))}.jsonl"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind,
               "--work", str(self.work), "--jsonl", str(jl), "--deadline", repr(deadline)]
        for k, v in kw.items():
            if isinstance(v, (list, tuple)):
                cmd += [f"--{k.replace('_', '-')}", ",".join(map(str, v))]
            elif isinstance(v, bool):
                cmd += [f"--{k.replace('_', '-')}"] if v else []
            else:
                cmd += [f"--{k.replace('_', '-')}", str(v)]
        self.log.write(f"\n===== {' '.join(cmd)}\n")
        self.log.flush()
        p = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, cwd=str(REPO))
        seen = 0
        killed = None
        grace = 45.0
        while True:
            try:
                p.wait(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                pass
            seen = self._relay(jl, seen)
            if time.time() > deadline + grace:
                p.kill()
                p.wait()
                killed = f"stopped by the benchmark {grace:.0f} s after its deadline"
                break
        self._relay(jl, seen)
        lines = [json.loads(x) for x in open(jl)] if jl.exists() else []
        status = killed or (None if p.returncode == 0 else
                            f"worker exited with code {p.returncode} (see the worker log)")
        return lines, status

    def _relay(self, jl, seen):
        if not jl.exists():
            return seen
        with open(jl) as f:
            lines = f.readlines()
        for x in lines[seen:]:
            try:
                d = json.loads(x)
            except json.JSONDecodeError:
                return seen
            print("  " + summary_line(d), flush=True)
            seen += 1
        return seen


def summary_line(d):
    t = d.get("type")
    if t == "record":
        if d["renderer"] == "cycles":
            what = f"{d['scene']:>14} cycles {d['spp']:>4} spp"
        else:
            what = (f"{d['scene']:>14} {d['method']} {'' if d['rays'] is None else d['rays']:>4} rays"
                    + (" (uncertainty)" if d.get("allocation") == "uncertainty" else ""))
        if d["status"] != "ok":
            return f"{what}: {d['status']}"
        return (f"{what}: {d['seconds_total']:7.2f} s  rrmse {100 * d['rrmse']:6.2f} %  4x4 "
                f"{100 * d['rrmse_4x4']:6.2f} %  p99 {d['p99']:.3f}")
    if t == "global":
        if d["status"] != "ok":
            return f"{d['scene']:>14} global pass: {d['status']}"
        return (f"{d['scene']:>14} global pass: {d['seconds']['total']:.1f} s, {d['elements']} "
                f"elements, {d['links']} links, peak {max(d['peak_memory_mb'].values()):.0f} MB")
    if t == "gather":
        return f"{d['scene']:>14} gathered {d['polygons']} polygons in {d['seconds']:.1f} s"
    if t == "headtohead":
        parts = [f"{e['method']}{e['rays']}{'u' if e['allocation'] == 'uncertainty' else ''} "
                 + "/".join(f"{x:.2f}" for x in e["seconds"]) for e in d["entries"]]
        return f"{d['scene']:>14} head-to-head ({d['status']}): " + ", ".join(parts) + " s"
    if t == "image":
        return f"{d['scene']:>14} keeps the image of {_setting(d)} for the comparison picture"
    if t == "scaling":
        sec = d.get("seconds", {}).get("total")
        return f"  scaling {d['polygons']:>7} polygons: {d['status']}" + (
            f", {sec:.1f} s" if sec is not None else "")
    return json.dumps(d)[:200]


def source_info():
    """Which code was measured: the commit, and the core / operators files modified in the
    work tree (uncommitted work of others is measured too when there is any)."""
    info = {"commit": os.environ.get("BENCH_COMMIT")}
    try:
        info["commit"] = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"],
                                        capture_output=True, text=True,
                                        check=True).stdout.strip()
        st = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "core",
                             "operators"], capture_output=True, text=True, check=True).stdout
        info["modified"] = [x[3:] for x in st.splitlines() if x.strip()]
    except (OSError, subprocess.CalledProcessError):
        pass
    return info


def machine_info():
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "cpu_count": os.cpu_count()}
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                info["memory_gb"] = round(int(line.split()[1]) / 2 ** 20, 1)
                break
    except OSError:
        pass
    info["hostname"] = platform.node()
    try:
        import numpy
        info["numpy"] = numpy.__version__
    except ImportError:
        pass
    return info


def run_scaling(run, args, d_sc, scaling):
    """The global pass on procedural rooms of growing size, each in its own process."""
    print(f"scaling: {d_sc - time.time():.0f} s of budget", flush=True)
    for i, n in enumerate(args.scaling_sizes):
        left = d_sc - time.time()
        done = [x for x in scaling if x["status"] == "ok"]
        pred = None
        if done:
            n0, t0 = done[-1]["polygons"], done[-1]["seconds"]["total"]
            pred = t0 * (n * math.log(n)) / (n0 * math.log(n0))
        if left < 5 or (pred is not None and pred > left):
            scaling.append({"scene": f"procedural room {n}", "polygons": n, "status": (
                f"skipped: predicted {pred:.0f} s (n log n from the previous size), "
                if pred is not None else "skipped: ") + f"{max(left, 0):.0f} s left in the "
                "scaling budget"})
            print(f"    scaling {n:>7} polygons: {scaling[-1]['status']}", flush=True)
            continue
        # Each size may use the rest of the block; a size that does not finish ends the table.
        lines, st = run.worker("scaling", d_sc, size=n)
        got = [x for x in lines if x["type"] == "scaling"]
        if not got:
            got = [{"scene": f"procedural room {n}", "polygons": n,
                    "status": f"error: {st or 'no result'}"}]
        for x in got:
            scaling.append({k: v for k, v in x.items() if k not in ("type", "time")})
        if got[-1]["status"] != "ok":
            for m in args.scaling_sizes[i + 1:]:
                scaling.append({"scene": f"procedural room {m}", "polygons": m,
                                "status": "skipped: a smaller size did not finish"})
            break


def run_benchmark(args):
    t0 = time.time()
    budget = args.budget_minutes * 60.0
    end = t0 + budget
    run = Run(args)
    machine = machine_info()
    machine["load_average_start"] = list(os.getloadavg())
    print(f"benchmark: {', '.join(args.scenes)}; budget {args.budget_minutes:g} min; "
          f"load average {machine['load_average_start']}; work folder {run.work}", flush=True)
    records, globals_, scaling, gathers, problems, details = [], {}, [], {}, [], []
    head = {}                                         # scene -> its head-to-head timing
    pictures = {}                                     # scene -> the kept image's setting
    # The scaling table runs before the last scene, so the last (classroom: the slowest and
    # least predictable) gets whatever the others left.
    blocks = list(args.scenes)
    if args.scaling:
        blocks.insert(len(blocks) - 1 if len(blocks) > 1 else len(blocks), "scaling")

    def block_deadline(name):
        i = blocks.index(name)
        w = [WEIGHTS.get(b, 1.0) for b in blocks[i:]]
        return time.time() + max(end - time.time(), 0.0) * w[0] / sum(w)

    for name in blocks:
        if name == "scaling":
            run_scaling(run, args, block_deadline("scaling"), scaling)
            continue
        d_scene = block_deadline(name)
        block = d_scene - time.time()
        print(f"{name}: {block:.0f} s of budget", flush=True)
        lines, st = run.worker("gather", d_scene, scene=name)
        g = next((x for x in lines if x["type"] == "gather"), None)
        if g is None:
            problems.append(f"{name}: gathering failed ({st}); see the worker log")
            globals_[name] = {"scene": name, "status": f"error: gathering failed ({st})"}
            for spp in args.spp:
                records.append(record(name, "cycles", spp=spp, status="not run: gather failed"))
            for m in args.methods:
                for r in ([None] if m in "AB" else args.rays):
                    records.append(record(name, "radiosity", method=m, rays=r,
                                          status="not run: gather failed"))
            continue
        gathers[name] = g
        machine.setdefault("bpy", g.get("bpy_version"))
        d_cycles = time.time() + args.cycles_share * (d_scene - time.time())
        lines, st = run.worker("cycles", d_cycles, scene=name, spp=args.spp)
        recs = [x for x in lines if x["type"] == "record"]
        details += [_detail(x) for x in recs]
        got = {r["spp"] for r in recs}
        for spp in args.spp:
            if spp not in got:
                recs.append(dict(record(name, "cycles", spp=spp, width=g["width"],
                                        height=g["height"],
                                        status=f"not run: {st or 'Cycles worker ended early'}"),
                                 type="record"))
        records += [_clean(r) for r in recs]
        lines, st = run.worker("radiosity", d_scene, scene=name, methods=args.methods,
                               rays=args.rays, solve_share=args.solve_share,
                               **({"keep_images": "1"} if args.keep_images else {}))
        gl = next((x for x in lines if x["type"] == "global"), None)
        if gl is None:
            gl = {"scene": name, "status": f"error: {st or 'no global-pass result'}",
                  "polygons": g["polygons"]}
        gl = {k: v for k, v in gl.items() if k not in ("type", "time")}
        globals_[name] = gl
        if gl["status"] != "ok":
            problems.append(f"{name}: global pass: {gl['status']}")
        head.update({name: {k: v for k, v in x.items() if k not in ("type", "time")}
                     for x in lines if x["type"] == "headtohead"})
        kept = [x for x in lines if x["type"] == "image"]
        if kept:
            pictures[name] = {k: v for k, v in kept[-1].items() if k not in ("type", "time",
                                                                             "load")}
        for x in lines:
            if x["type"] == "agreement":
                gl["a_vs_f"] = {k: v for k, v in x.items() if k not in ("type", "time", "scene",
                                                                        "load")}
        recs = [x for x in lines if x["type"] == "record"]
        for x in recs:
            details.append(_detail(x))
            if x["status"].startswith("error") and x.get("traceback"):
                problems.append(f"{name} {x['method']}{x['rays'] or ''}: {x['status']}")
        have = {(r["method"], r["rays"]) for r in recs}
        for m in args.methods:
            for r in ([None] if m in "AB" else args.rays):
                if (m, r) not in have:
                    why = ("global pass " + gl["status"]) if gl["status"] != "ok" else \
                        (st or "worker ended early")
                    recs.append(record(name, "radiosity", method=m, rays=r, width=g["width"],
                                       height=g["height"], status=f"not run: {why}"))
        records += [_clean(r) for r in recs]

    problems += [f"scaling, procedural room of {x['polygons']} polygons: {x['status']}"
                 for x in scaling if not x["status"].startswith(("ok", "skipped"))]
    machine["load_average_end"] = list(os.getloadavg())
    wall = time.time() - t0
    result = {
        "machine": machine,
        "date": datetime.datetime.now(datetime.timezone.utc).astimezone().isoformat(
            timespec="seconds"),
        "command": " ".join(["python", "bench/run.py"] + _measuring_args(sys.argv[1:])),
        "source": source_info(),
        "wall_seconds": wall,
        "budget_seconds": budget,
        "cycles_seed": CYCLES_SEED,
        "records": records,
        "head_to_head": [head[s] for s in args.scenes if s in head],
        "pictures": [pictures[s] for s in args.scenes if s in pictures],
        "global_pass": [globals_[s] for s in args.scenes if s in globals_],
        "scaling": scaling,
        "gather": [{k: v for k, v in gathers[s].items() if k not in ("type", "time")}
                   for s in args.scenes if s in gathers],
        "problems": problems,
        "record_details": details,
    }
    result["speedup"] = speedups(result)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "latest.json").write_text(json.dumps(result, indent=1) + "\n")
    write_reports(result, out_dir, update_readme=not args.no_readme and not args.quick,
                  images=run.work)
    run.log.close()
    if args.keep_images:
        dst = Path(args.keep_images)
        dst.mkdir(parents=True, exist_ok=True)
        for f in run.work.iterdir():
            shutil.copy2(f, dst / f.name)
        print(f"images and worker log copied to {dst}")
    else:
        shutil.rmtree(run.work, ignore_errors=True)
    print(f"done in {wall / 60:.1f} min; wrote {out_dir / 'latest.json'}, latest.md, "
          f"error_vs_time.png, the comparison pictures"
          + ("" if args.no_readme or args.quick else ", bench/README.md and README.md"))
    for p in problems:
        print("PROBLEM: " + p)
    return 0


def _measuring_args(argv):
    """The command-line options that change what is measured (not where it is written)."""
    out, skip = [], False
    for x in argv:
        if skip:
            skip = False
            continue
        if x in ("--out", "--keep-images"):
            skip = True
            continue
        if x == "--no-readme" or x.startswith(("--out=", "--keep-images=")):
            continue
        out.append(x)
    return out


def _detail(x):
    """What a record line says beyond the record: the load average when it ended, the local
    pass's own statistics (camera / shading seconds, shading points, links per pixel ...)."""
    d = {k: x.get(k) for k in ("scene", "renderer", "method", "rays", "spp", "status")}
    d["load"] = x.get("load")
    d["bias"] = x.get("bias")            # score.py's mean(img) / mean(ref) - 1
    d.update(x.get("render_stats") or {})
    return d


def _clean(r):
    return {k: r.get(k) for k in RECORD_KEYS}


# ================================================================================ report
def speedups(result):
    """Per scene: speed-up at equal rrmse_4x4 against Cycles, t_C(e) = t_ref (e_ref / e)^2,
    t_ref / e_ref from the most-sampled Cycles run (256 spp when it ran)."""
    out = []
    for scene in dict.fromkeys(r["scene"] for r in result["records"]):
        rs = [r for r in result["records"] if r["scene"] == scene and r["status"] == "ok"]
        cyc = [r for r in rs if r["renderer"] == "cycles" and r["rrmse_4x4"]]
        rad = [r for r in rs if r["renderer"] == "radiosity" and r["rrmse_4x4"] is not None]
        row = {"scene": scene, "cycles_spp": None, "cycles_seconds": None,
               "cycles_rrmse_4x4": None, "best": None, "most_accurate": None,
               "reaches_2_percent": None, "min_rrmse_4x4": None}
        if rad:
            best_e = min(rad, key=lambda r: r["rrmse_4x4"])
            row["min_rrmse_4x4"] = best_e["rrmse_4x4"]
            row["reaches_2_percent"] = best_e["rrmse_4x4"] <= 0.02
        if cyc and rad:
            c = max(cyc, key=lambda r: r["spp"])
            row.update(cycles_spp=c["spp"], cycles_seconds=c["seconds_total"],
                       cycles_rrmse_4x4=c["rrmse_4x4"])

            def su(r):
                t_c = c["seconds_total"] * (c["rrmse_4x4"] / r["rrmse_4x4"]) ** 2
                return {"method": r["method"], "rays": r["rays"],
                        "allocation": r.get("allocation"), "rrmse_4x4": r["rrmse_4x4"],
                        "seconds_total": r["seconds_total"], "cycles_seconds_at_e": t_c,
                        "speedup": t_c / r["seconds_total"]}
            row["best"] = max((su(r) for r in rad), key=lambda s: s["speedup"])
            row["most_accurate"] = su(min(rad, key=lambda r: r["rrmse_4x4"]))
            row["all"] = [su(r) for r in rad]
        out.append(row)
    return out


def f_against_c(result):
    """Per scene and C setting that ran: the fastest E or F setting (local pass seconds) whose
    rrmse_4x4 is no higher than C's (``match``), and the fastest whose measured noise_4x4 is no
    higher than C's (``match_noise``, when C's noise was measured), with the ratios of C's
    seconds to theirs (local pass, and global + local). Issue 5's goal: F at least 3x faster
    than C at equal or lower error.

    At equal noise both sides rendered twice (two seeds, the same work), and each side's time
    is the faster of its two renders (:func:`fastest_local`): on a shared machine a render can
    only be slowed down, and a short one by a larger share."""
    out = []
    ok = [r for r in result["records"] if r["renderer"] == "radiosity" and r["status"] == "ok"
          and r["rrmse_4x4"] is not None]

    def match(c, f, key, timing=lambda r: r["seconds_local"]):
        cl, fl = timing(c), timing(f)
        glob = c["seconds_total"] - c["seconds_local"]          # the same solution for both
        return {"method": f["method"], "rays": f["rays"], "allocation": f.get("allocation"),
                key: f[key], "seconds_local": fl, "seconds_total": glob + fl,
                "c_seconds_local": cl,
                "ratio_local": cl / fl, "ratio_total": (glob + cl) / (glob + fl)}
    for c in ok:
        if c["method"] != "C":
            continue
        same = [r for r in ok if r["scene"] == c["scene"] and r["method"] in ("E", "F")]
        good = [r for r in same if r["rrmse_4x4"] <= c["rrmse_4x4"]]
        row = {"scene": c["scene"], "c_rays": c["rays"], "c_rrmse_4x4": c["rrmse_4x4"],
               "c_noise_4x4": c.get("noise_4x4"),
               "c_seconds_local": c["seconds_local"], "c_seconds_total": c["seconds_total"],
               "match": None, "match_noise": None}
        if good:
            row["match"] = match(c, min(good, key=lambda r: r["seconds_local"]), "rrmse_4x4")
        elif same:
            row["closest"] = min(same, key=lambda r: r["rrmse_4x4"])["rrmse_4x4"]
        if c.get("noise_4x4") is not None:
            noisy = [r for r in same if r.get("noise_4x4") is not None]
            quiet = [r for r in noisy if r["noise_4x4"] <= c["noise_4x4"]]
            if quiet:
                row["match_noise"] = match(c, min(quiet, key=fastest_local), "noise_4x4",
                                           fastest_local)
                h2h = _head_to_head_match(result, c, quiet, match)
                if h2h:
                    row["match_noise"] = h2h
            elif noisy:
                row["closest_noise"] = min(r["noise_4x4"] for r in noisy)
        out.append(row)
    return out


def _head_to_head_match(result, c, quiet, match):
    """The match at equal noise from the scene's head-to-head timing (:func:`head_to_head`),
    if it ran for this C: each side timed by the fastest of all its renders (its first two and
    the alternated rounds), the fastest F of the head-to-head the match. None otherwise."""
    h = next((x for x in result.get("head_to_head", []) if x.get("scene") == c["scene"]
              and x.get("status") == "ok"), None)
    if h is None or not h["entries"]:
        return None
    first = h["entries"][0]
    if (first["method"], first["rays"]) != ("C", c["rays"]):
        return None

    def key(r):
        return (r["method"], r["rays"], r.get("allocation") or "contribution")
    secs = {key(e): e["seconds"] for e in h["entries"]}
    best = None
    for f in quiet:
        if key(f) in secs and secs[key(f)]:
            t = min(secs[key(f)] + [fastest_local(f)])
            if best is None or t < best[0]:
                best = (t, f)
    if best is None:
        return None
    tc = min(secs[key(c)] + [fastest_local(c)])
    m = match(c, best[1], "noise_4x4", lambda r: tc if r is c else best[0])
    m["head_to_head_rounds"] = len(secs[key(c)])
    return m


def fastest_local(r):
    """A record's local-pass seconds: the faster of its two renders where it rendered twice
    (for its noise), else its one."""
    rep = r.get("seconds_local_repeat")
    return r["seconds_local"] if rep is None else min(r["seconds_local"], rep)


def _f(x, fmt="{:.2f}", none="–"):
    return none if x is None else fmt.format(x)


def _pct(x):
    return "–" if x is None else f"{100 * x:.2f} %"


def markdown(result, plot_name="error_vs_time.png", plot_rel=None):
    m = result["machine"]
    L0, L1 = m.get("load_average_start"), m.get("load_average_end")
    loads = [x for r in result.get("global_pass", []) for x in [r.get("load")] if x]
    md = []
    md.append(f"Measured {result['date']} on {m.get('cpu', '?')} ({m.get('cpu_count')} cores, "
              f"{m.get('memory_gb', '?')} GB), {m.get('platform')}, Python {m.get('python')}, "
              f"numpy {m.get('numpy')}, Cycles from bpy {m.get('bpy')}. "
              f"Whole run: {result['wall_seconds'] / 60:.1f} min (budget "
              f"{result['budget_seconds'] / 60:.0f} min). Code: commit "
              f"{(result.get('source') or {}).get('commit') or '?'}"
              + (f" with uncommitted changes to {', '.join(result['source']['modified'])}"
                 if (result.get('source') or {}).get('modified') else "") + ".")
    md.append("")
    md.append(f"**Load average** (1/5/15 min) at the start {_load(L0)}, at the end {_load(L1)}"
              + (f", after each global pass {', '.join(f'{x[0]:.1f}' for x in loads)}"
                 if loads else "")
              + f" on {m.get('cpu_count')} cores: the machine was shared, so timings are noisy "
              "(Cycles' own vary by up to 1.5x between runs).")
    md.append("")
    md.append(f"Regenerate: `make bench` (= `{result['command']}` in the venv; "
              "`make bench PYTHON=python3.13` for Blender 5.3); `make bench BENCH_ARGS=--quick` "
              "for a short try on one scene. See `bench/run.py --help`.")
    md.append("")
    # ---- summary
    md.append("### Speed-up at equal error (rrmse_4x4) and the 2 % goal")
    md.append("")
    md.append("t_Cycles(e) = t_ref · (e_ref / e)², from the most-sampled Cycles run of the same "
              "run; speed-up = t_Cycles(e) / (global + local seconds) of the product's setting. "
              "Goal: ≥ 30× on every scene, and some setting with rrmse_4x4 ≤ 2 %.")
    md.append("")
    md.append("| scene | Cycles ref (spp, s, rrmse_4x4) | best speed-up (setting, rrmse_4x4, s) "
              "| most accurate setting (rrmse_4x4, s, speed-up) | ≤ 2 %? |")
    md.append("|---|---|---|---|---|")
    for s in result["speedup"]:
        ref = "–" if s["cycles_spp"] is None else \
            f"{s['cycles_spp']} spp, {s['cycles_seconds']:.1f} s, {_pct(s['cycles_rrmse_4x4'])}"
        b, a = s.get("best"), s.get("most_accurate")
        bs = "–" if not b else (f"**{_x(b['speedup'])}** ({_setting(b)}, "
                                f"{_pct(b['rrmse_4x4'])}, {b['seconds_total']:.1f} s)")
        acc = "–" if not a else (f"{_setting(a)}: {_pct(a['rrmse_4x4'])}, "
                                 f"{a['seconds_total']:.1f} s, {_x(a['speedup'])}")
        if a is None and s.get("min_rrmse_4x4") is not None:
            acc = _pct(s["min_rrmse_4x4"])
        reach = "–" if s["reaches_2_percent"] is None else (
            "yes" if s["reaches_2_percent"] else f"no (best {_pct(s['min_rrmse_4x4'])})")
        md.append(f"| {s['scene']} | {ref} | {bs} | {acc} | {reach} |")
    md.append("")
    md.append(f"![error against time]({plot_rel or plot_name})")
    md.append("")
    # ---- F against C
    fc = f_against_c(result)
    md.append("### F (or E) against C at equal or lower error")
    md.append("")
    md.append("For each C setting that ran: the fastest E or F setting of the same scene whose "
              "rrmse_4x4 is no higher, and how many times faster it is (local pass; global + "
              "local); and the fastest whose noise is no higher (noise: the 4×4-block rms of "
              "two renders' difference over √2, from a second render with another seed, for "
              "the settings marked in `NOISE_SETTINGS` that take at most "
              f"{NOISE_MAX_SECONDS:g} s). E, F and C estimate the same value (tested), so "
              "equal noise is equal expected error; the rrmse_4x4 column compares single "
              "images whose errors are mostly the global pass's and tie near it. A `u` marks "
              "F with `ray_allocation='uncertainty'` (rays by contribution times a ray's "
              "standard deviation, over links and over points: `rays` is the mean per pixel) "
              "instead of the paper's allocation by contribution. At equal noise both sides "
              "rendered twice, and each side's local seconds are the faster of its two renders "
              "(C's in brackets; the shared machine only ever slows a render down); where the "
              f"head-to-head ran, C1 and the fewest-ray F of each allocation at ≤ its noise "
              f"rendered {HEAD_TO_HEAD_ROUNDS} more times, alternated, and each side's seconds "
              "are the fastest of all its renders. Goal of issue 5: at least 3×.")
    md.append("")
    if not fc:
        md.append("No C setting ran in this run (skipped by the budget: see the records).")
    else:
        md.append("| scene | C (rays per link, rrmse_4x4, noise, local s) | fastest E/F at ≤ "
                  "that error (setting, rrmse_4x4, local s) | faster: local / total | fastest "
                  "E/F at ≤ that noise (setting, noise, local s) | faster: local / total |")
        md.append("|---|---|---|---|---|---|")
        for r in fc:
            noise = "–" if r.get("c_noise_4x4") is None else _pct(r["c_noise_4x4"])
            cdesc = (f"C{r['c_rays']}, {_pct(r['c_rrmse_4x4'])}, {noise}, "
                     f"{r['c_seconds_local']:.1f} s")
            m = r["match"]
            if m:
                e_cells = (f"{_setting(m)}, {_pct(m['rrmse_4x4'])}, {m['seconds_local']:.1f} s"
                           f" | **{m['ratio_local']:.1f}×** / {m['ratio_total']:.1f}×")
            else:
                e_cells = f"none as accurate (closest {_pct(r.get('closest'))}) | –"
            n = r.get("match_noise")
            if n:
                n_cells = (f"{_setting(n)}, {_pct(n['noise_4x4'])}, {n['seconds_local']:.1f} s"
                           f" (C: {n['c_seconds_local']:.1f} s"
                           + (f"; head-to-head, {n['head_to_head_rounds']} more alternated "
                              "renders each" if n.get("head_to_head_rounds") else "")
                           + f") | **{n['ratio_local']:.1f}×** / {n['ratio_total']:.1f}×")
            elif r.get("c_noise_4x4") is None:
                n_cells = "– (C's noise not measured) | –"
            else:
                n_cells = (f"none as quiet (quietest {_pct(r.get('closest_noise'))}) | –")
            md.append(f"| {r['scene']} | {cdesc} | {e_cells} | {n_cells} |")
    md.append("")
    # ---- records
    md.append("### Local pass and Cycles: seconds and errors")
    md.append("")
    md.append("Radiosity: default solver settings; local pass with 4 camera samples per pixel "
              "(edge pixels 256); A and B cast no rays (`rays` –). Cycles: CPU, no denoising, no "
              f"adaptive sampling, seed {result.get('cycles_seed')}, box filter 1 px, "
              "diffuse-only light paths as stored in the .blend. Errors as "
              "`../shared/tools/score.py`: rrmse, rrmse over 4×4 blocks, p99 of the relative "
              "error; noise as above, where measured. Method `F (u)`: F with "
              "`ray_allocation='uncertainty'`.")
    md.append("")
    md.append("| scene | renderer | method | rays | spp | global s | local s | total s | "
              "shadow rays/px | rrmse | rrmse_4x4 | noise | p99 | status |")
    md.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in result["records"]:
        md.append("| " + " | ".join([
            r["scene"], r["renderer"],
            (r["method"] or "–") + (" (u)" if r.get("allocation") == "uncertainty" else ""),
            _f(r["rays"], "{}"),
            _f(r["spp"], "{}"), _f(r["seconds_global"], "{:.1f}"), _f(r["seconds_local"]),
            _f(r["seconds_total"]), _f(r["shadow_rays_per_pixel"], "{:.1f}"), _pct(r["rrmse"]),
            _pct(r["rrmse_4x4"]), _pct(r.get("noise_4x4")), _f(r["p99"], "{:.3f}"),
            r["status"]]) + " |")
    md.append("")
    # ---- global pass
    md.append("### Global pass")
    md.append("")
    md.append("| scene | polygons | elements | links (cluster–cluster / cluster–surface / "
              "surface–surface / lamp / sky) | fully visible | rays | seconds (hierarchy / "
              "refine / solve / total) | peak MB | iterations | status |")
    md.append("|---|---|---|---|---|---|---|---|---|---|")
    for g in result.get("global_pass", []):
        lk = g.get("links_by_kind") or {}
        links = "–" if not lk else (f"{g.get('links')} ({lk.get('cluster-cluster')} / "
                                    f"{lk.get('cluster-surface')} / {lk.get('surface-surface')} / "
                                    f"{lk.get('lamp')} / {lk.get('sky')})")
        sec = g.get("seconds") or {}
        secs = " / ".join(_f(sec.get(k), "{:.1f}") for k in ("hierarchy", "refine", "solve",
                                                              "total"))
        peak = g.get("peak_memory_mb") or {}
        md.append(f"| {g['scene']} | {_f(g.get('polygons'), '{:,}')} | "
                  f"{_f(g.get('elements'), '{:,}')} | {links} | "
                  f"{_pct(g.get('fully_visible_share'))} | {_f(g.get('rays'), '{:,}')} | {secs} | "
                  f"{_f(max(peak.values()) if peak else None, '{:.0f}')} | "
                  f"{_f(g.get('iterations'), '{}')} | {g['status']} |")
    md.append("")
    # ---- link audit
    md.append("### Link audit (before any rescaling)")
    md.append("")
    md.append("`bench/audit_links.py` on each solution above: 300 leaves sampled by area and 300 "
              "by the camera's view importance, 1,024 cosine rays from points on each, every "
              "hit attributed to the links of the leaf's chain whose source holds it. Row / "
              "covered: a leaf's summed stored F V over the share of its hemisphere the rays "
              "find covered; uncovered / doubly covered: shares of the rays whose hit lies in no "
              "/ two or more links' sources; per kind: summed stored F V over the rays' "
              "estimate (the spread: the geometric standard deviation of that ratio over leaves "
              "with at least 32 hits); light: the same with each link's F V times its source's "
              "radiosity against the radiosity of the leaves the rays hit (V is the share of "
              "the source's light that gets through, so a source lit unevenly can agree in "
              "light and not in F V). Row correction: the share of leaves whose row the "
              "solver's normalisation scales by more than 5 % (or would, where it is off), and "
              "the largest factor.")
    md.append("")
    audits = {g["scene"]: g["audit"] for g in result.get("global_pass", [])
              if isinstance(g.get("audit"), dict) and "by_area" in g["audit"]}
    if audits:
        sys.path.insert(0, str(REPO / "bench"))
        from audit_links import table as audit_table
        md.append(audit_table(audits))
        md.append("")
        md.append("| scene | row correction > 5 % | largest | applied |")
        md.append("|---|---|---|---|")
        for g in result.get("global_pass", []):
            rc = g.get("row_correction") or {}
            if rc:
                md.append(f"| {g['scene']} | {_pct(rc.get('share_over_5pct'))} | "
                          f"{_f(rc.get('max'), '{:.2f}')} | {rc.get('applied')} |")
    else:
        md.append("No audit in this run.")
    md.append("")
    agreements = [(g["scene"], g["a_vs_f"]) for g in result.get("global_pass", [])
                  if g.get("a_vs_f")]
    md.append(f"### Method A against F{AGREEMENT_RAYS} per polygon")
    md.append("")
    md.append(f"The mean radiance of every polygon whose pixel centres number at least "
              f"{AGREEMENT_MIN_PIXELS}, in A's image (the solution's stored radiosity) over F's "
              "(the local pass's gather through the same links): where a leaf's links are "
              "short, F shows it and A does not. Goal: within 2 % on every such polygon.")
    md.append("")
    md.append("| scene | polygons | within 2 % | mean abs. difference | worst (polygon, object, "
              "pixels) |")
    md.append("|---|---|---|---|---|")
    for scene, x in agreements:
        if not x.get("polygons"):
            md.append(f"| {scene} | 0 | – | – | – |")
            continue
        md.append(f"| {scene} | {x['polygons']} | {_pct(x['within_2pct'])} | "
                  f"{_pct(x['mean_abs'])} | {x['worst']:+.1%} ({x['worst_polygon']}, "
                  f"{x['worst_object']}, {x['worst_pixels']}) |")
    md.append("")
    # ---- scaling
    md.append("### Global pass scaling: time and peak memory against polygons")
    md.append("")
    md.append("Procedural rooms (`bench/run.py: procedural_room`: a closed 12 × 12 × 3 m room, a "
              "ceiling panel, a grid of boxes of random size), default solver settings, each in "
              "its own process (peak = the process's maximum resident set, Python and numpy "
              "included); the classroom row is the scene above. Goal of the global-pass issue: "
              "the classroom in ≤ 60 s and ≤ 4 GiB, cost growing like n log n.")
    md.append("")
    md.append("| scene | polygons | elements | links | rays | seconds | peak MB | status |")
    md.append("|---|---|---|---|---|---|---|---|")
    rows = list(result.get("scaling", []))
    rows += [g for g in result.get("global_pass", []) if g["scene"] == "classroom"]
    for g in rows:
        sec = (g.get("seconds") or {}).get("total")
        pk = g.get("peak_memory_mb")
        pk = max(pk.values()) if isinstance(pk, dict) and pk else pk
        md.append(f"| {g['scene']} | {_f(g.get('polygons'), '{:,}')} | "
                  f"{_f(g.get('elements'), '{:,}')} | {_f(g.get('links'), '{:,}')} | "
                  f"{_f(g.get('rays'), '{:,}')} | {_f(sec, '{:.1f}')} | {_f(pk, '{:.0f}')} | "
                  f"{g['status']} |")
    md.append("")
    if result.get("problems"):
        md.append("### Problems in this run")
        md.append("")
        for p in result["problems"]:
            md.append(f"- {p}")
        md.append("")
    return "\n".join(md)


def _x(v):
    """A speed-up with two significant digits: 0.0031×, 0.24×, 3.1×, 45×."""
    return f"{v:.2g}×" if v < 100 else f"{v:.0f}×"


def _setting(s):
    """F16, C1, B; F16u for ray_allocation 'uncertainty'."""
    return s["method"] + ("" if s["rays"] is None else f"{s['rays']}") + \
        ("u" if s.get("allocation") == "uncertainty" else "")


def _load(x):
    return "?" if not x else " / ".join(f"{v:.1f}" for v in x)


def plot(result, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scenes = list(dict.fromkeys(r["scene"] for r in result["records"]))
    if not scenes:
        return
    fig, axes = plt.subplots(2, len(scenes), figsize=(4.2 * len(scenes), 7.2), squeeze=False)
    colours = dict(zip(METHODS + ("Fu",), ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728",
                                           "#9467bd", "#8c564b", "#e377c2")))
    sp = {s["scene"]: s for s in result.get("speedup", [])}
    for j, scene in enumerate(scenes):
        rs = [r for r in result["records"] if r["scene"] == scene and r["status"] == "ok"]
        for i, key in enumerate(("rrmse", "rrmse_4x4")):
            ax = axes[i, j]
            for m in METHODS + ("Fu",):
                unc = m == "Fu"
                pts = sorted((r["rays"] or 0, r["seconds_total"], r[key]) for r in rs
                             if r["renderer"] == "radiosity" and r["method"] == m[0]
                             and (r.get("allocation") == "uncertainty") == unc)
                if not pts:
                    continue
                name = "F (u)" if unc else m
                label = m if m in "AB" else f"{name} ({'/'.join(str(p[0]) for p in pts)} rays)"
                ax.plot([p[1] for p in pts], [p[2] for p in pts], "o--" if unc else "o-",
                        color=colours[m], label=label, ms=4, lw=1.2)
                if j == 0 or i == 1:
                    for p in pts:
                        if p[0]:
                            ax.annotate(str(p[0]), (p[1], p[2]), fontsize=5.5, color=colours[m],
                                        xytext=(3, 2), textcoords="offset points")
            cyc = sorted((r["spp"], r["seconds_total"], r[key]) for r in rs
                         if r["renderer"] == "cycles")
            if cyc:
                ax.plot([p[1] for p in cyc], [p[2] for p in cyc], "s-", color="black",
                        label=f"Cycles ({'/'.join(str(p[0]) for p in cyc)} spp)", ms=5, lw=1.5)
                for p in cyc:
                    ax.annotate(str(p[0]), (p[1], p[2]), fontsize=5.5, xytext=(3, -7),
                                textcoords="offset points")
                t_ref, e_ref = cyc[-1][1], cyc[-1][2]
                import numpy as np
                e = np.geomspace(0.002, 2.0, 60)
                ax.plot(t_ref * (e_ref / e) ** 2, e, ":", color="grey", lw=1,
                        label="Cycles extrapolated, e ∝ 1/√t")
            ax.axhline(0.02, color="green", lw=0.8, ls="--", label="2 %")
            ax.set_xscale("log")
            ax.set_yscale("log")
            xs = [r["seconds_total"] for r in rs]
            ys = [r[key] for r in rs]
            if xs:
                ax.set_xlim(min(xs) / 2, max(xs) * 2)
                ax.set_ylim(min(min(ys), 0.02) / 1.5, max(ys) * 1.5)
            ax.grid(True, which="both", lw=0.3, alpha=0.5)
            title = scene if i == 0 else f"{scene}: 4×4-block error"
            s = sp.get(scene)
            if i == 1 and s and s.get("best"):
                title += f"\nbest speed-up {_x(s['best']['speedup'])} ({_setting(s['best'])})"
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("seconds (global + local / Cycles render)", fontsize=8)
            ax.set_ylabel(key, fontsize=8)
            ax.tick_params(labelsize=7)
            if j == 0 and i == 0:
                ax.legend(fontsize=6.5, loc="best")
    fig.suptitle(f"Error against time ({result['date'][:16]}, load "
                 f"{_load(result['machine'].get('load_average_start'))})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_reports(result, out_dir: Path, update_readme: bool, images=None):
    """The plot, latest.md, and with ``update_readme`` the generated sections of bench/README.md
    (the full report) and README.md (the short table and the pictures). ``images``: the work
    folder of a run, whose kept product images and references become ``compare_<scene>.png``
    (None, as with ``--report-only``: the pictures already in ``out_dir`` stay)."""
    png = out_dir / "error_vs_time.png"
    try:
        plot(result, png)
    except ImportError as e:
        print(f"no plot: {e} (pip install -r requirements/bench-py3XX.txt)")
    if images is not None:
        write_comparisons(result, Path(images), out_dir)
    (out_dir / "latest.md").write_text(markdown(result) + "\n")
    if update_readme:
        report = markdown(result, plot_rel=os.path.relpath(png, BENCH_README.parent))
        replace_sections({
            BENCH_README: [(MARK_START, MARK_END, report)],
            README: [(PICTURE_START, PICTURE_END, readme_pictures(result, out_dir)),
                     (RESULTS_START, RESULTS_END, readme_results(result))]})


def replace_sections(files):
    """Rewrite the text between each (start, end) marker pair of each file ({path: [(start,
    end, text), ...]}). A marker counts only on a line of its own (prose may quote it). Every
    file and marker is checked before any file is written."""
    def span(text, start, end):
        lines = text.splitlines(keepends=True)
        offsets = [0]
        for x in lines:
            offsets.append(offsets[-1] + len(x))
        a = next((i for i, x in enumerate(lines) if x.strip() == start), None)
        b = next((i for i, x in enumerate(lines) if x.strip() == end and a is not None
                  and i > a), None)
        return None if b is None else (offsets[a + 1], offsets[b])

    texts = {}
    for path, parts in files.items():
        text = path.read_text()
        for start, end, _ in parts:
            if span(text, start, end) is None:
                raise SystemExit(f"{path} has no {start} ... {end} section (each marker on a "
                                 "line of its own)")
        texts[path] = text
    for path, parts in files.items():
        text = texts[path]
        for start, end, section in parts:
            a, b = span(text, start, end)
            text = text[:a] + section.rstrip("\n") + "\n" + text[b:]
        path.write_text(text)


def readme_results(result):
    """README.md's short table: per scene the product's most accurate setting (lowest
    rrmse_4x4), its error and seconds (global + local), and Cycles' seconds at that error
    (:func:`speedups`), then which code and machine, and a link to the full report."""
    m = result.get("machine", {})
    rows = result.get("speedup") or speedups(result)
    spp = sorted({s["cycles_spp"] for s in rows if s.get("cycles_spp")})
    md = ["| scene | best setting | rrmse_4x4 | seconds (global + local) | Cycles' seconds at "
          "that error |", "|---|---|---|---|---|"]
    for s in rows:
        a = s.get("most_accurate")
        if a:
            md.append(f"| {s['scene']} | {_setting(a)} | {_pct(a['rrmse_4x4'])} | "
                      f"{_f(a.get('seconds_total'), '{:.1f}')} | "
                      f"{_f(a.get('cycles_seconds_at_e'), '{:.1f}')} |")
        else:
            md.append(f"| {s['scene']} | – | {_pct(s.get('min_rrmse_4x4'))} | – | – |")
    md.append("")
    # (the commit measured is named in bench/README.md's report: the README names none)
    md.append(f"Setting: method and rays per point, `u` for *Ray Allocation: Uncertainty*. "
              f"Cycles' seconds at the product's error e: t · (e_ref / e)² from its "
              f"{'/'.join(map(str, spp)) or '?'}-sample render (time t, error e_ref) in the same "
              f"run, on {m.get('cpu', '?')} ({m.get('cpu_count', '?')} cores), "
              f"Cycles from bpy {m.get('bpy', '?')}. Full report, with the code measured: "
              f"[bench/README.md]({os.path.relpath(BENCH_README, README.parent)}).")
    return "\n".join(md)


def readme_pictures(result, out_dir: Path):
    """README.md's pictures: ``compare_<scene>.png`` of this result's kept images, where the
    file exists (it is made by a run, not by ``--report-only``)."""
    md = []
    for p in result.get("pictures", []):
        f = out_dir / f"compare_{p['scene']}.png"
        if f.exists():
            md.append(f"![{p['scene']}: the product ({_setting(p)}, left) and the Cycles "
                      f"reference (right)]({os.path.relpath(f, README.parent)})")
    if not md:
        return ("*The pictures of the product beside the Cycles reference are made by "
                "`make bench`.*")
    return "\n".join(md)


def tone_map(img, exposure):
    """Display values in [0, 1]: the sRGB transfer function of clamp(img * exposure)."""
    import numpy as np
    x = np.clip(np.nan_to_num(np.asarray(img, np.float64) * exposure), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def comparison_picture(product, reference, path, left, right):
    """A PNG of two linear (H, W, 3) images side by side, labelled, with one tone mapping
    (:func:`tone_map`, the exposure from the reference: COMPARE_KEY at its
    COMPARE_PERCENTILE-th percentile of luminance)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    ref = np.asarray(reference, np.float64)[..., :3]
    level = np.percentile(ref.mean(axis=2), COMPARE_PERCENTILE)
    exposure = COMPARE_KEY / level if level > 0 else 1.0
    H, W = ref.shape[:2]
    k = max(1, math.ceil(COMPARE_MIN_WIDTH / (2 * W)))
    gap, label = 8, 30                                   # pixels
    canvas = np.ones((H * k, 2 * W * k + gap, 3))
    for i, img in enumerate((product, ref)):
        x = np.repeat(np.repeat(tone_map(np.asarray(img)[..., :3], exposure), k, 0), k, 1)
        canvas[:, i * (W * k + gap):i * (W * k + gap) + W * k] = x
    dpi = 100
    h_total = H * k + label
    fig = plt.figure(figsize=(canvas.shape[1] / dpi, h_total / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, H * k / h_total])
    ax.imshow(canvas, interpolation="nearest")
    ax.set_axis_off()
    for i, text in enumerate((left, right)):
        fig.text((i * (W * k + gap) + W * k / 2) / canvas.shape[1], 1 - label / 2 / h_total,
                 text, ha="center", va="center", fontsize=8.5)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def write_comparisons(result, work: Path, out_dir: Path):
    """``compare_<scene>.png`` in ``out_dir`` for each kept image of the run in ``work``."""
    import numpy as np
    for p in result.get("pictures", []):
        prod, ref = work / p["file"], work / f"REF_{p['scene']}.npy"
        if not (prod.exists() and ref.exists()):
            continue
        try:
            comparison_picture(np.load(prod), np.load(ref), out_dir / f"compare_{p['scene']}.png",
                               f"Radiosity {_setting(p)}: {p['seconds_total']:.1f} s, "
                               f"rrmse_4x4 {_pct(p['rrmse_4x4'])}",
                               f"Cycles reference (REF_{p['scene']}.exr)")
        except ImportError as e:
            print(f"no comparison picture: {e} (pip install -r requirements/bench-py3XX.txt)")
            return


# ================================================================================ main
def _csv(kind):
    return lambda s: [kind(x) for x in s.split(",") if x]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[1:8]))
    ap.add_argument("--quick", action="store_true",
                    help="cornell_box only, methods A/E/F at 4 and 16 rays, Cycles 16/64 spp, "
                         "scaling at 1k polygons; writes out/bench-quick/, not the READMEs")
    ap.add_argument("--scenes", type=_csv(str), default=list(SCENES))
    ap.add_argument("--methods", type=_csv(str), default=list(METHODS))
    ap.add_argument("--rays", type=_csv(int), default=list(RAYS))
    ap.add_argument("--spp", type=_csv(int), default=list(CYCLES_SPP), help="Cycles samples")
    ap.add_argument("--scaling-sizes", type=_csv(int), default=list(SCALING_SIZES))
    ap.add_argument("--no-scaling", dest="scaling", action="store_false")
    ap.add_argument("--budget-minutes", type=float, default=38.0)
    ap.add_argument("--cycles-share", type=float, default=0.7,
                    help="most of a scene's block Cycles may use")
    ap.add_argument("--solve-share", type=float, default=0.7,
                    help="most of the rest of a scene's block the global pass may use")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--no-readme", action="store_true",
                    help="leave README.md and bench/README.md alone")
    ap.add_argument("--keep-images", metavar="DIR", default=None,
                    help="copy the renders (Cycles EXR, radiosity .npy) here (the workers' log is "
                         "always out/bench-workers.log)")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite latest.md, the plot, bench/README.md and README.md's table "
                         "from latest.json (the comparison pictures stay as they are)")
    # worker mode (internal)
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--jsonl", help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        WORKERS[args.worker](args, Out(args.jsonl))
        return 0
    if args.report_only:
        res = json.loads((Path(args.out) / "latest.json").read_text())
        write_reports(res, Path(args.out), update_readme=not args.no_readme)
        return 0
    if args.quick:
        args.scenes = ["cornell_box"]
        args.methods = ["A", "E", "F"]
        args.rays = [4, 16]
        args.spp = [16, 64]
        args.scaling_sizes = [1000]
        if args.budget_minutes == 28.0:
            args.budget_minutes = 6.0
        if args.out == str(RESULTS):
            args.out = str(REPO / "out" / "bench-quick")
    bad = [s for s in args.scenes if not (SCENES_DIR / s / f"{s}.blend").is_file()]
    if bad:
        raise SystemExit(f"scene(s) not found under {SCENES_DIR}: {', '.join(bad)}")
    return run_benchmark(args)


if __name__ == "__main__":
    sys.exit(main())
