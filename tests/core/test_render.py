"""The renderer (issue 5): camera geometry, exact pixel coverage, sky, back faces, textures, no
seams, pixel subsets and statistics. Small images; tolerances are stated where they are used."""
import numpy as np
import pytest

from core import camera, render, solver
from core.scene import LAMP_POINT, Camera, Lamps, Scene, Sky
from core.settings import LocalPassSettings, SolverSettings
from tools import scenes

FAST = SolverSettings(refine_tolerance=1e-3, min_element_area=1e-3)


def ortho_down(W=20, H=20, half=1.0, z=5.0):
    """An orthographic camera at height z looking down -Z (+Y up in the image)."""
    m = np.eye(4); m[2, 3] = z
    return Camera(kind="ORTHO", matrix_world=m, width=W, height=H, half_width=half, half_height=half)


def rect(x0, x1, y0, y1, z, up=True):
    q = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return q if up else q[[0, 3, 2, 1]]


def pixel_overlap(cam, x0, x1, y0, y1):
    """Exact share of each pixel (H, W) covered by the axis-aligned world rectangle."""
    W, H = cam.width, cam.height
    px = np.arange(W); py = np.arange(H)
    # pixel column px spans x in [-hw + 2 hw px / W, ...]; row py spans y from the top down.
    xl = -cam.half_width + 2 * cam.half_width * px / W
    xr = xl + 2 * cam.half_width / W
    yt = cam.half_height - 2 * cam.half_height * py / H
    yb = yt - 2 * cam.half_height / H
    ox = np.clip(np.minimum(xr, x1) - np.maximum(xl, x0), 0, None) / (xr - xl)
    oy = np.clip(np.minimum(yt, y1) - np.maximum(yb, y0), 0, None) / (yt - yb)
    return oy[:, None] * ox[None, :]


# ------------------------------------------------------------------------------ geometry
def test_clip_square_area_and_centroid_against_dense_sampling():
    """render._clip_square (exact share and centroid of a pixel covered by a projected convex
    polygon) on 400 random triangles and quads of both windings: covering the pixel, inside it,
    crossing it, missing it; against 400 x 400 point samples of the pixel (area within 3e-3 of
    a pixel, centroid within 1.5e-2 px where the area is above 0.05), in blocks smaller and
    larger than CLIP_BLOCK."""
    rng = np.random.default_rng(9)
    G = 400
    px = rng.integers(0, 50, G).astype(float)
    py = rng.integers(0, 50, G).astype(float)
    scale = 10.0 ** rng.uniform(-1.3, 1.0, G)            # 0.05 to 10 px
    c = np.stack([px, py], 1) + 0.5 + rng.uniform(-0.8, 0.8, (G, 2)) * np.maximum(scale, 1)[:, None]
    ang = np.sort(rng.uniform(0, 2 * np.pi, (G, 4)), axis=1)
    nv = np.where(rng.random(G) < 0.3, 3, 4)
    ang[nv == 3, 3] = ang[nv == 3, 2]                     # triangles repeat vertex 2
    U = c[:, :1] + scale[:, None] * np.cos(ang)
    V = c[:, 1:] + scale[:, None] * np.sin(ang)
    flip = rng.random(G) < 0.5                            # both windings
    U[flip], V[flip] = U[flip][:, ::-1], V[flip][:, ::-1]
    old = render.CLIP_BLOCK
    try:
        for block in (old, 64):
            render.CLIP_BLOCK = block
            area, cen = render._clip_square(px, py, U, V, nv)
            g = (np.arange(400) + 0.5) / 400
            gx, gy = np.meshgrid(g, g)
            for i in range(G):
                x, y = px[i] + gx.ravel(), py[i] + gy.ravel()
                inside = np.ones(len(x), bool)
                u, v = U[i], V[i]
                orient = np.sign(0.5 * np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v))
                for k in range(4):
                    ex, ey = u[(k + 1) % 4] - u[k], v[(k + 1) % 4] - v[k]
                    if ex == 0 and ey == 0:
                        continue
                    inside &= orient * (ex * (y - v[k]) - ey * (x - u[k])) >= 0
                a = inside.mean()
                assert abs(area[i] - a) < 3e-3, (i, block, area[i], a)
                if a > 0.05:
                    assert abs(cen[i, 0] - x[inside].mean()) < 1.5e-2, (i, block)
                    assert abs(cen[i, 1] - y[inside].mean()) < 1.5e-2, (i, block)
    finally:
        render.CLIP_BLOCK = old
    assert ((area > 0.999) & (area < 1.001)).sum() >= 15    # covering
    assert ((area > 0) & (area < 0.05)).sum() >= 50         # small ones, inside or crossing
    assert ((area > 0.05) & (area < 0.999)).sum() >= 50     # crossing
    assert (area == 0).sum() >= 50                          # missing


