"""The global pass: build the hierarchy, refine links, gather / push / pull until converged.

``solve(scene, settings)`` is the one entry point. Phases (each timed in ``stats['seconds']``):

1. **hierarchy** — polygon sides, clusters, the Embree scene, lamp and sky nodes;
2. **refine** — :class:`core.refinement.Refiner` from the root self-link and the primary sources;
3. **solve** — Jacobi iteration of ``H = sum F V B_src`` (each receiver's links one segmented
   sum, :class:`core.transport.RowSums`), push H down (level by level), ``B = E + rho H`` at
   the leaves, pull area-weighted B up; stops when the bound on the remaining error, relative
   to the mean radiosity, is below ``iteration_tolerance`` area-weighted and below
   ``MAX_NORM_FACTOR`` times it at every leaf;
   once the error is one slowly decaying mode, :class:`DominantMode` removes it at once;
4. repeat 2-3 ``refine_passes`` times (Hanrahan et al. 1991: refine against the current B).
   Each later pass re-examines every link for both reasons to split (form-factor uncertainty,
   visibility measured by rays but not proven) and the pairs an earlier pass dropped because
   no ray got through. With ``importance="camera"`` the later
   passes weigh every error by the receiver's view importance (:mod:`core.importance`,
   :func:`_set_view_importance`);
5. **settle** (with two passes or more) — the final links' partly hidden visibility weighed
   again by the solved radiosity, with the same rays (:func:`_reweigh_partly_hidden`; one cast
   of those links' rays), then the iteration goes on from where it stopped.

Convergence: the a-posteriori bound ``|B - B_k| <= q/(1 - q) |B_k - B_{k-1}|`` is reported
as ``stats['error_bound']``. Where rho times a leaf's form-factor row would reach 1 (quadrature
error near contact), the row is scaled down to ``MAX_CONTRACTION / rho`` and a warning is
recorded: with rho near 1 such rows would make the iteration diverge.
"""
from __future__ import annotations

import time

import numpy as np

from . import sky as sky_mod
from .clusters import ClusterReception
from .hierarchy import (CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, PRIMARY, SKY, HiddenPairs,
                        Hierarchy, Links, ReceptionSamples, Sides, Solution, KIND_NAMES)
from .refinement import Refiner
from .scene import Scene, SceneError
from .transport import PullPlan, Transport, cluster_sources, link_directions
from .settings import SolverSettings, StagedProgress, check_cancel, in_order, report, worker_threads
from .visibility import RayCaster
from .importance import ViewImportance
from .process_memory import peak_resident_mb


