"""Mesh arrays for baking (main thread, ``foreach_get`` only) and the triangle-to-polygon map
(worker side, pure numpy + the core's ray caster).

The local pass needs, for every point it shades, the index of the core polygon the point lies
on. The gatherer keeps triangles and planar quads and splits the rest, so a Blender loop
triangle lies inside exactly one core polygon of the same object; :func:`triangle_polygons`
finds it with one short ray per triangle, cast from just above the triangle's centroid back onto
the surface. This needs nothing from the gatherer beyond the scene itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

#: The probe ray starts this far (relative to the scene size) above the triangle's centroid.
PROBE_OFFSET_REL = 1e-4
#: Vertex-bake points are pulled this far (relative to the scene size) into their triangle so
#: that a vertex on a shared edge of perpendicular walls is shaded as a point of its own face.
CORNER_INSET_REL = 1e-6


@dataclass
class MeshArrays:
    """One evaluated mesh in world space. L corners (loops), T loop triangles."""

    object_name: str
    mesh_name: str
    corner_positions: np.ndarray      # (L, 3) float64 world positions of each corner's vertex
    corner_normals: np.ndarray        # (L, 3) float64 world unit shading normals
    tri_loops: np.ndarray             # (T, 3) int, corner indices of each loop triangle
    tri_face_normals: np.ndarray      # (T, 3) float64 world unit geometric normals
    corner_uv: Optional[np.ndarray] = None   # (L, 2) float64, the requested UV map
    uv_name: str = ""
    n_corners_original: int = 0       # corners of the object's own (unevaluated) mesh
    extra: dict = field(default_factory=dict)

    @property
    def tri_positions(self) -> np.ndarray:
        return self.corner_positions[self.tri_loops]

    @property
    def tri_corner_normals(self) -> np.ndarray:
        return self.corner_normals[self.tri_loops]

    @property
    def tri_uv(self) -> np.ndarray:
        return self.corner_uv[self.tri_loops]


def read_mesh(ob, depsgraph, uv_name: Optional[str] = None) -> MeshArrays:
    """Read ``ob``'s evaluated mesh (modifiers applied) in world space. Main thread only."""
    ob_eval = ob.evaluated_get(depsgraph)
    me = ob_eval.to_mesh()
    try:
        me.calc_loop_triangles()
        nv, nl, nt = len(me.vertices), len(me.loops), len(me.loop_triangles)
        co = np.empty(nv * 3, np.float32)
        me.vertices.foreach_get("co", co)
        loop_vert = np.empty(nl, np.int32)
        me.loops.foreach_get("vertex_index", loop_vert)
        cn = np.empty(nl * 3, np.float32)
        me.corner_normals.foreach_get("vector", cn)
        tl = np.empty(nt * 3, np.int32)
        me.loop_triangles.foreach_get("loops", tl)
        tn = np.empty(nt * 3, np.float32)
        me.loop_triangles.foreach_get("normal", tn)
        uv = None
        if uv_name:
            layer = me.uv_layers.get(uv_name)
            if layer is not None:
                uvf = np.empty(nl * 2, np.float32)
                layer.uv.foreach_get("vector", uvf)
                uv = uvf.reshape(-1, 2).astype(np.float64)
        M = np.array(ob_eval.matrix_world, dtype=np.float64)
    finally:
        ob_eval.to_mesh_clear()
    R, t = M[:3, :3], M[:3, 3]
    world = co.reshape(-1, 3).astype(np.float64) @ R.T + t
    try:
        N = np.linalg.inv(R)          # normals transform by the inverse transpose
    except np.linalg.LinAlgError:
        N = np.eye(3)

    def unit(n):
        n = n.reshape(-1, 3).astype(np.float64) @ N
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.where(ln > 0, n / np.where(ln > 0, ln, 1), 0.0)

    return MeshArrays(object_name=ob.name, mesh_name=ob.data.name,
                      corner_positions=world[loop_vert], corner_normals=unit(cn),
                      tri_loops=tl.reshape(-1, 3).astype(np.int64), tri_face_normals=unit(tn),
                      corner_uv=uv, uv_name=uv_name or "",
                      n_corners_original=len(ob.data.loops))


def triangle_polygons(scene, tri_positions: np.ndarray, tri_normals: np.ndarray,
                      object_name: Optional[str] = None) -> np.ndarray:
    """Index of the core polygon under each triangle's centroid (T,), -1 where there is none
    (faces the gatherer dropped, e.g. zero area).

    One ray per triangle from ``centroid + d n`` towards ``-n`` (d relative to the scene size)
    against the object's own polygons; misses are retried against every polygon (an object the
    gatherer named differently).
    """
    from ..core.visibility import RayCaster

    T = len(tri_positions)
    out = np.full(T, -1, np.int64)
    if T == 0 or scene.n_polygons == 0:
        return out
    d = PROBE_OFFSET_REL * scene.offset_scale
    c = tri_positions.mean(axis=1)
    n = tri_normals
    masks = []
    if object_name is not None and object_name in scene.object_names:
        masks.append(scene.poly_object == scene.object_names.index(object_name))
    masks.append(None)
    todo = np.arange(T)
    for mask in masks:
        if len(todo) == 0:
            break
        caster = RayCaster(scene.poly_vertices, scene.poly_nverts, mask=mask,
                           scene_size=scene.offset_scale)
        t, poly, _, _, _ = caster.intersect(c[todo] + d * n[todo], -n[todo])
        ok = (poly >= 0) & (t <= 2.0 * d)
        out[todo[ok]] = poly[ok]
        todo = todo[~ok]
    return out


def corner_points(mesh: MeshArrays, tri_poly: np.ndarray, scene_size: float):
    """Points, normals and polygons of every corner for the vertex bake.

    Each corner takes the polygon of a loop triangle it belongs to, and its position is pulled
    by ``CORNER_INSET_REL * scene_size`` towards that triangle's centroid. Corners of dropped
    triangles get polygon -1.
    """
    L = len(mesh.corner_positions)
    poly = np.full(L, -1, np.int64)
    tri_of = np.full(L, -1, np.int64)
    for k in range(3):
        # later triangles overwrite earlier ones; any triangle containing the corner is right
        poly[mesh.tri_loops[:, k]] = tri_poly
        tri_of[mesh.tri_loops[:, k]] = np.arange(len(tri_poly))
    pts = mesh.corner_positions.copy()
    has = tri_of >= 0
    cen = mesh.tri_positions.mean(axis=1)
    v = cen[tri_of[has]] - pts[has]
    ln = np.linalg.norm(v, axis=1, keepdims=True)
    step = np.minimum(CORNER_INSET_REL * scene_size, 0.5 * ln)
    pts[has] += np.where(ln > 0, v / np.where(ln > 0, ln, 1), 0.0) * step
    return pts, mesh.corner_normals, poly
