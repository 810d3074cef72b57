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
import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float, Int

from ._bins import scale_depth_distribution
from ._camera import Intrinsics, as_pose, check_intrinsics, relative_pose
from ._checks import check_array
from ._compile import jit
from ._config import FusionConfig
from ._extraction import argmax_depth
from ._image import normalise_image
from ._likelihood import PAPER_LIKELIHOOD, AbstractLikelihood, FrameLikelihood
from ._occupancy import distribution_to_occupancy, occupancy_to_distribution, warp_occupancy
from ._photometric import (
    masked_photometric_logits,
    masked_ssd,
    normalised_cost_volume,
    normalised_cost_volume_and_steps,
    patch_ssd,
)
from ._pose import AbstractPoseRefinement, NoPoseRefinement, RotationRefinement
from ._prior import Prior
from ._scale import FIXED_SCALE, AbstractScaleModel, ScaleEstimate


class KeyframeState(eqx.Module):
    """One keyframe: its image and pose, its probability volume and the factors it is made of.

    The volume is the normalised sum of three log-factors per ray, kept apart so that the prior can be
    rebuilt at another scale exactly (``_scale.py``), with nothing approximated:

        probabilities = softmax_k(prior_log + warped_log + evidence)

    ``prior_log``: ``likelihood.prior_log`` of the network's distribution ``prior.probabilities`` at the
    scale ``scale.factor``; ``warped_log``: ``likelihood.warped_log`` of the previous keyframe's volume
    warped into this one (0 for none); ``evidence``: the sum of the fused frames' weighted
    log-likelihoods (its largest value per ray is 0). ``scale_evidence``: the sum of the fused frames'
    untempered log-likelihoods -SSD / T (largest value per ray 0), kept for a scale model that estimates
    from them (``reads_paper_evidence``; zeros otherwise). ``scale`` is the posterior of log s after the
    frames fused so far, ``scale_prior`` its prior, made from ``scale_sequence``, the sequence's belief
    about its scale before this keyframe (``sequence_scale(state)`` is the belief after it);
    ``likelihood`` and ``scale_model`` are the keyframe's models, which every later call uses.
    ``normalised`` is ``normalise_image(image)``, computed once: every frame's cost volume and inlier test
    compare against it."""

    image: Float[Array, "H W 3"]
    normalised: Float[Array, "H W 3"]
    world_from_keyframe: jaxlie.SE3
    probabilities: Float[Array, "H W K"]
    prior: Prior
    frames_fused: Int[Array, ""]
    prior_log: Float[Array, "H W K"]
    warped_log: Float[Array, "H W K"]
    evidence: Float[Array, "H W K"]
    scale_evidence: Float[Array, "H W K"]
    scale: ScaleEstimate
    scale_prior: ScaleEstimate
    scale_sequence: ScaleEstimate
    likelihood: AbstractLikelihood
    scale_model: AbstractScaleModel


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


def _check_likelihood(calibration) -> AbstractLikelihood:
    if not isinstance(calibration, AbstractLikelihood):
        raise ValueError(
            "calibration: need a fusion_jax likelihood model (fj.PaperLikelihood() or a "
            f"fj.FusionCalibration), got {type(calibration).__name__}"
        )
    return calibration


def _check_scale_model(scale) -> AbstractScaleModel:
    if not isinstance(scale, AbstractScaleModel):
        raise ValueError(f"scale: need fj.FixedScale() or a fj.ScaleAdaptation, got {type(scale).__name__}")
    return scale


def _check_estimate(estimate, name: str) -> ScaleEstimate:
    if not isinstance(estimate, ScaleEstimate):
        raise ValueError(f"{name}: need a fusion_jax.ScaleEstimate, got {type(estimate).__name__}")
    for field in ("mean", "std"):
        check_array(getattr(estimate, field), f"{name}.{field}", shape=(), finite=True)
    return estimate


_normalise = jit(normalise_image)  # its own jit: see normalised_cost_volume


def _network_distribution(prior: Prior) -> Float[Array, "H W K"]:
    return prior.probabilities / jnp.sum(prior.probabilities, axis=-1, keepdims=True)


