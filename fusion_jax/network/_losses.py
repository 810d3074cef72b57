"""Training losses: the ordinal depth loss (paper eq. 1), cosine normal loss, class-balanced BCE."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int


def _masked_mean(per_pixel: Float[Array, "*s"], valid: Bool[Array, "*s"]) -> Float[Array, ""]:
    w = valid.astype(per_pixel.dtype)
    return jnp.sum(jnp.where(valid, per_pixel, 0.0)) / jnp.maximum(jnp.sum(w), 1.0)


def ordinal_loss_per_pixel(
    logits: Float[ArrayLike, "*s K"], target: Int[ArrayLike, "*s"]
) -> Float[Array, "*s"]:
    """Eq. 1 per pixel: -[sum_{k<=k*} log P(k*>=k) + sum_{k>k*} log(1 - P(k*>=k))].

    P(k* >= k) is the reverse cumulative sum of softmax(logits). Computed in log space with the
    logsumexp shift: with e_j = exp(l_j - max l), log P(k*>=k) = log sum_{j>=k} e_j - log sum_j e_j, and
    log(1 - P(k*>=k)) = log P(k* < k) = log sum_{j<k} e_j - log sum_j e_j, a direct sum (never a
    difference, so no cancellation near P = 1). The partial sums are one K x K triangular matmul
    (much faster on CPU than a cumulative scan). Sums are floored at the smallest normal float, so a
    tail more than ~87 nats below the mode costs a bounded, finite amount instead of inf/NaN.
    """
    k = logits.shape[-1]
    logits = logits.astype(jnp.float32)
    m = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
    e = jnp.exp(logits - m)
    idx = jnp.arange(k)
    upper = (idx[:, None] >= idx[None, :]).astype(e.dtype)  # upper[j, k] = 1 if j >= k
    lower = (idx[:, None] < idx[None, :]).astype(e.dtype)  # lower[j, k] = 1 if j < k
    tiny = jnp.finfo(jnp.float32).tiny
    log_z = jnp.log(jnp.sum(e, axis=-1, keepdims=True))
    log_ge = jnp.log(jnp.maximum(e @ upper, tiny)) - log_z
    log_lt = jnp.log(jnp.maximum(e @ lower, tiny)) - log_z
    below = idx <= target[..., None]
    return -jnp.sum(jnp.where(below, log_ge, log_lt), axis=-1)


def ordinal_loss(
    logits: Float[ArrayLike, "*s K"], target: Int[ArrayLike, "*s"], valid: Bool[ArrayLike, "*s"]
) -> Float[Array, ""]:
    """Ordinal loss (eq. 1) averaged over valid pixels."""
    return _masked_mean(ordinal_loss_per_pixel(logits, target), valid)


def normal_loss(
    pred: Float[ArrayLike, "*s 3"], target: Float[ArrayLike, "*s 3"], valid: Bool[ArrayLike, "*s"]
) -> Float[Array, ""]:
    """Mean of 1 - cos(angle) between predicted and ground-truth normals over valid pixels."""
    pn = pred / jnp.sqrt(jnp.sum(pred**2, -1, keepdims=True) + 1e-12)
    tn = target / jnp.sqrt(jnp.sum(target**2, -1, keepdims=True) + 1e-12)
    return _masked_mean(1.0 - jnp.sum(pn * tn, -1), valid)


def balanced_bce_loss(
    logits: Float[ArrayLike, "*s"], target: Float[ArrayLike, "*s"], valid: Bool[ArrayLike, "*s"]
) -> Float[Array, ""]:
    """Class-balanced binary cross-entropy for (soft) boundary targets in [0, 1].

    The mean BCE over the boundary pixels and the mean over the non-boundary pixels (valid ones, soft
    targets weighting each pixel into both classes), averaged: 0.5 (mean_pos + mean_neg). The rare
    boundary class counts as much as the rest, and the loss keeps its O(1) scale (log 2 for logits 0)
    whatever the class ratio.
    """
    w = valid.astype(logits.dtype)
    wp, wn = target * w, (1.0 - target) * w
    pos = jnp.sum(wp * -jax.nn.log_sigmoid(logits)) / jnp.maximum(jnp.sum(wp), 1e-6)
    neg = jnp.sum(wn * -jax.nn.log_sigmoid(-logits)) / jnp.maximum(jnp.sum(wn), 1e-6)
    return 0.5 * (pos + neg)
