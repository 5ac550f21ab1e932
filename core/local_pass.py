"""The local pass: irradiance at arbitrary surface points by reusing the links (methods A-F).

For a point x on leaf element e (Lischinski, Tampieri & Greenberg 1993; the optimised local
pass paper, section 3)::

    B(x) = E(x) + rho(x) H(x),   H(x) = sum over the links of e AND of every ancestor of e of
                                         B_src * FF(x, src) * V(x, src)

=========  ================================================================================
method     what is recomputed at x
=========  ================================================================================
A          nothing: H(x) = the irradiance stored at the leaf (B = E + rho H; rho from the
           texture at x when there is one, else B is exactly the stored leaf radiosity)
A_SMOOTH   A interpolated between neighbouring leaves (bilinear in corner values averaged
           over the leaves around each corner)
B          FF(x, src) exactly (below); V = the link's stored visibility
C          FF(x, src) and V(x, src) by ``rays`` shadow rays to every contributing link
D          as C for links whose source is a primary source (emitter, lamp, sky), else as B
E          a budget of ``rays`` rays per point importance-sampled over the links (below)
F          as E over the links not flagged fully visible; fully visible links use V = 1
=========  ================================================================================

Sources opened for a receiver
-----------------------------
A link's source radiosity is an area average; the exact point form factor only pays off if the
radiosity under the source is uniform. Each link (receiver r, source s) is replaced by links to
s's children, recursively, while ``F V Delta_s > OPEN_TOLERANCE * Hbar_r`` (Delta_s: the
area-weighted deviation of the leaf radiosities below s from s's, accumulated down its subtree;
clusters count their whole radiosity, their form factor being an isotropic estimate; Hbar_r: the
mean stored irradiance of the leaves below r). Children inherit V and the flags (the children of
a fully visible link are fully visible). On the Cornell box this took C's indirect light from
3.5 % to 0.7 % below a hemisphere gather of the same stored leaf radiosities. These *virtual
links* are built once per solution.

Form factors FF(x, src)
-----------------------
* surface elements: the exact point-to-polygon form factor (Lambert's contour formula, float64
  relative to x). Pairs whose source lies wholly above x's horizon and strictly in front of
  which x lies (most) take a fast path without clipping (:func:`lambert_unclipped`); sources
  that straddle the horizon with x strictly in front of them are clipped edge by edge
  (:func:`lambert_horizon_clipped`, no degeneracy possible there); only points on a source's
  plane or edge go through :func:`core.form_factors.point_to_polygon` with clipping and the
  on-edge limit, nudged into x's own leaf.
* clusters: the bounded estimate of :func:`core.form_factors.cluster_form_factor` with the
  cluster's projected area to second order, times its projected radiosity towards the point's
  leaf (:mod:`core.clusters`) in place of its mean;
* lamps: ``cos / d^2`` (times the spot cone); sky cells: Lambert's formula at infinity.

Per point they are not evaluated one by one. :meth:`LocalPass.prepare` fits, per virtual link,
a quadratic in the plane of its receiver to the exact values at the receiver's nodes
(:meth:`LocalPass._fit_entries`), accepted only if it matches them and 3-4 check points within
``INTERP_TOLERANCE`` (1e-3) of the link's largest value (or ``INTERP_ABS`` of the receiver's
irradiance). Where a fit fails (near field) or the receiver is a cluster, the link is pushed
down to the receiver's children -- the same link, for the points below each -- and fitted there,
down to the leaves; where it fails at a leaf, or fewer points than the 13 evaluations of a fit
lie below, its pairs are exact. Fits are cached per solution. All fitted links of a leaf's chain
are then summed into one quadratic per leaf (re-expressed in the leaf's frame), so a point costs
18 multiply-adds plus its exact pairs and its rays, however many links reach it.

Visibility by rays
------------------
A shadow ray goes from x to a uniform random point of the *part of the source above x's
horizon* (the source clipped by x's tangent plane): the form factor already excludes the part
below, and rays aimed there would hit x's own surface and bias V low (they did: 5-16 % too little
indirect light on the Cornell box blocks before this). V = the fraction of unblocked rays, as in
the paper. Clusters take a point of one of their polygons chosen by area; lamps a point of the
lamp's disc; sky cells a direction in the cell above the horizon, each ray weighted by its share
of the cell's cosine-weighted solid angle (the cells are large). Ray origins step off the surface
along the normal and into the point's own leaf (a point on the edge it shares with a
perpendicular wall would otherwise shoot along that wall's plane).

E and F (paper eq. 5)
---------------------
As in the paper the distribution belongs to the node -- here the receiving leaf, shared by all
its points. Over the leaf's sampled entries S (E: every entry whose form factor is > 0 somewhere
on the leaf; F: those not flagged fully visible) the contributions
``c_i = lum(B_src,i) FFbar_i V_i`` (stored V, FFbar the entry's mean form factor over the leaf)
define

    p_i = (1 - u) c_i / sum_S c  +  u / |S|        (u = ``uniform_share``)

That is the paper's eq. 5 (``ray_allocation='contribution'``, the default). With
``ray_allocation='uncertainty'`` the stored visibility in c_i is replaced by a ray's standard
deviation, ``c_i = lum(B_src,i) FFbar_i sqrt(V'_i (1 - V'_i))`` with ``V'_i = (R V_i + 1) /
(R + 2)`` (Laplace's rule over the R rays that measured V_i in the global pass): the allocation
that minimises the variance (Neyman's) if a ray's answer has that spread. In F, 46-75 % of
the rays of the paper's allocation went to links every global ray had passed (V = 1 but not
proven), and only 1.5-3.8 % of those rays were blocked. The estimator below is the same, so
both allocations are unbiased.

The uncertainty allocation also shares the budget over the points of one call (a render's
pixels, a lightmap's texels, a mesh's vertices; :meth:`LocalPass.point_draws`): a point gets
N proportional to D_leaf (rounded, at least 1, at most :data:`MAX_DRAW_SHARE` x ``rays``,
scaled so that the points with D > 0 average ``rays``), D_leaf the sum over its leaf's sampled
entries of ``lum(B_src) F sqrt(V' (1 - V'))`` with F the link's receiver-averaged form factor --
Neyman's allocation over points, since a point's variance with its best link allocation goes as
D^2 / N. Penumbra points draw more, open ones fewer; each point's estimate stays unbiased for any
N >= 1. 4 x 4 noise of F32 at equal mean rays, % of the image mean (measured before the rays
were numbered along the points, below): Cornell box 0.16 -> 0.10, cornell_sphere (F24) 0.27 ->
0.20, roomfront 0.250 -> 0.234.

Points may carry ``weights`` w in [0, 1], their share of the value they are averaged into: the
renderer passes an edge pixel's coverage shares, so a pixel's value is sum w_g B_g, Neyman's
allocation is N proportional to w D, and the budget is ``rays`` x sum w -- on average over the
image ``rays`` per pixel rather than per shading point (points with D = 0 draw once, outside
it). On the shared scenes (F16u box and sphere, F64u roomfront, on 962e3f0's solutions) that
cut the rays per pixel by 3 / 12 / 15 % and raised the 4 x 4 noise by 1.5 / 3.7 / 4.2 %: the
rays needed for a given noise (rays x noise^2) fell by 0 / 5 / 8 %.

The paper's CDF divides by the radiosity stored at the node; here the denominator is the sum of
the c_i, which is what makes the CDF end at exactly 1 (the stored value is an average and differs
from the sum). For F the sum runs over the non-fully-visible links only, as the paper says. The
uniform share guarantees every contributing link a
probability > 0. N draws per point (``rays``, or the point's share above), systematic on the
CDF: draw j of a point lands at
(j + phi) / N, one offset phi per point (found by a binary search of the prefix sums). Each
draw casts one ray -- except a draw on a link whose source faces away from that particular
point (FF(x) = 0 although not over the whole leaf, which happens only where the source's plane
crosses the leaf): it contributes nothing and needs no ray (``stats['draws_without_ray']``).
With n_i the draws of link i and v-bar_i the fraction of them that passed, each link's
visibility is

* ``v-bar_i`` when ``N p_i >= 1``: the draws are 1/N apart on the CDF, so such a link draws at
  least one ray whatever phi -- the paper's "fraction of unblocked rays", unbiased;
* ``V_i + (n_i / (N p_i)) (v-bar_i - V_i)`` otherwise (V_i stored): a link that draws no ray
  keeps its stored visibility -- the paper's figure 2 -- and the weighted correction makes the
  expectation V_true whatever V_i, since E[n_i] = N p_i and v-bar_i is unbiased given n_i.

So E and F are unbiased estimates of C's expectation (C's visibility is the mean of unbiased
rays too). The correction can make a point's sum negative in rare cases; H is clamped at 0.

Sampling sequence
-----------------
The random offsets -- phi, and each ray's target on its source (C, D, E, F alike) -- are not
independent from point to point. Each point has an index in a sampling sequence
(``shade(sequence=...)``; the renderer and the lightmap baker number pixels and texels in Z
order) and the points are taken in that order. Offsets are ``frac(origin + k * step)``
(:func:`core.sampling.sequence_offsets`; one random origin per render) with k counted along
what the offset serves (:func:`core.sampling.rank_among_equal`):

* phi: k = the point's rank among the points of its leaf, whose CDF they share, so that
  neighbouring points draw complementary links;
* targets: k = the ray's rank among its sampling group's rays to the same source (C, D: the
  (point, link) pair's, its R rays stratified within it), so that the rays of neighbouring
  points to one source are spread over it together, however few of the points draw that
  source; each group (see Performance) adds an offset of its own, uniform random.

Each offset is uniform because the origin is, so every point's estimate is unbiased as above;
but neighbouring points' errors partly cancel in any block of them. Noise of 4 x 4-pixel means,
as a share of the mean (two seeds; against numbering targets by the point's own sequence index,
phi likewise): Cornell box C1 0.23 -> 0.20 %, F16u 0.166 -> 0.148 %, F16 0.35 -> 0.32 %;
cornell_sphere C1 0.32 -> 0.29 %, F16u 0.250 -> 0.218 %, F16 0.55 -> 0.45 %; roomfront
C1 0.148 -> 0.135 %, F80u 0.141 -> 0.117 %. (Independent offsets, before any sequence: Cornell
box C1 0.27 %, roomfront C1 0.19 %.)

Performance
-----------
The points, in the order of the sampling sequence, are cut into *sampling groups* of about
:data:`GROUP_PAIRS` (point, link) pairs (plus E's and F's draws; C and D: pairs x rays), where
the running count crosses a multiple of it: a function of the points and the solution alone.
What several points share, the points of one group share: each (group, leaf) has its own CDF,
its own means of the exact form factors and its own use of the fits, and each group numbers its
rays to a source from 0, with its offset drawn by :func:`core.sampling.keyed_uniform` from the
seed and the group's number. Chunks of whole groups, about equal in pairs, at most
``settings.chunk_pairs`` each (but at least one group) and as many as that needs rounded up to a
multiple of the thread count (``settings.threads``; 7 chunks on 2 threads would leave one
thread idle for the last; no more chunks than groups), run on the threads (numpy and Embree
release the GIL). A CDF is summed over its own entries alone (:func:`_segment_cumsum`; a running
sum through the chunk would carry the rounding of every entry before it), so every number a
point gets, from the sequence origin (``default_rng([seed, 0, 1])``), its sequence index and its
group, is the same whatever the chunks, the threads and their timing: an image is the same bits
for any ``threads`` and ``chunk_pairs`` (tests/core/test_threads.py). It does depend on the set
of points shaded: other points make other groups and other ranks.

A group's edge cuts the rays' numbering at one point of the Z order (at most one 4 x 4 block);
the noise of 4 x 4 means on the Cornell box (128 x 128, C1, the standard deviation over 30
seeds, rms over the blocks, % of the mean) is 0.267 with the image in 1 group, 0.269 in 4 and
0.254 in 15: the same within the measurement's own spread.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np

from . import form_factors as ff
from . import lamps as lamp_mod
from .geometry import shading_normals
from .sampling import R2_SEQUENCE, keyed_uniform, rank_among_equal, sequence_offsets
from .clusters import ProjectedRadiosity, directions as cluster_directions
from .hierarchy import CLUSTER, ELEMENT, FULLY_VISIBLE, LAMP, PRIMARY, SKY, index_ranges
from .scene import SceneError
from .settings import (LocalPassSettings, SolverSettings, check_cancel, in_order, report,
                       validate_local, worker_threads)

#: Pairs per vectorised block inside a chunk (keeps temporaries in cache).
BLOCK = 1 << 14
#: Largest chunk in pairs regardless of ``settings.chunk_pairs`` (several chunks feed the threads).
MAX_CHUNK_PAIRS = 1 << 20
#: Sampling groups: the points, in the order of the sampling sequence, are cut into runs of
#: about this many (point, link) pairs (plus E's and F's draws; C's and D's pairs x rays), a
#: function of the points and the solution only. What a leaf's points share (its CDF, its
#: exact form factors' means, its use of the fits) and the rays' numbering along a source are
#: a group's, and a chunk holds whole groups: so the results depend neither on the chunks nor
#: on the threads (see the module docstring).
GROUP_PAIRS = 1 << 19
#: The stream of :func:`core.sampling.keyed_uniform` that gives each group its offset.
GROUP_STREAM = 0x6C6F63
#: Source opening: a link's source is replaced by its children when
#: ``F V Delta_src > OPEN_TOLERANCE * Hbar_recv`` (see the module docstring). None disables it.
OPEN_TOLERANCE = 2e-3
#: Floor of Hbar in that test, as a fraction of the mean leaf irradiance (dark leaves).
OPEN_FLOOR = 1e-2
#: Form-factor fits (see :meth:`LocalPass._fit_entries`): accepted when within this fraction of
#: the link's largest node value at the nodes and check points; None disables the fits (every
#: pair exact, slow).
#: Fewest points below a node (with no children to share it) worth a fit: a fit costs 13
#: evaluations, the points below take exact values otherwise.
FIT_MIN_POINTS = 13
#: Fewest missing fits worth a part of their own on a thread (:meth:`LocalPass._stored_fits`).
FIT_PART = 4096
INTERP_TOLERANCE = 1e-3
#: ... or within this fraction of the receiver's irradiance scale (over the source's radiosity).
INTERP_ABS = 1e-4
#: A point closer than this fraction of a source's size to the source's plane takes the exact
#: (clipped, on-edge) path rather than the fast unclipped one.
ON_PLANE_REL = 1e-6

#: E and F: a link with ``rays * p_i`` at least this spans one draw spacing of the
#: systematic draws (with a margin for the prefix sums' rounding): it always draws a ray.
CERTAIN_DRAWS = 1.0 + 1e-6
#: Most draws a point gets under the uncertainty allocation, as a multiple of ``rays``.
MAX_DRAW_SHARE = 8

_TWO_PI = 2.0 * np.pi


@dataclass
class ShadeResult:
    """Radiosity (N, 3) and irradiance (N, 3) at the points, and statistics."""

    radiosity: np.ndarray
    irradiance: np.ndarray
    stats: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------ geometry kernels
def lambert_unclipped(R, nx, triangles=False):
    """Point-to-polygon form factors from vertices relative to the points, no clipping.

    R (3, 4, m) component-major vertices relative to x (triangles repeat vertex 2), nx (3, m)
    unit normals. Valid when x lies strictly in front of the (one-sided) polygon and every vertex
    is on or above x's horizon; then ``F = -(1/2 pi) sum_i gamma_i n.c_i/|c_i|`` (see
    :mod:`core.form_factors`), clamped to [0, 1]. ``triangles``: every polygon is a padded
    triangle, so its three edges are summed (see :func:`_lambert_sum`).
    """
    S = _lambert_sum([R[:, i] for i in range(4)], (nx[0], nx[1], nx[2]), triangles)
    return np.clip(-S / _TWO_PI, 0.0, 1.0)


def _lambert_sum(R, nn, triangles):
    """Lambert's edge sum over padded polygons R (4 vertices, R[i] a 3-sequence of arrays).
    A padded triangle's edge 2 -> 3 has zero length (its term is exactly 0) and its edge
    3 -> 0 is edge 2 -> 0: with ``triangles`` (all of them are) the sum takes the three real
    edges, the same value in a quarter less work."""
    S = _edge_term(R[0], R[1], nn)
    S += _edge_term(R[1], R[2], nn)
    if triangles:
        S += _edge_term(R[2], R[0], nn)
    else:
        S += _edge_term(R[2], R[3], nn)
        S += _edge_term(R[3], R[0], nn)
    return S


def _edge_term(a, b, n):
    """``gamma n.c / |c|`` of Lambert's formula for edges a -> b (each a tuple of 3 (m,) arrays
    relative to the points), n the unit normals (tuple of 3); 0 for zero-length edges (and
    wherever |c| = 0, where n.c = 0 too: the denominator is floored). In place where it can be:
    this is the innermost kernel of the fits and of exact form factors."""
    c0 = a[1] * b[2]; c0 -= a[2] * b[1]
    c1 = a[2] * b[0]; c1 -= a[0] * b[2]
    c2 = a[0] * b[1]; c2 -= a[1] * b[0]
    nc = c0 * c0; nc += c1 * c1; nc += c2 * c2
    np.sqrt(nc, out=nc)
    g = a[0] * b[0]; g += a[1] * b[1]; g += a[2] * b[2]
    np.arctan2(nc, g, out=g)
    c0 *= n[0]; c1 *= n[1]; c2 *= n[2]
    c0 += c1; c0 += c2
    g *= c0
    np.maximum(nc, 1e-300, out=nc)
    g /= nc
    return g


def lambert_horizon_clipped(R, nx, d):
    """Point-to-polygon form factors of convex polygons that cross the points' horizons.

    R (3, 4, m) component-major vertices relative to x (triangles repeat vertex 2), nx (3, m)
    unit normals, d (4, m) the vertices' heights ``nx . r`` above the horizon. Valid when x lies
    strictly in front of the polygon's plane (then no clipped vertex coincides with x). The
    polygon is clipped to ``d >= 0`` edge by edge: an edge keeps its inside part (from or to its
    crossing point), and the clipped polygon closes along the horizon from the exit crossing to
    the entry one (a convex polygon crosses a plane at most twice). Lambert's sum over those at
    most 5 edges, ``F = -(1/2 pi) sum``, clamped to [0, 1]; a polygon wholly below gives 0.
    Agrees with :func:`core.form_factors.point_to_polygon` to round-off
    (tests/core/test_local_pass.py)."""
    m = R.shape[2]
    nn = (nx[0], nx[1], nx[2])
    S = np.zeros(m)
    ex = [np.zeros(m), np.zeros(m), np.zeros(m)]
    en = [np.zeros(m), np.zeros(m), np.zeros(m)]
    for i in range(4):
        j = (i + 1) % 4
        da, db = d[i], d[j]
        ina, inb = da >= 0, db >= 0
        cross = ina != inb
        t = np.where(cross, da / np.where(cross, da - db, 1.0), 0.0)
        a2, b2 = [], []
        for c in range(3):
            a, b = R[c, i], R[c, j]
            pc = a + t * (b - a)
            a2.append(np.where(ina, a, pc))
            b2.append(np.where(inb, b, pc))
            ex[c] = np.where(ina & ~inb, pc, ex[c])
            en[c] = np.where(~ina & inb, pc, en[c])
        S += np.where(ina | inb, _edge_term(a2, b2, nn), 0.0)
    S += _edge_term(ex, en, nn)
    return np.clip(-S / _TWO_PI, 0.0, 1.0)


def _same_normal(a, b):
    """Whether unit normals a and b (N, 3) agree (to 1e-9 in the cosine)."""
    return np.einsum("ij,ij->i", a, b) > 1.0 - 1e-9


def _ancestor_entries(parent, start, leaves):
    """CSR entries ``start[n]:start[n+1]`` of every leaf and of all its ancestors, walking all
    leaves up one level per step: (owner position (M,), entry index (M,)), sorted by owner."""
    cur = np.asarray(leaves).copy()
    pos = np.arange(len(cur))
    owners, ids = [], []
    while len(cur):
        a, b = start[cur], start[cur + 1]
        owners.append(np.repeat(pos, b - a))
        ids.append(index_ranges(a, b))
        par = parent[cur]
        keep = par >= 0
        cur, pos = par[keep], pos[keep]
    if not owners:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    o = np.concatenate(owners)
    v = np.concatenate(ids)
    srt = np.argsort(o, kind="stable")
    return o[srt], v[srt]


def clip_polygons(Q, d):
    """Clip convex polygons (m, K, 3) to ``d >= 0`` (d (m, K) per vertex); Sutherland-Hodgman.

    Returns the clipped polygons (m, K + 1, 3), compacted to the front and padded by repeating the
    last vertex (zero-length edges, zero-area fan triangles), and their vertex counts (m,).
    """
    m, K, _ = Q.shape
    ins = d >= 0
    Qn = np.roll(Q, -1, axis=1)
    dn = np.roll(d, -1, axis=1)
    cross = ins != np.roll(ins, -1, axis=1)
    t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
    cand = np.empty((m, 2 * K, 3))
    cand[:, 0::2] = Q
    cand[:, 1::2] = Q + t[..., None] * (Qn - Q)
    valid = np.empty((m, 2 * K), bool)
    valid[:, 0::2] = ins
    valid[:, 1::2] = cross
    # Compact the valid candidates to the front in order (a scatter by running count, which is
    # cheaper than a stable sort of each row), then pad by repeating the last one.
    cnt = valid.sum(axis=1)
    r, col = np.nonzero(valid)
    src = np.zeros((m, 2 * K), np.int64)
    src[r, (np.cumsum(valid, axis=1) - 1)[r, col]] = col
    take = np.minimum(np.arange(K + 1)[None], np.maximum(cnt - 1, 0)[:, None])
    idx = np.take_along_axis(src, take, axis=1)
    return np.take_along_axis(cand, idx[..., None], axis=1), cnt


def sample_convex(Q, u1, u2):
    """Uniform points on convex polygons (m, K, 3) (padded by repeated vertices) for uniform
    (u1, u2) in [0, 1)^2: a fan triangle chosen by area with u1 (rescaled), then uniform inside
    it. Stratification of (u1, u2) carries over. Returns points (m, 3) and polygon areas (m,)."""
    a = Q[:, 1:-1] - Q[:, :1]
    b = Q[:, 2:] - Q[:, :1]
    area = 0.5 * np.linalg.norm(np.cross(a, b), axis=2)            # (m, K-2)
    cum = np.cumsum(area, axis=1)
    tot = cum[:, -1]
    x = u1 * tot
    i = np.minimum((cum <= x[:, None]).sum(axis=1), area.shape[1] - 1)
    prev = np.where(i > 0, np.take_along_axis(cum, np.maximum(i - 1, 0)[:, None], 1)[:, 0], 0.0)
    ai = np.take_along_axis(area, i[:, None], 1)[:, 0]
    w = np.clip(np.where(ai > 0, (x - prev) / np.where(ai > 0, ai, 1.0), 0.5), 0.0, 1.0)
    s = np.sqrt(w)
    p0 = Q[:, 0]
    p1 = np.take_along_axis(Q, (i + 1)[:, None, None].repeat(3, 2), 1)[:, 0]
    p2 = np.take_along_axis(Q, (i + 2)[:, None, None].repeat(3, 2), 1)[:, 0]
    y = (1 - s)[:, None] * p0 + (s * (1 - u2))[:, None] * p1 + (s * u2)[:, None] * p2
    return y, tot


def _fan_share(tri_area):
    """(N,) share of fan triangle (0, 1, 2) in the area of padded polygons whose two fan
    triangles have areas ``tri_area`` (N, 2); 1 for triangles and degenerate polygons."""
    tot = tri_area.sum(axis=1)
    return np.where(tot > 0, tri_area[:, 0] / np.where(tot > 0, tot, 1.0), 1.0)


def _fan_points(VT, fan0, idx, u1, u2, triangles=False):
    """Uniform points (M, 3) on padded convex polygons ``idx`` (M,) of a component-major vertex
    table VT (3, 4, N) for uniform (u1, u2): u1 picks fan triangle (0, 1, 2) or (0, 2, 3) by its
    share ``fan0`` of the area and, rescaled, the point inside it with u2 (as
    :func:`sample_convex`, with the shares precomputed). ``triangles``: every polygon is a
    padded triangle (share 1), so u1 stays in fan triangle (0, 1, 2) and vertex 3 is not read."""
    out = np.empty((len(idx), 3))
    if triangles:
        sq = np.sqrt(u1)
        c1 = sq * (1.0 - u2)
        c2 = sq * u2
        a0 = 1.0 - sq
        for k in range(3):
            Vk = VT[k]
            out[:, k] = a0 * Vk[0, idx] + c1 * Vk[1, idx] + c2 * Vk[2, idx]
        return out
    f = fan0[idx]
    second = u1 >= f
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(second, (u1 - f) / (1.0 - f), u1 / f)
    w = np.clip(np.where(np.isfinite(w), w, 0.5), 0.0, 1.0)
    sq = np.sqrt(w)
    c1 = sq * (1.0 - u2)
    c2 = sq * u2
    a0 = 1.0 - sq
    # Fan triangle (0, 1, 2) or (0, 2, 3): three vertex gathers, from the flattened table.
    n = VT.shape[2]
    flat = VT.reshape(3, -1)
    j1 = idx + n * (1 + second)
    j2 = j1 + n
    for k in range(3):
        Fk = flat[k]
        out[:, k] = a0 * Fk[idx] + c1 * Fk[j1] + c2 * Fk[j2]
    return out


def stratified_pairs(rng, count, R, shift=None):
    """(u1, u2) for ``count`` sets of R samples: a jittered k x k grid when R = k^2, else u1
    stratified in 1D and u2 in [0, 1); shape (count * R,).

    ``shift`` (count, 2) in [0, 1): the sets' offsets, by default random (from ``rng``, which
    is not used when they are given). Given, sample j of a
    set takes its jitter in its cell from ``frac(shift + j * R2_SEQUENCE)``: each sample is still
    uniform in its cell when the shift is, and sets with well-spread shifts (see
    :func:`sequence_offsets`) are stratified against one another too."""
    k = int(round(np.sqrt(R)))
    if R == 1 and shift is not None:
        return shift[:, 0].copy(), shift[:, 1].copy()     # (j + frac(shift)) / R with j = 0
    j = np.tile(np.arange(R), count)
    if shift is None:
        a, b = rng.random(count * R), rng.random(count * R)
    else:
        a = np.repeat(shift[:, 0], R) + j * R2_SEQUENCE[0]
        b = np.repeat(shift[:, 1], R) + j * R2_SEQUENCE[1]
        a -= np.floor(a)
        b -= np.floor(b)
    if k * k == R:
        return (j % k + a) / k, (j // k + b) / k
    return (j + a) / R, b


# ------------------------------------------------------------------------------ the local pass
class LocalPass:
    """Per-solution state of the local pass (ray caster, link lists per node, node tables)."""

    def __init__(self, solution):
        self.sol = solution
        h = solution.hierarchy
        self.h = h
        sc = solution.scene
        self.caster = getattr(solution, "_caster", None)
        if self.caster is None:
            from .visibility import RayCaster
            self.caster = RayCaster(sc.poly_vertices, sc.poly_nverts, sc.poly_casts_shadow,
                                    scene_size=sc.offset_scale)
            solution._caster = self.caster
        self.order, self.start = solution.links_by_receiver()
        # rays per link of the global pass's visibility (a k x k grid): the sample size behind
        # the stored V, for ray_allocation='uncertainty'
        try:
            grid = SolverSettings.from_json(solution.settings_json).visibility_grid
        except (TypeError, ValueError, AttributeError):
            grid = SolverSettings().visibility_grid
        self.visibility_rays = grid ** 2
        nd = h.nodes
        n = nd.n
        self.kind = nd.kind[:n].copy()
        self.lum = solution.B.mean(axis=1)
        # Cluster sources show each leaf their projected radiosity towards it (core.clusters).
        self._box_centre = 0.5 * (nd.lo[:n] + nd.hi[:n])
        self._radiosity_moments = h.projection.radiosity_moments(solution.B[:n])
        self.size = np.linalg.norm(nd.hi[:n] - nd.lo[:n], axis=1)
        # Component-major copies for the form-factor kernels' gathers: (3, 4, n), (3, n).
        self._verts_cm = np.ascontiguousarray(nd.verts[:n].transpose(2, 1, 0))
        self._normal_cm = np.ascontiguousarray(nd.normal[:n].T)
        # Shadow-ray targets: the vertices lifted by the ray epsilon along the element's
        # normal, so that points sampled on them lie just above its surface.
        self._verts_lifted_cm = self._verts_cm + self.caster.epsilon * self._normal_cm[:, None, :]
        # Padded triangles (vertex 3 repeats vertex 2): Lambert's sum takes three edges.
        self._triangle = (nd.nverts[:n] == 3) & (nd.verts[:n, 3] == nd.verts[:n, 2]).all(axis=1)
        self.cum_side_area = np.cumsum(h.sides.area[h.side_order])
        # Areas of the two fan triangles (0, 1, 2) and (0, 2, 3) of every node polygon.
        vv = nd.verts[:n]
        self.tri_area = np.stack([
            0.5 * np.linalg.norm(np.cross(vv[:, 1] - vv[:, 0], vv[:, 2] - vv[:, 0]), axis=1),
            0.5 * np.linalg.norm(np.cross(vv[:, 2] - vv[:, 0], vv[:, 3] - vv[:, 0]), axis=1)], 1)
        # Share of fan triangle (0, 1, 2) in each polygon's area, for sampling points uniformly
        # (:func:`_fan_points`): element nodes, and the sides that cluster rays aim at.
        self._fan0 = _fan_share(self.tri_area)
        self._has_area = self.tri_area.sum(axis=1) > 0
        sd = h.sides
        sv = np.asarray(sd.verts, np.float64)
        self._side_verts_cm = np.ascontiguousarray(sv.transpose(2, 1, 0))
        self._side_fan0 = _fan_share(np.stack([
            0.5 * np.linalg.norm(np.cross(sv[:, 1] - sv[:, 0], sv[:, 2] - sv[:, 0]), axis=1),
            0.5 * np.linalg.norm(np.cross(sv[:, 2] - sv[:, 0], sv[:, 3] - sv[:, 0]), axis=1)], 1))
        self.variation = self._subtree_variation()
        self.open_scale = self._irradiance_scale()
        self.open_tolerance = OPEN_TOLERANCE
        # Frames of element nodes (centre, e1, e2 in the plane, size) for the form-factor fits.
        e1 = vv[:, 1] - vv[:, 0]
        e1 = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
        self.frames = (nd.centroid[:n].copy(), e1, np.cross(nd.normal[:n], e1),
                       np.maximum(self.size, 1e-300))
        self._virtual = None
        self._walk = None
        self._fit_keys = np.zeros(0, np.int64)
        self._fit_coef = np.zeros((0, 6))
        self._fit_ok = np.zeros(0, bool)
        self.field_side = self._smooth_sides()

    def _smooth_sides(self):
        """Per side: whether the scene gives its polygon corner (shading) normals that are not
        its own normal (smooth shading). There the form factors are fitted with the normals of
        that field (:meth:`field_normals`), which the renderer gives its points."""
        sides = self.h.sides
        vn = getattr(self.sol.scene, "poly_vertex_normals", None)
        out = np.zeros(len(sides.nverts), bool)
        if vn is None or not len(out):
            return out
        q = np.asarray(vn, np.float64)[sides.polygon]                 # (S, 4, 3)
        fn = np.where(sides.is_back[:, None], -sides.normal, sides.normal)
        c = np.einsum("skj,sj->sk", q, fn)
        used = np.arange(4)[None] < sides.nverts[:, None]
        return ((c < 1.0 - 1e-9) & used).any(axis=1)

    def field_normals(self, side, p):
        """The normals (N, 3) at points p (N, 3) of sides ``side`` (N,) that the fits use: the
        smooth-shading field (:func:`core.geometry.shading_normals`, turned with a back side)
        on smooth sides, else the side's normal."""
        sides = self.h.sides
        out = sides.normal[side].copy()
        m = self.field_side[side]
        if m.any():
            sc = self.sol.scene
            poly = sides.polygon[side[m]]
            V, nv = sc.poly_vertices[poly], sc.poly_nverts[poly]
            st, tt = inverse_parametric(V, nv, p[m])
            back = sides.is_back[side[m]]
            fn = np.where(back[:, None], -out[m], out[m])
            sm = shading_normals(np.asarray(sc.poly_vertex_normals, np.float64)[poly], nv, st, tt,
                                 fn)
            out[m] = np.where(back[:, None], -sm, sm)
        return out

    def _irradiance_scale(self):
        """Per node: the area-weighted mean stored irradiance of the leaves below it (channel
        mean), floored at OPEN_FLOOR x the mean over all leaves (dark corners): the scale that
        opening and fit tolerances are relative to."""
        nd = self.h.nodes
        n = nd.n
        leaf = (self.kind == ELEMENT) & (nd.child_start[:n] < 0)
        Hl = self.sol.H_down[:n].mean(axis=1)
        acc = np.where(leaf, Hl * nd.area[:n], 0.0)
        area = np.where(leaf, nd.area[:n], 0.0)
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[nd.parent[lv] >= 0]
            np.add.at(acc, nd.parent[lv], acc[lv])
            np.add.at(area, nd.parent[lv], area[lv])
        scale = np.where(area > 0, acc / np.where(area > 0, area, 1.0), 0.0)
        floor = OPEN_FLOOR * (float(Hl[leaf].mean()) if leaf.any() else 0.0)
        return np.maximum(scale, floor)

    def virtual_links(self):
        """The links with their sources opened for their receiver (see the module docstring):
        a dict of arrays ``recv, src, V, flags, F`` sorted by receiver and the CSR ``start``."""
        if self._virtual is not None:
            return self._virtual
        links = self.sol.links
        nd = self.h.nodes
        recv, src, V, fl, F = links.recv, links.src, links.V, links.flags, links.F
        parts = []
        if self.open_tolerance is not None and len(recv):
            limit = self.open_tolerance * self.open_scale
            for _ in range(64):
                err = F * V * self.variation[src]
                op = (err > limit[recv]) & (nd.child_start[src] >= 0) \
                    & ((self.kind[src] == ELEMENT) | (self.kind[src] == CLUSTER))
                if not op.any():
                    break
                parts.append((recv[~op], src[~op], V[~op], fl[~op], F[~op]))
                kids, ow = self.h.children(src[op])
                i = np.nonzero(op)[0][ow]
                F = F[i] * nd.area[kids] / np.where(nd.area[src[i]] > 0, nd.area[src[i]], 1.0)
                recv, src, V, fl = recv[i], kids, V[i], fl[i]
        parts.append((recv, src, V, fl, F))
        r = np.concatenate([p[0] for p in parts])
        srt = np.argsort(r, kind="stable")
        vl = {k: np.concatenate([p[j] for p in parts])[srt]
              for j, k in enumerate(("recv", "src", "V", "flags", "F"))}
        vl["start"] = np.searchsorted(vl["recv"], np.arange(nd.n + 1))
        self._virtual = vl
        return vl

    def _subtree_variation(self):
        """Per node, how far the radiosity of the leaves below it may be from the node's own
        (area-weighted mean absolute deviation, channel mean, accumulated down the subtree):
        ``Delta = sum_c (A_c / A) (|B_c - B| + Delta_c)``, 0 at leaves. Clusters get their whole
        radiosity: their form factor is an isotropic estimate, as uncertain as that."""
        nd = self.h.nodes
        n = nd.n
        lum = self.lum
        delta = np.zeros(n)
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[nd.parent[lv] >= 0]
            par = nd.parent[lv]
            m = (self.kind[lv] == ELEMENT) & (self.kind[par] == ELEMENT)
            lv, par = lv[m], par[m]
            if not len(lv):
                continue
            w = nd.area[lv] / np.where(nd.area[par] > 0, nd.area[par], 1.0)
            np.add.at(delta, par, w * (np.abs(lum[lv] - lum[par]) + delta[lv]))
        cl = self.kind == CLUSTER
        delta[cl] = lum[cl]
        return delta

    def prepare(self, leaves, cancel=None, counts=None, threads=1):
        """Form-factor fits for every virtual link reaching ``leaves`` (unique leaf ids), the
        missing ones computed on up to ``threads`` threads (each fit is its link's and node's
        alone, whichever thread computes it).

        A link is fitted over its receiver; where the fit fails (near field) or the receiver is
        a cluster, the link is pushed down to the receiver's children on the way to the leaves
        -- a link at a node is the same link at each of its children for the points below --
        and fitted there, down to the leaves, where a failed fit means exact evaluation per
        point. Fits are kept per (virtual link, node) for the solution; this call builds the
        list of (link, node, fitted) the chunks walk, as a CSR over nodes (``self._walk``)."""
        vl = self.virtual_links()
        nd = self.h.nodes
        n = nd.n
        need = np.zeros(n, bool)
        below = np.zeros(n)                       # points under each node
        leaves = np.asarray(leaves)
        np.add.at(below, leaves, 1.0 if counts is None else counts)
        cur = np.unique(leaves)
        while len(cur):
            need[cur] = True
            cur = nd.parent[cur]
            cur = np.unique(cur[(cur >= 0)])
            cur = cur[~need[cur]]
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[(nd.parent[lv] >= 0) & need[lv]]
            np.add.at(below, nd.parent[lv], below[lv])
        if counts is None:
            below[:] = np.inf
        st = vl["start"]
        recv = np.nonzero(need[:n] & (st[1:n + 1] > st[:n]))[0]
        fv = index_ranges(st[recv], st[recv + 1])                      # virtual links
        fa = vl["recv"][fv]                                       # at their receivers
        out_v, out_a, out_f = [], [], []
        while len(fv):
            check_cancel(cancel)
            # A fit costs 13 evaluations: not worth it for fewer points than that below a node
            # that has no children to share it with (the points take exact values instead).
            few = below[fa] < FIT_MIN_POINTS
            el = (self.kind[fa] == ELEMENT) & ~few
            ok = np.zeros(len(fv), bool)
            if el.any() and INTERP_TOLERANCE is not None:
                ok[el] = self._stored_fits(fv[el], fa[el], threads)
            leafn = nd.child_start[fa] < 0
            done = ok | leafn | few | ~((self.kind[fa] == ELEMENT) | (self.kind[fa] == CLUSTER))
            out_v.append(fv[done]); out_a.append(fa[done]); out_f.append(ok[done])
            pv, pa = fv[~done], fa[~done]
            kids, ow = self.h.children(pa)
            keep = need[kids]
            fv, fa = pv[ow][keep], kids[keep]
        wv = np.concatenate(out_v) if out_v else np.zeros(0, np.int64)
        wa = np.concatenate(out_a) if out_a else np.zeros(0, np.int64)
        wf = np.concatenate(out_f) if out_f else np.zeros(0, bool)
        srt = np.argsort(wa, kind="stable")
        wv, wa, wf = wv[srt], wa[srt], wf[srt]
        coef = np.zeros((len(wv), 6))
        if wf.any():
            key = wv[wf] * np.int64(n) + wa[wf]
            coef[wf] = self._fit_coef[np.searchsorted(self._fit_keys, key)]
        self._walk = {"v": wv, "node": wa, "fitted": wf, "coef": coef,
                      "start": np.searchsorted(wa, np.arange(n + 1))}
        return self._walk

    def _stored_fits(self, v, a, threads=1):
        """Accepted (bool per pair) fits of virtual links v over element nodes a; computes and
        stores the missing ones (in parts on up to ``threads`` threads)."""
        n = self.h.nodes.n
        key = v * np.int64(n) + a
        keys = self._fit_keys
        pos = np.searchsorted(keys, key)
        have = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == key) if len(keys) \
            else np.zeros(len(key), bool)
        miss = np.nonzero(~have)[0]
        if len(miss):
            uk, first = np.unique(key[miss], return_index=True)
            mv, ma = v[miss][first], a[miss][first]
            coef = np.zeros((len(uk), 6)); okk = np.zeros(len(uk), bool)
            ua, lo = np.unique(ma, return_inverse=True)
            vl = self.virtual_links()
            # Parts on the threads (numpy releases the GIL in the heavy parts).
            parts = np.array_split(np.arange(len(uk)),
                                   max(1, min(int(threads), len(uk) // FIT_PART)))

            def fit(i):
                ix = parts[i]
                c, g, _, _ = self._fit_entries(ua, lo[ix], vl["src"][mv[ix]])
                return ix, c, g

            for ix, c, g in in_order(fit, len(parts), len(parts)):
                coef[ix] = c; okk[ix] = g
            # Merge the new (sorted, absent) keys into the sorted table: O(n), no sort.
            new = np.zeros(len(keys) + len(uk), bool)
            new[np.searchsorted(keys, uk) + np.arange(len(uk))] = True
            self._fit_keys = _merged(keys, uk, new)
            self._fit_coef = _merged(self._fit_coef, coef, new)
            self._fit_ok = _merged(self._fit_ok, okk, new)
            keys = self._fit_keys
            pos = np.searchsorted(keys, key)
        return self._fit_ok[pos]

    def chain_walk(self, leaves):
        """Entries of the prepared walk (:meth:`prepare`) reaching each leaf from its ancestors
        and itself: (owner position (M,), walk index (M,)), sorted by owner."""
        return _ancestor_entries(self.h.nodes.parent, self._walk["start"], leaves)

    # ------------------------------------------------------------------ locate
    def locate(self, points, normals, polygons):
        """Side and leaf element of each point: (side (N,), leaf (N,)). -1 where none."""
        h = self.h
        sides = h.sides
        side = sides.side_for(polygons, normals)
        ok = side >= 0
        leaf = np.full(len(points), -1, np.int64)
        if ok.any():
            sd = side[ok]
            s, t = inverse_parametric(sides.verts[sd], sides.nverts[sd], points[ok])
            leaf[ok] = h.locate(sd, s, t)
        return side, leaf

    def chain_links(self, leaves):
        """Links received by each leaf and its ancestors: (owner position (M,), link (M,)),
        sorted by owner. Walks all leaves up the hierarchy one level per step."""
        o, idx = _ancestor_entries(self.h.nodes.parent, self.start, leaves)
        return o, self.order[idx]

    # ------------------------------------------------------------------ shading
    def shade(self, points, normals, polygons, settings: LocalPassSettings, *, uv=None,
              reflectance=None, sequence=None, weights=None, progress=None,
              cancel=None) -> ShadeResult:
        t0 = time.perf_counter()
        validate_local(settings)
        method = str(settings.method).upper()
        points = np.asarray(points, np.float64).reshape(-1, 3)
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        polygons = np.asarray(polygons, np.int64).reshape(-1)
        N = len(points)
        if weights is not None:
            weights = _check_weights(weights, N)
        sol = self.sol
        sides = self.h.sides
        side, leaf = self.locate(points, normals, polygons)
        ok = leaf >= 0
        rho = np.zeros((N, 3))
        rho[ok] = sides.rho[side[ok]]
        tex = texture_reflectance(sol.scene, polygons, uv)
        textured = np.zeros(N, bool)
        if tex is not None:
            rho = np.where(tex[1][:, None], tex[0], rho)
            textured = tex[1]
        if reflectance is not None:
            rho = np.where(ok[:, None], np.asarray(reflectance, np.float64).reshape(-1, 3), 0.0)
            textured = ok.copy()
        E = np.zeros((N, 3))
        E[ok] = sides.emission[side[ok]]
        H = np.zeros((N, 3))
        stats = {"method": method, "points": int(N), "shadow_rays": 0, "pairs": 0,
                 "pairs_interpolated": 0, "pairs_fast_ff": 0, "pairs_clipped_ff": 0, "chunks": 0}
        t_locate = time.perf_counter() - t0
        phase = {"links": 0.0, "form_factors": 0.0, "rays": 0.0, "sum": 0.0}
        if method in ("A", "A_SMOOTH"):
            H[ok] = sol.H_down[leaf[ok]]
            if method == "A_SMOOTH":
                H[ok] = self._smooth_irradiance(points[ok], side[ok], leaf[ok])
        else:
            seq = np.arange(N) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
            if len(seq) != N:
                raise ValueError(f"sequence has {len(seq)} indices for {N} points")
            threads = worker_threads(settings.threads)
            # the located points in the order of the sampling sequence (ties: in the order given)
            idx = np.nonzero(ok)[0]
            idx = idx[np.argsort(seq[idx], kind="stable")]
            # Points whose normal is the one the fits assume there (the leaf's, or on smooth
            # sides the shading field's) can use them; the others take exact form factors.
            on_fit = np.zeros(N, bool)
            on_fit[idx] = _same_normal(normals[idx], self.field_normals(side[idx], points[idx]))
            t = time.perf_counter()
            ulv, upos, ucnt = np.unique(leaf[idx], return_inverse=True, return_counts=True)
            upos = upos.reshape(-1)
            self.prepare(ulv, cancel, counts=ucnt, threads=threads)
            phase["prepare_fits"] = time.perf_counter() - t
            # the entries reaching each leaf: a point's (point, link) pairs
            chain = self.chain_walk(ulv)
            cost = np.bincount(chain[0], minlength=len(ulv)).astype(np.int64)[upos]
            if method in ("C", "D"):
                cost = cost * max(int(settings.rays), 1)      # C and D hold rays x pairs
            draws = np.zeros(N, np.int64)
            if method in ("E", "F"):
                wts = None if weights is None else weights[idx]
                draws[idx] = self.point_draws(leaf[idx], ulv, ucnt, settings, method, chain, wts)
                stats["draws_per_point_max"] = int(draws.max()) if N else 0
                # E and F hold draws besides pairs (up to MAX_DRAW_SHARE x rays for a point)
                cost = cost + draws[idx]
            # E's and F's CDF offsets are numbered along the points of each leaf, all of them
            leaf_rank = rank_among_equal(upos, len(ulv))
            group, gstart, gcost = _sampling_groups(cost, GROUP_PAIRS)
            budget = max(min(int(settings.chunk_pairs), MAX_CHUNK_PAIRS), 1)
            chunks = [(int(gstart[g0]), int(gstart[g1])) for g0, g1
                      in self._chunks(gcost, budget, threads)]
            stats["chunks"] = len(chunks)
            stats["sampling_groups"] = len(gcost)
            # one origin per render for the sampling sequence (see sequence_offsets), and one
            # offset per sampling group for the rays' targets
            origin = np.random.default_rng([int(settings.seed), 0, 1]).random(3)
            gshift = keyed_uniform(int(settings.seed), GROUP_STREAM,
                                   np.arange(2 * len(gcost))).reshape(-1, 2)

            def work(ci):
                check_cancel(cancel)
                a, b = chunks[ci]
                sel = idx[a:b]
                return sel, self._shade_chunk(points[sel], normals[sel], leaf[sel], on_fit[sel],
                                              method, settings, origin, draws[sel], group[a:b],
                                              leaf_rank[a:b], gshift)

            for ci, (sel, res) in enumerate(in_order(work, len(chunks), threads)):
                self._collect(H, stats, phase, sel, res)
                report(progress, "shade", (ci + 1) / len(chunks))
                check_cancel(cancel)
        # Untextured points of method A return the stored leaf radiosity exactly.
        B = E + rho * H
        if method == "A":
            plain = ok & ~textured
            B[plain] = sol.B[leaf[plain]]
        stats["seconds"] = time.perf_counter() - t0
        stats["seconds_phases"] = {"locate": t_locate, **phase}
        if self._walk is not None and method not in ("A", "A_SMOOTH"):
            stats["walk_entries"] = int(len(self._walk["v"]))
            stats["walk_fitted_share"] = float(self._walk["fitted"].mean()) if len(self._walk["v"]) else 0.0
        stats["links_per_point"] = stats["pairs"] / max(N, 1)
        stats["shadow_rays_per_point"] = stats["shadow_rays"] / max(N, 1)
        stats["unlocated_points"] = int((~ok).sum())
        report(progress, "shade", 1.0)
        return ShadeResult(B, H, stats)

    def point_draws(self, leaves, ul, counts, settings, method, chain=None, weights=None):
        """E's and F's draws per point (n,) for points on ``leaves`` (n,) (unique ``ul`` with
        ``counts`` points each; the walk prepared for them, :meth:`prepare`; ``chain``: its
        :meth:`chain_walk` of ``ul`` if the caller has it): ``rays`` each,
        or with ``ray_allocation='uncertainty'`` the call's budget shared over the points in
        proportion to their leaf's D, the sum over its sampled entries of lum(B_src) F
        :meth:`ray_spread` (the links' weight, here with the link's receiver-averaged form factor
        F): Neyman's allocation over points, as the entries' weights are over links.

        The budget is ``rays`` x the points with D > 0 (points with D = 0 have nothing to
        sample and get 1 draw outside it). A point gets ``rint(s D)`` clamped to [1,
        ``MAX_DRAW_SHARE`` x ``rays``], the scale s chosen so that the clamped shares average
        ``rays``; the counts depend on the solution only, never on a ray's answer, so each
        point stays unbiased (every sampled link keeps a probability > 0).

        ``weights`` (n,) in [0, 1], optional: each point's share of the value it is averaged
        into (an edge pixel's coverage share); a point then gets ``rint(s w D)`` and the budget
        is ``rays`` x the sum of the weights of the points with w D > 0 (see the module
        docstring): a point of weight 0 draws once. The bisection runs over classes of points
        with equal draws: leaves, or with weights (leaf, weight) pairs.
        """
        Nr = int(settings.rays)
        if str(settings.ray_allocation) != "uncertainty" or not len(ul):
            return np.full(len(leaves), Nr, np.int64)
        vl = self.virtual_links()
        lo, wi = self.chain_walk(ul) if chain is None else chain
        ev = self._walk["v"][wi]
        a = self.lum[vl["src"][ev]] * vl["F"][ev] * self.ray_spread(vl["V"][ev])
        if method == "F":                               # fully visible links draw no ray
            a = np.where((vl["flags"][ev] & FULLY_VISIBLE) > 0, 0.0, a)
        D = np.bincount(lo, weights=np.maximum(a, 0.0), minlength=len(ul))
        pos = np.searchsorted(ul, leaves)
        if weights is None:                             # classes: the leaves
            inv, cw, cn, cD = pos, np.ones(len(ul)), np.asarray(counts, np.float64), D
        else:                                           # classes: (leaf, weight) pairs
            w = np.asarray(weights, np.float64)
            order = np.lexsort((w, pos))
            ps, ws = pos[order], w[order]
            brk = np.ones(len(ps), bool)
            brk[1:] = (ps[1:] != ps[:-1]) | (ws[1:] != ws[:-1])
            inv = np.empty(len(ps), np.int64)
            inv[order] = np.cumsum(brk) - 1
            first = np.flatnonzero(brk)
            cw = ws[first]
            cn = np.diff(np.append(first, len(ps))).astype(np.float64)
            with np.errstate(invalid="ignore"):          # an infinite D at weight 0
                cD = D[ps[first]] * cw
        can = np.isfinite(cD) & (cD > 0)
        n_can = float((cw[can] * cn[can]).sum())
        if n_can == 0:
            return np.where(cw[inv] > 0, Nr, 1).astype(np.int64)
        Dc, nc = cD[can], cn[can]

        def mean_draws(s):
            return float((np.clip(s * Dc, 1, MAX_DRAW_SHARE * Nr) * nc).sum()) / n_can

        # the clamps move the mean: bisect for the scale whose clamped shares average rays
        # (the mean grows with s; below 1 it cannot go, so rays = 1 gives 1 everywhere; with
        # weights <= 1 the largest shares reach it)
        lo_s, hi_s = 0.0, Nr * n_can / float((Dc * nc).sum())
        while mean_draws(hi_s) < Nr and hi_s < 1e300:
            hi_s *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo_s + hi_s)
            lo_s, hi_s = (mid, hi_s) if mean_draws(mid) < Nr else (lo_s, mid)
        s = lo_s
        per_class = np.ones(len(cD), np.int64)
        per_class[can] = np.clip(np.rint(s * Dc), 1, MAX_DRAW_SHARE * Nr).astype(np.int64)
        return per_class[inv]

    def ray_spread(self, V):
        """A shadow ray's standard deviation sqrt(V' (1 - V')) for links of stored visibility V,
        V' = (R V + 1) / (R + 2) by Laplace's rule over the R rays that measured V in the global
        pass: the weight of ``ray_allocation='uncertainty'``."""
        Vl = (V * self.visibility_rays + 1.0) / (self.visibility_rays + 2.0)
        return np.sqrt(Vl * (1.0 - Vl))

    @staticmethod
    def _collect(H, stats, phase, sel, res):
        Hc, nrays, npairs, nff, times = res
        H[sel] = Hc
        stats["pairs_exact"] = stats.get("pairs_exact", 0) + int(nff.get("pairs_fast_ff", 0)
                                                                 + nff.get("pairs_clipped_ff", 0))
        stats["shadow_rays"] += int(nrays)
        stats["pairs"] += int(npairs)
        for k, v in nff.items():
            stats[k] = stats.get(k, 0) + int(v)
        for k, v in times.items():
            phase[k] += v

    @staticmethod
    def _chunks(cost, budget, threads=1):
        """[start, end) ranges of consecutive sampling groups (:func:`_sampling_groups`), about
        equal in ``cost`` (n,) per group (their (point, link) pairs, plus E's and F's draws), as
        many as ``budget`` per chunk needs rounded up to a multiple of ``threads`` (every thread
        has work, and the last round keeps them all busy), at most one per group; a chunk
        exceeds ``budget`` by less than one group's cost."""
        n = len(cost)
        if n == 0:
            return []
        cum = np.cumsum(np.asarray(cost, np.int64))
        total = int(cum[-1])
        t = max(int(threads), 1)
        k = max(-(-total // max(int(budget), 1)), 1)
        k = min(-(-k // t) * t, n)
        if k <= 1:
            return [(0, n)]
        # chunk i ends at the first group where the running count reaches (i + 1) / k of it
        reach = -(-total * np.arange(1, k + 1, dtype=np.int64) // k)
        ends = np.unique(np.minimum(np.searchsorted(cum, reach, side="left") + 1, n))
        ends[-1] = n
        starts = np.concatenate([[0], ends[:-1]])
        return [(int(s), int(e)) for s, e in zip(starts, ends)]

    def _shade_chunk(self, x, nrm, leaves, on_fit, method, settings, origin, draws, group,
                     leaf_rank, gshift):
        """Irradiance (n, 3) at a chunk's points, in the order of the sampling sequence; see the
        module docstring for the estimators. ``on_fit`` (n,): the points whose normal is the one
        the fits were made with; ``draws`` (n,): E's and F's draws per point
        (:meth:`point_draws`); ``group`` (n,): each point's sampling group (whole groups,
        non-decreasing); ``leaf_rank`` (n,): each point's rank among the call's points of its
        leaf; ``gshift`` (G, 2): the groups' offsets of the rays' targets.

        What several points share is shared by the points of one (group, leaf), a *key* here:
        a CDF, the fits' use, the exact form factors' mean. So a point's value depends on its
        group's points alone, never on the other groups in the chunk.

        Work per point: the fitted entries of its leaf enter through the leaf's summed
        polynomial (18 multiply-adds whatever their number); the other entries are evaluated
        exactly per point; rays add per-(point, entry) corrections."""
        sol = self.sol
        nd = self.h.nodes
        B = sol.B
        times = {"links": 0.0, "form_factors": 0.0, "rays": 0.0, "sum": 0.0}
        t = time.perf_counter()
        n = len(x)
        g0 = int(group[0]) if n else 0
        ukey, inv = np.unique((group - g0) * np.int64(nd.n) + leaves, return_inverse=True)
        inv = inv.reshape(-1)
        ul = ukey % nd.n                                 # each key's leaf (repeated by groups)
        pshift = gshift[group]                           # each point's targets' offset
        vl = self.virtual_links()
        wk = self._walk
        lo, wi = self.chain_walk(ul)
        ev = wk["v"][wi]
        esrc, eV, efl, erecv = vl["src"][ev], vl["V"][ev], vl["flags"][ev], wk["node"][wi]
        Ne = len(lo)
        ecount = np.bincount(lo, minlength=len(ul))
        estart = np.concatenate([[0], np.cumsum(ecount)])
        H = np.zeros((n, 3))
        counts = {"pairs_interpolated": 0, "pairs_fast_ff": 0, "pairs_clipped_ff": 0,
                  "entries": int(Ne), "entries_fitted": 0, "draws": 0, "draws_without_ray": 0}
        times["links"] += time.perf_counter() - t
        if Ne == 0:
            return H, 0, 0, counts, times
        M = int(ecount[inv].sum())                       # (point, entry) pairs in all
        fully = (efl & FULLY_VISIBLE) > 0
        Vbar = np.where(fully, 1.0, eV) if method == "F" else eV
        # ---- form factors: fitted over the entry's node (prepared), else exact per pair
        t = time.perf_counter()
        fmean = np.zeros(Ne)
        fmax = np.zeros(Ne)
        frames = self.frames
        ecoef = wk["coef"][wi]
        leaf_flat = np.ones(len(ul), bool)
        np.logical_and.at(leaf_flat, inv, on_fit)
        rfit = wk["fitted"][wi] & leaf_flat[lo]
        fitted = rfit
        counts["entries_fitted"] = int(fitted.sum())
        # exact pairs: (point, entry) for the entries not fitted
        xe = np.nonzero(~fitted)[0]
        nx = np.bincount(lo[xe], minlength=len(ul))
        xs = np.concatenate([[0], np.cumsum(nx)])
        rank = np.full(Ne, -1, np.int64)
        rank[xe] = np.arange(len(xe)) - xs[lo[xe]]
        cnt = nx[inv]
        pstart = np.concatenate([[0], np.cumsum(cnt)])           # first exact pair of a point
        pp = np.repeat(np.arange(n), cnt)
        pe = xe[index_ranges(xs[inv], xs[inv] + cnt)]
        nudge = nd.centroid[leaves] - x
        FFx, nfast = self.point_form_factors(x, nrm, pp, esrc[pe], nudge)
        counts["pairs_fast_ff"] = int(nfast)
        counts["pairs_clipped_ff"] = int(len(pe) - nfast)
        counts["pairs_interpolated"] = int(M - len(pe))
        if len(pe):
            sums = np.bincount(pe, weights=FFx, minlength=Ne)
            fmean[xe] = (sums / np.maximum(np.bincount(pe, minlength=Ne), 1))[xe]
            mx = np.zeros(Ne)
            np.maximum.at(mx, pe, FFx)
            fmax[xe] = mx[xe]
        # Receiver-fitted entries: each quadratic re-expressed in its leaf's own frame (exactly:
        # receiver and leaf lie in one plane, so through the leaf's 9 nodes), once per entry;
        # per point it is then a 6-term dot product with the point's monomials. At the leaf's
        # centre (its frame's origin) it is the constant term: the importance of E and F.
        re_ = np.nonzero(rfit)[0]
        coefL = None
        if len(re_):
            key = lo[re_] * np.int64(nd.n) + erecv[re_]
            uk, gi = np.unique(key, return_inverse=True)
            gl, ga = uk // nd.n, uk % nd.n
            Pn, pinv = self._leaf_nodes(ul)
            ma = _monomials(Pn[gl].reshape(-1, 3), np.repeat(ga, 9), *frames).reshape(-1, 9, 6)
            T = np.einsum("gkn,gnm->gkm", pinv[gl], ma)             # (g, 6, 6)
            coefL = np.einsum("ekm,em->ek", T[gi], ecoef[re_])
            fc = coefL[:, 0]
            fmean[re_] = np.maximum(fc, 0.0)
            fmax[re_] = np.maximum(fc, 0.0) + 1e-300           # treated as possibly > 0
        times["form_factors"] += time.perf_counter() - t
        # ---- base sum with the stored (F: fully visible = 1) visibility
        t = time.perf_counter()
        Be = self._source_radiosity(esrc, ul[lo])                # (Ne, 3)
        wB = Vbar[:, None] * Be
        mono = None
        if fitted.any():
            mono = _monomials(x, leaves, *frames)                 # in each point's leaf frame
            G = np.zeros((len(ul), 6, 3))
            if len(re_):
                # per leaf: sum over its fitted entries of coefficients x weighted radiosity;
                # entries come grouped by leaf (the walk's CSR order), so one reduceat
                lr = lo[re_]
                first = np.flatnonzero(np.concatenate([[True], lr[1:] != lr[:-1]]))
                prod = coefL[:, :, None] * wB[re_, None, :]                  # (r, 6, 3)
                if np.all(lr[1:] >= lr[:-1]):
                    G[lr[first]] = np.add.reduceat(prod.reshape(len(re_), 18), first,
                                                   axis=0).reshape(-1, 6, 3)
                else:
                    np.add.at(G, lr, prod)
            H += np.einsum("nk,nkc->nc", mono, G[inv])
        if len(pe):
            w = FFx * Vbar[pe]
            for ch in range(3):
                H[:, ch] += np.bincount(pp, weights=w * Be[pe, ch], minlength=n)
        times["sum"] += time.perf_counter() - t

        fit_row = np.full(Ne, -1, np.int64)
        fit_row[re_] = np.arange(len(re_))

        def fitted_ff(pt, e):
            return np.clip(np.einsum("mk,mk->m", mono[pt], coefL[fit_row[e]]), 0.0, 1.0)

        def ff_at(pt, e):
            """FF of entries e at points pt (arrays of equal length)."""
            f = rfit[e]
            if len(e) and f.all():                       # the common case: no masks
                return fitted_ff(pt, e)
            out = np.zeros(len(e))
            if f.any():
                out[f] = fitted_ff(pt[f], e[f])
            g = ~fitted[e]
            if g.any():
                out[g] = FFx[pstart[pt[g]] + rank[e[g]]]
            return out

        nrays = 0
        t = time.perf_counter()
        inward = None
        if method in "CDEF":
            sid, slabel = np.unique(esrc, return_inverse=True)     # the entries' sources
            # Ray origins also step into the point's own leaf: a point on the edge it shares
            # with a perpendicular wall would otherwise shoot along that wall's plane.
            inward = nd.centroid[leaves] - x
            inward -= np.einsum("ij,ij->i", inward, nrm)[:, None] * nrm
            ln = np.linalg.norm(inward, axis=1, keepdims=True)
            inward = np.where(ln > 0, inward / np.where(ln > 0, ln, 1.0), 0.0)
        if method in ("C", "D"):
            R = int(settings.rays)
            # (point, entry) pairs that get rays: C every entry, D the primary ones. D draws the
            # same numbers as C and keeps the primary pairs' share, so the two agree exactly
            # where only primary sources carry light.
            rp = np.repeat(np.arange(n), ecount[inv])
            re = index_ranges(estart[inv], estart[inv] + ecount[inv])
            f = ff_at(rp, re)
            live = f > 0
            rp, re, f = rp[live], re[live], f[live]
            # the pairs of one source numbered in the points' sequence order within their
            # sampling group (see the module docstring): the neighbours' rays to a source are
            # stratified against one another
            shift = sequence_offsets(origin[1:], rank_among_equal(slabel[re], len(sid),
                                                                  group[rp]), esrc[re])
            shift += pshift[rp]
            shift -= np.floor(shift)
            u1, u2 = stratified_pairs(None, len(re), R, shift)
            if method == "D":
                keep = (efl[re] & PRIMARY) > 0
                rp, re, f = rp[keep], re[keep], f[keep]
                u1 = u1.reshape(-1, R)[keep].ravel(); u2 = u2.reshape(-1, R)[keep].ravel()
            if len(re):
                rep = np.repeat(np.arange(len(re)), R)
                blocked, valid, wr = self.shadow_rays(x[rp], nrm[rp], esrc[re], u1, u2,
                                                      inward[rp], rows=rep)
                nrays = int(valid.sum())
                wv = np.where(valid, wr, 0.0)
                nv = wv.reshape(-1, R).sum(axis=1)
                vis = np.where(blocked, 0.0, wv).reshape(-1, R).sum(axis=1)
                # the (weighted) fraction of unblocked rays
                V = np.where(nv > 0, vis / np.where(nv > 0, nv, 1.0), Vbar[re])
                d = f * (V - Vbar[re])
                for ch in range(3):
                    H[:, ch] += np.bincount(rp, weights=d * Be[re, ch], minlength=n)
        elif method in ("E", "F"):
            # Leaf-level distribution over the sampled entries (the paper's: per node).
            S = (fmax > 0) if method == "E" else (fmax > 0) & ~fully
            if str(settings.ray_allocation) == "uncertainty":
                weight = self.ray_spread(Vbar)                # a ray's standard deviation
            else:
                weight = eV                                   # the paper's eq. 5: B F V
            c = np.where(S, Be.mean(axis=1) * fmean * weight, 0.0)
            nS = np.bincount(lo, weights=S, minlength=len(ul))
            Dl = np.bincount(lo, weights=c, minlength=len(ul))
            u = float(settings.uniform_share)
            Dp, nSp = Dl[lo], nS[lo]
            with np.errstate(divide="ignore", invalid="ignore"):
                prob = np.where(S, np.where(Dp > 0, (1 - u) * c / np.where(Dp > 0, Dp, 1.0)
                                            + u / np.maximum(nSp, 1), 1.0 / np.maximum(nSp, 1)),
                                0.0)
            pts = np.nonzero(nS[inv] > 0)[0]
            if len(pts):
                # each key's CDF on its own (the same bits whatever else the chunk holds)
                cdf = _segment_cumsum(prob, estart[:-1], ecount)
                total = np.where(ecount > 0, cdf[np.maximum(estart[1:] - 1, 0)], 0.0)
                Np = draws[pts]                            # each drawing point's draws
                pr = np.repeat(pts, Np)
                lp = inv[pts]                              # each drawing point's key
                ds = np.concatenate([[0], np.cumsum(Np)])
                j = np.arange(ds[-1]) - np.repeat(ds[:-1], Np)
                # systematic: one offset per point, consecutive along the points of each leaf in
                # the sequence order (the leaf's CDF is theirs): neighbours draw complementary
                # links
                phi = sequence_offsets(origin[:1], leaf_rank[pts])[:, 0]
                r = (j + np.repeat(phi, Np)) / np.repeat(Np, Np) * np.repeat(total[lp], Np)
                k_lo, k_hi = np.repeat(estart[lp], Np), np.repeat(estart[lp + 1], Np)
                k = _segment_search(cdf, k_lo, k_hi, r)
                np.clip(k, k_lo, k_hi - 1, out=k)
                bad = prob[k] <= 0
                if bad.any():
                    k[bad] = _nearest_positive(prob, k[bad], k_lo[bad], k_hi[bad])
                # Draws are sorted by point and, within a point, by CDF position: equal
                # (point, entry) pairs are adjacent, so runs give the groups without a sort.
                brk = np.empty(len(k), bool)
                brk[0] = True
                np.not_equal(k[1:], k[:-1], out=brk[1:])
                brk[1:] |= pr[1:] != pr[:-1]
                gi = np.cumsum(brk) - 1
                ni = np.bincount(gi)
                gp = pr[brk]
                ge = k[brk]
                gf = ff_at(gp, ge)                       # the form factor, once per group
                castg = gf > 0
                cast = castg[gi]
                counts["draws"] = int(len(k))
                counts["draws_without_ray"] = int((~cast).sum())
                v = Vbar[k]                              # (a new array: fancy indexing)
                if cast.any():
                    ci = np.nonzero(cast)[0]
                    cg = np.nonzero(castg)[0]
                    at = np.cumsum(castg) - 1            # group -> position among the cast ones
                    gc = gp[cg]
                    # Each ray's target on its source: the rays to one source numbered in the
                    # points' sequence order within their sampling group (a point's own draws
                    # consecutively), so that neighbouring points' rays to it are spread over it
                    # together (see the module docstring); each target uniform, so unbiased.
                    kc = k[ci]
                    rg = pr[ci]                           # each ray's point
                    uv = sequence_offsets(origin[1:], rank_among_equal(slabel[kc], len(sid),
                                                                       group[rg]), esrc[kc])
                    uv += pshift[rg]
                    uv -= np.floor(uv)
                    blocked, valid, wr = self.shadow_rays(x[gc], nrm[gc], esrc[ge[cg]],
                                                          uv[:, 0], uv[:, 1], inward[gc],
                                                          rows=at[gi[ci]])
                    nrays = int(valid.sum())
                    # 1 - weight x blocked: unbiased, and exactly 1 when nothing blocks
                    v[ci] = np.where(valid, 1.0 - np.where(blocked, wr, 0.0), Vbar[k[ci]])
                vs = np.bincount(gi, weights=v, minlength=len(gp))
                pk = prob[ge]
                Ng = draws[gp]                           # the group's point's draws
                cert = Ng * pk >= CERTAIN_DRAWS
                vb = Vbar[ge]
                d = np.where(cert, gf * (vs / ni - vb), gf * (vs - ni * vb) / (Ng * pk))
                for ch in range(3):
                    H[:, ch] += np.bincount(gp, weights=d * Be[ge, ch], minlength=n)
        times["rays"] += time.perf_counter() - t
        # The correction of a rarely drawn link can dip below 0; irradiance cannot.
        np.maximum(H, 0.0, out=H)
        return H, nrays, M, counts, times

    def _source_radiosity(self, src, leaves):
        """Radiosity (M, 3) that sources ``src`` (M,) send to ``leaves`` (M,): the stored
        one, or for a cluster its projected radiosity towards the leaf (:mod:`core.clusters`)."""
        B = self.sol.B[src]
        cm = np.nonzero(self.kind[src] == CLUSTER)[0]
        if len(cm):
            s = src[cm]
            w = cluster_directions(self._box_centre[s], self.h.nodes.centroid[leaves[cm]])
            B[cm] = ProjectedRadiosity(self.h.projection, s, w)(self.sol.B,
                                                                self._radiosity_moments)
        return B

    # ------------------------------------------------------------------ form factors
    def _leaf_nodes(self, ul):
        """The 9 fit nodes (L, 9, 3) of elements ``ul`` and the pseudo-inverse (L, 6, 9) of
        their quadratic design matrix in each element's own frame."""
        nd = self.h.nodes
        V = nd.verts[ul]
        nv = nd.nverts[ul]
        quad = nv == 4
        S = np.where(quad[:, None], _NODES_QUAD[None, :9, 0], _NODES_TRI[None, :9, 0])
        T = np.where(quad[:, None], _NODES_QUAD[None, :9, 1], _NODES_TRI[None, :9, 1])
        P = _polygon_point(np.repeat(V, 9, axis=0), np.repeat(nv, 9), S.ravel(), T.ravel())
        A = _monomials(P, np.repeat(ul, 9), *self.frames).reshape(len(ul), 9, 6)
        return P.reshape(len(ul), 9, 3), _least_squares_operator(A)

    def _fit_entries(self, ul, lo, src):
        """Quadratic fits of FF(x, src) over receiving elements ``ul[lo]`` (entries (E,)).

        FF is evaluated exactly at the element's nodes -- quads: the 9 of a 3 x 3 grid (corners,
        edge midpoints, centre); triangles: 3 corners, 3 edge midpoints and the centroid -- and
        fitted by least squares with ``1, a, b, a^2, ab, b^2`` in the element's own frame; the fit
        is *accepted* only if it matches the exact values at those nodes and at check points
        (quads: the 4 quarter points; triangles: the centroids of the 3 corner sub-triangles)
        within ``INTERP_TOLERANCE`` of the entry's largest node value, or within ``INTERP_ABS``
        of the element's irradiance scale in radiosity terms. Any source kind (surface, cluster,
        lamp, sky cell). Returns coefficients (E, 6), accepted (E,), the frames (as
        :func:`_monomials` takes them) and the node values' maximum (E,)."""
        nd = self.h.nodes
        E = len(lo)
        coef = np.zeros((E, 6)); ok = np.zeros(E, bool); fmx = np.zeros(E)
        quad = nd.nverts[ul] == 4
        for is_quad, nodes, nfit in ((True, _NODES_QUAD, 9), (False, _NODES_TRI10, 7)):
            sel = np.nonzero(quad[lo] == is_quad)[0]
            if not len(sel):
                continue
            lv, lo2 = np.unique(ul[lo[sel]], return_inverse=True)
            c, g, m = self._fit_group(lv, lo2, src[sel], nodes, nfit)
            coef[sel], ok[sel], fmx[sel] = c, g, m
        return coef, ok, self.frames, fmx

    def _fit_group(self, lv, lo, src, nodes, nfit):
        nd = self.h.nodes
        V = nd.verts[lv]
        nv = nd.nverts[lv]
        K = len(nodes)
        P = _polygon_point(np.repeat(V, K, axis=0), np.repeat(nv, K),
                           np.tile(nodes[:, 0], len(lv)), np.tile(nodes[:, 1], len(lv)))
        A = _monomials(P, np.repeat(lv, K), *self.frames).reshape(len(lv), K, 6)
        pinv = _least_squares_operator(A[:, :nfit])            # (L, 6, nfit)
        E = len(lo)
        # the normal at each node: the element's, or the smooth-shading field's
        Nn = self.field_normals(np.repeat(nd.side[lv], K), P)
        nudge = np.repeat(nd.centroid[lv], K, axis=0) - P
        Fn = np.zeros((E, K))
        Nl = Nn.reshape(len(lv), K, 3)
        el = np.nonzero(self.kind[src] == ELEMENT)[0]
        step = max(BLOCK // K, 1)
        for a in range(0, len(el), step):
            b = el[a:a + step]
            Fn[b] = self._element_ff_nodes(P.reshape(len(lv), K, 3), Nl, lo[b], src[b], nudge)
        other = np.nonzero(self.kind[src] != ELEMENT)[0]
        if len(other):
            ix = (lo[other][:, None] * K + np.arange(K)[None]).ravel()
            f, _ = self.point_form_factors(P, Nn, ix, np.repeat(src[other], K), nudge)
            Fn[other] = f.reshape(-1, K)
        coef = np.einsum("ekn,en->ek", pinv[lo], Fn[:, :nfit])
        fit = np.einsum("enk,ek->en", A[lo], coef)
        err = np.abs(fit - Fn).max(axis=1)
        lum = np.maximum(self.lum[src], 1e-300)
        fmx = Fn.max(axis=1)
        tol = np.maximum(INTERP_TOLERANCE * fmx, INTERP_ABS * self.open_scale[lv[lo]] / lum)
        return coef, err <= tol, fmx

    def point_form_factors(self, x, n, pp, src, nudge=None):
        """FF(x[pp], src) (M,) for (point, link source) pairs, by source kind; and the number of
        pairs that took the fast unclipped path. ``nudge`` (N, 3): directions into each point's
        own element (for points on a source's edge)."""
        sol = self.sol
        nd = self.h.nodes
        kind = self.kind[src]
        M = len(src)
        F = np.zeros(M)
        nfast = 0
        m = np.nonzero(kind == ELEMENT)[0]
        xT, nT = np.ascontiguousarray(x.T), np.ascontiguousarray(n.T)
        for s in range(0, len(m), BLOCK):
            b = m[s:s + BLOCK]
            F[b], k = self._element_ff(x, n, pp[b], src[b], nudge, xT, nT)
            nfast += k
        m = kind == CLUSTER
        if m.any():
            s = src[m]
            k = int(m.sum())
            f, _ = ff.cluster_form_factor(x[pp[m]], n[pp[m]], np.zeros(k), np.zeros(k, bool),
                                          nd.centroid[s], nd.normal[s], nd.area[s],
                                          np.ones(k, bool), src_radius=0.5 * self.size[s],
                                          recv_radius=np.zeros(k),
                                          src_moments=self.h.normal_moments(s))
            F[m] = f
        m = kind == LAMP
        if m.any():
            F[m] = lamp_mod.irradiance_factor(sol.scene.lamps, sol.lamp_index[src[m]], x[pp[m]],
                                              n[pp[m]], self.h.size)
        m = kind == SKY
        if m.any():
            F[m] = ff.directions_to_polygon_at_infinity(n[pp[m]],
                                                        sol.sky_corners[sol.sky_index[src[m]]])
        return F, nfast

    def _element_ff_nodes(self, P, Nl, lo, s, nudge):
        """FF (e, K) from the K nodes P[lo[i]] (L, K, 3) of receiving elements (normals Nl (L, K, 3)) to element
        sources s (e,): the fast unclipped formula where it applies, the exact clipped one at
        the other nodes. The source's vertices are gathered once per entry, not per node."""
        nd = self.h.nodes
        L, K, _ = P.shape
        e = len(s)
        Pc = P[lo].transpose(2, 0, 1)                           # (3, e, K)
        Vc = nd.verts[s].transpose(2, 0, 1)                     # (3, e, 4)
        nx = Nl[lo].transpose(2, 0, 1)                          # (3, e, K)
        ns = nd.normal[s].T[:, :, None]
        R = [[Vc[c, :, i, None] - Pc[c] for c in range(3)] for i in range(4)]   # 4 x 3 x (e, K)
        n0, n1, n2 = nx[0], nx[1], nx[2]
        d = [n0 * r[0] + n1 * r[1] + n2 * r[2] for r in R]     # heights above the horizon
        h = -(ns[0] * R[0][0] + ns[1] * R[0][1] + ns[2] * R[0][2])   # x in front of the source
        tol = ON_PLANE_REL * self.size[s][:, None]
        above = (d[0] >= 0) & (d[1] >= 0) & (d[2] >= 0) & (d[3] >= 0)
        fast = above & (h > tol)
        S = _lambert_sum(R, (n0, n1, n2), bool(self._triangle[s].all()))
        out = np.clip(-S / _TWO_PI, 0.0, 1.0)
        some = (d[0] > 0) | (d[1] > 0) | (d[2] > 0) | (d[3] > 0)
        slow = ~fast & (h > -tol) & some
        out[~fast & ~slow] = 0.0
        front = slow & (h > tol)
        if front.any():
            # In front of the source's plane, crossed by the horizon: clipped cheaply.
            ei, ki = np.nonzero(front)
            Rf = np.stack([np.stack([R[i][c][ei, ki] for i in range(4)]) for c in range(3)])
            df = np.stack([d[i][ei, ki] for i in range(4)])
            nf = np.stack([nx[c][ei, ki] for c in range(3)])
            out[ei, ki] = lambert_horizon_clipped(Rf, nf, df)
            slow &= ~front
        if slow.any():
            ei, ki = np.nonzero(slow)
            x = P[lo[ei], ki]
            out[ei, ki] = ff.point_to_polygon(
                x, Nl[lo[ei], ki], nd.verts[s[ei]], nd.nverts[s[ei]],
                poly_normals=nd.normal[s[ei]], nudge=nudge[lo[ei] * K + ki])
        return out

    def _element_ff(self, x, n, p, s, nudge, xT=None, nT=None):
        """FF(x[p], s) (m,) to element sources s, and how many took the unclipped path.
        ``xT``, ``nT``: x.T and n.T, contiguous (the caller's, shared by its blocks)."""
        nd = self.h.nodes
        if xT is None:
            xT, nT = np.ascontiguousarray(x.T), np.ascontiguousarray(n.T)
        vT, nsT = self._verts_cm, self._normal_cm
        R = np.take(vT, s, axis=2)                              # (3, 4, m)
        R -= np.take(xT, p, axis=1)[:, None]                    # relative to the point
        nx = np.take(nT, p, axis=1)                             # (3, m)
        d = nx[0] * R[0] + nx[1] * R[1] + nx[2] * R[2]          # (4, m) heights above x's horizon
        ns = np.take(nsT, s, axis=1)
        h = -(ns[0] * R[0, 0] + ns[1] * R[1, 0] + ns[2] * R[2, 0])  # height of x in front of src
        tol = ON_PLANE_REL * self.size[s]
        fast = (d >= 0).all(axis=0) & (h > tol)
        out = np.zeros(len(s))
        tri = bool(self._triangle[s].all())
        if fast.all():
            return lambert_unclipped(R, nx, tri), len(s)
        if fast.any():
            out[fast] = lambert_unclipped(R[:, :, fast], nx[:, fast], tri)
        some = ~fast & (d > 0).any(axis=0)
        # In front of the source's plane: the horizon crosses it (clipped here, cheaply).
        front = np.nonzero(some & (h > tol))[0]
        if len(front):
            out[front] = lambert_horizon_clipped(R[:, :, front], nx[:, front], d[:, front])
        # On its plane (within round-off): the general routine takes the on-edge limit.
        rest = np.nonzero(some & (np.abs(h) <= tol))[0]
        if len(rest):
            out[rest] = ff.point_to_polygon(
                x[p[rest]], n[p[rest]], nd.verts[s[rest]], nd.nverts[s[rest]],
                poly_normals=nd.normal[s[rest]],
                nudge=None if nudge is None else nudge[p[rest]])
        return out, int(fast.sum())

    # ------------------------------------------------------------------ visibility
    def shadow_rays(self, x, n, src, u1, u2, inward=None, rows=None):
        """Shadow rays from points x (G, 3) (offset along n, and along ``inward`` if given: unit
        tangents into the point's own element) towards sources ``src`` (G,): one ray per sample
        (u1, u2) (M,), ray j from the pair ``rows[j]`` (default: one ray per pair, M = G). The
        pair's part (source clipped to x's horizon, its fan triangles) is worked out once for
        all its rays.

        Returns (blocked (M,), valid (M,), weight (M,)); ``valid`` is False where no part of the
        source lies above x's horizon (no ray is cast; the caller keeps the stored visibility).
        ``weight`` is the ray's share of the source's cosine-weighted solid angle relative to its
        mean (1 for surfaces, lamps and clusters, whose rays count equally as in the paper; for the
        large sky cells the density of the chord-polygon samples varies across the cell): the mean
        of ``weight * unblocked`` is an unbiased estimate of the cell's visibility.
        """
        sol = self.sol
        h = self.h
        nd = h.nodes
        c = self.caster
        eps = c.epsilon
        M = len(u1)
        rows = np.arange(M) if rows is None else np.asarray(rows)
        og = x + n * eps if inward is None else x + (n + inward) * eps          # (G, 3)
        blocked = np.zeros(M, bool)
        valid = np.ones(M, bool)
        weight = np.ones(M)
        kind_g = self.kind[src]
        is_el = kind_g == ELEMENT
        only_elements = bool(is_el.all())            # the common case: no gathers per kind
        kind = None if only_elements else kind_g[rows]
        eg = np.arange(len(src)) if only_elements else np.nonzero(is_el)[0]
        m = np.arange(M) if only_elements else np.nonzero(kind == ELEMENT)[0]
        if len(m):
            s = src[eg]
            ng = n if only_elements else n[eg]
            xg = x if only_elements else x[eg]
            # The element above x's horizon: the element itself (its two fan triangles, areas
            # precomputed) or, where it crosses the horizon, the clipped polygon (<= 5 vertices,
            # fan triangles (0, j+1, j+2), zero-area ones where fewer). Bounding sphere first.
            hc = np.einsum("gi,gi->g", nd.centroid[s] - xg, ng) - 2 * eps
            unc = np.nonzero(hc <= self.size[s])[0]
            okg = self._has_area[s]
            clipped = np.zeros(len(eg), bool)
            Pc = None
            if len(unc):
                Qu = nd.verts[s[unc]]
                d = np.einsum("gki,gi->gk", Qu, ng[unc]) \
                    - (np.einsum("gi,gi->g", xg[unc], ng[unc]) + 2 * eps)[:, None]
                # Clipped only where a vertex lies clearly below x's horizon. An element that
                # merely touches it (a wall's element on the floor it stands on: vertices at
                # d = -2 eps) is sampled whole; the rays towards its band of width 4 eps
                # along the horizon, a share ~eps / size of its area, may graze the floor. On
                # cornell_sphere 90 % of the clipped pairs were such touching ones.
                cl = (d < -2 * eps).any(axis=1)
                unc, d, Qu = unc[cl], d[cl], Qu[cl]
            if len(unc):
                Pc, cc = clip_polygons(Qu, d)                                   # (u, 5, 3)
                area = 0.5 * np.linalg.norm(
                    np.cross(Pc[:, 1:4] - Pc[:, :1], Pc[:, 2:5] - Pc[:, :1]), axis=2)
                okg[unc] = (cc >= 3) & (area.sum(axis=1) > 0)
                clipped[unc] = True
            if only_elements:
                gr = rows
            else:
                at = np.full(len(kind_g), -1, np.int64)
                at[eg] = np.arange(len(eg))
                gr = at[rows[m]]
            rc = clipped[gr]
            # Unclipped (most): the element's own two fan triangles, shares precomputed, on
            # the vertex table lifted by eps along each element's normal (above its surface).
            # Computed for every ray (the few clipped ones are overwritten below): cheaper
            # than gathering the unclipped ones' numbers and scattering their targets.
            tgt = _fan_points(self._verts_lifted_cm, self._fan0, s[gr],
                              u1 if only_elements else u1[m], u2 if only_elements else u2[m],
                              bool(self._triangle[s].all()))
            # Clipped: a fan triangle (0, i+1, i+2) of the clipped polygon by area with u1
            # (rescaled), then uniform inside it; lifted by eps along the element's normal.
            j = np.nonzero(rc)[0]
            if len(j):
                pos = np.full(len(eg), -1, np.int64)
                pos[unc] = np.arange(len(unc))
                g_ = gr[j]
                cl_ = pos[g_]
                cg = np.cumsum(area, axis=1)[cl_]
                xu = u1[m[j]] * cg[:, 2]
                i = np.minimum((cg[:, 0] <= xu).astype(np.int64) + (cg[:, 1] <= xu), 2)
                ri = np.arange(len(j))
                prev = np.where(i > 0, cg[ri, np.maximum(i - 1, 0)], 0.0)
                ai = area[cl_, i]
                w = np.clip(np.where(ai > 0, (xu - prev) / np.where(ai > 0, ai, 1.0), 0.5),
                            0.0, 1.0)
                sq = np.sqrt(w)
                uu = u2[m[j]]
                a0, a1, a2 = (1 - sq), sq * (1 - uu), sq * uu
                P0 = Pc[cl_, 0]
                P1 = Pc[cl_, i + 1]
                P2 = Pc[cl_, i + 2]
                tgt[j] = a0[:, None] * P0 + a1[:, None] * P1 + a2[:, None] * P2 \
                    + eps * self._normal_cm[:, s[g_]].T
            ok = okg[gr]
            pair = rows if only_elements else eg[gr]                 # each ray's (point, source)
            b = np.zeros(len(m), bool)
            if ok.all():
                b = c.segment_blocked(og[pair], tgt)
            elif ok.any():
                b[ok] = c.segment_blocked(og[pair[ok]], tgt[ok])
            blocked[m] = b
            valid[m] = ok
        if only_elements or not (kind != ELEMENT).any():
            return blocked, valid, weight
        # other sources, per ray: gather the pair of each ray (never for the element rays)
        m = np.nonzero(kind == CLUSTER)[0]
        if len(m):
            pm = rows[m]
            s = src[pm]
            # u1 picks one of the cluster's sides by area, and its remainder the point on it.
            cum = self.cum_side_area
            a, b = nd.side_start[s], nd.side_end[s]
            base = np.where(a > 0, cum[np.maximum(a - 1, 0)], 0.0)
            xpos = base + u1[m] * (cum[b - 1] - base)
            pos = np.clip(np.searchsorted(cum, xpos, side="right"), a, b - 1)
            lo_ = np.where(pos > 0, cum[np.maximum(pos - 1, 0)], 0.0)
            wid = cum[pos] - lo_
            uu = np.clip(np.where(wid > 0, (xpos - lo_) / np.where(wid > 0, wid, 1.0), 0.5), 0, 1)
            side = h.side_order[pos]
            tgt = _fan_points(self._side_verts_cm, self._side_fan0, side, uu, u2[m])
            tgt += h.sides.normal[side] * eps
            blocked[m] = c.segment_blocked(og[pm], tgt)
        m = np.nonzero(kind == LAMP)[0]
        if len(m):
            pm = rows[m]
            li = sol.lamp_index[src[pm]]
            om = og[pm]
            _, dd, tfar = lamp_mod.shadow_targets(sol.scene.lamps, li, om, u1[m], u2[m], h.size)
            tfar = np.where(np.isfinite(tfar), tfar - 2 * eps, 8 * h.size)
            blocked[m] = c.ray_blocked(om, dd, tfar)
        m = np.nonzero(kind == SKY)[0]
        if len(m):
            pm = rows[m]
            nm = n[pm]
            cor = sol.sky_corners[sol.sky_index[src[pm]]]           # (k, 4, 3) directions
            d = np.einsum("mi,mki->mk", nm, cor) - 1e-9
            Qc, cc = clip_polygons(cor, d)
            y, area = sample_convex(Qc, u1[m], u2[m])
            ok = (cc >= 3) & (area > 0)
            ly = np.maximum(np.linalg.norm(y, axis=1), 1e-300)
            dirs = y / ly[:, None]
            b = np.zeros(len(m), bool)
            if ok.any():
                b[ok] = c.ray_blocked(og[pm[ok]], dirs[ok], np.full(int(ok.sum()), 8 * h.size))
            blocked[m] = b
            valid[m] = ok
            # A cell is large: the ray's share of the cell's cosine-weighted solid angle,
            # cos_x dOmega/dA over its mean pi FF / A (uniform points on the chord polygon).
            nq = np.cross(Qc[:, 1] - Qc[:, 0], Qc[:, 2] - Qc[:, 0])
            nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-300)
            dom = np.abs(np.einsum("ij,ij->i", nq, dirs)) / (ly * ly)
            cosx = np.maximum(np.einsum("ij,ij->i", nm, dirs), 0.0)
            fcell = ff.directions_to_polygon_at_infinity(nm, cor)
            with np.errstate(divide="ignore", invalid="ignore"):
                wsky = np.where(fcell > 0, cosx * dom * area / (np.pi * fcell), 0.0)
            weight[m] = np.where(ok & np.isfinite(wsky), wsky, 0.0)
        return blocked, valid, weight

    # ------------------------------------------------------------------ method A, smooth
    def _smooth_irradiance(self, x, side, leaf):
        """Method A_SMOOTH: the stored leaf irradiance interpolated between neighbouring leaves.

        Every leaf corner gets the mean of the leaves around it (found by locating 4 points
        around the corner, 1e-6 of the leaf size away, along the side's axes; a leaf covering two
        of the 4 quadrants counts twice); inside a leaf the value is bilinear (quads) or
        barycentric (triangles) in its corners. Continuous across leaves of equal size; where
        sizes change (T-junctions) only nearly so."""
        nd = self.h.nodes
        if getattr(self, "_corner_H", None) is None:
            self._corner_H = self._corner_irradiance()
        cH = self._corner_H
        s, t = inverse_parametric(nd.verts[leaf], nd.nverts[leaf], x)
        tri = nd.nverts[leaf] == 3
        st = s + t
        over = tri & (st > 1)
        s = np.where(over, s / np.where(over, st, 1), s)
        t = np.where(over, t / np.where(over, st, 1), t)
        c = cH[leaf]
        quad = ((1 - s) * (1 - t))[:, None] * c[:, 0] + (s * (1 - t))[:, None] * c[:, 1] \
            + (s * t)[:, None] * c[:, 2] + ((1 - s) * t)[:, None] * c[:, 3]
        bary = (1 - s - t)[:, None] * c[:, 0] + s[:, None] * c[:, 1] + t[:, None] * c[:, 2]
        return np.where(tri[:, None], bary, quad)

    def _corner_irradiance(self):
        """(n_nodes, 4, 3) mean stored irradiance of the leaves around each leaf corner."""
        nd = self.h.nodes
        n = nd.n
        sides = self.h.sides
        leaves = np.nonzero((self.kind == ELEMENT) & (nd.child_start[:n] < 0))[0]
        out = np.zeros((n, 4, 3))
        if not len(leaves):
            return out
        sd = nd.side[leaves]
        v = nd.verts[leaves]                                    # (L, 4, 3)
        sv = sides.verts[sd]
        e1 = sv[:, 1] - sv[:, 0]
        e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
        e2 = np.cross(sides.normal[sd], e1)
        dl = 1e-6 * self.size[leaves]
        acc = np.zeros((len(leaves), 4, 3))
        for a, b in ((-1, -1), (1, -1), (-1, 1), (1, 1)):
            q = v + (dl[:, None] * a)[..., None] * e1[:, None] + (dl[:, None] * b)[..., None] * e2[:, None]
            qq = q.reshape(-1, 3)
            ss = np.repeat(sd, 4)
            ps, pt = inverse_parametric(sides.verts[ss], sides.nverts[ss], qq)
            tri = sides.nverts[ss] == 3
            st = ps + pt
            over = tri & (st > 1)
            ps = np.where(over, ps / np.where(over, st, 1), ps)
            pt = np.where(over, pt / np.where(over, st, 1), pt)
            acc += self.sol.H_down[self.h.locate(ss, ps, pt)].reshape(len(leaves), 4, 3)
        out[leaves] = acc / 4.0
        return out


#: Parametric nodes (9 fit nodes, then 4 check points) of a quad leaf and of a triangle leaf.
_NODES_QUAD = np.array([[0, 0], [.5, 0], [1, 0], [0, .5], [.5, .5], [1, .5], [0, 1], [.5, 1], [1, 1],
                        [.25, .25], [.75, .25], [.25, .75], [.75, .75]], float)
_NODES_TRI = np.array([[0, 0], [1, 0], [0, 1], [.5, 0], [.5, .5], [0, .5], [1 / 3, 1 / 3],
                       [1 / 3, 1 / 3], [1 / 3, 1 / 3],
                       [1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3], [1 / 3, 1 / 3]], float)
#: Triangles without repeats: 7 fit nodes, then the 3 check points.
_NODES_TRI10 = np.array([[0, 0], [1, 0], [0, 1], [.5, 0], [.5, .5], [0, .5], [1 / 3, 1 / 3],
                         [1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]], float)


def _polygon_point(verts, nverts, s, t):
    from .geometry import polygon_point
    return polygon_point(verts, nverts, s, t)


def _monomials(p, leaf_pos, cen, e1, e2, sc):
    """``1, a, b, a^2, ab, b^2`` (N, 6) of points in their leaf's frame (a, b in leaf sizes)."""
    r = p - cen[leaf_pos]
    a = np.einsum("ij,ij->i", r, e1[leaf_pos]) / sc[leaf_pos]
    b = np.einsum("ij,ij->i", r, e2[leaf_pos]) / sc[leaf_pos]
    return np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)


def _merged(old, new, at):
    """Rows of ``old`` and ``new`` interleaved: ``new`` where the bool mask ``at`` is set."""
    out = np.empty((len(at),) + old.shape[1:], old.dtype)
    out[at] = new
    out[~at] = old
    return out


def _least_squares_operator(A):
    """The least-squares operator (L, 6, K) of design matrices A (L, K, 6) of full column rank,
    ``(A^T A)^-1 A^T``: batched normal equations, eliminated in numpy across all L at once.

    The monomials are in each element's own frame and size, so ``A^T A`` is symmetric positive
    definite and well conditioned, and Gauss-Jordan needs no pivoting. numpy's own batched
    solvers call LAPACK once per matrix: ``pinv`` (an SVD each) is several times slower, and
    ``linalg.solve`` serialises across threads (measured: 4x slower on two threads than on
    one). Where a pivot vanishes (a degenerate element) the pseudo-inverse is used instead."""
    # component-major (6, 6, L) and (6, K, L): every step works on contiguous rows
    G = np.einsum("lki,lkj->ijl", A, A)
    X = np.ascontiguousarray(A.transpose(2, 1, 0))
    n = G.shape[0]
    scale = np.maximum(np.einsum("iil->l", G), 1e-300)
    bad = np.zeros(G.shape[2], bool)
    for i in range(n):
        piv = G[i, i].copy()
        bad |= ~(piv > 1e-12 * scale)
        piv[bad] = 1.0
        G[i] /= piv
        X[i] /= piv
        f = G[:, i].copy()
        f[i] = 0.0
        G -= f[:, None] * G[i][None]
        X -= f[:, None] * X[i][None]
    X = X.transpose(2, 0, 1)
    if bad.any():
        X[bad] = np.linalg.pinv(A[bad])
    return X


def _nearest_positive(p, k, lo, hi):
    """For draws that landed on a zero-probability pair, the nearest positive pair of the block."""
    out = k.copy()
    for step in range(1, 256):
        bad = p[out] <= 0
        if not bad.any():
            break
        dn = np.maximum(k - step, lo); up = np.minimum(k + step, hi - 1)
        out = np.where(bad & (p[dn] > 0), dn, np.where(bad & (p[up] > 0), up, out))
    return out


def inverse_parametric(verts, nverts, p, clip=True):
    """Parametric (s, t) of points p (N, 3) on their polygons (N, 4, 3).

    Triangles: barycentric weights of vertices 1 and 2 (least squares in the plane). Quads: the
    inverse of the bilinear map, by Newton's method from the parallelogram guess (at most 4 steps:
    planar convex quads converge to round-off; parallelograms take none). Clipped to [0, 1]
    unless ``clip`` is False.
    """
    v0 = verts[:, 0]
    e1 = verts[:, 1] - v0
    e2 = verts[:, 2] - v0
    e3 = verts[:, 3] - v0
    r = p - v0
    quad = nverts == 4
    b = np.where(quad[:, None], e3, e2)
    a11 = np.einsum("ij,ij->i", e1, e1); a12 = np.einsum("ij,ij->i", e1, b)
    a22 = np.einsum("ij,ij->i", b, b)
    r1 = np.einsum("ij,ij->i", r, e1); r2 = np.einsum("ij,ij->i", r, b)
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) > 0, det, 1e-300)
    s = (a22 * r1 - a12 * r2) / det
    t = (a11 * r2 - a12 * r1) / det
    if quad.any():
        # P(s, t) = v0 + s e1 + t e3 + s t w, w the quad's twist (0 for a parallelogram, where
        # the guess above is already exact: those take no Newton step).
        w = e2 - e1 - e3
        tw = np.einsum("ij,ij->i", w, w)
        q = np.nonzero(quad & (tw > 1e-24 * (a11 + a22)))[0]
        ss, tt = s[q], t[q]
        A, Bq, W, rq = (np.ascontiguousarray(a[q].T) for a in (e1, e3, w, r))   # (3, m)
        for _ in range(4):
            ds = A + tt * W
            dt = Bq + ss * W
            res = rq - ss * A - tt * Bq - (ss * tt) * W
            g11 = (ds * ds).sum(axis=0); g12 = (ds * dt).sum(axis=0)
            g22 = (dt * dt).sum(axis=0)
            h1 = (res * ds).sum(axis=0); h2 = (res * dt).sum(axis=0)
            dd = g11 * g22 - g12 * g12
            dd = np.where(np.abs(dd) > 0, dd, 1e-300)
            step_s = (g22 * h1 - g12 * h2) / dd
            step_t = (g11 * h2 - g12 * h1) / dd
            ss = ss + step_s
            tt = tt + step_t
            # Newton's error after a step is of the order of the step squared: a step below
            # 1e-9 everywhere leaves round-off.
            if np.abs(step_s).max(initial=0.0) + np.abs(step_t).max(initial=0.0) < 1e-9:
                break
        s[q], t[q] = ss, tt
    if not clip:
        return s, t
    return np.clip(s, 0, 1), np.clip(t, 0, 1)


def texture_reflectance(scene, polygons, uv):
    """(rho (N, 3), has_texture (N,)) from material textures at ``uv`` (nearest texel, repeat),
    or None when there is no uv or no texture."""
    if uv is None or not any(t is not None for t in scene.material_texture):
        return None
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    mat = scene.poly_material[polygons]
    out = np.zeros((len(polygons), 3)); has = np.zeros(len(polygons), bool)
    for m, tex in enumerate(scene.material_texture):
        if tex is None:
            continue
        sel = np.nonzero(mat == m)[0]
        if not len(sel):
            continue
        Ht, Wt = tex.shape[:2]
        u = np.mod(uv[sel, 0], 1.0); v = np.mod(uv[sel, 1], 1.0)
        xi = np.clip((u * Wt).astype(np.int64), 0, Wt - 1)
        yi = np.clip(((1 - v) * Ht).astype(np.int64), 0, Ht - 1)
        out[sel] = np.clip(tex[yi, xi, :3], 0, 1)
        has[sel] = True
    return out, has


def _sampling_groups(cost, size):
    """Sampling groups of points in the order of the sampling sequence (see
    :data:`GROUP_PAIRS`): each point's group (n,) (0, 1, ..., non-decreasing), the groups'
    first points (G + 1,) (the last entry n) and their costs (G,). A group starts at the point
    before which the running ``cost`` (n,) crosses a multiple of ``size``, so it holds about
    ``size`` and exceeds it by less than one point's cost; the groups depend on the costs alone."""
    cost = np.asarray(cost, np.int64)
    n = len(cost)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)
    raw = (np.cumsum(cost) - cost) // max(int(size), 1)
    brk = np.ones(n, bool)
    brk[1:] = raw[1:] != raw[:-1]
    group = np.cumsum(brk) - 1
    first = np.flatnonzero(brk)
    return group, np.append(first, n), np.add.reduceat(cost, first)


def _segment_cumsum(values, start, count):
    """Cumulative sums of ``values`` (M,) restarting at each segment ``[start, start + count)``
    (segments cover ``values`` in order): each segment's sums are those of its values alone,
    the same bits wherever it lies and whatever other segments there are (a cumulative sum
    through all of them would carry the rounding of every segment before). Segments are summed
    as rows of 2D blocks, one per power-of-two class of length: at most twice the memory."""
    out = np.zeros(len(values))
    count = np.asarray(count, np.int64)
    live = np.nonzero(count > 0)[0]
    if not len(live):
        return out
    cls = np.ceil(np.log2(count[live])).astype(np.int64)
    for c in np.unique(cls):
        rows = live[cls == c]
        width = int(count[rows].max())
        col = np.arange(width)
        at = start[rows][:, None] + col[None]
        inside = col[None] < count[rows][:, None]
        block = np.where(inside, values[np.where(inside, at, 0)], 0.0)
        np.cumsum(block, axis=1, out=block)
        out[at[inside]] = block[inside]
    return out


def _segment_search(cdf, lo, hi, r):
    """For each query, the first index i in [lo, hi) with ``cdf[i] > r`` (hi if none): the
    ``searchsorted(side='right')`` of each query within its own segment of ``cdf`` (sorted
    within each segment), by bisection over all queries at once."""
    lo = np.array(lo, np.int64)
    hi = np.array(hi, np.int64)
    last = max(len(cdf) - 1, 0)
    while True:
        act = lo < hi
        if not act.any():
            return lo
        mid = (lo + hi) >> 1
        go = act & (cdf[np.minimum(mid, last)] <= r)
        lo = np.where(go, mid + 1, lo)
        hi = np.where(act & ~go, mid, hi)


def shading_normals_key(scene):
    """A digest of the scene's shading normals (``poly_vertex_normals``, or flat)."""
    vn = getattr(scene, "poly_vertex_normals", None)
    if vn is None:
        return "flat"
    return hashlib.blake2b(np.ascontiguousarray(vn, np.float64).tobytes(),
                           digest_size=16).hexdigest()


def _check_weights(weights, n):
    """ValueError unless ``weights`` has n values in [0, 1] (NaN fails)."""
    w = np.asarray(weights, np.float64).reshape(-1)
    if len(w) != n or not np.all((w >= 0) & (w <= 1)):
        raise ValueError(f"weights must be {n} values in [0, 1], one per point (got {len(w)}"
                         + (")" if len(w) != n else ", some outside [0, 1] or NaN)"))
    return w


def shade_points(solution, points, normals, polygons, settings: LocalPassSettings | None = None, *,
                 uv=None, reflectance=None, sequence=None, weights=None, progress=None,
                 cancel=None) -> ShadeResult:
    """Radiosity and irradiance at surface points (see the module docstring).

    points (N, 3) on the surfaces, normals (N, 3) of the side being shaded (the back side of a
    two-sided polygon when it points against the polygon's normal), polygons (N,) index into
    ``solution.scene``, or -1 for a point on no polygon (as in the bake API: a dropped triangle,
    an unmapped corner), which gets zero radiosity and irradiance, like a point on a dropped
    (zero-area) polygon; any other index outside [0, P) raises :class:`SceneError`. uv (N, 2)
    texture coordinates for textured materials, or reflectance (N, 3) to use instead of the
    material's (e.g. a texture averaged over a pixel);
    sequence (N,) int: each point's index in the sampling sequence of :func:`sequence_offsets`
    (default: its index in the arrays). Number points close on the film or in the lightmap
    consecutively (Z order, :func:`core.sampling.z_order_ranks`) and their errors cancel locally.
    weights (N,) in [0, 1]: each point's share of the value it is averaged into (an edge
    pixel's coverage share; default 1): under ``ray_allocation='uncertainty'`` E's and F's budget is
    ``rays`` per unit of weight, shared in proportion to weight x the leaf's spread
    (:meth:`LocalPass.point_draws`); ignored otherwise.

    Returns a :class:`ShadeResult`; ``stats`` holds the method, points, pairs (point, link)
    and how their form factors were found (``pairs_interpolated`` through the fits,
    ``pairs_fast_ff`` / ``pairs_clipped_ff`` exactly), shadow rays, E/F's ``draws`` and
    ``draws_without_ray``, per-point means, the walk's size and fitted share, and seconds per
    phase (``seconds_phases``: locate, prepare_fits, links, form_factors, rays, sum; the last four
    summed over the worker threads). With points on no polygon (-1), the statistics are those
    of the other points, and ``points_without_polygon`` counts them.
    """
    P = solution.scene.n_polygons
    poly = np.asarray(polygons, np.int64).reshape(-1)
    n_points = np.asarray(points).reshape(-1, 3).shape[0]
    if len(poly) != n_points:
        raise SceneError(f"shade_points: {n_points} points but {len(poly)} polygon indices")
    if weights is not None:
        weights = _check_weights(weights, n_points)
    bad = (poly < -1) | (poly >= P)
    if bad.any():
        raise SceneError(f"shade_points: polygon index {int(poly[bad][0])} is out of range: the "
                         f"scene has {P} polygons (indices 0 to {P - 1}; -1 for no polygon)")
    lp = getattr(solution, "_local_pass", None)
    nk = shading_normals_key(solution.scene)
    # A reused solution may take newly gathered shading normals (smooth <-> flat edits): the
    # fits depend on them, so the cached local pass is rebuilt when they changed.
    if lp is None or lp.sol is not solution or getattr(lp, "normals_key", None) != nk:
        lp = LocalPass(solution)
        lp.normals_key = nk
        solution._local_pass = lp
    none = poly < 0
    if not none.any():
        return lp.shade(points, normals, polygons, settings or LocalPassSettings(), uv=uv,
                        reflectance=reflectance, sequence=sequence, weights=weights,
                        progress=progress, cancel=cancel)
    # Points on no polygon: shade the others (each keeping its index in the sampling sequence)
    # and give these zeros.
    on = np.nonzero(~none)[0]

    def rows(a, width):
        return None if a is None else np.asarray(a).reshape(-1, width)[on]

    seq = np.arange(n_points) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
    res = lp.shade(rows(points, 3), rows(normals, 3), poly[on], settings or LocalPassSettings(),
                   uv=rows(uv, 2), reflectance=rows(reflectance, 3), sequence=seq[on],
                   weights=None if weights is None else weights[on],
                   progress=progress, cancel=cancel)
    B = np.zeros((n_points, 3), np.asarray(res.radiosity).dtype)
    H = np.zeros((n_points, 3), np.asarray(res.irradiance).dtype)
    B[on] = res.radiosity
    H[on] = res.irradiance
    stats = dict(res.stats or {})
    stats["points_without_polygon"] = int(none.sum())
    return ShadeResult(radiosity=B, irradiance=H, stats=stats)
