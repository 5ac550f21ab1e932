"""Settings of the two passes, and the progress / cancel protocol every long core call follows.

The Blender side maps its PropertyGroup onto these dataclasses; tests and the CLI build them
directly. Defaults are the product's defaults.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass


class Cancelled(Exception):
    """Raised inside a core call when its ``cancel`` event is set; nothing was returned."""


@dataclass
class SolverSettings:
    """Global pass (hierarchical radiosity with clustering).

    refine_tolerance : power oracle threshold, as a fraction of the scene's total emitted power:
        a link is refined while its transported-power uncertainty exceeds this share (refining
        for the camera: while the change it could make to the image, importance-weighted,
        exceeds this share of the image's mean reflected radiosity). Smaller is slower and more
        accurate.
    min_element_area : smallest element, as a fraction of the scene's total surface area (for
        the camera: of the area the image is spread over, see ``importance``).
    iteration_tolerance : stop iterating when the bound on the remaining error of the leaf
        radiosities, relative to the scene's mean radiosity, falls below this area-weighted,
        and below 100 times this (``core.solver.MAX_NORM_FACTOR``) at every leaf.
    max_iterations : hard stop for the solve loop (reported as not converged).
    refine_passes : solve-refine-solve cycles of Hanrahan et al. 1991. Pass 1 refines against
        the emitters' power and an ambient guess for every other surface's radiosity; each
        later pass solves, then re-refines the links whose error with the solved radiosity
        still exceeds the threshold. The stopping rule is this count (default 2: on the Cornell
        box the second pass adds 3.8 % to the links, a third 0.04 %).
    row_normalisation : on leaves whose whole hemisphere sees surfaces (closed rooms), scale
        the links' form-factor rows to that covered share (``core.solver._RowScales``): a
        safety net for furnaces at reflectance near 1 where the links are too coarse; off, rows
        are only kept below ``core.solver.MAX_CONTRACTION``.
        ``stats['row_correction']`` says how much it corrects (or, off, would).
    visibility_rays : stratified rays per partially visible surface link.
    memory_budget_mb : refinement stops (with a warning) before links and elements exceed it.
    sky_resolution : cube-map cells per cube face edge for a textured sky (1 for constant).
    seed : random seed of visibility sampling (results are reproducible).
    importance : "scene" refines for every surface alike (bakes, any view); "camera" refines for
        the scene camera's image (Smits, Arvo & Salesin 1992, :mod:`core.importance`): the first
        pass as "scene" (at a coarser threshold), every later one (at least one) weighs each
        link's error by its receiver's view importance against ``refine_tolerance`` times the
        image's mean reflected radiosity. A solution refined for one camera is valid for any
        view but accurate for that one.
    threads : worker threads (0: one per core, :func:`worker_threads`). The solution does not
        depend on it, so :meth:`to_json` (the solution cache's key) leaves it out.
    """

    refine_tolerance: float = 2e-4
    min_element_area: float = 2e-5
    iteration_tolerance: float = 1e-4
    max_iterations: int = 2000
    refine_passes: int = 2
    row_normalisation: bool = False
    visibility_rays: int = 16
    memory_budget_mb: float = 4096.0
    sky_resolution: int = 4
    seed: int = 1
    importance: str = "scene"
    threads: int = 0

    def to_json(self) -> str:
        """The settings the solution depends on, as JSON: every field but ``threads``."""
        d = dataclasses.asdict(self)
        d.pop("threads", None)
        return json.dumps(d, sort_keys=True)

    @property
    def visibility_grid(self) -> int:
        """Side k of the k x k grid of stratified rays per link (``visibility_rays`` rounded
        to a square, at least 1): a link's stored V is measured by k * k rays."""
        return max(int(round(float(self.visibility_rays) ** 0.5)), 1)

    @classmethod
    def from_json(cls, text: str) -> "SolverSettings":
        """The settings :meth:`to_json` wrote (unknown keys ignored, missing ones default)."""
        d = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


METHODS = ("A", "B", "C", "D", "E", "F")
#: How E and F share their ray budget among the links (LocalPassSettings.ray_allocation).
RAY_ALLOCATIONS = ("contribution", "uncertainty")


@dataclass
class LocalPassSettings:
    """Local pass (per-point irradiance reusing the links), methods A-F.

    method : 'A' leaf radiosity, 'B' point form factors + stored visibility, 'C' also visibility
        by rays for every link, 'D' rays only for primary sources, 'E' a budget of
        ``rays`` per point importance-sampled over the links, 'F' as E but fully visible links
        use B and get no rays. 'A_SMOOTH' is A interpolated between neighbouring elements.
    rays : ray budget per point (E, F; with ray_allocation 'uncertainty' the mean over the
        points) or rays per link (C, D).
    samples_per_pixel : camera samples per pixel (stratified, box filter).
    uniform_share : share of E/F's ray budget spread uniformly over the sampled links so that no
        contributing link has probability 0.
    ray_allocation : how E and F share their budget among the links: 'contribution' (the
        paper's equation 5: in proportion to each link's stored contribution B F V) or
        'uncertainty' (in proportion to B F sqrt(V' (1 - V')), the standard deviation of a ray's
        answer, with V' the stored visibility by Laplace's rule over the global pass's rays:
        rays go where the visibility is in doubt, not to links every ray already passed); with
        'uncertainty' the points of one call (a render's pixels, a bake's texels, a mesh's
        vertices) share its budget too: ``rays`` per point on average over the points with
        something to sample, more where a leaf's summed spread is larger, at least 1.
    seed : random seed (results are reproducible).
    chunk_pairs : bound on (point, link) pairs held in memory at once (per thread; a chunk holds
        at least one sampling group, ``core.local_pass.shading.GROUP_PAIRS``).
    threads : worker threads (0: one per core, :func:`worker_threads`).

    Results depend on neither ``threads`` nor ``chunk_pairs`` (see
    :mod:`core.local_pass.shading`).
    """

    method: str = "F"
    rays: int = 16
    samples_per_pixel: int = 4
    uniform_share: float = 0.1
    ray_allocation: str = "contribution"
    seed: int = 1
    chunk_pairs: int = 4_000_000
    threads: int = 0


def worker_threads(threads: int) -> int:
    """The number of worker threads a ``threads`` setting asks for: itself when positive, one
    per core (``os.cpu_count()``, at least 1) for 0. ValueError, naming the setting, when
    negative."""
    n = int(threads)
    if n < 0:
        raise ValueError(f"threads must be 0 (one per core) or more, got {threads}")
    return n if n > 0 else max(os.cpu_count() or 1, 1)


def validate_local(settings: "LocalPassSettings") -> None:
    """Raise :class:`core.scene.SceneError` for local-pass settings that cannot be used."""
    from .scene import SceneError
    problems = []
    if str(settings.method).upper() not in METHODS + ("A_SMOOTH",):
        problems.append(f"unknown local-pass method {settings.method!r}; use one of A-F")
    if int(settings.samples_per_pixel) < 1:
        problems.append("samples per pixel must be at least 1")
    if int(settings.seed) < 0:
        problems.append(f"the seed must be 0 or more, got {settings.seed}")
    if str(settings.method).upper() in "CDEF" and int(settings.rays) < 1:
        problems.append("the local pass needs at least 1 ray per point for methods C-F")
    if str(settings.ray_allocation) not in RAY_ALLOCATIONS:
        problems.append(f"unknown ray allocation {settings.ray_allocation!r}; use one of "
                        + ", ".join(RAY_ALLOCATIONS))
    if not (0.0 <= float(settings.uniform_share) <= 1.0):
        problems.append("the uniform share must be between 0 and 1")
    if int(settings.threads) < 0:
        problems.append(f"threads must be 0 (one per core) or more, got {settings.threads}")
    if problems:
        raise SceneError("; ".join(problems))


def report(progress, phase: str, fraction: float) -> None:
    """Call ``progress(phase, fraction)`` if a callback was given."""
    if progress is not None:
        progress(phase, float(min(max(fraction, 0.0), 1.0)))


def stage_spans(weights):
    """Where each stage of a job starts on a 0..1 bar and how much of it it takes: ``weights``
    lists (stage, weight) in the order the stages run; returns ({stage: start},
    {stage: share})."""
    total = float(sum(w for _, w in weights)) or 1.0
    start, share, acc = {}, {}, 0.0
    for name, w in weights:
        start[name], share[name] = acc / total, w / total
        acc += w
    return start, share


class StagedProgress:
    """One fraction over a job's stages that never goes back, for a ``progress(phase,
    fraction)`` callback.

    ``weights`` lists (stage, weight) in the order the stages run, each weight a rough share
    of the job's time. :meth:`stage` gives the callback one stage reports its own 0..1 to; that
    is mapped into the stage's share of the whole, and ``progress`` receives the stage's label
    (with the sub-step a stage names, when it is not the stage itself) and the job's fraction
    so far, which is never less than before (a stage's own estimate may be revised down).
    """

    def __init__(self, progress, weights, labels=None):
        self.progress = progress
        self.start, self.share = stage_spans(weights)
        self.labels = dict(labels or {})
        self.done = 0.0

    def stage(self, name):
        label = self.labels.get(name, name)

        def callback(sub, fraction):
            f = self.start[name] + self.share[name] * min(max(float(fraction), 0.0), 1.0)
            self.done = max(self.done, f)
            text = label if not sub or label.startswith(sub) else f"{label} {sub}"
            report(self.progress, text, self.done)
        return callback

    def finish(self, label):
        self.done = 1.0
        report(self.progress, label, 1.0)


def check_cancel(cancel) -> None:
    """Raise :class:`Cancelled` if ``cancel`` (anything with ``is_set()``) is set."""
    if cancel is not None and cancel.is_set():
        raise Cancelled()


def in_order(work, count: int, threads: int):
    """Yield ``work(i)`` for i in range(count), in order, computed on up to ``threads`` threads
    (numpy and Embree release the GIL in the heavy parts). If a call raises (e.g.
    :class:`Cancelled`), the calls not started yet are dropped and the error propagates."""
    if threads <= 1 or count <= 1:
        for i in range(count):
            yield work(i)
        return
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=threads) as pool:
        futures = [pool.submit(work, i) for i in range(count)]
        try:
            for fu in futures:
                yield fu.result()
        finally:
            for fu in futures:
                fu.cancel()
