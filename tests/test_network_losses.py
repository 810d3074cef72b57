"""Losses of the prior network: ordinal (paper eq. 1), cosine normal loss, class-balanced BCE."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fusion_jax.network import balanced_bce_loss, normal_loss, ordinal_loss, ordinal_loss_per_pixel


def _logits(p):
    return jnp.log(jnp.asarray(p, jnp.float32))


@pytest.mark.parametrize(
    "k_star, expected",
    [
        # p = [0.2, 0.5, 0.3]: P(k*>=0)=1, P(k*>=1)=0.8, P(k*>=2)=0.3
        (0, -(np.log(1 - 0.8) + np.log(1 - 0.3))),
        (1, -(np.log(0.8) + np.log(1 - 0.3))),
        (2, -(np.log(0.8) + np.log(0.3))),
    ],
)
def test_ordinal_loss_hand_computed(k_star, expected):
    val = ordinal_loss_per_pixel(_logits([0.2, 0.5, 0.3]), jnp.asarray(k_star))
    np.testing.assert_allclose(float(val), expected, rtol=1e-5)


def test_ordinal_loss_minimised_by_mass_in_true_bin():
    k, target = 16, 6
    idx = jnp.arange(k)
    losses = []
    for peak in range(k):
        logits = jnp.where(idx == peak, 8.0, 0.0)
        losses.append(float(ordinal_loss_per_pixel(logits, jnp.asarray(target))))
    assert int(np.argmin(losses)) == target
    uniform = float(ordinal_loss_per_pixel(jnp.zeros(k), jnp.asarray(target)))
    assert losses[target] < uniform
    # Far from the true bin costs more than near, on both sides (monotone in the distance).
    assert all(np.diff(losses[: target + 1]) < 0) and all(np.diff(losses[target:]) > 0)


def test_ordinal_loss_sharp_correct_prediction_near_zero_and_gradient_descends():
    k, target = 8, 3
    logits = jnp.where(jnp.arange(k) == target, 40.0, -40.0)
    assert float(ordinal_loss_per_pixel(logits, jnp.asarray(target))) < 1e-6
    g = jax.grad(lambda l: ordinal_loss_per_pixel(l, jnp.asarray(target)))(jnp.zeros(k))
    assert float(g[target]) < 0  # raising the true bin's logit lowers the loss
    assert float(jnp.abs(g).sum()) > 0


def test_ordinal_loss_finite_for_extreme_logits():
    logits = jnp.array([[1e4, -1e4, 0.0, -1e4], [-1e4, -1e4, -1e4, 1e4]], jnp.float32)
    target = jnp.array([3, 0])
    val, grad = jax.value_and_grad(lambda l: ordinal_loss(l, target, jnp.ones(2, bool)))(logits)
    assert np.isfinite(float(val)) and float(val) > 10.0  # confidently wrong: large but finite
    assert np.all(np.isfinite(np.asarray(grad)))


def test_ordinal_loss_averages_valid_pixels_only():
    logits = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 5))
    target = jnp.array([[0, 1, 2], [3, 4, 0]])
    valid = jnp.array([[True, False, True], [False, False, True]])
    per = ordinal_loss_per_pixel(logits, target)
    np.testing.assert_allclose(
        float(ordinal_loss(logits, target, valid)), float(per[valid].mean()), rtol=1e-6
    )
    assert float(ordinal_loss(logits, target, jnp.zeros_like(valid))) == 0.0


def test_normal_loss_values():
    n = jnp.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    valid = jnp.array([True, True, False])
    assert float(normal_loss(n, n, valid)) == pytest.approx(0.0, abs=1e-6)
    assert float(normal_loss(n, -n, valid)) == pytest.approx(2.0, abs=1e-6)
    perp = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert float(normal_loss(n, perp, valid)) == pytest.approx(1.0, abs=1e-6)


def test_balanced_bce_weighs_classes_equally():
    target = jnp.zeros(100).at[:10].set(1.0)  # 10 % boundary pixels
    valid = jnp.ones(100, bool)
    logits = jnp.zeros(100)
    per_pos = jax.grad(lambda l: balanced_bce_loss(l, target, valid))(logits)
    # Total gradient pull of the positives equals that of the negatives despite 1:9 counts.
    np.testing.assert_allclose(float(per_pos[:10].sum()), -float(per_pos[10:].sum()), rtol=1e-5)
    # Confident correct predictions cost little; confident wrong ones a lot.
    good = jnp.where(target > 0, 10.0, -10.0)
    assert float(balanced_bce_loss(good, target, valid)) < 1e-3
    # wrong by 10 nats everywhere: 0.5 * (mean over positives + mean over negatives) = 10
    assert float(balanced_bce_loss(-good, target, valid)) == pytest.approx(10.0, rel=1e-3)
    # O(1) whatever the class ratio: log 2 at logits 0, for 10 % or 1 % positives alike.
    assert float(balanced_bce_loss(logits, target, valid)) == pytest.approx(np.log(2), rel=1e-5)
    rare = jnp.zeros(100).at[:1].set(1.0)
    assert float(balanced_bce_loss(logits, rare, valid)) == pytest.approx(np.log(2), rel=1e-5)
    # Invalid pixels are ignored.
    masked = valid.at[:10].set(False)
    assert float(balanced_bce_loss(-good, target, masked)) == pytest.approx(0.5 * 10.0, rel=1e-3)
