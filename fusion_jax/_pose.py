"""A frame's rotation refined against its keyframe by photometric alignment, before its cost volume.

Given poses (motion capture, SfM, a phone's VIO) are not exact, and on a slowly translating camera a
small rotation error moves the warp as much as the parallax that the cost volume measures: the
evidence then favours wrong depths everywhere. The translation carries the metric scale and is left as
given (so is the frame's camera centre); the rotation is corrected by ``omega`` in so(3), applied in
the frame's camera, T_rk(omega) = exp(omega) T_rk, at the minimum of

    f(omega) = sum_p -log sum_k q_p(k) exp(-c_pk(omega) / tau) + |omega|^2 / (2 sigma^2)

    c_pk(omega) = min(|B I_r(pi(T_rk(omega) d_k K^-1 p)) - B I_k(p)|^2, c_max)

(the sum over k runs over the bins whose sample lands inside the frame, q_p renormalised over them)

over the keyframe pixels p of a grid (every ``stride``-th pixel), with B a 3x3 box blur of the
normalised images (it widens the basin of the alignment to a few pixels), d_k the bin midpoints, q_p
the weights per ray (normalised: the keyframe's prior factor or the network's own distribution at its
scale estimate, ``RotationRefinement.weights``), tau = T / 9 (one pixel's share of the
3x3 patch SSD's temperature T) and c_max a cap for occlusions and specularities.

f is the negative log marginal likelihood of the frame under the prior, depth integrated out. A
rotation that moves the warp along the epipolar lines can be explained by a depth per pixel (that is
the translation's parallax, and the scale with it): f is nearly flat in that direction, and the
Gaussian prior holds the pose there: about the axis z x t, whose rotation mimics the lateral
translation's parallax (what a wrong depth scale looks like), its width is tight (``parallax_std``),
so the evidence for the scale stays with the depths; about the other axes it is sigma. Across the
lines no depth explains the misalignment, and f corrects it. The weights q matter: with a uniform q,
a pixel whose near bins sweep a long epipolar segment finds a match somewhere on it, and f rewards
rotations that keep long segments in the image rather than aligned ones.

Refining pays where the parallax is small (``parallax_angle`` below ``max_parallax``, fitted on
non-TUM data by ``python -m train.calibrate_pose``): there a rotation error is as large as the
parallax. Where the parallax is large the error matters less than the alignment's own mistakes
(occlusions, patches seen at an angle), and the given rotation is kept.

The minimiser (``quadratic_search``) fits quadratics to f on shrinking grids: bilinear interpolation
makes f piecewise smooth, and its exact Hessian measures the kinks between pixels (far larger than
the basin's curvature, and of either sign), so Newton steps on it, or a line search on its gradient, do not
converge to the basin's minimum; a fit at the grid's scale sees the basin.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_depths
from ._camera import Intrinsics
from ._config import FusionConfig
from ._image import bilinear_taps, box_sum_3x3


class AbstractPoseRefinement(eqx.Module):
    """How a frame's pose relative to its keyframe is corrected before its evidence is computed."""

    @abc.abstractmethod
    def refine(
        self,
        keyframe_normalised: Float[ArrayLike, "H W 3"],
        reference_normalised: Float[ArrayLike, "H W 3"],
        prior_log: Float[ArrayLike, "H W K"],
        network_log: Float[ArrayLike, "H W K"],
        keyframe_intrinsics: Intrinsics,
        reference_intrinsics: Intrinsics,
        reference_from_keyframe: jaxlie.SE3,
        config: FusionConfig,
    ) -> jaxlie.SE3:
        """T_rk, corrected. ``prior_log``: the keyframe's prior factor per ray; ``network_log``: the
        network's own distribution at the keyframe's scale estimate (both logs, any normalisation)."""


class NoPoseRefinement(AbstractPoseRefinement):
    """The given poses as they are (the paper's model)."""

    def refine(
        self,
        keyframe_normalised,
        reference_normalised,
        prior_log,
        network_log,
        keyframe_intrinsics,
        reference_intrinsics,
        reference_from_keyframe,
        config,
    ):
        return reference_from_keyframe