def solve(scene: Scene, settings: SolverSettings | None = None, *, progress=None,
          cancel=None) -> Solution:
    """Solve the global pass for ``scene``; see the module docstring."""
    settings = settings or SolverSettings()
    _check_settings(settings)
    scene.validate()
    t0 = time.perf_counter()
    seconds = {}
    peak = {}
    report(progress, "hierarchy", 0.0)
    sides = Sides(scene)
    if len(sides) == 0:
        raise SceneError("every face of the scene has zero area")
    h = Hierarchy(scene, sides)
    caster = RayCaster(scene.poly_vertices, scene.poly_nverts, scene.poly_casts_shadow,
                       scene_size=scene.offset_scale)
    nd = h.nodes
    # Primary source nodes.
    lamps = scene.lamps
    lamp_nodes = h.add_source_nodes(LAMP, len(lamps))
    corners, _, solid = sky_mod.cells(1 if scene.sky.is_constant else settings.sky_resolution)
    L_cells = sky_mod.cell_radiance(scene.sky, corners)
    lit = np.nonzero(L_cells.max(axis=1) > 0)[0]
    sky_nodes = h.add_source_nodes(SKY, len(lit))
    h.lamp_nodes, h.sky_nodes = lamp_nodes, sky_nodes
    n0 = nd.n
    lamp_index = np.full(n0, -1, np.int64); lamp_index[lamp_nodes] = np.arange(len(lamps))
    sky_index = np.full(n0, -1, np.int64); sky_index[sky_nodes] = lit
    h.lamp_index, h.sky_index, h.sky_corners = lamp_index, sky_index, corners
    fixed_B = np.zeros((n0, 3))
    fixed_B[lamp_nodes] = lamps.intensity
    fixed_B[sky_nodes] = np.pi * L_cells[lit]
    links = Links()
    ref = Refiner(h, links, caster, settings, progress=progress, cancel=cancel)
    ref.lamp_index, ref.sky_index = lamp_index, sky_index
    ref.sky_corners, ref.sky_solid = corners, solid
    ref.cum_side_area = np.cumsum(sides.area[h.side_order])
    _init_refine_state(ref, h, fixed_B)
    seconds["hierarchy"] = time.perf_counter() - t0
    peak["hierarchy"] = peak_resident_mb()

    total_area = float(sides.area.sum())
    emitted = float((sides.emission.max(axis=1) * sides.area).sum())
    from .lamps import total_power
    sky_power = float(np.pi * L_cells.max(axis=1).mean() * total_area / 4.0) if len(lit) else 0.0
    phi = emitted + float(total_power(lamps, total_area).max()) + sky_power
    threshold = settings.refine_tolerance * phi
    view = None
    warnings = list(scene.warnings)
    if settings.importance == "camera":
        if scene.camera is None:
            warnings.append("refinement for the camera's view was asked for but the scene has no "
                            "camera: refined for the whole scene")
        else:
            view = ViewImportance(h, scene.camera, caster, np.random.default_rng(settings.seed))
            if view.hit_share == 0:
                warnings.append("the camera sees no surface: refined for the whole scene")
                view = None
    if view is not None:
        # The first pass only has to find where the light goes; the camera's passes refine.
        threshold *= CAMERA_FIRST_PASS_COARSENING
    # Refining for the camera needs a solved pass to weigh by: at least two passes.
    passes = max(settings.refine_passes, 2 if view is not None else 1)
    staged = _global_pass_progress(progress, passes)
    staged.stage("hierarchy")("", 1.0)
    # First pass: non-emitting sources have no radiosity yet, so links between them would all
    # be accepted at the coarsest level. Guess their radiosity as reflected ambient light
    # (Cohen et al. 1988): the scene's power spread over its area, reflected 1/(1 - rho) times.
    rho_mean = float((sides.rho.mean(axis=1) * sides.area).sum() / total_area)
    H_amb = phi / total_area / max(1.0 - rho_mean, 0.05)
    _ambient_bmax(ref, h, H_amb)

    root = h.root
    cand_r = np.concatenate([[root], np.full(len(lamp_nodes) + len(sky_nodes), root)])
    cand_s = np.concatenate([[root], lamp_nodes, sky_nodes])
    B = None
    iterations = 0
    residual = np.inf
    if sides.n_degenerate:
        warnings.append(f"{sides.n_degenerate} zero-area faces were ignored")
    seconds["refine"] = 0.0
    seconds["solve"] = 0.0
    coverage_rays = 0
    ref.image_radiosity = 0.0
    for p in range(passes):
        t = time.perf_counter()
        ref.pass_index = p
        if p > 0:
            # Re-refine existing links against the current radiosity.
            ref.bmax = _node_bmax(h, B)
            if view is not None:
                threshold = _set_view_importance(ref, h, links, view, B, settings)
            # The two reasons refinement splits a pair, re-evaluated with the solved radiosity
            # (and importance): form-factor uncertainty, and visibility that rays measured
            # but did not prove, on a link whose unoccluded transfer exceeds the threshold (a
            # sun link accepted on a large floor element in pass 1 must be split once the
            # camera says the floor matters). Rays that disagreed would split such a link, so
            # one whose rays agreed is measured again too (fresh rays, see Refiner.refine):
            # what is kept does not depend on its own rays' verdict.
            scale = ref.transfer_scale(links.recv, links.src)
            partial = (scale * links.F > threshold) & np.isfinite(ref.link_neff)
            redo = ((scale * ref.link_dF > threshold) | partial) \
                & (ref.splittable(links.recv) | ref.splittable(links.src))
            back_r, back_s = ref.revisit_dropped(threshold)
            cand_r = np.concatenate([links.recv[redo], back_r])
            cand_s = np.concatenate([links.src[redo], back_s])
            cand_fv = np.concatenate([(links.flags[redo] & FULLY_VISIBLE) > 0,
                                      np.zeros(len(back_r), bool)])
            keep = ~redo
            links.keep(keep)
            ref.link_dF = ref.link_dF[keep]
            ref.link_neff = ref.link_neff[keep]
            ref.link_stream = ref.link_stream[keep]
            # From here on a visibility ray weighs by the radiosity where it arrives, and V is
            # the share of the source's light that gets through (Refiner.radiance). The kept
            # links that rays found partly hidden weigh their own rays again that way.
            _reweigh_partly_hidden(ref, h, links, B)
        else:
            cand_fv = np.zeros(len(cand_r), bool)
        ref.progress = staged.stage(f"refine {p}")
        if len(cand_r):
            ref.refine(cand_r, cand_s, cand_fv, threshold)
        if p == passes - 1:
            reception = _reception_samples(ref, h, links)
        seconds["refine"] += time.perf_counter() - t
        peak["refine"] = peak_resident_mb()
        check_cancel(cancel)
        t = time.perf_counter()
        fixed = np.zeros((nd.n, 3)); fixed[:n0] = fixed_B
        # Hemisphere coverage is measured once, for the final hierarchy; earlier passes only cap
        # rows at 1 (escape = 1 means "unknown, never scale up").
        last = p == passes - 1
        dark = None
        iterate_progress = staged.stage(f"iterate {p}")
        if last:
            iterate_progress("coverage", 0.0)
            escape, dark = _escape_fraction(h, caster, settings)
            coverage_rays += int(getattr(caster, "_last_escape_rays", 0))
        else:
            escape = np.ones(nd.n)
        B, H, H_down, iterations_p, residual, row_warn, row_correction = _iterate(
            h, links, fixed, settings, iterate_progress, cancel, B, escape, dark,
            reception if last else None)
        iterations += iterations_p
        check_cancel(cancel)
        last_row_warnings = row_warn
        seconds["solve"] += time.perf_counter() - t
        peak["solve"] = peak_resident_mb()
    if passes > 1:
        # The final links' partly hidden visibility measured once more, by their own rays
        # weighted by the solved radiosity: each pass weighs its new links' rays by the
        # radiosity of the pass before (the first, coarse one for the camera's pass), whose
        # light is spread evenly where the final solution has lit and dark parts. Then the
        # iteration goes on from where it stopped. (Where clusters' links land,
        # _reception_samples, stays as the rays weighted before found it: weighted by the
        # solved radiosity too, it darkened the classroom's image by 1.5 % of the reference's
        # mean.)
        t = time.perf_counter()
        ref.progress = staged.stage("remeasure")
        _reweigh_partly_hidden(ref, h, links, B)
        seconds["refine"] += time.perf_counter() - t
        check_cancel(cancel)
        t = time.perf_counter()
        B, H, H_down, iterations_p, residual, row_warn, row_correction = _iterate(
            h, links, fixed, settings, staged.stage("settle"), cancel, B, escape, dark,
            reception)
        iterations += iterations_p
        last_row_warnings = row_warn
        seconds["solve"] += time.perf_counter() - t
        peak["solve"] = peak_resident_mb()
    warnings += last_row_warnings + ref.warnings
    seconds["total"] = time.perf_counter() - t0
    stats = _statistics(h, links, B, H_down, ref, iterations, residual, settings, seconds, peak,
                        warnings, sides)
    stats["coverage_rays"] = coverage_rays
    stats["row_correction"] = row_correction
    stats["importance"] = None if view is None else {
        "film_samples": int(view.n_film), "hit_share": float(view.hit_share),
        "effective_area": float(view.effective_area), "image_radiosity": float(ref.image_radiosity),
        "min_element_area": float(ref.min_area)}
    # The pairs that stayed dropped: the local pass gathers their light at its points
    # (core.local_pass.hidden).
    hidden = HiddenPairs(ref.dropped_r, ref.dropped_s,
                         np.maximum(ref.dropped_F, ref.dropped_dF),
                         np.where(ref.is_primary[ref.dropped_s], PRIMARY, 0))
    stats["hidden_pairs"] = len(hidden)
    stats["reception_samples"] = len(reception)
    sol = Solution(scene, h, links, B, H, H_down, stats, settings.to_json(),
                   _pad(lamp_index, nd.n), _pad(sky_index, nd.n), corners, hidden, reception)
    staged.finish("done")
    return sol