@pytest.mark.parametrize("kind", ["PERSP", "ORTHO"])
def test_project_inverts_camera_rays(kind):
    cam = Camera(kind=kind, matrix_world=scenes.look_at([1.0, -2.0, 0.7], [0.1, 0.3, 0.2]),
                 width=37, height=23, half_width=0.4, half_height=0.25, shift_x=0.03,
                 shift_y=-0.02)
    rng = np.random.default_rng(0)
    u, v = rng.random(50), rng.random(50)
    o, d = camera.camera_rays(cam, u, v)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    p = o + d * rng.uniform(0.5, 4.0, 50)[:, None]
    U, V, front = camera.project(cam, p)
    assert front.all()
    np.testing.assert_allclose(U, u * cam.width, atol=1e-9)
    np.testing.assert_allclose(V, v * cam.height, atol=1e-9)


# ------------------------------------------------------------------------------ coverage
def test_edge_pixels_get_the_exact_coverage_of_an_emitter_and_the_sky_the_rest():
    """An emitting rectangle with edges at fractional pixel positions under a constant sky, seen
    from above: every pixel is coverage x E / pi + (1 - coverage) x L to 1e-9 relative (exact
    clipping of the projected rectangle; samples only decide what is seen)."""
    cam = ortho_down()
    E, L = 10.0, 0.3
    x0, x1, y0, y1 = -0.53, 0.417, -0.271, 0.663
    sc = Scene.from_polygons(rect(x0, x1, y0, y1, 0.0)[None], reflectance=0.0, emission=E,
                             sky=Sky(np.full(3, L)))
    sol = solver.solve(sc, FAST)
    img, st = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4))
    cov = pixel_overlap(cam, x0, x1, y0, y1)
    expected = cov * E / np.pi + (1 - cov) * L
    np.testing.assert_allclose(img[..., 0], expected, rtol=1e-6)
    assert st["edge_pixels"] > 0 and st["exact_coverage_groups"] > 0


@pytest.mark.parametrize("seed", range(12))
def test_a_thin_emitter_strip_between_two_plates_keeps_its_exact_share(seed):
    """A vertical emitting strip 1/6 of a pixel wide between two black plates, under no sky:
    a pixel's own 16 edge samples all miss it 5 % of the time, so its pixels must also find it
    among their neighbours' keys -- including keys that were neither the smallest nor the
    largest a neighbour saw (with only those two, the strip, between the plates' keys, was lost
    and its pixel came out black: 6 of these 12 seeds failed). Every pixel is its exact share
    x E / pi (1e-6 relative). A strip so thin that no sample of the neighbourhood hits it is
    still lost (candidates come from samples, not from the mesh's adjacency)."""
    cam = ortho_down(W=10, H=10)
    E = 10.0
    px = 2.0 / 10                                    # pixel size in world units
    xs = -0.5 * px + 0.37 * px                       # inside pixel column 4
    w = px / 6
    parts = [rect(-1.0, xs, -1.0, 1.0, 0.0), rect(xs, xs + w, -1.0, 1.0, 0.0),
             rect(xs + w, 1.0, -1.0, 1.0, 0.0)]
    sc = Scene.from_polygons(np.stack(parts), reflectance=0.0, emission=[0.0, E, 0.0])
    sol = solver.solve(sc, FAST)
    img, _ = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4,
                                                             seed=seed))
    cov = pixel_overlap(cam, xs, xs + w, -1.0, 1.0)
    np.testing.assert_allclose(img[..., 0], cov * E / np.pi, rtol=1e-6, atol=1e-12)


