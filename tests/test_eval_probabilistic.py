"""Probabilistic scores (NLL, ECE, interval coverage, AUSE) against hand-computed cases."""

import numpy as np
import pytest
from jax.scipy.stats import norm

import fusion_jax as fj
from eval.probabilistic import (
    ause,
    cdf_at,
    ece,
    pool_probabilistic_sums,
    probabilistic_from_sums,
    probabilistic_metrics,
    probabilistic_sums,
)

CONFIG = fj.FusionConfig(num_bins=8, width=4, height=2)
EDGES = np.asarray(fj.bin_edges(CONFIG), np.float64)
CENTRES = np.sqrt(EDGES[:-1] * EDGES[1:])  # geometric midpoints: half way through each bin in log-depth
K = CONFIG.num_bins


def _one_hot(bins):
    return np.eye(K)[np.asarray(bins)]


def test_one_hot_volume_at_the_truth_and_beside_it():
    gt = CENTRES[[1, 2, 3, 4, 5, 6, 6, 7]].reshape(2, 4)
    right = _one_hot([[1, 2, 3, 4], [5, 6, 6, 7]])
    m = probabilistic_metrics(right, gt, CONFIG, depth=gt)
    assert m["nll"] == pytest.approx(0.0, abs=1e-9)
    width = np.diff(EDGES)[[1, 2, 3, 4, 5, 6, 6, 7]]
    assert m["nll_density"] == pytest.approx(np.mean(np.log(width)))  # -log(1 / width)
    assert m["ece"] == pytest.approx(0.0, abs=1e-9)  # confidence 1, always right
    assert m["coverage50"] == 1.0 and m["coverage90"] == 1.0  # F(g) = 0.5 at a bin's log-midpoint
    assert m["ause_l1_rel"] == pytest.approx(0.0)  # no error anywhere
    # KDE of a one-hot ray at its own bin depth: the Gaussian's peak 1 / (sigma sqrt(2 pi)).
    assert m["nll_kde"] == pytest.approx(np.log(CONFIG.kde_sigma * np.sqrt(2 * np.pi)), abs=1e-4)
    wrong = _one_hot([[0, 0, 0, 0], [0, 0, 0, 0]])
    w = probabilistic_metrics(wrong, gt, CONFIG)
    assert w["nll"] == pytest.approx(-np.log(1e-12))  # the floor, not inf
    assert w["ece"] == pytest.approx(1.0)  # confidence 1, never right
    assert w["coverage50"] == 0.0 and w["coverage90"] == 0.0  # all mass below the truth: F = 1
    assert np.all(cdf_at(wrong, gt, CONFIG) == 1.0)


def test_uniform_volume():
    gt = CENTRES.reshape(2, 4)  # one pixel at the middle of each bin
    p = np.full((2, 4, K), 1.0 / K)
    m = probabilistic_metrics(p, gt, CONFIG)
    assert m["nll"] == pytest.approx(np.log(K))
    assert m["nll_density"] == pytest.approx(np.log(K) + np.mean(np.log(np.diff(EDGES))))
    # F = (k + 0.5) / 8: inside [0.25, 0.75] for k = 2..5, inside [0.05, 0.95] for k = 0..7.
    np.testing.assert_allclose(cdf_at(p, gt, CONFIG).ravel(), (np.arange(K) + 0.5) / K)
    assert m["coverage50"] == 0.5 and m["coverage90"] == 1.0
    # Confidence 1/8; the argmax of a flat ray is bin 0, right for one pixel of 8.
    assert m["ece"] == pytest.approx(abs(1 / 8 - 1 / 8), abs=1e-12)
    # Within a bin, the CDF is linear in log-depth: a quarter of the way through bin 3 in log-depth.
    g = np.exp(np.log(EDGES[3]) + 0.25 * (np.log(EDGES[4]) - np.log(EDGES[3])))
    assert cdf_at(p[:1, :1], np.array([[g]]), CONFIG)[0, 0] == pytest.approx((3 + 0.25) / K)


