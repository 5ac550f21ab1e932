"""Throughput and accuracy of core.form_factors on this machine.

Run: ``.venv/py311/bin/python bench/bench_form_factors.py [--quick]``

Prints point-to-polygon evaluations per second, element-to-element estimates per second for each
receiver Gauss order with the relative error against an order-24 reference (the accuracy/speed
trade-off of ``order``), the automatic order, the cheap disc form and its switch criterion, and
cluster estimates. Timings are the best of a few repeats (the machine is shared).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from core.form_factors import (  # noqa: E402
    CHEAP_ERR_C, cheap_error_estimate, cluster_form_factor, directions_to_polygon_at_infinity,
    element_to_element, element_to_element_auto, element_to_element_cheap, point_to_polygon,
)
from core.quadrature import auto_order  # noqa: E402
from core.geometry import polygon_normals_areas  # noqa: E402


def best_time(fn, repeats=3):
    best = np.inf
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def random_rotations(rng, n):
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    det = np.linalg.det(q)
    q[det < 0] *= -1
    return q


def random_polygons(rng, n, size):
    """Planar convex quads (half) and triangles (half), random orientation, centred at 0."""
    sx = size * 10 ** rng.uniform(-1, 0, n)
    sy = size * 10 ** rng.uniform(-1, 0, n)
    base = np.zeros((n, 4, 3))
    base[:, 0, :2] = np.stack([-sx, -sy], 1)
    base[:, 1, :2] = np.stack([sx, -sy], 1)
    base[:, 2, :2] = np.stack([sx, sy], 1)
    base[:, 3, :2] = np.stack([-sx, sy], 1)
    nv = np.where(np.arange(n) % 2 == 0, 4, 3)
    base[nv == 3, 3] = base[nv == 3, 2]
    Q = random_rotations(rng, n)
    return np.einsum("nij,nkj->nki", Q, base), nv


def reverse_where(P, nv, m):
    """Reverse the winding of padded polygons where m (triangles keep slot 3 = slot 2)."""
    P = P.copy()
    q, t = m & (nv == 4), m & (nv == 3)
    P[q] = P[q][:, [0, 3, 2, 1]]
    P[t] = P[t][:, [0, 2, 1, 1]]
    return P


def pairs_at_gap(rng, n, glo, ghi):
    """Receiver/source pairs whose gap (d - r_r - r_s) / r_r is uniform in [glo, ghi]."""
    R, rn = random_polygons(rng, n, 1.0)
    S, sn = random_polygons(rng, n, rng.uniform(0.2, 1.5, n))
    rr = np.linalg.norm(R, axis=2).max(axis=1)
    rs = np.linalg.norm(S, axis=2).max(axis=1)
    d = rng.uniform(glo, ghi, n) * rr + rr + rs
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    S = S + (d[:, None] * u)[:, None]
    # Orient both to face each other (one-sided), so that relative errors mean something.
    nr, _ = polygon_normals_areas(R, rn)
    ns, _ = polygon_normals_areas(S, sn)
    S = reverse_where(S, sn, np.einsum("ij,ij->i", ns, u) > 0)
    R = reverse_where(R, rn, np.einsum("ij,ij->i", nr, u) < 0)
    return R, rn, S, sn


def main(quick=False):
    rng = np.random.default_rng(0)
    print(f"numpy {np.__version__}, python {sys.version.split()[0]}")

    # ---------------------------------------------------------------- point to polygon
    N = 100_000 if quick else 400_000
    X = rng.normal(size=(N, 3))
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    V, nv = random_polygons(rng, N, 0.5)
    V = V + X[:, None] + rng.normal(size=(N, 1, 3)) * 2.0
    nS, _ = polygon_normals_areas(V, nv)
    # Orient each source towards its point (the local pass only evaluates facing links).
    V = reverse_where(V, nv, np.einsum("ij,ij->i", nS, X - V[:, 0]) < 0)
    nS, _ = polygon_normals_areas(V, nv)
    d = np.einsum("ij,ikj->ik", n, V - X[:, None])
    clipped = (d.min(1) < 0) & (d.max(1) > 0)
    dt, F = best_time(lambda: point_to_polygon(X, n, V, nv, poly_normals=nS))
    print(f"\npoint_to_polygon: {N / dt / 1e6:.2f} M evaluations/s "
          f"({N} facing pairs, {clipped.mean():.0%} straddle the horizon, normals given)")
    dt2, _ = best_time(lambda: point_to_polygon(X, n, V, nv))
    print(f"point_to_polygon, normals computed: {N / dt2 / 1e6:.2f} M/s")
    allin = d.min(1) >= 0
    dt3, _ = best_time(lambda: point_to_polygon(X[allin], n[allin], V[allin], nv[allin],
                                                poly_normals=nS[allin]))
    print(f"point_to_polygon, no clipping needed: {allin.sum() / dt3 / 1e6:.2f} M/s")
    dirs = rng.normal(size=(N, 4, 3))
    dt4, _ = best_time(lambda: directions_to_polygon_at_infinity(n, dirs))
    print(f"directions_to_polygon_at_infinity: {N / dt4 / 1e6:.2f} M/s")

    # ---------------------------------------------------------------- element to element
    M = 2000 if quick else 6000
    classes = [(8, 30), (2, 8), (0.5, 2), (0.1, 0.5), (0.0, 0.1)]
    orders = (1, 2, 3, 4, 5, 6, 8, 10)
    print(f"\nelement_to_element, {M} pairs per gap class g = (d - r_r - r_s) / r_r; relative "
          "error vs order 24: 50th / 99th percentile / max")
    data = []
    for glo, ghi in classes:
        R, rn, S, sn = pairs_at_gap(rng, M, glo, ghi)
        ref, _ = element_to_element(R, rn, S, sn, order=24)
        ok = ref > 1e-9
        data.append((R[ok], rn[ok], S[ok], sn[ok], ref[ok]))
    header = "order  pairs/s   " + "  ".join(f"g in [{a:g},{b:g}]".ljust(24) for a, b in classes)
    print(header)
    for q in orders + ("auto",):
        rates = []
        cols = []
        for R, rn, S, sn, ref in data:
            o = None if q == "auto" else q
            dt, (F, _) = best_time(lambda: element_to_element(R, rn, S, sn, order=o), repeats=2)
            rates.append(len(ref) / dt)
            e = np.abs(F / ref - 1)
            cols.append(f"{np.median(e):.0e}/{np.percentile(e, 99):.0e}/{e.max():.0e}".ljust(24))
        print(f"{str(q):6s} {np.mean(rates):8.0f}   " + "  ".join(cols))
    R, rn, S, sn, _ = data[0]
    print("auto orders chosen per class: " + ", ".join(
        f"[{a:g},{b:g}]: {np.bincount(auto_order(*dd[:4]), minlength=9)[1:].tolist()}"
        for (a, b), dd in zip(classes, data)))

    # ---------------------------------------------------------------- cheap form and switch
    R, rn, S, sn = pairs_at_gap(rng, 3 * M, 2, 200)
    dt, (Fc, _) = best_time(lambda: element_to_element_cheap(R, rn, S, sn))
    print(f"\nelement_to_element_cheap: {len(R) / dt / 1e6:.2f} M estimates/s")
    e = cheap_error_estimate(R, rn, S, sn)
    Fx, _ = element_to_element(R, rn, S, sn, order=8)
    ok = np.isfinite(e) & (Fx > 0)
    ratio = np.abs(Fc[ok] / Fx[ok] - 1) / e[ok]
    print(f"switch criterion: |F_cheap / F - 1| / e over {ok.sum()} usable pairs: "
          f"50th {np.median(ratio):.2f}, 99th {np.percentile(ratio, 99):.2f}, max {ratio.max():.2f} "
          f"(CHEAP_ERR_C = {CHEAP_ERR_C})")
    for tol in (1e-2, 1e-3, 1e-4):
        dt, (Fa, _, cheap) = best_time(lambda: element_to_element_auto(R, rn, S, sn, rel_tol=tol),
                                       repeats=2)
        err = np.abs(Fa[cheap] / Fx[cheap] - 1) if cheap.any() else np.zeros(1)
        print(f"element_to_element_auto(rel_tol={tol:g}): {len(R) / dt:.0f} pairs/s, "
              f"{cheap.mean():.0%} cheap, max cheap error {err.max():.1e}")

    # ---------------------------------------------------------------- clusters
    K = 1_000_000 if not quick else 200_000
    c1 = rng.normal(size=(K, 3))
    c2 = rng.normal(size=(K, 3)) * 5
    n1 = rng.normal(size=(K, 3))
    n1 /= np.linalg.norm(n1, axis=1)[:, None]
    n2 = rng.normal(size=(K, 3))
    n2 /= np.linalg.norm(n2, axis=1)[:, None]
    A1 = rng.uniform(0.1, 2, K)
    A2 = rng.uniform(0.1, 2, K)
    k1 = rng.random(K) < 0.5
    k2 = rng.random(K) < 0.5
    dt, _ = best_time(lambda: cluster_form_factor(c1, n1, A1, k1, c2, n2, A2, k2))
    print(f"\ncluster_form_factor: {K / dt / 1e6:.2f} M estimates/s")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
