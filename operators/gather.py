"""Gather what Blender would render into a :class:`core.scene.Scene`, in Cycles' light units.

Public functions:

* :func:`gather_scene` ``(context_or_depsgraph, scene=None, *, report=None, world_resolution=64)
  -> (Scene, warnings)``
* :func:`gather_camera` ``(scene_or_depsgraph, camera=None) -> Camera``

Nothing here modifies the user's data: geometry is read from the evaluated depsgraph through
``to_mesh()`` / ``to_mesh_clear()`` and ``foreach_get``; a world that needs evaluating is rendered
from a *copy* in a temporary scene that is deleted afterwards (``gather_world``).

Light units (each measured against Cycles with the bpy module -- bpy 4.5.15 and 5.3.0, CPU, a
0.8-albedo diffuse plane lit by one source, 32x32 px, box filter 1 px, Standard view; the mean
Cycles pixel is compared with ``rho * E / pi`` averaged over the same pixels; see
``tests/blender/test_gather_units.py``, which repeats every measurement):

* Point light, power P: radiant intensity ``I = P / (4 pi)`` W/sr, ``E = I cos / d^2``.
  Measured: 100 W at 2 m, Cycles/predicted = 0.99999. With radius r and *Soft Falloff* on (the
  default), Cycles gives ``E = I cos / (d^2 + r^2)`` (measured ratios 1.0000 at d/r = 10, 3, 1.25;
  the plain ``I cos / d^2`` is off by 0.9913, 0.9414, 0.7585 there); with Soft Falloff off the
  sphere light equals the point formula (1.0000). See "core requests" in the report.
* Spot light: the same ``I = P / (4 pi)`` (the cone masks, it does not concentrate power) times
  ``smoothstep((cos a - cos(size/2)) / ((1 - cos(size/2)) * blend))`` with ``a`` the angle to the
  axis and smoothstep the clamped cubic ``t^2 (3 - 2t)``; blend 0 = a hard cone. Measured
  ratios: 60 deg/blend 0 0.9996 (the hard edge cuts pixels), 60/0.5 1.0000, 90/1.0 1.0000.
* Sun, strength S: irradiance ``E = S`` W/m^2 on a surface facing it; the angle does not change
  the mean (measured 1.0000 at 0 and 10 deg, tilted 30 deg).
* Area light (square, rectangle, disk, ellipse), power P, area A (object scale included): one-sided
  radiance ``L = P / (pi A)`` (Normalize on, the default) or ``L = P / pi`` (Normalize off:
  measured 0.2500 x the normalized value for A = 0.25), emitted along the lamp's -Z. Measured
  ratios against numerical integration: 1.0000, 1.0000, 1.0000, 0.9999. Exitance
  ``pi L = P / A``. Spread below 180 deg concentrates the light (60 deg: 1.83x on the axis) and is
  not modelled (a warning).
* Light colour multiplies all of these, ``2 ** exposure`` too (measured 1.0000 at exposure 1.5),
  and with *Use Temperature* the ``temperature_color`` as well (measured 1.0000 per channel).
* Area lights are invisible to camera rays by default (``visible_camera`` is False on a new light
  object; when it is True Cycles *adds* the light's radiance over what is behind it) and never cast
  shadows (measured: a sun's shadow of an area light is absent, 0.6928 = unshadowed). So area
  lamp polygons get ``poly_camera_visible = visible_camera`` and ``poly_casts_shadow = False``.
* Emission shader and Principled emission: radiance ``Color * Strength`` on both faces; the
  ``strength * (1 - Backfacing)`` setup emits from the front only (see ``gather_materials``).
* World: a constant Background gives radiance ``Color * Strength`` exactly (measured ratio
  1.0000); anything else is rendered into an equirectangular map (``gather_world``): a smooth
  sky/ground gradient predicted from the map agrees with Cycles to 7e-4.
* Visibility: an object hidden from rendering renders in none of its vertex, particle or
  collection instances, but geometry-node instances of it do render (measured coverage equal to
  the gathered one); ``visible_camera`` and ``visible_shadow`` map to ``poly_camera_visible``
  and ``poly_casts_shadow``.

Geometry rules: triangles and planar (``PLANAR_TOL``) strictly convex quads are kept, everything
else is split along Blender's own loop triangles; zero-area faces are dropped and counted; a
mirroring transform reverses the winding so the front stays where Blender's normal points. A mesh
is *closed* when every edge is shared by exactly two faces traversed in opposite directions;
closed meshes are one-sided unless the camera, a lamp or an emitter of another object lies on
their back side (a room modelled as a cube seen from inside), open ones are two-sided.

Smooth shading: a mesh with smooth faces gives Blender's corner normals (``Mesh.corner_normals``:
smooth/flat faces, sharp edges, Smooth by Angle, custom normals) to
``Scene.poly_vertex_normals``, in world space (inverse transpose), permuted with the vertices of
mirrored objects, and never behind their polygon (such a corner gets the polygon's normal).
Flat meshes give none; when no mesh is smooth the scene has None (flat shading).

A viewport depsgraph (``context.evaluated_depsgraph_get()``) evaluates viewport settings: objects
hidden in the viewport are missing and modifiers use their viewport levels; both are reported. A
render depsgraph (a RenderEngine's) has neither problem.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

import bpy

from ..core.scene import Camera, LAMP_POINT, LAMP_SPOT, LAMP_SUN, Lamps, Scene, SceneError
from ..core.geometry import (flat_corner_normals, polygon_centroids, polygon_normals_areas,
                             triangulate)
from .gather_materials import MaterialProps, default_material, read_material
from .gather_world import gather_world

#: Object types whose evaluated geometry is a mesh.
MESH_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}
#: Object types that render in Cycles but that the radiosity solver cannot use.
UNSUPPORTED_TYPES = {"VOLUME": "volume", "POINTCLOUD": "point cloud", "CURVES": "hair curves",
                     "GPENCIL": "grease pencil", "GREASEPENCIL": "grease pencil"}
#: A quad is kept when its vertices lie within this fraction of its longer diagonal of its plane
#: (the Cornell data's red wall is off by 1.02e-3; the resulting normal error is ~1e-3 rad).
PLANAR_TOL = 2e-3
#: A polygon whose area is below this times its longest edge squared has zero area.
DEGENERATE_REL = 1e-7
#: Disk and ellipse area lamps become a regular polygon with this many sides (as quads).
DISK_SIDES = 16
#: At most this many emitter sample points decide whether closed meshes must be two-sided.
MAX_EMITTER_PROBES = 64
#: A mesh is smooth-shaded when some corner normal differs from its face normal by more than
#: this (unit vectors, float32 in Blender): below it the mesh is flat and gathers no normals.
SMOOTH_TOL = 1e-4

_F32_EPS = float(np.finfo(np.float32).eps)
#: Coordinates beyond this are treated as infinite: their squares overflow float32 (Embree).
#: (Blender clamps an infinite scale to FLT_MAX, so "inf" arrives as 3.4e38.)
MAX_COORDINATE = math.sqrt(float(np.finfo(np.float32).max))


# ------------------------------------------------------------------------------------- messages
class _Log:
    """Warnings for the user: each goes to the console and to ``report`` once."""

    def __init__(self, report):
        self.report = report
        self.warnings: list[str] = []

    def warn(self, msg: str) -> None:
        if msg in self.warnings:
            return
        self.warnings.append(msg)
        print(f"Radiosity: warning: {msg}")
        if self.report is not None:
            try:
                self.report({"WARNING"}, msg)
            except Exception as e:     # a dead operator must not break gathering
                print(f"Radiosity: could not report ({e})")

    def info(self, msg: str) -> None:
        print(f"Radiosity: {msg}")


# ------------------------------------------------------------------------------------- inputs
def _resolve(context_or_depsgraph, scene=None):
    """(evaluated depsgraph, original scene) for a Context, Depsgraph or Scene."""
    x = context_or_depsgraph
    if isinstance(x, bpy.types.Depsgraph):
        return x, (scene if scene is not None else x.scene)
    if isinstance(x, bpy.types.Scene):
        scene, x = x, bpy.context
    ctx = x
    if scene is None or scene == ctx.scene:
        return ctx.evaluated_depsgraph_get(), ctx.scene
    vl = next((v for v in scene.view_layers if v.use), scene.view_layers[0])
    with ctx.temp_override(scene=scene, view_layer=vl):
        dg = bpy.context.evaluated_depsgraph_get()
    return dg, scene


def render_visible_collections(view_layer) -> set:
    """Pointers of the collections whose objects render (not excluded, not hidden in renders)."""
    out = set()

    def walk(lc):
        if lc.exclude or lc.collection.hide_render:
            return
        out.add(lc.collection.as_pointer())
        for ch in lc.children:
            walk(ch)

    walk(view_layer.layer_collection)
    return out


def renders_in_cycles(inst, visible_cols) -> bool:
    """Whether Cycles renders this depsgraph instance (a viewport depsgraph also lists objects
    that are disabled for rendering).

    Measured with Cycles (bpy 4.5 and 5.3, ``test_gather_units.py``): an object hidden from
    rendering renders in none of its vertex, particle or collection instances, while geometry
    that a geometry-nodes modifier instances from it does render (those instances belong to the
    modifier's object). An instancer hidden from rendering hides its instances.
    """
    ob = inst.object
    orig = ob.original if ob.original is not None else ob
    if orig.hide_render:
        return False
    if inst.is_instance:
        par = inst.parent
        return par is None or not (par.original or par).hide_render
    return any(c.as_pointer() in visible_cols for c in orig.users_collection)


def _viewport_differs(ob) -> bool:
    """Whether a viewport depsgraph evaluates ``ob`` differently from a final render."""
    if ob.hide_render:
        return False
    for m in getattr(ob, "modifiers", ()):
        if m.show_viewport != m.show_render:
            return True
        if m.show_render and m.type in ("SUBSURF", "MULTIRES") and \
                getattr(m, "levels", 0) != getattr(m, "render_levels", 0):
            return True
    return False


# ------------------------------------------------------------------------------------- meshes
@dataclass
class _LocalMesh:
    """One evaluated mesh in its object space, polygons padded to 4 vertices."""

    verts: np.ndarray              # (P, 4, 3) float64
    nverts: np.ndarray             # (P,) int8
    slot: np.ndarray               # (P,) int32 material slot
    face: np.ndarray               # (P,) int32 Blender polygon index
    loops: np.ndarray              # (P, 4) int64 Blender loop (corner) indices
    uv: dict                       # uv layer name (None = active render map) -> (L, 2) float64
    closed: bool                   # every edge is shared by exactly two consistently wound faces
    n_faces: int
    n_triangulated: int            # source faces split into triangles
    normals: Optional[np.ndarray] = None   # (L, 3) float64 corner normals (index with ``loops``),
    #                                        None when every face is flat
    _winding_cache: Optional[tuple] = None

    def winding_data(self):
        """(triangles (T, 3, 3), sign of the signed volume) for inside tests, cached."""
        if self._winding_cache is None:
            tris, _ = triangulate(self.verts, self.nverts)
            vol = float(np.einsum("ij,ij->", tris[:, 0], np.cross(tris[:, 1], tris[:, 2]))) / 6.0
            self._winding_cache = (tris, 1.0 if vol >= 0 else -1.0)
        return self._winding_cache


def _get(coll, attr, n, dtype, width=1):
    a = np.empty(n * width, dtype)
    if n:
        coll.foreach_get(attr, a)
    return a.reshape(n, width) if width > 1 else a


def _cross(a, b):
    """Row-wise cross product of (N, 3) arrays (faster than np.cross for long arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _dot(a, b):
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _quad_ok(q: np.ndarray) -> np.ndarray:
    """(Q,) bool: quads (Q, 4, 3) that are planar (within PLANAR_TOL) and strictly convex.
    A quad with a non-finite coordinate is not (quietly: the gather names its object later)."""
    if len(q) == 0:
        return np.zeros(0, bool)
    with np.errstate(invalid="ignore", over="ignore"):
        return _quad_ok_finite(q) & np.isfinite(q).reshape(len(q), -1).all(axis=1)


def _quad_ok_finite(q):
    v = [q[:, i] for i in range(4)]
    d1 = v[2] - v[0]
    d2 = v[3] - v[1]
    n = _cross(d1, d2)                        # Newell normal of a quad (twice its vector area)
    nn = np.sqrt(_dot(n, n))
    size = np.sqrt(np.maximum(_dot(d1, d1), _dot(d2, d2)))
    inv = 1.0 / np.where(nn > 0, nn, 1.0)
    c = 0.25 * (v[0] + v[1] + v[2] + v[3])
    dist = np.zeros(len(q))
    for i in range(4):
        np.maximum(dist, np.abs(_dot(v[i] - c, n)) * inv, out=dist)
    mag = np.abs(q).reshape(len(q), -1).max(axis=1)
    ok = (nn > 0) & (dist <= PLANAR_TOL * size + 8 * _F32_EPS * mag)
    e = [v[(i + 1) % 4] - v[i] for i in range(4)]          # edges i -> i+1
    lim = 1e-9 * size * size
    for i in range(4):                                      # strictly convex: every turn is left
        ok &= _dot(_cross(e[i], e[(i + 1) % 4]), n) * inv > lim
    return ok


def _read_mesh(me, uv_names) -> Optional[_LocalMesh]:
    """Polygons of an evaluated mesh: triangles and planar convex quads kept, the rest split."""
    nv, npoly, nl = len(me.vertices), len(me.polygons), len(me.loops)
    if npoly == 0 or nv == 0:
        return None
    co = _get(me.vertices, "co", nv, np.float32, 3).astype(np.float64)
    ls = _get(me.polygons, "loop_start", npoly, np.int64)
    lt = _get(me.polygons, "loop_total", npoly, np.int64)
    mi = _get(me.polygons, "material_index", npoly, np.int32)
    cv = _get(me.loops, "vertex_index", nl, np.int64)

    tri = np.nonzero(lt == 3)[0]
    quad = np.nonzero(lt == 4)[0]
    qloops = ls[quad, None] + np.arange(4)
    qok = _quad_ok(co[cv[qloops]])
    split = np.ones(npoly, bool)
    split[tri] = False
    split[quad[qok]] = False

    tloops = ls[tri, None] + np.array([0, 1, 2, 2])
    parts_loops = [tloops, qloops[qok]]
    parts_face = [tri, quad[qok]]
    parts_nv = [np.full(len(tri), 3, np.int8), np.full(int(qok.sum()), 4, np.int8)]
    n_split = int(split.sum())
    if n_split:
        me.calc_loop_triangles()
        nt = len(me.loop_triangles)
        lpoly = _get(me.loop_triangles, "polygon_index", nt, np.int64)
        lloops = _get(me.loop_triangles, "loops", nt, np.int64, 3)
        sel = split[lpoly]
        parts_loops.append(lloops[sel][:, [0, 1, 2, 2]])
        parts_face.append(lpoly[sel])
        parts_nv.append(np.full(int(sel.sum()), 3, np.int8))
    loops = np.concatenate(parts_loops)
    face = np.concatenate(parts_face).astype(np.int32)
    verts = co[cv[loops]]

    # Closed: every edge used by exactly two faces, traversed in opposite directions.
    ne = len(me.edges)
    ce = _get(me.loops, "edge_index", nl, np.int64)
    nxt = np.arange(nl) + 1
    ends = ls + lt - 1
    nxt[ends] = ls
    sign = np.where(cv < cv[nxt], 1.0, -1.0)
    uses = np.bincount(ce, minlength=ne)
    dirsum = np.bincount(ce, weights=sign, minlength=ne)
    used = uses > 0
    closed = bool(np.all(uses[used] == 2) and np.all(np.abs(dirsum[used]) < 0.5))

    uv = {}
    layers = me.uv_layers
    for name in uv_names:
        layer = None
        if name is not None:
            layer = layers.get(name)
        if layer is None:
            layer = next((l for l in layers if l.active_render), None) or layers.active
        if layer is None:
            uv[name] = None
            continue
        buf = np.empty(nl * 2, np.float32)
        try:
            layer.uv.foreach_get("vector", buf)
        except AttributeError:
            layer.data.foreach_get("uv", buf)
        uv[name] = buf.reshape(nl, 2).astype(np.float64)
    return _LocalMesh(verts, np.concatenate(parts_nv), mi[face], face, loops, uv, closed,
                      npoly, n_split, _corner_normals(me, ls, lt, nl))


def _corner_normals(me, ls, lt, nl) -> Optional[np.ndarray]:
    """(L, 3) float64 corner (loop) normals of a mesh with smooth faces, else None.

    Blender's corner normals already account for smooth/flat faces, sharp edges, "Smooth by
    Angle" and custom normals. A mesh whose corner normals all equal their face's normal
    (within :data:`SMOOTH_TOL`) is flat: None, so flat meshes shade and cost as before.
    """
    if getattr(me, "normals_domain", "CORNER") == "FACE" or nl == 0:
        return None                 # every face flat, no custom normals: nothing to read
    coll = getattr(me, "corner_normals", None)
    if coll is None:                # Blender < 4.1 (not supported): flat shading
        return None
    cn = _get(coll, "vector", nl, np.float32, 3)
    fn = _get(me.polygons, "normal", len(ls), np.float32, 3)
    d = cn - np.repeat(fn, lt, axis=0)
    if not np.any(np.abs(d) > SMOOTH_TOL):
        return None
    return cn.astype(np.float64)


# ------------------------------------------------------------------------------------- parts
@dataclass
class _Part:
    """Polygons of one object instance in world space."""

    verts: np.ndarray
    nverts: np.ndarray
    material: np.ndarray           # (P,) global material index
    face: np.ndarray               # (P,) source polygon index (-1 for lamps)
    uv: Optional[np.ndarray]       # (P, 4, 2) or None
    obj: int
    camera_visible: bool
    casts_shadow: bool
    two_sided: bool
    mesh: Optional[_LocalMesh] = None
    matrix: Optional[np.ndarray] = None
    is_lamp: bool = False
    normals: Optional[np.ndarray] = None   # (P, 4, 3) world corner normals, None = flat


_FLIP = {3: np.array([0, 2, 1, 1]), 4: np.array([0, 3, 2, 1])}


def _transform_part(local: _LocalMesh, M: np.ndarray, mat_map: np.ndarray, textured: np.ndarray,
                    uv_of_mat: list, obj_index: int, obj_name: str, flags, stats) -> _Part:
    v = local.verts @ M[:3, :3].T + M[:3, 3]
    if not np.all(np.isfinite(v)) or np.abs(v).max() > MAX_COORDINATE:
        raise SceneError(f"object '{obj_name}' has NaN or infinite coordinates; fix its "
                         "vertices or transform")
    nverts = local.nverts
    loops = local.loops
    det = np.linalg.det(M[:3, :3])
    if det < 0:                            # mirrored: keep the front where Blender's normal is
        perm = np.where((nverts == 4)[:, None], _FLIP[4], _FLIP[3])
        v = np.take_along_axis(v, perm[:, :, None], axis=1)
        loops = np.take_along_axis(loops, perm, axis=1)
    # Vector area of a planar quad = (v2 - v0) x (v3 - v1) / 2; with slot 3 = slot 2 this is
    # the triangle's too.
    c = _cross(v[:, 2] - v[:, 0], v[:, 3] - v[:, 1])
    area2 = _dot(c, c)                                     # (2 area)^2
    e2 = np.zeros(len(v))
    for i in range(4):
        e = v[:, (i + 1) % 4] - v[:, i]
        np.maximum(e2, _dot(e, e), out=e2)
    keep = area2 > (2 * DEGENERATE_REL) ** 2 * e2 * e2
    stats["degenerate"] += int((~keep).sum())
    normals = None
    if local.normals is not None:
        normals = _world_normals(local.normals[loops[keep]], M[:3, :3], det, c[keep])
    slots = np.clip(local.slot, 0, len(mat_map) - 1)
    mats = mat_map[slots]
    uv = None
    if textured[mats].any():
        uv = np.zeros(v.shape[:2] + (2,))
        for m in np.unique(mats[textured[mats]]):
            table = local.uv.get(uv_of_mat[m])
            sel = mats == m
            if table is not None:
                uv[sel] = table[loops[sel]]
    cam_vis, shadow = flags
    return _Part(v[keep], nverts[keep], mats[keep], local.face[keep],
                 None if uv is None else uv[keep], obj_index, cam_vis, shadow,
                 not local.closed, local, M, normals=normals)


def _world_normals(n_local: np.ndarray, A: np.ndarray, det: float,
                   face_vec: np.ndarray) -> np.ndarray:
    """Corner normals (P, 4, 3) in object space to world space, unit and on the front side.

    Normals transform with the inverse transpose of ``A`` (the matrix's 3x3 part); the
    cofactor matrix ``det(A) A^-T`` (columns ``a1 x a2, a2 x a0, a0 x a1``) gives it without an
    inverse, so a flattened object (det 0) still works. ``face_vec`` (P, 3) is each polygon's
    geometric normal (any length, winding already corrected for mirroring): a corner normal that
    is not on its front side (more than 90 degrees away, e.g. a bad custom normal), or has no
    direction, is replaced by the polygon's own normal.
    """
    a0, a1, a2 = A[:, 0], A[:, 1], A[:, 2]
    cof = np.stack([np.cross(a1, a2), np.cross(a2, a0), np.cross(a0, a1)], axis=1)
    if det < 0:
        cof = -cof                                  # = |det| A^-T: keeps the normals' side
    w = n_local @ cof.T
    ln = np.linalg.norm(w, axis=2, keepdims=True)
    w = w / np.where(ln > 0, ln, 1.0)
    fl = np.linalg.norm(face_vec, axis=1, keepdims=True)
    f = face_vec / np.where(fl > 0, fl, 1.0)
    ok = (np.einsum("pkj,pj->pk", w, f) > 0) & (ln[..., 0] > 0) & np.isfinite(w).all(axis=2)
    return np.where(ok[..., None], w, f[:, None, :])


def _winding_numbers(tris: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Generalised winding number of each point (N, 3) w.r.t. triangles (T, 3, 3)."""
    out = np.zeros(len(pts))
    for i, p in enumerate(pts):
        a, b, c = tris[:, 0] - p, tris[:, 1] - p, tris[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb)
        out[i] = 2.0 * np.arctan2(num, den).sum() / (4 * np.pi)
    return out


def _sidedness(parts: list, probes: np.ndarray, probe_owner: np.ndarray, names, log) -> None:
    """Make a closed mesh two-sided when a camera, lamp or emitter sees its back side."""
    for k, p in enumerate(parts):
        if p.two_sided or p.is_lamp or p.mesh is None or len(probes) == 0:
            continue
        pts = probes[probe_owner != k]
        if len(pts) == 0:
            continue
        M = p.matrix
        try:
            Minv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            continue
        local = pts @ Minv[:3, :3].T + Minv[:3, 3]
        lo = p.mesh.verts.reshape(-1, 3).min(axis=0)
        hi = p.mesh.verts.reshape(-1, 3).max(axis=0)
        pad = 1e-9 * float(np.linalg.norm(hi - lo))
        inb = np.all((local >= lo - pad) & (local <= hi + pad), axis=1)
        tris, vol_sign = p.mesh.winding_data()
        inside = np.zeros(len(local), bool)
        if inb.any():
            inside[inb] = np.abs(_winding_numbers(tris, local[inb])) > 0.5
        # Outward normals (vol_sign > 0): the front region is outside; inward: inside.
        back = inside if vol_sign > 0 else ~inside
        if back.any():
            p.two_sided = True
            log.info(f"closed mesh '{names[p.obj]}' is seen from its back side (camera, lamp or "
                     "emitter there): treated as two-sided")


# ------------------------------------------------------------------------------------- lamps
def _light_factor(light, log) -> np.ndarray:
    """colour x 2^exposure x temperature colour x the light's own node tree (constant)."""
    col = np.array(light.color[:3], np.float64) * 2.0 ** float(getattr(light, "exposure", 0.0))
    if getattr(light, "use_temperature", False):
        col = col * np.array(light.temperature_color[:3], np.float64)
    tree = getattr(light, "node_tree", None)
    if tree is not None and (bpy.app.version >= (5, 0, 0) or getattr(light, "use_nodes", False)):
        from .gather_materials import Unsupported, ShaderReader
        out = tree.get_output_node("CYCLES")
        if out is not None:
            try:
                shade = ShaderReader([]).shader(out.inputs["Surface"])
                col = col * shade.emit_front
            except Unsupported as e:
                log.warn(f"light '{light.name}': its node tree ({e}) is ignored")
    return col


def _area_polygons(ob, M: np.ndarray, light):
    """(polygons (n, 4, 3), nverts, world area) of an area lamp, normal along the lamp's -Z."""
    ax, ay, az = M[:3, 0], M[:3, 1], M[:3, 2]
    sx_s, sy_s = np.linalg.norm(ax), np.linalg.norm(ay)
    if sx_s == 0 or sy_s == 0 or np.linalg.norm(az) == 0:
        return None
    ux, uy = ax / sx_s, ay / sy_s
    shape = light.shape
    size_x = float(light.size)
    size_y = float(light.size_y) if shape in ("RECTANGLE", "ELLIPSE") else size_x
    wx, wy = size_x * sx_s, size_y * sy_s
    c = M[:3, 3]
    direction = -az / np.linalg.norm(az)
    if shape in ("SQUARE", "RECTANGLE"):
        area = wx * wy
        s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * 0.5
        poly = c + s[:, :1] * wx * ux + s[:, 1:] * wy * uy
        polys = poly[None]
    else:
        area = math.pi * wx * wy / 4.0
        n = DISK_SIDES
        # A regular n-gon of the ellipse's area: radius factor sqrt(pi / (n/2 sin(2 pi/n))).
        k = math.sqrt(math.pi / (0.5 * n * math.sin(2 * math.pi / n)))
        t = 2 * np.pi * np.arange(n + 1) / n
        ring = c + (0.5 * k * wx * np.cos(t))[:, None] * ux + (0.5 * k * wy * np.sin(t))[:, None] * uy
        j = np.arange(0, n, 2)
        polys = np.stack([np.broadcast_to(c, (len(j), 3)), ring[j], ring[j + 1], ring[j + 2]], 1)
    nverts = np.full(len(polys), 4, np.int8)
    nrm, _ = polygon_normals_areas(polys, nverts)
    if float(nrm[0] @ direction) < 0:
        polys = polys[:, ::-1].copy()
    if not area > 0:            # Size 0 (Blender allows it): no surface to emit from
        return None
    return polys, nverts, area


# ------------------------------------------------------------------------------------- camera
def gather_camera(scene_or_depsgraph, camera=None) -> Camera:
    """The scene's camera (or ``camera``) as a :class:`core.scene.Camera`.

    Follows Blender's ``BKE_camera_params_compute_viewplane``: the sensor fit picks the sensor
    size and the dimension it spans (AUTO: the sensor width along the longer side of the image,
    pixel aspect included); shift is in units of that fitted dimension; the pixel aspect ratio
    stretches the vertical extent by ``pixel_aspect_y / pixel_aspect_x``.
    """
    x = scene_or_depsgraph
    dg = None
    if isinstance(x, bpy.types.Depsgraph):
        dg, scene = x, x.scene
    elif isinstance(x, bpy.types.Scene):
        scene = x
    else:                                   # a Context
        scene = x.scene
        dg = x.evaluated_depsgraph_get()
    cam_ob = camera if camera is not None else scene.camera
    if cam_ob is None:
        raise SceneError("the scene has no active camera: add one or set Scene > Camera")
    if cam_ob.type != "CAMERA":
        raise SceneError(f"'{cam_ob.name}' is not a camera")
    ev = cam_ob.evaluated_get(dg) if dg is not None else cam_ob
    cd = ev.data
    if cd.type not in ("PERSP", "ORTHO"):
        raise SceneError(f"camera '{cam_ob.name}' is {cd.type.lower()}: only perspective and "
                         "orthographic cameras are supported")
    r = scene.render
    W = max(1, int(r.resolution_x * r.resolution_percentage // 100))
    H = max(1, int(r.resolution_y * r.resolution_percentage // 100))
    aspx, aspy = float(r.pixel_aspect_x), float(r.pixel_aspect_y)
    ycor = aspy / aspx
    fit = cd.sensor_fit
    if fit == "AUTO":
        sensor = cd.sensor_width
        fit = "HORIZONTAL" if aspx * W >= aspy * H else "VERTICAL"
    elif fit == "HORIZONTAL":
        sensor = cd.sensor_width
    else:
        sensor = cd.sensor_height
    viewfac = W if fit == "HORIZONTAL" else ycor * H
    unit = (sensor / cd.lens if cd.type == "PERSP" else cd.ortho_scale) / viewfac
    M = np.array(ev.matrix_world, np.float64)
    R = M[:3, :3]
    U, _, Vt = np.linalg.svd(R)              # nearest rotation: drops scale (and shear)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    Mw = np.eye(4)
    Mw[:3, :3] = Rn
    Mw[:3, 3] = M[:3, 3]
    return Camera(kind=cd.type, matrix_world=Mw, width=W, height=H,
                  half_width=0.5 * W * unit, half_height=0.5 * ycor * H * unit,
                  shift_x=float(cd.shift_x) * viewfac * unit,
                  shift_y=float(cd.shift_y) * viewfac * unit,
                  clip_start=float(cd.clip_start), clip_end=float(cd.clip_end))


# ------------------------------------------------------------------------------------- scene
@dataclass
class GatherSource:
    """Where each gathered polygon came from (for writing results back to Blender).

    ``poly_face`` is the Blender polygon index in the *evaluated* mesh (modifiers applied) of
    the object ``Scene.object_names[poly_object]`` (-1 for area lamps); ``object_original`` the
    original object's name and ``object_is_instance`` whether it is an instance.
    """

    poly_face: np.ndarray
    object_original: list = field(default_factory=list)
    object_is_instance: list = field(default_factory=list)
    object_matrix: list = field(default_factory=list)
    #: Why the scene's camera was not gathered (an unsupported kind...), or None.
    camera_problem: Optional[str] = None


def gather_scene(context_or_depsgraph, scene=None, *, report=None, world_resolution=64):
    """Gather what Cycles would render into a core :class:`Scene`.

    Parameters
    ----------
    context_or_depsgraph : bpy.types.Context, Depsgraph or Scene
    scene : the bpy Scene to gather (default: the context's / depsgraph's)
    report : optional ``report(levels: set, message: str)`` (an Operator's ``report``); every
        warning also goes to the console
    world_resolution : width of the equirectangular world map when the world needs rendering

    Returns
    -------
    (Scene, warnings) -- ``Scene.warnings`` holds the same list. The scene also carries a
    ``gather_source`` attribute (:class:`GatherSource`, not saved with the scene).

    Raises
    ------
    SceneError with a user-facing message: nothing to light, no light at all, NaN/Inf
    coordinates (naming the object).
    """
    log = _Log(report)
    dg, sc = _resolve(context_or_depsgraph, scene)
    vis_cols = render_visible_collections(dg.view_layer)

    # ---- pass 1: cheap inventory (types, visibility, materials, lamps) before any heavy work
    unsupported = defaultdict(int)
    hidden = 0
    n_mesh_like = 0
    materials: list[MaterialProps] = []
    mat_index: dict = {}
    lamp_seen = 0

    def mat_of(m):
        key = None if m is None else (m.original or m).as_pointer()
        if key not in mat_index:
            props = default_material() if m is None else read_material(m.original or m)
            mat_index[key] = len(materials)
            materials.append(props)
            for w in props.warnings:
                log.warn(w)
        return mat_index[key]

    emissive_used = False
    for inst in dg.object_instances:
        ob = inst.object
        t = ob.type
        if t not in MESH_TYPES and t != "LIGHT":
            if t in UNSUPPORTED_TYPES and renders_in_cycles(inst, vis_cols):
                unsupported[UNSUPPORTED_TYPES[t]] += 1
            continue
        if t != "LIGHT" and not isinstance(ob.data, bpy.types.Mesh):
            continue        # a curve, text, surface or metaball: its mesh comes as an instance
        if not renders_in_cycles(inst, vis_cols):
            hidden += 1
            continue
        if t == "LIGHT":
            ld = ob.data
            # a lamp of zero power or a black colour lights nothing
            if float(getattr(ld, "energy", 1.0)) * max(getattr(ld, "color", (1.0,))) > 0:
                lamp_seen += 1
            continue
        n_mesh_like += 1
        slots = [s.material for s in ob.material_slots] or [None]
        for m in slots:
            emissive_used |= materials[mat_of(m)].is_emissive

    if dg.mode == "VIEWPORT":
        differ = sorted({o.name for o in sc.objects if _viewport_differs(o)})
        if differ:
            more = f" and {len(differ) - 5} more" if len(differ) > 5 else ""
            log.warn(f"modifiers of {', '.join(differ[:5])}{more} differ between viewport and "
                     "render; the viewport's are gathered (Cycles renders the render settings)")
        missing = [o.name for o in sc.objects
                   if (o.type in MESH_TYPES or o.type == "LIGHT") and not o.hide_render
                   and o.name not in dg.objects
                   and any(c.as_pointer() in vis_cols for c in o.users_collection)]
        if missing:
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            log.warn(f"{len(missing)} object(s) hidden in the viewport but enabled for rendering "
                     f"were not gathered ({', '.join(missing[:5])}{more}): unhide them")
    if unsupported:
        log.warn("skipped objects the radiosity solver cannot use: " +
                 ", ".join(f"{n} {k}" for k, n in sorted(unsupported.items())))
    if hidden:
        log.info(f"{hidden} object(s) hidden from rendering skipped")
    if n_mesh_like == 0:
        raise SceneError("the scene is empty: no visible mesh, curve or text object to light")

    world_const = None
    from .gather_world import constant_world_radiance
    w = sc.world
    wvis = getattr(w, "cycles_visibility", None) if w is not None else None
    if wvis is not None and not getattr(wvis, "diffuse", True):
        world_const = np.zeros(3)
    else:
        world_const = constant_world_radiance(w)
    world_maybe_lit = world_const is None or bool(np.any(np.asarray(world_const) > 0))
    if lamp_seen == 0 and not emissive_used and not world_maybe_lit:
        raise SceneError("the scene has no light: no emissive material, no lamp and a black "
                         "world. Add an Emission material, a lamp or a world colour")
    sky = None
    if lamp_seen == 0 and not emissive_used:        # only the world can light it: check it now
        sky = gather_world(sc, world_resolution, log.warnings)
        if sky.is_black:
            raise SceneError("the scene has no light: no emissive material, no lamp and the "
                             "world renders black. Add an Emission material, a lamp or a world "
                             "colour")

    # ---- pass 2: geometry and lamps
    stats = defaultdict(int)
    local_cache: dict = {}
    parts: list[_Part] = []
    names, originals, is_inst, matrices = [], [], [], []
    name_count = defaultdict(int)
    lamp_rows = defaultdict(list)
    probes, probe_owner = [], []
    textured_mask = None

    def new_object(inst, ob, M):
        orig = ob.original or ob
        base = orig.name
        par = inst.parent.original or inst.parent if inst.is_instance and inst.parent else None
        if par is not None and par != orig:        # (a curve's own mesh is its own instance)
            base = f"{par.name}/{base}"
        name_count[base] += 1
        nm = base if name_count[base] == 1 else f"{base}.{name_count[base] - 1:03d}"
        names.append(nm)
        originals.append(orig.name)
        is_inst.append(bool(inst.is_instance))
        matrices.append(M)
        return len(names) - 1

    for inst in dg.object_instances:
        ob = inst.object
        t = ob.type
        if (t not in MESH_TYPES and t != "LIGHT") or not renders_in_cycles(inst, vis_cols):
            continue
        if t != "LIGHT" and not isinstance(ob.data, bpy.types.Mesh):
            continue
        M = np.array(inst.matrix_world, np.float64)
        if t == "LIGHT":
            _gather_lamp(inst, ob, M, lamp_rows, parts, materials, new_object, probes,
                         probe_owner, log)
            continue
        slots = [s.material for s in ob.material_slots] or [None]
        mat_map = np.array([mat_of(m) for m in slots], np.int64)
        textured_mask = np.array([m.texture is not None for m in materials], bool)
        uv_names = sorted({materials[i].uv_layer for i in mat_map if textured_mask[i]},
                          key=lambda s: (s is not None, s or ""))
        key = (ob.name, ob.data.as_pointer() if ob.data is not None else 0,
               tuple(int(i) for i in mat_map))
        if key not in local_cache:
            local = None
            me = None
            try:
                me = ob.to_mesh()
            except RuntimeError as e:
                log.warn(f"object '{ob.name}': could not read its mesh ({e})")
            if me is not None:
                local = _read_mesh(me, uv_names)
                ob.to_mesh_clear()
            local_cache[key] = local
            if local is not None:
                if not np.all(np.isfinite(local.verts)) or np.abs(local.verts).max() > MAX_COORDINATE:
                    raise SceneError(f"object '{(ob.original or ob).name}' has NaN or infinite "
                                     "vertex coordinates")
                stats["triangulated"] += local.n_triangulated
        local = local_cache[key]
        if local is None:
            continue
        idx = new_object(inst, ob, M)
        flags = (bool(getattr(ob, "visible_camera", True)), bool(getattr(ob, "visible_shadow", True)))
        uv_of_mat = [m.uv_layer for m in materials]
        part = _transform_part(local, M, mat_map, textured_mask, uv_of_mat, idx, names[idx], flags,
                               stats)
        if len(part.verts):
            parts.append(part)
            stats["faces"] += local.n_faces

    if stats["degenerate"]:
        log.warn(f"{stats['degenerate']} zero-area face(s) dropped")
    if stats["triangulated"]:
        log.info(f"{stats['triangulated']} n-gon(s) or non-planar quad(s) triangulated")
    mesh_parts = [p for p in parts if not p.is_lamp]
    if not mesh_parts:
        raise SceneError("the scene has no mesh faces to light: every visible mesh is empty or "
                         "has only zero-area faces")

    lamps = _lamps_from_rows(lamp_rows)
    camera = None
    camera_problem = None
    if sc.camera is not None:
        try:
            camera = gather_camera(dg, sc.camera)
        except SceneError as e:
            camera_problem = str(e)
            log.warn(camera_problem)
    if sky is None:
        sky = gather_world(sc, world_resolution, log.warnings)

    # ---- emitter probes and closed-mesh sidedness
    refl = np.array([m.reflectance for m in materials]).reshape(-1, 3)
    emis = np.array([m.emission for m in materials]).reshape(-1, 3)
    # Only emitters emit from the back: a material's emits_back defaults to True (as for plain
    # Emission), so without this every non-emitting polygon would say "emits back" (harmless,
    # its emission is 0, but misleading in the saved scene).
    back = np.array([m.emits_back and m.is_emissive for m in materials], bool)
    probe_pts = list(probes)
    owners = list(probe_owner)
    if camera is not None:
        probe_pts.append(camera.matrix_world[:3, 3])
        owners.append(-1)
    cand = []
    for k, p in enumerate(parts):
        e = emis[p.material].max(axis=1)
        if p.is_lamp or not np.any(e > 0):
            continue
        nrm, area = polygon_normals_areas(p.verts, p.nverts)
        cen = polygon_centroids(p.verts, p.nverts)
        power = e * area
        sel = np.argsort(-power)[:MAX_EMITTER_PROBES]
        off = 1e-3 * np.sqrt(area[sel])[:, None] * nrm[sel]
        for s, pt in zip(sel, cen[sel] + off):
            cand.append((power[s], pt, k))
        for s, pt, b in zip(sel, cen[sel] - off, back[p.material[sel]]):
            if b:
                cand.append((power[s], pt, k))
    cand.sort(key=lambda c: -c[0])
    for _, pt, k in cand[:MAX_EMITTER_PROBES]:
        probe_pts.append(pt)
        owners.append(k)
    _sidedness(parts, np.array(probe_pts).reshape(-1, 3), np.array(owners, np.int64), names, log)

    # ---- assemble
    verts = np.concatenate([p.verts for p in parts])
    nverts = np.concatenate([p.nverts for p in parts])
    mat = np.concatenate([p.material for p in parts]).astype(np.int32)
    counts = [len(p.verts) for p in parts]

    def per_part(attr, dtype):
        return np.repeat(np.array([getattr(p, attr) for p in parts], dtype), counts)

    poly_uv = None
    if any(p.uv is not None for p in parts):
        poly_uv = np.concatenate([p.uv if p.uv is not None else np.zeros((len(p.verts), 4, 2))
                                  for p in parts])
    vertex_normals = None
    if any(p.normals is not None for p in parts):
        # flat parts (and area lamps) get their own normal in every corner
        vertex_normals = np.concatenate([
            p.normals if p.normals is not None else flat_corner_normals(p.verts, p.nverts)
            for p in parts])
    out = Scene(
        poly_vertices=verts, poly_nverts=nverts,
        poly_reflectance=refl[mat], poly_emission=emis[mat], poly_emits_back=back[mat],
        poly_two_sided=per_part("two_sided", bool),
        poly_camera_visible=per_part("camera_visible", bool),
        poly_casts_shadow=per_part("casts_shadow", bool),
        poly_object=per_part("obj", np.int32), poly_material=mat,
        object_names=names, material_names=[m.name for m in materials],
        material_texture=[m.texture for m in materials], poly_uv=poly_uv,
        poly_vertex_normals=vertex_normals, lamps=lamps, sky=sky, camera=camera,
        warnings=log.warnings)
    out.gather_source = GatherSource(
        poly_face=np.concatenate([p.face for p in parts]).astype(np.int32),
        object_original=originals, object_is_instance=is_inst, object_matrix=matrices,
        camera_problem=camera_problem)
    out.validate()
    log.info(f"gathered {out.n_polygons} polygons ({int((nverts == 3).sum())} triangles, "
             f"{int((nverts == 4).sum())} quads) from {len(names)} objects, {len(lamps)} lamps")
    return out, log.warnings


def _gather_lamp(inst, ob, M, rows, parts, materials, new_object, probes, probe_owner, log):
    light = ob.data
    name = (ob.original or ob).name
    cyc = getattr(light, "cycles", None)
    if cyc is not None and getattr(cyc, "is_portal", False):
        log.info(f"light portal '{name}' skipped")
        return
    if not getattr(ob, "visible_diffuse", True):
        log.warn(f"light '{name}' is invisible to diffuse rays: skipped")
        return
    if cyc is not None and hasattr(cyc, "cast_shadow") and not cyc.cast_shadow or \
            not getattr(light, "use_shadow", True):
        log.warn(f"light '{name}' casts no shadows in Cycles; the radiosity solution shadows it")
    col = _light_factor(light, log)
    power = float(light.energy)
    pos = M[:3, 3].copy()
    az = M[:3, 2]
    nz = np.linalg.norm(az)
    direction = -az / nz if nz > 0 else np.array([0.0, 0.0, -1.0])
    t = light.type
    if t in ("POINT", "SPOT"):
        # Measured: I = P / (4 pi) W/sr for both (module docstring).
        row = dict(kind=LAMP_POINT if t == "POINT" else LAMP_SPOT, position=pos,
                   direction=direction, intensity=col * power / (4 * np.pi),
                   radius=float(light.shadow_soft_size), angle=0.0,
                   spot_size=float(light.spot_size) if t == "SPOT" else np.pi,
                   spot_blend=float(light.spot_blend) if t == "SPOT" else 0.0,
                   # Measured: with Soft Falloff (Cycles' default) E = I cos / (d^2 + r^2).
                   soft_falloff=bool(getattr(light, "use_soft_falloff", True)), name=name)
        rows["l"].append(row)
        probes.append(pos)
        probe_owner.append(-1)
    elif t == "SUN":
        # Measured: irradiance E = strength W/m^2.
        rows["l"].append(dict(kind=LAMP_SUN, position=pos, direction=direction,
                              intensity=col * power, radius=0.0, angle=float(light.angle),
                              spot_size=np.pi, spot_blend=0.0, name=name))
    elif t == "AREA":
        got = _area_polygons(ob, M, light)
        if got is None:
            log.warn(f"area light '{name}' has zero size: skipped")
            return
        polys, nv, area = got
        if float(getattr(light, "spread", np.pi)) < np.pi - 1e-4:
            log.warn(f"area light '{name}': spread {math.degrees(light.spread):.0f} deg is "
                     "approximated by 180 deg")
        normalize = bool(getattr(light, "normalize", True))
        # Measured: one-sided radiance L = P / (pi A) (normalize) or P / pi; exitance pi L.
        exitance = col * power / (area if normalize else 1.0)
        props = MaterialProps(f"{name} (area light)", np.zeros(3), exitance, False)
        materials.append(props)
        idx = new_object(inst, ob, M)
        parts.append(_Part(polys, nv, np.full(len(polys), len(materials) - 1, np.int64),
                           np.full(len(polys), -1, np.int32), None, idx,
                           bool(getattr(ob, "visible_camera", False)), False, False,
                           is_lamp=True))
        probes.append(pos + 1e-3 * math.sqrt(area) * direction)
        probe_owner.append(-1)
    else:
        log.warn(f"light '{name}' of type {t} is not supported: skipped")


def _lamps_from_rows(rows) -> Lamps:
    r = rows.get("l", [])
    if not r:
        return Lamps()
    return Lamps(kind=np.array([x["kind"] for x in r], np.int8),
                 position=np.array([x["position"] for x in r], np.float64),
                 direction=np.array([x["direction"] for x in r], np.float64),
                 intensity=np.array([x["intensity"] for x in r], np.float64),
                 radius=np.array([x["radius"] for x in r], np.float64),
                 angle=np.array([x["angle"] for x in r], np.float64),
                 spot_size=np.array([x["spot_size"] for x in r], np.float64),
                 spot_blend=np.array([x["spot_blend"] for x in r], np.float64),
                 soft_falloff=np.array([x.get("soft_falloff", False) for x in r], bool),
                 name=[x["name"] for x in r])