def _scaled_network(prior: Prior, estimate: ScaleEstimate, scale_model, config) -> Float[Array, "H W K"]:
    """The network's distribution at scale exp(estimate.mean)."""
    p = _network_distribution(prior)
    if scale_model.adapts:  # a static property: a fixed scale skips the shift (the identity)
        p = scale_depth_distribution(p, estimate.factor, config)
    return p


def _scaled_prior_log(prior: Prior, estimate: ScaleEstimate, likelihood, scale_model, config):
    """log q_s: the likelihood's prior factor of the network's distribution at scale exp(estimate.mean)."""
    return likelihood.prior_log(_scaled_network(prior, estimate, scale_model, config), config)


def network_log(state: KeyframeState, config: FusionConfig) -> Float[Array, "H W K"]:
    """log of the network's own distribution at the keyframe's current scale estimate (floored at 1e-8):
    what a pose refinement weighs depths by and reads its gate's typical depth from."""
    p = _scaled_network(state.prior, state.scale, state.scale_model, config)
    return jnp.log(jnp.maximum(p, 1e-8))


def _volume(prior_log, warped_log, evidence):
    """softmax_k(prior_log + warped_log + evidence): every factor is finite, so no ray is NaN or zero."""
    return jax.nn.softmax(prior_log + warped_log + evidence, axis=-1)


# ``warp_distribution`` in three compilations, apart from the new keyframe's factors: compiled as one
# program with them, XLA:CPU started a warped keyframe 2.8-3.2x slower (246-281 ms against 86-88 ms at
# 256x192x64 with the shipped calibration; scratch timing at c467a87), and ``make eval`` starts two
# warped volumes per keyframe. The values are the same to float rounding (4e-7).
_to_occupancy = jit(distribution_to_occupancy)
_from_occupancy = jit(occupancy_to_distribution)


@jit
def _warped_occupancy(occupancy, intrinsics, world_from_new, world_from_old, config):
    return warp_occupancy(occupancy, intrinsics, relative_pose(world_from_new, world_from_old), config)


def _warped_previous(previous: KeyframeState, intrinsics, pose, config):
    """``warp_distribution`` of the previous keyframe's volume into the new keyframe at ``pose``."""
    occupancy = _to_occupancy(previous.probabilities)
    occupancy = _warped_occupancy(occupancy, intrinsics, pose, previous.world_from_keyframe, config)
    return _from_occupancy(occupancy, config)


# The compiled steps return only the arrays they make, and the state is put together outside them: a
# compiled function's output that is one of its inputs is a copy (XLA writes every array it returns;
# 3-6 ms per (H, W, K) array at 256x192x64 on the 2-core machine), and a keyframe's prior and
# factors would otherwise be copied with every frame.


@jit
def _new_factors(prior, config, warped, likelihood, scale, sequence):
    """(volume, prior_log, warped_log, zeros, the scale's prior) of a new keyframe."""
    estimate = scale.keyframe_prior(sequence)
    prior_log = _scaled_prior_log(prior, estimate, likelihood, scale, config)
    if warped is None:
        warped_log = jnp.zeros_like(prior_log)
    else:
        warped_log = likelihood.warped_log(warped, config)
    zeros = jnp.zeros_like(prior_log)
    return _volume(prior_log, warped_log, zeros), prior_log, warped_log, zeros, estimate


def _init_keyframe(image, normalised, pose, prior, config, warped, likelihood, scale, sequence):
    volume, prior_log, warped_log, zeros, estimate = _new_factors(
        prior, config, warped, likelihood, scale, sequence
    )
    # No frame yet: the evidence and the scale's evidence are both the zeros (arrays are immutable).
    return KeyframeState(
        image,
        normalised,
        pose,
        volume,
        prior,
        jnp.asarray(0, jnp.int32),
        prior_log,
        warped_log,
        zeros,
        zeros,
        estimate,
        estimate,
        sequence,
        likelihood,
        scale,
    )


