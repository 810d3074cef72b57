"""Symmetric 5-point operators on an image grid, and a multigrid V-cycle that approximately inverts them.

The Hessian of the extraction cost c(d) couples each pixel only to its right and lower neighbours (the
KDE term is per pixel, both regularisers are pairwise), so it is a 5-point stencil:

    (A v)_i = centre_i v_i + right_i v_{i+1} + right_{i-1} v_{i-1} + down_i v_{i+W} + down_{i-W} v_{i-W}

With lambda = 1e7 the normal term makes A as ill-conditioned as a 2D Laplacian (condition number ~1e6 on
256x192 even after Jacobi scaling), and conjugate gradients needs hundreds of steps. One V-cycle of
aggregation multigrid (2x2 blocks, piecewise-constant prolongation P, Galerkin coarse operators
P^T A P, damped-Jacobi smoothing, a dense solve on the coarsest grid) is a symmetric positive definite
preconditioner with which CG gains about an order of magnitude every 5 steps. Hand-written: lineax and
optimistix have no multigrid, and the few JAX sparse packages do not do geometric stencils.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, ArrayLike, Float

from ._compile import jit

# Coarsening stops at this many unknowns; that grid is solved densely.
COARSEST = 16
# Damped-Jacobi weight of the smoother, and over-correction of the piecewise-constant coarse-grid step
# (aggregation under-estimates smooth errors; both values measured on the 256x192 normal-term Hessian).
JACOBI_WEIGHT = 0.7
COARSE_WEIGHT = 1.5


class Stencil(eqx.Module):
    """A symmetric 5-point operator on an H x W grid (see module docstring)."""

    centre: Float[Array, "H W"]
    right: Float[Array, "H W-1"]
    down: Float[Array, "H-1 W"]

    def mv(self, v: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        """A v."""
        out = self.centre * v
        out = out + pad_sides(self.right * v[:, 1:], right=1) + pad_sides(self.right * v[:, :-1], left=1)
        return out + pad_sides(self.down * v[1:], bottom=1) + pad_sides(self.down * v[:-1], top=1)

    def coarsen(self) -> Stencil:
        """P^T A P for P the piecewise-constant prolongation from 2x2 blocks (still a 5-point stencil)."""
        right = _even(pad_sides(self.right, right=1))  # right[:, j] couples columns j and j + 1
        down = _even(pad_sides(self.down, bottom=1))
        centre = restrict(self.centre)
        # Couplings inside a block fold into its centre (twice: A is symmetric); those across blocks sum.
        centre = (
            centre + 2 * (right[0::2, 0::2] + right[1::2, 0::2]) + 2 * (down[0::2, 0::2] + down[0::2, 1::2])
        )
        return Stencil(
            centre,
            (right[0::2, 1::2] + right[1::2, 1::2])[:, :-1],
            (down[1::2, 0::2] + down[1::2, 1::2])[:-1],
        )

    def scaled(self, s: Float[ArrayLike, "H W"]) -> Stencil:
        """S A S for S = diag(s) (a change of variables y = s * u)."""
        return Stencil(self.centre * s * s, self.right * s[:, :-1] * s[:, 1:], self.down * s[:-1] * s[1:])

    def as_matrix(self) -> Float[Array, "HW HW"]:
        """The dense matrix (for the coarsest grid, and for tests)."""
        h, w = self.centre.shape
        return jax.vmap(lambda e: self.mv(e.reshape(h, w)).ravel(), out_axes=1)(jnp.eye(h * w))


def pad_sides(x: Float[ArrayLike, "H W"], *, top=0, bottom=0, left=0, right=0) -> Float[Array, "H2 W2"]:
    """Zero rows or columns added on the given sides."""
    return jnp.pad(x, ((top, bottom), (left, right)))


def _even(x: Float[Array, "H W"]) -> Float[Array, "H2 W2"]:
    """Zero-pad to even sides (odd grids: the last block row or column has a missing half)."""
    h, w = x.shape
    return pad_sides(x, bottom=h % 2, right=w % 2) if (h % 2 or w % 2) else x


def restrict(r: Float[ArrayLike, "H W"]) -> Float[Array, "H2 W2"]:
    """P^T r: sums over 2x2 blocks (strided slices: a reshape-sum is 4x slower on XLA:CPU)."""
    r = _even(r)
    return r[0::2, 0::2] + r[1::2, 0::2] + r[0::2, 1::2] + r[1::2, 1::2]


def prolong(x: Float[ArrayLike, "H2 W2"], shape: tuple[int, int]) -> Float[Array, "H W"]:
    """P x: each coarse value copied to its 2x2 block, cropped to ``shape``.

    A stride-2 transposed convolution with a 2x2 kernel of ones: inside the V-cycle this is 6x faster on
    XLA:CPU than the broadcast-and-reshape (or ``jnp.repeat``) that says the same.
    """
    ones = jnp.ones((1, 1, 2, 2), x.dtype)
    fine = jax.lax.conv_transpose(
        x[None, None], ones, (2, 2), "VALID", dimension_numbers=("NCHW", "OIHW", "NCHW")
    )
    return fine[0, 0, : shape[0], : shape[1]]


class Multigrid(eqx.Module):
    """The grid hierarchy of a stencil: one V-cycle is ``mv``, an approximation of A^-1 (SPD)."""

    levels: list[Stencil]
    coarsest_inverse: Float[Array, "n n"]

    def __init__(self, stencil: Stencil, coarsest: int = COARSEST):
        levels = [stencil]
        while levels[-1].centre.size > coarsest and min(levels[-1].centre.shape) >= 2:
            levels.append(levels[-1].coarsen())
        self.levels = levels
        self.coarsest_inverse = jnp.linalg.inv(levels[-1].as_matrix())

    def mv(self, r: Float[ArrayLike, "H W"]) -> Float[Array, "H W"]:
        return self._cycle(r, 0)

    def _cycle(self, r, level):
        if level == len(self.levels) - 1:
            return (self.coarsest_inverse @ r.ravel()).reshape(r.shape)
        a = self.levels[level]
        # Symmetric: one pre- and one post-smoothing step with the same weight, P and P^T.
        x = JACOBI_WEIGHT * r / a.centre
        x = x + COARSE_WEIGHT * prolong(self._cycle(restrict(r - a.mv(x)), level + 1), r.shape)
        return x + JACOBI_WEIGHT * (r - a.mv(x)) / a.centre


@jit
def solve_stencil(stencil: Stencil, rhs: Float[ArrayLike, "H W"], steps: int) -> Float[Array, "H W"]:
    """x ~ A^-1 rhs: ``steps`` iterations of conjugate gradients preconditioned by a multigrid V-cycle.

    Compiled whole (``steps`` static): called eagerly, building the grid hierarchy and running its
    V-cycles op by op compiled each primitive of each level's shape on its own, several times the time
    of compiling the whole solve once.

    Written out rather than ``lineax.CG``: lineax's breakdown guard (|p^T A p| > 100 eps n |r^T M r|,
    n the number of unknowns) rejects the steps of a good preconditioner (step length near 1) once n is
    above ~1e4, which returns NaN here. A fixed step count is by design (inexact Newton).
    """
    multigrid = Multigrid(stencil)

    def body(_, carry):
        x, r, p, rz = carry
        ap = stencil.mv(p)
        pap = jnp.sum(p * ap)
        # Once converged (r = 0: exactly, when the V-cycle is a direct solve) both ratios are 0 / 0.
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x, r = x + alpha * p, r - alpha * ap
        z = multigrid.mv(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z + beta * p, rz_new

    z = multigrid.mv(rhs)
    x, _, _, _ = jax.lax.fori_loop(0, steps, body, (jnp.zeros_like(rhs), rhs, z, jnp.sum(rhs * z)))
    return x


class MultigridCG(lx.AbstractLinearSolver):
    """A lineax solver for the implicit adjoint of the extraction: CG preconditioned by a fixed V-cycle.

    ``optimistix.ImplicitAdjoint`` differentiates through the optimum d* by solving H v = g, H the
    Hessian of c at d* (symmetric, positive definite at a strict minimum). With lambda = 1e7, H is as
    ill-conditioned as a 2D Laplacian and unpreconditioned ``lineax.CG`` does not converge in 1000
    steps. The V-cycle of a stencil model of H (the regulariser's exact 5-point Hessian plus the KDE
    term's largest curvature, 1 / sigma^2, on the diagonal) makes it converge in tens of steps.

    Runs until ||r|| <= rtol ||b|| or ``max_steps`` (then the best iterate, flagged as
    ``max_steps_reached`` only when the residual is still above ``fail_rtol`` ||b||, so a slow but useful
    solve does not abort a gradient). The operator is used matrix-free (``operator.mv``).
    """

    multigrid: Multigrid
    rtol: float = 1e-6
    fail_rtol: float = 1e-2
    max_steps: int = eqx.field(static=True, default=500)

    def init(self, operator, options):
        del options
        return operator

    def compute(self, state, vector, options):
        del options
        operator = state
        b = vector
        b_norm = jnp.sqrt(jnp.sum(b * b))

        def cond(carry):
            _, r, _, rz, step = carry
            return (step < self.max_steps) & (jnp.sqrt(jnp.sum(r * r)) > self.rtol * b_norm) & (rz > 0)

        def body(carry):
            x, r, p, rz, step = carry
            ap = operator.mv(p)
            pap = jnp.sum(p * ap)
            alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
            x, r = x + alpha * p, r - alpha * ap
            z = self.multigrid.mv(r)
            rz_new = jnp.sum(r * z)
            beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
            # A non-positive curvature p^T A p (H indefinite: d* is no strict minimum) ends the solve.
            rz_new = jnp.where(pap > 0, rz_new, 0.0)
            return x, r, z + beta * p, rz_new, step + 1

        z = self.multigrid.mv(b)
        x, r, _, _, steps = jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, z, jnp.sum(b * z), 0))
        ok = jnp.sqrt(jnp.sum(r * r)) <= self.fail_rtol * jnp.maximum(b_norm, 1e-30)
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return x, result, {"num_steps": steps}

    def transpose(self, state, options):
        return state.transpose(), options  # H is symmetric: the same solve

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True
