"""The scale-adaptive prior: the estimator of the prior's scale, and the keyframe state's exact rebuild."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import look_pose, small_config

import fusion_jax as fj

CFG = small_config(16, 12, num_bins=64)


def _scene(true_scale: float, seed: int = 0, evidence_width: float = 0.08, shape=(12, 16)):
    """A network distribution that puts each pixel at depth / true_scale, and frames' evidence peaked at
    the true depth: the prior is right up to the scale ``true_scale``."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.8, 3.0, size=shape)
    t = np.log(np.asarray(fj.bin_depths(CFG)))
    net = np.exp(-0.5 * np.square((t - np.log(depth / true_scale)[..., None]) / 0.12))
    net /= net.sum(-1, keepdims=True)
    evidence = -0.5 * np.square((t - np.log(depth)[..., None]) / evidence_width)
    return jnp.asarray(net, jnp.float32), jnp.asarray(evidence, jnp.float32)


@pytest.mark.parametrize("true_scale", [0.6, 0.8, 1.0, 1.3, 1.7])
def test_estimate_recovers_a_known_scale(true_scale):
    net, evidence = _scene(true_scale, seed=int(true_scale * 10))
    prior = fj.ScaleEstimate(0.0, 0.5)
    est = fj.estimate_prior_scale(net, evidence, prior, CFG, evidence_weight=200.0, ray_stride=1)
    assert abs(float(est.mean) - np.log(true_scale)) < 0.03
    assert 0 < float(est.std) < 0.1  # strong evidence: far narrower than the prior
    # The two small grids give the posterior's moments of a dense quadrature of exp(J).
    ts = jnp.linspace(-1.5, 1.5, 3001)
    j = fj.scale_log_posterior(ts, net, evidence, prior, CFG, evidence_weight=200.0)
    w = np.asarray(jax.nn.softmax(j))
    mean = float(np.sum(w * np.asarray(ts)))
    std = float(np.sqrt(np.sum(w * np.square(np.asarray(ts) - mean))))
    assert abs(float(est.mean) - mean) < 0.005
    assert abs(float(est.std) - std) < 0.01


def test_no_parallax_leaves_the_prior():
    """Evidence that cannot tell a ray's bins apart (constant along every ray) says nothing about scale."""
    net, _ = _scene(0.6)
    flat = jnp.full(net.shape, -3.0)
    prior = fj.ScaleEstimate(0.2, 0.3)
    est = fj.estimate_prior_scale(net, flat, prior, CFG, evidence_weight=1e4, ray_stride=1)
    assert abs(float(est.mean) - 0.2) < 1e-3
    assert abs(float(est.std) - 0.3) < 0.03


def test_weak_evidence_is_pulled_to_the_prior_and_strong_is_not():
    net, evidence = _scene(0.6)
    prior = fj.ScaleEstimate(0.0, 0.2)
    weak = fj.estimate_prior_scale(net, evidence, prior, CFG, evidence_weight=0.5, ray_stride=1)
    strong = fj.estimate_prior_scale(net, evidence, prior, CFG, evidence_weight=500.0, ray_stride=1)
    assert float(strong.mean) < float(weak.mean) < 0.0
    assert float(weak.std) > float(strong.std)
    assert abs(float(strong.mean) - np.log(0.6)) < 0.03


def test_grad_through_the_estimate_matches_finite_differences():
    net, evidence = _scene(0.7)
    prior = fj.ScaleEstimate(0.0, 0.4)

    def mean_of(eta, width):
        e = evidence * (0.08 / width) ** 2  # the evidence's sharpness as a parameter
        return fj.estimate_prior_scale(net, e, prior, CFG, evidence_weight=eta, ray_stride=1).mean

    for argnum, x0, h in ((0, 3.0, 1e-2), (1, 0.3, 1e-3)):
        g = float(jax.grad(mean_of, argnums=argnum)(3.0, 0.3))
        args = [3.0, 0.3]
        args[argnum] = x0 + h
        up = float(mean_of(*args))
        args[argnum] = x0 - h
        down = float(mean_of(*args))
        fd = (up - down) / (2 * h)
        assert np.isfinite(g) and g != 0.0
        np.testing.assert_allclose(g, fd, rtol=0.05, atol=1e-4)
    # And w.r.t. the prior's centre (a weak-evidence estimate moves with it).
    g = jax.grad(
        lambda m: (
            fj.estimate_prior_scale(
                net, evidence, fj.ScaleEstimate(m, 0.4), CFG, evidence_weight=3.0, ray_stride=1
            ).mean
        )
    )(0.0)
    assert 0.0 < float(g) < 1.0


