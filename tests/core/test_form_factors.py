"""Form factors against closed forms, independent numerical integration and invariants.

Reference values: ../shared/paper/local_pass.md section 5 and issue 3. Closed forms from Howell's
catalogue of configuration factors (B-? point cases, C-11 parallel rectangles, C-14 perpendicular
rectangles with a common edge, C-41 coaxial discs).
"""
import numpy as np
import pytest

from core.form_factors import (
    CHEAP_ERR_C, cheap_error_estimate, cluster_form_factor, directions_to_polygon_at_infinity,
    element_to_element, element_to_element_auto, element_to_element_cheap, point_to_polygon,
)
from core.quadrature import graded_receiver_quadrature, receiver_quadrature, touching_side
from core.geometry import polygon_centroids, polygon_normals_areas

UP = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------ closed forms
def ff_point_corner(a, b, h):
    """Point at height h under the corner of a parallel a x b rectangle (facing it)."""
    A, B = a / h, b / h
    return (A / np.sqrt(1 + A * A) * np.arctan(B / np.sqrt(1 + A * A))
            + B / np.sqrt(1 + B * B) * np.arctan(A / np.sqrt(1 + B * B))) / (2 * np.pi)


def ff_point_regular_ngon(N, R, h):
    """Point on the axis of a regular N-gon (circumradius R) at height h, derived per edge: the
    planes through the point and the spokes are perpendicular to the receiver, each rim edge
    subtends 2 atan(half edge / distance to the edge) with a cosine p / sqrt(h^2 + p^2)."""
    p = R * np.cos(np.pi / N)
    q = np.sqrt(h * h + p * p)
    return N / np.pi * np.arctan(R * np.sin(np.pi / N) / q) * p / q


def ff_parallel_rects(a, b, c):
    X, Y = a / c, b / c
    return 2 / (np.pi * X * Y) * (
        np.log(np.sqrt((1 + X * X) * (1 + Y * Y) / (1 + X * X + Y * Y)))
        + X * np.sqrt(1 + Y * Y) * np.arctan(X / np.sqrt(1 + Y * Y))
        + Y * np.sqrt(1 + X * X) * np.arctan(Y / np.sqrt(1 + X * X))
        - X * np.arctan(X) - Y * np.arctan(Y))


def ff_perpendicular_common_edge(W, H):
    """From the W x 1 rectangle (W across the common edge of length 1) to the H x 1 one."""
    w2, h2 = W * W, H * H
    a = (1 + w2) * (1 + h2) / (1 + w2 + h2)
    b = (w2 * (1 + w2 + h2) / ((1 + w2) * (w2 + h2))) ** w2
    c = (h2 * (1 + h2 + w2) / ((1 + h2) * (h2 + w2))) ** h2
    return (W * np.arctan(1 / W) + H * np.arctan(1 / H)
            - np.sqrt(h2 + w2) * np.arctan(1 / np.sqrt(h2 + w2)) + 0.25 * np.log(a * b * c)) / (np.pi * W)


def ff_coaxial_discs(r1, r2, h):
    R1, R2 = r1 / h, r2 / h
    X = 1 + (1 + R2 * R2) / (R1 * R1)
    return 0.5 * (X - np.sqrt(X * X - 4 * (R2 / R1) ** 2))


def gauss_rect_integral(f, x0, x1, y0, y1, q=48):
    x, w = np.polynomial.legendre.leggauss(q)
    xs = 0.5 * (x1 - x0) * (x + 1) + x0
    ys = 0.5 * (y1 - y0) * (x + 1) + y0
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return (f(X, Y) * np.outer(w, w)).sum() * 0.25 * (x1 - x0) * (y1 - y0)


# ------------------------------------------------------------------------------ builders
def quad(*v):
    return np.array(v, float)[None]


def unit_square(z=0.0, facing_down=False):
    v = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], float)
    return (v[[0, 3, 2, 1]] if facing_down else v)[None]


def p2p(x, n, V, nv=4, **kw):
    V = np.asarray(V, float)
    return point_to_polygon(np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(n, float)),
                            V, np.broadcast_to(nv, (len(V),)), **kw)


def fan(N, R, z, facing_down, equal_area=False, center=(0.0, 0.0)):
    """A regular N-gon of circumradius R (or the N-gon of the disc's area) as N triangles."""
    a = np.linspace(0, 2 * np.pi, N + 1)
    if equal_area:
        R = R * np.sqrt(2 * np.pi / (N * np.sin(2 * np.pi / N)))
    P = np.stack([center[0] + R * np.cos(a), center[1] + R * np.sin(a), np.full(N + 1, z)], 1)
    T = np.zeros((N, 4, 3))
    T[:, 0] = [center[0], center[1], z]
    T[:, 1], T[:, 2], T[:, 3] = P[:-1], P[1:], P[1:]
    return T[:, [0, 2, 1, 1]] if facing_down else T


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ------------------------------------------------------------------------------ point cases
def test_point_under_corner_of_unit_square():
    F = p2p([0, 0, 0], UP, unit_square(1.0, facing_down=True))[0]
    assert F == pytest.approx(0.1385316, abs=5e-8)
    assert F == pytest.approx(ff_point_corner(1, 1, 1), rel=1e-12)


@pytest.mark.parametrize("a,b,h", [(1, 1, 1), (2, 0.5, 1), (0.3, 3, 0.7), (1e-3, 1e-3, 1), (5, 5, 1e-2)])
def test_point_under_corner_closed_form(a, b, h):
    V = np.array([[0, 0, h], [0, b, h], [a, b, h], [a, 0, h]], float)[None]
    assert p2p([0, 0, 0], UP, V)[0] == pytest.approx(ff_point_corner(a, b, h), rel=1e-9)


@pytest.mark.parametrize("R,h", [(1.0, 1.0), (0.5, 2.0), (3.0, 0.25)])
def test_point_to_coaxial_disc_1000gon(R, h):
    N = 1000
    T = fan(N, R, h, facing_down=True)
    F = p2p(np.zeros((N, 3)), np.tile(UP, (N, 1)), T, 3).sum()
    # Exact for the 1000-gon, and within its polygon error of the disc's R^2 / (R^2 + h^2).
    assert F == pytest.approx(ff_point_regular_ngon(N, R, h), rel=1e-9)
    disc = R * R / (R * R + h * h)
    assert abs(F / disc - 1) < 2 * (np.pi / N) ** 2
    assert abs(F / disc - 1) > 1e-8                       # the polygon error is really there


