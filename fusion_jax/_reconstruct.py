"""``reconstruct``: keyframe depth and uncertainty maps of a posed image sequence, and their point cloud.

Arrays in, arrays out (file formats live in ``fusion_jax.data`` and the CLI in ``fusion_jax.cli``).
Each frame may have its own intrinsics (a COLMAP model with one camera per image): the keyframe's rays
use its own K and each reference frame is projected with its own. Without ``views`` the loop is the
evaluation's keyframe policy without ground truth (for a video-rate sequence):

    frame 0 starts a keyframe: the volume is the prior of its image;
    the first frame after a keyframe is always fused (``add_frame``);
    later frames are fused while ``inlier_fraction >= config.keyframe_inlier_fraction``; below it the
    current keyframe is finished and the frame starts a new one, prior x the old volume warped into it.

(a new keyframe fuses the old volume only when both have the same intrinsics, as the warp takes one K).
With ``views`` (``fusion_jax._views.select_views``: photo collections, SfM or COLMAP input) each
``ViewPlan`` is a keyframe that starts from its prior and fuses exactly its reference frames, as
multi-view stereo does.

A finished keyframe (one that fused at least one frame; a last keyframe with none is left out) gives

    depth_i = ``extract_depth`` of its volume (the regularised KDE minimum), metres in [min_depth, max_depth]
    std_i   = sqrt(sum_k p_ik (d_k - mean_i)^2)  (``depth_std`` of the fused volume), metres

Point cloud: each kept pixel X_w = T_wc (depth K^-1 [u, v, 1]) with the keyframe image's colour and
confidence = 1 / (1 + std / depth) (1 for a certain pixel, 1/2 where the std equals the depth: the
same in any units). A pixel is kept when std / depth <= max_relative_std and its depth is strictly
inside the bin range (a depth clipped to the range is no measurement). The cloud is the union of every
keyframe's points (no merging of overlaps).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import jax.numpy as jnp
import numpy as np
from jaxtyping import Bool, Float, UInt8
from tqdm import tqdm

from ._camera import Intrinsics, as_pose
from ._config import FusionConfig
from ._extraction import DEFAULT_SOLVER, Init, extract_depth
from ._likelihood import PAPER_LIKELIHOOD, AbstractLikelihood
from ._mapper import (
    ROTATION_REFINEMENT,
    add_frame,
    init_keyframe,
    inlier_fraction,
    needs_new_keyframe,
    refine_pose,
    sequence_scale,
)
from ._pose import AbstractPoseRefinement
from ._prior import Prior
from ._regularisers import AbstractRegulariser, NormalRegulariser
from ._scale import FIXED_SCALE, AbstractScaleModel
from ._solvers import AbstractExtractionSolver, stop_reason
from ._uncertainty import depth_std
from ._views import ViewPlan

# (image, its intrinsics) -> Prior; a network with a canonical focal length needs the intrinsics.
PriorFn = Callable[[Float[np.ndarray, "H W 3"], Intrinsics], Prior]
# A keyframe's regulariser: the same for every keyframe, or made from each keyframe's prior.
RegulariserSpec = AbstractRegulariser | Callable[[Prior], AbstractRegulariser]


@dataclasses.dataclass(frozen=True)
class KeyframeDepth:
    """One keyframe's result: its frame index, depth and std maps (metres), frames fused, convergence."""

    index: int
    depth: Float[np.ndarray, "H W"]
    std: Float[np.ndarray, "H W"]
    converged: bool
    frames_fused: int
    references: tuple[int, ...] = ()  # the frames fused, with ``views``; () for the sequential policy
    # Why the extraction stopped (``stop_reason``): "budget" is the fitted stopping rule's stop (the
    # model's ``solver``), not a failure to converge.
    stop_reason: str = "converged"
    # The prior's scale the keyframe's frames estimated (depth = scale x the network's; 1 with
    # ``FixedScale``) and the posterior std of its log: where the poses are not in metres, 1 / scale
    # estimates metres per pose unit.
    scale: float = 1.0
    scale_log_std: float = 0.0

    def confidence(self) -> Float[np.ndarray, "H W"]:
        """1 / (1 + std / depth), per pixel (see the module docstring)."""
        return 1.0 / (1.0 + self.std / np.maximum(self.depth, 1e-12))


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """Every finished keyframe, the number of frames read, the config and prior used."""

    keyframes: list[KeyframeDepth]
    frames: int
    config: FusionConfig
    prior: str


