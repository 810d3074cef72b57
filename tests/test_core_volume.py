"""Invariants of probability volumes: fusion, photometric likelihood, KDE, occupancy and warping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import Plane, intrinsics_for, look_pose, small_config
from hypothesis import given, settings
from hypothesis import strategies as st

import fusion_jax as fj

CFG = small_config(8, 6, num_bins=16)


def random_volume(seed, shape=(6, 8, 16), sharpness=3.0):
    logits = np.random.default_rng(seed).normal(size=shape) * sharpness
    return jax.nn.softmax(jnp.asarray(logits, jnp.float32), axis=-1)


def assert_valid_volume(p):
    p = np.asarray(p)
    assert np.all(np.isfinite(p)) and np.all(p >= 0)
    np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-5)
    assert np.all(p.max(-1) > 0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.1, 30.0))
def test_fusing_uniform_changes_nothing_and_fusion_commutes(seed, sharpness):
    a = random_volume(seed, sharpness=sharpness)
    b = random_volume(seed + 1, sharpness=sharpness)
    uniform = jnp.full_like(a, 1.0 / a.shape[-1])
    np.testing.assert_allclose(np.asarray(fj.fuse(a, uniform, CFG)), np.asarray(a), atol=1e-6)
    ab, ba = fj.fuse(a, b, CFG), fj.fuse(b, a, CFG)
    np.testing.assert_allclose(np.asarray(ab), np.asarray(ba), atol=1e-7)
    assert_valid_volume(ab)


def test_fusion_of_disjoint_rays_is_never_zero_or_nan():
    a = jnp.zeros((6, 8, 16)).at[..., 0].set(1.0)
    b = jnp.zeros((6, 8, 16)).at[..., 15].set(1.0)
    assert_valid_volume(fj.fuse(a, b, CFG))


def test_photometric_likelihood_neutral_for_invalid():
    rng = np.random.default_rng(0)
    ssd = jnp.asarray(rng.uniform(0, 50, size=(6, 8, 16)), jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(6, 8, 16)) > 0.3)
    valid = valid.at[0, 0].set(False)  # a ray with no valid sample
    logp = fj.photometric_log_likelihood(ssd, valid, CFG)
    p = np.exp(np.asarray(logp))
    assert_valid_volume(p)
    np.testing.assert_allclose(p[0, 0], 1.0 / 16, rtol=1e-5)
    # A lower SSD among valid bins means a higher probability.
    v = np.asarray(valid[1, 1])
    s = np.asarray(ssd[1, 1])
    i, j = np.argmin(np.where(v, s, np.inf)), np.argmax(np.where(v, s, -np.inf))
    assert p[1, 1, i] > p[1, 1, j]


def test_kde_integrates_to_one_and_peaks_at_concentrated_bin():
    cfg = fj.FusionConfig(width=8, height=6)
    p = random_volume(3, shape=(2, 3, 64))
    d = jnp.linspace(-1.0, 14.0, 6001)
    dens = jax.vmap(lambda x: fj.kde_pdf(p, jnp.full((2, 3), x), cfg))(d)
    integral = np.trapezoid(np.asarray(dens), np.asarray(d), axis=0)
    np.testing.assert_allclose(integral, 1.0, atol=1e-3)
    onehot = jnp.zeros((1, 1, 64)).at[0, 0, 40].set(1.0)
    grid = fj.bin_depths(cfg)
    vals = jax.vmap(lambda x: fj.kde_pdf(onehot, jnp.full((1, 1), x), cfg)[0, 0])(grid)
    assert int(jnp.argmax(vals)) == 40


@pytest.mark.parametrize("num_bins", [2, 3, 16, 64])
def test_onehot_distribution_occupancy_round_trip(num_bins):
    # Every one-hot ray at once (ray k has its mass in bin k): exhaustive over k, one compilation per
    # number of bins (a property test drawing num_bins compiled once per draw, 87 s for 30 draws).
    cfg = fj.FusionConfig(width=num_bins, height=2, num_bins=num_bins)
    p = jnp.stack([jnp.eye(num_bins)] * 2)
    occ = np.asarray(fj.distribution_to_occupancy(p))
    # Free before the surface, occupied at it, unknown (1/2) behind it.
    j, k = np.meshgrid(np.arange(num_bins), np.arange(num_bins))  # j: voxel, k: ray's bin
    expected = np.where(j < k, 0.0, np.where(j == k, 1.0, 0.5))
    np.testing.assert_allclose(occ, np.stack([expected] * 2), atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(fj.occupancy_to_distribution(jnp.asarray(occ), cfg)), np.asarray(p), atol=1e-6
    )


def test_occupancy_of_spread_distribution_matches_marginal():
    p = random_volume(5, shape=(3, 4, 16), sharpness=1.0)
    occ = np.asarray(fj.distribution_to_occupancy(p))
    pn = np.asarray(p)
    for k in (0, 5, 15):
        # p(S_k = 1) = sum_j p_j p(S_k | j): 1 for j = k, 1/2 for j < k.
        np.testing.assert_allclose(occ[..., k], pn[..., k] + 0.5 * pn[..., :k].sum(-1), rtol=1e-5)
    back = fj.occupancy_to_distribution(jnp.asarray(occ), CFG)
    assert_valid_volume(back)


def test_identity_warp_reproduces_occupancy_and_volume():
    cfg = small_config(16, 12, num_bins=32)
    k = intrinsics_for(16, 12)
    occ = fj.distribution_to_occupancy(random_volume(7, shape=(12, 16, 32)))
    warped = fj.warp_occupancy(occ, k, fj.as_pose(np.eye(4)), cfg)
    np.testing.assert_allclose(np.asarray(warped), np.asarray(occ), atol=1e-5)
    bins = np.random.default_rng(1).integers(0, 32, size=(12, 16))
    p = jax.nn.one_hot(bins, 32)
    np.testing.assert_allclose(
        np.asarray(fj.warp_distribution(p, k, fj.as_pose(np.eye(4)), cfg)), p, atol=1e-5
    )


def test_warp_of_a_plane_moves_its_depth_consistently():
    """A one-hot volume of a plane at 2 m, seen from a camera 0.3 m closer, peaks at ~1.7 m."""
    cfg = small_config(32, 24)
    k = intrinsics_for(32, 24)
    p = jax.nn.one_hot(jnp.full((24, 32), int(fj.depth_to_bin(2.0, cfg))), 64)
    new_pose = look_pose([0, 0, 0.3])
    old_from_new = fj.relative_pose(fj.as_pose(new_pose), fj.as_pose(np.eye(4)))
    warped = fj.warp_distribution(p, k, old_from_new, cfg)
    assert_valid_volume(warped)
    centre = np.asarray(fj.argmax_depth(warped, cfg))[8:16, 10:22]
    true = float(fj.bin_depths(cfg)[int(fj.depth_to_bin(2.0, cfg))]) - 0.3
    assert np.all(np.abs(centre - true) / true < 0.08)
    # Space outside the old view is unknown: a ray whose voxels are all unknown is near uniform.
    far = fj.warp_occupancy(fj.distribution_to_occupancy(p), k, fj.as_pose(look_pose([50, 0, 0])), cfg)
    np.testing.assert_allclose(np.asarray(far), cfg.unknown_occupancy)


def test_normal_term_zero_on_plane_with_matching_normals():
    k = intrinsics_for(32, 24)
    plane = Plane([0.3, -0.2, -1.0], -2.5)
    _, depth, normals = plane.render(np.eye(4), k, 24, 32)
    rays = k.rays(24, 32)

    def normal_cost(depth, boundaries):
        return fj.NormalRegulariser(jnp.asarray(normals), boundaries, weight=1.0).cost(depth, rays)

    assert float(normal_cost(jnp.asarray(depth), jnp.zeros((24, 32)))) < 1e-9
    bumped = jnp.asarray(depth).at[10, 10].add(0.05)
    assert float(normal_cost(bumped, jnp.zeros((24, 32)))) > 1e-4
    # ... and the boundary mask removes exactly the terms of masked pixels.
    b = jnp.zeros((24, 32)).at[10, 10].set(1.0).at[9, 10].set(1.0).at[10, 9].set(1.0)
    assert float(normal_cost(bumped, b)) < 1e-9


@pytest.mark.parametrize("sharpness", [0.5, 5.0, 50.0])
def test_photometric_update_keeps_volume_valid(sharpness):
    cfg = small_config(32, 24)
    k = intrinsics_for(32, 24)
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.uniform(size=(24, 32, 3)), jnp.float32)
    prior = fj.Prior(random_volume(1, (24, 32, 64), sharpness), jnp.zeros((24, 32, 3)), jnp.zeros((24, 32)))
    state = fj.init_keyframe(img, np.eye(4), prior, cfg)
    # A far pose: most samples land outside the image; a flat image: zero variance.
    for pose, ref in [
        (look_pose([0.05, 0, 0]), img),
        (look_pose([40, 0, 0]), img),
        (np.eye(4), img * 0 + 0.5),
    ]:
        state = fj.add_frame(state, ref, pose, k, cfg)
        assert_valid_volume(state.probabilities)
    assert int(state.frames_fused) == 3


@pytest.mark.parametrize("calibrated", [False, True])
def test_add_frame_is_frame_log_likelihood_then_fuse_frame(calibrated):
    """add_frame = fuse_frame(frame_log_likelihood(...)): one likelihood can serve several volumes of a
    keyframe (eval's ablations), and the split reproduces the fused volume and the frame count."""
    cfg = small_config(32, 24)
    k = intrinsics_for(32, 24)
    rng = np.random.default_rng(1)
    img = jnp.asarray(rng.uniform(size=(24, 32, 3)), jnp.float32)
    ref = jnp.asarray(np.roll(np.asarray(img), 1, axis=1))
    cal = (
        fj.FusionCalibration(
            photometric_temperature=1.5, frame_weight=0.8, frame_discount=1.0, parallax_scale=0.7
        )
        if calibrated
        else fj.PaperLikelihood()
    )
    prior = fj.Prior(random_volume(2, (24, 32, 64), 5.0), jnp.zeros((24, 32, 3)), jnp.zeros((24, 32)))
    state = fj.init_keyframe(img, np.eye(4), prior, cfg, calibration=cal)
    pose = look_pose([0.05, 0, 0])
    for _ in range(2):  # the second frame has n = 1: the calibrated weight w (n + 1)^-beta changes
        want = fj.add_frame(state, ref, pose, k, cfg)
        log_l = fj.frame_log_likelihood(state, ref, pose, k, cfg)
        got = fj.fuse_frame(state, log_l, cfg)
        np.testing.assert_allclose(got.probabilities, want.probabilities, rtol=1e-5, atol=1e-9)
        assert int(got.frames_fused) == int(want.frames_fused) == int(state.frames_fused) + 1
        assert_valid_volume(got.probabilities)
        state = got
    assert (log_l.steps is not None) == calibrated  # the parallax weight needs the calibration's s0
    with pytest.raises(ValueError, match="likelihood.log_likelihood"):
        fj.fuse_frame(state, fj.FrameLikelihood(log_l.log_likelihood[:, :, :8]), cfg)
    with pytest.raises(ValueError, match="likelihood: got shape"):
        fj.fuse_frame(state, log_l.log_likelihood[:, :, :8], cfg)
    # A plain log-likelihood volume is fused as it is (rho = 1).
    plain = fj.fuse_frame(state, log_l.log_likelihood, cfg).probabilities
    want = fj.fuse_log_likelihood(state.probabilities, log_l.log_likelihood, cfg)
    # The state rebuilds its volume from the prior and the summed evidence: the same to float rounding.
    np.testing.assert_allclose(plain, want, rtol=2e-5, atol=1e-9)


@pytest.mark.parametrize("shape", [(), (3,), (2, 5)])
def test_scale_depth_distribution_invariants(shape):
    """Scaling depth by f moves every bin by log f / Δ bins: identity at f = 1, an exact one-bin shift at
    f = e^Δ, inverse scales undo each other in the interior, rays stay normalised, never NaN."""
    cfg = fj.FusionConfig(num_bins=16)
    delta = (np.log(cfg.max_depth) - np.log(cfg.min_depth)) / cfg.num_bins
    rng = np.random.default_rng(0)
    p = jnp.asarray(rng.dirichlet(np.ones(16), size=shape).astype(np.float32))
    np.testing.assert_allclose(fj.scale_depth_distribution(p, 1.0, cfg), p, atol=1e-6)
    one = np.zeros(16, np.float32)
    one[5] = 1.0
    up = np.asarray(fj.scale_depth_distribution(one, np.exp(delta), cfg))
    np.testing.assert_allclose(up, np.roll(one, 1), atol=1e-5)
    half = np.asarray(fj.scale_depth_distribution(one, np.exp(0.5 * delta), cfg))
    np.testing.assert_allclose(half[5:7], [0.5, 0.5], atol=1e-5)
    q = fj.scale_depth_distribution(p, 1.3, cfg)
    np.testing.assert_allclose(np.asarray(q).sum(-1), 1.0, atol=1e-5)
    assert q.shape == p.shape and np.all(np.isfinite(q)) and np.all(np.asarray(q) >= 0)
    far = fj.scale_depth_distribution(one, 1e3, cfg)  # past the far end: piles up in the last bin
    assert float(far[-1]) == pytest.approx(1.0)
    back = np.asarray(fj.scale_depth_distribution(fj.scale_depth_distribution(one, 1.2, cfg), 1 / 1.2, cfg))
    assert back[5] > 0.5 and abs(back.sum() - 1) < 1e-5
    g = jax.grad(lambda f: fj.scale_depth_distribution(one, f, cfg)[6])(1.05)
    assert np.isfinite(g) and g > 0


def _hard_ssd_case(rng, shape):
    """SSDs and validity with the hard cases: SSDs far apart on ray 0 (exp underflow), no valid bin on
    ray 1, a NaN SSD on ray 2."""
    ssd = rng.uniform(0, 40, shape).astype(np.float32)
    ssd.reshape(-1, shape[-1])[0, :3] = [0.0, 900.0, 2000.0]
    valid = rng.uniform(size=shape) > 0.3
    valid.reshape(-1, shape[-1])[1] = False
    ssd.reshape(-1, shape[-1])[2, 5] = np.nan
    return ssd, valid


@pytest.mark.parametrize("shape", [(5, 16), (3, 4, 64)])
def test_fuse_photometric_is_the_log_domain_update_in_one_pass(shape):
    # add_frame's paper path: p max(p, floor) exp(logits), renormalised, with the neutral factor for
    # invalid bins computed from the same exponentials. Cases: invalid bins, a ray with none valid, a
    # NaN SSD (counts as invalid), SSDs far apart (exp underflow), p at and below the floor.
    cfg = fj.FusionConfig()
    rng = np.random.default_rng(7)
    ssd, valid = _hard_ssd_case(rng, shape)
    p = np.array(jax.nn.softmax(jnp.asarray(rng.normal(scale=3, size=shape), jnp.float32), -1))
    p.reshape(-1, shape[-1])[3, :4] = [0.0, 1e-13, 1e-12, 1e-11]
    got = fj.fuse_photometric(p, ssd, valid, cfg)
    as_invalid = valid & ~np.isnan(ssd)
    want = fj.fuse_log_likelihood(p, fj.photometric_logits(np.nan_to_num(ssd), as_invalid, cfg), cfg)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9)
    assert_valid_volume(got)
    np.testing.assert_allclose(got.reshape(-1, shape[-1])[1], want.reshape(-1, shape[-1])[1], rtol=1e-6)
    # Differentiable everywhere, the ray with no valid bin and the NaN SSD included: no inf - inf from
    # the masked minimum reaches the backward pass.
    weights = rng.normal(size=shape).astype(np.float32)
    grads = jax.grad(lambda q, s: jnp.sum(weights * fj.fuse_photometric(q, s, valid, cfg)), (0, 1))(p, ssd)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    g_ssd = np.asarray(grads[1])
    assert np.all(g_ssd[~as_invalid] == 0) and np.any(g_ssd[as_invalid] != 0)  # invalid bins do not count