def test_on_edge_limit_of_perpendicular_walls():
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])   # plane x = 0, normal +x
    ys = np.linspace(0.01, 0.99, 7)
    x = np.stack([np.zeros_like(ys), ys, np.zeros_like(ys)], 1)
    F = p2p(x, np.tile(UP, (7, 1)), np.repeat(wall, 7, 0))
    np.testing.assert_allclose(F, 0.5, rtol=1e-12)
    # The limit agrees with the values next to the edge (first order in the distance).
    for d in (1e-4, 1e-6):
        Fn = p2p([d, 0.5, 0], UP, wall)[0]
        assert 0 < 0.5 - Fn < 5 * d
    # At the wall's corner vertex the wall fills a quarter of the hemisphere.
    assert p2p([0, 0, 0], UP, wall)[0] == pytest.approx(0.25, rel=1e-12)
    # A wall standing on a big floor: from the foot of the wall the floor is half the hemisphere.
    floor = quad([-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0])
    assert p2p([0, 0.2, 0], [1, 0, 0], floor)[0] == pytest.approx(0.5, rel=1e-12)


def test_on_edge_nudge_direction_and_sidedness():
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])   # faces +x
    x = [0, 0.5, 0]
    # Nudged into the element on the wall's front side: 0.5. Into one behind it: 0 one-sided,
    # 0.5 two-sided.
    assert p2p(x, UP, wall, nudge=[[1, 0, 0]])[0] == pytest.approx(0.5, rel=1e-12)
    assert p2p(x, UP, wall, nudge=[[3, 0, 7]])[0] == pytest.approx(0.5, rel=1e-12)  # tangent part
    assert p2p(x, UP, wall, nudge=[[-1, 0, 0]])[0] == 0.0
    assert p2p(x, UP, wall, nudge=[[-1, 0, 0]], one_sided=False)[0] == pytest.approx(0.5, rel=1e-12)
    # Coplanar neighbour (receiver in the source's plane): 0.
    assert p2p([0, 0.5, 0], [1, 0, 0], wall)[0] == 0.0


def test_on_edge_limit_survives_rotation_and_translation():
    rng = np.random.default_rng(7)
    wall = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], float)
    for _ in range(5):
        Q = random_rotation(rng)
        off = rng.uniform(-1, 1, 3) * 1e5
        w = wall @ Q.T + off
        x = np.array([0, 0.37, 0]) @ Q.T + off
        n = UP @ Q.T
        assert p2p(x, n, w[None])[0] == pytest.approx(0.5, rel=1e-9)


def test_square_straddling_the_horizon_is_clipped():
    # Vertical unit square 1 in front of the point, centred on the horizon, facing the point.
    S = quad([-0.5, 1, -0.5], [0.5, 1, -0.5], [0.5, 1, 0.5], [-0.5, 1, 0.5])
    F = p2p([0, 0, 0], UP, S)[0]
    # Independent reference: the part above the horizon, integrated numerically
    # (cos_r = z / r, cos_s = 1 / r, smooth since the point is 1 away).
    ref = gauss_rect_integral(lambda x, z: z / (np.pi * (x * x + 1 + z * z) ** 2), -0.5, 0.5, 0, 0.5)
    assert F == pytest.approx(ref, rel=1e-9)
    assert F == pytest.approx(0.0279, abs=5e-5)
    # Closed form of the same (two perpendicular rectangles touching the horizon).
    a, b, c = 0.5, 1.0, 0.5
    cf = (np.arctan(a / b) - b / np.hypot(b, c) * np.arctan(a / np.hypot(b, c))) / np.pi
    assert F == pytest.approx(cf, rel=1e-12)


def test_tilted_polygon_straddling_the_horizon():
    # A square tilted by 30 degrees, partly below the horizon; reference: numerical integral over
    # the analytically clipped part (the plane z = 0 cuts the square at parameter v0).
    th = np.radians(30)
    u = np.array([1.0, 0, 0])
    v = np.array([0, -np.sin(th), np.cos(th)])
    o = np.array([-0.4, 2.0, -0.3])
    corners = [o, o + u, o + u + v, o + v]
    ns = np.cross(u, v)                                     # points towards -y: faces the point
    assert ns[1] < 0
    F = p2p([0, 0, 0], UP, quad(*corners))[0]
    v0 = -o[2] / v[2]

    def f(s, t):
        y = o[None, None] + s[..., None] * u + t[..., None] * v
        r2 = (y * y).sum(-1)
        cr = y[..., 2] / np.sqrt(r2)
        cs = -(y @ ns) / np.sqrt(r2)
        return cr * cs / (np.pi * r2)

    ref = gauss_rect_integral(f, 0, 1, v0, 1)
    assert F == pytest.approx(ref, rel=1e-9)


def test_facing_away_is_zero_when_one_sided():
    front = p2p([0, 0, 0], UP, unit_square(1.0, facing_down=True))[0]
    back = unit_square(1.0, facing_down=False)
    assert p2p([0, 0, 0], UP, back)[0] == 0.0
    assert p2p([0, 0, 0], UP, back, one_sided=False)[0] == pytest.approx(front, rel=1e-14)
    # Entirely below the horizon: 0 either way.
    assert p2p([0, 0, 2], UP, unit_square(1.0, facing_down=False), one_sided=False)[0] == 0.0
    # Coplanar with the receiver plane (in its horizon): 0.
    assert p2p([-1, 0, 1], UP, unit_square(1.0, facing_down=True))[0] == 0.0


def test_given_normals_match_computed_ones():
    rng = np.random.default_rng(3)
    N = 500
    V = rng.normal(size=(N, 4, 3))
    V[:, 3] = V[:, 2]
    x = rng.normal(size=(N, 3)) * 2
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    ns, _ = polygon_normals_areas(V, np.full(N, 3))
    a = point_to_polygon(x, n, V, np.full(N, 3))
    b = point_to_polygon(x, n, V, np.full(N, 3), poly_normals=ns)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    assert (a > 0).mean() > 0.2


