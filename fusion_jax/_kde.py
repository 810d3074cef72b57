"""Gaussian kernel density estimate of each pixel's depth from its discrete distribution.

    f_i(d) = sum_k p_ik N(d; d_k, sigma),   log f_i(d) = logsumexp_k(log p_ik - (d - d_k)^2 / 2 sigma^2)
                                                          - log(sigma sqrt(2 pi))

with d_k the bin depths (geometric midpoints) and sigma = config.kde_sigma (metres). The full sum over
all K bins is used: with log-uniform bins a fixed window of bins cannot cover +-5 sigma near the camera
(0.5 m spans ~30 bins at 0.5 m depth), so truncation would not match the full sum to 1e-6 everywhere.
The extraction evaluates it and its slope at every solver step: ``_kernel_sums`` computes both in one
pass, 2.7 ms for the 256x192x64 volume on the 2-core CPU against 5.4 ms for logsumexp and its autodiff.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_depths, depth_to_bin
from ._compile import jit
from ._config import FusionConfig
from ._fusion import safe_log


def _kernel_terms(log_probabilities, depth, config: FusionConfig):
    """a_k = log p_k - z_k^2 / 2 with z_k = (d - d_k) / sigma, and the max-shifted weights exp(a_k - m)."""
    z = (depth[..., None] - bin_depths(config)) / config.kde_sigma
    a = log_probabilities - 0.5 * z * z
    m = jax.lax.stop_gradient(jnp.max(a, axis=-1, keepdims=True))
    e = jnp.exp(a - m)
    return z, m[..., 0], e, jnp.sum(e, axis=-1)


def _kernel_sums(log_probabilities, depth, config: FusionConfig):
    """The shift m, the weights e_k = exp(a_k - m) and the sums s = sum_k e_k, t = sum_k e_k d_k.

    m is a_k at the bin holding d (``depth_to_bin``), not max_k a_k: a gather per pixel instead of a
    pass over the volume. Safe in float32: that bin's own weight is 1 (so s >= 1), and no weight
    exceeds exp(71) (log p is at least log of the fusion floor, 1e-12, and no bin is more than one bin
    width nearer to d than the bin holding it; log-uniform bins are at most 0.93 m = 9.3 sigma apart at
    12 m). Both sums come from one (pixels, K) x (K, 2) product, about 3x faster on XLA:CPU than two
    reductions over K; HIGHEST precision so that no backend rounds the product to TF32 or bf16.
    """
    depths = bin_depths(config)
    k = depth_to_bin(depth, config)
    z_k = (depth - depths[k]) / config.kde_sigma
    log_p_k = jnp.take_along_axis(log_probabilities, k[..., None], axis=-1)[..., 0]
    m = jax.lax.stop_gradient(log_p_k - 0.5 * z_k * z_k)
    z = (depth[..., None] - depths) / config.kde_sigma
    e = jnp.exp(log_probabilities - 0.5 * z * z - m[..., None])
    basis = jnp.stack([jnp.ones_like(depths), depths], axis=-1)  # (K, 2)
    sums = jnp.matmul(e, basis, precision=jax.lax.Precision.HIGHEST)
    return m, e, sums[..., 0], sums[..., 1]


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _log_kernel_sum(log_probabilities, depth, config: FusionConfig):
    """logsumexp_k(log p_k - z_k^2 / 2), z_k = (d - d_k) / sigma."""
    m, _, s, _ = _kernel_sums(log_probabilities, depth, config)
    return m + jnp.log(s)


def _log_kernel_sum_jvp(config, primals, tangents):
    # A hand-written JVP instead of autodiff through logsumexp: one pass of exponentials gives the value
    # and the kernel weights w_k = e_k / s (a softmax) for both tangents. d/dd = -sum_k w_k z_k / sigma
    # = -(d s - t) / (s sigma^2), from the two sums. Symbolic zeros skip the log p tangent when only the
    # depth is differentiated (every solver step).
    log_probabilities, depth = primals
    t_log_p, t_depth = tangents
    m, e, s, t = _kernel_sums(log_probabilities, depth, config)
    out = m + jnp.log(s)
    tangent = jnp.zeros_like(out)
    if not isinstance(t_depth, SymbolicZero):
        tangent = tangent - (depth * s - t) / (s * config.kde_sigma**2) * t_depth
    if not isinstance(t_log_p, SymbolicZero):
        tangent = tangent + jnp.sum(e * t_log_p, axis=-1) / s
    return out, tangent


_log_kernel_sum.defjvp(_log_kernel_sum_jvp, symbolic_zeros=True)


def kde_neg_log_pdf_curvature(
    log_probabilities: Float[ArrayLike, "*pixels K"], depth: Float[ArrayLike, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """d^2/dd^2 of -log f_i at d_i: (1 - Var_w[z]) / sigma^2, w_k the kernel weights (a softmax).

    Bounded above by 1 / sigma^2 (one Gaussian's curvature); negative between well separated modes.
    """
    z, _, e, s = _kernel_terms(log_probabilities, depth, config)
    mean = jnp.sum(e * z, axis=-1) / s
    var = jnp.sum(e * z * z, axis=-1) / s - mean * mean
    return jax.lax.stop_gradient((1.0 - var) / config.kde_sigma**2)


def kde_log_pdf_from_log(
    log_probabilities: Float[ArrayLike, "*pixels K"], depth: Float[ArrayLike, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """log f_i(d_i) from precomputed log p (so an optimiser takes the log once, not every step)."""
    return _log_kernel_sum(log_probabilities, depth, config) - jnp.log(
        config.kde_sigma * jnp.sqrt(2.0 * jnp.pi)
    )


@jit
def kde_log_pdf(
    probabilities: Float[ArrayLike, "*pixels K"], depth: Float[ArrayLike, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """log f_i(d_i), the log of the smoothed density of each pixel's depth at ``depth``."""
    return kde_log_pdf_from_log(safe_log(probabilities, config), depth, config)


@jit
def kde_pdf(
    probabilities: Float[ArrayLike, "*pixels K"], depth: Float[ArrayLike, "*pixels"], config: FusionConfig
) -> Float[Array, "*pixels"]:
    """f_i(d_i) = sum_k p_ik N(d_i; d_k, sigma)."""
    return jnp.exp(kde_log_pdf(probabilities, depth, config))