class RotationRefinement(AbstractPoseRefinement):
    """The rotation at the minimum of the depth-marginalised alignment cost (module docstring).

    ``rounds``: grid rounds of ``quadratic_search`` (fixed: a frame's cost does not depend on its
    data), the first with a spacing of ``step`` radians (0.4 degrees), halved each round; ``stride``:
    the pixel grid's spacing; ``prior_std``: sigma, radians (1 degree: weak, it decides only where the
    images do not); ``parallax_std``: sigma about the axis z x t (0.017 degrees: held); ``max_cost``:
    c_max, in normalised intensity squared (unit variance images: 4 is a 2-sigma difference);
    ``max_parallax``: refine only where ``parallax_angle`` is below it, radians (fitted; above it the
    given rotation is kept, and the search is not run); ``weights``: q, "network" (the network's own
    distribution at the keyframe's scale estimate) or "prior" (the keyframe's ``prior_log``, the
    likelihood calibration's tempered prior).
    """

    rounds: int = eqx.field(static=True, default=2)
    step: float = eqx.field(static=True, default=0.007)
    stride: int = eqx.field(static=True, default=4)
    prior_std: float = eqx.field(static=True, default=0.0175)
    parallax_std: float = eqx.field(static=True, default=0.0003)
    # Fitted by python -m train.calibrate_pose on HoloLens and 7-Scenes (results/pose_calibration.json).
    max_parallax: float = eqx.field(static=True, default=0.025472447276115417)
    weights: str = eqx.field(static=True, default="prior")
    max_cost: float = eqx.field(static=True, default=4.0)

    def __check_init__(self):
        if self.weights not in ("network", "prior"):
            raise ValueError(f"RotationRefinement.weights: 'network' or 'prior', got {self.weights!r}")

    def objective(
        self,
        keyframe_normalised,
        reference_normalised,
        weights_log,
        keyframe_intrinsics,
        reference_intrinsics,
        reference_from_keyframe,
        config,
    ):
        """f as a function of omega (see the module docstring), with its images, weights q (log, any
        normalisation) and grid fixed."""
        h, w, channels = keyframe_normalised.shape
        s = self.stride
        key = _blur(jnp.asarray(keyframe_normalised))[s // 2 :: s, s // 2 :: s]
        log_q = jax.nn.log_softmax(jnp.asarray(weights_log)[s // 2 :: s, s // 2 :: s], axis=-1)
        ref = _blur(jnp.asarray(reference_normalised))
        rays = keyframe_intrinsics.rays(h, w)[s // 2 :: s, s // 2 :: s]
        depths = bin_depths(config)
        tau = config.photometric_temperature / 9.0
        r0 = reference_from_keyframe.rotation().as_matrix()
        t = reference_from_keyframe.translation()
        k = reference_intrinsics
        # The rotation axis whose flow mimics the lateral translation's parallax (z x t, in the frame's
        # camera): a rotation about it is what a wrong depth scale looks like, so its prior is parallax_std.
        lateral = jnp.cross(jnp.asarray([0.0, 0.0, 1.0]), t)
        norm = jnp.linalg.norm(lateral)
        axis = jnp.where(norm > 1e-9, lateral / jnp.maximum(norm, 1e-9), 0.0)

        def f(omega):
            rotation = jaxlie.SO3.exp(omega).as_matrix() @ r0
            rotated = jnp.einsum("ij,...j->...i", rotation, rays)
            x, y, z = (depths * rotated[..., i, None] + t[i] for i in range(3))
            safe_z = jnp.where(z > 1e-6, z, 1e-6)
            taps = bilinear_taps(k.fx * x / safe_z + k.cx, k.fy * y / safe_z + k.cy, h, w)
            squared = sum((taps.sample(ref[..., c]) - key[..., c, None]) ** 2 for c in range(channels))
            # A sample outside the frame is no evidence: each pixel's likelihood is over its bins that land
            # inside, with q renormalised over them (a pixel with none adds nothing). Counting them at
            # c_max instead would reward rotations that keep more samples inside, whatever the images say.
            inside = taps.valid & (z > 1e-6)
            cost = jnp.minimum(squared, self.max_cost)
            num = jax.nn.logsumexp(jnp.where(inside, log_q - cost / tau, -1e30), axis=-1)
            den = jax.nn.logsumexp(jnp.where(inside, log_q, -1e30), axis=-1)
            data = jnp.where(jnp.any(inside, axis=-1), den - num, 0.0)
            along = jnp.dot(omega, axis)
            return (
                jnp.sum(data)
                + jnp.sum(omega**2) / (2.0 * self.prior_std**2)
                + along**2 * (1.0 / self.parallax_std**2 - 1.0 / self.prior_std**2) / 2.0
            )

        return f

    def refine(
        self,
        keyframe_normalised,
        reference_normalised,
        prior_log,
        network_log,
        keyframe_intrinsics,
        reference_intrinsics,
        reference_from_keyframe,
        config,
    ):
        f = self.objective(
            keyframe_normalised,
            reference_normalised,
            prior_log if self.weights == "prior" else network_log,
            keyframe_intrinsics,
            reference_intrinsics,
            reference_from_keyframe,
            config,
        )
        # The gate reads the network's typical depth, whichever weights the alignment uses (as fitted).
        small = parallax_angle(network_log, reference_from_keyframe, config) < self.max_parallax
        omega = jax.lax.cond(
            small,
            lambda: quadratic_search(f, jnp.zeros(3, jnp.float32), self.step, self.rounds),
            lambda: jnp.zeros(3, jnp.float32),
        )
        return jaxlie.SE3.from_rotation(jaxlie.SO3.exp(omega)) @ reference_from_keyframe


def parallax_angle(
    prior_log: Float[ArrayLike, "H W K"], reference_from_keyframe: jaxlie.SE3, config: FusionConfig
) -> Float[Array, ""]:
    """|t_rk| / d_bar, radians: the baseline over the prior's typical depth d_bar = exp(mean over rays of
    E_q[log d]), the angle a point at that depth moves by between the two views."""
    log_q = jax.nn.log_softmax(jnp.asarray(prior_log), axis=-1)
    mean_log_depth = jnp.mean(jnp.sum(jnp.exp(log_q) * jnp.log(bin_depths(config)), axis=-1))
    return jnp.linalg.norm(reference_from_keyframe.translation()) / jnp.exp(mean_log_depth)


def _blur(image):
    return box_sum_3x3(image) / box_sum_3x3(jnp.ones(image.shape[:2] + (1,), image.dtype))


def quadratic_search(f, x0: Float[Array, " 3"], step: float, rounds: int) -> Float[Array, " 3"]:
    """Minimise f over a 3-vector by fitted quadratics on shrinking grids.

    Each round evaluates f on 19 points x + step g, g in {-1, 0, 1}^3 with at most two non-zero
    coordinates, fits a quadratic by least squares and moves to its minimum where
    the fit is convex and the minimum lies within 1.5 steps of x, else to the grid's best point; a move
    that does not lower f is refused. The step halves every round. Why not derivatives: bilinear
    interpolation makes f piecewise smooth, its exact Hessian measures the kinks between pixels (far
    larger than the basin's curvature, and of either sign), while the fit sees the basin's shape at the
    grid's scale."""
    cube = np.stack(np.meshgrid(*([np.arange(-1.0, 2.0)] * 3), indexing="ij"), -1).reshape(-1, 3)
    # The 19 points of {-1, 0, 1}^3 with at most two non-zero coordinates (the corners left out): they
    # still determine all ten coefficients of a quadratic in 3 variables, at 19 evaluations, not 27.
    grid = jnp.asarray(cube[np.sum(np.abs(cube), axis=1) <= 2], jnp.float32)
    i, j = jnp.triu_indices(3)
    design = jnp.concatenate(
        [jnp.ones((grid.shape[0], 1)), grid, grid[:, i] * grid[:, j] * jnp.where(i == j, 0.5, 1.0)], axis=1
    )
    fit = jnp.linalg.pinv(design)  # (10, 19): the least-squares coefficients of the 19 values

    def one_round(r, carry):
        x, fx = carry
        h = step * 0.5**r
        # One point after another (lax.map), not one vmapped batch: a batch of 19 rotations x the rays x the
        # bins falls out of the CPU's caches, and the search ran 1.6x slower (92 ms against 58 ms on the
        # 2-core machine at 256x192x64, the bench pair; /tmp scratch timing at c0b9e91).
        values = jax.lax.map(f, x + h * grid)
        c = fit @ values
        a = jnp.zeros((3, 3), values.dtype).at[i, j].set(c[4:]).at[j, i].set(c[4:])
        convex = jnp.linalg.eigvalsh(a)[0] > 0
        newton = -jnp.linalg.solve(jnp.where(convex, a, jnp.eye(3)), c[1:4])
        inside = convex & (jnp.max(jnp.abs(newton)) <= 1.5)
        move = jnp.where(inside, newton, grid[jnp.argmin(values)])
        trial = x + h * move
        f_trial = f(trial)
        better = jnp.isfinite(f_trial) & (f_trial < fx)
        return jnp.where(better, trial, x), jnp.where(better, f_trial, fx)

    x, _ = jax.lax.fori_loop(0, rounds, one_round, (x0, f(x0)))
    return x