def test_ece_of_an_overconfident_bin():
    # Two pixels at confidence 0.9, one right: accuracy 0.5 in that confidence bin, ECE = 0.4.
    p = np.full((1, 2, K), 0.1 / (K - 1))
    p[..., 0] = 0.9
    gt = np.array([[CENTRES[0], CENTRES[3]]])
    assert ece(p, gt, CONFIG) == pytest.approx(0.4)


def test_discretised_gaussian_is_calibrated():
    # Rays whose bins hold the exact masses of a Gaussian in log-depth, truths drawn from that Gaussian:
    # the intervals cover their nominal mass, the confidence is the accuracy, and the NLL is the entropy.
    config = fj.FusionConfig(num_bins=64)
    edges = np.log(np.asarray(fj.bin_edges(config), np.float64))
    rng = np.random.default_rng(0)
    n = 40000
    mu = rng.uniform(np.log(0.5), np.log(5.0), n)
    sigma = rng.uniform(0.05, 0.4, n)
    cdf = np.asarray(norm.cdf((edges[None, :] - mu[:, None]) / sigma[:, None]), np.float64)
    p = np.diff(cdf, axis=1)
    p /= p.sum(axis=1, keepdims=True)
    gt = np.exp(rng.normal(mu, sigma))
    keep = (gt > 0.1) & (gt <= 12.0)
    p, gt = p[keep][None], gt[keep][None]
    m = probabilistic_metrics(p, gt, config)
    assert m["coverage50"] == pytest.approx(0.5, abs=0.015)
    assert m["coverage90"] == pytest.approx(0.9, abs=0.01)
    assert m["ece"] < 0.02
    entropy = float(np.mean(fj.entropy(p.astype(np.float32))))
    assert m["nll"] == pytest.approx(entropy, abs=0.02)
    # A 3x too narrow version of the same rays is overconfident: lower coverage, higher NLL.
    cdf_narrow = np.asarray(
        norm.cdf((edges[None, :] - mu[keep][:, None]) / (sigma[keep][:, None] / 3)), np.float64
    )
    q = np.diff(cdf_narrow, axis=1)
    q = (q + 1e-15) / (q + 1e-15).sum(axis=1, keepdims=True)
    mq = probabilistic_metrics(q[None], gt, config)
    assert mq["coverage90"] < 0.6 and mq["nll"] > m["nll"] + 0.5 and mq["ece"] > 0.1


def test_ause_hand_cases():
    err = np.arange(10000) / 10000.0
    fractions = np.arange(0.0, 1.0, 0.02)
    # Ranking by the error itself is the oracle: zero area.
    assert ause(err, err)[0] == pytest.approx(0.0)
    # The reverse ranking: keep the largest 1 - f errors, mean (1 + f) / 2, against the oracle's
    # (1 - f) / 2: a gap of f, area 0.98^2 / 2 over [0, 0.98].
    a, curve, oracle = ause(err, -err)
    assert a == pytest.approx(0.98**2 / 2, abs=1e-3)
    np.testing.assert_allclose(curve - oracle, fractions, atol=1e-3)
    # A constant uncertainty removes pixels in their (here random) order: the mean error stays 1/2,
    # against the oracle's (1 - f) / 2, a gap of f / 2.
    perm = np.random.default_rng(0).permutation(err)
    assert ause(perm, np.zeros_like(perm))[0] == pytest.approx(0.98**2 / 4, abs=0.01)


def test_sums_pool_like_one_map():
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(K), size=(2, 4))
    gt = rng.choice(CENTRES, size=(2, 4))
    gt[0, 0] = 0.0  # missing: ignored
    whole = probabilistic_from_sums(probabilistic_sums(p, gt, CONFIG))
    halves = pool_probabilistic_sums(
        [probabilistic_sums(p[:1], gt[:1], CONFIG), probabilistic_sums(p[1:], gt[1:], CONFIG)]
    )
    pooled = probabilistic_from_sums(halves)
    for k, v in whole.items():
        assert pooled[k] == pytest.approx(v)
    assert probabilistic_sums(p, gt, CONFIG)["n"] == 7
