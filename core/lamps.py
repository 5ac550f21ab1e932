"""Point, spot and sun lamps as primary sources: irradiance factors and shadow-ray targets.

A lamp node's "radiosity" is its intensity I (W/sr, point and spot) or irradiance E (W/m^2, sun),
so that ``H = F * V * B_lamp`` with the geometric factor F from :func:`irradiance_factor`:

* point:  ``F = max(cos theta, 0) / d^2`` (inverse square law; a sphere light of radius r with
  Cycles' Soft Falloff -- its default -- gives ``max(cos theta, 0) / (d^2 + r^2)``, measured
  against Cycles by the gathering tests),
* spot:   the same times the cone mask (Cycles: ``smoothstep((cos a - cos(size/2)) / smooth)``
  with ``smooth = (1 - cos(size/2)) * blend``; a hard edge when blend = 0),
* sun:    ``F = max(cos theta, 0)`` with theta the angle to the direction towards the sun.
"""
from __future__ import annotations

import numpy as np

from .scene import LAMP_SPOT, LAMP_SUN

#: Points closer to a point lamp than this fraction of the scene size see it at this distance:
#: keeps 1/d^2 finite for a point lying on the lamp.
MIN_DISTANCE_REL = 1e-6


def spot_mask(lamps, lamp_idx, to_point_dir):
    """Cone mask in [0, 1] for unit directions from the lamp to the points (N, 3)."""
    axis = lamps.direction[lamp_idx]
    cos_a = np.einsum("ij,ij->i", axis, to_point_dir)
    cos_half = np.cos(0.5 * lamps.spot_size[lamp_idx])
    smooth = (1.0 - cos_half) * lamps.spot_blend[lamp_idx]
    x = np.where(smooth > 0, (cos_a - cos_half) / np.where(smooth > 0, smooth, 1.0),
                 np.where(cos_a > cos_half, 1.0, 0.0))
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def irradiance_factor(lamps, lamp_idx, points, normals, scene_size=1.0):
    """Geometric factor F (N,) for lamp ``lamp_idx[i]`` at point i with unit normal i."""
    kind = lamps.kind[lamp_idx]
    is_sun = kind == LAMP_SUN
    to_lamp = lamps.position[lamp_idx] - points
    d2 = np.einsum("ij,ij->i", to_lamp, to_lamp)
    d2 = np.maximum(d2, (MIN_DISTANCE_REL * scene_size) ** 2)
    d = np.sqrt(d2)
    w = to_lamp / d[:, None]
    w = np.where(is_sun[:, None], -lamps.direction[lamp_idx], w)
    cos = np.maximum(np.einsum("ij,ij->i", normals, w), 0.0)
    soft = lamps.soft_falloff[lamp_idx] if len(lamps.soft_falloff) == len(lamps) else False
    r2 = np.where(soft, lamps.radius[lamp_idx] ** 2, 0.0)
    f = np.where(is_sun, cos, cos / (d2 + r2))
    spot = kind == LAMP_SPOT
    if spot.any():
        f = np.where(spot, f * spot_mask(lamps, lamp_idx, -w), f)
    return f


def shadow_targets(lamps, lamp_idx, points, u1, u2, scene_size=1.0):
    """Where shadow rays go: (targets (N, 3), directions (N, 3), tfar (N,)).

    Point/spot lamps: a point on the disc of the lamp's radius facing the point (soft shadows).
    Suns: a direction inside the cone of the sun's angular diameter, tfar = infinity.
    ``u1, u2`` are uniform numbers in [0, 1) (stratified by the caller).
    """
    kind = lamps.kind[lamp_idx]
    is_sun = kind == LAMP_SUN
    pos = lamps.position[lamp_idx]
    to_lamp = pos - points
    dist = np.linalg.norm(to_lamp, axis=1)
    w = np.where(is_sun[:, None], -lamps.direction[lamp_idx],
                 to_lamp / np.maximum(dist, 1e-300)[:, None])
    # Orthonormal frame around w.
    a = np.where(np.abs(w[:, :1]) > 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    t = np.cross(w, a); t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(w, t)
    r = np.sqrt(u1); phi = 2 * np.pi * u2
    dx = r * np.cos(phi); dy = r * np.sin(phi)
    # Point lamps: offset on a disc of the lamp radius.
    rad = lamps.radius[lamp_idx]
    target = pos + (rad * dx)[:, None] * t + (rad * dy)[:, None] * b
    direc = target - points
    L = np.linalg.norm(direc, axis=1)
    direc = direc / np.maximum(L, 1e-300)[:, None]
    # Suns: a direction in the cone of half-angle angle/2 (uniform on the disc of tan).
    tan_half = np.tan(0.5 * lamps.angle[lamp_idx])
    sd = w + (tan_half * dx)[:, None] * t + (tan_half * dy)[:, None] * b
    sd /= np.linalg.norm(sd, axis=1, keepdims=True)
    direc = np.where(is_sun[:, None], sd, direc)
    tfar = np.where(is_sun, np.inf, L)
    target = np.where(is_sun[:, None], points + sd * (4 * scene_size), target)
    return target, direc, tfar


def total_power(lamps, scene_area):
    """Emitted power (3,) per lamp kind summed, for the refinement threshold.

    Point/spot: 4 pi I (an upper bound for spots). Sun: E times a quarter of the scene's surface
    area (the mean projected area of a convex body), the power that can reach the scene.
    """
    if len(lamps) == 0:
        return np.zeros(3)
    sun = lamps.kind == LAMP_SUN
    p = np.where(sun[:, None], lamps.intensity * scene_area / 4.0, 4 * np.pi * lamps.intensity)
    return p.sum(axis=0)
