"""Fusion of probability volumes: p(k | u) proportional to p_KF(k | u) p_RF(k | u), renormalised per ray.

Each factor is floored at ``config.probability_floor``, so a volume never holds NaN, a negative value or
an all-zero ray. A log-likelihood enters as exp(log l - max log l): its largest factor is 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._config import FusionConfig


def safe_log(probabilities: Float[ArrayLike, "*shape"], config: FusionConfig) -> Float[Array, "*shape"]:
    """log(max(p, floor)): the log of a probability that can never be -inf."""
    return jnp.log(jnp.maximum(probabilities, config.probability_floor))


def fuse_log_likelihood(
    probabilities: Float[ArrayLike, "*shape K"],
    log_likelihood: Float[ArrayLike, "*shape K"],
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """softmax_k(log p_k + log l_k): multiply a (log) likelihood into a volume and renormalise.

    A NaN log-likelihood (from a NaN pose or intrinsics under a transformation, where the eager checks
    cannot run) counts as no information (0) and infinities are clipped, so the volume stays a
    distribution."""
    log_likelihood = jnp.where(jnp.isnan(log_likelihood), 0.0, jnp.clip(log_likelihood, -1e30, 1e30))
    # max(p, floor) exp(log l - max log l), renormalised: softmax(log max(p, floor) + log l) without the
    # log of p (one transcendental per bin, not two). Never all zero: at the ray's most likely bin the
    # factor is 1 and p is at least the floor.
    factor = jnp.exp(log_likelihood - jax.lax.stop_gradient(jnp.max(log_likelihood, axis=-1, keepdims=True)))
    q = jnp.maximum(probabilities, config.probability_floor) * factor
    return q / jnp.sum(q, axis=-1, keepdims=True)


def fuse(
    probabilities_a: Float[ArrayLike, "*shape K"],
    probabilities_b: Float[ArrayLike, "*shape K"],
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """p proportional to p_a p_b per ray (commutative; a uniform operand changes nothing).

    The product of the floored factors, renormalised: no log or exp at all, and exactly commutative in
    floating point. Never all zero: the largest bin of p_a (at least 1/K) times the floor of p_b."""

    def floored(p):
        return jnp.where(jnp.isnan(p), 1.0, jnp.maximum(p, config.probability_floor))

    q = floored(probabilities_a) * floored(probabilities_b)
    return q / jnp.sum(q, axis=-1, keepdims=True)