def init_keyframe(
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    prior: Prior,
    config: FusionConfig,
    *,
    previous: KeyframeState | None = None,
    intrinsics: Intrinsics | None = None,
    calibration: AbstractLikelihood = PAPER_LIKELIHOOD,
    scale: AbstractScaleModel = FIXED_SCALE,
    scale_sequence: ScaleEstimate | None = None,
) -> KeyframeState:
    """A new keyframe: the prior, fused with the previous keyframe's warped volume when one is given.

    ``calibration``: the keyframe's likelihood model, which ``add_frame`` and ``fuse_frame`` use too:
    ``PaperLikelihood()`` (the default: the paper's raw prior and plain products) or a fitted
    ``FusionCalibration`` (tempered prior, warp weight gamma, calibrated frames).
    ``scale``: ``FixedScale()`` (the default: the network's scale) or a ``ScaleAdaptation``, whose
    estimate of the prior's scale each fused frame updates. ``scale_sequence``: the sequence's belief
    about its scale log s, which the keyframe's prior on log s is made from; None is
    ``sequence_scale(previous)`` (the running estimate, updated with the previous keyframe's evidence)
    with a previous keyframe and ``scale.initial()`` without."""
    image = _check_image(image, "image", config)
    pose = as_pose(world_from_camera, "world_from_camera")
    prior = _check_prior(prior, config)
    if previous is not None:
        check_state(previous, config, "previous")
        if intrinsics is None:
            raise ValueError("intrinsics: needed to warp the previous keyframe's volume, got None")
        check_intrinsics(intrinsics)
    likelihood = _check_likelihood(calibration)
    scale = _check_scale_model(scale)
    if scale_sequence is None:
        scale_sequence = scale.initial() if previous is None else sequence_scale(previous)
    sequence = _check_estimate(scale_sequence, "scale_sequence")
    warped = None if previous is None else _warped_previous(previous, intrinsics, pose, config)
    return _init_keyframe(image, _normalise(image), pose, prior, config, warped, likelihood, scale, sequence)


@jit
def _sequence_scale(state):
    return state.scale_model.update_sequence(state.scale_sequence, state.scale_prior, state.scale)


def sequence_scale(state: KeyframeState) -> ScaleEstimate:
    """The sequence's belief about its scale log s after this keyframe's evidence: what the next
    keyframe's prior on its scale is made from (``init_keyframe`` hands it over with ``previous``)."""
    if not isinstance(state, KeyframeState):
        raise ValueError(f"state: need a fusion_jax.KeyframeState, got {type(state).__name__}")
    return _sequence_scale(state)


@jit
def _frame_cost_volume(state, keyframe_normalised, reference_normalised, pose, intrinsics, config):
    """The frame's ``masked_ssd`` (one float array between the two compilations, not two) and, for a
    likelihood whose frame weight needs the parallax, its ``epipolar_steps`` from the same warp."""
    reference_from_keyframe = relative_pose(state.world_from_keyframe, pose)
    keyframe_intrinsics, frame_intrinsics = intrinsics  # see _checked_frame
    images = (keyframe_normalised, reference_normalised, keyframe_intrinsics, reference_from_keyframe, config)
    if not state.likelihood.needs_steps:  # a static property of the model's type
        return masked_ssd(*normalised_cost_volume(*images, frame_intrinsics)), None
    ssd, valid, steps = normalised_cost_volume_and_steps(*images, frame_intrinsics)
    return masked_ssd(ssd, valid), steps


def _likelihood_of_ssd(state, masked, steps, config):
    """The frame's ``FrameLikelihood`` under the keyframe's model, with the untempered -SSD / T beside it
    where the keyframe's scale model reads it (one (H, W, K) pass more, only then)."""
    frame = state.likelihood.frame(masked, steps, state.frames_fused, config)
    if not (state.scale_model.adapts and state.scale_model.reads_paper_evidence):
        return frame
    return FrameLikelihood(
        frame.log_likelihood, frame.steps, frame.parallax_scale, masked_photometric_logits(masked, config)
    )


def _no_information_for_nan(log_l: Float[Array, "*shape K"]) -> Float[Array, "*shape K"]:
    """A NaN bin (a NaN pose or image under a transformation, where the eager checks cannot run) gets the
    ray's log-mean likelihood over its other bins, as an invalid bin of the cost volume does: it is
    neither favoured nor ruled out, and the ray's other bins keep their evidence. A ray with no finite
    bin gets 0 (no information). Infinities are clipped, so the sum stays finite."""
    nan = jnp.isnan(log_l)
    x = jnp.clip(jnp.where(nan, -1e30, log_l), -1e30, 1e30)
    count = jnp.sum(jnp.where(nan, 0.0, 1.0), axis=-1, keepdims=True)
    m = jax.lax.stop_gradient(jnp.max(x, axis=-1, keepdims=True))
    total = jnp.sum(jnp.where(nan, 0.0, jnp.exp(x - m)), axis=-1, keepdims=True)
    log_mean = m + jnp.log(jnp.maximum(total, 1e-30)) - jnp.log(jnp.maximum(count, 1.0))
    return jnp.where(count > 0, jnp.where(nan, log_mean, x), 0.0)


