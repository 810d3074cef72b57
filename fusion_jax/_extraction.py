"""Depth extraction: minimise c(d) = c_f(d) + lambda c_reg(d) over the depth map.

    c_f(d) = -sum_i log f_i(d_i)            (the KDE of each pixel's fused distribution)
    c_reg  = c_n (normals + occlusions, lambda = 1e7) | c_tv (lambda = 1e2) | 0 (smoothing only)

Solvers:
- ``"newton"`` (default): ``StencilNewton`` (``_newton.py``), an optimistix quasi-Newton solver. BFGS
  would keep a dense N x N inverse Hessian, 49,152^2 floats = 9.7 GB at 256x192; L-BFGS and
  NonlinearCG are matrix free but see the Hessian only through gradients, and the normal term
  (lambda = 1e7) makes it as ill-conditioned as a 2D Laplacian: L-BFGS is still 20x above the minimum
  after 110 steps. The Hessian's structure is known: the KDE term is per pixel, each regulariser couples
  only right and lower neighbours (a 5-point stencil, exact for c_n, the half-quadratic majoriser for
  c_tv). StencilNewton takes the regulariser's stencil exactly, estimates the KDE term's curvature per
  pixel by the secant of its gradient (clipped to [KDE_CURVATURE_FLOOR, 1] / sigma^2: the curvature
  (1 - Var_w[z]) / sigma^2 is at most 1 / sigma^2 and negative between separated modes) and solves
  each Newton system with multigrid-preconditioned conjugate gradients: ~10 steps to convergence.
- ``"lbfgs"``: ``optimistix.LBFGS`` for comparison, in preconditioned variables:
  d = d0 + D^-1/2 sum_l upsample_l(z_l), a Jacobi scaling (D = 1 / sigma^2 + lambda diag(H_reg)) of a
  hierarchical basis over an image pyramid, then a short solve in depth itself.
- ``"gd"``: the paper's reference, ``config.gd_steps`` steps of gradient descent with step size 0.2
  (0.05 for TV). Taken literally (raw gradient) that step diverges at once: the normal term's curvature
  is about 2 lambda = 2e7 per pixel. The paper does not say how its gradient was scaled; we apply the
  step to the same Jacobi-preconditioned gradient, d <- d - eta g / D, which is stable for eta < 1.
- ``"none"``: the initial depth (argmax of the volume: the paper's "No Optimisation").

Gradients flow through all of them: ``gd`` is unrolled, ``newton`` and ``lbfgs`` use optimistix's
implicit adjoint (the implicit function theorem at the optimum, solved with conjugate gradients).
"""

from __future__ import annotations

import functools
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._bins import bin_depths
from ._camera import Intrinsics
from ._checks import check_array
from ._config import FusionConfig
from ._fusion import safe_log
from ._kde import kde_log_pdf_from_log
from ._newton import AbstractCoupling, StencilNewton
from ._regularisers import normal_cost, normal_cost_hessian, tv_cost, tv_cost_majoriser
from ._stencil import Multigrid, MultigridCG, Stencil

Regulariser = Literal["none", "tv", "normals"]
Init = Literal["argmax", "expected"]
Solver = Literal["newton", "lbfgs", "gd", "none"]
REGULARISERS = ("none", "tv", "normals")
INITS = ("argmax", "expected")
SOLVERS = ("newton", "lbfgs", "gd", "none")
# Floor of the KDE curvature in the Newton model, as a fraction of 1 / sigma^2 (its maximum).
KDE_CURVATURE_FLOOR = 1e-2


class Extraction(eqx.Module):
    """An extracted depth map with its final cost c(d), the solver steps taken and whether it converged.

    ``converged`` is optimistix's verdict (``RESULTS.successful``: the tolerance was met before the step
    budget) for ``newton`` and ``lbfgs``; for ``gd`` (a fixed step count) whether its last step was
    within the same tolerance, |delta d| <= atol + rtol |d| at every pixel; always true for ``none``.
    """

    depth: Float[Array, "H W"]
    cost: Float[Array, ""]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]


def argmax_depth(probabilities: Float[ArrayLike, "H W K"], config: FusionConfig) -> Float[Array, "H W"]:
    """The depth of each ray's most probable bin."""
    return bin_depths(config)[jnp.argmax(probabilities, axis=-1)]


def expected_depth(probabilities: Float[ArrayLike, "H W K"], config: FusionConfig) -> Float[Array, "H W"]:
    """E[d] = sum_k p_k d_k (the paper's initialisation for the photometric-only volume)."""
    p = probabilities / jnp.sum(probabilities, axis=-1, keepdims=True)
    return jnp.sum(p * bin_depths(config), axis=-1)


