"""The CPU depth renderer against analytic depth: a box, a tilted plane, a sphere; pixel-centre convention."""
import numpy as np
import pytest
import trimesh

from matting_render.depth_render import DepthRenderer, render_depth


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


def test_box_front_face_exact_pixels_and_depth():
    # Box edges project to half-integer u, v (pixel edges): exactly columns 46..54 and rows 37..43 are covered.
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    box = trimesh.creation.box(extents=[90, 70, 20])
    d = render_depth(box, np.eye(3), [0, 0, 1000], K, 100, 80)
    expect = np.zeros((80, 100), bool)
    expect[37:44, 46:55] = True
    assert np.array_equal(d > 0, expect)
    assert np.all(d[expect] == pytest.approx(990.0, abs=1e-9))


def test_pixel_centre_convention_integer_centres():
    # A tiny triangle around u = 10.0, v = 7.0 covers exactly pixel (row 7, column 10): centres are integers.
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    z = 100.0
    verts = np.array([[9.8, 6.8], [10.3, 6.8], [9.8, 7.3]])
    pts = np.column_stack([verts * z / 100.0, np.full(3, z)])
    d = render_depth((pts, [[0, 1, 2]]), np.eye(3), np.zeros(3), K, 20, 12)
    assert list(zip(*np.nonzero(d))) == [(7, 10)]
    assert d[7, 10] == pytest.approx(z)


def test_tilted_plane_matches_ray_plane_depth():
    K = np.array([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]])
    W, H = 128, 96
    plane = trimesh.Trimesh(vertices=[[-60, -60, 0], [60, -60, 0], [60, 60, 0], [-60, 60, 0]],
                            faces=[[0, 1, 2], [0, 2, 3]])
    R, t = rot_x(np.radians(35)), np.array([5.0, -3.0, 400.0])
    d = render_depth(plane, R, t, K, W, H)
    n, c = R[:, 2], t                                       # plane normal and a point on it, camera frame
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    z = (n @ c) / (rays @ n)                                # z-depth where the pixel's ray meets the plane
    X = rays * z[..., None]
    local = (X - t) @ R                                     # back to the plane's own frame
    inside = (np.abs(local[..., 0]) < 60 - 1e-6) & (np.abs(local[..., 1]) < 60 - 1e-6)
    edge = (np.abs(np.abs(local[..., 0]) - 60) < 1e-6) | (np.abs(np.abs(local[..., 1]) - 60) < 1e-6)
    cov = d > 0
    assert np.array_equal(cov[~edge], inside[~edge])
    np.testing.assert_allclose(d[inside], z[inside], rtol=1e-10)


def test_sphere_matches_analytic_depth():
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    W, H, r = 160, 120, 40.0
    c = np.array([4.0, -2.0, 500.0])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    d = render_depth(sphere, np.eye(3), c, K, W, H)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    a = np.sum(rays * rays, -1)
    b = rays @ c
    disc = b**2 - a * (c @ c - r**2)
    hit = disc > 0
    z = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0))) / a, 0)   # nearest hit, as z (rays have z = 1)
    # Interior pixels (the ray's closest approach well inside the sphere): a tessellation error only.
    interior = disc > a * (0.9 * r) ** 2
    assert np.abs(d[interior] - z[interior]).max() < 0.05
    assert np.all(d[interior] >= z[interior] - 1e-9)            # the inscribed mesh lies inside the sphere
    # Silhouette: the inscribed mesh covers every interior pixel and nothing outside the true sphere.
    assert (d > 0)[interior].all()
    assert not (d > 0)[~hit].any()


def test_zbuffer_nearest_wins_and_winding_does_not_matter():
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])
    near = trimesh.creation.box(extents=[20, 20, 20])
    far = trimesh.creation.box(extents=[60, 60, 20])
    far.apply_translation([0, 0, 100])
    both = trimesh.util.concatenate([far, near])
    d = render_depth(both, np.eye(3), [0, 0, 300], K, 64, 64)
    assert d[31, 31] == pytest.approx(290.0)          # the near box's front face
    assert d[31, 26] == pytest.approx(390.0)          # only the far box there
    flipped = (both.vertices, both.faces[:, ::-1])
    np.testing.assert_allclose(render_depth(flipped, np.eye(3), [0, 0, 300], K, 64, 64), d, rtol=1e-12, atol=0)


def test_behind_camera_renders_nothing_and_renderer_by_id():
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])
    box = trimesh.creation.box(extents=[20, 20, 20])
    assert not render_depth(box, np.eye(3), [0, 0, -300], K, 64, 64).any()
    ren = DepthRenderer({3: box}, 64, 64)
    expect = render_depth(box, np.eye(3), [0, 0, 300], K, 64, 64)
    assert np.array_equal(ren.render(3, np.eye(3), [0, 0, 300], K), expect)