def test_an_occluding_emitter_in_front_takes_its_exact_area_from_the_one_behind():
    """Two emitting rectangles overlapping on the film, the brighter one nearer the camera: the
    near one's share is exact, the far one gets the rest of its own projection."""
    cam = ortho_down(W=16, H=16)
    a = (-0.61, 0.23, -0.47, 0.38)                    # far, z = 0
    b = (-0.12, 0.71, -0.09, 0.52)                    # near, z = 0.5
    sc = Scene.from_polygons(np.stack([rect(*a, 0.0), rect(*b, 0.5)]), reflectance=0.0,
                             emission=np.array([[2.0] * 3, [20.0] * 3]))
    sol = solver.solve(sc, FAST)
    img, _ = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4))
    ca = pixel_overlap(cam, *a)
    cb = pixel_overlap(cam, *b)
    ab = pixel_overlap(cam, max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3]))
    expected = (cb * 20.0 + (ca - ab) * 2.0) / np.pi
    # Exact where at most one group of a pixel is not exact (the occluded far rectangle, or the
    # world): here everywhere but the pixels holding the far rectangle's partly covered edge
    # and the world, whose remainder is shared by 64 stratified samples (within 2 %).
    err = np.abs(img[..., 0] - expected)
    assert np.mean(err <= 1e-6 * expected.max()) > 0.97
    assert err.max() <= 0.02 * 20.0 / np.pi


def test_a_rotated_emitter_edge_against_fine_supersampling():
    cam = ortho_down(W=12, H=12)
    c, r, ang = np.array([0.07, -0.04]), 0.61, 0.37
    corners = [c + r * np.array([np.cos(ang + k * np.pi / 2), np.sin(ang + k * np.pi / 2)])
               for k in range(4)]
    q = np.array([[p[0], p[1], 0.0] for p in corners])
    sc = Scene.from_polygons(q[None], reflectance=0.0, emission=5.0)
    sol = solver.solve(sc, FAST)
    img, _ = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4))
    # 300 x 300 regular sub-samples per pixel: coverage error below ~1 / 300 of an edge pixel.
    k = 300
    g = (np.arange(k) + 0.5) / k
    W, H = cam.width, cam.height
    cov = np.zeros((H, W))
    a2 = ang + np.pi / 4                      # the square's sides are at 45 deg to its spokes
    R = np.array([[np.cos(a2), np.sin(a2)], [-np.sin(a2), np.cos(a2)]])
    half = r / np.sqrt(2)
    for py in range(H):
        for px in range(W):
            xs = -1 + 2 * (px + g) / W
            ys = 1 - 2 * (py + g) / H
            X, Y = np.meshgrid(xs, ys)
            loc = (np.stack([X.ravel(), Y.ravel()], 1) - c) @ R.T
            cov[py, px] = np.mean((np.abs(loc) <= half).all(axis=1))
    np.testing.assert_allclose(img[..., 0], cov * 5.0 / np.pi, atol=5e-3 * 5.0 / np.pi)


# ------------------------------------------------------------------------------ sides
@pytest.mark.parametrize("two_sided", [False, True])
def test_back_faces_dark_when_one_sided_lit_when_two_sided(two_sided):
    """A plate facing down (away from the camera above it), a point lamp between the camera and
    the plate: its top is a back face. One-sided: not modelled, black. Two-sided: the twin side
    is lit, radiance rho I cos / (pi d^2) at each interior pixel's centre."""
    cam = ortho_down(W=10, H=10, half=0.5)
    rho, I = 0.6, 2.0
    lamp = Lamps().add(LAMP_POINT, position=(0.1, 0.0, 1.0), intensity=(I, I, I))
    sc = Scene.from_polygons(rect(-1, 1, -1, 1, 0.0, up=False)[None], reflectance=rho,
                             two_sided=two_sided, lamps=lamp)
    sol = solver.solve(sc, FAST)
    img, st = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4))
    if not two_sided:
        assert np.all(img == 0) and st["dark_backface_groups"] == 100
        return
    px = (np.arange(10) + 0.5) / 10
    X = -0.5 + px; Y = 0.5 - px
    XX, YY = np.meshgrid(X, Y)
    d2 = (XX - 0.1) ** 2 + YY ** 2 + 1.0
    expected = rho * I * (1.0 / np.sqrt(d2)) / d2 / np.pi
    np.testing.assert_allclose(img[..., 0], expected, rtol=1e-6)     # float32 image