def initial_depth(
    probabilities: Float[ArrayLike, "H W K"], config: FusionConfig, init: Init
) -> Float[Array, "H W"]:
    """The optimiser's starting point: ``argmax_depth`` or ``expected_depth``."""
    if init == "argmax":
        return argmax_depth(probabilities, config)
    if init == "expected":
        return expected_depth(probabilities, config)
    raise ValueError(f"init: got {init!r}, need one of {INITS}")


def _check_choice(value, name, choices):
    if value not in choices:
        raise ValueError(f"{name}: got {value!r}, need one of {choices}")


def extraction_cost(
    depth: Float[ArrayLike, "H W"],
    log_probabilities: Float[ArrayLike, "H W K"],
    normals: Float[ArrayLike, "H W 3"],
    boundaries: Float[ArrayLike, "H W"],
    rays: Float[ArrayLike, "H W 3"],
    config: FusionConfig,
    regulariser: Regulariser,
) -> Float[Array, ""]:
    """c(d) = -sum_i log f_i(d_i) + lambda c_reg(d)."""
    cost = -jnp.sum(kde_log_pdf_from_log(log_probabilities, depth, config))
    if regulariser == "normals":
        cost = cost + config.lambda_normal * normal_cost(depth, normals, boundaries, rays, config)
    elif regulariser == "tv":
        cost = cost + config.lambda_tv * tv_cost(depth)
    return cost


def preconditioner(
    depth0: Float[ArrayLike, "H W"],
    normals: Float[ArrayLike, "H W 3"],
    boundaries: Float[ArrayLike, "H W"],
    rays: Float[ArrayLike, "H W 3"],
    config: FusionConfig,
    regulariser: Regulariser,
) -> Float[Array, "H W"]:
    """D = 1 / sigma^2 + lambda diag(H_reg): a positive per-pixel curvature scale of c at ``depth0``."""
    diag = jnp.full(depth0.shape, 1.0 / config.kde_sigma**2, depth0.dtype)
    if regulariser == "normals":
        diag = diag + config.lambda_normal * normal_cost_hessian(normals, boundaries, rays, config).centre
    elif regulariser == "tv":
        diag = diag + config.lambda_tv * tv_cost_majoriser(depth0).centre
    return jax.lax.stop_gradient(diag)