def _with_leaves(state, leaves):
    """``state`` with the leaves ``_fused_leaves`` made (None: unchanged)."""
    fields = ("probabilities", "frames_fused", "evidence", "scale", "prior_log", "scale_evidence")
    changed = [(name, value) for name, value in zip(fields, leaves, strict=True) if value is not None]
    return eqx.tree_at(
        lambda s: tuple(getattr(s, name) for name, _ in changed), state, tuple(v for _, v in changed)
    )


def _fused_leaves(state, likelihood, config, *, finite: bool = False):
    """One frame's evidence multiplied in: the evidence grows, the scale estimate (if it adapts) is redone
    on all of it, and the volume is rebuilt from its factors. Returns the leaves that change,
    (probabilities, frames_fused, evidence, scale, prior_log, scale_evidence), for ``_with_leaves``;
    prior_log and scale_evidence are None where they stay as they are (with a fixed scale; where the
    scale model reads the volume's evidence).

    ``finite``: the likelihood is known to have no NaN (the mapper's own, made from a ``masked_ssd``,
    where a NaN SSD is already an invalid bin), so ``_no_information_for_nan``, four (H, W, K) passes
    that XLA:CPU writes out one by one, is skipped; a likelihood handed to ``fuse_frame`` gets it."""
    if not isinstance(likelihood, FrameLikelihood):  # a plain log-likelihood volume
        likelihood = FrameLikelihood(likelihood)
    log_l = likelihood.log_likelihood_for(state.probabilities)
    if not finite:
        log_l = _no_information_for_nan(log_l)
    evidence = _accumulated(state.evidence, log_l)
    scale, prior_log, scale_evidence = state.scale, None, None
    if state.scale_model.adapts:
        source = evidence
        if state.scale_model.reads_paper_evidence:
            # A frame made without its untempered term (a plain volume) counts with its own.
            paper = likelihood.paper_log_likelihood
            paper = likelihood.log_likelihood if paper is None else paper
            paper = paper if finite else _no_information_for_nan(paper)
            scale_evidence = _accumulated(state.scale_evidence, paper)
            source = scale_evidence
        scale = state.scale_model.estimate(
            _network_distribution(state.prior), source, state.scale_prior, config
        )
        prior_log = _scaled_prior_log(state.prior, scale, state.likelihood, state.scale_model, config)
    volume = _volume(state.prior_log if prior_log is None else prior_log, state.warped_log, evidence)
    return volume, state.frames_fused + 1, evidence, scale, prior_log, scale_evidence


def _accumulated(total, log_l):
    """total + log_l with its largest value per ray taken out (a per-ray constant: safe to exponentiate)."""
    total = total + log_l
    return total - jax.lax.stop_gradient(jnp.max(total, axis=-1, keepdims=True))


@jit
def _fuse_ssd(state, masked, steps, config):
    return _fused_leaves(state, _likelihood_of_ssd(state, masked, steps, config), config, finite=True)


# Each frame is two compilations, not one: the cost volume, then what it becomes. Compiled together,
# XLA:CPU runs the cost volume's gathers and the fusion 1.2-1.3x slower than one after the other
# (measured at 256x192x64, with and without a calibration).


def _add_frame(state, keyframe_normalised, reference_normalised, pose, intrinsics, config):
    masked, steps = _frame_cost_volume(
        state, keyframe_normalised, reference_normalised, pose, intrinsics, config
    )
    return _with_leaves(state, _fuse_ssd(state, masked, steps, config))


@jit
def _likelihood_of_ssd_jit(state, masked, steps, config):
    # The parallax steps go in and come back as they are: attached outside, not returned (a copy).
    frame = _likelihood_of_ssd(state, masked, steps, config)
    return eqx.tree_at(lambda f: f.steps, frame, None, is_leaf=lambda x: x is None)


