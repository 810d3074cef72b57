"""The solvers of the depth extraction: minimise c(d) = c_f(d) + lambda c_reg(d) over the depth map.

    c_f(d) = -sum_i log f_i(d_i)            (the KDE of each pixel's fused distribution)

Each solver is an ``AbstractExtractionSolver``: its tolerances and step budgets are its (static) fields,
and ``solve(cost, depth0)`` minimises an ``ExtractionCost`` from ``depth0``.

- ``StencilNewton`` (the default): ``StencilQuasiNewton`` (``_newton.py``), an optimistix quasi-Newton
  solver. BFGS would keep a dense N x N inverse Hessian, 49,152^2 floats = 9.7 GB at 256x192; L-BFGS
  and NonlinearCG are matrix free but see the Hessian only through gradients, and the normal term
  (lambda = 1e7) makes it as ill-conditioned as a 2D Laplacian: L-BFGS is still 20x above the minimum
  after 110 steps. The Hessian's structure is known: the KDE term is per pixel, each regulariser couples
  only right and lower neighbours (a 5-point stencil, exact for c_n, the half-quadratic majoriser for
  c_tv). The solver takes the regulariser's stencil exactly, estimates the KDE term's curvature per
  pixel by the secant of its gradient (clipped to [curvature_floor, 1] / sigma^2: the curvature
  (1 - Var_w[z]) / sigma^2 is at most 1 / sigma^2 and negative between separated modes) and solves
  each Newton system with multigrid-preconditioned conjugate gradients (``make bench`` records its
  steps to convergence).
- ``HierarchicalLBFGS``: ``optimistix.LBFGS`` for comparison, in preconditioned variables
  d = d0 + D^-1/2 sum_l upsample_l(z_l), a Jacobi scaling (D = 1 / sigma^2 + diag(lambda H_reg)) of a
  hierarchical basis over an image pyramid (``_hierarchical.py``), then a short solve in depth itself.
- ``PaperGD``: the paper's reference, 100 steps of gradient descent with step size 0.2 (0.05 for TV).
  Taken literally (raw gradient) that step diverges at once: the normal term's curvature is about
  2 lambda = 2e7 per pixel. The paper does not say how its gradient was scaled; we apply the step to the
  same Jacobi-preconditioned gradient, d <- d - eta g / D, which is stable for eta < 1.
- ``NoSolver``: the initial depth (the argmax of the volume: the paper's "No Optimisation").

Gradients flow through all of them: ``PaperGD`` is unrolled, ``StencilNewton`` and ``HierarchicalLBFGS``
use optimistix's implicit adjoint (the implicit function theorem at the optimum, solved with
conjugate gradients).
"""

from __future__ import annotations

import abc
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._checks import check_count, check_weight
from ._config import FusionConfig
from ._hierarchical import from_pyramid, level_weights, pyramid_shapes
from ._kde import kde_log_pdf_from_log, kde_neg_log_pdf_curvature
from ._newton import AbstractCoupling, StencilQuasiNewton
from ._regularisers import AbstractRegulariser
from ._separable import separable_newton
from ._stencil import Multigrid, MultigridCG, Stencil

# Floor of the KDE curvature in the Newton model, as a fraction of 1 / sigma^2 (its maximum).
KDE_CURVATURE_FLOOR = 1e-2
_TAGS = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})


class ExtractionResult(optx.RESULTS):  # pyright: ignore
    """optimistix's ``RESULTS``, and one it has no member for: the line search failed. optimistix's
    backtracking search never reports a failure; it halves the step until the step budget runs out,
    which optimistix reports as the step cap (``_optimistix_result`` tells the two apart)."""

    line_search_failed = (
        "The line search was rejecting every step it tried, 10 or more in a row, when the step budget ran "
        "out: the direction does not descend (a wrong gradient or model)."
    )
    budget = (
        "The solve stopped at its step budget, and that budget is a stopping rule fitted together with "
        "lambda (an early stop: the fitted extraction, ``train.calibrate_extraction``), not a cap it ran "
        "into: the depth it returns is the estimate the rule chose, short of the cost's minimum."
    )


