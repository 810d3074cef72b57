"""train.calibrate_scale: the replayed sequence filter, its score, and the resumable keyframe tables."""

import numpy as np
import pytest

import fusion_jax as fj
from train.calibrate_scale import EVIDENCE, GRID, _load_tables, _save_tables, data_term, replay, score

CFG = fj.FusionConfig(width=16, height=12)


def _peaked(t_star: float, width: float = 0.1) -> np.ndarray:
    return -0.5 * np.square((GRID - t_star) / width)


def test_replay_is_the_scale_adaptation_filter():
    """Strong evidence: each posterior sits on its keyframe's peak; none: every keyframe keeps the initial
    belief N(0, sigma_0^2 + sigma_u^2). And the replay's sequence update is ScaleAdaptation's."""
    data = [_peaked(0.3), _peaked(0.3), _peaked(-0.2)]
    strong = replay(data, eta=1e3, sigma0=0.3, sigma_u=0.1)
    np.testing.assert_allclose([m for m, _ in strong], [0.3, 0.3, -0.2], atol=0.015)
    weak = replay([np.zeros_like(GRID)] * 3, eta=1.0, sigma0=0.3, sigma_u=0.1)
    assert all(abs(m) < 1e-6 for m, _ in weak)
    np.testing.assert_allclose([s for _, s in weak], [np.hypot(0.3, 0.1)] * 3, rtol=0.02)
    # Two keyframes: the second's prior is the model's keyframe_prior of the updated sequence belief.
    adapt = fj.ScaleAdaptation(prior_std=0.3, keyframe_std=0.1)
    (m1, s1), (m2, s2) = replay([_peaked(0.3, 0.2), np.zeros_like(GRID)], eta=1.0, sigma0=0.3, sigma_u=0.1)
    first_prior = adapt.keyframe_prior(adapt.initial())
    sequence = adapt.update_sequence(adapt.initial(), first_prior, fj.ScaleEstimate(m1, s1))
    second_prior = adapt.keyframe_prior(sequence)
    assert abs(float(second_prior.mean) - m2) < 0.01 and abs(float(second_prior.std) - s2) < 0.01
    assert 0.0 < m2 < m1  # the sequence moved towards the evidence, the second keyframe followed


def test_score_prefers_the_evidence_weight_that_matches_the_truth():
    rng = np.random.default_rng(0)
    truth = rng.normal(0.0, 0.3, size=20)
    tables = {"a": [{"oracle": float(t)} for t in truth]}
    # Each keyframe's evidence peaks 0.1 off its truth (at random) with unit-scale width: eta = 1 / 0.1^2
    # makes the posterior as wide as its error.
    peaks = truth + rng.normal(0.0, 0.1, size=truth.shape)
    data = {"a": [-0.5 * np.square(GRID - t) for t in peaks]}
    scores = {eta: score(tables, data, eta, 0.3, 0.5)["log_predictive"] for eta in (1.0, 100.0, 1e4)}
    assert scores[100.0] > scores[1.0] and scores[100.0] > scores[1e4]
    assert score(tables, data, 100.0, 0.3, 0.5)["per_source"]["a"]["rms_log_error"] < 0.15


def test_data_term_matches_the_estimator_and_tables_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(64), size=30).astype(np.float32)
    e = rng.normal(size=(30, 64)).astype(np.float32)
    d = data_term(p, e, CFG, fj.PaperLikelihood())
    prior = fj.ScaleEstimate(0.0, 1e6)
    want = fj.scale_log_posterior(GRID[:5], p, e, prior, CFG, evidence_weight=1.0)
    np.testing.assert_allclose(d[:5], np.asarray(want), rtol=1e-5, atol=1e-5)
    gt = np.linspace(0.5, 3.0, 30).astype(np.float32)
    raw = rng.normal(size=(30, 64)).astype(np.float32)
    k0 = {"name": "k0", "frames_fused": 3, "oracle": 0.1, "p": p, "evidence": e, "raw": raw, "gt": gt}
    tables = {"src one": [k0]}
    path = tmp_path / "tables.npz"
    _save_tables(path, tables)
    back = _load_tables(path)
    assert list(back) == ["src one"] and back["src one"][0]["oracle"] == pytest.approx(0.1)
    np.testing.assert_array_equal(back["src one"][0]["p"], p)
    np.testing.assert_array_equal(back["src one"][0]["gt"], gt)
    # Each evidence model's table comes back as itself (the fit reads them by EVIDENCE's names).
    for model, key in EVIDENCE.items():
        np.testing.assert_array_equal(back["src one"][0][key], k0[key], err_msg=model)
    assert EVIDENCE["volume"] == "evidence" and EVIDENCE["paper"] == "raw"
