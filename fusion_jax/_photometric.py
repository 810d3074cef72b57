"""DTAM-style photometric likelihood of each depth bin, for one reference frame.

For keyframe pixel u and bin depth d_k, the keyframe point X = d_k K^-1 [u, 1] is moved into the
reference camera (X_r = T_rk X) and projected; the normalised reference image is sampled there
(bilinear) and compared with the normalised keyframe image, and the squared differences are summed
over the 3x3 patch around u (each patch pixel warped along its own ray at the same depth d_k):

    SSD_k(u) = 9 / n(u) * sum_{v in 3x3(u), valid} || I_r(pi(T_rk d_k K^-1 v)) - I_k(v) ||^2

A sample is valid when it lands inside the reference image and in front of its camera; n(u) counts the
valid patch samples, and the centre sample must be valid for SSD_k(u) to count.

The per-ray probability is a softmax of the negative error: p_RF(k | u) = softmax_k(-SSD_k / T). The
paper "scales the negative of the squared error so that it sums to one over the ray"; a softmax is the
map that keeps every bin positive (so fusion can never zero a ray) and is the likelihood of a Gaussian
photometric noise model with variance T / 2. Invalid bins get the ray's log-mean likelihood over its
valid bins (neither favoured nor ruled out), and a ray with no valid bin gets the uniform factor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Bool, Float

from ._bins import bin_depths
from ._camera import Intrinsics
from ._config import FusionConfig
from ._image import bilinear_taps, box_sum_3x3, normalise_image

# A finite stand-in for -inf so masked logsumexp stays differentiable (no inf - inf in the backward pass).
_NEG = -1e30


def warp_coordinates(
    depth: Float[ArrayLike, "H W *D"],
    intrinsics: Intrinsics,
    reference_from_keyframe: jaxlie.SE3,
    reference_intrinsics: Intrinsics | None = None,
) -> tuple[Float[Array, "H W *D"], Float[Array, "H W *D"], Float[Array, "H W *D"]]:
    """(u, v, z): where each keyframe pixel at each of its depth hypotheses lands in the reference image,
    and its depth there (z <= 0: behind the camera, u and v meaningless). ``depth`` is (H, W) or (H, W, D).

    ``intrinsics`` are the keyframe's (its rays); the reference image is projected with
    ``reference_intrinsics`` (None: the keyframe's, one camera for both), so frames of different cameras
    (a COLMAP model with one camera per image) compare without resampling either image."""
    projection = intrinsics if reference_intrinsics is None else reference_intrinsics
    h, w = depth.shape[:2]
    rays = intrinsics.rays(h, w)
    rotation = reference_from_keyframe.rotation().as_matrix()
    t = reference_from_keyframe.translation()
    extra = (None,) * (depth.ndim - 2)
    # R K^-1 u per pixel, then X_r = d R K^-1 u + t per hypothesis: explicit broadcasting, because a
    # (..., 3) @ (3, 3) matmul with a tiny contraction is slow on XLA:CPU.
    rotated = [sum(rays[..., j] * rotation[i, j] for j in range(3))[(...,) + extra] for i in range(3)]
    x, y, z = (depth * rotated[i] + t[i] for i in range(3))
    safe_z = jnp.where(z > 1e-6, z, 1e-6)
    return projection.fx * x / safe_z + projection.cx, projection.fy * y / safe_z + projection.cy, z


def patch_ssd(
    keyframe_normalised: Float[ArrayLike, "H W C"],
    reference_normalised: Float[ArrayLike, "H W C"],
    depth: Float[ArrayLike, "H W *D"],
    intrinsics: Intrinsics,
    reference_from_keyframe: jaxlie.SE3,
    reference_intrinsics: Intrinsics | None = None,
) -> tuple[Float[Array, "H W *D"], Bool[Array, "H W *D"]]:
    """3x3 SSD between the keyframe and the reference warped at each depth hypothesis, and its validity
    (``reference_intrinsics`` as in ``warp_coordinates``)."""
    u, v, z = warp_coordinates(depth, intrinsics, reference_from_keyframe, reference_intrinsics)
    return _patch_ssd_at(keyframe_normalised, reference_normalised, u, v, z)


def _patch_ssd_at(keyframe_normalised, reference_normalised, u, v, z):
    """``patch_ssd`` at the reference coordinates (u, v) and depths z of ``warp_coordinates``."""
    h, w, channels = keyframe_normalised.shape
    taps = bilinear_taps(u, v, h, w)
    ok = (z > 1e-6) & taps.valid
    extra = (None,) * (u.ndim - 2)
    squared = sum(
        (taps.sample(reference_normalised[..., c]) - keyframe_normalised[(..., c) + extra]) ** 2
        for c in range(channels)
    )
    squared = jnp.where(ok, squared, 0.0)
    count = box_sum_3x3(ok.astype(squared.dtype))
    ssd = box_sum_3x3(squared) * 9.0 / jnp.maximum(count, 1.0)
    return ssd, ok


def photometric_cost_volume(
    keyframe_image: Float[ArrayLike, "H W C"],
    reference_image: Float[ArrayLike, "H W C"],
    intrinsics: Intrinsics,
    reference_from_keyframe: jaxlie.SE3,
    config: FusionConfig,
) -> tuple[Float[Array, "H W K"], Bool[Array, "H W K"]]:
    """SSD_k(u) for every keyframe pixel and bin midpoint depth, with its validity mask."""
    return normalised_cost_volume(
        normalise_image(keyframe_image),
        normalise_image(reference_image),
        intrinsics,
        reference_from_keyframe,
        config,
    )


def normalised_cost_volume(
    keyframe_normalised: Float[ArrayLike, "H W C"],
    reference_normalised: Float[ArrayLike, "H W C"],
    intrinsics: Intrinsics,
    reference_from_keyframe: jaxlie.SE3,
    config: FusionConfig,
    reference_intrinsics: Intrinsics | None = None,
) -> tuple[Float[Array, "H W K"], Bool[Array, "H W K"]]:
    """``photometric_cost_volume`` of already-normalised images (``reference_intrinsics`` as in
    ``warp_coordinates``).

    Computed for all pixels and bins at once in (H, W, K) layout (vectorised over pixels and bins;
    building planes with vmap and transposing costs more than the whole warp on CPU). The mapper
    normalises in a separate jit: compiled together with the normalisation, XLA:CPU runs this
    kernel about 2x slower (measured at 256x192x64)."""
    grid = _bin_grid(*keyframe_normalised.shape[:2], config, keyframe_normalised.dtype)
    u, v, z = warp_coordinates(grid, intrinsics, reference_from_keyframe, reference_intrinsics)
    return _patch_ssd_at(keyframe_normalised, reference_normalised, u, v, z)


def normalised_cost_volume_and_steps(
    keyframe_normalised: Float[ArrayLike, "H W C"],
    reference_normalised: Float[ArrayLike, "H W C"],
    intrinsics: Intrinsics,
    reference_from_keyframe: jaxlie.SE3,
    config: FusionConfig,
    reference_intrinsics: Intrinsics | None = None,
) -> tuple[Float[Array, "H W K"], Bool[Array, "H W K"], Float[Array, "H W K"]]:
    """``normalised_cost_volume`` and ``epipolar_steps`` from one warp of the bin depths (both need the
    same reference coordinates of every pixel and bin)."""
    grid = _bin_grid(*keyframe_normalised.shape[:2], config, keyframe_normalised.dtype)
    u, v, z = warp_coordinates(grid, intrinsics, reference_from_keyframe, reference_intrinsics)
    ssd, valid = _patch_ssd_at(keyframe_normalised, reference_normalised, u, v, z)
    return ssd, valid, _steps_between_bins(u, v, z)


def _bin_grid(h: int, w: int, config: FusionConfig, dtype=jnp.float32) -> Float[Array, "H W K"]:
    """Every pixel's bin depths, (H, W, K)."""
    return jnp.broadcast_to(bin_depths(config).astype(dtype), (h, w, config.num_bins))


def epipolar_steps(
    intrinsics: Intrinsics, reference_from_keyframe: jaxlie.SE3, config: FusionConfig
) -> Float[Array, "H W K"]:
    """How far (in reference pixels) each keyframe pixel's projection moves from bin k to bin k + 1.

    step_k(u) = || pi(T_rk d_{k+1} K^-1 u) - pi(T_rk d_k K^-1 u) ||, the parallax one bin of depth
    makes (the last bin repeats its neighbour's); 0 where either depth is behind the reference camera.
    A ray whose steps are far below a pixel cannot tell its bins apart, however low their SSD: it is
    what ``FusionCalibration.parallax_scale`` weighs each frame's evidence by."""
    grid = _bin_grid(config.height, config.width, config)
    return _steps_between_bins(*warp_coordinates(grid, intrinsics, reference_from_keyframe))


def _steps_between_bins(u, v, z):
    """``epipolar_steps`` from the reference coordinates (u, v) and depths z of every bin (last axis)."""
    ahead = (z[..., 1:] > 1e-6) & (z[..., :-1] > 1e-6)
    step = jnp.where(ahead, jnp.hypot(jnp.diff(u, axis=-1), jnp.diff(v, axis=-1)), 0.0)
    return jnp.concatenate([step, step[..., -1:]], axis=-1)


def photometric_logits(
    ssd: Float[ArrayLike, "*shape K"],
    valid: Bool[ArrayLike, "*shape K"],
    config: FusionConfig,
    temperature: Float[ArrayLike, ""] | float | None = None,
) -> Float[Array, "*shape K"]:
    """-SSD_k / T per bin, with the neutral value (the ray's log-mean likelihood over its valid bins)
    for invalid bins and 0 for rays with no valid bin: the photometric log-likelihood up to a per-ray
    constant, which fusion's renormalisation removes (so the mapper skips the log-softmax).

    T is ``config.photometric_temperature`` unless ``temperature`` (e.g. a traced, fitted value) is given."""
    logits = -ssd / (config.photometric_temperature if temperature is None else temperature)
    # The count as a float sum and the logsumexp written out (the same values): XLA:CPU otherwise turns
    # the int count and logsumexp's own max into separate (H, W, K) passes (~7% of add_frame).
    count = jnp.sum(valid.astype(logits.dtype), axis=-1, keepdims=True)
    masked = jnp.where(valid, logits, _NEG)
    m = jax.lax.stop_gradient(jnp.max(masked, axis=-1, keepdims=True))
    log_mean = (
        m + jnp.log(jnp.sum(jnp.exp(masked - m), axis=-1, keepdims=True)) - jnp.log(jnp.maximum(count, 1.0))
    )
    logits = jnp.where(valid, logits, log_mean)
    return jnp.where(count > 0, logits, 0.0)


def photometric_log_likelihood(
    ssd: Float[ArrayLike, "*shape K"],
    valid: Bool[ArrayLike, "*shape K"],
    config: FusionConfig,
    temperature: Float[ArrayLike, ""] | float | None = None,
) -> Float[Array, "*shape K"]:
    """log p_RF = log softmax_k(-SSD_k / T), with the neutral factor for invalid bins and rays."""
    return jax.nn.log_softmax(photometric_logits(ssd, valid, config, temperature), axis=-1)


def masked_ssd(
    ssd: Float[ArrayLike, "*shape K"], valid: Bool[ArrayLike, "*shape K"]
) -> Float[Array, "*shape K"]:
    """SSD_k with +inf at the bins that are not valid (or whose SSD is NaN, e.g. under a NaN pose):
    the cost volume and its validity in one float array, which ``fuse_masked_ssd`` reads."""
    ssd = jnp.asarray(ssd)
    return jnp.where(jnp.asarray(valid) & ~jnp.isnan(ssd), ssd, jnp.inf)


def masked_exponentials(
    masked: Float[ArrayLike, "*shape K"], temperature
) -> tuple[
    Bool[Array, "*shape K"], Float[Array, "*shape 1"], Float[Array, "*shape K"], Float[Array, "*shape K"]
]:
    """(valid, n, x, e) of a ``masked_ssd``: the valid bins, their count per ray, x_k = (s - SSD_k) / T
    with s the ray's smallest valid SSD (0 at invalid bins) and e_k = exp(x_k) (exactly 0 at invalid bins).

    x and e are finite everywhere (no inf - inf, also on a ray with no valid bin), so derivatives in T
    and the SSD stay finite through the branches that are not selected."""
    masked = jnp.asarray(masked)
    valid = masked < jnp.inf
    count = jnp.sum(jnp.where(valid, 1.0, 0.0), axis=-1, keepdims=True)
    best = jnp.where(count > 0, jnp.min(masked, axis=-1, keepdims=True), 0.0)
    x = jnp.where(valid, best - masked, 0.0) / temperature
    return valid, count, x, jnp.where(valid, jnp.exp(x), 0.0)


def masked_photometric_logits(
    masked: Float[ArrayLike, "*shape K"], config: FusionConfig
) -> Float[Array, "*shape K"]:
    """``photometric_logits`` of a ``masked_ssd`` (+inf marks an invalid bin), shifted per ray so that
    its best valid bin is 0: x_k = (s - SSD_k) / T (s the ray's smallest valid SSD) at the valid bins, the
    log-mean log(sum(exp x) / n) at the invalid ones, 0 on a ray with no valid bin. The same values as
    ``photometric_logits`` up to the per-ray constant s / T (fusion renormalises each ray), from the one
    pass of ``masked_exponentials``: the mapper's update no longer needs the max, the count and the
    logsumexp of ``photometric_logits`` as separate (H, W, K) passes, which XLA:CPU writes out one by
    one (``make bench`` records the update's time)."""
    valid, count, x, e = masked_exponentials(masked, config.photometric_temperature)
    # sum(e) >= 1 where count > 0 (e = 1 at the best valid bin): the log is finite; 0 elsewhere.
    neutral = jnp.log(jnp.maximum(jnp.sum(e, axis=-1, keepdims=True), 1.0) / jnp.maximum(count, 1.0))
    return jnp.where(valid, x, jnp.where(count > 0, neutral, 0.0))


def fuse_masked_ssd(
    probabilities: Float[ArrayLike, "*shape K"], masked: Float[ArrayLike, "*shape K"], config: FusionConfig
) -> Float[Array, "*shape K"]:
    """``fuse_photometric`` of a ``masked_ssd`` (+inf marks an invalid bin).

    With s the ray's smallest valid SSD (a plain minimum: invalid bins are +inf), e_k = exp((s - SSD_k) /
    T) is 1 at the best valid bin and exactly 0 at the invalid ones, so the sum of e is the valid bins'
    sum without a mask. XLA:CPU writes out every array it reduces: reading one float array instead of an
    SSD and a boolean mask (whose masked maximum was one more written array) took the mapper's update
    from about 17 to 14 ms at 256x192x64 on the 2-core CPU.
    """
    valid, count, _, e = masked_exponentials(masked, config.photometric_temperature)
    # e <= 1 at every bin and 1 at the best valid one: the ray's sum is at least max(p, floor) > 0.
    neutral = jnp.sum(e, axis=-1, keepdims=True) / jnp.maximum(count, 1.0)
    likelihood = jnp.where(valid, e, jnp.where(count > 0, neutral, 1.0))
    q = jnp.maximum(probabilities, config.probability_floor) * likelihood
    return q / jnp.sum(q, axis=-1, keepdims=True)


def fuse_photometric(
    probabilities: Float[ArrayLike, "*shape K"],
    ssd: Float[ArrayLike, "*shape K"],
    valid: Bool[ArrayLike, "*shape K"],
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """p(k) proportional to max(p(k), floor) l(k), l = exp(``photometric_logits``): the paper's update,
    ``fuse_log_likelihood(p, photometric_logits(ssd, valid))`` to float rounding, in one pass.

    With e_k = exp(-SSD_k / T - m) (m the ray's largest valid logit) the neutral factor of an invalid
    bin, exp(log-mean), is the mean of e over the valid bins, so one exponential per bin gives both, and
    the product needs no log of p: about 1.5x faster than the log-domain pair on XLA:CPU. A NaN SSD (a
    NaN pose under a transformation) counts as an invalid bin; a ray with no valid bin keeps p.
    Computed as ``fuse_masked_ssd(probabilities, masked_ssd(ssd, valid), config)``.
    """
    return fuse_masked_ssd(probabilities, masked_ssd(ssd, valid), config)
