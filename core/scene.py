"""The core scene: everything the solver needs, as numpy arrays.

The Blender side (``operators/gather.py``) fills a :class:`Scene` from a depsgraph; tests and
benchmarks build one directly (``tools/scenes.py`` has builders). Nothing here knows about Blender.

Units and conventions
---------------------
* Lengths in metres, world space, right-handed, Z up (Blender's frame). float64 everywhere.
* **Radiosity** ``B`` and **emission** ``E`` are exitances in W/m^2, so a diffuse surface of
  radiosity B has radiance B/pi (what Cycles' pixels hold). An Emission shader of colour c and
  strength s gives ``E = pi * c * s``.
* **Irradiance** ``H`` in W/m^2: ``B = E + rho * H``.
* Polygons are triangles or planar convex quads, stored padded to 4 vertices: a triangle repeats
  its third vertex in slot 3 (``poly_nverts == 3``). The front side is the side the right-handed
  winding's normal points to.
* A polygon with ``poly_two_sided`` receives and reflects light on both sides (open surfaces: a
  plane, a leaf). The solver models its back side as a twin polygon with the opposite normal (see
  :meth:`Scene.expanded_sides`), so the two sides carry separate radiosities. Closed meshes are
  one-sided: their inside is never lit and never modelled.
* ``poly_emission`` is what the front side emits. ``poly_emits_back`` says whether the back side
  emits the same (Cycles' plain Emission does; ``strength * (1 - Backfacing)`` does not).
* ``poly_vertex_normals`` (optional) are shading normals at the polygon corners (Blender's smooth
  / custom normals). They only change how the renderer shades points (interpolated like the
  position); the global solution uses the flat polygons and does not depend on them.
"""
from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .geometry import flat_corner_normals

SCENE_FORMAT_VERSION = 1

#: :attr:`Scene.offset_scale` is at most this many times the square root of the surface area.
OFFSET_AREA_FACTOR = 3.0

LAMP_POINT = 0
LAMP_SPOT = 1
LAMP_SUN = 2
LAMP_KIND_NAMES = {LAMP_POINT: "point", LAMP_SPOT: "spot", LAMP_SUN: "sun"}


class SceneError(ValueError):
    """Bad input that the user must fix; the message is meant for the user."""


def _names_at(names, index) -> list:
    """The sorted distinct ``names[i]`` for the indices ``index`` that are in range."""
    return sorted({names[i] for i in index if 0 <= i < len(names)})


def _n_polygons(n: int) -> str:
    return f"{n} polygon" if n == 1 else f"{n} polygons"


@dataclass
class Lamps:
    """Point, spot and sun lamps as a struct of arrays (L lamps). Area lamps are polygons.

    Attributes
    ----------
    kind : (L,) int8, LAMP_POINT / LAMP_SPOT / LAMP_SUN
    position : (L, 3) float64, world position (ignored for suns)
    direction : (L, 3) float64, unit vector the light travels along (spot axis; sun rays)
    intensity : (L, 3) float64. Point and spot: radiant intensity in W/sr, so that the irradiance
        at distance d and incidence angle theta is ``intensity * cos(theta) / d**2``. Sun:
        irradiance in W/m^2 on a surface facing it.
    radius : (L,) float64, point/spot emitter sphere radius (soft shadows), 0 for a point
    angle : (L,) float64, sun angular diameter in radians
    spot_size : (L,) float64, full cone angle in radians (spot only)
    spot_blend : (L,) float64, Blender's spot blend in [0, 1]
    soft_falloff : (L,) bool, Cycles' Soft Falloff of point/spot lamps with a radius r:
        irradiance ``I cos / (d^2 + r^2)`` instead of ``I cos / d^2`` (Cycles' default is on)
    name : list of L str
    """

    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    direction: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    intensity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    angle: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spot_size: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spot_blend: np.ndarray = field(default_factory=lambda: np.zeros(0))
    soft_falloff: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    name: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def concat(parts: list["Lamps"]) -> "Lamps":
        if not parts:
            return Lamps()
        out = {}
        for f in dataclasses.fields(Lamps):
            vals = [getattr(p, f.name) for p in parts]
            out[f.name] = sum(vals, []) if f.name == "name" else np.concatenate(vals)
        return Lamps(**out)

    def add(self, kind: int, *, position=(0, 0, 0), direction=(0, 0, -1), intensity=(1, 1, 1),
            radius=0.0, angle=0.0, spot_size=np.pi, spot_blend=0.0, soft_falloff=False,
            name="lamp") -> "Lamps":
        """Return a new Lamps with one lamp appended (for tests and builders)."""
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        one = Lamps(np.array([kind], np.int8), np.asarray(position, float)[None],
                    d[None], np.broadcast_to(np.asarray(intensity, float), (3,))[None].copy(),
                    np.array([radius], float), np.array([angle], float),
                    np.array([spot_size], float), np.array([spot_blend], float),
                    np.array([soft_falloff], bool), [name])
        return Lamps.concat([self, one])