@dataclasses.dataclass(frozen=True)
class PriorModel:
    """A prior with the settings it is mapped with: ``prior`` (image, intrinsics) -> ``Prior``; the
    keyframes' likelihood model, scale model, normal-term weight λ and the extraction ``solver`` of the
    normal term at that λ.

    The defaults are the paper's (raw prior, softmax(-SSD / T) per frame, the network's scale, λ = 1e7)
    and ``StencilNewton()`` to convergence; ``shipped_network_prior`` returns the shipped network with
    the values fitted for it."""

    prior: PriorFn
    name: str = "custom"
    likelihood: AbstractLikelihood = PAPER_LIKELIHOOD
    scale: AbstractScaleModel = FIXED_SCALE
    lambda_normal: float = NormalRegulariser.paper_weight
    solver: AbstractExtractionSolver = DEFAULT_SOLVER


def shipped_network_prior(config: FusionConfig | None = None) -> tuple[PriorModel, FusionConfig]:
    """The shipped network as a ``PriorModel``, and ``config`` (default: FusionConfig()).

    Its λ is the normal-term weight calibrated for it (``python -m train.calibrate``, the paper's 1e7
    when the checkpoint has none), its likelihood the fitted ``FusionCalibration``
    (``python -m train.calibrate_fusion``; the paper's model when none) and its scale model the fitted
    ``ScaleAdaptation`` (``python -m train.calibrate_scale``; ``FixedScale`` when none) and its solver
    the stopping rule fitted with λ (``python -m train.calibrate_extraction``,
    ``PriorNetwork.extraction_solver``; ``StencilNewton()`` when none), all read from the checkpoint's
    metadata. ``config`` must share the network's bins."""
    from .network import PriorNetwork

    net = PriorNetwork.from_checkpoint()
    config = FusionConfig() if config is None else config
    net.check_config(config)
    model = PriorModel(
        net.predict, "network", net.likelihood, net.scale_model, net.lambda_normal, net.extraction_solver
    )
    return model, config


def frame_intrinsics(intrinsics: Intrinsics | Sequence[Intrinsics], n: int) -> list[Intrinsics]:
    """One ``Intrinsics`` per frame: ``intrinsics`` repeated, or the given list of n."""
    if isinstance(intrinsics, Intrinsics):
        return [intrinsics] * n
    out = list(intrinsics)
    if len(out) != n or not all(isinstance(k, Intrinsics) for k in out):
        raise ValueError(f"intrinsics: need one Intrinsics or a list of {n} (one per frame), got {len(out)}")
    return out


def _same(a: Intrinsics, b: Intrinsics) -> bool:
    return a is b or bool(np.array_equal(np.asarray(a.matrix()), np.asarray(b.matrix())))


def _poses(poses, n: int) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape != (n, 4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"poses: got shape {arr.shape}, need ({n}, 4, 4) finite camera-to-world matrices")
    return arr


