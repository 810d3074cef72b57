"""The likelihood model of a keyframe: how its prior, a warped old volume and each frame enter the volume.

A keyframe's volume is the normalised product of three kinds of factor, kept apart in its state (see
``KeyframeState``) as log-factors over the K bins of each ray:

    log p(k) = log q(k) + log W(k) + sum_n log L_n(k) + const          (per ray)

    q    the prior: ``prior_log`` of the network's distribution (after its scale, ``_scale.py``)
    W    the previous keyframe's volume warped into this one: ``warped_log``
    L_n  the n-th reference frame's photometric likelihood: ``frame``, a ``FrameLikelihood`` whose
         ``log_likelihood_for(p)`` is the factor for the volume p it fuses into

Two models implement ``AbstractLikelihood``:

    PaperLikelihood()    q = p_net, W = p_warp, L_n = softmax(-SSD_n / T): the paper's update
    FusionCalibration    the fitted, tempered model of ``_calibration.py`` (parallax-weighted frames)

so the mapper has one code path and no "is there a calibration" branch.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._config import FusionConfig
from ._fusion import safe_log
from ._photometric import masked_photometric_logits


def parallax_weight(
    probabilities: Float[ArrayLike, "*shape K"],
    steps: Float[ArrayLike, "*shape K"],
    parallax_scale: Float[ArrayLike, ""],
) -> Float[Array, "*shape 1"]:
    """rho = s^2 / (s^2 + s0^2) per ray, s = sum_k p(k) step_k its expected parallax per bin (pixels);
    exactly 1 when s0 = 0 (both branches finite: no NaN gradients)."""
    s2 = jnp.square(jnp.sum(probabilities * steps, axis=-1, keepdims=True))
    s0 = jnp.asarray(parallax_scale, jnp.float32)
    on = s0 > 0
    return jnp.where(on, s2 / jnp.where(on, s2 + jnp.square(s0), 1.0), 1.0)


class FrameLikelihood(eqx.Module):
    """One reference frame's evidence about a keyframe's rays, as ``frame_log_likelihood`` makes it.

    ``log_likelihood`` is log l(k) per bin (up to a per-ray constant). With a calibration whose
    ``parallax_scale`` s0 is set, ``steps`` holds the parallax per bin (``epipolar_steps``, pixels), and
    ``fuse_frame`` weighs the evidence of each ray by rho = s^2 / (s^2 + s0^2), s the mean step under the
    volume it fuses into: the weight depends on that volume, the rest of the frame's evidence does not,
    so one ``FrameLikelihood`` serves every volume of a keyframe. ``steps`` None: weight 1. (Shapes
    (H, W, K) in the mapper; any (..., K) works, e.g. sampled pixels in ``train.calibrate_fusion``.)
    ``paper_log_likelihood``: the same frame's untempered -SSD / T (the paper's factor, up to a per-ray
    constant), which a ``ScaleAdaptation`` with ``evidence="paper"`` estimates the prior's scale from;
    None where it was not made (such a frame counts with ``log_likelihood`` there)."""

    log_likelihood: Float[Array, "*shape K"]
    steps: Float[Array, "*shape K"] | None = None
    parallax_scale: Float[Array, ""] | None = None
    paper_log_likelihood: Float[Array, "*shape K"] | None = None

    def log_likelihood_for(self, probabilities: Float[ArrayLike, "*shape K"]) -> Float[Array, "*shape K"]:
        """rho log l(k): the log-likelihood that fusing into the volume ``probabilities`` multiplies in."""
        if self.steps is None:
            return self.log_likelihood
        return parallax_weight(probabilities, self.steps, self.parallax_scale) * self.log_likelihood


class AbstractLikelihood(eqx.Module):
    """The three log-factors of a keyframe volume (see the module docstring)."""

    @abc.abstractmethod
    def prior_log(
        self, probabilities: Float[ArrayLike, "*shape K"], config: FusionConfig
    ) -> Float[Array, "*shape K"]:
        """log q(k) of a prior distribution p (each ray sums to 1), normalised per ray."""

    @abc.abstractmethod
    def warped_log(
        self, warped: Float[ArrayLike, "*shape K"], config: FusionConfig
    ) -> Float[Array, "*shape K"]:
        """log W(k) of the previous keyframe's volume warped into this keyframe."""

    @abc.abstractmethod
    def frame(
        self,
        masked: Float[ArrayLike, "*shape K"],
        steps: Float[ArrayLike, "*shape K"] | None,
        frame_index: Int[ArrayLike, ""],
        config: FusionConfig,
    ) -> FrameLikelihood:
        """The evidence of one frame from its ``masked_ssd`` (+inf at invalid bins) and its parallax
        ``steps`` (None unless ``needs_steps``); ``frame_index`` n counts the frames fused before it."""

    @property
    def needs_steps(self) -> bool:
        """Whether ``frame`` reads the parallax per bin (``epipolar_steps``), which costs a little more."""
        return False

    @property
    def name(self) -> str:
        return type(self).__name__


class PaperLikelihood(AbstractLikelihood):
    """The paper's model: the raw prior, the warped volume as it is, and softmax(-SSD / T) per frame with
    T = ``config.photometric_temperature``, every frame independent. Invalid bins get the ray's log-mean
    likelihood over its valid bins (``masked_photometric_logits``), a ray with no valid bin a uniform
    factor."""

    def prior_log(self, probabilities, config):
        log_p = safe_log(probabilities, config)
        return log_p - jax.scipy.special.logsumexp(log_p, axis=-1, keepdims=True)

    def warped_log(self, warped, config):
        return safe_log(warped, config)

    def frame(self, masked, steps, frame_index, config):
        del steps, frame_index  # every frame counts fully, whatever its parallax
        # Up to a per-ray constant (the volume is renormalised per ray): no log-softmax needed.
        return FrameLikelihood(masked_photometric_logits(masked, config))


# The default model of the mapper (equinox modules are immutable: one shared instance is safe).
PAPER_LIKELIHOOD = PaperLikelihood()

__all__ = ["AbstractLikelihood", "FrameLikelihood", "PaperLikelihood", "parallax_weight"]
