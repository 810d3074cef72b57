"""Log-uniform depth bins: edges, geometric midpoints and the bin of a depth.

Bin k covers [e_k, e_{k+1}) with e_k = d_min (d_max / d_min)^(k / K); its depth value is the
geometric midpoint sqrt(e_k e_{k+1}), i.e. the midpoint in log-depth.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._config import FusionConfig


def bin_edges(config: FusionConfig) -> Float[Array, " edges"]:
    """The K + 1 bin edges in metres, log-uniform from min_depth to max_depth."""
    t = jnp.linspace(0.0, 1.0, config.num_bins + 1)
    return jnp.exp(jnp.log(config.min_depth) + t * (jnp.log(config.max_depth) - jnp.log(config.min_depth)))


def bin_depths(config: FusionConfig) -> Float[Array, " K"]:
    """The K bin depths (geometric midpoints of the edges), in metres."""
    e = jnp.log(bin_edges(config))
    return jnp.exp(0.5 * (e[:-1] + e[1:]))


def depth_to_bin(depth: Float[ArrayLike, "*shape"], config: FusionConfig) -> Int[Array, "*shape"]:
    """Index of the bin holding each depth, clipped to [0, K-1] (depths outside the range go to the ends)."""
    depth = jnp.asarray(depth)
    safe = jnp.where(depth > 0, depth, config.min_depth)
    u = (jnp.log(safe) - jnp.log(config.min_depth)) / (jnp.log(config.max_depth) - jnp.log(config.min_depth))
    return jnp.clip(jnp.floor(u * config.num_bins), 0, config.num_bins - 1).astype(jnp.int32)


def bin_log_width(config: FusionConfig) -> Float[Array, ""]:
    """Delta, the width of every bin in log-depth: log(max_depth / min_depth) / K."""
    return (jnp.log(config.max_depth) - jnp.log(config.min_depth)) / config.num_bins


def scale_depth_distribution(
    probabilities: Float[ArrayLike, "*shape K"], factor: Float[ArrayLike, ""], config: FusionConfig
) -> Float[Array, "*shape K"]:
    """The distribution of ``factor`` x d when d has the per-bin distribution ``probabilities``.

    In log-depth a scale is a shift by s = log(factor) / Δ bins (Δ the log-width of a bin). Bin i's mass
    moves to position t_i = clip(i + s, 0, K - 1) and is split linearly between the two bins around it,
    M_ij = max(0, 1 - |j - t_i|), so every ray still sums to 1 (mass shifted past an end piles up in the
    end bin, as ``depth_to_bin`` clips). Used to map a network's prediction for its canonical focal
    length to the camera's: d = d_c f_x / f_c. Differentiable in ``factor`` and the probabilities.
    """
    k = config.num_bins
    s = jnp.log(jnp.asarray(factor, jnp.float32)) / bin_log_width(config)
    idx = jnp.arange(k, dtype=jnp.float32)
    t = jnp.clip(idx + s, 0.0, k - 1.0)
    m = jnp.maximum(0.0, 1.0 - jnp.abs(idx[None, :] - t[:, None]))
    return jnp.asarray(probabilities) @ m