def _global_pass_progress(progress, passes):
    """The global pass's stages on one bar (:class:`core.settings.StagedProgress`): the
    hierarchy, then per pass its refinement and iteration, then (two passes or more) the final
    links' visibility measured again and the iteration settled
    (:func:`_reweigh_partly_hidden`). The weights are rough shares of the time (the later passes
    refine for the camera and hold most links; the last pass measures hemisphere coverage
    too)."""
    weights, labels = [("hierarchy", 0.02)], {"hierarchy": "hierarchy"}
    for p in range(passes):
        of = f" (pass {p + 1} of {passes})" if passes > 1 else ""
        weights += [(f"refine {p}", 1.0 if p == 0 else 2.0),
                    (f"iterate {p}", 0.35 if p == passes - 1 else 0.15)]
        labels[f"refine {p}"] = "refine" + of
        labels[f"iterate {p}"] = "iterate" + of
    # the final links' rays once more (about what the last round of refinement casts), and the
    # iteration going on from where it stopped
    if passes > 1:
        weights += [("remeasure", 0.3), ("settle", 0.05)]
    labels.update(remeasure="visibility by the solved light", settle="iterate")
    return StagedProgress(progress, weights, labels)


def _iteration_progress(it, residual, first, tolerance, max_iterations):
    """An iteration's progress: how far the remaining-error bound has come down from its first
    finite value towards the tolerance, in logarithms (it falls geometrically), or the share of
    Max Iterations used, whichever is further."""
    f = it / max(max_iterations, 1)
    if np.isfinite(residual) and np.isfinite(first) and first > tolerance > 0 and residual > 0:
        f = max(f, np.log(first / residual) / np.log(first / tolerance))
    return min(f, 0.99)


def _reception_samples(ref, h, links):
    """Where the light of the final links received by clusters lands, by their own rays
    (:meth:`core.refinement.Refiner.reception_samples`), as :class:`ReceptionSamples`; links
    whose V no rays measured (none to clusters: shafts are culled for element receivers only)
    keep the orientation's shares."""
    nd = h.nodes
    ks = nd.kind[links.src]
    todo = np.nonzero((nd.kind[links.recv] == CLUSTER) & ((ks == ELEMENT) | (ks == CLUSTER))
                      & np.isfinite(ref.link_neff))[0]
    if not len(todo):
        return ReceptionSamples()
    pos, side, share = ref.reception_samples(links.recv[todo], links.src[todo],
                                             ref.link_stream[todo])
    return ReceptionSamples(todo[pos], side, share)


def _reweigh_partly_hidden(ref, h, links, B):
    """Weigh the rays of the links that rays found partly hidden (0 < V < 1) by the radiosity
    ``B`` (n, C) where they arrive (:meth:`core.refinement.Refiner.reweigh_visibility`: the
    same rays), writing V, Vg and the effective ray count; from then on ``ref`` weighs new
    links' rays by it too."""
    ref.radiance = B.mean(axis=1)
    ks = h.nodes.kind[links.src]
    again = np.nonzero(((ks == ELEMENT) | (ks == CLUSTER)) & (links.V > 0) & (links.V < 1)
                       & np.isfinite(ref.link_neff))[0]
    if len(again):
        links.V[again], ref.link_neff[again], links.Vg[again] = ref.reweigh_visibility(
            links.recv[again], links.src[again], ref.link_stream[again])


def leaf_transfer(solution, leaves, links):
    """The ``F V`` that link ``links[i]`` delivers to leaf ``leaves[i]`` (both (K,), the link
    received by the leaf or one of its ancestors) in the iteration, before any row scaling:
    an element hands it down by the link's slope, a cluster by orientation (see
    :class:`Transport`)."""
    lk = solution.links
    h = solution.hierarchy
    nd = h.nodes
    leaves = np.asarray(leaves, np.int64)
    links = np.asarray(links, np.int64)
    out = lk.F[links] * lk.V[links]
    el = np.nonzero(nd.kind[lk.recv[links]] == ELEMENT)[0]
    if len(el):
        d = nd.centroid[leaves[el]] - nd.centroid[lk.recv[links[el]]]
        out[el] += lk.V[links[el]] * np.einsum("mk,mk->m", lk.grad[links[el]], d)
    cl = np.nonzero(nd.kind[lk.recv[links]] == CLUSTER)[0]
    if len(cl):
        r, s = lk.recv[links[cl]], lk.src[links[cl]]
        w = link_directions(h, r, s, solution.lamp_index, solution.sky_index,
                            solution.sky_corners)
        rec = ClusterReception(h, r, w)
        side = nd.side[leaves[cl]]
        share = rec.share(np.arange(len(cl)), side)
        sampled, ray_share = solution.reception.lookup(links[cl], side)
        out[cl] *= np.where(sampled, ray_share, share)
    return out


#: Refining for the camera, the first (view-independent) pass's threshold is this many times
#: the scene's: it only has to place the light well enough to weigh the next passes by.
CAMERA_FIRST_PASS_COARSENING = 3.0

#: Jacobi steps of the importance (adjoint) solve at most, and the relative change at which it
#: stops: the oracle only needs its magnitude.
IMPORTANCE_ITERATIONS = 50
IMPORTANCE_TOLERANCE = 1e-4


def _set_view_importance(ref, h, links, view, B, settings):
    """Weigh the refiner's oracle by the camera's importance; return the new threshold.

    After a solve: the direct importance ``W`` of every node from the film samples, the
    gathered importance from the links (:func:`_gathered_importance`), the image's mean
    reflected radiosity ``M = sum W A (B - E)`` (largest channel, as the oracle's ``B``; with
    ``B``, the lamp cube in roomfront's view set the scale for the light that bounced and cost
    0.7 points of rrmse_4x4). The threshold becomes ``refine_tolerance * M``: a link is refined
    when its uncertainty could change the image's mean radiosity by that share. Seen uniformly,
    ``Y`` is about ``W / (1 - rho)`` and this is the power oracle with the power actually
    delivered in place of the emitted power estimate.
    The smallest element becomes ``min_element_area`` of the area the image is spread over
    (:attr:`ViewImportance.effective_area`) instead of the whole scene's.
    """
    nd = h.nodes
    n = nd.n
    W = view.direct(h)
    g = _gathered_importance(h, links, W)
    ref.view = view
    ref.gathered = g
    ref.weight = W + g
    leaf = (nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0)
    reflected = np.maximum(B[:n] - nd.emission[:n], 0.0).max(axis=1)
    M = float(np.sum((W * nd.area[:n])[leaf] * reflected[leaf]))
    ref.image_radiosity = M
    if view.effective_area > 0:
        ref.min_area = settings.min_element_area * min(view.effective_area, ref.total_area)
    return settings.refine_tolerance * M if M > 0 else np.inf