# ``stop_reason``'s labels, one per cause (several optimistix results share a cause).
STOP_REASONS = {
    "successful": "converged",
    "max_steps_reached": "step cap",
    "nonlinear_max_steps_reached": "step cap",
    "nonlinear_divergence": "divergence",
    "nonfinite": "divergence",
    "line_search_failed": "line search",
    "budget": "budget",
    "singular": "linear solve",
    "breakdown": "linear solve",
    "stagnation": "linear solve",
    "conlim": "linear solve",
    "nonfinite_input": "linear solve",
}
# A search whose step size has shrunk below this (10 halvings in a row) has failed, not slowed down. (Left
# to run on, it halves until y + step rounds to y in float32, about 24 halvings, which optimistix then
# accepts as a zero step and reports as converged: the step budget must end it before that to be seen.)
LINE_SEARCH_FAILED_STEP = 2.0**-10


def stop_reason(result) -> str:
    """Why a solve stopped, from its ``Extraction.result`` (or any optimistix ``RESULTS`` value):
    "converged", "budget" (the fitted step budget of an ``early_stop`` solver: its rule, not a failure),
    "step cap", "divergence" (non-finite or diverging iterates), "line search" or "linear solve"."""
    result = _as_result(result)
    for name, label in STOP_REASONS.items():
        if bool(result == getattr(ExtractionResult, name)):
            return label
    raise ValueError(f"stop_reason: not an optimistix result: {result!r}")


def _as_result(result) -> ExtractionResult:
    """An optimistix (or lineax) result as an ``ExtractionResult``."""
    if getattr(result, "_enumeration", None) is ExtractionResult:
        return result
    try:
        return ExtractionResult.promote(result)
    except ValueError:
        raise ValueError(f"stop_reason: not an optimistix result: {result!r}") from None


def _optimistix_result(sol: optx.Solution) -> ExtractionResult:
    """The solve's result, with a step cap reached while the line search was rejecting every step
    (its step size shrunk below ``LINE_SEARCH_FAILED_STEP``) told apart as a line-search failure."""
    result = _as_result(sol.result)
    search = getattr(sol.state, "search_state", None)
    step_size = getattr(search, "step_size", None)
    if step_size is None:
        return result
    failed = (result == ExtractionResult.nonlinear_max_steps_reached) & (step_size < LINE_SEARCH_FAILED_STEP)
    return ExtractionResult.where(failed, ExtractionResult.line_search_failed, result)


def _fixed_budget_result(converged, cost) -> ExtractionResult:
    """The result of a solver without optimistix's verdict: converged, diverged (a non-finite cost) or
    stopped at its step budget."""
    capped = ExtractionResult.where(
        jnp.isfinite(cost), ExtractionResult.nonlinear_max_steps_reached, ExtractionResult.nonfinite
    )
    return ExtractionResult.where(converged, ExtractionResult.successful, capped)


class Extraction(eqx.Module):
    """An extracted depth map with its final cost c(d), the solver steps taken and whether it converged.

    ``converged`` is optimistix's verdict (``RESULTS.successful``: the tolerance was met before the step
    budget) for ``StencilNewton`` and ``HierarchicalLBFGS``; for ``PaperGD`` (a fixed step count) whether
    its last step was within its tolerance, |delta d| <= atol + rtol |d| at every pixel; always true for
    ``NoSolver``. ``result``: why the solve stopped, an ``ExtractionResult`` (``stop_reason`` names it:
    converged, budget, step cap, divergence, line search, linear solve). A solve stopped by its fitted
    budget (``StencilNewton(early_stop=True)``) is not converged, and its result says so: "budget".
    """

    depth: Float[Array, "H W"]
    cost: Float[Array, ""]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]
    result: ExtractionResult