@pytest.mark.parametrize("shape", [(5, 16), (3, 4, 64)])
def test_masked_photometric_logits_are_photometric_logits_up_to_a_per_ray_constant(shape):
    # The mapper's paper likelihood (one pass over a masked SSD) against the documented logits: equal
    # after removing each ray's constant (the log-softmax of both), with invalid bins, a ray with no
    # valid bin (0 everywhere), a NaN SSD (invalid) and SSDs far apart (exp underflow).
    from fusion_jax._photometric import masked_photometric_logits, masked_ssd

    cfg = fj.FusionConfig()
    ssd, valid = _hard_ssd_case(np.random.default_rng(3), shape)
    as_invalid = valid & ~np.isnan(ssd)
    got = np.asarray(masked_photometric_logits(masked_ssd(ssd, valid), cfg))
    want = np.asarray(fj.photometric_logits(np.nan_to_num(ssd), as_invalid, cfg))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(
        jax.nn.log_softmax(got, -1), jax.nn.log_softmax(want, -1), rtol=1e-5, atol=1e-4
    )
    assert np.all(got.reshape(-1, shape[-1])[1] == 0.0)
    # The best valid bin of every ray with one is 0 (the shift), the rest below.
    best = np.where(as_invalid, got, -np.inf).max(-1)
    has = as_invalid.any(-1)
    np.testing.assert_allclose(best[has], 0.0, atol=1e-6)