def _gathered_importance(h, links, W):
    """Importance each node gathers through the links (n_nodes,), as a density (per unit area,
    area-averaged over a node's leaves): ``Y - W`` where ``A Y`` solves the transpose of the
    iteration the solver runs. That operator is ``K = push . G . pull`` times the receiving
    leaf's reflectance (gather ``F V B`` over the links from pulled sources, push the irradiance
    down); its transpose sums ``rho A Y`` of the leaves up to every receiver (``pull_sum``),
    sends it back along each link to the source, and shares it out to the source's leaves by
    area (``push_pulled``). The transpose, not reciprocity: the hierarchy's links in the two
    directions are estimated separately. It is exact but for cluster sources, whose share goes
    to their contents by area although they send each receiver their projected radiosity
    (:mod:`core.clusters`): the weight only orders refinement. Jacobi iteration to :data:`IMPORTANCE_TOLERANCE`."""
    nd = h.nodes
    n = nd.n
    kind = nd.kind[:n]
    area = nd.area[:n]
    leaf = (kind == ELEMENT) & (nd.child_start[:n] < 0)
    inner = ~leaf & ((kind == ELEMENT) | (kind == CLUSTER))
    plan = PullPlan(h.ancestors_levels(), nd.parent[:n], area)
    surf = (kind[links.src] == ELEMENT) | (kind[links.src] == CLUSTER)
    rs, ss, ws = links.recv[surf], links.src[surf], (links.F * links.V)[surf]
    transport = Transport(h, rs, link_directions(h, rs, ss, h.lamp_index, h.sky_index,
                                                  h.sky_corners), ws, np.zeros((len(rs), 3)),
                           plan)
    rho = nd.rho[:n].mean(axis=1)
    w = np.where(leaf, W[:n] * area, 0.0)
    y = w.copy()
    gy = np.zeros(n)
    for _ in range(IMPORTANCE_ITERATIONS):
        gy = np.where(leaf, plan.push_pulled(np.bincount(
            ss, weights=transport.transpose(rho * y), minlength=n)), 0.0)
        y_new = w + gy
        den = float(y_new.sum())
        change = float(np.abs(y_new - y).sum()) / den if den > 0 else 0.0
        y = y_new
        if change < IMPORTANCE_TOLERANCE:
            break
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(leaf & (area > 0), gy / np.where(area > 0, area, 1.0), 0.0)
    return plan.pull(g[:, None], inner)[:, 0]


def _pad(a, n):
    out = np.full(n, -1, np.int64)
    out[: len(a)] = a
    return out


def _check_settings(s: SolverSettings):
    problems = []
    if not (s.refine_tolerance > 0):
        problems.append("refinement tolerance must be > 0")
    if not (0 < s.min_element_area < 1):
        problems.append("minimum element size must be between 0 and 1 (a fraction of the area)")
    if not (s.iteration_tolerance > 0):
        problems.append("iteration tolerance must be > 0")
    if s.visibility_rays < 1:
        problems.append("visibility rays must be at least 1")
    if not (s.memory_budget_mb > 0):
        problems.append("memory budget must be > 0")
    if s.max_iterations < 1:
        problems.append("maximum iterations must be at least 1")
    if int(s.seed) < 0:
        problems.append(f"the seed must be 0 or more, got {s.seed}")
    if s.importance not in ("scene", "camera"):
        problems.append(f"importance must be 'scene' or 'camera', not {s.importance!r}")
    if int(s.threads) < 0:
        problems.append(f"threads must be 0 (one per core) or more, got {s.threads}")
    if problems:
        raise SceneError("; ".join(problems))


def _init_refine_state(ref, h, fixed_B):
    nd = h.nodes
    n = nd.n
    kind = nd.kind[:n]
    em = nd.emission[:n].max(axis=1)
    ref.bmax = np.where(kind == ELEMENT, em, 0.0)
    ref.bmax[: len(fixed_B)] = np.maximum(ref.bmax[: len(fixed_B)], fixed_B.max(axis=1))
    ref.rho_max = np.where(kind == ELEMENT, nd.rho[:n].max(axis=1), 0.0)
    ref.is_primary = (kind == LAMP) | (kind == SKY) | ((kind == ELEMENT) & (em > 0))
    # Clusters all of whose contents emit (an emissive sphere); the others that hold emitters
    # also hold unlit faces (a lamp box's insides) and send their light from their elements.
    ref.all_emit = ref.is_primary.copy()
    ref.all_emit[kind == CLUSTER] = True
    # Clusters: maxima over their contents, bottom-up.
    levels = h.ancestors_levels()
    for lv in reversed(levels[1:]):
        lv = lv[nd.parent[lv] >= 0]
        par = nd.parent[lv]
        np.maximum.at(ref.bmax, par, ref.bmax[lv])
        np.maximum.at(ref.rho_max, par, ref.rho_max[lv])
        np.logical_or.at(ref.is_primary, par, ref.is_primary[lv])
        np.logical_and.at(ref.all_emit, par, ref.all_emit[lv])
    ref.link_dF = np.zeros(0)
    ref.link_neff = np.zeros(0)
    ref.link_stream = np.zeros(0, np.int64)


def _ambient_bmax(ref, h, H_amb):
    """Raise every surface node's refinement radiosity to at least ``rho_max * H_amb``."""
    nd = h.nodes
    n = nd.n
    surf = (nd.kind[:n] == ELEMENT) | (nd.kind[:n] == CLUSTER)
    ref.bmax[:n] = np.where(surf, np.maximum(ref.bmax[:n], ref.rho_max[:n] * H_amb), ref.bmax[:n])


def _node_bmax(h, B):
    """Per-node maximum channel radiosity, clusters taking the max over their contents."""
    nd = h.nodes
    bmax = B.max(axis=1).copy()
    for lv in reversed(h.ancestors_levels()[1:]):
        lv = lv[nd.parent[lv] >= 0]
        np.maximum.at(bmax, nd.parent[lv], bmax[lv])
    return bmax


#: Largest rho * (form-factor row sum) a leaf may keep; above it the row is scaled down.
MAX_CONTRACTION = 0.995
#: Largest share of a closed leaf's hemisphere by which its row may be completed (a larger deficit
#: means links are missing, not rounding).
MAX_AMBIENT = 0.3


#: Leaves per chunk of :func:`_escape_fraction` (16 rays each), and the stream of
#: :func:`core.sampling.keyed_rows` their numbers come from.
ESCAPE_CHUNK = 1 << 14
ESCAPE_STREAM = 0x657363


