"""Per-pixel Newton for a separable cost c(y) = sum_i phi_i(y_i): one line search per pixel.

With no regulariser the extraction cost is a sum of one-dimensional KDE terms, and the pixels do not
interact. A solver with one step size for the whole image (optimistix's searches return a scalar
step size) has to shorten every pixel's step for the few that sit between two modes, where phi_i is
concave; on real volumes that takes it past 100 steps. Here every pixel takes its own secant-Newton
step

    delta_i = -t_i g_i / h_i,   h_i = (g_i(y_new) - g_i(y_old)) / (y_new,i - y_old,i) clipped to bounds,

and keeps it when it satisfies its own Armijo test phi_i(y_i + delta_i) <= phi_i(y_i) + c g_i delta_i;
a pixel whose step failed halves t_i, one that succeeded doubles it (up to 1). Each iteration costs one
evaluation of phi and its gradient for all pixels. As in ``StencilQuasiNewton`` the first curvature is
the upper bound (the KDE term's curvature is at most 1 / sigma^2), so the first step minimises a
majoriser. The solve stops when optimistix's Cauchy criterion holds for the
steps attempted (failed ones included) and the change of the cost: both below ``atol + rtol * |.|``,
RMS norm.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._newton import ARMIJO_SLOPE, SECANT_MIN_STEP


class SeparableSolution(eqx.Module):
    value: Float[Array, "H W"]
    cost: Float[Array, ""]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]


def _rms(x):
    return jnp.sqrt(jnp.mean(x * x))


def separable_newton(
    terms: Callable[[Float[Array, "H W"]], tuple[Float[Array, "H W"], Float[Array, "H W"]]],
    y0: Float[Array, "H W"],
    curvature_bounds: tuple[float, float],
    rtol: float,
    atol: float,
    max_steps: int,
) -> SeparableSolution:
    """Minimise sum_i phi_i(y_i) from ``y0``; ``terms(y)`` gives (phi_i(y_i), phi_i'(y_i)) per pixel."""
    lo, hi = curvature_bounds
    phi0, grad0 = terms(y0)

    def cond(carry):
        step, *_, done = carry
        return (step < max_steps) & ~done

    def body(carry):
        step, y, phi, grad, h, t, done = carry
        delta = -t * grad / h
        y_try = y + delta
        phi_try, grad_try = terms(y_try)
        ok = phi_try <= phi + ARMIJO_SLOPE * grad * delta
        moved = jnp.where(ok, delta, 0.0)
        secant = (grad_try - grad) / jnp.where(jnp.abs(delta) > SECANT_MIN_STEP, delta, 1.0)
        h = jnp.where(ok & (jnp.abs(delta) > SECANT_MIN_STEP), jnp.clip(secant, lo, hi), h)
        y_new = y + moved
        phi_new = jnp.where(ok, phi_try, phi)
        change = jnp.sum(phi_new) - jnp.sum(phi)
        cost = jnp.sum(phi_new)
        # The attempted steps, not the accepted ones: a pixel still failing its test is not done.
        done = (_rms(delta) < atol + rtol * _rms(y_new)) & (jnp.abs(change) < atol + rtol * jnp.abs(cost))
        return (
            step + 1,
            y_new,
            phi_new,
            jnp.where(ok, grad_try, grad),
            h,
            jnp.where(ok, jnp.minimum(2.0 * t, 1.0), 0.5 * t),
            done,
        )

    init = (
        jnp.asarray(0, jnp.int32),
        y0,
        phi0,
        grad0,
        jnp.full_like(y0, hi),
        jnp.ones_like(y0),
        jnp.asarray(False),
    )
    steps, y, phi, _, _, _, done = jax.lax.while_loop(cond, body, init)
    return SeparableSolution(y, jnp.sum(phi), steps, done)