def _frame_log_likelihood(state, keyframe_normalised, reference_normalised, pose, intrinsics, config):
    masked, steps = _frame_cost_volume(
        state, keyframe_normalised, reference_normalised, pose, intrinsics, config
    )
    frame = _likelihood_of_ssd_jit(state, masked, steps, config)
    return eqx.tree_at(lambda f: f.steps, frame, steps, is_leaf=lambda x: x is None)


_fuse_frame_leaves = jit(_fused_leaves)


def _checked_frame(state, image, world_from_camera, intrinsics, config, keyframe_intrinsics=None):
    """The checked arguments of a frame against a keyframe, in the order of the compiled functions:
    (state, keyframe normalised, frame normalised, SE3 pose, (keyframe intrinsics, frame intrinsics),
    config); the keyframe's intrinsics are the frame's unless given."""
    check_state(state, config)
    check_intrinsics(intrinsics)
    if keyframe_intrinsics is not None:
        check_intrinsics(keyframe_intrinsics, "keyframe_intrinsics")
    image = _check_image(image, "image", config)
    pose = as_pose(world_from_camera, "world_from_camera")
    ks = (intrinsics if keyframe_intrinsics is None else keyframe_intrinsics, intrinsics)
    return (state, state.normalised, _normalise(image), pose, ks, config)


def add_frame(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    keyframe_intrinsics: Intrinsics | None = None,
) -> KeyframeState:
    """Fuse one reference frame's photometric likelihood into the keyframe volume.

    ``intrinsics`` are the frame's; ``keyframe_intrinsics`` the keyframe's where its camera differs
    (None: the same camera).

    The frame's evidence is the keyframe's likelihood model's (``init_keyframe``'s ``calibration``):
    softmax(-SSD / T) for ``PaperLikelihood``, or a ``FusionCalibration``'s tempered, outlier-robust
    w (n + 1)^-beta weighted term with the parallax weight rho per ray. With a ``ScaleAdaptation`` the
    prior's scale is estimated again from all the evidence so far and the volume rebuilt at it.

    The same as ``fuse_frame(state, frame_log_likelihood(state, ...), config)``, in one compilation
    fewer."""
    return _add_frame(
        *_checked_frame(state, image, world_from_camera, intrinsics, config, keyframe_intrinsics)
    )


# Compiled with XLA's default options, not ``_compile.jit``'s: without the YNNPACK fusions this program
# (the alignment cost's log-sum-exp over the bins) ran slower on the 2-core machine (73 against 66 ms a
# frame in a scratch timing at c0b9e91; several times slower when the search's 19 rotations were one
# vmapped batch); ``make bench`` times it (the "pose refinement" row).
@eqx.filter_jit
def _refine_pose(state, keyframe_normalised, reference_normalised, pose, intrinsics, config, refinement):
    keyframe_intrinsics, frame_intrinsics = intrinsics  # see _checked_frame
    reference_from_keyframe = relative_pose(state.world_from_keyframe, pose)
    # The network's own distribution beside the keyframe's prior factor: the refinement picks its
    # weights and reads its gate's typical depth from them.
    refined = refinement.refine(
        keyframe_normalised,
        reference_normalised,
        state.prior_log,
        network_log(state, config),
        keyframe_intrinsics,
        frame_intrinsics,
        reference_from_keyframe,
        config,
    )
    return state.world_from_keyframe @ refined.inverse()


ROTATION_REFINEMENT = RotationRefinement()


def refine_pose(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    refinement: AbstractPoseRefinement = ROTATION_REFINEMENT,
    keyframe_intrinsics: Intrinsics | None = None,
) -> jaxlie.SE3:
    """The frame's camera-to-world pose with its rotation relative to the keyframe corrected by
    ``refinement`` (``_pose.py``: the rotation that best explains the frame under the keyframe's prior,
    depth integrated out; the camera centre is kept). Pass the result to ``add_frame``,
    ``frame_log_likelihood`` and ``inlier_fraction`` in place of the given pose. ``intrinsics`` and
    ``keyframe_intrinsics`` as in ``add_frame``; ``NoPoseRefinement()`` returns the pose unchanged."""
    if not isinstance(refinement, AbstractPoseRefinement):
        raise TypeError(
            f"refinement: need an AbstractPoseRefinement (RotationRefinement(), NoPoseRefinement()), "
            f"got {type(refinement).__name__}"
        )
    checked = _checked_frame(state, image, world_from_camera, intrinsics, config, keyframe_intrinsics)
    if isinstance(refinement, NoPoseRefinement):  # the given pose itself, not its round trip via T_rk
        return checked[3]
    return _refine_pose(*checked, refinement)


