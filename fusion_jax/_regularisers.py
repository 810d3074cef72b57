"""Pairwise regularisers on a depth map (right and lower neighbours).

Normal term (the paper's eq. 7), with X_i = d_i K^-1 u_i and b_i the boundary mask:

    c_n(d) = sum_i b_i <n_i, X_i - X_{i+1}>^2 + b_i <n_i, X_i - X_{i+W}>^2,
    b_i = 1 if boundary_i <= threshold else 0

It is zero on any plane whose normals match, and quadratic in d. Total variation (the paper's
ablation), made differentiable with a Charbonnier epsilon:

    c_tv(d) = sum_i sqrt((d_i - d_{i+1})^2 + eps^2) + sqrt((d_i - d_{i+W})^2 + eps^2)
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._config import FusionConfig

# Charbonnier epsilon of the TV term (metres): smooth below 1 mm, |x| above it.
TV_EPSILON = 1e-3


def _weights(boundaries: Float[Array, "H W"], config: FusionConfig) -> Float[Array, "H W"]:
    return (boundaries <= config.boundary_threshold).astype(jnp.float32)


def normal_residuals(
    depth: Float[Array, "H W"], normals: Float[Array, "H W 3"], rays: Float[Array, "H W 3"]
) -> tuple[Float[Array, "H W-1"], Float[Array, "H-1 W"]]:
    """<n_i, X_i - X_right> and <n_i, X_i - X_down>: linear in the depths."""
    points = depth[..., None] * rays
    right = jnp.sum(normals[:, :-1] * (points[:, :-1] - points[:, 1:]), axis=-1)
    down = jnp.sum(normals[:-1, :] * (points[:-1, :] - points[1:, :]), axis=-1)
    return right, down


def normal_cost(
    depth: Float[Array, "H W"],
    normals: Float[Array, "H W 3"],
    boundaries: Float[Array, "H W"],
    rays: Float[Array, "H W 3"],
    config: FusionConfig,
) -> Float[Array, ""]:
    """c_n(d): squared normal-plane residuals to the right and lower neighbours, masked at boundaries."""
    w = _weights(boundaries, config)
    right, down = normal_residuals(depth, normals, rays)
    return jnp.sum(w[:, :-1] * right**2) + jnp.sum(w[:-1, :] * down**2)


def normal_cost_diagonal(
    normals: Float[Array, "H W 3"],
    boundaries: Float[Array, "H W"],
    rays: Float[Array, "H W 3"],
    config: FusionConfig,
) -> Float[Array, "H W"]:
    """The diagonal of the (constant) Hessian of c_n: sum over the terms touching d_j of 2 a_j^2.

    Residual <n_i, d_i r_i - d_j r_j> has coefficients a_i = <n_i, r_i>, a_j = -<n_i, r_j>.
    """
    w = _weights(boundaries, config)
    self_coeff = jnp.sum(normals * rays, axis=-1) ** 2
    diag = jnp.zeros(rays.shape[:2], rays.dtype)
    diag = diag.at[:, :-1].add(2 * w[:, :-1] * self_coeff[:, :-1])
    diag = diag.at[:, 1:].add(2 * w[:, :-1] * jnp.sum(normals[:, :-1] * rays[:, 1:], axis=-1) ** 2)
    diag = diag.at[:-1, :].add(2 * w[:-1, :] * self_coeff[:-1, :])
    diag = diag.at[1:, :].add(2 * w[:-1, :] * jnp.sum(normals[:-1, :] * rays[1:, :], axis=-1) ** 2)
    return diag


def tv_cost(depth: Float[Array, "H W"]) -> Float[Array, ""]:
    """c_tv(d): Charbonnier total variation to the right and lower neighbours."""
    dx = depth[:, :-1] - depth[:, 1:]
    dy = depth[:-1, :] - depth[1:, :]
    return jnp.sum(jnp.sqrt(dx**2 + TV_EPSILON**2)) + jnp.sum(jnp.sqrt(dy**2 + TV_EPSILON**2))


def tv_cost_diagonal(depth: Float[Array, "H W"]) -> Float[Array, "H W"]:
    """Diagonal of the IRLS (majoriser) Hessian of c_tv at ``depth``: sum of 1 / sqrt(delta^2 + eps^2)."""
    wx = 1.0 / jnp.sqrt((depth[:, :-1] - depth[:, 1:]) ** 2 + TV_EPSILON**2)
    wy = 1.0 / jnp.sqrt((depth[:-1, :] - depth[1:, :]) ** 2 + TV_EPSILON**2)
    diag = jnp.zeros_like(depth)
    diag = diag.at[:, :-1].add(wx).at[:, 1:].add(wx)
    diag = diag.at[:-1, :].add(wy).at[1:, :].add(wy)
    return diag