# ------------------------------------------------------------------------------ images
@pytest.fixture(scope="module")
def cornell_small():
    sc = scenes.cornell_box(48, 48)
    return sc, solver.solve(sc, FAST)


def test_no_seams_at_polygon_edges():
    """Inside a closed box whose ceiling emits (no occluder, so method B's visibility is exact and
    its image smooth), looking into a corner where walls of different colours, the floor and the
    bright ceiling meet: no pixel is a local extreme of its 3 x 3 neighbourhood by more than 3 %
    -- a seam (a missed coverage share, a black or bright line along an edge, a wrong value at
    points on the shared edge of perpendicular walls) would be tens of %."""
    q = scenes.box_faces([0, 0, 0], [1, 1, 1], inward=True)
    c = q.mean(axis=1)
    rho = np.where((np.abs(c[:, 0]) < 1e-9)[:, None], [0.7, 0.2, 0.2],
                   np.where((np.abs(c[:, 1]) < 1e-9)[:, None], [0.2, 0.6, 0.2], [0.6, 0.6, 0.6]))
    em = np.where(np.isclose(c[:, 2], 1.0), 5.0, 0.0)
    cam = Camera(kind="PERSP", matrix_world=scenes.look_at([0.85, 0.8, 0.45], [0.0, 0.0, 0.55]),
                 width=48, height=48, half_width=0.6, half_height=0.6)
    sc = Scene.from_polygons(q, reflectance=rho, emission=em, camera=cam)
    sol = solver.solve(sc, SolverSettings(refine_tolerance=2e-4, min_element_area=1e-3))
    img, st = render.render_image(sol, cam, LocalPassSettings(method="B"))
    assert st["edge_pixels"] > 100
    lum = img.astype(np.float64).mean(axis=2)
    assert np.all(np.isfinite(lum))
    H, W = lum.shape
    pad = np.pad(lum, 1, mode="edge")
    neigh = np.stack([pad[1 + dy:H + 1 + dy, 1 + dx:W + 1 + dx]
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    hi, lo = neigh.max(axis=0), neigh.min(axis=0)
    floor = 1e-3 * lum.mean()
    assert np.all(lum <= hi * 1.03 + floor), np.argwhere(lum > hi * 1.03 + floor)
    assert np.all(lum >= lo * 0.97 - floor), np.argwhere(lum < lo * 0.97 - floor)


def test_uncertainty_draws_are_rays_per_pixel_not_per_group(cornell_small, monkeypatch):
    """F under the uncertainty allocation: an edge pixel's groups share the pixel's budget by
    coverage, so the image draws at most 16 times per pixel (measured 13.5: groups with nothing
    to sample draw once, outside the budget) although it has more groups than pixels; with the
    groups drawing as whole pixels (PIXEL_WEIGHTED_DRAWS off) it draws more than 16 per pixel
    (measured 16.4) and at least 10 % more in all (measured 22 %), for the same estimate (image
    means within 1 %)."""
    sc, sol = cornell_small
    s = LocalPassSettings(method="F", rays=16, ray_allocation="uncertainty")
    img, st = render.render_image(sol, sc.camera, s)
    assert st["shading_points"] > 1.05 * st["pixels_shaded"]
    assert st["draws"] <= 16 * st["pixels_shaded"]
    monkeypatch.setattr(render, "PIXEL_WEIGHTED_DRAWS", False)
    img2, st2 = render.render_image(sol, sc.camera, s)
    assert st2["draws"] > 16 * st2["pixels_shaded"]
    assert st2["draws"] > 1.1 * st["draws"]
    assert img.mean() == pytest.approx(img2.mean(), rel=0.01)


def test_pixel_subset_matches_the_full_image_and_statistics(cornell_small):
    sc, sol = cornell_small
    s = LocalPassSettings(method="F", rays=4)
    full, st = render.render_image(sol, sc.camera, s)
    mask = np.zeros((48, 48), bool); mask[10:30, 5:25] = True
    part, st2 = render.render_image(sol, sc.camera, s, pixels=mask)
    assert np.all(part[~mask] == 0)
    assert st2["pixels_shaded"] == mask.sum() and st2["shading_points"] < st["shading_points"]
    # Method B is deterministic: the subset's pixels equal the full image's where no edge
    # resampling is involved (edge pixels draw other random samples), to the form-factor fits'
    # tolerance (1e-3; which links are fitted depends on how many points a call has per leaf).
    b_full, _ = render.render_image(sol, sc.camera, LocalPassSettings(method="B"))
    b_part, _ = render.render_image(sol, sc.camera, LocalPassSettings(method="B"), pixels=mask)
    same = np.isclose(b_part, b_full, rtol=2e-3).all(axis=2) & mask
    assert same.sum() > 0.8 * mask.sum()
    for k in ("seconds_camera", "seconds_edges", "seconds_shade", "seconds", "camera_rays",
              "shading_points", "edge_pixels", "shadow_rays_per_pixel", "links_per_pixel",
              "method", "width", "height", "shadow_rays"):
        assert k in st
    assert st["shadow_rays_per_pixel"] == pytest.approx(st["shadow_rays"] / 48 ** 2)
    # F casts at most 4 rays per shading point through its links, the hidden pairs' draws
    # (core.local_pass.hidden) at most as many; edge pixels hold several shading points.
    assert 0 < st["shadow_rays"] - st["hidden_rays"] <= 4 * st["shading_points"]
    assert 0 < st["hidden_rays"] <= 4 * st["shading_points"]
    assert st["shading_points"] > 48 * 48
    assert full.dtype == np.float32 and full.shape == (48, 48, 3)


def test_textured_floor_follows_the_texture():
    """A checkerboard (8 x 8 texels, reflectance 0.2 / 0.8) on a floor lit by a lamp, seen from
    above: at interior pixels of texels, pixel / texel reflectance is smooth (the irradiance),
    i.e. B = E + rho(x) H with rho at the point."""
    cam = ortho_down(W=32, H=32, half=1.0)
    tex = np.where((np.add.outer(np.arange(8), np.arange(8)) % 2)[..., None] == 0, 0.8, 0.2)
    tex = np.repeat(tex, 3, axis=2).astype(np.float64)
    lamp = Lamps().add(LAMP_POINT, position=(0.2, 0.1, 2.0), intensity=(5.0, 5.0, 5.0))
    sc = Scene.from_polygons(rect(-1, 1, -1, 1, 0.0)[None], reflectance=0.5, lamps=lamp)
    sc.material_texture = [tex]
    sc.poly_uv = np.array([[[0, 0], [1, 0], [1, 1], [0, 1]]], float)
    sol = solver.solve(sc, FAST)
    img, _ = render.render_image(sol, cam, LocalPassSettings(method="B", samples_per_pixel=4))
    lum = img.astype(np.float64).mean(axis=2)
    # uv = ((x + 1) / 2, (y + 1) / 2) and texture row 0 is v = 1 (the image's top): texel edges
    # fall on pixel edges, 4 pixels per texel, so pixel (py, px) sees texel (py // 4, px // 4).
    idx = np.arange(32) // 4
    rho = tex[idx[:, None], idx[None, :], 0]
    Hh = lum / rho
    # the irradiance is smooth (a lamp 2 m away): neighbouring pixels within 5 %
    assert np.all(np.abs(Hh[:, 1:] / Hh[:, :-1] - 1) < 0.05)
    assert np.all(np.abs(Hh[1:] / Hh[:-1] - 1) < 0.05)
    # ... while the image itself jumps by the checker's contrast (4) across texel edges
    jump = lum[:, 4::4] / lum[:, 3:-1:4]
    assert np.all((np.abs(jump - 4) < 0.3) | (np.abs(jump - 0.25) < 0.02))


def test_smooth_vertex_normals_remove_the_crease_of_a_folded_floor():
    """Two quads folded by 20 degrees along x = 0, lit by a lamp off to one side. Flat shading
    jumps across the fold (different normals); with ``poly_vertex_normals`` (the averaged normal
    on the fold, the faces' own at the far edges) the jump nearly vanishes, and the image away
    from the fold is unchanged where the interpolated normal is the face's."""
    a = np.radians(10.0)
    z = np.tan(a)
    left = np.array([[-1, -1, z], [0, -1, 0], [0, 1, 0], [-1, 1, z]], float)
    right = np.array([[0, -1, 0], [1, -1, z], [1, 1, z], [0, 1, 0]], float)
    lamp = Lamps().add(LAMP_POINT, position=(0.6, 0.0, 1.0), intensity=(4.0, 4.0, 4.0))
    sc = Scene.from_polygons(np.stack([left, right]), reflectance=0.5, lamps=lamp)
    sol = solver.solve(sc, FAST)
    cam = ortho_down(W=40, H=8, half=1.0)
    cam.half_height = 0.2
    flat, _ = render.render_image(sol, cam, LocalPassSettings(method="B"))
    nrm, _ = sc.poly_normals_areas()
    up = np.array([0.0, 0, 1])
    vn = np.zeros((2, 4, 3))
    vn[0] = [nrm[0], up, up, nrm[0]]           # left quad: its own normal at x = -1, up at x = 0
    vn[1] = [up, nrm[1], nrm[1], up]
    sc.poly_vertex_normals = vn
    smooth, _ = render.render_image(sol, cam, LocalPassSettings(method="B"))
    row_f = flat[4, :, 0].astype(np.float64)
    row_s = smooth[4, :, 0].astype(np.float64)
    assert np.all(np.isfinite(row_s)) and np.all(row_s > 0)
    # the step across the fold against the steps beside it (the light's own gradient)
    def kink(r):
        return abs((r[20] - r[19]) - 0.5 * ((r[19] - r[18]) + (r[21] - r[20])))
    assert kink(row_f) > 0.1 * row_f[19]
    assert kink(row_s) < 0.1 * kink(row_f), (kink(row_s), kink(row_f))


def test_poly_vertex_normals_is_a_scene_field_saved_concatenated_and_validated(tmp_path):
    """``Scene.poly_vertex_normals`` (the shading normals the test above sets): None by default,
    saved and loaded exactly, absent from files written without it, filled with the face normal
    for scenes without it in ``concat``, checked by ``validate`` and left out of the solution's
    content hash (shading normals do not change the global solution)."""
    from core.scene import SceneError
    lamp = Lamps().add(LAMP_POINT, position=(0, 0, 2))
    tilted = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.5], [0, 1, 0.5]], float)
    a = Scene.from_polygons(np.stack([rect(0, 1, 0, 1, 0), tilted]), lamps=lamp)
    assert a.poly_vertex_normals is None
    b = Scene.from_polygons(np.stack([rect(2, 3, 0, 1, 0)]), lamps=lamp)
    h0 = a.content_hash()
    rng = np.random.default_rng(3)
    vn = rng.normal(size=(2, 4, 3))
    vn[..., 2] = np.abs(vn[..., 2]) + 0.1
    vn /= np.linalg.norm(vn, axis=2, keepdims=True)
    a.poly_vertex_normals = vn
    a.validate()
    assert a.content_hash() == h0
    a.save(tmp_path / "a.npz")
    t = Scene.load(tmp_path / "a.npz")
    assert t.poly_vertex_normals.dtype == np.float64
    np.testing.assert_array_equal(t.poly_vertex_normals, vn)
    b.save(tmp_path / "b.npz")                  # written without normals (as older files)
    assert Scene.load(tmp_path / "b.npz").poly_vertex_normals is None
    # concat: b's polygon shades flat, its own normal (0, 0, 1) in all four corners
    c = Scene.concat([b, a])
    assert c.poly_vertex_normals.shape == (3, 4, 3)
    np.testing.assert_allclose(c.poly_vertex_normals[0], np.tile([0.0, 0, 1], (4, 1)), atol=1e-15)
    np.testing.assert_array_equal(c.poly_vertex_normals[1:], vn)
    c.validate()
    assert Scene.concat([b, b]).poly_vertex_normals is None
    # the tilted quad's face normal, for the other order
    d = Scene.concat([Scene.from_polygons(tilted[None], lamps=lamp), t])
    np.testing.assert_allclose(d.poly_vertex_normals[0],
                               np.tile(np.array([0, -0.5, 1]) / np.sqrt(1.25), (4, 1)), atol=1e-12)
    # validate: wrong shape, NaN
    a.poly_vertex_normals = vn[:1]
    with pytest.raises(SceneError, match=r"poly_vertex_normals.*\(2, 4, 3\).*\(1, 4, 3\)"):
        a.validate()
    bad = vn.copy()
    bad[1, 2, 0] = np.nan
    a.poly_vertex_normals = bad
    with pytest.raises(SceneError, match="poly_vertex_normals.*NaN"):
        a.validate()


