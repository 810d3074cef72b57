"""The incremental mapper as pure functions over an explicit state pytree.

    state = init_keyframe(image, pose, prior, config)             # the volume starts as the prior
    state = add_frame(state, image, pose, intrinsics, config)     # fuse one reference frame
    inlier_fraction(state, image, pose, intrinsics, config)       # keyframe policy input
    state = init_keyframe(..., previous=state, intrinsics=K)      # new keyframe: prior x warped volume
    extract_depth(state.probabilities, intrinsics, config,        # depth map
                  regulariser=NormalRegulariser.from_prior(state.prior))

Poses are camera-to-world, as a ``jaxlie.SE3`` or a 4x4 matrix. Every function is jit-compiled (the
config is static) and differentiable in the images, poses and prior. The depth map of a keyframe is
``extract_depth`` (``_extraction.py``) of its volume, with the regulariser built from its prior.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float, Int

from ._calibration import (
    FusionCalibration,
    calibrated_log_likelihood_of_masked,
    calibrated_prior,
    fuse_warped,
    parallax_weight,
)
from ._camera import Intrinsics, as_pose, check_intrinsics, relative_pose
from ._checks import check_array
from ._compile import jit
from ._config import FusionConfig
from ._extraction import argmax_depth
from ._fusion import fuse, fuse_log_likelihood
from ._image import normalise_image
from ._occupancy import warp_distribution
from ._photometric import (
    fuse_masked_ssd,
    masked_ssd,
    normalised_cost_volume,
    normalised_cost_volume_and_steps,
    patch_ssd,
    photometric_logits,
)
from ._prior import Prior


class KeyframeState(eqx.Module):
    """One keyframe: its image and pose, its probability volume, its prior and how many frames it fused.

    ``normalised`` is ``normalise_image(image)``, computed once when the keyframe is made: every frame's
    cost volume and inlier test compare against it."""

    image: Float[Array, "H W 3"]
    normalised: Float[Array, "H W 3"]
    world_from_keyframe: jaxlie.SE3
    probabilities: Float[Array, "H W K"]
    prior: Prior
    frames_fused: Int[Array, ""]


class FrameLikelihood(eqx.Module):
    """One reference frame's evidence about a keyframe's rays, as ``frame_log_likelihood`` makes it.

    ``log_likelihood`` is log l(k) per bin (up to a per-ray constant). With a calibration whose
    ``parallax_scale`` s0 is set, ``steps`` holds the parallax per bin (``epipolar_steps``, pixels), and
    ``fuse_frame`` weighs the evidence of each ray by rho = s^2 / (s^2 + s0^2), s the mean step under the
    volume it fuses into: the weight depends on that volume, the rest of the frame's evidence does not,
    so one ``FrameLikelihood`` serves every volume of a keyframe. ``steps`` None: weight 1. (Shapes
    (H, W, K) in the mapper; any (..., K) works, e.g. sampled pixels in ``train.calibrate_fusion``.)"""

    log_likelihood: Float[Array, "*shape K"]
    steps: Float[Array, "*shape K"] | None = None
    parallax_scale: Float[Array, ""] | None = None

    def log_likelihood_for(self, probabilities: Float[ArrayLike, "*shape K"]) -> Float[Array, "*shape K"]:
        """rho log l(k): the log-likelihood that fusing into the volume ``probabilities`` multiplies in."""
        if self.steps is None:
            return self.log_likelihood
        return parallax_weight(probabilities, self.steps, self.parallax_scale) * self.log_likelihood


def _check_image(image, name: str, config: FusionConfig):
    return check_array(image, name, shape=(config.height, config.width, 3), finite=True)


def _check_prior(prior: Prior, config: FusionConfig) -> Prior:
    if not isinstance(prior, Prior):
        raise ValueError(f"prior: need a fusion_jax.Prior, got {type(prior).__name__}")
    check_array(
        prior.probabilities, "prior.probabilities", shape=(config.height, config.width, config.num_bins)
    )
    return prior


def check_state(state: KeyframeState, config: FusionConfig, name: str = "state") -> KeyframeState:
    """A KeyframeState whose volume has the config's (H, W, K): one ValueError naming both otherwise."""
    if not isinstance(state, KeyframeState):
        raise ValueError(f"{name}: need a fusion_jax.KeyframeState, got {type(state).__name__}")
    want = (config.height, config.width, config.num_bins)
    got = tuple(state.probabilities.shape)
    if got != want:
        raise ValueError(
            f"{name}: its volume is {got} (H, W, K) but the config is for {want}: use the config the "
            "keyframe was made with"
        )
    return state


