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

C to F also gather, at the point, the light of the pairs that refinement found hidden (all
their rays blocked), which the solution keeps beside its links (:mod:`.hidden`).

The pass is one class, :class:`LocalPass` (per solution, cached on it by :func:`shade_points`),
built from one mixin per concept, each in its own module:

==========================  ========================================================
module                      concept
==========================  ========================================================
:mod:`.links`               virtual links (sources opened for their receiver), the chain
                            of links reaching a leaf, cluster sources' radiosity
:mod:`.point_form_factors`  FF(x, src) by source kind: Lambert's contour formula
                            (unclipped, horizon-clipped, on-plane), clusters, lamps, sky
:mod:`.fits`                quadratic fits of FF per (virtual link, receiving node)
:mod:`.shadows`             shadow rays to the part of a source above x's horizon
:mod:`.allocation`          E's and F's draws per point (Neyman's allocation over points),
                            stratified samples, per-segment CDF sums and searches
:mod:`.estimators`          a chunk's irradiance: the estimators of B to F
:mod:`.hidden`              the light of hidden pairs at points: draws by a CDF per leaf
:mod:`.interpolation`       parametric coordinates, the shading-normal field, A_SMOOTH
:mod:`.shading`             the driver: locate, sampling groups, chunks on threads
==========================  ========================================================

Every random number a point gets depends on the seed, its index in the sampling sequence and
its sampling group only, so an image is the same bits for any ``threads`` and ``chunk_pairs``
(tests/core/test_threads.py). The design and its measurements are in ``docs/design.md``
(Local pass).
"""
from .interpolation import inverse_parametric
from .shading import LocalPass, ShadeResult, shade_points, shading_normals_key, \
    texture_reflectance

__all__ = ["LocalPass", "ShadeResult", "inverse_parametric", "shade_points",
           "shading_normals_key", "texture_reflectance"]