def test_smooth_seams_are_not_edges_but_silhouettes_and_flat_creases_are(monkeypatch):
    """A smooth-shaded sphere's facets meet at smooth seams (shared edge, equal corner normals,
    same material): pixels across them need no exact coverage, so far fewer pixels are edge
    pixels than with flat shading, while the sphere's outline against the floor still is; the
    image changes by well under 1 % (the shading is continuous across a seam); a facet with
    its own corner normals or its own material has no seams; and the seams cached with a
    solution follow the scene's normals when they change (a reused solution)."""
    sph, snv, vn = scenes.uv_sphere(center=(0, 0, 0.6))
    floor = rect(-2, 2, -2, 2, 0.0)[None]
    q = np.concatenate([sph, floor])
    nv = np.r_[snv, 4]
    sc = Scene.from_polygons(q, nverts=nv, reflectance=0.5,
                             lamps=Lamps().add(LAMP_POINT, position=(1.0, 0.5, 2.0), intensity=(20, 20, 20)))
    assert len(render.smooth_seams(sc)) == 0         # flat shading: no two facets coplanar
    nrm, _ = sc.poly_normals_areas()
    corner = np.concatenate([vn, np.repeat(nrm[-1][None, None], 4, 1)])
    sc.poly_vertex_normals = corner
    seams = render.smooth_seams(sc)
    # every edge between two sphere facets: 16 x 8 facets, 2 x 16 x 8 - 16 edges, front and back
    assert len(seams) == 2 * (2 * 16 * 8 - 16)
    sol = solver.solve(sc, FAST)
    cam = ortho_down(W=64, H=64, half=0.6, z=5.0)
    img_s, st_s = render.render_image(sol, cam, LocalPassSettings(method="B"))
    # the same solution with the seams ignored
    with monkeypatch.context() as mp:
        mp.setattr(render, "smooth_seams", lambda scene: np.zeros(0, np.int64))
        sol._smooth_seams = None
        img_n, st_n = render.render_image(sol, cam, LocalPassSettings(method="B"))
    # the outline of the sphere seen from above (~170 px around) stays an edge; the inside
    # facets' seams do not
    assert 150 < st_s["edge_pixels"] < 0.6 * st_n["edge_pixels"], (st_s["edge_pixels"], st_n["edge_pixels"])
    rel = np.abs(img_s.astype(float) - img_n).mean() / img_n.mean()
    assert rel < 0.01, rel
    assert np.all(np.isfinite(img_s)) and img_s.min() >= 0
    # flat normals on the same (cached) solution: the cache follows, every facet edge counts
    sc.poly_vertex_normals = None
    _, st_f = render.render_image(sol, cam, LocalPassSettings(method="B"))
    assert st_f["edge_pixels"] == st_n["edge_pixels"]
    # a facet with its own corner normals (a crease) or its own material has no seams
    sc.poly_vertex_normals = corner.copy()
    sc.poly_vertex_normals[40] = nrm[40]
    assert len(render.smooth_seams(sc)) == len(seams) - 2 * 4
    sc.poly_vertex_normals = corner
    sc.poly_material = np.zeros(len(q), np.int64); sc.poly_material[40] = 1
    assert len(render.smooth_seams(sc)) == len(seams) - 2 * 4