def _check_calibration(calibration) -> FusionCalibration | None:
    if calibration is not None and not isinstance(calibration, FusionCalibration):
        raise ValueError(
            f"calibration: need a fusion_jax.FusionCalibration or None, got {type(calibration).__name__}"
        )
    return calibration


_normalise = jit(normalise_image)  # its own jit: see normalised_cost_volume


@jit
def _init_keyframe(image, normalised, pose, prior, config, previous, intrinsics, calibration):
    probabilities = prior.probabilities / jnp.sum(prior.probabilities, axis=-1, keepdims=True)
    if calibration is not None:  # the tempered, uniform-mixed prior (see _calibration.py)
        probabilities = calibrated_prior(probabilities, calibration, config)
    if previous is not None:
        old_from_new = relative_pose(pose, previous.world_from_keyframe)
        warped = warp_distribution(previous.probabilities, intrinsics, old_from_new, config)
        if calibration is not None:
            probabilities = fuse_warped(probabilities, warped, calibration, config)
        else:
            probabilities = fuse(probabilities, warped, config)
    return KeyframeState(image, normalised, pose, probabilities, prior, jnp.asarray(0, jnp.int32))


def init_keyframe(
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    prior: Prior,
    config: FusionConfig,
    *,
    previous: KeyframeState | None = None,
    intrinsics: Intrinsics | None = None,
    calibration: FusionCalibration | None = None,
) -> KeyframeState:
    """A new keyframe: the prior, fused with the previous keyframe's warped volume when one is given.

    ``calibration``: a ``FusionCalibration`` whose prior part (temperature, uniform weight) is applied to
    the prior's probabilities, and whose warp weight gamma to the warped volume; None (the default) keeps
    the paper's raw prior and plain product."""
    image = _check_image(image, "image", config)
    pose = as_pose(world_from_camera, "world_from_camera")
    prior = _check_prior(prior, config)
    if previous is not None:
        check_state(previous, config, "previous")
        if intrinsics is None:
            raise ValueError("intrinsics: needed to warp the previous keyframe's volume, got None")
        check_intrinsics(intrinsics)
    calibration = _check_calibration(calibration)
    return _init_keyframe(image, _normalise(image), pose, prior, config, previous, intrinsics, calibration)


@jit
def _frame_cost_volume(
    state, keyframe_normalised, reference_normalised, pose, intrinsics, config, calibration
):
    """The frame's ``masked_ssd`` (one float array between the two compilations, not two) and, with a
    calibration (whose frame weight needs the parallax), its ``epipolar_steps`` from the same warp."""
    reference_from_keyframe = relative_pose(state.world_from_keyframe, pose)
    keyframe_intrinsics, frame_intrinsics = intrinsics  # see _checked_frame
    images = (keyframe_normalised, reference_normalised, keyframe_intrinsics, reference_from_keyframe, config)
    if calibration is None:
        return masked_ssd(*normalised_cost_volume(*images, frame_intrinsics)), None
    ssd, valid, steps = normalised_cost_volume_and_steps(*images, frame_intrinsics)
    return masked_ssd(ssd, valid), steps


