"""Per-ray summaries of a probability volume's uncertainty: the std of depth and the entropy.

mean_i = sum_k p_ik d_k,   std_i = sqrt(sum_k p_ik (d_k - mean_i)^2)      (metres, bin depths d_k)
H_i = -sum_k p_ik log p_ik                                                   (nats; log K when uniform)
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_depths
from ._compile import jit
from ._config import FusionConfig


def _normalised(probabilities: Float[ArrayLike, "*shape K"]) -> Float[Array, "*shape K"]:
    p = jnp.clip(jnp.asarray(probabilities), 0.0, None)
    return p / jnp.maximum(jnp.sum(p, axis=-1, keepdims=True), 1e-30)


@jit
def depth_std(probabilities: Float[ArrayLike, "*shape K"], config: FusionConfig) -> Float[Array, "*shape"]:
    """The standard deviation of depth under each ray's distribution over the bin depths, in metres."""
    p = _normalised(probabilities)
    d = bin_depths(config)
    mean = jnp.sum(p * d, axis=-1, keepdims=True)
    return jnp.sqrt(jnp.sum(p * (d - mean) ** 2, axis=-1))


@jit
def entropy(probabilities: Float[ArrayLike, "*shape K"]) -> Float[Array, "*shape"]:
    """-sum_k p_k log p_k per ray, in nats (0 for a one-hot ray, log K for a uniform one)."""
    p = _normalised(probabilities)
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)