@dataclass
class Sky:
    """Light from infinitely far away: the world.

    ``radiance`` is either a constant (3,) radiance (W/m^2/sr) or an equirectangular map
    (H, W, 3), row 0 at the top (zenith), in Blender's world convention (Cycles'
    ``direction_to_equirectangular``): ``u = 0.5 - atan2(y, x) / (2 pi)``,
    ``v = 0.5 + asin(z) / pi`` with v = 1 at the zenith; :mod:`core.sky` owns the mapping.
    """

    radiance: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def is_constant(self) -> bool:
        return self.radiance.ndim == 1

    @property
    def is_black(self) -> bool:
        return not np.any(self.radiance > 0)


@dataclass
class Camera:
    """A pinhole (``'PERSP'``) or orthographic (``'ORTHO'``) camera.

    Camera space is Blender's: the camera looks along -Z, +Y is up, +X is right.
    ``matrix_world`` (4, 4) maps camera space to world space (rotation and translation only;
    scale is removed by the gatherer). The film rectangle at distance 1 (persp) or the view
    rectangle (ortho) spans ``[-half_width + shift_x, half_width + shift_x]`` in X and likewise in
    Y, in the same units (shift already multiplied out). Pixels: ``width x height``, row 0 at the top.
    """

    kind: str = "PERSP"
    matrix_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    width: int = 64
    height: int = 64
    half_width: float = 0.5
    half_height: float = 0.5
    shift_x: float = 0.0
    shift_y: float = 0.0
    clip_start: float = 1e-3
    clip_end: float = 1e9

    def validate(self) -> None:
        """Raise :class:`SceneError` for a camera that cannot make rays (NaN, zero sizes)."""
        if self.kind not in ("PERSP", "ORTHO"):
            raise SceneError(f"camera kind must be 'PERSP' or 'ORTHO', got {self.kind!r}")
        M = np.asarray(self.matrix_world, np.float64)
        if M.shape != (4, 4):
            raise SceneError(f"camera matrix_world must be 4 x 4, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise SceneError("the camera's matrix (its location or rotation) contains NaN or "
                             "infinite values")
        if np.any(np.linalg.norm(M[:3, :3], axis=0) == 0):
            raise SceneError("the camera's matrix has a zero axis (scaled to zero): it has no "
                             "view direction")
        for n in ("width", "height"):
            v = getattr(self, n)
            try:
                ok = float(v) >= 1 and float(v).is_integer()
            except (TypeError, ValueError, OverflowError):
                ok = False
            if not ok:
                raise SceneError(f"the camera's image {n} must be a whole number of pixels >= 1, "
                                 f"got {v!r}")
        for n in ("half_width", "half_height"):
            v = float(getattr(self, n))
            if not (np.isfinite(v) and v > 0):
                raise SceneError(f"the camera's film size ({n}) must be finite and positive, "
                                 f"got {v!r}")
        for n in ("shift_x", "shift_y", "clip_start"):
            v = float(getattr(self, n))
            if not np.isfinite(v):
                raise SceneError(f"the camera's {n} is NaN or infinite")