def _likelihood_of_ssd(state, masked, steps, config, calibration):
    if calibration is None:
        # Renormalisation per ray makes the likelihood's own normalisation redundant: fuse the logits.
        valid = masked < jnp.inf
        return FrameLikelihood(photometric_logits(jnp.where(valid, masked, 0.0), valid, config))
    log_l = calibrated_log_likelihood_of_masked(masked, state.frames_fused, calibration, config)
    return FrameLikelihood(log_l, steps, calibration.parallax_scale)


def _one_more_frame(state, probabilities):
    """``state`` with the volume after fusing one more frame, and that frame counted."""
    return eqx.tree_at(
        lambda s: (s.probabilities, s.frames_fused), state, (probabilities, state.frames_fused + 1)
    )


def _fused(state, likelihood, config):
    if not isinstance(likelihood, FrameLikelihood):  # a plain log-likelihood volume
        likelihood = FrameLikelihood(likelihood)
    log_likelihood = likelihood.log_likelihood_for(state.probabilities)
    return _one_more_frame(state, fuse_log_likelihood(state.probabilities, log_likelihood, config))


@jit
def _fuse_ssd(state, masked, steps, config, calibration):
    if calibration is not None:
        return _fused(state, _likelihood_of_ssd(state, masked, steps, config, calibration), config)
    return _one_more_frame(state, fuse_masked_ssd(state.probabilities, masked, config))


# Each frame is two compilations, not one: the cost volume, then what it becomes. Compiled together,
# XLA:CPU runs the cost volume's gathers and the fusion 1.2-1.3x slower than one after the other
# (measured at 256x192x64, with and without a calibration).


def _add_frame(state, keyframe_normalised, reference_normalised, pose, intrinsics, config, calibration):
    masked, steps = _frame_cost_volume(
        state, keyframe_normalised, reference_normalised, pose, intrinsics, config, calibration
    )
    return _fuse_ssd(state, masked, steps, config, calibration)


_likelihood_of_ssd_jit = jit(_likelihood_of_ssd)


def _frame_log_likelihood(
    state, keyframe_normalised, reference_normalised, pose, intrinsics, config, calibration
):
    masked, steps = _frame_cost_volume(
        state, keyframe_normalised, reference_normalised, pose, intrinsics, config, calibration
    )
    return _likelihood_of_ssd_jit(state, masked, steps, config, calibration)


_fuse_frame = jit(_fused)


def _checked_frame(
    state, image, world_from_camera, intrinsics, config, calibration, keyframe_intrinsics=None
):
    """The checked arguments of a frame against a keyframe, in the order of the compiled functions:
    (state, keyframe normalised, frame normalised, SE3 pose, (keyframe intrinsics, frame intrinsics),
    config, calibration); the keyframe's intrinsics are the frame's unless given."""
    check_state(state, config)
    check_intrinsics(intrinsics)
    if keyframe_intrinsics is not None:
        check_intrinsics(keyframe_intrinsics, "keyframe_intrinsics")
    image = _check_image(image, "image", config)
    pose = as_pose(world_from_camera, "world_from_camera")
    return (
        state,
        state.normalised,
        _normalise(image),
        pose,
        (intrinsics if keyframe_intrinsics is None else keyframe_intrinsics, intrinsics),
        config,
        _check_calibration(calibration),
    )


def add_frame(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    calibration: FusionCalibration | None = None,
    keyframe_intrinsics: Intrinsics | None = None,
) -> KeyframeState:
    """Fuse one reference frame's photometric likelihood into the keyframe volume.

    ``intrinsics`` are the frame's; ``keyframe_intrinsics`` the keyframe's where its camera differs
    (None: the same camera).

    ``calibration``: a ``FusionCalibration`` whose photometric part (temperature, outlier weight, frame
    weight w (n + 1)^-beta for the keyframe's n-th frame, parallax weight rho per ray) replaces
    softmax(-SSD / T); None (the default) is the paper's likelihood with ``config.photometric_temperature``.

    The same as ``fuse_frame(state, frame_log_likelihood(state, ...), config)`` (to float rounding without
    a calibration: ``fuse_photometric``), in fewer passes."""
    return _add_frame(
        *_checked_frame(state, image, world_from_camera, intrinsics, config, calibration, keyframe_intrinsics)
    )


