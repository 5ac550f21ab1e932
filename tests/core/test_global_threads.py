"""The global pass independent of the thread count and of the chunk sizes (issue 30): the same
solution bit for bit (radiosity; every link's ends, form factor and visibility; where the links
received by clusters hand their light; the pairs found hidden) at 1 and
2 threads and with the refiner's, the visibility rays' and the escape rays' chunks made small
enough that every round is cut into many pieces. Every random number of the global pass is
keyed by what it samples (the pair, pass and round; the leaf), never by the order in which the
work is handed out."""
from __future__ import annotations

import numpy as np
import pytest

from core import clusters, refinement, solver, transport
from core.sampling import keyed_rows, pair_keys, row_uniforms, shuffle_rows, stratify_2d
from core.scene import Scene
from core.settings import SolverSettings
from tools import scenes


def _box_with_clusters():
    """The Cornell box with a ceiling rose and two shelf boards against the back wall: clusters
    that receive, send and touch the walls around them."""
    sc = scenes.cornell_box(32, 32)
    v = sc.poly_vertices.reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    size = hi - lo
    c = lo + size * [0.3, 0.6, 1.0]
    w, t = 0.06 * size[0], 0.01 * size[2]
    rose = scenes.box_faces(c - [w, w, t], c + [w, w, 0], inward=False)
    b0 = scenes.box_faces(lo + size * [0.55, 0.9, 0.5], lo + size * [0.85, 1.0, 0.51], inward=False)
    b1 = scenes.box_faces(lo + size * [0.55, 0.9, 0.56], lo + size * [0.85, 1.0, 0.57], inward=False)
    out = Scene.concat([sc, Scene.from_polygons(np.concatenate([rose, b0, b1]), reflectance=0.7)])
    out.camera = sc.camera
    return out


SETTINGS = dict(refine_tolerance=2e-3, min_element_area=5e-4, importance="camera")


def _solve(threads):
    sol = solver.solve(_box_with_clusters(), SolverSettings(threads=threads, **SETTINGS))
    lk = sol.links
    rc, hp = sol.reception, sol.hidden
    return sol, (sol.B, lk.recv, lk.src, lk.F, lk.V, lk.flags, rc.link, rc.side, rc.share,
                 hp.recv, hp.src, hp.flags)


@pytest.fixture(scope="module")
def reference():
    return _solve(1)


def _same(a, b):
    for x, y in zip(a, b):
        assert x.shape == y.shape
        assert np.array_equal(x, y), np.abs(np.asarray(x, float) - np.asarray(y, float)).max()


def test_the_scene_has_cluster_links_and_rays(reference):
    """The comparison means something: links with a cluster end, partly visible links measured
    by rays, and enough pairs per round for the small chunks below to cut them."""
    sol, (B, recv, src, F, V, flags, *_) = reference
    nd = sol.hierarchy.nodes
    assert ((nd.kind[recv] == refinement.CLUSTER) | (nd.kind[src] == refinement.CLUSTER)).any()
    assert len(sol.reception) > 50            # where clusters' links hand their light, too
    assert ((V > 0) & (V < 1)).sum() > 50
    assert len(recv) > 20 * 64


def test_two_threads_and_small_chunks_give_the_same_solution(reference, monkeypatch):
    """Threads 2, with refiner chunks of 64 pairs, visibility chunks of 100 rays (not a multiple
    of a pair's 16), escape chunks of 37 leaves, and the iteration's sums and projections in
    blocks of 50 entries and 7 pairs: the same bits as one thread and whole rounds."""
    _, ref = reference
    monkeypatch.setattr(refinement, "REFINE_CHUNK", 64)
    monkeypatch.setattr(refinement, "VISIBILITY_CHUNK", 100)
    monkeypatch.setattr(solver, "ESCAPE_CHUNK", 37)
    monkeypatch.setattr(transport, "ROW_SUMS_BLOCK", 50)
    monkeypatch.setattr(clusters, "PROJECTED_BLOCK", 7)
    _, got = _solve(2)
    _same(ref, got)


def test_one_thread_with_other_chunks_gives_the_same_solution(reference, monkeypatch):
    """One thread, different chunk sizes again (refiner 200 pairs, rays 48 per chunk)."""
    _, ref = reference
    monkeypatch.setattr(refinement, "REFINE_CHUNK", 200)
    monkeypatch.setattr(refinement, "VISIBILITY_CHUNK", 48)
    _, got = _solve(1)
    _same(ref, got)


def test_keyed_rows_do_not_depend_on_the_batch():
    """A pair's numbers are a function of (seed, stream, pair, number) alone, whatever other
    pairs are drawn with it; and they keep the stratification: one jittered sample per cell."""
    r = np.array([3, 9, 3, 70000]); s = np.array([5, 5, 6, 2])
    rows = keyed_rows(1, (7, 1, 2), pair_keys(r, s))
    alone = keyed_rows(1, (7, 1, 2), pair_keys(r[2:3], s[2:3]))
    assert np.array_equal(row_uniforms(rows, 16, 16)[2], row_uniforms(alone, 16, 16)[0])
    assert not np.array_equal(row_uniforms(rows, 0, 16)[0], row_uniforms(rows, 0, 16)[2])
    other = keyed_rows(1, (7, 2, 2), pair_keys(r, s))            # another pass
    assert not np.array_equal(row_uniforms(rows, 0, 4), row_uniforms(other, 0, 4))
    k = 4
    u, v = stratify_2d(row_uniforms(rows, 0, 16), row_uniforms(rows, 16, 16), k)
    u, v = shuffle_rows(row_uniforms(rows, 32, 16), u, v)
    cells = np.sort((np.floor(u * k) + k * np.floor(v * k)).astype(int), axis=1)
    assert (cells == np.arange(k * k)).all()


@pytest.mark.parametrize("block, threads", [(1, 1), (5, 3), (1 << 16, 2)])
def test_row_sums_are_the_same_bits_in_any_blocks(block, threads, monkeypatch):
    """The iteration's sums into receivers (:class:`core.transport.RowSums`): each target's sum
    the same bits whatever the block size and thread count, and equal to a plain scatter-add
    to round-off; targets without entries get nothing."""
    rng = np.random.default_rng(3)
    target = rng.integers(0, 500, 20000) * 2                 # odd rows get no entry
    source = rng.integers(0, 3000, 20000)
    coef = rng.random(20000)
    x = rng.random((3000, 3))
    want = np.zeros((1000, 3))
    np.add.at(want, target, coef[:, None] * x[source])
    ref = transport.RowSums(target, source, coef).add_to(np.zeros((1000, 3)), x)
    monkeypatch.setattr(transport, "ROW_SUMS_BLOCK", block)
    got = transport.RowSums(target, source, coef, threads=threads).add_to(np.zeros((1000, 3)), x)
    assert np.array_equal(got, ref)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    assert not got[1::2].any()