def frame_log_likelihood(
    state: KeyframeState,
    image: Float[ArrayLike, "H W 3"],
    world_from_camera,
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    keyframe_intrinsics: Intrinsics | None = None,
) -> FrameLikelihood:
    """The reference frame's photometric evidence, a ``FrameLikelihood``, that ``add_frame`` fuses
    (``intrinsics`` and ``keyframe_intrinsics`` as there).

    Its log l(k) is, up to a per-ray constant (fusion renormalises each ray), -SSD_k / T with the
    neutral value for invalid bins, or with a ``FusionCalibration`` the weighted mixture
    w_n log((1 - eps) softmax(-SSD / T) + eps / K), with the parallax per bin for the weight rho that
    ``fuse_frame`` applies, and, where the keyframe's scale model reads it (``evidence="paper"``), the
    untempered -SSD / T beside it (``paper_log_likelihood``). It depends on the state only through the
    keyframe's image, pose, likelihood model and scale model and the count n of frames it has fused:
    volumes of one keyframe that fused the same frames (the ablations of ``python -m eval``) can share
    it, one cost volume per frame instead of one per volume."""
    return _frame_log_likelihood(
        *_checked_frame(state, image, world_from_camera, intrinsics, config, keyframe_intrinsics)
    )


def fuse_frame(
    state: KeyframeState, likelihood: FrameLikelihood | Float[ArrayLike, "H W K"], config: FusionConfig
) -> KeyframeState:
    """p(k) proportional to p(k) l(k)^rho per ray, and one more frame counted: ``add_frame``'s second half.

    ``likelihood`` is a ``FrameLikelihood`` (rho from its parallax and this state's volume) or a plain
    log l(k) volume (rho = 1). The evidence is added to the state's, and the volume rebuilt from its
    factors (with the scale estimated again, for a ``ScaleAdaptation``)."""
    check_state(state, config)
    shape = (config.height, config.width, config.num_bins)
    if isinstance(likelihood, FrameLikelihood):
        check_array(likelihood.log_likelihood, "likelihood.log_likelihood", shape=shape)
        if likelihood.steps is not None:
            check_array(likelihood.steps, "likelihood.steps", shape=shape)
        if likelihood.paper_log_likelihood is not None:
            check_array(likelihood.paper_log_likelihood, "likelihood.paper_log_likelihood", shape=shape)
    else:
        likelihood = check_array(likelihood, "likelihood", shape=shape)
    return _with_leaves(state, _fuse_frame_leaves(state, likelihood, config))


@jit
def _prior_volume(state):
    return jax.nn.softmax(state.prior_log, axis=-1)


def prior_volume(state: KeyframeState) -> Float[Array, "H W K"]:
    """The keyframe's prior alone, at its current scale estimate: softmax(``state.prior_log``). With a
    ``ScaleAdaptation`` this is the scale-adapted network prior (what the frames taught the prior's
    scale, without their depth evidence); with ``FixedScale`` the network's (calibrated) prior."""
    if not isinstance(state, KeyframeState):
        raise ValueError(f"state: need a fusion_jax.KeyframeState, got {type(state).__name__}")
    return _prior_volume(state)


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
    return _inlier_fraction(
        *_checked_frame(state, image, world_from_camera, intrinsics, config, keyframe_intrinsics)
    )


def needs_new_keyframe(fraction, config: FusionConfig) -> bool:
    """The keyframe policy: a new keyframe once the inlier fraction drops below the threshold."""
    return bool(fraction < config.keyframe_inlier_fraction)


__all__ = [
    "FrameLikelihood",
    "KeyframeState",
    "prior_volume",
    "sequence_scale",
    "add_frame",
    "inlier_fraction",
    "init_keyframe",
    "needs_new_keyframe",
]