def _escape_fraction(h, caster, settings, rays_per_leaf=16):
    """Share of each leaf's cosine-weighted hemisphere that sees no surface: (n_nodes,), and
    ``dark``: None, or where the scene has black polygons (reflectance 0) the share of the
    hemisphere covered by sides that never radiate (black, not emitting), (n_nodes,).

    Cast ``rays_per_leaf`` stratified cosine-distributed rays from stratified points of every leaf
    element. A ray that leaves the scene, or meets the back of a one-sided polygon (the inside of
    a closed mesh), sees no radiating surface. In a closed scene this is exactly 0.

    A leaf's numbers are keyed by (seed, leaf) (:func:`core.sampling.keyed_rows`), and the
    leaves are traced in chunks of :data:`ESCAPE_CHUNK` on ``settings.threads`` threads: the
    result depends on neither.
    """
    from .sampling import cosine_directions, keyed_rows, keyed_strata, points_on_polygons_grid
    nd = h.nodes
    n = nd.n
    leaf = np.nonzero((nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0))[0]
    out = np.zeros(n)
    if not len(leaf):
        return out, None
    k = int(np.sqrt(rays_per_leaf))
    R = k * k

    def trace(i):
        lf = leaf[i * ESCAPE_CHUNK:(i + 1) * ESCAPE_CHUNK]
        rows = keyed_rows(settings.seed, ESCAPE_STREAM, lf)
        u, v, a, b = keyed_strata(rows, k)
        rep = np.repeat(lf, R)
        p = points_on_polygons_grid(nd.verts[lf], nd.nverts[lf], u, v).reshape(-1, 3)
        nrm = nd.normal[rep]
        d = cosine_directions(nrm, a.ravel(), b.ravel())
        _, poly, _, _, _ = caster.intersect(p + nrm * caster.epsilon, d)
        return d, poly

    parts = list(in_order(trace, -(-len(leaf) // ESCAPE_CHUNK), worker_threads(settings.threads)))
    d = np.concatenate([q[0] for q in parts])
    poly = np.concatenate([q[1] for q in parts])
    # A hit covers the direction only if it sees a side that radiates towards the leaf: the
    # front of a polygon, or the back of a two-sided one. The inside of a closed mesh does not.
    sc = h.scene
    pn = getattr(h, "_poly_normals", None)
    if pn is None:
        pn, _ = sc.poly_normals_areas()
        h._poly_normals = pn
    hit = poly >= 0
    front = np.einsum("ij,ij->i", pn[np.maximum(poly, 0)], d) < 0
    covered = hit & (front | sc.poly_two_sided[np.maximum(poly, 0)])
    caster._last_escape_rays = len(poly)
    out[leaf] = 1.0 - covered.reshape(-1, R).mean(axis=1)
    black = sc.poly_reflectance.max(axis=1) <= 0
    if not black.any():
        return out, None
    q = np.maximum(poly, 0)
    hit_silent = covered & black[q] & (sc.poly_emission[q].max(axis=1) <= 0)
    silent_share = np.zeros(n)
    silent_share[leaf] = hit_silent.reshape(-1, R).mean(axis=1)
    return out, silent_share


def _iterate(h, links, fixed_B, settings, progress, cancel, B0, escape, dark=None,
             reception=None):
    """Jacobi iteration with push-pull. Returns B, H, H_down, iterations, residual, warnings.

    Energy conservation at the leaves: the hierarchical form factors of a leaf (its own links
    plus its ancestors') approximate the share of its hemisphere covered by surfaces, which is
    known independently (``1 - escape``, by rays). With ``settings.row_normalisation``, where
    the whole side is closed, the row is normalised to it: scaled down when above (without it
    a row sum of 1.2 in a closed box with rho = 0.99 diverges) and up when below, by at most
    :data:`MAX_AMBIENT` of the hemisphere
    (the missing share sees what the leaf's links see on average). Elsewhere rows are only
    limited so that rho * row stays below :data:`MAX_CONTRACTION`. Lamps and sky are never
    scaled.

    Black surfaces (``dark``, from :func:`_escape_fraction`) limit the completion
    (:class:`_BlackSurfaces`). ``reception`` (:class:`core.hierarchy.ReceptionSamples`) says
    where the light of links to clusters lands (:class:`core.clusters.ClusterReception`).
    """
    nd = h.nodes
    n = nd.n
    kind = nd.kind[:n]
    parent = nd.parent[:n]
    area = nd.area[:n]
    rho = nd.rho[:n]
    E = np.where((kind == ELEMENT)[:, None], nd.emission[:n], 0.0)
    leaf = (kind == ELEMENT) & (nd.child_start[:n] < 0)
    levels = h.ancestors_levels()
    push = [lv[parent[lv] >= 0] for lv in levels[1:]]
    plan = PullPlan(levels, parent, area)
    inner = ~leaf & ((kind == ELEMENT) | (kind == CLUSTER))
    warnings = []
    recv, src = links.recv, links.src
    w = links.F * links.V
    surf = (kind[src] == ELEMENT) | (kind[src] == CLUSTER)
    rs, ss, ws = recv[surf], src[surf], w[surf]
    rp, sp, wp = recv[~surf], src[~surf], w[~surf]
    dirs = link_directions(h, recv, src, h.lamp_index, h.sky_index, h.sky_corners)
    slope = links.grad * links.V[:, None]
    source_slope = links.sgrad * links.V[:, None]
    samples = None
    if reception is not None and len(reception):
        # link numbers -> positions among the surface links
        at = np.cumsum(surf) - 1
        samples = (at[reception.link], reception.side, reception.share)
    threads = worker_threads(settings.threads)
    transport = Transport(h, rs, dirs[surf], ws, slope[surf], plan, ss, source_slope[surf],
                          samples, threads=threads)
    transport_p = Transport(h, rp, dirs[~surf], wp, slope[~surf], plan, threads=threads)
    # Cluster sources send their projected radiosity towards each receiver (core.clusters):
    # the clamped-cosine series of the link's direction, fixed, and the cluster's radiosity
    # moments, gathered from the sides every iteration.
    from_cl, projected = cluster_sources(h, rs, ss, threads)

    target = 1.0 - escape
    black = None
    if dark is not None:
        black = _BlackSurfaces(dark, rho, nd.emission[:n], ss, target,
                               side=nd.side[:n], area=area, leaf=leaf)
    # Leaves whose whole hemisphere is covered (every ray met a radiating side) get their row
    # normalised: that is what makes a closed furnace exact at rho = 0.99. Elsewhere the ray
    # estimate of the covered share is noisy, so rows are left as the hierarchy made them,
    # except where rho * row would reach 1 (the iteration would not converge).
    # "Closed" is decided per polygon side, over the rays of all its leaves: a single leaf's 16
    # rays can miss a small opening that its neighbours see.
    side = nd.side[:n]
    esc_side = np.bincount(side[leaf], weights=escape[leaf], minlength=len(h.sides))
    closed = leaf & (esc_side[np.maximum(side, 0)] <= 0)
    # off, the normalisation is measured, not applied: rows are only kept below MAX_CONTRACTION
    # a row is compared with the covered share by its links' geometric visibility (Vg: what
    # share of each source the leaf sees), not by the share of the source's light (V)
    row, need, capped = _row_scales(transport, closed, rho, target, black,
                                    links.geometric_factor(surf))
    scale = need if settings.row_normalisation else capped
    off = np.abs(need - 1)
    row_correction = {"share_over_5pct": float(np.mean(off[leaf] > 0.05)) if leaf.any() else 0.0,
                      "max": float(off[leaf].max(initial=0.0)),
                      "applied": bool(settings.row_normalisation)}
    far = leaf & (np.abs(scale - 1) > 0.05)
    if far.any():
        warnings.append(
            f"the links of {int(far.sum()):,} of {int(leaf.sum()):,} surface elements cover "
            f"their view of the scene {np.abs(scale[far] - 1).max():.0%} off at worst, and "
            f"their light was scaled to fit (their indirect light may be off by as much): a "
            f"smaller Refinement Tolerance makes the links finer")
    # Irradiance from lamps and the sky is constant over the iterations.
    H_prim = transport_p.gather(fixed_B[sp])
    H_prim_down = transport_p.deliver(fixed_B[sp])
    if B0 is None:
        B = fixed_B.copy()
        B[leaf] = E[leaf]
    else:
        # Nodes created by re-refinement start from their parent's radiosity.
        B = _extend(B0, n)
        fresh = np.zeros(n, bool); fresh[len(B0):] = True
        for lv in push:
            f = lv[fresh[lv]]
            B[f] = B[parent[f]]
    B = plan.pull(B, inner)
    prev = B[leaf].copy()
    aw = area[leaf]
    # The iteration operator is non-negative, so its max-norm is its largest row sum times that
    # leaf's own reflectance (not the scene's largest reflectance times the largest row: open
    # rows above 1 are allowed where rho * row stays below MAX_CONTRACTION).
    contraction = float(np.max(rho[leaf].max(axis=1) * scale[leaf] * row[leaf], initial=0.0))
    residual = first_residual = np.inf
    it = 0
    H = np.zeros((n, 3)); H_down = np.zeros((n, 3))
    rates, last_change = [], None
    # the slowest mode's rate, once extrapolated away (DominantMode): a floor for q below
    slowest = (0.0, 0.0)
    mode = DominantMode()
    last_delta = None
    # Per step, the links' factors are one gather: element sources read their radiosity,
    # cluster sources their projected radiosity (appended after the n nodes, in the
    # projection's order).
    factor_of = ss.copy()
    if len(from_cl):
        factor_of[from_cl[projected.order]] = n + np.arange(len(from_cl))
    leaves = np.nonzero(leaf)[0]
    E_leaf, rho_leaf = E[leaves], rho[leaves]
    scale_leaf = scale[leaves, None]
    H_prim_leaf = H_prim_down[leaves]
    for it in range(1, settings.max_iterations + 1):
        if it % 8 == 0:
            check_cancel(cancel)
            report(progress, "", _iteration_progress(it, residual, first_residual,
                                                     settings.iteration_tolerance,
                                                     settings.max_iterations))
        if len(from_cl):
            Bl = np.take(np.concatenate([B, projected.sorted_values(B)]), factor_of, axis=0)
        else:
            Bl = np.take(B, factor_of, axis=0)
        extra = transport.source_variation(B)
        H = transport.gather(Bl, extra)
        H_down = transport.deliver(Bl, extra, gathered=H)
        H_down[leaves] = H_down[leaves] * scale_leaf + H_prim_leaf
        H_down[~leaf] += H_prim_down[~leaf]
        B[leaves] = E_leaf + rho_leaf * H_down[leaves]
        B = plan.pull(B, inner)
        cur = B[leaves]
        delta = cur - prev
        step = np.abs(delta).sum(axis=1)
        total = (np.abs(cur).sum(axis=1) * aw).sum()         # area x mean radiosity
        change = (step * aw).sum() / total if total > 0 else 0.0
        # the largest element's change, relative to the area-weighted mean radiosity
        change_max = float(step.max(initial=0.0)) * aw.sum() / total if total > 0 else 0.0
        # A-posteriori bound on the remaining error: q/(1 - q) * |B_k - B_{k-1}|, q the
        # operator's contraction, in two norms: the area-weighted mean (iteration_tolerance),
        # and the largest element's (MAX_NORM_FACTOR times it; relative to the mean
        # radiosity). The mean alone is blind to small elements: on the classroom, refined for
        # the camera, it stopped 4 iterations into a pass with 1 % of the leaves more than
        # 10x off (measured against 400 iterations) while its bound read 7.6e-5.
        # q is the observed rate of decay of each norm's changes, the largest of the last
        # OBSERVED_RATES ratios (the estimate the bound tends to as the slowest mode takes
        # over), and never more than the largest row bound where that is below 1. The row
        # bound alone is set by the one leaf whose row is capped at MAX_CONTRACTION: at
        # q = 0.995 it is 199 changes, and iterating to it takes the error to a hundredth of
        # the tolerance (roomfront, cornell_sphere, the Cornell box: mean error 3e-7 to 1e-6
        # at tolerance 1e-4, against 5000 iterations); stopping by the observed rate leaves
        # 1.5e-5 to 1.1e-4 (worst leaf 1e-3 to 1e-2 of the mean, within MAX_NORM_FACTOR times
        # the tolerance) after 40 % fewer iterations. While the rate is not below 1 the bound
        # stays as large as it was.
        if last_change is not None and last_change[0] > 0 and last_change[1] > 0:
            rates.append((change / last_change[0], change_max / last_change[1]))
            mode.observe(rates[-1], delta, last_delta, aw)
        recent = rates[-OBSERVED_RATES:]
        q = max(r[0] for r in recent) if len(rates) >= OBSERVED_RATES else 1.0
        q_max = max(r[1] for r in recent) if len(rates) >= OBSERVED_RATES else 1.0
        # a mode extrapolated away still decays at its rate in what remains of it
        q, q_max = max(q, slowest[0]), max(q_max, slowest[1])
        if contraction < 1:
            q, q_max = min(q, contraction), min(q_max, contraction)
        last_change = (change, change_max)
        q = min(q, 0.999999)
        q_max = min(q_max, 0.999999)
        residual = max(change * q / (1 - q) if q > 0 else change,
                       (change_max * q_max / (1 - q_max) if q_max > 0 else change_max)
                       / MAX_NORM_FACTOR)
        prev, last_delta = cur.copy(), delta
        if not np.isfinite(first_residual) and np.isfinite(residual):
            first_residual = residual
        if residual < settings.iteration_tolerance:
            break
        factor = mode.extrapolation()
        if factor > 0:
            # the slowest mode's whole remaining sum, q/(1 - q) times its last step, at once;
            # radiosity is never below emission where the transport is non-negative
            slowest = (max(slowest[0], mode.rate[0]), max(slowest[1], mode.rate[1]))
            B[leaves] = np.maximum(cur + factor * delta, E_leaf)
            B = plan.pull(B, inner)
            prev = B[leaves]                                  # (a copy: fancy indexing)
            last_change = None
            mode.restart()
    if residual >= settings.iteration_tolerance:
        # (where the row bound proves nothing, the observed decay stands for it: a pass that
        # met the tolerance by that bound converged, and says nothing)
        warnings.append(
            f"the iteration stopped at Max Iterations ({settings.max_iterations:,}) with its "
            f"remaining error estimated at {residual:.1e} of the mean radiosity, above the "
            f"Iteration Tolerance ({settings.iteration_tolerance:.0e}): light of many bounces "
            f"may be missing; raise Max Iterations")
    return B, H + H_prim, H_down, it, float(residual), warnings, row_correction


#: Ratios of successive changes whose largest stands for the contraction where the row bound
#: does not (see ``_iterate``).
OBSERVED_RATES = 3


class DominantMode:
    """When the iteration's error is one slowly decaying mode, its remaining sum at once.

    Jacobi's error after many steps is the operator's dominant eigenvector decaying at its
    eigenvalue q (in a closed room with rho = 0.99, q is about 0.99: 1,400 steps to 1e-4).
    Once successive changes are one vector shrinking at one rate, the error is
    ``e_k ~= q/(1 - q) (B_k - B_{k-1})`` (Aitken's extrapolation applied to the whole
    vector); subtracting it leaves of that mode ``eps/(1 - q)`` of it, eps the relative error
    of q's estimate, and amplifies the faster modes by up to ``q/(1 - q)`` where they have not
    yet died out. So it applies only when, over the last :data:`MODE_RATIOS` steps, the ratios
    of both norms' changes (area-weighted mean and largest element) spread by less than
    :data:`MODE_AGREEMENT` times ``1 - q``, and each change points the way of the one before
    (area-weighted cosine within as much of 1: a mode that flips sign, as between two facing
    plates, or two modes of one rate, are not extrapolated); and q is at least
    :data:`MODE_MIN_RATE` (faster iterations need no help). The fixed point is the plain
    iteration's, and so is the stopping rule: it is judged on plain steps only, with q never
    below the rate of a mode extrapolated away.
    """

    def __init__(self):
        self.restart()

    def restart(self):
        self._ratios = []
        self._cosines = []
        self.rate = (0.0, 0.0)

    def observe(self, ratio, delta, last_delta, weight):
        """One step's ratios of changes (mean norm, max norm) and its change ``delta`` (m, 3)
        against the step before's, both weighted by ``weight`` (m,)."""
        self._ratios.append(ratio)
        w = weight[:, None]
        a = float(np.sum(w * delta * last_delta))
        d = np.sqrt(float(np.sum(w * delta * delta)) * float(np.sum(w * last_delta * last_delta)))
        self._cosines.append(a / d if d > 0 else 0.0)

    def extrapolation(self):
        """``q/(1 - q)`` to apply now, or 0."""
        if len(self._ratios) < MODE_RATIOS:
            return 0.0
        r = np.array(self._ratios[-MODE_RATIOS:])
        q = r[-1]
        if not (MODE_MIN_RATE <= q[0] < 1 and 0 < q[1] < 1):
            return 0.0
        spread = r.max(axis=0) - r.min(axis=0)
        tolerance = MODE_AGREEMENT * (1 - q)
        if np.any(spread > tolerance):
            return 0.0
        if min(self._cosines[-MODE_RATIOS:]) < 1 - tolerance[0]:
            return 0.0
        self.rate = (float(q[0]), float(q[1]))
        return float(q[0] / (1 - q[0]))


#: Successive ratios of changes that must agree before :class:`DominantMode` extrapolates.
MODE_RATIOS = 3
#: Their largest spread, relative to ``1 - q``: the share of the slow mode left after it.
MODE_AGREEMENT = 0.05
#: Below this rate of decay the plain iteration is fast enough.
MODE_MIN_RATE = 0.5

#: The largest element's remaining error, relative to the mean radiosity, may be this many
#: times ``iteration_tolerance`` (see ``_iterate``): 1 % at the default 1e-4. On the classroom
#: that needs about 60 iterations of the last pass where the mean alone stopped after 4.
MAX_NORM_FACTOR = 100.0


class _BlackSurfaces:
    """What black polygons (reflectance 0) change in the closed-leaf row normalisation.

    Links that carry no light (from a black source that does not emit) pass the power oracle at
    whatever level, their form factors unrefined: in a closed box with black walls a floor
    leaf's link to the walls can have F = 0.016 for walls that cover most of its hemisphere,
    and completing that row gives the floor the walls' share from the emitter. The rays of
    :func:`_escape_fraction` measure the share of each leaf's hemisphere that such sides
    cover; 16 rays per leaf make that share too noisy to normalise to, so it only *limits* a
    scale-up: a row is raised at most to what the links from sides that can radiate need to
    cover the rest of the hemisphere. Scenes without a black polygon never build this.
    """

    def __init__(self, silent_share, rho, emission, ss, target, side, area, leaf):
        # per leaf: its polygon side and its area weight in the side's sums
        self._side = np.maximum(side, 0)
        self._weight = np.where(leaf & (side >= 0), area, 0.0)
        self._n_sides = int(self._side.max()) + 1 if len(side) else 0
        self.black_node = rho.max(axis=1) <= 0
        silent_node = self.black_node & (emission.max(axis=1) <= 0)
        self.lit = np.where(silent_node[ss], 0.0, 1.0)            # from sides that can radiate
        # what the links must cover, summed per side: the hemisphere's share that sides which
        # can radiate cover
        self.lit_side = self._on_side(target - silent_share)
        # the limits apply only on sides whose rays met such sides: a black polygon elsewhere
        # (an Emission-shader lamp is black, so is an object in another room) changes nothing
        self.silent_seen = self._on_side(silent_share) > 0

    def _on_side(self, x):
        """Per node: the area-weighted sum of ``x`` over the leaves of its polygon side."""
        sums = np.bincount(self._side, weights=self._weight * x, minlength=self._n_sides)
        return sums[self._side]

    def raise_limit(self, wanted_side, have, seen):
        """Per leaf: at least 1, and ``wanted_side / have`` where that is larger (inf where
        have is 0, or where ``seen`` is False), ``have`` summed over the leaves of a polygon
        side as ``wanted_side`` is (area-weighted): 16 rays per leaf measure a share of 0.2
        within +-0.1, a side's leaves together within a few %."""
        Hv = self._on_side(have)
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(Hv > 0, np.maximum(wanted_side / np.where(Hv > 0, Hv, 1.0), 1.0),
                           np.inf)
        return np.where(seen, lim, np.inf)


def _row_scales(transport, closed, rho, target, black=None, geometric=None):
    """The leaves' form-factor row sums ``row`` (n,) and two sets of row scales for them,
    ``(row, normalised, capped)``.

    ``normalised``: on ``closed`` leaves the row is scaled so that its geometric sum (each
    link's F Vg: ``geometric`` (M,) per link is Vg / V; None: 1) meets ``target`` (the covered
    share of the hemisphere), down, or up by at most MAX_AMBIENT of the hemisphere -- the completion is
    local (the leaf's own links, scaled), not an ambient term shared by all closed leaves (Cohen
    et al. 1988's scene mean), which lights a closed dark room next to a lit one with 5 % of the
    lit room's light (two-rooms test); with black surfaces (``black``, :class:`_BlackSurfaces`)
    black leaves are not normalised (they reflect nothing) and a scale-up is limited as that
    class says. Elsewhere, and everywhere in ``capped``, rows are only capped so that
    rho * row < MAX_CONTRACTION (convergence needs nothing more, and capping rows at 1 would
    remove energy systematically: the hierarchy's row errors are two-sided). No scale has a
    floor: a row covering its hemisphere 4.7 times (the classroom) keeps a gain of 2.3 under a
    floor of 0.5, and the iteration diverges."""
    def row_of(factor):
        return transport.deliver(factor[:, None])[:, 0]

    row = row_of(np.ones(len(transport.recv)))
    row_g = row if geometric is None else row_of(np.asarray(geometric, np.float64))
    row_closed = closed if black is None else closed & ~black.black_node
    with np.errstate(divide="ignore", invalid="ignore"):
        pos = row_g > 0
        safe = np.where(pos, row_g, 1.0)
        xc = np.where(pos, np.minimum(target / safe, (row_g + MAX_AMBIENT) / safe), 1.0)
        if black is not None:
            xc = np.minimum(xc, black.raise_limit(black.lit_side, row_of(black.lit),
                                                  black.silent_seen))
        rr = rho.max(axis=1) * row
        cap = np.where(rr > MAX_CONTRACTION, MAX_CONTRACTION / np.where(rr > 0, rr, 1), 1.0)
    return row, np.where(row_closed, xc, cap), cap


def _extend(B0, n):
    B = np.zeros((n, 3))
    B[: len(B0)] = B0
    return B


def _statistics(h, links, B, H_down, ref, iterations, residual, settings, seconds, peak,
                warnings, sides):
    nd = h.nodes
    n = nd.n
    kind = nd.kind[:n]
    kr = kind[links.recv]; ks = kind[links.src]
    def cnt(m):
        return int(np.count_nonzero(m))
    surf = lambda k: (k == ELEMENT)
    by_kind = {
        "cluster-cluster": cnt((kr == CLUSTER) & (ks == CLUSTER)),
        "cluster-surface": cnt(((kr == CLUSTER) & surf(ks)) | (surf(kr) & (ks == CLUSTER))),
        "surface-surface": cnt(surf(kr) & surf(ks)),
        "lamp": cnt(ks == LAMP),
        "sky": cnt(ks == SKY),
    }
    surface_links = (ks == ELEMENT) | (ks == LAMP) | (ks == SKY)
    fv = (links.flags & FULLY_VISIBLE) > 0
    leaf = (kind == ELEMENT) & (nd.child_start[:n] < 0)
    area = nd.area[:n]
    rho = nd.rho[:n]
    E = nd.emission[:n]
    H = H_down
    emitted_surf = float((E[leaf] * area[leaf, None]).sum() / 3)
    prim = (links.flags & PRIMARY) > 0
    # Power delivered by lamps and the sky to surfaces (their first bounce).
    from_sources = (ks == LAMP) | (ks == SKY)
    w = links.F * links.V
    direct = float(sum((w[from_sources] * B[links.src[from_sources], c] * area[links.recv[from_sources]]).sum()
                       for c in range(3)) / 3)
    absorbed = float((((1 - rho[leaf]) * H[leaf]) * area[leaf, None]).sum() / 3)
    exitant = float((B[leaf] * area[leaf, None]).sum() / 3)
    received = float((H[leaf] * area[leaf, None]).sum() / 3)
    rho_max = float(rho[leaf].max()) if leaf.any() else 0.0
    bound = rho_max / max(1 - rho_max, 1e-12) * residual
    return {
        "polygons": int(h.scene.n_polygons),
        "sides": int(len(sides)),
        "elements": int(np.count_nonzero(kind == ELEMENT)),
        "leaf_elements": int(np.count_nonzero(leaf)),
        "clusters": int(np.count_nonzero(kind == CLUSTER)),
        "links": int(len(links)),
        "links_by_kind": by_kind,
        "fully_visible_share": float(fv[surface_links].mean()) if surface_links.any() else 0.0,
        "fully_visible_links": int(np.count_nonzero(fv)),
        "rays": int(ref.rays),
        "shaft_tests": int(ref.shaft_tests),
        "iterations": int(iterations),
        "residual": float(residual),
        # A non-finite radiosity (an infinite source) makes the relative change 0: not converged.
        "converged": bool(residual < settings.iteration_tolerance and np.isfinite(residual)
                          and np.isfinite(B).all()),
        "error_bound": float(bound),
        "energy": {"emitted_by_surfaces": emitted_surf, "delivered_by_lamps_and_sky": direct,
                   "received": received, "exitant": exitant, "absorbed": absorbed,
                   "escaped": emitted_surf + direct - absorbed},
        "seconds": {k: float(v) for k, v in seconds.items()},
        # None where the platform does not say (core.process_memory)
        "peak_memory_mb": {k: (None if v is None else float(v)) for k, v in peak.items()},
        "warnings": list(warnings),
    }