# ------------------------------------------------------------------------------ area to area
def e2e(R, S, **kw):
    R, S = np.asarray(R, float), np.asarray(S, float)
    return element_to_element(R, np.full(len(R), 4), S, np.full(len(S), 4), **kw)


@pytest.mark.parametrize("c,value", [(0.1, 0.826995), (1.0, 0.199825), (10.0, 0.0031621)])
def test_parallel_unit_squares(c, value):
    F, dF = e2e(unit_square(0.0), unit_square(c, facing_down=True), order=16)
    assert F[0] == pytest.approx(value, abs=0.6 * 10.0 ** np.floor(np.log10(value) - 4))
    assert F[0] == pytest.approx(ff_parallel_rects(1, 1, c), rel=1e-6)
    assert 0 < dF[0] < 1
    # The automatic order meets 1e-4 where the gap is not small against the size.
    if c >= 1:
        Fa, _ = e2e(unit_square(0.0), unit_square(c, facing_down=True))
        assert Fa[0] == pytest.approx(ff_parallel_rects(1, 1, c), rel=1e-4)


def test_perpendicular_squares_sharing_an_edge():
    floor = unit_square(0.0)
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])
    ref = ff_perpendicular_common_edge(1, 1)
    assert ref == pytest.approx(0.200044, abs=1e-6)
    for order in (None, 6, 10):
        F, dF = e2e(floor, wall, order=order)
        assert F[0] == pytest.approx(ref, rel=1e-4)
        F2, _ = e2e(wall, floor, order=order)
        assert F2[0] == pytest.approx(ref, rel=1e-4)
    # Non-square: W = 2 across the edge, H = 0.5.
    floor2 = quad([0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0])
    wall2 = quad([0, 0, 0], [0, 1, 0], [0, 1, 0.5], [0, 0, 0.5])
    # (the short wall makes the value vary on a scale 4x smaller than the receiver: order 24)
    F, _ = e2e(floor2, wall2, order=24)
    assert F[0] == pytest.approx(ff_perpendicular_common_edge(2, 0.5), rel=1e-4)
    F, _ = e2e(wall2, floor2, order=24)
    assert F[0] == pytest.approx(ff_perpendicular_common_edge(0.5, 2), rel=1e-4)


@pytest.mark.parametrize("w, h", [(2, 0.5), (0.5, 2), (3, 1), (1, 3), (0.1, 1), (1, 0.1),
                                  (0.2, 5)])
def test_perpendicular_rectangles_sharing_an_edge_at_auto_order(w, h):
    """Issue 29: every pair sharing an edge within 1e-4 at auto_order (the tensor rule of order
    8 was 6e-4 off at W = 3, H = 1): the graded rule towards the shared edge, on every one of
    the receiver's four sides (the quad's vertices rotated)."""
    floor = quad([0, 0, 0], [w, 0, 0], [w, 1, 0], [0, 1, 0])
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, h], [0, 0, h])
    ref = ff_perpendicular_common_edge(w, h)
    rotated = np.array([np.roll(floor[0], k, axis=0) for k in range(4)])
    F, _ = element_to_element(rotated, np.full(4, 4), np.repeat(wall, 4, 0), np.full(4, 4))
    np.testing.assert_allclose(F, ref, rtol=1e-4)
    F2, _ = element_to_element(wall, np.array([4]), floor, np.array([4]))
    assert F2[0] == pytest.approx(ff_perpendicular_common_edge(h, w), rel=1e-4)


def test_wedges_sharing_an_edge_converge_with_the_graded_rule():
    """Random quads and triangles meeting along a common edge at dihedral angles from 17 to 160
    degrees, against the graded rule refined to convergence (order 10, 6 levels): within 1e-3
    at auto_order (the tensor rule of order 8 is 5 % off on acute wedges of triangles)."""
    rng = np.random.default_rng(1)
    R, S, NR, NS = [], [], [], []

    def rev(v, nv):
        return v[[0, 3, 2, 1]] if nv == 4 else v[[0, 2, 1, 1]]

    for _ in range(120):
        L = rng.uniform(0.3, 2); wr, ws = rng.uniform(0.1, 3), rng.uniform(0.1, 3)
        ang = rng.uniform(0.3, 2.8)
        d = np.array([0, np.cos(ang), np.sin(ang)])
        if rng.random() < 0.4:
            r = np.array([[0, 0, 0], [L, 0, 0], [rng.uniform(0, L), wr, 0], [0, 0, 0]]); r[3] = r[2]
            nr = 3
        else:
            r = np.array([[0, 0, 0], [L, 0, 0], [L, wr, 0], [0, wr, 0]], float); nr = 4
        if rng.random() < 0.4:
            s = np.array([[0, 0, 0], [L, 0, 0], [rng.uniform(0, L), 0, 0] + ws * d, [0, 0, 0]])
            s[3] = s[2]; ns = 3
        else:
            s = np.array([[0, 0, 0], [L, 0, 0], [L, 0, 0] + ws * d, ws * d]); ns = 4
        rn, _ = polygon_normals_areas(r[None], np.array([nr]))
        sn, _ = polygon_normals_areas(s[None], np.array([ns]))
        cr = polygon_centroids(r[None], np.array([nr]))[0]
        cs = polygon_centroids(s[None], np.array([ns]))[0]
        if rn[0] @ (cs - cr) < 0:
            r = rev(r, nr)
        if sn[0] @ (cr - cs) < 0:
            s = rev(s, ns)
        R.append(r); S.append(s); NR.append(nr); NS.append(ns)
    R, S, NR, NS = map(np.array, (R, S, NR, NS))
    rn, _ = polygon_normals_areas(R, NR)
    sn, _ = polygon_normals_areas(S, NS)
    pts, w = graded_receiver_quadrature(R, NR, touching_side(R, NR, S), 10, 7)
    K = pts.shape[1]
    f = point_to_polygon(pts.reshape(-1, 3), np.repeat(rn, K, 0), np.repeat(S, K, 0),
                         np.repeat(NS, K), poly_normals=np.repeat(sn, K, 0)).reshape(-1, K)
    ref = (f * w).sum(1) / w.sum(1)
    F, _ = element_to_element(R, NR, S, NS)
    assert np.all(ref > 0)
    np.testing.assert_allclose(F, ref, rtol=1e-3)


