"""The world as a primary light source: a cube map of sky cells, each a polygon at infinity.

The sphere of directions is tiled by the 6 faces of a cube, each split into ``n x n`` cells. The
projection of a straight cube edge is a great circle, so every cell is a spherical quadrilateral
with great-circle edges, and Lambert's contour formula with the corner *directions* in place of the
vectors ``r_i`` gives its exact form factor (:func:`core.form_factors.directions_to_polygon_at_infinity`).
A cell's radiosity is ``pi * L`` with L the mean radiance of the world over the cell, so
``H = sum_k pi L_k FF_k`` is the irradiance from the sky.

Equirectangular maps follow Blender's convention (Cycles' ``direction_to_equirectangular``):
``u = 0.5 - atan2(y, x) / (2 pi)``, ``v = 0.5 + asin(z) / pi``; row 0 of the (H, W, 3) array is
the zenith (v = 1).
"""
from __future__ import annotations

import numpy as np

from .geometry import triangle_solid_angle

# Cube faces: (axis, sign) -> the face's outward axis and two tangent axes spanning it.
_FACES = [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]


def _face_frames():
    frames = []
    for axis, sign in _FACES:
        n = np.zeros(3); n[axis] = sign
        u = np.zeros(3); u[(axis + 1) % 3] = 1
        v = np.cross(n, u)
        frames.append((n, u, v))
    return frames


def cells(n: int):
    """The 6 n^2 sky cells.

    Returns ``corners`` (K, 4, 3) unit directions (counter-clockwise seen from the centre of the
    sphere looking out), ``centers`` (K, 3) unit directions and ``solid_angle`` (K,).
    """
    n = max(int(n), 1)
    g = np.linspace(-1.0, 1.0, n + 1)
    out = []
    for normal, u, v in _face_frames():
        a0, b0 = np.meshgrid(g[:-1], g[:-1], indexing="ij")
        a1, b1 = a0 + 2.0 / n, b0 + 2.0 / n
        c = np.stack([normal + a0[..., None] * u + b0[..., None] * v,
                      normal + a1[..., None] * u + b0[..., None] * v,
                      normal + a1[..., None] * u + b1[..., None] * v,
                      normal + a0[..., None] * u + b1[..., None] * v], axis=-2)
        out.append(c.reshape(-1, 4, 3))
    corners = np.concatenate(out)
    corners /= np.linalg.norm(corners, axis=2, keepdims=True)
    centers = corners.sum(axis=1)
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    solid = _quad_solid_angle(corners)
    return corners, centers, solid


def _quad_solid_angle(q):
    return triangle_solid_angle(q[:, 0], q[:, 1], q[:, 2]) + triangle_solid_angle(q[:, 0], q[:, 2], q[:, 3])


def cell_of_directions(corners: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Index (N,) of the cell (of :func:`cells`, corners (6 n^2, 4, 3)) that each unit
    direction d (N, 3) lies in."""
    n = int(round(np.sqrt(len(corners) / 6)))
    axis = np.argmax(np.abs(d), axis=1)
    sign = np.sign(d[np.arange(len(d)), axis])
    face = np.zeros(len(d), np.int64)
    frames = _face_frames()
    ia = np.zeros(len(d), np.int64)
    ib = np.zeros(len(d), np.int64)
    for f, (ax, sg) in enumerate(_FACES):
        m = (axis == ax) & (sign == sg)
        if not m.any():
            continue
        nrm, u, v = frames[f]
        dm = d[m] / np.abs(d[m] @ nrm)[:, None]
        face[m] = f
        ia[m] = np.clip(((dm @ u + 1) * 0.5 * n).astype(np.int64), 0, n - 1)
        ib[m] = np.clip(((dm @ v + 1) * 0.5 * n).astype(np.int64), 0, n - 1)
    return face * n * n + ia * n + ib


def sample_cell_directions(corners: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Directions inside cells (N,) at bilinear parameters (u, v) on the cube face, normalised."""
    c = corners
    # Undo the normalisation of the corners: intersect each with the cube face plane is not needed,
    # a bilinear blend of the unit corners stays inside the (convex) spherical cell.
    d = ((1 - u) * (1 - v))[:, None] * c[:, 0] + (u * (1 - v))[:, None] * c[:, 1] \
        + (u * v)[:, None] * c[:, 2] + ((1 - u) * v)[:, None] * c[:, 3]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def equirect_uv(directions: np.ndarray):
    """Blender's equirectangular (u, v) in [0, 1] of unit directions (N, 3)."""
    d = directions
    u = 0.5 - np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)
    v = 0.5 + np.arcsin(np.clip(d[:, 2], -1, 1)) / np.pi
    return np.mod(u, 1.0), v


def equirect_direction(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`equirect_uv`."""
    phi = (0.5 - u) * 2 * np.pi
    el = (v - 0.5) * np.pi
    return np.stack([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)], axis=1)


def radiance(sky, directions: np.ndarray) -> np.ndarray:
    """World radiance (N, 3) seen along unit ``directions`` (bilinear lookup of a map)."""
    rad = np.asarray(sky.radiance, np.float64)
    if rad.ndim == 1:
        return np.broadcast_to(rad, (len(directions), 3)).copy()
    H, W, _ = rad.shape
    u, v = equirect_uv(directions)
    x = u * W - 0.5
    y = (1 - v) * H - 0.5
    x0 = np.floor(x).astype(np.int64); y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]; fy = (y - y0)[:, None]
    xa = np.mod(x0, W); xb = np.mod(x0 + 1, W)
    ya = np.clip(y0, 0, H - 1); yb = np.clip(y0 + 1, 0, H - 1)
    return ((1 - fx) * (1 - fy) * rad[ya, xa] + fx * (1 - fy) * rad[ya, xb]
            + (1 - fx) * fy * rad[yb, xa] + fx * fy * rad[yb, xb])


def cell_radiance(sky, corners: np.ndarray, supersample: int = 8) -> np.ndarray:
    """Mean radiance (K, 3) of the world over each cell (solid-angle weighted supersampling)."""
    K = len(corners)
    rad = np.asarray(sky.radiance, np.float64)
    if rad.ndim == 1:
        return np.broadcast_to(rad, (K, 3)).copy()
    m = supersample
    g = (np.arange(m) + 0.5) / m
    uu, vv = np.meshgrid(g, g, indexing="ij")
    uu = np.tile(uu.ravel(), K); vv = np.tile(vv.ravel(), K)
    cidx = np.repeat(np.arange(K), m * m)
    d = sample_cell_directions(corners[cidx], uu, vv)
    # Jacobian of the bilinear-then-normalise map ~ 1/|p|^3 on the cube; weight by it.
    p = ((1 - uu) * (1 - vv))[:, None] * corners[cidx, 0] + (uu * (1 - vv))[:, None] * corners[cidx, 1] \
        + (uu * vv)[:, None] * corners[cidx, 2] + ((1 - uu) * vv)[:, None] * corners[cidx, 3]
    w = 1.0 / np.linalg.norm(p, axis=1) ** 3
    L = radiance(sky, d)
    num = np.zeros((K, 3))
    np.add.at(num, cidx, L * w[:, None])
    den = np.bincount(cidx, weights=w, minlength=K)
    return num / den[:, None]
