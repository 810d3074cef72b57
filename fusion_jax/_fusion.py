"""Fusion of probability volumes: p(k | u) proportional to p_KF(k | u) p_RF(k | u), renormalised per ray.

Computed in log space, with each factor floored at ``config.probability_floor`` before the log, so a
volume never holds NaN, a negative value or an all-zero ray (the softmax keeps the largest bin >= 1/K).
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
    return jax.nn.softmax(safe_log(probabilities, config) + log_likelihood, axis=-1)


def fuse(
    probabilities_a: Float[ArrayLike, "*shape K"],
    probabilities_b: Float[ArrayLike, "*shape K"],
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """p proportional to p_a p_b per ray (commutative; a uniform operand changes nothing)."""
    return fuse_log_likelihood(probabilities_a, safe_log(probabilities_b, config), config)