def test_graded_rule_weights_are_areas():
    V = np.array([quad([0, 0, 0], [2, 0, 0], [2.5, 1, 0], [0, 1.5, 0])[0],
                  [[0, 0, 0], [1, 0, 0], [0.3, 2, 0], [0.3, 2, 0]]])
    nv = np.array([4, 3])
    _, area = polygon_normals_areas(V, nv)
    for side in range(4):
        p, w = graded_receiver_quadrature(V, nv, np.full(2, side))
        np.testing.assert_allclose(w.sum(1), area, rtol=1e-12)
        assert np.all(p[:, :, 2] == 0)


def test_receiver_straddling_the_source_plane():
    # A 2 x 1 floor running under a unit wall at x = 0 (facing +x): the half behind the wall sees
    # nothing of a one-sided wall, each half sees its side of a two-sided one.
    floor = quad([-1, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 1, 0])
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])
    ref = ff_perpendicular_common_edge(1, 1)
    for order in (None, 4, 8):
        F, dF = e2e(floor, wall, order=order)
        assert F[0] == pytest.approx(0.5 * ref, rel=1e-4)
        assert dF[0] >= F[0]                                 # half the points see 0
        F2, _ = e2e(floor, wall, order=order, one_sided=False)
        assert F2[0] == pytest.approx(ref, rel=1e-4)
    # A triangle crossing the wall's plane: its front part is the triangle (0,0)-(1,0)-(0,0.5).
    tri = np.array([[[-1, 0, 0], [1, 0, 0], [-1, 1, 0], [-1, 1, 0]]], float)
    front = np.array([[[0, 0, 0], [1, 0, 0], [0, 0.5, 0], [0, 0.5, 0]]], float)
    n3, n4 = np.array([3]), np.array([4])
    Ff, _ = element_to_element(front, n3, wall, n4, order=24)
    F, _ = element_to_element(tri, n3, wall, n4, order=8)
    assert F[0] == pytest.approx(Ff[0] * 0.25 / 1.0, rel=1e-6)


def test_triangle_touching_a_corner_converges():
    # The same triangle in its three rotations, touching the wall along (0,0)-(0,0.5) with the
    # wall's corner at (0,0): the rule's collapsed vertex goes to the corner, so all rotations
    # give the converged value at order 8.
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])
    t = np.array([[0, 0, 0], [1, 0, 0], [0, 0.5, 0]], float)
    tris = np.array([np.r_[np.roll(t, k, axis=0), np.roll(t, k, axis=0)[2:3]] for k in range(3)])
    n3 = np.full(3, 3)
    ref, _ = element_to_element(tris[:1], n3[:1], wall, np.array([4]), order=48)
    F, _ = element_to_element(tris, n3, np.repeat(wall, 3, 0), np.full(3, 4), order=8)
    np.testing.assert_allclose(F, ref[0], rtol=1e-6)


def test_coaxial_unit_discs():
    N = 48
    # N-gons with the disc's area: the polygon error is second order in the shape deviation.
    R = fan(N, 1.0, 0.0, facing_down=False, equal_area=True)
    S = fan(N, 1.0, 1.0, facing_down=True, equal_area=True)
    i, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    F, _ = element_to_element(R[i.ravel()], np.full(N * N, 3), S[j.ravel()], np.full(N * N, 3),
                              order=6)
    _, Ar = polygon_normals_areas(R, np.full(N, 3))
    Fdisc = (F.reshape(N, N).sum(axis=1) * Ar).sum() / Ar.sum()
    assert ff_coaxial_discs(1, 1, 1) == pytest.approx(0.381966, abs=1e-6)
    assert Fdisc == pytest.approx(ff_coaxial_discs(1, 1, 1), rel=1e-4)


def test_reciprocity():
    rng = np.random.default_rng(11)
    N = 300
    R = np.zeros((N, 4, 3))
    S = np.zeros((N, 4, 3))
    for k in range(N):
        for P in (R, S):
            Q = random_rotation(rng)
            sx, sy = rng.uniform(0.2, 1.5, 2)
            P[k] = np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]]) @ Q.T
        S[k] += rng.normal(size=3) * 3 + np.sign(rng.normal()) * 1.5
    n = np.full(N, 4)
    # Drop intersecting pairs (each straddles the other's plane): their value varies
    # singularly along the intersection line and the outer Gauss rule converges slowly there.
    nR, _ = polygon_normals_areas(R, n)
    nS, _ = polygon_normals_areas(S, n)
    hS = np.einsum("ij,ikj->ik", nR, S - R[:, :1])
    hR = np.einsum("ij,ikj->ik", nS, R - S[:, :1])
    cut = (hS.min(1) < 0) & (hS.max(1) > 0) & (hR.min(1) < 0) & (hR.max(1) > 0)
    R, S, n = R[~cut], S[~cut], n[~cut]
    Fij, _ = element_to_element(R, n, S, n, order=16)
    Fji, _ = element_to_element(S, n, R, n, order=16)
    _, Ai = polygon_normals_areas(R, n)
    _, Aj = polygon_normals_areas(S, n)
    m = (Fij > 1e-6) | (Fji > 1e-6)
    assert m.sum() > 50
    np.testing.assert_allclose(Ai[m] * Fij[m], Aj[m] * Fji[m], rtol=1e-4)
    # One-sided zeros agree both ways.
    assert ((Fij == 0) == (Fji == 0)).all() and (Fij == 0).sum() > 10
    # Touching pairs too (perpendicular, and at 60 degrees).
    floor = unit_square(0.0)
    for ang in (np.pi / 2, np.pi / 3):
        wall = quad([0, 0, 0], [0, 1, 0], [np.cos(ang), 1, np.sin(ang)], [np.cos(ang), 0, np.sin(ang)])
        a, _ = e2e(floor, wall, order=10)
        b, _ = e2e(wall, floor, order=10)
        assert a[0] == pytest.approx(b[0], rel=1e-4)


