"""Results independent of the thread count and of the chunk size (issue 30): the same image,
lightmap and vertex colours bit for bit at 1, 2 and 3 threads and at two ``chunk_pairs``, for
every local-pass method. The sampling groups are made small (``GROUP_PAIRS``) so that these tiny
calls have several groups, which the chunks then cut in different places; each run starts
from a fresh :class:`core.local_pass.LocalPass`, so the form-factor fits are computed again on
that run's threads (in parts small enough for every thread to get some)."""
from __future__ import annotations

import numpy as np
import pytest

from core import bake, camera, render, solver
from core.local_pass import allocation, fits, shading
from core.geometry import polygon_normals_areas
from core.local_pass import shade_points
from core.settings import LocalPassSettings, SolverSettings, validate_local, worker_threads
from core.hierarchy import ELEMENT
from core.scene import SceneError
from tools import scenes

FAST = SolverSettings(refine_tolerance=1e-3, min_element_area=1e-3)
#: (threads, chunk_pairs) of the runs compared: 1, 2 and 3 threads, two chunk sizes.
RUNS = ((1, 4_000_000), (2, 3_000), (3, 4_000_000))
GROUP = 2_000


@pytest.fixture(scope="module")
def box():
    sc = scenes.cornell_box(20, 20)
    return sc, solver.solve(sc, FAST)


@pytest.fixture
def small_groups(monkeypatch):
    """Small sampling groups, and the form-factor fits in parts of 64 (on as many threads)."""
    monkeypatch.setattr(shading, "GROUP_PAIRS", GROUP)
    monkeypatch.setattr(fits, "FIT_PART", 64)


def fresh(sol):
    """Drop the solution's cached local pass (and with it the fits)."""
    if hasattr(sol, "_local_pass"):
        del sol._local_pass


def test_the_box_has_hidden_pairs_whose_light_the_runs_gather(box):
    """The runs below compare the hidden pairs' light too (:mod:`core.local_pass.hidden`)."""
    sc, sol = box
    assert len(sol.hidden) > 100
    fresh(sol)
    r = shade_points(sol, *hidden_points(sol), LocalPassSettings(method="F", rays=4))
    assert r.stats["hidden_rays"] > 0


def hidden_points(sol):
    """Points (centroids of the leaves) that hidden pairs reach, with normals and polygons."""
    nd = sol.nodes
    h = sol.hierarchy
    leaf = np.nonzero((nd.kind[: nd.n] == ELEMENT) & (nd.child_start[: nd.n] < 0))[0]
    pts = nd.centroid[leaf]
    return pts, nd.normal[leaf], h.sides.polygon[nd.side[leaf]]


def same_for_every_run(compute):
    """``compute(threads, chunk_pairs) -> (array, stats)`` for each of RUNS: the arrays are
    equal bit for bit, and the runs did cut the work differently."""
    out = [compute(t, c) for t, c in RUNS]
    first, st0 = out[0]
    assert st0["sampling_groups"] > 1
    for arr, st in out[1:]:
        assert arr.shape == first.shape
        np.testing.assert_array_equal(arr, first)
        assert st["sampling_groups"] == st0["sampling_groups"]
    chunks = [st["chunks"] for _, st in out]
    assert len(set(chunks)) > 1, chunks
    assert np.isfinite(first).all() and first.max() > 0
    return first


METHODS = [("B", "contribution"), ("C", "contribution"), ("D", "contribution"),
           ("E", "contribution"), ("E", "uncertainty"), ("F", "contribution"),
           ("F", "uncertainty")]


@pytest.mark.parametrize("method,allocation", METHODS)
def test_render_is_the_same_at_any_threads_and_chunks(box, small_groups, method, allocation):
    sc, sol = box

    def run(threads, chunk_pairs):
        fresh(sol)
        s = LocalPassSettings(method=method, rays=4, ray_allocation=allocation,
                              samples_per_pixel=2, threads=threads, chunk_pairs=chunk_pairs)
        return render.render_image(sol, sc.camera, s)

    img = same_for_every_run(run)
    # a different seed gives a different image (so equal images above are not vacuous)
    if method != "B":
        fresh(sol)
        other, _ = render.render_image(sol, sc.camera, LocalPassSettings(
            method=method, rays=4, ray_allocation=allocation, samples_per_pixel=2, seed=2))
        assert not np.array_equal(other, img)


@pytest.mark.parametrize("method", ["A", "A_SMOOTH"])
def test_methods_without_rays_render_the_same_at_any_threads(box, method):
    """A and A_SMOOTH have no chunks; their images (coverage and edges on the threads) are
    the same at 1, 2 and 3 threads."""
    sc, sol = box
    imgs = [render.render_image(sol, sc.camera, LocalPassSettings(method=method,
                                                                  threads=t))[0]
            for t in (1, 2, 3)]
    assert imgs[0].max() > 0
    for im in imgs[1:]:
        np.testing.assert_array_equal(im, imgs[0])