@dataclass
class Scene:
    """The scene as polygons plus lamps, sky and camera. P polygons, M materials, O objects.

    Attributes
    ----------
    poly_vertices : (P, 4, 3) float64, world positions; triangles repeat vertex 2 in slot 3
    poly_nverts : (P,) int8, 3 or 4
    poly_reflectance : (P, 3) float64 in [0, 1), diffuse albedo (mean over a texture); values
        above 1 are clipped to 1 with a warning (:meth:`validate`)
    poly_emission : (P, 3) float64, emitted exitance of the front side, W/m^2 (= pi * radiance)
    poly_emits_back : (P,) bool, the back side emits ``poly_emission`` too
    poly_two_sided : (P,) bool, the back side receives and reflects light (open surfaces)
    poly_camera_visible : (P,) bool, seen by camera rays (False for area lamps)
    poly_casts_shadow : (P,) bool, blocks visibility rays (False for area lamps)
    poly_object : (P,) int32, index into ``object_names``
    poly_material : (P,) int32, index into ``material_names``
    poly_uv : (P, 4, 2) float64 or None, texture coordinates of each vertex (textures only)
    material_texture : list of M entries, None or an (H, W, 3) float64 linear reflectance image
        (row 0 at the top, sampled with ``uv`` in [0, 1], repeat); its mean is in
        ``poly_reflectance`` already
    poly_vertex_normals : (P, 4, 3) float64 or None, unit shading normals at each polygon corner,
        in the order of ``poly_vertices`` (triangles repeat slot 2 in slot 3), on the front side
        of the polygon; the renderer interpolates them (barycentric / bilinear) for smooth
        shading. None: flat shading everywhere (each polygon's own normal). Not part of
        :meth:`content_hash`: the global solution does not depend on them.
    """

    poly_vertices: np.ndarray
    poly_nverts: np.ndarray
    poly_reflectance: np.ndarray
    poly_emission: np.ndarray
    poly_emits_back: np.ndarray
    poly_two_sided: np.ndarray
    poly_camera_visible: np.ndarray
    poly_casts_shadow: np.ndarray
    poly_object: np.ndarray
    poly_material: np.ndarray
    object_names: list = field(default_factory=list)
    material_names: list = field(default_factory=list)
    material_texture: list = field(default_factory=list)
    poly_uv: Optional[np.ndarray] = None
    poly_vertex_normals: Optional[np.ndarray] = None
    lamps: Lamps = field(default_factory=Lamps)
    sky: Sky = field(default_factory=Sky)
    camera: Optional[Camera] = None
    warnings: list = field(default_factory=list)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def from_polygons(vertices, nverts=None, reflectance=0.5, emission=0.0, *, emits_back=False,
                      two_sided=False, camera_visible=True, casts_shadow=True, obj=0, material=0,
                      object_names=None, material_names=None, lamps=None, sky=None,
                      camera=None) -> "Scene":
        """Build a scene from (P, 3 or 4, 3) vertices and per-polygon (or scalar) attributes."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 3 or v.shape[2] != 3 or v.shape[1] not in (3, 4):
            raise SceneError(f"polygon vertices must be (P, 3|4, 3), got {v.shape}")
        P = v.shape[0]
        if v.shape[1] == 3:
            v = np.concatenate([v, v[:, 2:3]], axis=1)
            nv = np.full(P, 3, np.int8)
        else:
            nv = np.full(P, 4, np.int8) if nverts is None else np.asarray(nverts, np.int8)

        def per_poly(x, dtype, width=None):
            a = np.asarray(x, dtype=dtype)
            shape = (P,) if width is None else (P, width)
            if width is not None and a.ndim == 1:
                # (width,) is one value for every polygon; (P,) is one grey value per polygon.
                a = a[None] if (a.shape[0] == width and P != width) else a[:, None]
            return np.broadcast_to(a, shape).copy()

        return Scene(
            poly_vertices=v, poly_nverts=nv,
            poly_reflectance=per_poly(reflectance, np.float64, 3) if np.ndim(reflectance) else
            np.full((P, 3), float(reflectance)),
            poly_emission=per_poly(emission, np.float64, 3) if np.ndim(emission) else
            np.full((P, 3), float(emission)),
            poly_emits_back=per_poly(emits_back, bool), poly_two_sided=per_poly(two_sided, bool),
            poly_camera_visible=per_poly(camera_visible, bool),
            poly_casts_shadow=per_poly(casts_shadow, bool),
            poly_object=per_poly(obj, np.int32), poly_material=per_poly(material, np.int32),
            object_names=list(object_names or ["object"]),
            material_names=list(material_names or ["material"]),
            material_texture=[None] * len(material_names or ["material"]),
            lamps=lamps if lamps is not None else Lamps(), sky=sky if sky is not None else Sky(),
            camera=camera)

    @staticmethod
    def concat(scenes: list["Scene"]) -> "Scene":
        """Join scenes (their lamps, sky and camera are taken from the first)."""
        first = scenes[0]
        names = ["poly_vertices", "poly_nverts", "poly_reflectance", "poly_emission",
                 "poly_emits_back", "poly_two_sided", "poly_camera_visible", "poly_casts_shadow"]
        kw = {n: np.concatenate([getattr(s, n) for s in scenes]) for n in names}
        obj_off = np.cumsum([0] + [len(s.object_names) for s in scenes])[:-1]
        mat_off = np.cumsum([0] + [len(s.material_names) for s in scenes])[:-1]
        kw["poly_object"] = np.concatenate([s.poly_object + o for s, o in zip(scenes, obj_off)])
        kw["poly_material"] = np.concatenate([s.poly_material + o for s, o in zip(scenes, mat_off)])
        kw["object_names"] = sum([list(s.object_names) for s in scenes], [])
        kw["material_names"] = sum([list(s.material_names) for s in scenes], [])
        kw["material_texture"] = sum([list(s.material_texture) for s in scenes], [])
        if any(s.poly_uv is not None for s in scenes):
            kw["poly_uv"] = np.concatenate([s.poly_uv if s.poly_uv is not None
                                            else np.zeros((s.n_polygons, 4, 2)) for s in scenes])
        if any(s.poly_vertex_normals is not None for s in scenes):
            # polygons of scenes without them shade flat: their own normal in every corner
            kw["poly_vertex_normals"] = np.concatenate([
                np.asarray(s.poly_vertex_normals, np.float64) if s.poly_vertex_normals is not None
                else flat_corner_normals(s.poly_vertices, s.poly_nverts) for s in scenes])
        return Scene(**kw, lamps=Lamps.concat([s.lamps for s in scenes]), sky=first.sky,
                     camera=first.camera)

    # ------------------------------------------------------------------ derived geometry
    @property
    def n_polygons(self) -> int:
        return int(self.poly_vertices.shape[0])

    def poly_normals_areas(self):
        """Unit normals (P, 3) and areas (P,) from Newell's method (exact for planar polygons)."""
        from .geometry import polygon_normals_areas
        return polygon_normals_areas(self.poly_vertices, self.poly_nverts)

    def bounds(self):
        """(min (3,), max (3,)) over all polygon vertices; zeros for an empty scene."""
        if self.n_polygons == 0:
            return np.zeros(3), np.zeros(3)
        v = self.poly_vertices.reshape(-1, 3)
        return v.min(axis=0), v.max(axis=0)

    @property
    def size(self) -> float:
        """The scene's length scale: its bounding-box diagonal (1 for an empty scene)."""
        lo, hi = self.bounds()
        d = float(np.linalg.norm(hi - lo))
        return d if d > 0 else 1.0

    @property
    def offset_scale(self) -> float:
        """The length that ray offsets and surface lifts are relative to: :attr:`size`, but at
        most :data:`OFFSET_AREA_FACTOR` x the square root of the scene's surface area. The
        bounding box of a room with one small object kilometres away is kilometres wide, while
        the surfaces that need the offsets are the room's; for compact scenes (every shared
        scene: diagonal / sqrt(area) is 0.7-1.4) this is the diagonal itself."""
        from .geometry import polygon_normals_areas
        # cached for these vertex arrays (it is asked per mesh and per ray caster of a bake);
        # the cache holds the arrays themselves, so a new array is never taken for them
        cached = getattr(self, "_offset_scale_cache", None)
        if (cached is not None and cached[0] is self.poly_vertices
                and cached[1] is self.poly_nverts):
            return cached[2]
        d = self.size
        if self.n_polygons == 0:
            return d
        _, area = polygon_normals_areas(self.poly_vertices, self.poly_nverts)
        a = float(np.nansum(area))
        out = min(d, OFFSET_AREA_FACTOR * np.sqrt(a)) if a > 0 else d
        self._offset_scale_cache = (self.poly_vertices, self.poly_nverts, out)
        return out

    @property
    def has_light(self) -> bool:
        return bool(np.any(self.poly_emission > 0) or len(self.lamps) > 0
                    or not self.sky.is_black)

    def _objects_of(self, bad) -> str:
        """The names of the objects holding the polygons ``bad`` (mask), for messages."""
        return ', '.join(_names_at(self.object_names, self.poly_object[bad])) or 'the scene'

    def validate(self) -> None:
        """Raise :class:`SceneError` with a user-facing message for input the core cannot solve.

        Checks the polygons (finite coordinates, 3 or 4 vertices, finite non-negative
        reflectance and emission, shading normals), the lamps (finite fields, non-negative
        intensity, radius, angle and spot size, a unit direction for spots and suns), the sky
        (finite, non-negative radiance) and the camera (:meth:`Camera.validate`). Reflectance
        above 1 is accepted and clipped to 1 by the solver; a warning naming the materials is
        added to :attr:`warnings` (once).
        """
        if self.n_polygons == 0:
            raise SceneError("the scene has no mesh faces to light")
        bad = ~np.all(np.isfinite(self.poly_vertices.reshape(self.n_polygons, -1)), axis=1)
        if bad.any():
            raise SceneError(f"NaN or infinite coordinates in {self._objects_of(bad)}")
        nv = np.asarray(self.poly_nverts)
        if nv.shape != (self.n_polygons,):
            raise SceneError(f"poly_nverts must hold one vertex count per polygon, shape "
                             f"({self.n_polygons},); got {nv.shape}")
        bad = (nv != 3) & (nv != 4)
        if bad.any():
            counts = sorted({int(c) for c in nv[bad]})
            raise SceneError(f"polygons must have 3 or 4 vertices (poly_nverts): "
                             f"{_n_polygons(int(bad.sum()))} in {self._objects_of(bad)} "
                             f"{'has' if bad.sum() == 1 else 'have'} "
                             f"{', '.join(map(str, counts))}")
        self._validate_lamps()
        self._validate_sky()
        if not self.has_light:
            raise SceneError("the scene has no light: no emissive material, no lamp and a black "
                             "world. Add an Emission material, a lamp or a world colour")
        for n in ("poly_reflectance", "poly_emission"):
            a = getattr(self, n)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise SceneError(f"{n} must be finite and non-negative")
        vn = self.poly_vertex_normals
        if vn is not None:
            vn = np.asarray(vn)
            if vn.shape != (self.n_polygons, 4, 3):
                raise SceneError(f"poly_vertex_normals must hold one shading normal per polygon "
                                 f"corner, shape ({self.n_polygons}, 4, 3); got {vn.shape}")
            if not np.all(np.isfinite(vn)):
                raise SceneError("poly_vertex_normals (smooth shading normals) contain NaN or "
                                 "infinite values")
        if self.camera is not None:
            self.camera.validate()
        over = np.any(np.asarray(self.poly_reflectance) > 1, axis=1)
        if over.any():
            mats = _names_at(self.material_names, self.poly_material[over])
            where = ("material" + ("s " if len(mats) > 1 else " ")
                     + ", ".join(f"'{m}'" for m in mats)) if mats else "the scene"
            msg = (f"reflectance above 1 in {where} ({_n_polygons(int(over.sum()))}) is clipped "
                   "to 1: a surface cannot reflect more light than it receives")
            if msg not in self.warnings:
                self.warnings.append(msg)

    def _validate_lamps(self) -> None:
        lamps = self.lamps
        L = len(lamps)
        if L == 0:
            return
        shapes = {"position": (L, 3), "direction": (L, 3), "intensity": (L, 3), "radius": (L,),
                  "angle": (L,), "spot_size": (L,), "spot_blend": (L,)}
        for n, want in shapes.items():
            got = np.shape(getattr(lamps, n))
            if got != want:
                raise SceneError(f"lamp arrays disagree: {n} has shape {got}, want {want} for "
                                 f"{L} lamps")

        def which(bad):
            idx = np.nonzero(bad)[0]
            names = [f"'{lamps.name[i]}' (lamp {i})" if i < len(lamps.name) else f"lamp {i}"
                     for i in idx[:5]]
            more = f" and {len(idx) - 5} more" if len(idx) > 5 else ""
            return ", ".join(names) + more

        kind = np.asarray(lamps.kind)
        bad = ~np.isin(kind, list(LAMP_KIND_NAMES))
        if bad.any():
            raise SceneError(f"unknown lamp kind {sorted(set(kind[bad].tolist()))} for "
                             f"{which(bad)}: want point ({LAMP_POINT}), spot ({LAMP_SPOT}) or "
                             f"sun ({LAMP_SUN})")
        for n in shapes:
            a = np.asarray(getattr(lamps, n), np.float64).reshape(L, -1)
            bad = ~np.all(np.isfinite(a), axis=1)
            if bad.any():
                raise SceneError(f"NaN or infinite lamp {n} for {which(bad)}")
        bad = np.any(np.asarray(lamps.intensity) < 0, axis=1)
        if bad.any():
            raise SceneError(f"negative intensity for {which(bad)}: a lamp's power and colour "
                             "must not be negative")
        for n, what in (("radius", "radius"), ("angle", "sun angle"),
                        ("spot_size", "spot size")):
            bad = np.asarray(getattr(lamps, n)) < 0
            if bad.any():
                raise SceneError(f"negative {what} for {which(bad)}")
        aimed = (kind == LAMP_SPOT) | (kind == LAMP_SUN)
        length = np.linalg.norm(np.asarray(lamps.direction, np.float64), axis=1)
        bad = aimed & ~(np.abs(length - 1.0) <= 1e-6)
        if bad.any():
            raise SceneError(f"the direction of {which(bad)} must be a unit vector, its length "
                             f"is {', '.join(f'{x:.6g}' for x in length[bad][:5])}")

    def _validate_sky(self) -> None:
        rad = np.asarray(self.sky.radiance)
        if not (rad.shape == (3,) or (rad.ndim == 3 and rad.shape[2] == 3 and rad.size > 0)):
            raise SceneError(f"world (sky) radiance must be a colour (3,) or an equirectangular "
                             f"map (H, W, 3); got shape {rad.shape}")
        rad = rad.astype(np.float64, copy=False)
        px = rad.reshape(-1, 3)
        what = "world (sky) colour" if rad.ndim == 1 else "world (sky) map"

        def where(bad):
            return "" if rad.ndim == 1 else f" in {int(bad.sum())} of {len(px)} pixels"

        bad = ~np.all(np.isfinite(px), axis=1)
        if bad.any():
            raise SceneError(f"NaN or infinite radiance in the {what}{where(bad)}")
        bad = np.any(px < 0, axis=1)
        if bad.any():
            raise SceneError(f"negative radiance in the {what}{where(bad)} (min {px.min():.4g}): "
                             "the world must not emit negative light")

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the scene to one ``.npz`` file (format version :data:`SCENE_FORMAT_VERSION`)."""
        arrays = {n: getattr(self, n) for n in (
            "poly_vertices", "poly_nverts", "poly_reflectance", "poly_emission", "poly_emits_back",
            "poly_two_sided", "poly_camera_visible", "poly_casts_shadow", "poly_object",
            "poly_material")}
        if self.poly_uv is not None:
            arrays["poly_uv"] = self.poly_uv
        if self.poly_vertex_normals is not None:
            arrays["poly_vertex_normals"] = np.asarray(self.poly_vertex_normals, np.float64)
        for f in dataclasses.fields(Lamps):
            if f.name != "name":
                arrays["lamps_" + f.name] = getattr(self.lamps, f.name)
        arrays["sky_radiance"] = self.sky.radiance
        for i, t in enumerate(self.material_texture):
            if t is not None:
                arrays[f"texture_{i}"] = t
        meta = {"format": "radiosity-scene", "version": SCENE_FORMAT_VERSION,
                "object_names": list(self.object_names),
                "material_names": list(self.material_names), "lamp_names": list(self.lamps.name),
                "warnings": list(self.warnings),
                "camera": None if self.camera is None else {
                    k: (v.tolist() if isinstance(v, np.ndarray) else v)
                    for k, v in dataclasses.asdict(self.camera).items()}}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez_compressed(path, **arrays)

    @staticmethod
    def load(path) -> "Scene":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("format") != "radiosity-scene":
                raise SceneError(f"{path} is not a radiosity scene file")
            if meta.get("version") != SCENE_FORMAT_VERSION:
                raise SceneError(f"{path}: scene format {meta.get('version')}, this version reads "
                                 f"{SCENE_FORMAT_VERSION}")
            fields = {f.name: z["lamps_" + f.name] for f in dataclasses.fields(Lamps)
                      if f.name != "name" and "lamps_" + f.name in z}
            fields.setdefault("soft_falloff", np.zeros(len(fields["kind"]), bool))
            lamps = Lamps(**fields, name=meta["lamp_names"])
            cam = meta["camera"]
            camera = None if cam is None else Camera(
                **{k: (np.asarray(v) if k == "matrix_world" else v) for k, v in cam.items()})
            nmat = len(meta["material_names"])
            return Scene(
                **{n: z[n] for n in ("poly_vertices", "poly_nverts", "poly_reflectance",
                                     "poly_emission", "poly_emits_back", "poly_two_sided",
                                     "poly_camera_visible", "poly_casts_shadow", "poly_object",
                                     "poly_material")},
                object_names=meta["object_names"], material_names=meta["material_names"],
                material_texture=[z[f"texture_{i}"] if f"texture_{i}" in z else None
                                  for i in range(nmat)],
                poly_uv=z["poly_uv"] if "poly_uv" in z else None,
                # optional: files written before smooth shading have none (flat shading)
                poly_vertex_normals=(z["poly_vertex_normals"] if "poly_vertex_normals" in z
                                     else None),
                lamps=lamps,
                sky=Sky(z["sky_radiance"]), camera=camera, warnings=meta.get("warnings", []))

    def content_hash(self) -> str:
        """A hash of everything a solution depends on (geometry, materials, lamps, sky).

        The camera is left out on purpose: a solution is view-independent. The shading normals
        ``poly_vertex_normals`` are left out too: they change the rendered image, not the
        solution.
        """
        import hashlib
        h = hashlib.sha1()
        for n in ("poly_vertices", "poly_nverts", "poly_reflectance", "poly_emission",
                  "poly_emits_back", "poly_two_sided", "poly_casts_shadow"):
            a = np.ascontiguousarray(getattr(self, n))
            h.update(n.encode()); h.update(str(a.shape).encode()); h.update(a.tobytes())
        for f in dataclasses.fields(Lamps):
            if f.name != "name":
                h.update(np.ascontiguousarray(getattr(self.lamps, f.name)).tobytes())
        h.update(np.ascontiguousarray(self.sky.radiance).tobytes())
        for t in self.material_texture:
            h.update(b"-" if t is None else np.ascontiguousarray(t).tobytes())
        return h.hexdigest()
