"""The triangle rasterizer against a brute-force per-pixel loop and analytic coverage."""
from __future__ import annotations

import numpy as np
import pytest

from pica_ti.cameras import Camera, look_at
from pica_ti.avatar.raster import ShadedMesh, project, rasterize, shade_meshes


def camera(W=24, H=20, f=30.0):
    R, t = look_at(np.array([0.1, 0.2, 3.0]), np.array([0.0, 0.0, 0.0]))
    K = np.array([[f, 0, W / 2 + 0.3], [0, f, H / 2 - 0.2], [0, 0, 1.0]])
    return Camera(K, R, t, W, H)


def brute(vertices, faces, cam, scale=1):
    """Every pixel against every triangle: inside test and perspective-correct depth."""
    uv, z = project(vertices, cam, scale)
    H, W = cam.height * scale, cam.width * scale
    face = np.full((H, W), -1)
    depth = np.full((H, W), np.inf)
    for py in range(H):
        for px in range(W):
            p = np.array([px + 0.5, py + 0.5])
            for k, (a, b, c) in enumerate(faces):
                A, B, C = uv[a], uv[b], uv[c]
                M = np.array([B - A, C - A]).T
                if abs(np.linalg.det(M)) < 1e-12:
                    continue
                l1, l2 = np.linalg.solve(M, p - A)
                l0 = 1 - l1 - l2
                if min(l0, l1, l2) < -1e-9:
                    continue
                d = 1.0 / (l0 / z[a] + l1 / z[b] + l2 / z[c])
                if d < depth[py, px]:
                    depth[py, px], face[py, px] = d, k
    return face, depth


def test_rasterizer_matches_brute_force_on_random_overlapping_triangles():
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.7, 0.7, (30, 3))
    f = rng.integers(0, 30, (10, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    cam = camera()
    fr = rasterize(v, f, cam)
    face, depth = brute(v, f, cam)
    assert (fr.face >= 0).sum() > 50          # the test sees real coverage
    # identical coverage; where two triangles tie within 1e-12 m either may win
    same = fr.face == face
    assert np.all(same | (np.abs(fr.depth - depth) < 1e-12))
    assert np.allclose(fr.depth[face >= 0], depth[face >= 0], atol=1e-12)
    assert np.isinf(fr.depth[face < 0]).all()
    # barycentrics reproduce the 3D point that projects to the pixel centre at that depth
    hit = np.argwhere(fr.face >= 0)
    for py, px in hit[:40]:
        b = fr.bary[py, px]
        X = b @ v[f[fr.face[py, px]]]
        uv, z = project(X[None], cam)
        assert np.allclose(uv[0], [px + 0.5, py + 0.5], atol=1e-9)
        assert z[0] == pytest.approx(fr.depth[py, px], abs=1e-12)


def test_square_facing_the_camera_covers_its_projected_area():
    W = H = 40
    K = np.array([[50.0, 0, 20], [0, 50.0, 20], [0, 0, 1]])
    cam = Camera(K, np.eye(3), np.zeros(3), W, H)
    s = 0.4  # a 0.8 m square at z = 2 m spans 20 px; pixel centres make it exactly 20 x 20
    v = np.array([[-s, -s, 2.0], [s, -s, 2.0], [s, s, 2.0], [-s, s, 2.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    rgb, mask, label = shade_meshes([ShadedMesh(v, f, v, 1, 1)], cam, supersample=2)
    assert mask.sum() == pytest.approx(400.0, abs=1e-9)
    assert np.array_equal(mask, label)
    assert (rgb[mask == 0] == 0).all() and (rgb[mask == 1] > 0).all()
    fr = rasterize(v, f, cam)
    assert np.allclose(fr.depth[fr.face >= 0], 2.0)