def test_camera_samples_are_keyed_by_pixel():
    """A pixel's camera samples are the same whichever pixels are sampled with it."""
    u, v, pix = camera.pixel_samples(8, 6, 4, (3, render.EDGE_STREAM))
    sub = np.array([5, 17, 40])
    u2, v2, pix2 = camera.pixel_samples(8, 6, 4, (3, render.EDGE_STREAM), sub)
    at = (sub[:, None] * 4 + np.arange(4)).ravel()
    np.testing.assert_array_equal(u2, u[at])
    np.testing.assert_array_equal(v2, v[at])
    np.testing.assert_array_equal(pix2, pix[at])
    # inside its pixel, one sample per stratum of the 2 x 2 grid
    fx, fy = u * 8 - pix % 8, v * 6 - pix // 8
    assert np.all((fx >= 0) & (fx < 1) & (fy >= 0) & (fy < 1))
    cell = (fx * 2).astype(int) + 2 * (fy * 2).astype(int)
    assert np.array_equal(np.sort(cell.reshape(-1, 4), axis=1), np.tile(np.arange(4), (48, 1)))
    u3, _, _ = camera.pixel_samples(8, 6, 4, (4, render.EDGE_STREAM))
    assert not np.array_equal(u3, u)


def lightmap_triangles(sc, polys, cells):
    """Triangles of the polygons ``polys``, each polygon laid out in its own cell of a
    ``cells`` x ``cells`` lightmap (a margin of a tenth of a cell): uv, positions, normals,
    polygon ids."""
    normal, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    uv, pos, nrm, poly = [], [], [], []
    corner = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    for i, p in enumerate(polys):
        cell = (np.array([i % cells, i // cells]) + corner) / cells
        v = sc.poly_vertices[p]
        tris = [(0, 1, 2)] if sc.poly_nverts[p] == 3 else [(0, 1, 2), (0, 2, 3)]
        for t in tris:
            uv.append(cell[list(t)]); pos.append(v[list(t)])
            nrm.append(np.tile(normal[p], (3, 1))); poly.append(p)
    return np.array(uv), np.array(pos), np.array(nrm), np.array(poly)


@pytest.mark.parametrize("method,allocation", [("C", "contribution"), ("F", "uncertainty")])
def test_lightmap_is_the_same_at_any_threads_and_chunks(box, small_groups, method, allocation):
    sc, sol = box
    polys = np.arange(min(sc.n_polygons, 9))
    uv, pos, nrm, poly = lightmap_triangles(sc, polys, 3)

    def run(threads, chunk_pairs):
        fresh(sol)
        s = LocalPassSettings(method=method, rays=4, ray_allocation=allocation,
                              threads=threads, chunk_pairs=chunk_pairs)
        lm = bake.bake_lightmap(sol, uv, pos, nrm, poly, 24, s, return_details=True)
        return lm.image, lm.stats

    same_for_every_run(run)


@pytest.mark.parametrize("method,allocation", [("E", "contribution"), ("F", "uncertainty")])
def test_vertex_colours_are_the_same_at_any_threads_and_chunks(box, small_groups, method,
                                                               allocation):
    """As the vertex bake calls the local pass: every polygon's corners (pulled 1 % towards
    its centroid), in the order given (no sequence)."""
    sc, sol = box
    normal, _ = polygon_normals_areas(sc.poly_vertices, sc.poly_nverts)
    V, nv = sc.poly_vertices, sc.poly_nverts
    cen = np.array([V[p, :nv[p]].mean(axis=0) for p in range(sc.n_polygons)])
    poly = np.concatenate([np.full(nv[p], p) for p in range(sc.n_polygons)])
    corner = np.concatenate([V[p, :nv[p]] for p in range(sc.n_polygons)])
    pts = corner + 0.01 * (cen[poly] - corner)

    def run(threads, chunk_pairs):
        fresh(sol)
        s = LocalPassSettings(method=method, rays=4, ray_allocation=allocation,
                              threads=threads, chunk_pairs=chunk_pairs)
        r = shade_points(sol, pts, normal[poly], poly, s)
        return r.radiosity, r.stats

    same_for_every_run(run)


def test_threads_setting():
    """0 is one thread per core; a negative count is an error that names the setting."""
    import os
    assert worker_threads(0) == max(os.cpu_count() or 1, 1)
    assert worker_threads(3) == 3
    with pytest.raises(ValueError, match="threads must be 0"):
        worker_threads(-2)
    with pytest.raises(SceneError, match="threads must be 0 .* got -1"):
        validate_local(LocalPassSettings(threads=-1))
    # the solver's threads do not change the solution, so not its cache key either
    assert SolverSettings(threads=4).to_json() == SolverSettings().to_json()
    assert "threads" not in SolverSettings().to_json()
    assert SolverSettings.from_json(SolverSettings(seed=3).to_json()) == SolverSettings(seed=3)


def test_a_cdf_is_summed_over_its_own_entries_alone():
    """Each segment's cumulative sums are those of np.cumsum over the segment by itself, bit
    for bit, wherever it lies (a running sum through every segment before it, minus their
    total, is not); and the search within segments is searchsorted's."""
    rng = np.random.default_rng(7)
    count = rng.integers(0, 70, 400)
    count[::37] = 300
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    prob = rng.random(int(count.sum())) ** 3
    cdf = allocation.segment_cumsum(prob, start, count)
    naive = np.cumsum(prob) - np.repeat(np.cumsum(prob)[start - 1] * (start > 0), count)
    assert not np.array_equal(naive, cdf)
    for s, c in zip(start, count):
        np.testing.assert_array_equal(cdf[s:s + c], np.cumsum(prob[s:s + c]))
    seg = rng.integers(0, len(count), 5000)
    seg = seg[count[seg] > 0]
    r = rng.random(len(seg)) * cdf[start[seg] + count[seg] - 1] * 1.1
    k = allocation.segment_search(cdf, start[seg], start[seg] + count[seg], r)
    want = [s + np.searchsorted(cdf[s:s + c], x, side="right")
            for s, c, x in zip(start[seg], count[seg], r)]
    np.testing.assert_array_equal(k, want)