def cube_elements(split=2, size=1.0, offset=(0.0, 0.0, 0.0)):
    """The 6 inward-facing faces of a cube, each split into split x split quads."""
    g = np.linspace(0, size, split + 1)
    out = []
    for ax in range(3):
        for side in (0.0, size):
            for i in range(split):
                for j in range(split):
                    a, b = (ax + 1) % 3, (ax + 2) % 3
                    q = np.zeros((4, 3))
                    q[:, ax] = side
                    q[:, a] = [g[i], g[i + 1], g[i + 1], g[i]]
                    q[:, b] = [g[j], g[j], g[j + 1], g[j + 1]]
                    nrm = np.cross(q[1] - q[0], q[2] - q[0])
                    inward = (size / 2 - side) * nrm[ax] > 0
                    out.append(q if inward else q[[0, 3, 2, 1]])
    return np.array(out) + np.asarray(offset)


def test_closed_cube_row_sums_are_one():
    E = cube_elements(2)
    n = len(E)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    F, dF = element_to_element(E[i.ravel()], np.full(n * n, 4), E[j.ravel()], np.full(n * n, 4))
    F = F.reshape(n, n)
    np.testing.assert_allclose(F.sum(axis=1), 1.0, atol=1e-3)
    assert (np.diag(F) == 0).all()
    # With one rule for the whole row the sum is 1 at every quadrature point (exact inner
    # integral), so the row sums are 1 to round-off; the automatic order varies per pair.
    F6, _ = element_to_element(E[i.ravel()], np.full(n * n, 4), E[j.ravel()], np.full(n * n, 4),
                               order=3)
    assert np.abs(F6.reshape(n, n).sum(axis=1) - 1).max() < 1e-12
    # Coplanar neighbours see nothing; opposite faces ~0.1998 for a unit cube.
    _, A = polygon_normals_areas(E, np.full(n, 4))
    np.testing.assert_allclose(A[:, None] * F, (A[:, None] * F).T, rtol=1e-4, atol=1e-12)


def test_sum_over_sources_at_most_one():
    # A box without its lid: every row sums to less than 1, the lid's share is missing.
    E = cube_elements(2)
    lid = (E[:, :, 2] == 1.0).all(axis=1)
    n = len(E)
    i, j = np.meshgrid(np.arange(n), np.nonzero(~lid)[0], indexing="ij")
    F, _ = element_to_element(E[i.ravel()], np.full(i.size, 4), E[j.ravel()], np.full(i.size, 4))
    rows = F.reshape(n, -1).sum(axis=1)
    assert (rows <= 1 + 1e-12).all()
    assert (rows[~lid] < 1 - 1e-3).all()
    np.testing.assert_allclose(rows[lid], 1.0, atol=1e-9)   # the lid sees the whole box


# ------------------------------------------------------------------------------ invariance
def _point_cases():
    # Dyadic coordinates, so that the translated inputs are the same geometry exactly (a
    # translation by 1e5 otherwise moves a 0.01 polygon's vertices by 1e-9 of its size).
    x = np.array([[0, 0, 0], [0, 0, 0], [0.2, 0.3, 0], [0.0, 0.5, 0.0], [0, 0, 0]], float)
    n = np.array([UP, UP, UP, UP, UP])
    wall = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], float)
    V = np.array([unit_square(1.0, True)[0],
                  [[-0.5, 1, -0.5], [0.5, 1, -0.5], [0.5, 1, 0.5], [-0.5, 1, 0.5]],
                  [[0, 0, 2], [2**-7, 2**-7, 2], [2**-7, 0, 2], [2**-7, 0, 2]],
                  wall, unit_square(16.0, True)[0] * 2**-7])
    nv = np.array([4, 4, 3, 4, 4])
    return x, n, V, nv


@pytest.mark.parametrize("scale,shift", [(1.0, 1e5), (1e-3, 0.0), (1e3, 0.0), (1e-3, 1e5 * 1e-3),
                                         (1e3, -1e5)])
def test_invariance_under_translation_and_scaling(scale, shift):
    x, n, V, nv = _point_cases()
    base = point_to_polygon(x, n, V, nv)
    assert (base > 0).all()
    moved = point_to_polygon(x * scale + shift, n, V * scale + shift, nv)
    np.testing.assert_allclose(moved, base, rtol=1e-9)
    # Area to area: parallel, perpendicular touching, far, small pair.
    R = np.concatenate([unit_square(0.0), unit_square(0.0), unit_square(0.0), unit_square(0) / 16])
    S = np.concatenate([unit_square(1.0, True),
                        quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]),
                        unit_square(10.0, True) + [3, -2, 0],
                        unit_square(0.25, True) / 16 + [1 / 64, 1 / 32, 0]])
    n4 = np.full(4, 4)
    F0, d0 = element_to_element(R, n4, S, n4)
    F1, d1 = element_to_element(R * scale + shift, n4, S * scale + shift, n4)
    # The small pair scaled by 1e-3 and moved to 100 m is 6e-5 m wide: its vertices carry
    # float64's 1.4e-14 m, 2e-10 of its size, which the graded rule's points next to the edge
    # turn into up to 2e-9 of F.
    np.testing.assert_allclose(F1, F0, rtol=5e-9)
    np.testing.assert_allclose(d1, d0, rtol=1e-7, atol=1e-12)


