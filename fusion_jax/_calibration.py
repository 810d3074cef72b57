"""Calibrated likelihoods for the fusion: a tempered prior with a uniform floor, and a tempered,
outlier-robust, dependence-discounted photometric term.

The paper multiplies the network's distribution by one photometric likelihood per reference frame,

    p(k | u) proportional to p_net(k) prod_n softmax_k(-SSD_nk / T),

which treats the network as calibrated and the frames' errors as independent. Neither holds: the same
keyframe patch is compared with every frame, and a specular or occluded patch is wrong in all of them.
``FusionCalibration`` replaces each factor by a fitted one:

    prior:        q(k)    = (1 - alpha) softmax_k(log p_net(k) / tau) + alpha / K
    frame n:      l_n(k)  = (1 - eps) softmax_k(-SSD_nk / T) + eps / K          (invalid bins: neutral)
    fusion:       log p(k) = log q(k) + gamma log p_warp(k) + sum_n w_n rho_n log l_n(k) + const,
                  w_n = w (n + 1)^(-beta),   rho_n = s_n^2 / (s_n^2 + s0^2),   s_n = sum_k p(k) step_nk

with n = 0 for the first reference frame fused into the keyframe. tau > 1 flattens an overconfident
network, alpha bounds its log loss at log(K / alpha), eps bounds what one frame can rule out, and
w, beta discount the frames' mutual dependence (beta = 0: a constant weight; beta = 1/2: 1 / sqrt(n + 1)),
and gamma weights the previous keyframe's warped volume p_warp (which holds the same network's prior
and the same scene's photometric evidence again). rho_n discounts a frame where the ray has too little
parallax to tell its bins apart: step_nk is how many pixels of frame n one bin of depth moves the ray's
projection (``epipolar_steps``), s_n its mean under the volume p being fused into (so the weight follows
the depths the ray still believes in), and s0 (pixels, fitted) the parallax at which half the evidence
counts. Below it, pose and timing errors of a pixel or less move the SSD minimum more than depth does,
and a low SSD says nothing about depth (a nearly pure rotation, as in TUM fr1/rpy). s0 = 0: rho = 1.

Every parameter is a float leaf of the pytree, so sweeping or differentiating them (``train/
calibrate_fusion.py`` fits them with optax through these functions) never recompiles. ``paper()`` gives
tau = 1, alpha = 0, T = 2 (``FusionConfig.photometric_temperature``), eps = 0, w = 1, beta = 0, gamma = 1,
s0 = 0: the paper's model, the same values as ``PaperLikelihood()`` (``_likelihood.py``) through this
general path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._config import FusionConfig
from ._fusion import fuse_log_likelihood, safe_log
from ._likelihood import AbstractLikelihood, FrameLikelihood, parallax_weight
from ._photometric import masked_exponentials, masked_ssd

FIELDS = (
    "prior_temperature",
    "prior_uniform_weight",
    "photometric_temperature",
    "photometric_outlier_weight",
    "frame_weight",
    "frame_discount",
    "warp_weight",
    "parallax_scale",
)


class FusionCalibration(AbstractLikelihood):
    """The fitted likelihood parameters (see the module docstring); every field a float scalar leaf.

    As an ``AbstractLikelihood``: ``prior_log`` is log q, ``warped_log`` gamma log p_warp and ``frame``
    w_n log l_n with the parallax steps for rho_n."""

    prior_temperature: Float[Array, ""]
    prior_uniform_weight: Float[Array, ""]
    photometric_temperature: Float[Array, ""]
    photometric_outlier_weight: Float[Array, ""]
    frame_weight: Float[Array, ""]
    frame_discount: Float[Array, ""]
    warp_weight: Float[Array, ""]
    parallax_scale: Float[Array, ""]

    def __init__(
        self,
        prior_temperature=1.0,
        prior_uniform_weight=0.0,
        photometric_temperature=2.0,
        photometric_outlier_weight=0.0,
        frame_weight=1.0,
        frame_discount=0.0,
        warp_weight=1.0,
        parallax_scale=0.0,
    ):
        self.prior_temperature = jnp.asarray(prior_temperature, jnp.float32)
        self.prior_uniform_weight = jnp.asarray(prior_uniform_weight, jnp.float32)
        self.photometric_temperature = jnp.asarray(photometric_temperature, jnp.float32)
        self.photometric_outlier_weight = jnp.asarray(photometric_outlier_weight, jnp.float32)
        self.frame_weight = jnp.asarray(frame_weight, jnp.float32)
        self.frame_discount = jnp.asarray(frame_discount, jnp.float32)
        self.warp_weight = jnp.asarray(warp_weight, jnp.float32)
        self.parallax_scale = jnp.asarray(parallax_scale, jnp.float32)

    @classmethod
    def paper(cls, config: FusionConfig | None = None) -> FusionCalibration:
        """The paper's model: the raw network, softmax(-SSD / T) with the config's T, independent frames."""
        t = 2.0 if config is None else config.photometric_temperature
        return cls(photometric_temperature=t)

    def to_dict(self) -> dict[str, float]:
        """Plain floats (for JSON, e.g. a checkpoint's metadata)."""
        return {k: float(getattr(self, k)) for k in FIELDS}

    @classmethod
    def from_dict(cls, values: dict) -> FusionCalibration:
        """The inverse of ``to_dict``; raises ValueError on an unknown or out-of-range value."""
        unknown = set(values) - set(FIELDS)
        if unknown:
            raise ValueError(f"unknown calibration fields: {', '.join(sorted(unknown))}")
        c = cls(**{k: float(v) for k, v in values.items()})
        c.check()
        return c

    def check(self) -> None:
        """Raise ValueError unless tau, T, w, gamma > 0, alpha, eps in [0, 1) and beta, s0 >= 0 (concrete)."""
        v = self.to_dict()
        for k in ("prior_temperature", "photometric_temperature", "frame_weight", "warp_weight"):
            if not v[k] > 0:
                raise ValueError(f"calibration {k} must be > 0, got {v[k]}")
        for k in ("prior_uniform_weight", "photometric_outlier_weight"):
            if not 0.0 <= v[k] < 1.0:
                raise ValueError(f"calibration {k} must be in [0, 1), got {v[k]}")
        for k in ("frame_discount", "parallax_scale"):
            if not v[k] >= 0:
                raise ValueError(f"calibration {k} must be >= 0, got {v[k]}")

    def prior_log(self, probabilities, config):
        return calibrated_prior_log(probabilities, self, config)

    def warped_log(self, warped, config):
        return self.warp_weight * safe_log(warped, config)

    def frame(self, masked, steps, frame_index, config):
        log_l = calibrated_log_likelihood_of_masked(masked, frame_index, self, config)
        return FrameLikelihood(log_l, steps, self.parallax_scale)

    @property
    def needs_steps(self) -> bool:
        return True


def _mix_uniform(log_p: Float[Array, "*shape K"], weight: Float[ArrayLike, ""]) -> Float[Array, "*shape K"]:
    """log((1 - a) p + a / K), and exactly log p when a = 0 (both branches finite: no NaN gradients)."""
    k = log_p.shape[-1]
    on = weight > 0
    # In the linear domain (one exp and one log per bin; logaddexp costs an exp and a log1p more): the
    # sum is at least a / K > 0 when a > 0, and the unused branch is log 1 (finite gradients at a = 0).
    mixed = jnp.log(jnp.where(on, (1.0 - weight) * jnp.exp(log_p) + weight / k, 1.0))
    return jnp.where(on, mixed, log_p)


def calibrated_prior_log(
    probabilities: Float[ArrayLike, "*shape K"], calibration: FusionCalibration, config: FusionConfig
) -> Float[Array, "*shape K"]:
    """log q = log((1 - alpha) softmax(log p / tau) + alpha / K), p floored at config.probability_floor."""
    log_q = jax.nn.log_softmax(safe_log(probabilities, config) / calibration.prior_temperature, axis=-1)
    return _mix_uniform(log_q, calibration.prior_uniform_weight)


def calibrated_prior(
    probabilities: Float[ArrayLike, "*shape K"], calibration: FusionCalibration, config: FusionConfig
) -> Float[Array, "*shape K"]:
    """The calibrated prior distribution q (each ray sums to 1)."""
    return jnp.exp(calibrated_prior_log(probabilities, calibration, config))


def fuse_warped(
    probabilities: Float[ArrayLike, "H W K"],
    warped: Float[ArrayLike, "H W K"],
    calibration: FusionCalibration,
    config: FusionConfig,
) -> Float[Array, "H W K"]:
    """p proportional to q p_warp^gamma per ray (``fuse`` when gamma = 1)."""
    return fuse_log_likelihood(probabilities, calibration.warp_weight * safe_log(warped, config), config)


def frame_weight(frame_index: Int[ArrayLike, ""], calibration: FusionCalibration) -> Float[Array, ""]:
    """w_n = w (n + 1)^(-beta): the weight of the n-th (0-based) reference frame's log-likelihood."""
    n = jnp.asarray(frame_index, jnp.float32)
    return calibration.frame_weight * jnp.power(n + 1.0, -calibration.frame_discount)


def calibrated_photometric_log_likelihood(
    ssd: Float[ArrayLike, "*shape K"],
    valid: Bool[ArrayLike, "*shape K"],
    frame_index: Int[ArrayLike, ""],
    calibration: FusionCalibration,
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """w_n log((1 - eps) softmax(-SSD / T) + eps / K), with the neutral factor for invalid bins and rays.

    A NaN SSD counts as an invalid bin. Computed in one pass (``calibrated_log_likelihood_of_masked``):
    the same values as ``photometric_log_likelihood`` mixed with the uniform, to float rounding."""
    return calibrated_log_likelihood_of_masked(masked_ssd(ssd, valid), frame_index, calibration, config)


def calibrated_log_likelihood_of_masked(
    masked: Float[ArrayLike, "*shape K"],
    frame_index: Int[ArrayLike, ""],
    calibration: FusionCalibration,
    config: FusionConfig,
) -> Float[Array, "*shape K"]:
    """``calibrated_photometric_log_likelihood`` of a ``masked_ssd`` (+inf marks an invalid bin).

    With s the ray's smallest valid SSD, x_k = (s - SSD_k) / T, e_k = exp(x_k), S the sum of e over the
    n valid bins: the neutral factor of an invalid bin is S / n (the mean likelihood of the valid ones),
    so the softmax of the filled logits is e_k n / (K S) at a valid bin and exactly 1 / K at an invalid
    one (and at every bin of a ray with no valid bin). One exponential and one logarithm per bin, against
    three and three for the masked logsumexp, the log-softmax and the uniform mixture one after another.
    """
    del config  # the bins are the last axis; T is the calibration's
    k = jnp.shape(masked)[-1]
    valid, count, x, e = masked_exponentials(masked, calibration.photometric_temperature)
    # S >= 1 when n > 0 (e = 1 at the best bin): log(K S / n) is finite.
    scale = jnp.maximum(count, 1.0) / (k * jnp.maximum(jnp.sum(e, axis=-1, keepdims=True), 1.0))
    eps = calibration.photometric_outlier_weight
    on = eps > 0
    # As in _mix_uniform: the unused branch is log 1, so eps = 0 is exactly the log-softmax.
    mixed = jnp.log(jnp.where(on, (1.0 - eps) * e * scale + eps / k, 1.0))
    log_l = jnp.where(valid, jnp.where(on, mixed, x + jnp.log(scale)), -jnp.log(float(k)))
    return frame_weight(frame_index, calibration) * log_l


__all__ = [
    "FusionCalibration",
    "calibrated_photometric_log_likelihood",
    "calibrated_prior",
    "calibrated_prior_log",
    "frame_weight",
    "fuse_warped",
    "parallax_weight",
]