class RegulariserCoupling(AbstractCoupling):
    """lambda c_reg as the coupled part of c for ``StencilNewton``: c_n exactly (it is quadratic), c_tv
    through its half-quadratic majoriser."""

    normal_hessian: Stencil | None
    regulariser: Regulariser = eqx.field(static=True)
    config: FusionConfig = eqx.field(static=True)

    def gradient(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        if self.regulariser == "normals":
            return self.config.lambda_normal * self.normal_hessian.mv(depth)  # c_n = d^T H d / 2
        if self.regulariser == "tv":
            return self.config.lambda_tv * jax.grad(tv_cost)(depth)
        return jnp.zeros_like(depth)

    def hessian(self, depth: Float[ArrayLike, "H W"]) -> Stencil | None:
        if self.regulariser == "normals":
            lam, h = self.config.lambda_normal, self.normal_hessian
        elif self.regulariser == "tv":
            lam, h = self.config.lambda_tv, tv_cost_majoriser(depth)
        else:
            return None
        return Stencil(lam * h.centre, lam * h.right, lam * h.down)


def implicit_adjoint(
    coupling_hessian: Stencil | None,
    shape: tuple[int, int],
    config: FusionConfig,
    scale: Float[ArrayLike, "H W"] | None = None,
) -> optx.ImplicitAdjoint:
    """optimistix's implicit adjoint with a multigrid-preconditioned CG (``MultigridCG``).

    The preconditioner models the Hessian of c in the solver's variables: the regulariser's stencil
    (lambda included) plus 1 / sigma^2, the KDE term's largest curvature, on the diagonal; with
    ``scale`` (variables u with d = d_0 + scale * u) it is S H S.
    """
    h, w = shape
    diag = jnp.full(shape, 1.0 / config.kde_sigma**2, jnp.float32)
    if coupling_hessian is None:
        model = Stencil(diag, jnp.zeros((h, w - 1), jnp.float32), jnp.zeros((h - 1, w), jnp.float32))
    else:
        model = Stencil(diag + coupling_hessian.centre, coupling_hessian.right, coupling_hessian.down)
    if scale is not None:
        model = model.scaled(scale)
    return optx.ImplicitAdjoint(linear_solver=MultigridCG(Multigrid(jax.lax.stop_gradient(model))))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _with_known_value(fn, value, *args):
    """fn(*args) when its value is already known: the primal returns ``value``, derivatives are fn's."""
    return value


@_with_known_value.defjvp
def _with_known_value_jvp(fn, primals, tangents):
    value, *args = primals
    _, *t_args = tangents
    return value, jax.jvp(fn, tuple(args), tuple(t_args))[1]


def extract_depth(
    probabilities: Float[ArrayLike, "H W K"],
    normals: Float[ArrayLike, "H W 3"],
    boundaries: Float[ArrayLike, "H W"],
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    regulariser: Regulariser = "normals",
    init: Init = "argmax",
    solver: Solver = "newton",
) -> Extraction:
    """Extract a depth map from a probability volume by minimising c(d) (see module docstring)."""
    _check_choice(regulariser, "regulariser", REGULARISERS)
    _check_choice(init, "init", INITS)
    _check_choice(solver, "solver", SOLVERS)
    h, w = config.shape
    probabilities = check_array(probabilities, "probabilities", shape=(h, w, config.num_bins), finite=True)
    normals = check_array(normals, "normals", shape=(h, w, 3), finite=True)
    boundaries = check_array(boundaries, "boundaries", shape=(h, w), finite=True)
    rays = intrinsics.rays(h, w)
    log_p = safe_log(probabilities, config)
    # The start point: argmax is piecewise constant (zero derivative); the expected depth is smooth, and
    # "none" and the unrolled "gd" differentiate through it. The implicit adjoints of "newton" and
    # "lbfgs" differentiate the optimum, which does not depend on where the solve started.
    d0_differentiable = initial_depth(probabilities, config, init)
    d0 = jax.lax.stop_gradient(d0_differentiable)

    def cost(depth):
        return extraction_cost(depth, log_p, normals, boundaries, rays, config, regulariser)

    if solver == "none":
        d0 = d0_differentiable
        return Extraction(d0, cost(d0), jnp.asarray(0, jnp.int32), jnp.asarray(True))

    # lambda c_reg as a stencil: the Newton model, and the implicit adjoints' preconditioner (lbfgs too).
    hessian = normal_cost_hessian(normals, boundaries, rays, config) if regulariser == "normals" else None
    coupling = RegulariserCoupling(jax.lax.stop_gradient(hessian), regulariser, config)

    if solver == "newton":
        # The KDE term's curvature (1 - Var_w[z]) / sigma^2 is at most 1 / sigma^2; the floor keeps the
        # Newton model positive definite where it is concave (between separated modes).
        bounds = (KDE_CURVATURE_FLOOR / config.kde_sigma**2, 1.0 / config.kde_sigma**2)

        def cost_d(depth, args):
            return extraction_cost(depth, *args, config, regulariser)

        sol = optx.minimise(
            cost_d,
            StencilNewton(config.solver_rtol, config.solver_atol, coupling, bounds, config.solver_cg_steps),
            d0,
            args=(log_p, normals, boundaries, rays),
            max_steps=config.solver_max_steps,
            throw=False,
            adjoint=implicit_adjoint(coupling.hessian(d0), (h, w), config),
            tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}),
        )
        depth = jnp.clip(sol.value, config.min_depth, config.max_depth)
        # The solver's last accepted cost is the cost of its solution unless clipping moved it: reuse it
        # (one KDE pass saved). Its derivatives are those of c at fixed depth: at the optimum dc/dd = 0
        # (and clipped pixels do not move), so that is the whole derivative (the envelope theorem).
        clipped = jnp.any(depth != sol.value)
        known = jax.lax.cond(clipped, lambda: cost(depth), lambda: sol.state.f_info.f)
        fixed = jax.lax.stop_gradient(depth)
        final = _with_known_value(
            functools.partial(extraction_cost, config=config, regulariser=regulariser),
            jax.lax.stop_gradient(known),
            *(fixed, log_p, normals, boundaries, rays),
        )
        return Extraction(
            depth, final, sol.stats["num_steps"].astype(jnp.int32), sol.result == optx.RESULTS.successful
        )

    diag = preconditioner(d0, normals, boundaries, rays, config, regulariser)

    if solver == "gd":
        eta = config.gd_step_size_tv if regulariser == "tv" else config.gd_step_size
        grad = jax.grad(cost)

        def step(_, carry):
            d, _ = carry
            # TV's curvature moves with d (1 / |grad d| where the map is flat): its Jacobi scale is
            # re-read every step, or the unrolled derivative of the iteration blows up where d flattens.
            scale = (
                preconditioner(d, normals, boundaries, rays, config, regulariser)
                if regulariser == "tv"
                else diag
            )
            delta = eta * grad(d) / scale
            return d - delta, delta

        d_end, last = jax.lax.fori_loop(0, config.gd_steps, step, (d0_differentiable, jnp.zeros_like(d0)))
        depth = jnp.clip(d_end, config.min_depth, config.max_depth)
        small = jnp.abs(last) <= config.solver_atol + config.solver_rtol * jnp.abs(d_end)
        converged = jnp.all(small) & (config.gd_steps > 0)
        return Extraction(depth, cost(depth), jnp.asarray(config.gd_steps, jnp.int32), converged)

    scale = jax.lax.rsqrt(diag)
    shapes = pyramid_shapes(h, w)
    weights = level_weights(len(shapes), jnp.mean((1.0 / config.kde_sigma**2) / diag))

    def cost_z(z, args):
        log_p_, normals_, boundaries_, rays_, d0_, scale_ = args
        depth_ = d0_ + scale_ * from_pyramid(z, (h, w), weights)
        return extraction_cost(depth_, log_p_, normals_, boundaries_, rays_, config, regulariser)

    solver_ = optx.LBFGS(rtol=config.solver_rtol, atol=config.solver_atol)
    sol = optx.minimise(
        cost_z,
        solver_,
        tuple(jnp.zeros(shape, d0.dtype) for shape in shapes),
        args=jax.lax.stop_gradient((log_p, normals, boundaries, rays, d0, scale)),
        max_steps=config.solver_max_steps,
        throw=False,
    )
    z_depth = jax.lax.stop_gradient(d0 + scale * from_pyramid(sol.value, (h, w), weights))

    # The hierarchical basis is over-complete, so its Hessian is singular: gradients come from a short
    # polishing solve in depth itself, started at the optimum, whose implicit adjoint (conjugate gradients
    # on the Jacobi-scaled Hessian, positive definite at a strict minimum) is well posed.
    def cost_u(u, args):
        log_p_, normals_, boundaries_, rays_, scale_ = args
        return extraction_cost(
            z_depth + scale_ * u, log_p_, normals_, boundaries_, rays_, config, regulariser
        )

    polish = optx.minimise(
        cost_u,
        solver_,
        jnp.zeros_like(d0),
        args=(log_p, normals, boundaries, rays, scale),
        max_steps=config.solver_polish_steps,
        throw=False,
        adjoint=implicit_adjoint(coupling.hessian(d0), (h, w), config, scale),
        tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}),
    )
    # Depths outside the bin range have no support in the volume (only Gaussian tails): clip them.
    depth = jnp.clip(z_depth + scale * polish.value, config.min_depth, config.max_depth)
    steps = sol.stats["num_steps"] + polish.stats["num_steps"]
    # The polish has a small fixed budget by design: convergence is the main solve's.
    return Extraction(depth, cost(depth), steps.astype(jnp.int32), sol.result == optx.RESULTS.successful)


