"""The fusion calibration: the paper's values reproduce the mapper, and the fit recovers known values."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from _suite import optimised_compiler

import fusion_jax as fj
from train.calibrate_fusion import Samples, fit_calibration, nll_summary

CONFIG = fj.FusionConfig(width=32, height=24, num_bins=16)


def test_paper_calibration_matches_the_default_mapper():
    rng = np.random.default_rng(0)
    k = fj.Intrinsics(fx=27.0, fy=27.0, cx=15.5, cy=11.5)
    image = jnp.asarray(rng.uniform(size=(24, 32, 3)), jnp.float32)
    reference = jnp.roll(image, 1, axis=1)
    pose = np.eye(4)
    pose[0, 3] = -0.1
    logits = jnp.asarray(rng.normal(size=(24, 32, 16)), jnp.float32)
    prior = fj.Prior(jax.nn.softmax(logits), fj.uniform_prior(CONFIG).normals, jnp.zeros((24, 32)))
    paper = fj.FusionCalibration.paper(CONFIG)
    a = fj.init_keyframe(image, np.eye(4), prior, CONFIG)
    b = fj.init_keyframe(image, np.eye(4), prior, CONFIG, calibration=paper)
    for _ in range(2):
        a = fj.add_frame(a, reference, pose, k, CONFIG)
        b = fj.add_frame(b, reference, pose, k, CONFIG)
    np.testing.assert_allclose(np.asarray(a.probabilities), np.asarray(b.probabilities), atol=1e-5)
    # The next keyframe, fused with the warped volume: the same with gamma = 1; gamma = 0 ignores it.
    a2 = fj.init_keyframe(reference, pose, prior, CONFIG, previous=a, intrinsics=k)
    b2 = fj.init_keyframe(reference, pose, prior, CONFIG, previous=b, intrinsics=k, calibration=paper)
    np.testing.assert_allclose(np.asarray(a2.probabilities), np.asarray(b2.probabilities), atol=1e-5)
    off = fj.FusionCalibration(warp_weight=1e-6)
    c2 = fj.init_keyframe(reference, pose, prior, CONFIG, previous=a, intrinsics=k, calibration=off)
    np.testing.assert_allclose(np.asarray(c2.probabilities), np.asarray(prior.probabilities), atol=1e-4)
    # A tempered prior is the keyframe's volume before any frame: q = 0.9 softmax(log p / 4) + 0.1 / K,
    # written out in float64, and flatter than the untempered keyframe (also before any frame).
    hot = fj.FusionCalibration(prior_temperature=4.0, prior_uniform_weight=0.1, photometric_temperature=8.0)
    c = fj.init_keyframe(image, np.eye(4), prior, CONFIG, calibration=hot)
    untempered = fj.init_keyframe(image, np.eye(4), prior, CONFIG)
    log_p = np.log(np.asarray(prior.probabilities, np.float64)) / 4.0
    q = np.exp(log_p - log_p.max(-1, keepdims=True))
    q = 0.9 * q / q.sum(-1, keepdims=True) + 0.1 / 16
    np.testing.assert_allclose(np.asarray(c.probabilities), q, rtol=1e-4, atol=1e-6)
    entropy = [float(jnp.mean(fj.entropy(v.probabilities))) for v in (c, untempered)]
    flatter = entropy[0] - entropy[1]
    assert flatter > 0.3, flatter
    assert int(fj.add_frame(c, reference, pose, k, CONFIG).frames_fused) == 1


def test_calibration_values_round_trip_and_are_checked():
    c = fj.FusionCalibration(2.0, 0.05, 7.0, 0.1, 0.5, 0.5, 0.7)
    assert fj.FusionCalibration.from_dict(c.to_dict()).to_dict() == pytest.approx(c.to_dict())
    assert float(fj.frame_weight(3, c)) == pytest.approx(0.5 / 2.0)  # w (n + 1)^-beta = 0.5 / sqrt(4)
    with pytest.raises(ValueError, match="prior_temperature"):
        fj.FusionCalibration.from_dict({"prior_temperature": 0.0})
    with pytest.raises(ValueError, match="unknown"):
        fj.FusionCalibration.from_dict({"temperature": 1.0})
    # A wrong type: the mapper's ValueError, or the suite's runtime type check before it.
    with pytest.raises((ValueError, TypeError), match="calibration"):
        fj.init_keyframe(np.zeros((24, 32, 3)), np.eye(4), fj.uniform_prior(CONFIG), CONFIG, calibration={})


def _reference_log_likelihood(ssd, valid, n, c: fj.FusionCalibration):
    """The calibrated frame log-likelihood written out in float64: invalid bins (and NaN SSDs) take the
    log-mean of the valid bins' likelihoods, then log-softmax, uniform mixture and frame weight."""
    valid = valid & ~np.isnan(ssd)
    logits = -np.where(valid, ssd, 0.0).astype(np.float64) / float(c.photometric_temperature)
    out = np.zeros(ssd.shape, np.float64)
    for i in np.ndindex(ssd.shape[:-1]):
        v, x = valid[i], logits[i]
        if v.any():
            m = x[v].max()
            x = np.where(v, x, m + np.log(np.mean(np.exp(x[v] - m))))
        else:
            x = np.zeros_like(x)
        x = x - x.max()
        log_softmax = x - np.log(np.sum(np.exp(x)))
        eps, k = float(c.photometric_outlier_weight), ssd.shape[-1]
        out[i] = np.log((1 - eps) * np.exp(log_softmax) + eps / k) if eps > 0 else log_softmax
    return float(c.frame_weight) * (n + 1.0) ** -float(c.frame_discount) * out


