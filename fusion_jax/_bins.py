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
