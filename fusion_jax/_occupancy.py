"""Keyframe warping through occupancy (the paper's discrete variant of Loop et al., 3DV 2016).

Depth distribution -> occupancy, with p(S_k = 1 | k* = j) = 0 (k < j), 1 (k = j), 1/2 (k > j):

    S_k = sum_j p_j p(S_k = 1 | k* = j) = p_k + 1/2 sum_{j<k} p_j

Occupancy -> distribution (the first occupied voxel along the ray), renormalised per ray:

    p_k proportional to prod_{j<k} (1 - S_j) S_k

The pair is exact for a concentrated (one-hot) ray; for a spread ray the second map is not the inverse
of the first (it favours the nearer mass), as in the paper. Warping looks each voxel of the new keyframe
(pixel u, bin k at depth d_k) up in the old keyframe's grid by trilinear interpolation in (u, v, bin),
with space the old grid does not cover (outside its image or depth range, behind its camera) set to
``config.unknown_occupancy`` (0.01).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_depths
from ._camera import Intrinsics
from ._config import FusionConfig
from ._fusion import safe_log
from ._image import bilinear_taps
from ._photometric import warp_coordinates


def distribution_to_occupancy(probabilities: Float[ArrayLike, "*pixels K"]) -> Float[Array, "*pixels K"]:
    """S_k = p_k + 1/2 sum_{j<k} p_j."""
    before = jnp.cumsum(probabilities, axis=-1) - probabilities
    return jnp.clip(probabilities + 0.5 * before, 0.0, 1.0)


def occupancy_to_distribution(
    occupancy: Float[ArrayLike, "*pixels K"], config: FusionConfig
) -> Float[Array, "*pixels K"]:
    """p_k proportional to prod_{j<k} (1 - S_j) S_k, in log space and renormalised per ray."""
    log_free = safe_log(1.0 - occupancy, config)
    log_free_before = jnp.cumsum(log_free, axis=-1) - log_free
    return jax.nn.softmax(log_free_before + safe_log(occupancy, config), axis=-1)


def continuous_bin(depth: Float[ArrayLike, "*shape"], config: FusionConfig) -> Float[Array, "*shape"]:
    """Fractional bin coordinate of a depth: bin k's midpoint maps to k (log-linear)."""
    safe = jnp.maximum(depth, 1e-9)
    t = (jnp.log(safe) - jnp.log(config.min_depth)) / (jnp.log(config.max_depth) - jnp.log(config.min_depth))
    return t * config.num_bins - 0.5


def warp_occupancy(
    occupancy: Float[ArrayLike, "H W K"],
    intrinsics: Intrinsics,
    old_from_new: jaxlie.SE3,
    config: FusionConfig,
) -> Float[Array, "H W K"]:
    """Resample an old keyframe's occupancy grid into a new keyframe (T_old,new maps new-camera points)."""
    h, w, k = occupancy.shape
    depth = jnp.broadcast_to(bin_depths(config).astype(occupancy.dtype), (h, w, k))
    u, v, z = warp_coordinates(depth, intrinsics, old_from_new)
    taps = bilinear_taps(u, v, h, w)
    inside = taps.valid & (z >= config.min_depth) & (z <= config.max_depth)
    # Between the range ends and the outermost bin midpoints the nearest bin slice is used.
    b = jnp.clip(continuous_bin(z, config), 0.0, k - 1.0)
    b0 = jnp.clip(jnp.floor(b), 0.0, k - 2.0)
    fb = b - b0
    # Trilinear: bilinear in (u, v) on the two bin slices around b, gathering single voxels from the
    # flat grid (the pixel index times K plus the bin), never whole rays.
    flat = occupancy.reshape(-1)
    base = taps.index * k + b0.astype(jnp.uint32)  # unsigned, as the taps' index (bilinear_taps)
    value = _trilinear(flat, base, taps.fu, taps.fv, fb, w * k, k)
    return jnp.where(inside, value, config.unknown_occupancy)


def _trilinear(flat, base, fu, fv, fb, row_stride: int, pixel_stride: int):
    """Interpolate a flat (H, W, K) grid at base + (u, v, bin) fractions."""

    def at(offset):
        return flat[base + offset] * (1 - fb) + flat[base + offset + 1] * fb

    top = at(0) * (1 - fu) + at(pixel_stride) * fu
    bottom = at(row_stride) * (1 - fu) + at(row_stride + pixel_stride) * fu
    return top * (1 - fv) + bottom * fv


def warp_distribution(
    probabilities: Float[ArrayLike, "H W K"],
    intrinsics: Intrinsics,
    old_from_new: jaxlie.SE3,
    config: FusionConfig,
) -> Float[Array, "H W K"]:
    """An old keyframe's depth distribution seen from a new keyframe: to occupancy, warp, back."""
    occupancy = warp_occupancy(distribution_to_occupancy(probabilities), intrinsics, old_from_new, config)
    return occupancy_to_distribution(occupancy, config)
