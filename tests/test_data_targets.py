"""Ground-truth normals and occlusion boundaries from depth maps."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_jax._camera import Intrinsics
from fusion_jax.data import boundaries_from_depth, normals_from_depth

K = (200.0, 210.0, 127.5, 95.5)


def plane_depth(n, c, h=192, w=256, k=K):
    """z-depth of the plane n . X = -c seen through pinhole k."""
    fx, fy, cx, cy = k
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    return -c / (rays @ n)


@pytest.mark.parametrize("n", [(0.3, -0.4, -1.0), (-0.6, 0.2, -0.7), (0.0, -0.6, -0.8)])
def test_tilted_plane_normals_match(n):
    n = np.array(n) / np.linalg.norm(n)
    d = plane_depth(n, 2.0)
    assert np.all(d > 0)
    normals, valid = normals_from_depth(d.astype(np.float32), K)
    assert valid.all() and normals.dtype == np.float32
    np.testing.assert_allclose(normals, np.broadcast_to(n, normals.shape), atol=1e-3)


def test_fronto_parallel_wall_faces_camera():
    normals, valid = normals_from_depth(np.full((20, 30), 3.0), Intrinsics(*K))
    assert valid.all()
    np.testing.assert_allclose(normals, np.broadcast_to([0.0, 0.0, -1.0], normals.shape), atol=1e-6)


def test_normals_face_the_camera_and_are_unit():
    rng = np.random.default_rng(0)
    d = 2.0 + 0.1 * rng.random((30, 40))
    normals, valid = normals_from_depth(d, K)
    v, u = np.meshgrid(np.arange(30.0), np.arange(40.0), indexing="ij")
    x = d[..., None] * np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u)], -1)
    assert np.all(np.sum(normals * x, -1)[valid] < 0)
    np.testing.assert_allclose(np.linalg.norm(normals[valid], axis=-1), 1.0, atol=1e-5)


def test_missing_depth_invalidates_and_one_sided_fallback():
    n = np.array([0.3, -0.4, -1.0])
    n /= np.linalg.norm(n)
    d = plane_depth(n, 2.0, 40, 50)
    d[10, 10] = 0.0  # a single hole: neighbours fall back to one-sided differences
    d[20, 20:23] = 0.0
    d[19:22, 30] = 0.0
    normals, valid = normals_from_depth(d, K)
    assert not valid[10, 10] and np.all(normals[10, 10] == 0)
    assert valid[10, 9] and valid[9, 10]
    np.testing.assert_allclose(normals[valid], np.broadcast_to(n, normals[valid].shape), atol=1e-3)
    # Isolated in both directions of an axis: no derivative there.
    d2 = np.full((5, 5), 2.0)
    d2[2, 1] = d2[2, 3] = 0.0
    _, valid2 = normals_from_depth(d2, K)
    assert not valid2[2, 2] and valid2[1, 2]


def test_step_edge_boundaries():
    d = np.full((10, 12), 2.0, np.float32)
    d[:, 6:] = 3.0
    b = boundaries_from_depth(d)
    assert b.dtype == np.float32 and set(np.unique(b)) == {0.0, 1.0}
    expected = np.zeros_like(b)
    expected[:, 5:7] = 1.0  # both sides of the jump
    np.testing.assert_array_equal(b, expected)
    # A smooth ramp (2 % per pixel) is not a boundary at 5 %, but is at 1 %.
    ramp = np.tile(2.0 * 1.02 ** np.arange(12), (10, 1))
    assert boundaries_from_depth(ramp).max() == 0.0
    assert boundaries_from_depth(ramp, rel_threshold=0.01).min() == 1.0


def test_boundaries_need_both_pixels_valid():
    d = np.full((6, 6), 2.0)
    d[2, 2] = 0.0
    assert boundaries_from_depth(d).max() == 0.0
    d[4, :] = 5.0
    b = boundaries_from_depth(d)
    assert b[3].min() == 1.0 and b[4].min() == 1.0 and b[5].min() == 1.0 and b[0].max() == 0.0