def test_coplanar_flat_polygons_meet_at_seams_shaded_at_the_pixel_centre(monkeypatch):
    """A flat-shaded floor built of two quads that share the edge x = 0.01 (inside a pixel
    column, left of its centre), under a point lamp 5 cm above the edge (a steep gradient): the
    edge is a seam, so no pixel is an edge pixel (with seams ignored a column of them is), and
    every pixel, seam pixels included, equals the one-quad floor's within 0.5 % (method B is
    deterministic; the fits differ). A seam pixel is shaded where its centre lies: with its point
    clamped onto the seam instead, half a pixel off, its column came out 7.7 % too bright. An
    edge with a third polygon on it (a wall standing there) is no seam."""
    lamp = Lamps().add(LAMP_POINT, position=(0.0, 0.0, 0.05), intensity=(1.0, 1.0, 1.0))
    cam = ortho_down(W=32, H=32, half=0.5, z=5.0)
    one = Scene.from_polygons(rect(-2, 2, -2, 2, 0.0)[None], reflectance=0.5, lamps=lamp)
    two = Scene.from_polygons(np.stack([rect(-2, 0.01, -2, 2, 0.0), rect(0.01, 2, -2, 2, 0.0)]),
                              reflectance=0.5, lamps=lamp)
    assert len(render.smooth_seams(two)) == 2              # front and back of the shared edge
    # a wall standing on the shared edge (an edge of three polygons): no seam
    wall = np.array([[0.01, -2, 0.0], [0.01, 2, 0.0], [0.01, 2, 1.0], [0.01, -2, 1.0]])
    three = Scene.from_polygons(np.concatenate([two.poly_vertices, wall[None]]), reflectance=0.5)
    assert len(render.smooth_seams(three)) == 0
    img = {}
    for name, sc in (("one", one), ("two", two)):
        sol = solver.solve(sc, FAST)
        img[name], st = render.render_image(sol, cam, LocalPassSettings(method="B"))
        assert st["edge_pixels"] == 0, name
    rel = np.abs(img["two"].astype(float) - img["one"]) / img["one"]
    assert rel.max() < 0.005, (rel.max(), np.unravel_index(rel.argmax(), rel.shape))
    with monkeypatch.context() as mp:
        mp.setattr(render, "smooth_seams", lambda scene: np.zeros(0, np.int64))
        sol._smooth_seams = None
        _, st = render.render_image(sol, cam, LocalPassSettings(method="B"))
    assert st["edge_pixels"] >= 32


def test_smooth_seams_of_polygons_that_share_no_edge_or_only_a_repeated_vertex():
    """Two separate quads with vertex normals share no edge (no seams, no error); two quads
    whose padded vertex repeats at a shared point share no edge either."""
    a = rect(0, 1, 0, 1, 0.0); b = rect(2, 3, 0, 1, 0.0)
    sc = Scene.from_polygons(np.stack([a, b]), reflectance=0.5)
    sc.poly_vertex_normals = np.tile([0.0, 0.0, 1.0], (2, 4, 1))
    assert len(render.smooth_seams(sc)) == 0
    t1 = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0]], float)      # repeated vertex
    t2 = np.array([[1, 1, 0], [2, 1, 0], [2, 2, 0], [1, 1, 0]], float)
    sc = Scene.from_polygons(np.stack([t1, t2]), nverts=np.array([4, 4]), reflectance=0.5)
    sc.poly_vertex_normals = np.tile([0.0, 0.0, 1.0], (2, 4, 1))
    assert len(render.smooth_seams(sc)) == 0