def test_jit_and_vmap_agree_with_the_eager_estimate():
    scenes = [_scene(s, seed=i) for i, s in enumerate((0.7, 1.0, 1.4))]
    nets = jnp.stack([n for n, _ in scenes])
    evs = jnp.stack([e for _, e in scenes])
    prior = fj.ScaleEstimate(0.0, 0.5)

    def one(n, e):
        return fj.estimate_prior_scale(n, e, prior, CFG, evidence_weight=100.0)

    eager = [one(n, e) for n, e in scenes]
    batched = jax.vmap(one)(nets, evs)
    jitted = jax.jit(one)(nets[1], evs[1])
    np.testing.assert_allclose(batched.mean, [float(e.mean) for e in eager], atol=1e-5)
    np.testing.assert_allclose(batched.std, [float(e.std) for e in eager], atol=1e-5)
    np.testing.assert_allclose(float(jitted.mean), float(eager[1].mean), atol=1e-5)


def _keyframe_pair(w=16, h=12):
    rng = np.random.default_rng(3)
    img = jnp.asarray(rng.uniform(size=(h, w, 3)), jnp.float32)
    ref = jnp.asarray(np.roll(np.asarray(img), 1, axis=1))
    k = fj.Intrinsics(fx=14.0, fy=14.0, cx=(w - 1) / 2, cy=(h - 1) / 2)
    return img, ref, k


@pytest.mark.parametrize(
    "calibration",
    [
        fj.PaperLikelihood(),
        fj.FusionCalibration(
            prior_temperature=1.7, prior_uniform_weight=0.01, photometric_temperature=1.5, parallax_scale=0.5
        ),
    ],
)
def test_rescaled_state_is_the_volume_built_from_the_rescaled_prior(calibration):
    """The state keeps the prior and the evidence apart: after frames, its volume is exactly the
    normalised product of the prior at the estimated scale, the warped volume and the evidence."""
    img, ref, k = _keyframe_pair()
    net, _ = _scene(1.0)
    prior = fj.Prior(net, jnp.zeros((12, 16, 3)), jnp.zeros((12, 16)))
    adapt = fj.ScaleAdaptation(prior_std=0.4, evidence_weight=50.0, ray_stride=1)
    state = fj.init_keyframe(img, np.eye(4), prior, CFG, calibration=calibration, scale=adapt)
    assert float(state.scale.mean) == 0.0
    assert float(state.scale.std) == pytest.approx(float(np.hypot(0.4, adapt.keyframe_std)))
    for pose in (look_pose([0.05, 0, 0]), look_pose([0.1, 0.02, 0])):
        state = fj.add_frame(state, ref, pose, k, CFG)
    assert int(state.frames_fused) == 2
    scaled = fj.scale_depth_distribution(net, state.scale.factor, CFG)
    log_q = calibration.prior_log(scaled, CFG)
    want = jax.nn.softmax(log_q + state.evidence, axis=-1)
    np.testing.assert_allclose(np.asarray(state.probabilities), np.asarray(want), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fj.prior_volume(state)), np.asarray(jnp.exp(log_q)), atol=1e-6)
    # The next keyframe starts from the sequence's belief after this keyframe's evidence.
    nxt = fj.init_keyframe(
        ref,
        look_pose([0.1, 0.02, 0]),
        prior,
        CFG,
        previous=state,
        intrinsics=k,
        calibration=calibration,
        scale=adapt,
    )
    sequence = fj.sequence_scale(state)
    assert float(nxt.scale_sequence.mean) == pytest.approx(float(sequence.mean))
    assert float(nxt.scale_prior.std) == pytest.approx(
        float(np.hypot(sequence.std, adapt.keyframe_std)), rel=1e-5
    )
    # The sequence's belief lies between its start (0) and the keyframe's estimate, and is narrower.
    assert 0 <= float(sequence.mean) / float(state.scale.mean) <= 1.0
    assert float(sequence.std) < float(adapt.prior_std)


