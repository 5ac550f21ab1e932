"""Large hard cases (issue 9): the classroom within a memory budget, a procedural 1M-triangle scene.

    .venv/py311/bin/python bench/bench_hard_cases.py                    # both cases
    .venv/py311/bin/python bench/bench_hard_cases.py --case million --budget-mb 2048
    .venv/py311/bin/python bench/bench_hard_cases.py --help

Cases
-----
* ``classroom`` -- ``../shared/scenes/classroom`` (104k triangles, a sun and a constant world):
  gathered by the extension's gatherer in a bpy subprocess (saved as a core scene), then solved
  with ``SolverSettings(memory_budget_mb=--budget-mb)`` and rendered (method F, ``--rays``) in a
  subprocess that does not import bpy. Reported: seconds per phase, elements, links, peak
  resident memory of the worker against the budget, the solver's warnings, the relative RMSE
  against ``REF_classroom.exr`` (``../shared/tools/score.py``), finiteness of the image.
* ``million`` -- a procedural closed room holding a grid of boxes, ``--triangles`` (default
  1,000,000) triangles as quads, a ceiling emitter; solved with the same budget. It either
  completes (reported like the classroom, plus a 64 x 64 render) or stops cleanly: the solver's
  own budget stop (a warning, refinement accepts what it has), ``--time-limit`` (a cancel event:
  ``Cancelled``), or this script's memory guard (below).

Memory: the machine is shared and has no swap, so a runaway never swaps -- it would be killed
by the kernel. Two guards keep it from getting there:

1. in the worker, a watchdog thread reads its own resident size (``/proc/self/statm``) every
   0.1 s and sets the core's cancel event when it exceeds ``--hard-limit-mb``: the core stops at
   its next check with ``Cancelled`` (a clean stop, reported as such);
2. the parent reads the worker's resident size too and kills it if it passes the hard limit by
   25 % (the core did not reach a cancel check in time) -- reported as "killed".

The hard limit defaults to the smaller of 2.5 x the budget and 60 % of MemAvailable at start;
a case does not start if MemAvailable is below its hard limit.

Results: one JSON object per case on stdout (lines starting with ``RESULT``) and in
``out/bench_hard_cases.json``.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OUT = REPO / "out"
PAGE = os.sysconf("SC_PAGE_SIZE")


# ------------------------------------------------------------------------------ memory helpers
def rss_mb(pid="self") -> float:
    """Resident set size of a process in MiB (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE / 2 ** 20
    except (OSError, IndexError, ValueError):
        return 0.0


def mem_available_mb() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def peak_rss_mb() -> float:
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from core.process_memory import peak_resident_mb
    return peak_resident_mb()


class Guard:
    """Cancel event for the core that is set by a time limit or by the resident size passing a
    limit (checked every 0.1 s by a daemon thread). ``reason`` says which."""

    def __init__(self, hard_limit_mb: float, time_limit_s: float):
        self.hard = hard_limit_mb
        self.t_end = time.time() + time_limit_s
        self.event = threading.Event()
        self.reason = ""
        self.peak = 0.0
        self._stop = False
        threading.Thread(target=self._watch, daemon=True).start()

    def _watch(self):
        while not self._stop:
            r = rss_mb()
            self.peak = max(self.peak, r)
            if not self.event.is_set():
                if r > self.hard:
                    self.reason = f"resident memory {r:.0f} MB passed the hard limit {self.hard:.0f} MB"
                    self.event.set()
                elif time.time() > self.t_end:
                    self.reason = "time limit"
                    self.event.set()
            time.sleep(0.1)

    def is_set(self):
        return self.event.is_set()

    def stop(self):
        self._stop = True


# ------------------------------------------------------------------------------ scenes
def million_scene(triangles: int, seed: int = 1):
    """A closed room (side growing with the box count) with a ceiling emitter and a grid of
    boxes of random size (5 outward quads each, no bottom). Quads count 2 triangles."""
    import numpy as np
    from core.scene import Scene
    from tools.scenes import box_faces
    rng = np.random.default_rng(seed)
    k = max(1, (triangles // 2 - 7) // 5)
    g = int(np.ceil(np.sqrt(k)))
    side = max(12.0, 0.5 * g)                      # about 0.5 m per box cell
    height = 3.0
    room = box_faces([0, 0, 0], [side, side, height], inward=True)
    c = side / 2
    light = np.array([[[c - 1, c - 1, height - 0.01], [c - 1, c + 1, height - 0.01],
                       [c + 1, c + 1, height - 0.01], [c + 1, c - 1, height - 0.01]]])
    cell = (side - 1.0) / g
    ij = np.stack(np.unravel_index(np.arange(k), (g, g)), 1)
    lo = np.zeros((k, 3))
    lo[:, :2] = 0.5 + ij * cell + rng.uniform(0.05, 0.25, (k, 2)) * cell
    hi = lo.copy()
    hi[:, :2] += rng.uniform(0.3, 0.65, (k, 2)) * cell
    hi[:, 2] = rng.uniform(0.2, 1.8, k)
    # The 5 faces of every box at once (vectorised box_faces without the bottom).
    x0, y0, z0 = lo.T
    x1, y1, z1 = hi.T
    def q(*pts):
        return np.stack([np.stack(p, 1) for p in pts], 1)
    faces = [
        q((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)),     # top
        q((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)),     # -y
        q((x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)),     # +y
        q((x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)),     # -x
        q((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)),     # +x
    ]
    boxes = np.stack(faces, 1).reshape(-1, 4, 3)
    verts = np.concatenate([room, light, boxes])
    n = len(verts)
    rho = np.full((n, 3), 0.7)
    rho[7:] = rng.uniform(0.2, 0.8, (n - 7, 3))
    em = np.zeros((n, 3))
    em[6] = 20.0
    from core.scene import Camera
    from tools.scenes import look_at
    cam = Camera(kind="PERSP", matrix_world=look_at([0.3, 0.3, 2.5], [c, c, 0.5]),
                 width=64, height=64, half_width=0.6, half_height=0.6)
    return Scene.from_polygons(verts, reflectance=rho, emission=em, camera=cam)


# ------------------------------------------------------------------------------ workers
def _extension_gather():
    name = "radiosity_bench_hard"
    if name not in sys.modules:
        pkg = types.ModuleType(name)
        pkg.__path__ = [str(REPO)]
        sys.modules[name] = pkg
    return importlib.import_module(f"{name}.operators.gather")


def worker_gather(args):
    """bpy: open the classroom, gather it, save the core scene."""
    import bpy
    gather = _extension_gather()
    blend = SHARED / "scenes" / "classroom" / "classroom.blend"
    t = time.perf_counter()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene, warnings = gather.gather_scene(bpy.context.evaluated_depsgraph_get(), bpy.context.scene)
    scene.save(args.scene_file)
    return {"seconds_gather": time.perf_counter() - t, "polygons": int(scene.n_polygons),
            "gather_warnings": list(warnings or [])[:10]}


def _score(img, case):
    ref_path = SHARED / "scenes" / case / f"REF_{case}.exr"
    tool = SHARED / "tools" / "score.py"
    if not (ref_path.is_file() and tool.is_file()):
        return {}
    spec = importlib.util.spec_from_file_location("shared_score", tool)
    score = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(score)
    try:
        ref = score.read_rgb(str(ref_path))
        s = score.score(img, ref)
    except Exception as e:                       # scoring needs OpenImageIO: say so, go on
        return {"score_error": f"{type(e).__name__}: {e}"}
    return {k: float(s[k]) for k in ("rrmse", "rrmse_4x4", "p99") if k in s}


def worker_solve(args):
    """No bpy: solve (and render) one case under the guard; returns the measurements."""
    sys.path.insert(0, str(REPO))
    import numpy as np
    from core.render import render_image
    from core.scene import Scene
    from core.settings import Cancelled, LocalPassSettings, SolverSettings
    from core.solver import solve
    guard = Guard(args.hard_limit_mb, args.time_limit)
    res = {"case": args.case, "budget_mb": args.budget_mb, "hard_limit_mb": args.hard_limit_mb,
           "rss_before_scene_mb": rss_mb()}
    t = time.perf_counter()
    if args.case == "classroom":
        scene = Scene.load(args.scene_file)
    else:
        scene = million_scene(args.triangles)
    res["seconds_build"] = time.perf_counter() - t
    res["polygons"] = int(scene.n_polygons)
    res["triangles"] = int((scene.poly_nverts == 3).sum() + 2 * (scene.poly_nverts == 4).sum())
    res["rss_scene_mb"] = rss_mb()
    settings = SolverSettings(memory_budget_mb=args.budget_mb)
    t = time.perf_counter()
    try:
        sol = solve(scene, settings, cancel=guard)
    except Cancelled:
        res.update(status=f"stopped cleanly during the solve ({guard.reason})",
                   seconds_solve=time.perf_counter() - t, peak_rss_mb=max(guard.peak, peak_rss_mb()))
        guard.stop()
        return res
    st = sol.stats
    res.update(seconds_solve=time.perf_counter() - t, elements=st["elements"], links=st["links"],
               rays=st["rays"], iterations=st["iterations"], converged=st["converged"],
               solver_seconds=st["seconds"], solver_peak_mb=st.get("peak_memory_mb"),
               warnings=[str(w)[:200] for w in st["warnings"]][:10],
               budget_hit=any("memory budget" in w for w in st["warnings"]),
               solution_finite=bool(np.all(np.isfinite(sol.B))),
               rss_after_solve_mb=rss_mb())
    if scene.camera is not None:
        t = time.perf_counter()
        try:
            img, rs = render_image(sol, scene.camera, LocalPassSettings(method="F", rays=args.rays),
                                   cancel=guard)
        except Cancelled:
            res.update(status=f"solved; render stopped cleanly ({guard.reason})",
                       seconds_render=time.perf_counter() - t,
                       peak_rss_mb=max(guard.peak, peak_rss_mb()))
            guard.stop()
            return res
        img = np.asarray(img, np.float64)
        res.update(seconds_render=time.perf_counter() - t, width=int(img.shape[1]),
                   height=int(img.shape[0]), image_finite=bool(np.all(np.isfinite(img))),
                   image_mean=float(img.mean()), shadow_rays_per_pixel=rs.get("shadow_rays_per_pixel"))
        if args.case == "classroom":
            res.update(_score(img, "classroom"))
    res["peak_rss_mb"] = max(guard.peak, peak_rss_mb())
    res["within_budget"] = bool(res["peak_rss_mb"] - res["rss_scene_mb"] <= args.budget_mb)
    res["status"] = "completed" + (" (refinement stopped at the memory budget)"
                                   if res.get("budget_hit") else "")
    guard.stop()
    return res


# ------------------------------------------------------------------------------ parent
def run_worker(kind, args, extra, python):
    """Run ``kind`` in a subprocess, watching its resident size; returns its result dict."""
    with tempfile.NamedTemporaryFile("r", suffix=".json", delete=False) as f:
        result_file = f.name
    cmd = [python, str(Path(__file__).resolve()), "--worker", kind, "--result-file", result_file,
           *extra]
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    peak = 0.0
    killed = None
    log = []
    reader = threading.Thread(target=lambda: log.extend(p.stdout), daemon=True)
    reader.start()
    while p.poll() is None:
        r = rss_mb(p.pid)
        peak = max(peak, r)
        if r > 1.25 * args.hard_limit_mb:
            p.kill()
            killed = f"killed by the parent at {r:.0f} MB resident (hard limit {args.hard_limit_mb:.0f} MB)"
        time.sleep(0.1)
    reader.join(5)
    try:
        with open(result_file) as f:
            res = json.load(f)
    except (OSError, ValueError):
        res = {"status": killed or f"worker failed (exit {p.returncode})",
               "log_tail": "".join(log)[-3000:]}
    os.unlink(result_file)
    res["worker_wall_seconds"] = time.time() - t0
    res["worker_peak_rss_seen_by_parent_mb"] = peak
    if killed:
        res["status"] = killed
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=["classroom", "million", "all"], default="all")
    ap.add_argument("--budget-mb", type=float, default=4096.0,
                    help="SolverSettings.memory_budget_mb (default 4096)")
    ap.add_argument("--hard-limit-mb", type=float, default=None,
                    help="resident size at which the worker cancels itself (default: min(2.5 x "
                         "budget, 60 %% of MemAvailable))")
    ap.add_argument("--time-limit", type=float, default=1800.0,
                    help="seconds before a case is cancelled (default 1800)")
    ap.add_argument("--triangles", type=int, default=1_000_000)
    ap.add_argument("--rays", type=int, default=16, help="local-pass rays per point (method F)")
    ap.add_argument("--python", default=sys.executable,
                    help="interpreter of the workers (needs bpy for the classroom gather)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--result-file", help=argparse.SUPPRESS)
    ap.add_argument("--scene-file", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:                                   # --------------- inside a worker
        try:
            res = (worker_gather if args.worker == "gather" else worker_solve)(args)
        except Exception as e:
            res = {"status": f"error: {type(e).__name__}: {e}",
                   "traceback": traceback.format_exc()[-3000:]}
        with open(args.result_file, "w") as f:
            json.dump(res, f)
        return 0

    avail = mem_available_mb()
    if args.hard_limit_mb is None:
        args.hard_limit_mb = min(2.5 * args.budget_mb, 0.6 * avail)
    common = ["--budget-mb", str(args.budget_mb), "--hard-limit-mb", str(args.hard_limit_mb),
              "--time-limit", str(args.time_limit), "--triangles", str(args.triangles),
              "--rays", str(args.rays)]
    cases = ["classroom", "million"] if args.case == "all" else [args.case]
    results = []
    OUT.mkdir(exist_ok=True)
    for case in cases:
        avail = mem_available_mb()
        if avail < args.hard_limit_mb:
            res = {"case": case, "status": f"not started: {avail:.0f} MB available, the hard "
                                            f"limit is {args.hard_limit_mb:.0f} MB"}
        elif case == "classroom" and not (SHARED / "scenes" / "classroom").is_dir():
            res = {"case": case, "status": f"skipped: {SHARED / 'scenes' / 'classroom'} absent"}
        else:
            extra = ["--case", case]
            res = {}
            if case == "classroom":
                scene_file = str(OUT / "classroom_scene.npz")
                g = run_worker("gather", args, ["--scene-file", scene_file] + common + extra,
                               args.python)
                res.update({k: v for k, v in g.items() if k != "status" or "error" in str(v)})
                extra += ["--scene-file", scene_file]
            res.update(run_worker("solve", args, common + extra, args.python))
            res["case"] = case
        res["mem_available_at_start_mb"] = avail
        results.append(res)
        print("RESULT " + json.dumps(res), flush=True)
    with open(OUT / "bench_hard_cases.json", "w") as f:
        json.dump({"date": time.strftime("%Y-%m-%dT%H:%M:%S"), "argv": sys.argv[1:],
                   "results": results}, f, indent=1)
    for r in results:
        print(f"{r.get('case')}: {r.get('status')}; polygons {r.get('polygons')}, elements "
              f"{r.get('elements')}, links {r.get('links')}, solve {r.get('seconds_solve', 0):.1f} s, "
              f"render {r.get('seconds_render', 0):.1f} s, peak {r.get('peak_rss_mb', 0):.0f} MB "
              f"(budget {r.get('budget_mb')}, hard limit {r.get('hard_limit_mb', 0):.0f}), "
              f"rrmse {r.get('rrmse', '-')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