def reconstruct(
    images: Float[np.ndarray, "N H W 3"] | Sequence[Float[np.ndarray, "H W 3"]],
    poses: Float[np.ndarray, "N 4 4"],
    intrinsics: Intrinsics | Sequence[Intrinsics],
    prior: PriorModel | PriorFn,
    config: FusionConfig | None = None,
    *,
    regulariser: RegulariserSpec | None = None,
    init: Init = "argmax",
    solver: AbstractExtractionSolver | None = None,
    views: Sequence[ViewPlan] | None = None,
    pose_refinement: AbstractPoseRefinement = ROTATION_REFINEMENT,
    progress: bool = False,
) -> Reconstruction:
    """Keyframe depth and std maps of N posed images (see the module docstring).

    images: (N, H, W, 3) float RGB in [0, 1] (or a list of (H, W, 3)) at ``config``'s resolution;
    poses: (N, 4, 4) camera-to-world; intrinsics: of those images, one for all or a list of N;
    prior: a ``PriorModel`` (the prior and the likelihood, scale model and λ it is mapped with; e.g.
    ``shipped_network_prior()``'s) or a plain (image, intrinsics) -> ``Prior`` function, mapped with the
    paper's settings (``PriorModel(fn)``); config: None is FusionConfig().
    regulariser: an ``AbstractRegulariser`` for every keyframe (e.g. ``TVRegulariser()``) or a function
    of each keyframe's ``Prior`` (e.g. ``functools.partial(NormalRegulariser.from_prior, weight=10.0)``);
    None is the normal term on each keyframe's prior with the model's λ. ``regulariser`` / ``init`` /
    ``solver`` go to ``extract_depth``; ``solver`` None is the model's with its own normal term
    (``regulariser`` None), else ``StencilNewton()`` (a stopping rule fitted for one regulariser and λ
    is not one for another). With a ``ScaleAdaptation`` each keyframe estimates the prior's
    scale from its frames, starting from the last keyframe's estimate (the sequence's).
    views: the keyframes and the frames each fuses (``select_views``); None is the sequential policy.
    pose_refinement: how each frame's pose is corrected against its keyframe before it is tested and
    fused (``refine_pose``; ``NoPoseRefinement()`` keeps the given poses, as the paper does).
    Needs at least 2 images.
    """
    model = prior if isinstance(prior, PriorModel) else PriorModel(prior)
    prior, name, calibration, scale = model.prior, model.name, model.likelihood, model.scale
    config = FusionConfig() if config is None else config
    if solver is None:
        solver = model.solver if regulariser is None else DEFAULT_SOLVER
    if regulariser is None:
        regulariser = functools.partial(NormalRegulariser.from_prior, weight=model.lambda_normal)
    n = len(images)
    if n < 2:
        raise ValueError(f"images: need at least 2, got {n}")
    poses = [as_pose(p, f"poses[{i}]") for i, p in enumerate(_poses(poses, n))]  # converted once each
    ks = frame_intrinsics(intrinsics, n)
    keyframes: list[KeyframeDepth] = []
    state, index = None, 0

    def keyframe_depth(state, index, references=()) -> KeyframeDepth:
        reg = regulariser if isinstance(regulariser, AbstractRegulariser) else regulariser(state.prior)
        e = extract_depth(state.probabilities, ks[index], config, regulariser=reg, solver=solver, init=init)
        return KeyframeDepth(
            index=index,
            depth=np.asarray(e.depth, np.float32),
            std=np.asarray(depth_std(state.probabilities, config), np.float32),
            converged=bool(e.converged),
            stop_reason=stop_reason(e.result),
            frames_fused=int(state.frames_fused),
            references=tuple(references),
            scale=float(state.scale.factor),
            scale_log_std=float(state.scale.std),
        )

    def refine(state, image, i, index):
        """Frame i's pose, refined against the keyframe ``index``'s state."""
        return refine_pose(
            state, image, poses[i], ks[i], config, refinement=pose_refinement, keyframe_intrinsics=ks[index]
        )

    # A finished keyframe's extraction runs in a worker thread while the loop maps the next frames:
    # XLA:CPU runs an extraction's small per-step programs on about one core, and JAX releases the GIL
    # while they run. At most ``workers`` wait at once (each holds its volume), in keyframe order; the
    # results are the same programs' results as one after the other.
    workers = os.cpu_count() or 1
    pending: collections.deque = collections.deque()

    def finish(pool, references=()):
        while len(pending) >= workers:
            keyframes.append(pending.popleft().result())
        pending.append(pool.submit(keyframe_depth, state, index, references))

    if views is not None:
        plans = list(views)
        for plan in plans:
            if not 0 <= plan.keyframe < n or not all(
                0 <= r < n and r != plan.keyframe for r in plan.references
            ):
                raise ValueError(f"views: {plan} names a frame outside 0..{n - 1} or its own keyframe")
        with (
            ThreadPoolExecutor(max_workers=workers) as pool,
            tqdm(total=len(plans), desc="keyframes", unit="keyframe", disable=not progress) as bar,
        ):
            for plan in plans:
                bar.update(1)
                index = plan.keyframe
                image = jnp.asarray(images[index], jnp.float32)
                # No warp between a collection's keyframes, but its scale is the scene's: hand it on.
                handed = None if state is None else sequence_scale(state)
                state = init_keyframe(
                    image,
                    poses[index],
                    prior(image, ks[index]),
                    config,
                    calibration=calibration,
                    scale=scale,
                    scale_sequence=handed,
                )
                for r in plan.references:
                    frame = jnp.asarray(images[r], jnp.float32)
                    pose = refine(state, frame, r, index)
                    state = add_frame(state, frame, pose, ks[r], config, keyframe_intrinsics=ks[index])
                if int(state.frames_fused) >= 1:
                    finish(pool, plan.references)
            while pending:
                keyframes.append(pending.popleft().result())
        return Reconstruction(keyframes, n, config, name)

    # The tqdm bar is closed on Ctrl-C too; the pool then waits for the (at most ``workers``) running solves.
    with (
        ThreadPoolExecutor(max_workers=workers) as pool,
        tqdm(total=n, desc="frames", unit="frame", disable=not progress) as bar,
    ):
        for i in range(n):
            bar.update(1)
            image = jnp.asarray(images[i], jnp.float32)
            if state is None:
                state = init_keyframe(
                    image, poses[i], prior(image, ks[i]), config, calibration=calibration, scale=scale
                )
                index = i
                continue
            pose = refine(state, image, i, index)
            if int(state.frames_fused) >= 1:
                fraction = inlier_fraction(state, image, pose, ks[i], config, keyframe_intrinsics=ks[index])
                if needs_new_keyframe(fraction, config):
                    finish(pool)
                    same = _same(ks[index], ks[i])  # the volume warp takes one K for both keyframes
                    state = init_keyframe(
                        image,
                        poses[i],
                        prior(image, ks[i]),
                        config,
                        previous=state if same else None,
                        intrinsics=ks[i] if same else None,
                        calibration=calibration,
                        scale=scale,
                        scale_sequence=sequence_scale(state),
                    )
                    index = i
                    continue
            state = add_frame(state, image, pose, ks[i], config, keyframe_intrinsics=ks[index])
        if int(state.frames_fused) >= 1:
            finish(pool)
        while pending:
            keyframes.append(pending.popleft().result())
    return Reconstruction(keyframes, n, config, name)