def test_fixed_scale_is_the_paper_volume():
    """FixedScale never moves the prior: the volume is the plain product of the prior and the frames."""
    img, ref, k = _keyframe_pair()
    net, _ = _scene(1.0)
    prior = fj.Prior(net, jnp.zeros((12, 16, 3)), jnp.zeros((12, 16)))
    state = fj.init_keyframe(img, np.eye(4), prior, CFG)
    pose = look_pose([0.05, 0, 0])
    log_l = fj.frame_log_likelihood(state, ref, pose, k, CFG).log_likelihood
    state = fj.add_frame(state, ref, pose, k, CFG)
    want = fj.fuse_log_likelihood(net, log_l, CFG)
    np.testing.assert_allclose(np.asarray(state.probabilities), np.asarray(want), rtol=1e-5, atol=1e-8)
    assert float(state.scale.mean) == 0.0


def test_partly_nan_evidence_is_no_information_for_those_bins_only():
    img, _, _ = _keyframe_pair()
    net, _ = _scene(1.0)
    prior = fj.Prior(net, jnp.zeros((12, 16, 3)), jnp.zeros((12, 16)))
    state = fj.init_keyframe(img, np.eye(4), prior, CFG)
    log_l = jnp.zeros((12, 16, 64)).at[..., 40].set(5.0)  # evidence for bin 40 everywhere
    log_l = log_l.at[0, 0, 10].set(jnp.nan)  # one NaN bin on one ray
    fused = np.asarray(fj.fuse_frame(state, log_l, CFG).probabilities)
    assert np.all(np.isfinite(fused))
    clean = np.asarray(fj.fuse_frame(state, log_l.at[0, 0, 10].set(0.0), CFG).probabilities)
    # The ray keeps its evidence for bin 40 (it is not reset to the prior), and its NaN bin is not the
    # most likely one: NaN counts as the ray's mean likelihood there.
    assert fused[0, 0].argmax() == clean[0, 0].argmax() == 40
    np.testing.assert_allclose(fused[1:], clean[1:], atol=1e-7)
    assert fused[0, 0, 10] < fused[0, 0, 40]


def test_bad_scale_arguments_are_one_clear_error():
    img, _, _ = _keyframe_pair()
    prior = fj.uniform_prior(CFG)
    with pytest.raises(ValueError, match="scale_sequence.std"):
        fj.init_keyframe(
            img,
            np.eye(4),
            prior,
            CFG,
            scale=fj.ScaleAdaptation(),
            scale_sequence=fj.ScaleEstimate(0.0, float("nan")),
        )
    with pytest.raises(ValueError, match="evidence_weight must be > 0"):
        fj.ScaleAdaptation.from_dict({"evidence_weight": 0.0})
    with pytest.raises(ValueError, match="unknown scale-adaptation fields: bogus"):
        fj.ScaleAdaptation.from_dict({"bogus": 1.0})
    with pytest.raises(ValueError, match="evidence must be one of volume, paper, got 'raw'"):
        fj.ScaleAdaptation.from_dict({"evidence": "raw"})
    with pytest.raises(ValueError, match="ScaleAdaptation.evidence: one of volume, paper"):
        fj.ScaleAdaptation(evidence="tempered")


def test_scale_adaptation_round_trips_through_its_dict():
    adapt = fj.ScaleAdaptation(prior_std=0.25, keyframe_std=0.1, evidence_weight=300.0, evidence="paper")
    back = fj.ScaleAdaptation.from_dict(adapt.to_dict())
    assert back.to_dict() == adapt.to_dict()
    assert back.evidence == "paper"
    # A checkpoint fitted before the field existed read the volume's evidence.
    assert fj.ScaleAdaptation.from_dict({"prior_std": 0.2}).evidence == "volume"