class ExtractionCost(eqx.Module):
    """c(d) = -sum_i log f_i(d_i) + lambda c_reg(d) of one volume: what every solver minimises.

    ``log_probabilities``: log p of the volume (floored, see ``safe_log``); ``rays``: K^-1 u of every
    pixel, which the normal term needs; ``config``: the bins and the KDE bandwidth sigma.
    """

    log_probabilities: Float[Array, "H W K"]
    regulariser: AbstractRegulariser
    rays: Float[Array, "H W 3"]
    config: FusionConfig = eqx.field(static=True)

    def __call__(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, ""]:
        return jnp.sum(self.pixel_costs(depth)) + self.regulariser.cost(depth, self.rays)

    def pixel_costs(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        """-log f_i(d_i) per pixel: the separable part c_f of the cost."""
        return -kde_log_pdf_from_log(self.log_probabilities, depth, self.config)

    def jacobi(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        """D = 1 / sigma^2 + diag(lambda H_reg(d)): a positive per-pixel curvature scale of c at ``depth``
        (1 / sigma^2 is the KDE term's largest curvature)."""
        diag = jnp.full(depth.shape, 1.0 / self.config.kde_sigma**2, depth.dtype)
        return jax.lax.stop_gradient(diag + self.regulariser.diagonal(depth, self.rays))

    def coupling(self) -> AbstractCoupling:
        """lambda c_reg as the coupled part of c (its derivatives w.r.t. the data are not needed: the
        solver's model only shapes its steps)."""
        return jax.lax.stop_gradient(self.regulariser.coupling(self.rays))

    def clip(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        """Depths outside the bin range have no support in the volume (only Gaussian tails): clip them."""
        return jnp.clip(depth, self.config.min_depth, self.config.max_depth)


def _evaluate(depth, cost: ExtractionCost):
    return cost(depth)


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


def _check_tolerances(solver) -> None:
    check_weight(solver.rtol, "rtol", positive=True)
    check_weight(solver.atol, "atol", positive=True)


class AbstractExtractionSolver(eqx.Module):
    """A minimiser of the extraction cost c(d); its settings are static fields (hashable, so a jitted
    extraction compiles once per solver setting, like optimistix's solvers)."""

    @abc.abstractmethod
    def solve(self, cost: ExtractionCost, depth0: Float[Array, "H W"]) -> Extraction:
        """Minimise ``cost`` from ``depth0``.

        ``depth0`` carries its derivatives: a solver whose result depends on its start (``PaperGD``,
        ``NoSolver``) differentiates through it; the implicit adjoints differentiate the optimum, which
        does not depend on where the solve started.
        """


class NoSolver(AbstractExtractionSolver):
    """No optimisation: the initial depth as it is (the argmax: the paper's "No Optimisation" row)."""

    def solve(self, cost, depth0):
        done = jnp.asarray(True)
        return Extraction(depth0, cost(depth0), jnp.asarray(0, jnp.int32), done, ExtractionResult.successful)


class StencilNewton(AbstractExtractionSolver):
    """Structured quasi-Newton (``StencilQuasiNewton``) with optimistix's implicit adjoint.

    Stops when the step and the change of the cost are both below ``atol + rtol |.|`` (optimistix's
    Cauchy test in the RMS norm) or after ``max_steps``; each Newton system gets ``cg_steps`` steps of
    multigrid-preconditioned CG. The KDE term's curvature estimate is clipped to
    [curvature_floor, 1] / sigma^2: the floor keeps the model positive definite where c_f is concave
    (between separated modes).

    ``momentum``: the largest heavy-ball weight beta added to each Newton step along the last accepted
    one (``StencilNewtonDescent``; 0: plain Newton). Where a region of pixels slides across a concave
    stretch of its KDE terms, held back by the regulariser, Newton's steps are each too short in the
    same direction; momentum lengthens them (``python -m eval.solver_trace`` prints a solve's steps
    with and without it). Without a
    regulariser the pixels are independent and each takes its own line search (``_separable.py``).

    ``early_stop``: ``max_steps`` is a stopping rule fitted with lambda (``train.calibrate_extraction``
    picks the budget whose depth is best on held-out real volumes: at a small lambda the cost's minimum
    is not the best depth, and a few Newton steps from the argmax are), so a solve that reaches it
    reports ``ExtractionResult.budget`` ("budget") instead of the step cap.
    """

    rtol: float = eqx.field(static=True, default=1e-4)
    atol: float = eqx.field(static=True, default=1e-4)
    max_steps: int = eqx.field(static=True, default=100)
    cg_steps: int = eqx.field(static=True, default=5)
    curvature_floor: float = eqx.field(static=True, default=KDE_CURVATURE_FLOOR)
    momentum: float = eqx.field(static=True, default=0.9)
    early_stop: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        _check_tolerances(self)
        check_count(self.max_steps, "max_steps")
        if not isinstance(self.early_stop, bool):
            raise ValueError(f"early_stop: need True or False, got {self.early_stop!r}")
        check_count(self.cg_steps, "cg_steps")
        check_weight(self.curvature_floor, "curvature_floor", positive=True)
        check_weight(self.momentum, "momentum")

    def minimiser(self, cost: ExtractionCost) -> StencilQuasiNewton:
        """The optimistix solver for ``cost``: its regulariser as the coupled part."""
        sigma2 = cost.config.kde_sigma**2
        bounds = (self.curvature_floor / sigma2, 1.0 / sigma2)
        return StencilQuasiNewton(
            self.rtol, self.atol, cost.coupling(), bounds, self.cg_steps, momentum=self.momentum
        )

    def solve(self, cost, depth0):
        d0 = jax.lax.stop_gradient(depth0)
        solver = self.minimiser(cost)
        if solver.descent.coupling.hessian(d0) is None:  # no regulariser: the pixels are independent
            return self._solve_separable(cost, d0, solver.curvature_bounds)
        sol = optx.minimise(
            _evaluate,
            solver,
            d0,
            args=cost,
            max_steps=self.max_steps,
            throw=False,
            adjoint=implicit_adjoint(solver.descent.coupling.hessian(d0), d0.shape, cost.config),
            tags=_TAGS,
        )
        depth = cost.clip(sol.value)
        # The solver's last accepted cost is the cost of its solution unless clipping moved it: reuse it
        # (one KDE pass saved). Its derivatives are those of c at fixed depth: at the optimum dc/dd = 0
        # (and clipped pixels do not move), so that is the whole derivative (the envelope theorem).
        clipped = jnp.any(depth != sol.value)
        known = jax.lax.cond(clipped, lambda: cost(depth), lambda: sol.state.f_info.f)
        fixed = jax.lax.stop_gradient(depth)
        final = _with_known_value(_evaluate, jax.lax.stop_gradient(known), fixed, cost)
        return Extraction(
            depth,
            final,
            sol.stats["num_steps"].astype(jnp.int32),
            sol.result == optx.RESULTS.successful,
            self._rule(_optimistix_result(sol)),
        )

    def _rule(self, result: ExtractionResult) -> ExtractionResult:
        """``result``, with the step cap named the rule's stop ("budget") for an ``early_stop`` solver."""
        if not self.early_stop:
            return result
        capped = result == ExtractionResult.nonlinear_max_steps_reached
        return ExtractionResult.where(capped, ExtractionResult.budget, result)

    def iterates(
        self, cost: ExtractionCost, depth0: Float[Array, "H W"], budgets: tuple[int, ...]
    ) -> tuple[Float[Array, "B H W"], Int[Array, " B"], Bool[Array, " B"]]:
        """The depth map ``dataclasses.replace(self, max_steps=b).solve(cost, depth0)`` returns for each
        ``b`` in ``budgets``, from one solve: (depths, steps, converged), each stacked over the budgets.

        One optimistix loop (``init``, then ``step`` until ``terminate``, as ``optx.minimise`` runs it) to
        the largest budget or convergence, keeping the iterate after each budget's step count: the solve
        to budget b takes exactly the first b steps of the longer one. For fitting the budget
        (``train.calibrate_extraction``); no derivatives (the iterates are not optima). Needs a
        regulariser (a separable cost is solved per pixel, see ``solve``).
        """
        if not budgets or any(int(b) < 1 for b in budgets):
            raise ValueError(f"budgets: need step counts >= 1, got {budgets!r}")
        y0 = jax.lax.stop_gradient(depth0)
        fixed = jax.lax.stop_gradient(cost)
        solver = self.minimiser(fixed)
        if solver.descent.coupling.hessian(y0) is None:
            raise ValueError("iterates: the cost has no regulariser (its pixels are solved one by one)")

        def fn(y, c):
            return c(y), None

        f_struct = jax.ShapeDtypeStruct((), y0.dtype)
        state = solver.init(fn, y0, fixed, {}, f_struct, None, _TAGS)
        dynamic, static = eqx.partition(state, eqx.is_array)
        marks = jnp.asarray(budgets, jnp.int32)
        done0, result0 = solver.terminate(fn, y0, fixed, {}, state, _TAGS)
        kept = jnp.broadcast_to(y0, (len(budgets), *y0.shape))

        def running(carry):
            _, n, _, done, result, _ = carry
            return ~done & (result == optx.RESULTS.successful) & (n < max(budgets))

        def body(carry):
            y, n, dyn, _, _, kept = carry
            y_new, new_state, _ = solver.step(fn, y, fixed, {}, eqx.combine(static, dyn), _TAGS)
            done, result = solver.terminate(fn, y, fixed, {}, new_state, _TAGS)  # as optimistix's loop
            result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result, optx.RESULTS.nonfinite)
            kept = jnp.where((marks == n + 1)[:, None, None], y_new, kept)
            return y_new, n + 1, eqx.partition(new_state, eqx.is_array)[0], done, result, kept

        y, n, _, done, _, kept = jax.lax.while_loop(
            running, body, (y0, jnp.asarray(0, jnp.int32), dynamic, done0, result0, kept)
        )
        # A budget beyond the step the solve stopped at returns where it stopped.
        kept = jnp.where((marks > n)[:, None, None], y, kept)
        return jax.vmap(fixed.clip)(kept), jnp.minimum(marks, n), done & (n <= marks)

    def _solve_separable(self, cost, d0, bounds):
        """c = sum_i phi_i: a line search per pixel (``separable_newton``), and the implicit function
        theorem per pixel for the derivatives, d* = d - phi_i'(d; theta) / phi_i''(d) at d = d*."""
        fixed_cost = jax.lax.stop_gradient(cost)

        def terms(y):
            phi, vjp = jax.vjp(fixed_cost.pixel_costs, y)
            return phi, vjp(jnp.ones_like(phi))[0]

        sol = separable_newton(terms, d0, bounds, self.rtol, self.atol, self.max_steps)
        depth = cost.clip(sol.value)
        fixed = jax.lax.stop_gradient(depth)
        inside = (fixed > cost.config.min_depth) & (fixed < cost.config.max_depth)
        curvature = jnp.maximum(
            kde_neg_log_pdf_curvature(fixed_cost.log_probabilities, fixed, cost.config), bounds[0]
        )
        _, pull = jax.jvp(cost.pixel_costs, (fixed,), (jnp.ones_like(fixed),))  # phi_i'(d*; theta)
        newton = jnp.where(inside, -pull / curvature, 0.0)
        depth = depth + (newton - jax.lax.stop_gradient(newton))  # value d*, derivative the IFT's
        known = jax.lax.cond(jnp.any(fixed != sol.value), lambda: fixed_cost(fixed), lambda: sol.cost)
        final = _with_known_value(_evaluate, jax.lax.stop_gradient(known), fixed, cost)
        return Extraction(depth, final, sol.steps, sol.converged, _fixed_budget_result(sol.converged, final))


class HierarchicalLBFGS(AbstractExtractionSolver):
    """``optimistix.LBFGS`` in a Jacobi-scaled hierarchical basis, then ``polish_steps`` in depth itself.

    d = d_0 + D^-1/2 sum_l c_l upsample_l(z_l) (``_hierarchical.py``), D the Jacobi scale at d_0; at most
    ``max_steps`` L-BFGS steps to ``rtol`` / ``atol``. The basis is over-complete, so its Hessian is
    singular: gradients come from the short polishing solve in u with d = d* + D^-1/2 u, whose implicit
    adjoint (CG on the Jacobi-scaled Hessian, positive definite at a strict minimum) is well posed.
    """

    rtol: float = eqx.field(static=True, default=1e-4)
    atol: float = eqx.field(static=True, default=1e-4)
    max_steps: int = eqx.field(static=True, default=100)
    polish_steps: int = eqx.field(static=True, default=10)

    def __check_init__(self):
        _check_tolerances(self)
        check_count(self.max_steps, "max_steps")
        check_count(self.polish_steps, "polish_steps")

    def solve(self, cost, depth0):
        d0 = jax.lax.stop_gradient(depth0)
        shape = d0.shape
        diag = cost.jacobi(d0)
        scale = jax.lax.rsqrt(diag)
        shapes = pyramid_shapes(*shape)
        weights = level_weights(len(shapes), jnp.mean((1.0 / cost.config.kde_sigma**2) / diag))

        def cost_z(z, args):
            cost_, d0_, scale_ = args
            return cost_(d0_ + scale_ * from_pyramid(z, shape, weights))

        solver = optx.LBFGS(rtol=self.rtol, atol=self.atol)
        sol = optx.minimise(
            cost_z,
            solver,
            tuple(jnp.zeros(s, d0.dtype) for s in shapes),
            args=jax.lax.stop_gradient((cost, d0, scale)),
            max_steps=self.max_steps,
            throw=False,
        )
        z_depth = jax.lax.stop_gradient(d0 + scale * from_pyramid(sol.value, shape, weights))

        def cost_u(u, args):
            cost_, scale_ = args
            return cost_(z_depth + scale_ * u)

        polish = optx.minimise(
            cost_u,
            solver,
            jnp.zeros_like(d0),
            args=(cost, scale),
            max_steps=self.polish_steps,
            throw=False,
            adjoint=implicit_adjoint(cost.coupling().hessian(d0), shape, cost.config, scale),
            tags=_TAGS,
        )
        depth = cost.clip(z_depth + scale * polish.value)
        steps = sol.stats["num_steps"] + polish.stats["num_steps"]
        # The polish has a small fixed budget by design: convergence is the main solve's.
        final = cost(depth)
        converged = sol.result == optx.RESULTS.successful
        return Extraction(depth, final, steps.astype(jnp.int32), converged, _optimistix_result(sol))


class PaperGD(AbstractExtractionSolver):
    """The paper's reference: ``steps`` steps of Jacobi-preconditioned gradient descent, unrolled.

    d <- d - eta grad c(d) / D(d), D the Jacobi scale (``ExtractionCost.jacobi``); ``step`` = eta, None
    for the paper's value with the regulariser (``paper_gd_step``: 0.2, TV 0.05). ``converged``: the last
    step was within ``atol + rtol |d|`` at every pixel.
    """

    steps: int = eqx.field(static=True, default=100)
    step: float | None = eqx.field(static=True, default=None)
    rtol: float = eqx.field(static=True, default=1e-4)
    atol: float = eqx.field(static=True, default=1e-4)

    def __check_init__(self):
        check_count(self.steps, "steps")
        if self.step is not None:
            check_weight(self.step, "step", positive=True)
        _check_tolerances(self)

    def solve(self, cost, depth0):
        regulariser = cost.regulariser
        eta = regulariser.paper_gd_step if self.step is None else self.step
        grad = jax.grad(cost)
        diag = cost.jacobi(jax.lax.stop_gradient(depth0))

        def step(_, carry):
            d, _ = carry
            # TV's curvature moves with d (1 / |grad d| where the map is flat): its Jacobi scale is
            # re-read every step, or the unrolled derivative of the iteration blows up where d flattens.
            scale = diag if regulariser.is_quadratic else cost.jacobi(d)
            delta = eta * grad(d) / scale
            return d - delta, delta

        d_end, last = jax.lax.fori_loop(0, self.steps, step, (depth0, jnp.zeros_like(depth0)))
        depth = cost.clip(d_end)
        small = jnp.abs(last) <= self.atol + self.rtol * jnp.abs(d_end)
        converged = jnp.all(small) & (self.steps > 0)
        final = cost(depth)
        result = _fixed_budget_result(converged, final)
        return Extraction(depth, final, jnp.asarray(self.steps, jnp.int32), converged, result)


# Every solver the library offers (the tests run each with each regulariser).
SOLVERS: tuple[type[AbstractExtractionSolver], ...] = (StencilNewton, HierarchicalLBFGS, PaperGD, NoSolver)
