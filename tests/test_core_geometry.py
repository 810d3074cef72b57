"""Bins and camera geometry: round trips and identities."""

import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from _scenes import look_pose

import fusion_jax as fj


def test_bins_are_log_uniform_with_geometric_midpoints():
    cfg = fj.FusionConfig()
    e = np.asarray(fj.bin_edges(cfg))
    assert e.shape == (65,)
    np.testing.assert_allclose([e[0], e[-1]], [0.1, 12.0], rtol=1e-5)
    ratios = e[1:] / e[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-4)
    mid = np.asarray(fj.bin_depths(cfg))
    np.testing.assert_allclose(mid, np.sqrt(e[1:] * e[:-1]), rtol=1e-5)
    # Every midpoint falls in its own bin; depths outside the range clip to the end bins.
    np.testing.assert_array_equal(np.asarray(fj.depth_to_bin(jnp.asarray(mid), cfg)), np.arange(64))
    assert int(fj.depth_to_bin(0.01, cfg)) == 0 and int(fj.depth_to_bin(50.0, cfg)) == 63


@pytest.mark.parametrize("shape", [(4, 5), (16, 12), (192, 256)])
def test_backproject_project_round_trip(shape):
    h, w = shape
    k = fj.Intrinsics(0.8 * w, 0.8 * w, (w - 1) / 2 + 0.3, (h - 1) / 2 - 0.2)
    depth = jnp.asarray(np.random.default_rng(0).uniform(0.2, 8.0, size=shape), jnp.float32)
    uv, z = k.project(fj.backproject(depth, k))
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    np.testing.assert_allclose(np.asarray(uv[..., 0]), u, atol=2e-3)
    np.testing.assert_allclose(np.asarray(uv[..., 1]), v, atol=2e-3)
    np.testing.assert_allclose(np.asarray(z), np.asarray(depth), rtol=1e-6)


def test_intrinsics_scaling_maps_pixel_centres():
    k = fj.Intrinsics(517.306408, 516.469215, 318.643040, 255.313989)
    s = k.scaled(0.4, 0.4)
    np.testing.assert_allclose(float(s.fx), 517.306408 * 0.4, rtol=1e-6)
    # The centre of the full image maps to the centre of the small one.
    np.testing.assert_allclose(float(k.scaled(0.4, 0.4).cx), (318.643040 + 0.5) * 0.4 - 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(fj.Intrinsics(1, 1, 319.5, 239.5).scaled(0.4, 0.4).cx), 127.5)
    np.testing.assert_allclose(np.asarray(k.matrix())[0], [k.fx, 0, k.cx], rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relative_pose_identities(seed):
    rng = np.random.default_rng(seed)
    a = fj.as_pose(look_pose(rng.normal(size=3), rng.uniform(-30, 30, size=3)))
    b = fj.as_pose(look_pose(rng.normal(size=3), rng.uniform(-30, 30, size=3)))
    np.testing.assert_allclose(np.asarray(fj.relative_pose(a, a).as_matrix()), np.eye(4), atol=1e-5)
    rel = fj.relative_pose(a, b)  # keyframe a -> reference b
    x = jnp.asarray(rng.normal(size=3), jnp.float32)
    # World point seen from a, mapped into b, equals the world point seen from b.
    np.testing.assert_allclose(np.asarray(rel @ x), np.asarray(b.inverse() @ (a @ x)), atol=1e-5)
    inv = fj.relative_pose(b, a)
    np.testing.assert_allclose(np.asarray((rel @ inv).as_matrix()), np.eye(4), atol=1e-5)
    assert isinstance(rel, jaxlie.SE3)