# ------------------------------------------------------------------------------ robustness
def test_random_configurations_are_bounded():
    rng = np.random.default_rng(2024)
    N = 4000
    V = rng.normal(size=(N, 4, 3))
    nv = rng.choice([3, 4], N)
    V[nv == 3, 3] = V[nv == 3, 2]
    # Make the quads planar and convex: a random parallelogram-ish quad in a random plane.
    q = nv == 4
    o, a, b = V[q, 0], V[q, 1] - V[q, 0], V[q, 3] - V[q, 0]
    V[q, 2] = o + a + b
    V[q, 1] = o + a
    V[q, 3] = o + b
    x = rng.normal(size=(N, 3))
    n = rng.normal(size=(N, 3))
    kind = rng.integers(0, 8, N)
    k = np.arange(N)
    s = rng.integers(0, 3, N)
    # 1: zero-area (collinear) triangles; 2: repeated vertices; 3: point at a vertex;
    # 4: point on an edge; 5: point inside the polygon (on its plane); 6: grazing normal;
    # 7: tiny polygon far away.
    m = kind == 1
    V[m, 2] = V[m, 0] + rng.uniform(-2, 2, (m.sum(), 1)) * (V[m, 1] - V[m, 0])
    V[m, 3] = V[m, 2]
    m = kind == 2
    V[m, 1] = V[m, 0]
    m = kind == 3
    x[m] = V[k[m], s[m]]
    m = kind == 4
    tt = rng.uniform(0, 1, (m.sum(), 1))
    x[m] = V[k[m], s[m]] * (1 - tt) + V[k[m], s[m] + 1] * tt
    m = kind == 5
    x[m] = (V[m, 0] + V[m, 1] + V[m, 2]) / 3
    ns, _ = polygon_normals_areas(V, nv)
    m = kind == 6
    dirn = polygon_centroids(V, nv)[m] - x[m]
    n[m] = np.cross(dirn, rng.normal(size=(m.sum(), 3)))
    m = kind == 7
    V[m] = V[m] * 1e-7 + rng.normal(size=(m.sum(), 1, 3)) * 1e3
    n /= np.linalg.norm(n, axis=1)[:, None]
    for one_sided in (True, False):
        F = point_to_polygon(x, n, V, nv, one_sided=one_sided)
        assert np.isfinite(F).all() and (F >= 0).all() and (F <= 1).all()
        assert (F > 0).mean() > 0.2
        G = point_to_polygon(x, n, V, nv, one_sided=one_sided, nudge=rng.normal(size=(N, 3)))
        assert np.isfinite(G).all() and (G >= 0).all() and (G <= 1).all()
    # Element pairs from the same pool: touching, sharing vertices, coincident, degenerate.
    perm = rng.permutation(N)
    Rv, Sv = V[:1000], V[perm[:1000]]
    Rn, Sn = nv[:1000], nv[perm[:1000]]
    Sv[:100] = Rv[:100]                                      # coincident
    Sv[100:200, 0] = Rv[100:200, 1]                          # shared vertex
    Sv[200:300, :2] = Rv[200:300, 1::-1]                     # shared edge
    for one_sided in (True, False):
        F, dF = element_to_element(Rv, Rn, Sv, Sn, order=3, one_sided=one_sided)
        assert np.isfinite(F).all() and (F >= 0).all() and (F <= 1).all()
        assert np.isfinite(dF).all() and (dF >= 0).all()
        for fn in (element_to_element_cheap, lambda *a, **k: element_to_element_auto(*a, **k)[:2]):
            F, dF = fn(Rv, Rn, Sv, Sn, one_sided=one_sided)
            assert np.isfinite(F).all() and (F >= 0).all() and (F <= 1).all()
            assert np.isfinite(dF).all() and (dF >= 0).all()


def test_receiver_quadrature_weights_are_areas():
    rng = np.random.default_rng(5)
    V = rng.normal(size=(50, 4, 3))
    nv = np.where(np.arange(50) % 2 == 0, 3, 4)
    o, a, b = V[:, 0], V[:, 1] - V[:, 0], V[:, 3] - V[:, 0]
    V[:, 1], V[:, 2], V[:, 3] = o + a, o + 1.3 * a + 0.8 * b, o + b
    V[nv == 3, 3] = V[nv == 3, 2]
    _, A = polygon_normals_areas(V, nv)
    for q in (1, 2, 5):
        p, w = receiver_quadrature(V, nv, q)
        np.testing.assert_allclose(w.sum(axis=1), A, rtol=1e-12)
        if q > 1:                                            # exact for the first moments
            c = (p * w[..., None]).sum(axis=1) / A[:, None]
            np.testing.assert_allclose(c, polygon_centroids(V, nv), atol=1e-12)


# ------------------------------------------------------------------------------ sky patches
def cube_face_corners():
    faces = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            a, b = (ax + 1) % 3, (ax + 2) % 3
            f = np.zeros((4, 3))
            f[:, ax] = sgn
            f[:, a] = [-1, 1, 1, -1]
            f[:, b] = [-1, -1, 1, 1]
            faces.append(f)
    return np.array(faces)


def test_sky_cube_faces_sum_to_one_for_any_normal():
    rng = np.random.default_rng(9)
    faces = cube_face_corners()
    normals = np.concatenate([np.eye(3), -np.eye(3), rng.normal(size=(40, 3)),
                              [[1, 1, 0], [1, 1, 1], [0, 1e-9, 1]]])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    for n in normals:
        F = directions_to_polygon_at_infinity(np.tile(n, (6, 1)), faces)
        assert F.sum() == pytest.approx(1.0, abs=1e-12)
        assert (F >= 0).all()
    # Winding does not matter for a sky patch.
    F2 = directions_to_polygon_at_infinity(np.tile(normals[5], (6, 1)), faces[:, ::-1])
    F1 = directions_to_polygon_at_infinity(np.tile(normals[5], (6, 1)), faces)
    np.testing.assert_allclose(F1, F2, rtol=1e-14)


def test_sky_single_cube_face_above_upward_normal():
    faces = cube_face_corners()
    top = faces[5][None]                                     # z = +1
    F = directions_to_polygon_at_infinity(UP[None], top)[0]
    assert F == pytest.approx(4 * ff_point_corner(1, 1, 1), rel=1e-12)
    assert F == pytest.approx(0.5541264, abs=1e-7)
    # Same as the planar square seen from the cube centre; and scale-free in the directions.
    assert F == pytest.approx(p2p([0, 0, 0], UP, top[:, ::-1].copy())[0], rel=1e-12)
    assert directions_to_polygon_at_infinity(UP[None], top * 1e6)[0] == pytest.approx(F, rel=1e-14)
    # Side face from an upward normal: clipped at the horizon, the point-form value of the wall.
    side = faces[1][None]                                    # x = +1
    ref = p2p([0, 0, 0], UP, side[:, ::-1].copy(), one_sided=False)[0]
    assert directions_to_polygon_at_infinity(UP[None], side)[0] == pytest.approx(ref, rel=1e-12)
    assert ref == pytest.approx((1 - 4 * ff_point_corner(1, 1, 1)) / 4, rel=1e-12)


# ------------------------------------------------------------------------------ cheap forms
def _far_pairs(rng, N):
    R = np.zeros((N, 4, 3))
    S = np.zeros((N, 4, 3))
    for k in range(N):
        for P, sz in ((R, 1.0), (S, rng.uniform(0.2, 2))):
            Q = random_rotation(rng)
            sx, sy = sz * rng.uniform(0.05, 1, 2)
            P[k] = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]]) @ Q.T
        d = rng.normal(size=3)
        S[k] += d / np.linalg.norm(d) * 10 ** rng.uniform(0.5, 2)
    return R, S


