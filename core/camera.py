"""The camera model: film positions to world rays and back, and stratified film samples.

A :class:`core.scene.Camera` is a pinhole (``'PERSP'``) or orthographic (``'ORTHO'``) camera in
Blender's convention (looking along its -Z, +Y up). Film position (u, v) in [0, 1]^2 runs right
and down from the top-left corner of the image. The renderer (:mod:`core.render`) traces these
rays for coverage and projects polygons onto the film for exact pixel shares; view importance
(:mod:`core.importance`) traces them to measure what the image sees.
"""
from __future__ import annotations

import numpy as np

from .sampling import keyed_uniform


def camera_frame(camera):
    """The camera's rotation (3, 3), columns its unit X (right), Y (up) and Z (backwards)
    axes in world space, and its position (3,): ``matrix_world`` without scale."""
    M = np.asarray(camera.matrix_world, np.float64)
    R = M[:3, :3]
    R = R / np.linalg.norm(R, axis=0, keepdims=True)
    return R, M[:3, 3].copy()


def camera_rays(camera, u, v):
    """World-space rays for film positions u, v in [0, 1] (u right, v down from the top row).

    Returns origins (N, 3) and unit directions (N, 3).
    """
    x = (2 * u - 1) * camera.half_width + camera.shift_x
    y = (1 - 2 * v) * camera.half_height + camera.shift_y
    R, eye = camera_frame(camera)
    if camera.kind == "ORTHO":
        local_o = np.stack([x, y, np.zeros_like(x)], axis=1)
        o = local_o @ R.T + eye
        d = np.broadcast_to(-R[:, 2], o.shape).copy()
        o = o + d * camera.clip_start
    else:
        local_d = np.stack([x, y, -np.ones_like(x)], axis=1)
        d = local_d @ R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(eye, d.shape).copy()
    return o, d


def project(camera, points):
    """Film positions of world points: (U, V) in pixels (U right, V down) and ``in_front`` (bool).

    The inverse of :func:`camera_rays` (times the image size). ``in_front`` is False for points
    behind a perspective camera's near plane, whose projection is meaningless.
    """
    R, eye = camera_frame(camera)
    pc = (np.asarray(points, np.float64) - eye) @ R
    if camera.kind == "ORTHO":
        x, y = pc[..., 0], pc[..., 1]
        front = np.ones(pc.shape[:-1], bool)
    else:
        depth = -pc[..., 2]
        front = depth > max(float(camera.clip_start), 0.0) * 0.5
        dd = np.where(front, depth, 1.0)
        x, y = pc[..., 0] / dd, pc[..., 1] / dd
    u = ((x - camera.shift_x) / camera.half_width + 1) * 0.5
    v = (1 - (y - camera.shift_y) / camera.half_height) * 0.5
    return u * camera.width, v * camera.height, front


def pixel_samples(width, height, spp, key, pixels=None):
    """Stratified film samples: u, v (P*spp,) and the pixel index of each sample.

    ``pixels`` restricts sampling to those pixel indices (default: all). Samples are a jittered
    k x k grid (k = ceil(sqrt(spp))), of which the first spp strata are used. Samples of a pixel
    are contiguous. ``key`` (seed, stream): the jitter of sample j of pixel p is
    :func:`core.sampling.keyed_uniform` of (p, j, coordinate), so a pixel's samples are the same
    whichever pixels are sampled with it.
    """
    k = int(np.ceil(np.sqrt(spp)))
    if pixels is None:
        pixels = np.arange(width * height)
    pix = np.repeat(np.asarray(pixels, np.int64), spp)
    j = np.tile(np.arange(spp), len(pixels))
    jit = keyed_uniform(key[0], key[1], 2 * (pix * spp + j)[:, None] + np.arange(2)[None])
    jit = jit.reshape(-1, 2)
    sx = (j % k + jit[:, 0]) / k
    sy = (j // k % k + jit[:, 1]) / k
    px = pix % width
    py = pix // width
    return (px + sx) / width, (py + sy) / height, pix
