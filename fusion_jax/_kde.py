"""Gaussian kernel density estimate of each pixel's depth from its discrete distribution.

    f_i(d) = sum_k p_ik N(d; d_k, sigma),   log f_i(d) = logsumexp_k(log p_ik - (d - d_k)^2 / 2 sigma^2)
                                                          - log(sigma sqrt(2 pi))

with d_k the bin depths (geometric midpoints) and sigma = config.kde_sigma (metres). The full sum over
all K bins is used: with log-uniform bins a fixed window of bins cannot cover +-5 sigma near the camera
(0.5 m spans ~30 bins at 0.5 m depth), so truncation would not match the full sum to 1e-6 everywhere.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._bins import bin_depths
from ._config import FusionConfig
from ._fusion import safe_log


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _log_kernel_sum(log_probabilities, depth, config: FusionConfig):
    """logsumexp_k(log p_k - z_k^2 / 2), z_k = (d - d_k) / sigma."""
    z = (depth[..., None] - bin_depths(config)) / config.kde_sigma
    return jax.nn.logsumexp(log_probabilities - 0.5 * z * z, axis=-1)


@_log_kernel_sum.defjvp
def _log_kernel_sum_jvp(config, primals, tangents):
    # One hand-written JVP instead of autodiff through logsumexp: the kernel weights w_k (a softmax) are
    # computed once and reused for both tangents, which halves the cost of a gradient on CPU.
    log_probabilities, depth = primals
    t_log_p, t_depth = tangents
    z = (depth[..., None] - bin_depths(config)) / config.kde_sigma
    a = log_probabilities - 0.5 * z * z
    out = jax.nn.logsumexp(a, axis=-1)
    w = jnp.exp(a - out[..., None])
    d_depth = -jnp.sum(w * z, axis=-1) / config.kde_sigma
    return out, jnp.sum(w * t_log_p, axis=-1) + d_depth * t_depth


def kde_log_pdf_from_log(
    log_probabilities: Float[Array, "*pixels K"], depth: Float[Array, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """log f_i(d_i) from precomputed log p (so an optimiser takes the log once, not every step)."""
    return _log_kernel_sum(log_probabilities, depth, config) - jnp.log(
        config.kde_sigma * jnp.sqrt(2.0 * jnp.pi)
    )


def kde_log_pdf(
    probabilities: Float[Array, "*pixels K"], depth: Float[Array, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """log f_i(d_i), the log of the smoothed density of each pixel's depth at ``depth``."""
    return kde_log_pdf_from_log(safe_log(probabilities, config), depth, config)


def kde_pdf(
    probabilities: Float[Array, "*pixels K"], depth: Float[Array, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """f_i(d_i) = sum_k p_ik N(d_i; d_k, sigma)."""
    return jnp.exp(kde_log_pdf(probabilities, depth, config))
