#!/usr/bin/env python3
"""The link audit of the global pass on the shared scenes (:mod:`core.link_audit`).

    .venv/py311/bin/python bench/audit_links.py                       # every shared scene
    .venv/py311/bin/python bench/audit_links.py --scenes roomfront --leaves 600

For each scene: the global pass as Solve and Render runs it (refined for the camera), then for
leaves sampled by area and, separately, by the camera's view importance, a gather of 1,024
cosine-distributed rays per leaf against the stored links of the leaf's chain, before any row
is rescaled: per link kind the ratio of the stored ``F V`` to the rays' estimate, the share of
each leaf's hemisphere that no link covers or that two links cover, and the row sums against
the covered share. ``make bench`` runs the same audit inside its radiosity worker
(:func:`audit_solution`) and writes it into ``latest.json`` as ``global_pass[].audit``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: Leaves per stratum and rays per leaf of the benchmark's audit.
LEAVES = 300
RAYS = 1024


def audit_solution(solution, leaves=LEAVES, rays=RAYS, seed=1) -> dict:
    """The audit's summary (json-able) of one solution: ``by_area`` and ``by_view`` (leaves
    sampled by area and by the camera's view importance; the latter only with a camera), each
    :meth:`core.link_audit.LeafGather.summary`, and the seconds it took."""
    import numpy as np
    from core.importance import ViewImportance
    from core.link_audit import LeafGather, sample_leaves
    from core.visibility import RayCaster
    t = time.perf_counter()
    sc = solution.scene
    caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow,
                       scene_size=sc.offset_scale)
    rng = np.random.default_rng(seed)
    out = {}
    strata = [("by_area", None)]
    if sc.camera is not None:
        view = ViewImportance(solution.hierarchy, sc.camera, caster, rng)
        W = np.bincount(view.locate(solution.hierarchy), minlength=solution.nodes.n)
        strata.append(("by_view", W.astype(np.float64)))
    for name, w in strata:
        chosen = sample_leaves(solution, leaves, rng, w)
        out[name] = LeafGather(solution, caster, chosen, rays=rays, rng=rng).summary()
    out["seconds"] = time.perf_counter() - t
    return out


def table(audits: dict) -> str:
    """Markdown: per scene and stratum, the row and coverage figures, then per link kind."""
    lines = ["| scene | leaves | row / covered: mean (p5-p95) | leaves off > 5 % / > 25 % | "
             "uncovered | doubly covered | " + " | ".join(
                 f"{k}: stored / rays (spread){'; light' if i < 3 else ''}"
                 for i, k in enumerate(("element-element", "cluster-element", "cluster-cluster",
                                        "lamp", "sky")))
             + " |", "|" + "---|" * 11]

    def f(x, fmt="{:.3f}"):
        return "–" if x is None else fmt.format(x)

    for scene, a in audits.items():
        for stratum in ("by_area", "by_view"):
            s = a.get(stratum)
            if not s:
                continue
            r = s["row"]
            kinds = []
            for k in ("element-element", "cluster-element", "cluster-cluster", "lamp", "sky"):
                d = s["kinds"].get(k)
                light = "" if not d or d.get("light_ratio") is None \
                    else f"; {f(d['light_ratio'])}"
                kinds.append("–" if not d else
                             f"{f(d['ratio'])} ({f(d['spread'], '{:.2f}')}){light}")
            lines.append(
                f"| {scene} ({stratum[3:]}) | {s['leaves']} | {f(r['ratio_mean'])} "
                f"({f(r['ratio_p05'], '{:.2f}')}-{f(r['ratio_p95'], '{:.2f}')}) | "
                f"{f(r['share_off_5pct'], '{:.0%}')} / {f(r['share_off_25pct'], '{:.0%}')} | "
                f"{s['uncovered']:.2%} | {s['doubly_covered']:.2%} | " + " | ".join(kinds) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="cornell_box,cornell_sphere,roomfront,classroom")
    ap.add_argument("--leaves", type=int, default=LEAVES)
    ap.add_argument("--rays", type=int, default=RAYS)
    ap.add_argument("--json", help="also write the audits here")
    a = ap.parse_args(argv)
    from core.scene import Scene
    from core.settings import SolverSettings
    from core.solver import solve
    audits = {}
    with tempfile.TemporaryDirectory(prefix="radiosity-audit-") as work:
        for scene in a.scenes.split(","):
            # the benchmark's own gather worker (bpy), so both read the scenes alike
            subprocess.run([sys.executable, str(REPO / "bench" / "run.py"), "--worker", "gather",
                            "--work", work, "--jsonl", str(Path(work) / "gather.jsonl"),
                            "--scene", scene, "--deadline", repr(time.time() + 600)],
                           check=True, cwd=str(REPO), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            sc = Scene.load(str(Path(work) / f"{scene}.npz"))
            t = time.perf_counter()
            sol = solve(sc, SolverSettings(importance="camera"))
            audits[scene] = audit_solution(sol, a.leaves, a.rays)
            audits[scene]["row_correction"] = sol.stats.get("row_correction")
            print(f"{scene}: solved in {time.perf_counter() - t:.1f} s, audited in "
                  f"{audits[scene]['seconds']:.1f} s", flush=True)
    print(table(audits))
    if a.json:
        Path(a.json).write_text(json.dumps(audits, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