def test_cheap_form_meets_its_error_model():
    rng = np.random.default_rng(21)
    N = 400
    R, S = _far_pairs(rng, N)
    n = np.full(N, 4)
    e = cheap_error_estimate(R, n, S, n, one_sided=False)
    ok = np.isfinite(e) & (e < 0.3)
    assert ok.sum() > 100
    Fe, _ = element_to_element(R[ok], n[ok], S[ok], n[ok], order=8, one_sided=False)
    Fc, dFc = element_to_element_cheap(R[ok], n[ok], S[ok], n[ok], one_sided=False)
    err = np.abs(Fc / Fe - 1)
    assert (err <= CHEAP_ERR_C * e[ok]).all()
    assert err.max() > 0.1 * (CHEAP_ERR_C * e[ok]).max() / 10   # the model is not vacuous
    # The cheap spread estimate bounds the exact spread over the receiver's points.
    _, dFe = element_to_element(R[ok], n[ok], S[ok], n[ok], order=8, one_sided=False)
    assert (dFe <= dFc).all()
    # Auto: the cheap form only where the model promises rel_tol, and then within it.
    Fa, _, cheap = element_to_element_auto(R, n, S, n, one_sided=False, rel_tol=1e-3, order=8)
    Fx, _ = element_to_element(R, n, S, n, order=8, one_sided=False)
    assert 0 < cheap.sum() < N
    np.testing.assert_allclose(Fa[cheap], Fx[cheap], rtol=1e-3)
    np.testing.assert_array_equal(Fa[~cheap], Fx[~cheap])


def test_cheap_form_is_bounded_for_touching_pairs():
    floor = unit_square(0.0)
    wall = quad([0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1])
    n = np.array([4])
    assert not np.isfinite(cheap_error_estimate(floor, n, wall, n)[0])
    F, dF = element_to_element_cheap(floor * 1e-6, n, wall * 1e-6, n)
    assert 0 <= F[0] <= 1 and 0 <= dF[0] <= 1
    # The disc form itself: a small receiver under a coaxial unit square 10 away.
    rec = unit_square(0.0) * 1e-3 + [0.5 - 0.5e-3, 0.5 - 0.5e-3, 0]
    Fc, _ = element_to_element_cheap(rec, n, unit_square(10.0, True), n)
    assert Fc[0] == pytest.approx(1.0 / (np.pi * 100 + 1.0), rel=1e-9)
    Fx, _ = element_to_element(rec, n, unit_square(10.0, True), n)
    e = cheap_error_estimate(rec, n, unit_square(10.0, True), n)
    assert abs(Fc[0] / Fx[0] - 1) <= CHEAP_ERR_C * e[0]


# ------------------------------------------------------------------------------ clusters
def test_cluster_estimates_are_bounded_and_conservative():
    rng = np.random.default_rng(33)
    # A source cluster: 30 random triangles inside a ball of radius 0.5 at the origin; receivers:
    # unit squares at distance 2..6 facing anywhere.
    tris = rng.normal(size=(30, 4, 3)) * 0.15
    tris[:, 3] = tris[:, 2]
    cen = np.zeros(3)
    rad = np.linalg.norm(tris - cen, axis=2).max()
    ntri, Atri = polygon_normals_areas(tris, np.full(30, 3))
    M = 40
    recv = np.zeros((M, 4, 3))
    for k in range(M):
        Q = random_rotation(rng)
        d = rng.normal(size=3)
        recv[k] = (np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]]) @ Q.T
                   + d / np.linalg.norm(d) * rng.uniform(2, 6))
    rn, rA = polygon_normals_areas(recv, np.full(M, 4))
    rc = polygon_centroids(recv, np.full(M, 4))
    rr = np.linalg.norm(recv - rc[:, None], axis=2).max(axis=1)
    i, j = np.meshgrid(np.arange(M), np.arange(30), indexing="ij")
    F, _ = element_to_element(recv[i.ravel()], np.full(i.size, 4), tris[j.ravel()],
                              np.full(i.size, 3), order=6)
    exact = F.reshape(M, 30).sum(axis=1)                     # unoccluded geometric coupling
    Fe, Fu = cluster_form_factor(rc, rn, rA, np.zeros(M, bool), np.tile(cen, (M, 1)),
                                 np.zeros((M, 3)), np.full(M, Atri.sum()), np.ones(M, bool),
                                 src_radius=np.full(M, rad), recv_radius=rr)
    assert (exact <= Fu + 1e-12).all()
    assert (Fe <= Fu).all() and (Fe >= 0).all() and (Fu <= 1).all()
    assert (exact > 0).sum() > 10
    # Reversed: the cluster receives from each square (area-weighted over its triangles).
    i2, j2 = np.meshgrid(np.arange(30), np.arange(M), indexing="ij")
    G, _ = element_to_element(tris[i2.ravel()], np.full(i2.size, 3), recv[j2.ravel()],
                              np.full(i2.size, 4), order=6)
    exact_r = (G.reshape(30, M) * Atri[:, None]).sum(axis=0) / Atri.sum()
    Ge, Gu = cluster_form_factor(np.tile(cen, (M, 1)), np.zeros((M, 3)), np.full(M, Atri.sum()),
                                 np.ones(M, bool), rc, rn, rA, np.zeros(M, bool),
                                 src_radius=rr, recv_radius=np.full(M, rad))
    assert (exact_r <= Gu + 1e-12).all()
    assert (Ge <= Gu).all()
    # Isotropic rule: a cluster facing a surface head-on is the surface value with cos -> 1/4.
    Fs, _ = cluster_form_factor([[0, 0, 0]], [UP], [1.0], [False], [[0, 0, 10]], [[0, 0, -1]],
                                [2.0], [False])
    Fc, _ = cluster_form_factor([[0, 0, 0]], [UP], [1.0], [False], [[0, 0, 10]], [[0, 0, -1]],
                                [2.0], [True])
    assert Fc[0] == pytest.approx(Fs[0] / 4, rel=1e-12)
    assert Fs[0] == pytest.approx(2.0 / (np.pi * 100 + 2.0), rel=1e-12)