def test_paper_evidence_estimates_from_the_untempered_frames_and_the_volume_keeps_its_own():
    """With evidence="paper" the scale is estimated from the sum of the frames' -SSD / T, counted fully,
    while the volume still fuses the calibration's tempered, discounted evidence."""
    img, ref, k = _keyframe_pair()
    net, _ = _scene(1.0)
    prior = fj.Prior(net, jnp.zeros((12, 16, 3)), jnp.zeros((12, 16)))
    calibration = fj.FusionCalibration(
        prior_temperature=1.7, photometric_temperature=1.5, frame_discount=1.5, photometric_outlier_weight=0.1
    )
    states = {
        evidence: fj.init_keyframe(
            img,
            np.eye(4),
            prior,
            CFG,
            calibration=calibration,
            scale=fj.ScaleAdaptation(prior_std=0.4, evidence_weight=50.0, ray_stride=1, evidence=evidence),
        )
        for evidence in ("volume", "paper")
    }
    paper = fj.init_keyframe(img, np.eye(4), prior, CFG)  # the paper's model: its evidence is -SSD / T
    shared = states["paper"]
    for pose in (look_pose([0.05, 0, 0]), look_pose([0.1, 0.02, 0]), look_pose([0.14, -0.02, 0])):
        states = {e: fj.add_frame(s, ref, pose, k, CFG) for e, s in states.items()}
        paper = fj.add_frame(paper, ref, pose, k, CFG)
        # The two halves of add_frame give the same state (the shared frame carries the untempered term).
        shared = fj.fuse_frame(shared, fj.frame_log_likelihood(shared, ref, pose, k, CFG), CFG)
    s = states["paper"]
    np.testing.assert_allclose(np.asarray(s.scale_evidence), np.asarray(paper.evidence), atol=1e-4)
    np.testing.assert_allclose(np.asarray(s.evidence), np.asarray(states["volume"].evidence), atol=1e-6)
    want = fj.estimate_prior_scale(
        net, paper.evidence, s.scale_prior, CFG, evidence_weight=50.0, ray_stride=1
    )
    assert float(s.scale.mean) == pytest.approx(float(want.mean), abs=1e-4)
    assert float(s.scale.std) == pytest.approx(float(want.std), abs=1e-4)
    assert abs(float(s.scale.mean) - float(states["volume"].scale.mean)) > 1e-3
    assert float(shared.scale.mean) == pytest.approx(float(s.scale.mean), abs=1e-5)
    np.testing.assert_allclose(np.asarray(shared.probabilities), np.asarray(s.probabilities), atol=1e-6)


def test_the_shift_table_is_the_shifted_prior_at_every_scale():
    """The paper prior's data term through the table of shifts equals the direct sum over the shifted,
    floored prior: fractional shifts, shifts past either end of the range, and evidence so sharp that
    exp(E) underflows away from its peak."""
    rng = np.random.default_rng(5)
    p = jnp.asarray(rng.dirichlet(np.ones(64) * 0.3, size=40), jnp.float32)
    e = jnp.asarray(-rng.gamma(2.0, 3.0, size=(40, 64)), jnp.float32)
    sharp = e.at[:10].multiply(60.0)  # down to about -1e4 nats: exp underflows to 0 in float32
    ts = jnp.asarray([-6.0, -4.9, -1.3, -0.2, -0.0371, 0.0, 0.05, 0.5, 2.2, 4.7, 4.9, 7.0])
    flat = fj.ScaleEstimate(0.0, 1e6)
    for evidence in (e, sharp):
        got = fj.scale_log_posterior(ts, p, evidence, flat, CFG, evidence_weight=1.0)
        want = []
        for t in ts:
            log_q = fj.PaperLikelihood().prior_log(fj.scale_depth_distribution(p, jnp.exp(t), CFG), CFG)
            want.append(jnp.mean(jax.scipy.special.logsumexp(log_q + evidence, axis=-1)))
        # Up to one constant for all t (the evidence's per-ray maximum, which the table takes out).
        got, want = np.asarray(got), np.asarray(want)
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got - got[5], want - want[5], atol=2e-4)
