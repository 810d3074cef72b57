"""An optimistix minimiser for c(y) = sum_i phi_i(y_i) + r(y) on an image grid: structured quasi-Newton.

The Hessian of such a cost is diag(phi_i'') + H_r(y). When r couples only right and lower neighbours
(both regularisers of the extraction do) H_r is a 5-point stencil, known in closed form. The separable
part's curvature is estimated per pixel by the secant of its gradient along the last step,

    h_i = (g_i(y_new) - g_i(y_old)) / (y_new,i - y_old,i),   g = grad c - grad r,

which for a function of one variable is its mean curvature along the step (exact for a quadratic),
clipped to [h_min, h_max]. The first step uses h_max: if phi'' <= h_max (the KDE term's curvature is
at most 1 / sigma^2) that step minimises a majoriser of c, so it always descends. Each step solves
(diag(h) + H_r) delta = -grad c with a few steps of conjugate gradients preconditioned by a multigrid
V-cycle (``_stencil.py``) and takes a backtracking Armijo line search along delta.

Built from optimistix parts: ``AbstractQuasiNewton`` (its step, its Cauchy termination and
``BacktrackingArmijo``); the gradient is optimistix's own (autodiff of c), so the model only shapes the
direction: a rough model costs steps, never correctness. No curvature pass over the KDE is needed,
which halves the cost of a step compared with Newton on the exact diagonal.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float, PyTree, Scalar

from ._stencil import Stencil, solve_stencil

# A step shorter than this (in y's units) leaves that pixel's curvature estimate unchanged: the secant
# of a float32 gradient over a shorter step is mostly rounding.
SECANT_MIN_STEP = 1e-4
# The momentum weight beta gains this much after each full step (StencilNewtonDescent).
MOMENTUM_GROWTH = 0.1
# Sufficient decrease of the line search (optimistix's default is 0.1): a heavy-ball step decreases the
# cost less than its slope predicts where it turns a corner, and 1e-4 (Nocedal & Wright's usual value)
# keeps those steps.
ARMIJO_SLOPE = 1e-4


class AbstractCoupling(eqx.Module):
    """The coupled part r(y) of the cost: its gradient, and its Hessian (or a PSD model) as a stencil."""

    @abc.abstractmethod
    def gradient(self, y: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        """grad r(y)."""

    @abc.abstractmethod
    def hessian(self, y: Float[ArrayLike, "H W"]) -> Stencil | None:
        """H_r(y) as a 5-point stencil; ``None`` when r = 0 (a separable cost: the Newton solve is exact)."""


class _DescentState(eqx.Module):
    direction: Float[Array, "H W"]  # the step at step size 1: Newton step plus momentum
    newton: Float[Array, "H W"]  # the Newton step alone
    previous: Float[Array, "H W"]  # the iterate this direction was computed at
    beta: Float[Array, ""]  # the momentum weight that went into it
    result: optx.RESULTS


class StencilNewtonDescent(optx.AbstractDescent):
    """delta = -(diag(h) + H_r(y))^-1 grad + beta (y - y_prev), the Newton step by ``cg_steps``
    multigrid-preconditioned CG steps plus heavy-ball momentum along the last accepted step.

    beta grows by ``MOMENTUM_GROWTH`` after every step the line search took in full, up to
    ``momentum``, and restarts at 0 after a shortened one; a direction that is not one of descent
    (grad . delta >= 0) drops its momentum.
    """

    coupling: AbstractCoupling
    cg_steps: int = eqx.field(static=True)
    momentum: float = eqx.field(static=True, default=0.0)

    def init(self, y, f_info_struct):
        del f_info_struct
        zero = jnp.zeros_like(y)
        return _DescentState(zero, zero, y, jnp.zeros((), y.dtype), optx.RESULTS.successful)

    def query(self, y, f_info, state):
        h = f_info.hessian.diagonal
        coupling = self.coupling.hessian(y)
        if coupling is None:  # separable: the exact solve
            newton = f_info.grad / h
        else:
            hessian = Stencil(h + coupling.centre, coupling.right, coupling.down)
            newton = solve_stencil(jax.lax.stop_gradient(hessian), f_info.grad, self.cg_steps)
        direction = -newton
        if self.momentum > 0:
            last = y - state.previous
            # The last step was taken in full (step size 1) when it equals the direction proposed (up to the
            # rounding of y + delta).
            full = jnp.max(jnp.abs(last - state.direction)) <= 1e-5 * jnp.max(jnp.abs(y))
            beta = jnp.where(full, jnp.minimum(state.beta + MOMENTUM_GROWTH, self.momentum), 0.0)
            heavy = direction + beta * last
            descends = jnp.sum(f_info.grad * heavy) < 0
            direction = jnp.where(descends, heavy, direction)
            beta = jnp.where(descends, beta, 0.0)
        else:
            beta = state.beta
        newton, direction = jax.lax.stop_gradient((-newton, direction))
        return _DescentState(direction, newton, y, beta, optx.RESULTS.successful)

    def step(self, step_size, state):
        if self.momentum == 0:
            return step_size * state.direction, state.result
        # Backtracking from a heavy-ball step: its first cut (step size 1/2) is the Newton step alone,
        # then halves of it; from a plain Newton step (beta = 0), halves of it.
        cut = jnp.where(state.beta > 0, 2 * step_size, step_size) * state.newton
        return jnp.where(step_size < 1, cut, state.direction), state.result


class StencilQuasiNewton(optx.AbstractQuasiNewton):
    """Structured quasi-Newton for c(y) = sum_i phi_i(y_i) + r(y), y an H x W array (module docstring).

    Terminates when both the step and the change of the cost are below ``atol + rtol * |.|`` (optimistix's
    Cauchy criterion, in ``norm``).
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    use_inverse: bool
    descent: StencilNewtonDescent
    search: optx.BacktrackingArmijo
    verbose: Callable[..., None]
    curvature_bounds: tuple[float, float] = eqx.field(static=True)

    def __init__(
        self,
        rtol: float,
        atol: float,
        coupling: AbstractCoupling,
        curvature_bounds: tuple[float, float],
        cg_steps: int = 10,
        norm: Callable[[PyTree], Scalar] = optx.rms_norm,
        momentum: float = 0.0,
    ):
        self.rtol = rtol
        self.atol = atol
        self.norm = norm
        self.use_inverse = False  # the descent solves with the model itself
        self.descent = StencilNewtonDescent(coupling, cg_steps, momentum)
        self.search = optx.BacktrackingArmijo(slope=ARMIJO_SLOPE)
        self.verbose = lambda **kwargs: None
        self.curvature_bounds = curvature_bounds

    def init_hessian(self, y, f, grad) -> tuple[Any, None]:
        h = jnp.full_like(y, self.curvature_bounds[1])
        return optx.FunctionInfo.EvalGradHessian(f, grad, lx.DiagonalLinearOperator(h)), None

    def update_hessian(self, y, y_eval, f_info, f_eval_info, hessian_update_state) -> tuple[Any, None]:
        lo, hi = self.curvature_bounds
        gradient = self.descent.coupling.gradient
        step = y_eval - y
        secant = (f_eval_info.grad - gradient(y_eval) - f_info.grad + gradient(y)) / jnp.where(
            jnp.abs(step) > SECANT_MIN_STEP, step, 1.0
        )
        h = jnp.where(jnp.abs(step) > SECANT_MIN_STEP, jnp.clip(secant, lo, hi), f_info.hessian.diagonal)
        hessian = lx.DiagonalLinearOperator(jax.lax.stop_gradient(h))
        return optx.FunctionInfo.EvalGradHessian(f_eval_info.f, f_eval_info.grad, hessian), None