def frame_log_likelihood(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    calibration: FusionCalibration | None = None,
    keyframe_intrinsics: Intrinsics | None = None,
) -> FrameLikelihood:
    """The reference frame's photometric evidence, a ``FrameLikelihood``, that ``add_frame`` fuses
    (``intrinsics`` and ``keyframe_intrinsics`` as there).

    Its log l(k) is, up to a per-ray constant (fusion renormalises each ray), -SSD_k / T with the
    neutral value for invalid bins, or with ``calibration`` the weighted mixture
    w_n log((1 - eps) softmax(-SSD / T) + eps / K), with the parallax per bin for the weight rho that
    ``fuse_frame`` applies. It depends on the state only through the keyframe's image and pose and, with a
    calibration, the count n of frames it has fused: volumes of one keyframe that fused the same frames
    (the ablations of ``python -m eval``) can share it, one cost volume per frame instead of one per
    volume."""
    return _frame_log_likelihood(
        *_checked_frame(state, image, world_from_camera, intrinsics, config, calibration, keyframe_intrinsics)
    )


def fuse_frame(
    state: KeyframeState, likelihood: FrameLikelihood | Float[ArrayLike, "H W K"], config: FusionConfig
) -> KeyframeState:
    """p(k) proportional to p(k) l(k)^rho per ray, and one more frame counted: ``add_frame``'s second half.

    ``likelihood`` is a ``FrameLikelihood`` (rho from its parallax and this state's volume) or a plain
    log l(k) volume (rho = 1)."""
    check_state(state, config)
    shape = (config.height, config.width, config.num_bins)
    if isinstance(likelihood, FrameLikelihood):
        check_array(likelihood.log_likelihood, "likelihood.log_likelihood", shape=shape)
        if likelihood.steps is not None:
            check_array(likelihood.steps, "likelihood.steps", shape=shape)
    else:
        likelihood = check_array(likelihood, "likelihood", shape=shape)
    return _fuse_frame(state, likelihood, config)


@jit
def _inlier_fraction(state, keyframe_normalised, reference_normalised, pose, intrinsics, config):
    reference_from_keyframe = relative_pose(state.world_from_keyframe, pose)
    depth = argmax_depth(state.probabilities, config)
    keyframe_intrinsics, frame_intrinsics = intrinsics  # see _checked_frame
    ssd, ok = patch_ssd(
        keyframe_normalised,
        reference_normalised,
        depth,
        keyframe_intrinsics,
        reference_from_keyframe,
        frame_intrinsics,
    )
    return jnp.mean(ok & (ssd < config.inlier_ssd))


def inlier_fraction(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    keyframe_intrinsics: Intrinsics | None = None,
) -> Float[Array, ""]:
    """Fraction of keyframe pixels that are inliers in this frame (``intrinsics`` and
    ``keyframe_intrinsics`` as in ``add_frame``).

    A pixel is an inlier when its current (argmax) depth projects inside the frame, in front of the
    camera, with 3x3 SSD of normalised intensities below ``config.inlier_ssd``.
    """
    *checked, _ = _checked_frame(
        state, image, world_from_camera, intrinsics, config, None, keyframe_intrinsics
    )
    return _inlier_fraction(*checked)


def needs_new_keyframe(fraction, config: FusionConfig) -> bool:
    """The keyframe policy: a new keyframe once the inlier fraction drops below the threshold."""
    return bool(fraction < config.keyframe_inlier_fraction)


__all__ = [
    "KeyframeState",
    "add_frame",
    "inlier_fraction",
    "init_keyframe",
    "needs_new_keyframe",
]
