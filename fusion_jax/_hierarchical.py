"""A hierarchical basis over an image pyramid (Szeliski 1990): ``HierarchicalLBFGS``'s variables.

    d = d_0 + D^-1/2 sum_l c_l upsample_l(z_l)

The normal term behaves like a 2D Laplacian, whose condition number grows with the image size; in the
hierarchical basis it grows only like log^2, so L-BFGS needs far fewer steps. The basis is
over-complete (every level can represent the finer levels' smooth components), so the Hessian in z is
singular: gradients come from a solve in depth itself (see ``HierarchicalLBFGS``).
"""

from __future__ import annotations

import jax
from jaxtyping import Array, ArrayLike, Float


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
    """sum_l c_l upsample_l(z_l), each level bilinearly upsampled to ``shape``."""
    total = weights[0] * levels[0]
    for c, z in zip(weights[1:], levels[1:], strict=True):
        total = total + c * jax.image.resize(z, shape, "linear")
    return total