def keep_mask(
    keyframe: KeyframeDepth, config: FusionConfig, max_relative_std: float
) -> Bool[np.ndarray, "H W"]:
    """Pixels that go into the cloud: std / depth <= max_relative_std, depth strictly inside
    (min_depth, max_depth)."""
    d = keyframe.depth
    lo, hi = config.min_depth * (1 + 1e-4), config.max_depth * (1 - 1e-4)
    inside = np.isfinite(d) & (d > lo) & (d < hi)
    return inside & (keyframe.std <= max_relative_std * np.where(inside, d, 0.0))


def point_cloud(
    reconstruction: Reconstruction,
    images: Float[np.ndarray, "N H W 3"] | Sequence[Float[np.ndarray, "H W 3"]],
    poses: Float[np.ndarray, "N 4 4"],
    intrinsics: Intrinsics | Sequence[Intrinsics],
    *,
    max_relative_std: float = float("inf"),
) -> tuple[Float[np.ndarray, "P 3"], UInt8[np.ndarray, "P 3"], Float[np.ndarray, " P"]]:
    """World points, RGB (uint8) and confidence 1 / (1 + std / depth) of every kept keyframe pixel."""
    poses = _poses(poses, len(images))
    ks = frame_intrinsics(intrinsics, len(images))
    config = reconstruction.config
    v, u = np.mgrid[0 : config.height, 0 : config.width].astype(np.float64)
    xyz, rgb, conf = [], [], []
    for kf in reconstruction.keyframes:
        k = ks[kf.index]
        fx, fy, cx, cy = (float(t) for t in (k.fx, k.fy, k.cx, k.cy))
        m = keep_mask(kf, config, max_relative_std)
        d = kf.depth[m].astype(np.float64)
        cam = np.stack([(u[m] - cx) / fx * d, (v[m] - cy) / fy * d, d], axis=-1)
        pose = poses[kf.index]
        xyz.append(cam @ pose[:3, :3].T + pose[:3, 3])
        colour = np.asarray(images[kf.index], np.float32)[m]
        rgb.append(np.clip(np.round(colour * 255.0), 0, 255).astype(np.uint8))
        conf.append(kf.confidence()[m])
    if not xyz:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32)
    return (
        np.concatenate(xyz).astype(np.float32),
        np.concatenate(rgb),
        np.concatenate(conf).astype(np.float32),
    )


__all__ = [
    "KeyframeDepth",
    "PriorModel",
    "Reconstruction",
    "frame_intrinsics",
    "keep_mask",
    "point_cloud",
    "reconstruct",
    "shipped_network_prior",
]