@pytest.mark.parametrize("eps", [0.0, 0.1])
def test_calibrated_frame_log_likelihood_is_the_written_out_model(eps):
    # The one-pass form (from the masked SSD) against the model step by step: invalid bins, a ray with
    # no valid bin, a NaN SSD, SSDs far apart (exp underflow); and finite derivatives in T, eps and SSD.
    rng = np.random.default_rng(3)
    ssd = rng.uniform(0, 30, (6, 16)).astype(np.float32)
    ssd[0, :3] = [0.0, 800.0, 3000.0]
    valid = rng.uniform(size=ssd.shape) > 0.3
    valid[1] = False
    ssd[2, 4] = np.nan
    c = fj.FusionCalibration(photometric_temperature=3.0, photometric_outlier_weight=eps, frame_discount=0.5)
    got = np.asarray(fj.calibrated_photometric_log_likelihood(ssd, valid, 2, c, CONFIG))
    want = _reference_log_likelihood(ssd, valid, 2, c)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[1], -np.log(16) / np.sqrt(3), rtol=1e-6)  # no valid bin: uniform

    def total(temperature, outlier, s):
        cal = fj.FusionCalibration(photometric_temperature=temperature, photometric_outlier_weight=outlier)
        return jnp.sum(jnp.tanh(fj.calibrated_photometric_log_likelihood(s, valid, 0, cal, CONFIG)))

    grads = jax.grad(total, (0, 1, 2))(3.0, eps, jnp.asarray(ssd))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(grads[0]) != 0.0


def _synthetic_samples(true: fj.FusionCalibration, n=3000, frames=3, k=16, seed=0) -> Samples:
    """Random network logits and SSDs; GT bins drawn from the fused model with the ``true`` values."""
    rng = np.random.default_rng(seed)
    prior = np.asarray(jax.nn.softmax(jnp.asarray(rng.normal(0, 2.0, (n, k)), jnp.float32)))
    ssd = rng.gamma(2.0, 3.0, (frames, n, k)).astype(np.float32)
    valid = np.ones((frames, n, k), bool)
    # Parallax per bin from 0.03 to 30 px, a different scale per pixel and frame, falling with depth.
    scale = np.exp(rng.uniform(np.log(0.03), np.log(30.0), (frames, n, 1)))
    steps = (scale * np.linspace(2.0, 0.5, k)).astype(np.float32)
    log_p = fj.calibrated_prior_log(prior, true, CONFIG)
    for f in range(frames):  # the mapper's sequence: each frame weighted by the volume it fuses into
        log_l = fj.calibrated_photometric_log_likelihood(
            jnp.asarray(ssd[f]), jnp.asarray(valid[f]), f, true, CONFIG
        )
        evidence = fj.FrameLikelihood(log_l, jnp.asarray(steps[f]), true.parallax_scale)
        log_p = jax.nn.log_softmax(log_p + evidence.log_likelihood_for(jnp.exp(log_p)), axis=-1)
    log_p = np.asarray(log_p, np.float64)
    p = np.exp(log_p - log_p.max(-1, keepdims=True))
    cdf = np.cumsum(p / p.sum(-1, keepdims=True), axis=-1)
    gt_bin = np.minimum(np.sum(cdf < rng.uniform(size=(n, 1)), axis=-1), k - 1)  # inverse-CDF draws
    depths = np.asarray(fj.bin_depths(CONFIG))
    return Samples(prior, ssd, valid, steps, gt_bin.astype(np.int32), depths[gt_bin])