def test_cluster_overlap_and_degenerate_inputs():
    c = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.1], [0, 0, 1e-300]], float)
    n = np.array([UP, [0, 0, 0], UP, UP])
    A = np.array([1.0, 0.0, 5.0, 1e300])
    F, Fu = cluster_form_factor(c, n, A, [True, True, False, True], c[::-1], n[::-1], A[::-1],
                                [True, False, True, True])
    assert np.isfinite(F).all() and np.isfinite(Fu).all()
    assert (F >= 0).all() and (F <= Fu).all() and (Fu <= 1).all()
    np.testing.assert_array_equal(Fu, 1.0)                  # all overlapping: force refinement


def test_cluster_mean_normal_gives_a_flat_cluster_its_projected_area():
    """A cluster of coplanar triangles (mean normal m = its unit normal) seen head-on radiates
    with cosine 1/4 + 1/2 = 3/4 (the exact value is 1; isotropic 1/4), edge-on 1/4, from behind
    0; a cluster whose sides face all ways (m = 0) keeps the isotropic 1/4."""
    recv = [[0, 0, 0]] * 4
    up = [UP] * 4
    src = [[0, 0, 10]] * 4
    down = np.array([[0, 0, -1.0]] * 4)
    means = np.array([[0, 0, -1.0], [1.0, 0, 0], [0, 0, 1.0], [0, 0, 0]])
    # (radii of a flat square of area 2 and of a point receiver, so the bound does not cap F)
    F, Fu = cluster_form_factor(recv, up, [1.0] * 4, [False] * 4, src, down, [2.0] * 4,
                                [True] * 4, src_mean_normal=means, src_radius=np.ones(4),
                                recv_radius=np.zeros(4))
    surface = 2.0 / (np.pi * 100 + 2.0)        # the same source as one facing surface
    np.testing.assert_allclose(F, surface * np.array([0.75, 0.25, 0.0, 0.25]), rtol=1e-12)
    assert (F <= Fu).all()
    # An exact flat cluster: its triangles' summed point-to-polygon form factors.
    sq = np.array([[-0.7, -0.7, 10], [-0.7, 0.7, 10], [0.7, 0.7, 10], [0.7, -0.7, 10]])
    exact = point_to_polygon(np.zeros((1, 3)), np.array([UP]), sq[None], np.array([4]))[0]
    est, _ = cluster_form_factor([[0, 0, 0]], [UP], [1.0], [False], [[0, 0, 10]], [[0, 0, -1]],
                                 [1.96], [True], src_mean_normal=[[0, 0, -1.0]],
                                 src_radius=[0.99], recv_radius=[0.0])
    iso, _ = cluster_form_factor([[0, 0, 0]], [UP], [1.0], [False], [[0, 0, 10]], [[0, 0, -1]],
                                 [1.96], [True], src_radius=[0.99], recv_radius=[0.0])
    assert est[0] == pytest.approx(0.75 * exact, rel=0.01)
    assert iso[0] == pytest.approx(0.25 * exact, rel=0.01)


def test_receiving_cluster_mean_normal_gives_it_its_projected_area():
    """The receiver side of the same rule: a flat cluster receiving from a small facing
    surface 10 m away gets cosine 3/4 head-on, 1/4 edge-on, 0 from behind and 1/4 when its
    sides face all ways; and the estimate is reciprocal, F_rs A_r = F_sr A_s, when both ends
    are flat clusters facing each other (each end's cosine comes from its own mean normal)."""
    src = [[0, 0, 10]] * 4
    down = [[0, 0, -1.0]] * 4
    means = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [0, 0, 0]])
    F, Fu = cluster_form_factor([[0, 0, 0]] * 4, [UP] * 4, [2.0] * 4, [True] * 4, src, down,
                                [1.0] * 4, [False] * 4, recv_mean_normal=means,
                                recv_radius=np.ones(4), src_radius=np.full(4, np.sqrt(1 / np.pi)))
    facing = 1.0 / (np.pi * 100 + 1.0)         # the source's bounded disc form, cosine 1
    np.testing.assert_allclose(F, facing * np.array([0.75, 0.25, 0.0, 0.25]), rtol=1e-12)
    assert (F <= Fu).all()
    a = dict(recv_is_cluster=[True], src_is_cluster=[True], recv_radius=[1.0], src_radius=[1.0])
    f_rs, _ = cluster_form_factor([[0, 0, 0]], [UP], [2.0], a["recv_is_cluster"], [[0, 0, 10]],
                                  [[0, 0, -1]], [3.0], a["src_is_cluster"],
                                  recv_mean_normal=[[0, 0, 1.0]], src_mean_normal=[[0, 0, -1.0]],
                                  recv_radius=[1.0], src_radius=[1.0])
    f_sr, _ = cluster_form_factor([[0, 0, 10]], [[0, 0, -1]], [3.0], [True], [[0, 0, 0]], [UP],
                                  [2.0], [True], recv_mean_normal=[[0, 0, -1.0]],
                                  src_mean_normal=[[0, 0, 1.0]], recv_radius=[1.0],
                                  src_radius=[1.0])
    # The bounded disc form's "+ A_s" term breaks exact reciprocity by (pi d^2 + A) ratios.
    assert f_rs[0] * 2.0 == pytest.approx(f_sr[0] * 3.0, rel=2 * (3.0 - 2.0) / (np.pi * 100))


def test_points_on_polygons_grid_equals_the_repeated_polygons():
    """points_on_polygons_grid (R samples per polygon, the polygon's terms formed once) gives the
    very numbers of points_on_polygons on the polygons repeated R times: triangles and twisted
    quads, 200 polygons x 16 samples."""
    from core.sampling import points_on_polygons, points_on_polygons_grid
    rng = np.random.default_rng(5)
    M, R = 200, 16
    verts = rng.normal(size=(M, 4, 3))
    nv = np.where(rng.random(M) < 0.4, 3, 4)
    verts[nv == 3, 3] = verts[nv == 3, 2]
    s, t = rng.random((M, R)), rng.random((M, R))
    grid = points_on_polygons_grid(verts, nv, s, t)
    rep = np.repeat(np.arange(M), R)
    flat = points_on_polygons(verts[rep], nv[rep], s.ravel(), t.ravel())
    assert grid.shape == (M, R, 3)
    np.testing.assert_array_equal(grid.reshape(-1, 3), flat)
