"""Pairwise regularisers on a depth map (right and lower neighbours).

Normal term (the paper's eq. 7), with X_i = d_i K^-1 u_i and b_i the boundary mask:

    c_n(d) = sum_i b_i <n_i, X_i - X_{i+1}>^2 + b_i <n_i, X_i - X_{i+W}>^2,
    b_i = 1 if boundary_i <= threshold else 0

It is zero on any plane whose normals match, and quadratic in d. Total variation (the paper's
ablation), made differentiable with a Charbonnier epsilon:

    c_tv(d) = sum_i sqrt((d_i - d_{i+1})^2 + eps^2) + sqrt((d_i - d_{i+W})^2 + eps^2)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._config import FusionConfig
from ._stencil import Stencil, pad_sides

# Charbonnier epsilon of the TV term (metres): smooth below 1 mm, |x| above it.
TV_EPSILON = 1e-3


def _weights(boundaries: Float[Array, "H W"], config: FusionConfig) -> Float[Array, "H W"]:
    return (boundaries <= config.boundary_threshold).astype(jnp.float32)


def normal_residuals(
    depth: Float[ArrayLike, "H W"], normals: Float[ArrayLike, "H W 3"], rays: Float[ArrayLike, "H W 3"]
) -> tuple[Float[Array, "H W-1"], Float[Array, "H-1 W"]]:
    """<n_i, X_i - X_right> and <n_i, X_i - X_down>: linear in the depths."""
    points = depth[..., None] * rays
    right = jnp.sum(normals[:, :-1] * (points[:, :-1] - points[:, 1:]), axis=-1)
    down = jnp.sum(normals[:-1, :] * (points[:-1, :] - points[1:, :]), axis=-1)
    return right, down


def normal_cost(
    depth: Float[ArrayLike, "H W"],
    normals: Float[ArrayLike, "H W 3"],
    boundaries: Float[ArrayLike, "H W"],
    rays: Float[ArrayLike, "H W 3"],
    config: FusionConfig,
) -> Float[Array, ""]:
    """c_n(d): squared normal-plane residuals to the right and lower neighbours, masked at boundaries."""
    w = _weights(boundaries, config)
    right, down = normal_residuals(depth, normals, rays)
    return jnp.sum(w[:, :-1] * right**2) + jnp.sum(w[:-1, :] * down**2)


def normal_cost_hessian(
    normals: Float[ArrayLike, "H W 3"],
    boundaries: Float[ArrayLike, "H W"],
    rays: Float[ArrayLike, "H W 3"],
    config: FusionConfig,
) -> Stencil:
    """The Hessian of c_n (constant: c_n is quadratic in d) as a 5-point stencil.

    The residual a_i d_i - b_ij d_j, a_i = <n_i, r_i>, b_ij = <n_i, r_j>, with mask m_i adds 2 m a_i^2 at
    (i, i), 2 m b_ij^2 at (j, j) and -2 m a_i b_ij at (i, j).
    """
    m = _weights(boundaries, config)
    a = jnp.sum(normals * rays, axis=-1)
    b_right = jnp.sum(normals[:, :-1] * rays[:, 1:], axis=-1)
    b_down = jnp.sum(normals[:-1, :] * rays[1:, :], axis=-1)
    m_right, m_down = 2 * m[:, :-1], 2 * m[:-1, :]
    centre = (
        pad_sides(m_right * a[:, :-1] ** 2, right=1)
        + pad_sides(m_right * b_right**2, left=1)
        + pad_sides(m_down * a[:-1, :] ** 2, bottom=1)
        + pad_sides(m_down * b_down**2, top=1)
    )
    return Stencil(centre, -m_right * a[:, :-1] * b_right, -m_down * a[:-1, :] * b_down)


def tv_cost(depth: Float[ArrayLike, "H W"]) -> Float[Array, ""]:
    """c_tv(d): Charbonnier total variation to the right and lower neighbours."""
    dx = depth[:, :-1] - depth[:, 1:]
    dy = depth[:-1, :] - depth[1:, :]
    return jnp.sum(jnp.sqrt(dx**2 + TV_EPSILON**2)) + jnp.sum(jnp.sqrt(dy**2 + TV_EPSILON**2))


def tv_cost_majoriser(depth: Float[ArrayLike, "H W"]) -> Stencil:
    """Hessian of the half-quadratic (IRLS) majoriser of c_tv at ``depth``, as a 5-point stencil.

    sqrt(x^2 + eps^2) <= psi_0 + (x^2 - x_0^2) / (2 psi_0), psi_0 = sqrt(x_0^2 + eps^2): each edge (i, j)
    adds w = 1 / psi_0 at (i, i) and (j, j) and -w at (i, j). Positive semi-definite, tangent at ``depth``.
    """
    w_right = jax.lax.rsqrt((depth[:, :-1] - depth[:, 1:]) ** 2 + TV_EPSILON**2)
    w_down = jax.lax.rsqrt((depth[:-1, :] - depth[1:, :]) ** 2 + TV_EPSILON**2)
    centre = (
        pad_sides(w_right, right=1)
        + pad_sides(w_right, left=1)
        + pad_sides(w_down, bottom=1)
        + pad_sides(w_down, top=1)
    )
    return Stencil(centre, -w_right, -w_down)