@pytest.mark.parametrize(
    "true, n, seed",
    [
        (fj.FusionCalibration(prior_temperature=2.5, photometric_temperature=6.0), 3000, 0),
        # Frames whose rays move less than s0 pixels per bin count less: the fit finds s0 again.
        (fj.FusionCalibration(photometric_temperature=3.0, parallax_scale=2.0), 4000, 2),
    ],
    ids=["temperatures", "parallax_scale"],
)
def test_fit_recovers_known_values(true, n, seed):
    free = tuple(k for k, v in true.to_dict().items() if v != fj.FusionCalibration().to_dict()[k])
    samples = _synthetic_samples(true, n=n, seed=seed)
    # Only the last fused volume's NLL is the likelihood of these GT draws: fit it alone.
    with optimised_compiler():  # 150 runs of one compiled step
        fitted, history = fit_calibration(
            samples,
            CONFIG,
            free,
            steps=150,
            learning_rate=0.1,
            loss_weights=(0.0, 0.0, 0.0),
            last_fused_weight=1.0,
        )
    assert history[-1] < history[0]
    for k in free:
        tolerance = 0.25 if k == "parallax_scale" else 0.15
        assert float(getattr(fitted, k)) == pytest.approx(float(getattr(true, k)), rel=tolerance), k
    # The truth scores better than the paper's values on fresh draws.
    fresh = _synthetic_samples(true, n=n, seed=seed + 1)
    assert (
        nll_summary(fitted, fresh, CONFIG)["fused_last"]
        < nll_summary(fj.FusionCalibration.paper(CONFIG), fresh, CONFIG)["fused_last"]
    )


def test_parallax_weight_hand_cases():
    """rho = s^2 / (s^2 + s0^2) with s the volume's mean step: 1 at s0 = 0, 1/2 at s = s0, and a one-hot
    volume reads its own bin's step."""
    steps = jnp.asarray([[1.0, 2.0, 4.0, 8.0]])
    one_hot = jnp.asarray([[0.0, 0.0, 1.0, 0.0]])
    uniform = jnp.full((1, 4), 0.25)
    assert float(fj.parallax_weight(one_hot, steps, 0.0)[0, 0]) == 1.0
    assert float(fj.parallax_weight(one_hot, steps, 4.0)[0, 0]) == pytest.approx(0.5)
    assert float(fj.parallax_weight(uniform, steps, 3.75)[0, 0]) == pytest.approx(0.5)  # mean step 3.75
    assert float(fj.parallax_weight(one_hot, steps, 12.0)[0, 0]) == pytest.approx(16.0 / 160.0)
    assert float(fj.parallax_weight(one_hot, 0.0 * steps, 1.0)[0, 0]) == 0.0
    g = jax.grad(lambda s0: fj.parallax_weight(one_hot, steps, s0)[0, 0])(0.0)
    assert np.isfinite(float(g))


def test_epipolar_steps_hand_computed():
    """A sideways translation t moves a pixel by f t (1 / d_k - 1 / d_{k+1}) from bin k to k + 1; a pure
    rotation moves no pixel with depth, so it carries no depth evidence: a calibrated frame with a
    parallax scale leaves the volume as it was."""
    k = fj.Intrinsics(fx=27.0, fy=27.0, cx=15.5, cy=11.5)
    d = np.asarray(fj.bin_depths(CONFIG), np.float64)
    shift = jaxlie.SE3.from_translation(jnp.asarray([0.1, 0.0, 0.0]))
    steps = np.asarray(fj.epipolar_steps(k, shift, CONFIG))
    want = 27.0 * 0.1 * (1.0 / d[:-1] - 1.0 / d[1:])
    np.testing.assert_allclose(steps[11, 15, :-1], want, rtol=1e-4)
    assert steps[11, 15, -1] == steps[11, 15, -2]
    turn = jaxlie.SE3.from_rotation(jaxlie.SO3.from_y_radians(0.05))
    np.testing.assert_allclose(np.asarray(fj.epipolar_steps(k, turn, CONFIG)), 0.0, atol=1e-3)
    rng = np.random.default_rng(3)
    image = jnp.asarray(rng.uniform(size=(24, 32, 3)), jnp.float32)
    logits = jnp.asarray(rng.normal(size=(24, 32, 16)), jnp.float32)
    prior = fj.Prior(jax.nn.softmax(logits), fj.uniform_prior(CONFIG).normals, jnp.zeros((24, 32)))
    cal = fj.FusionCalibration(parallax_scale=1.0)
    state = fj.init_keyframe(image, np.eye(4), prior, CONFIG, calibration=cal)
    rotated = fj.add_frame(state, jnp.roll(image, 2, axis=1), turn.inverse(), k, CONFIG)
    np.testing.assert_allclose(np.asarray(rotated.probabilities), np.asarray(state.probabilities), atol=1e-5)
    moved = fj.add_frame(state, jnp.roll(image, 2, axis=1), shift.inverse(), k, CONFIG)
    assert float(jnp.max(jnp.abs(moved.probabilities - state.probabilities))) > 1e-2