def pyramid_shapes(height: int, width: int, coarsest: int = 3) -> list[tuple[int, int]]:
    """Level shapes of the hierarchical basis: full resolution, then halving while both sides >= coarsest."""
    shapes = [(height, width)]
    while min(shapes[-1]) // 2 >= coarsest:
        shapes.append((shapes[-1][0] // 2, shapes[-1][1] // 2))
    return shapes


def level_weights(num_levels: int, unary_fraction: Float[ArrayLike, ""]) -> list[Float[Array, ""]]:
    """c_l = (1 + (4^l - 1) u)^-1/2: keeps every level's curvature near 1.

    A level-l variable moves ~4^l pixels: the pairwise (Laplacian-like) curvature of such a smooth bump
    does not grow with l in 2D, but the unary one grows like 4^l; u is the unary share of D.
    """
    u = jax.lax.stop_gradient(unary_fraction)
    return [jax.lax.rsqrt(1.0 + (4.0**level - 1.0) * u) for level in range(num_levels)]


def from_pyramid(levels, shape: tuple[int, int], weights) -> Float[Array, "H W"]:
    """sum_l c_l upsample_l(z_l): a hierarchical-basis change of variables (Szeliski 1990).

    The normal term behaves like a 2D Laplacian, whose condition number grows with the image size; in
    the hierarchical basis it grows only like log^2, so L-BFGS needs far fewer steps.
    """
    total = weights[0] * levels[0]
    for c, z in zip(weights[1:], levels[1:], strict=True):
        total = total + c * jax.image.resize(z, shape, "linear")
    return total
