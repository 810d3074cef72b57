"""Regularisers of the depth extraction: lambda c_reg(d), pairwise over right and lower neighbours.

Normal term (the paper's eq. 7), with X_i = d_i K^-1 u_i = d_i r_i and m_i the boundary mask:

    c_n(d) = sum_i m_i <n_i, X_i - X_{i+1}>^2 + m_i <n_i, X_i - X_{i+W}>^2,
    m_i = 1 if boundary_i <= threshold else 0

It is zero on any plane whose normals match, and quadratic in d. Total variation (the paper's
ablation), made differentiable with a Charbonnier epsilon:

    c_tv(d) = sum_i sqrt((d_i - d_{i+1})^2 + eps^2) + sqrt((d_i - d_{i+W})^2 + eps^2)

Each is an ``AbstractRegulariser``: its cost lambda c_reg, gradient, Hessian as a 5-point stencil (exact
for c_n, the half-quadratic majoriser for c_tv: the solvers need a positive semi-definite model) and
that stencil's diagonal (the solvers' Jacobi scale). The weight lambda is an array leaf, not a static
field: a jitted extraction traces it, so a sweep over lambda compiles once.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import as_weight, check_array, check_weight
from ._newton import AbstractCoupling
from ._prior import Prior
from ._stencil import Stencil, pad_sides

# Charbonnier epsilon of the TV term (metres): smooth below 1 mm, |x| above it.
TV_EPSILON = 1e-3


def _times(weight: Float[ArrayLike, ""], stencil: Stencil) -> Stencil:
    """lambda A, for the stencil A of c_reg."""
    return Stencil(weight * stencil.centre, weight * stencil.right, weight * stencil.down)


class _Coupling(AbstractCoupling):
    """A regulariser along fixed rays, as the coupled part r(y) of a ``StencilQuasiNewton`` cost."""

    regulariser: AbstractRegulariser
    rays: Float[Array, "H W 3"]

    def gradient(self, y):
        return self.regulariser.gradient(y, self.rays)

    def hessian(self, y):
        return self.regulariser.hessian(y, self.rays)


class _QuadraticCoupling(AbstractCoupling):
    """r(y) = lambda y^T A y / 2 with A known: gradient lambda A y, Hessian lambda A."""

    weight: Float[Array, ""]
    stencil: Stencil

    def gradient(self, y):
        return self.weight * self.stencil.mv(y)

    def hessian(self, y):
        return _times(self.weight, self.stencil)


class AbstractRegulariser(eqx.Module):
    """lambda c_reg(d) over an H x W depth map seen along the rays r_i = K^-1 u_i (module docstring).

    Subclasses give ``cost``, ``gradient`` and ``hessian``; ``diagonal`` follows from ``hessian``. Two
    class constants tell the solvers what they may assume:

    - ``is_quadratic``: c_reg is quadratic in d, so its Hessian (and the Jacobi scale) is the same at
      every depth and may be computed once;
    - ``paper_gd_step``: the step size of the paper's gradient descent (``PaperGD``) with this term:
      0.2, and 0.05 for TV.
    """

    is_quadratic: eqx.AbstractClassVar[bool]
    paper_gd_step: ClassVar[float] = 0.2

    @classmethod
    def from_prior(cls, prior: Prior, **kwargs) -> AbstractRegulariser:
        """This regulariser for a keyframe with ``prior`` (only the normal term reads it); ``kwargs``
        are the constructor's (``weight``, ...)."""
        del prior
        return cls(**kwargs)

    def check_shape(self, shape: tuple[int, int]) -> None:
        """Raise ValueError naming the field when this regulariser does not fit (H, W) = ``shape``."""

    @abc.abstractmethod
    def cost(self, depth: Float[ArrayLike, "H W"], rays: Float[ArrayLike, "H W 3"]) -> Float[Array, ""]:
        """lambda c_reg(d)."""

    @abc.abstractmethod
    def gradient(
        self, depth: Float[ArrayLike, "H W"], rays: Float[ArrayLike, "H W 3"]
    ) -> Float[Array, "H W"]:
        """lambda grad c_reg(d)."""

    @abc.abstractmethod
    def hessian(self, depth: Float[ArrayLike, "H W"], rays: Float[ArrayLike, "H W 3"]) -> Stencil | None:
        """lambda H_reg(d) as a 5-point stencil, or a positive semi-definite model of it; ``None`` when
        the term is zero (the extraction cost is then separable)."""

    def diagonal(
        self, depth: Float[ArrayLike, "H W"], rays: Float[ArrayLike, "H W 3"]
    ) -> Float[Array, "H W"]:
        """diag(lambda H_reg(d)): the regulariser's share of the per-pixel curvature."""
        hessian = self.hessian(depth, rays)
        return jnp.zeros_like(depth) if hessian is None else hessian.centre

    def coupling(self, rays: Float[ArrayLike, "H W 3"]) -> AbstractCoupling:
        """This term along ``rays`` as the coupled part of a ``StencilQuasiNewton`` cost."""
        return _Coupling(self, rays)

    def prepare(self, rays: Float[ArrayLike, "H W 3"]) -> AbstractRegulariser:
        """The same term with what depends only on ``rays`` computed once (a solver evaluates it at every
        step along the same rays): ``self`` unless a subclass has such a part."""
        del rays
        return self


class NoRegulariser(AbstractRegulariser):
    """c_reg = 0: the KDE term alone (the paper's "smoothing only" row with a solver)."""

    is_quadratic: ClassVar[bool] = True

    def cost(self, depth, rays):
        return jnp.zeros((), jnp.result_type(depth))

    def gradient(self, depth, rays):
        return jnp.zeros_like(depth)

    def hessian(self, depth, rays):
        return None


class NormalRegulariser(AbstractRegulariser):
    """lambda c_n(d): the paper's normal term, from a prior's normals and occlusion boundaries.

    ``normals`` (H, W, 3): camera-frame unit normals facing the camera; ``boundaries`` (H, W): boundary
    probabilities, a pixel with boundary > ``threshold`` gets no pairwise term (m_i = 0); ``weight``:
    lambda (the paper's 1e7 is for SharpNet's normals; a checkpoint stores its calibrated one).

    c_n is quadratic, c_n(d) = d^T H d / 2: the residual a_i d_i - b_ij d_j, a_i = <n_i, r_i>,
    b_ij = <n_i, r_j>, with mask m_i adds 2 m a_i^2 at (i, i), 2 m b_ij^2 at (j, j) and -2 m a_i b_ij at
    (i, j) of the constant 5-point stencil H.
    """

    normals: Float[Array, "H W 3"]
    boundaries: Float[Array, "H W"]
    weight: Float[Array, ""]
    threshold: float = eqx.field(static=True)
    is_quadratic: ClassVar[bool] = True
    # The paper's lambda (for SharpNet's normals): the default weight.
    paper_weight: ClassVar[float] = 1e7

    def __init__(
        self,
        normals: Float[ArrayLike, "H W 3"],
        boundaries: Float[ArrayLike, "H W"],
        weight: float | Float[ArrayLike, ""] = paper_weight,
        threshold: float = 0.4,
    ):
        self.normals = check_array(normals, "normals", shape=(None, None, 3), finite=True)
        self.boundaries = check_array(boundaries, "boundaries", shape=self.normals.shape[:2], finite=True)
        self.weight = as_weight(weight, "weight")
        check_weight(threshold, "threshold")
        if threshold > 1:
            raise ValueError(f"threshold: must be in [0, 1], got {threshold!r}")
        self.threshold = float(threshold)

    @classmethod
    def from_prior(cls, prior: Prior, **kwargs) -> NormalRegulariser:
        """The normal term on ``prior``'s normals and boundaries; ``kwargs``: ``weight``, ``threshold``."""
        return cls(prior.normals, prior.boundaries, **kwargs)

    def check_shape(self, shape):
        h, w = shape
        check_array(self.normals, "regulariser.normals", shape=(h, w, 3))
        check_array(self.boundaries, "regulariser.boundaries", shape=(h, w))

    def _mask(self) -> Float[Array, "H W"]:
        return (self.boundaries <= self.threshold).astype(jnp.float32)

    def unweighted_cost(self, depth, rays) -> Float[Array, ""]:
        """c_n(d): squared normal-plane residuals to the right and lower neighbours, masked at boundaries."""
        return self.coefficients(rays).cost(depth)

    def coefficients(self, rays: Float[ArrayLike, "H W 3"]) -> NormalCoefficients:
        """a_i = <n_i, r_i>, b_ij = <n_i, r_j> and the masks of the right and lower pairs."""
        m = self._mask()
        normals = self.normals
        return NormalCoefficients(
            jnp.sum(normals * rays, axis=-1),
            jnp.sum(normals[:, :-1] * rays[:, 1:], axis=-1),
            jnp.sum(normals[:-1, :] * rays[1:, :], axis=-1),
            m[:, :-1],
            m[:-1, :],
        )

    def unweighted_hessian(self, rays: Float[ArrayLike, "H W 3"]) -> Stencil:
        """H of c_n (constant) as a 5-point stencil (class docstring)."""
        return self.coefficients(rays).hessian()

    def prepare(self, rays):
        return PreparedNormalRegulariser(self.weight, self.coefficients(rays))

    # Each along ``rays`` is the prepared term's (one implementation of c_n and its derivatives).
    def cost(self, depth, rays):
        return self.prepare(rays).cost(depth, rays)

    def gradient(self, depth, rays):
        return self.prepare(rays).gradient(depth, rays)

    def hessian(self, depth, rays):
        return self.prepare(rays).hessian(depth, rays)

    def coupling(self, rays):
        return self.prepare(rays).coupling(rays)


class NormalCoefficients(eqx.Module):
    """The normal term along fixed rays, c_n(d) = sum_i m_r (a_i d_i - b_r d_{i+1})^2
    + m_d (a_i d_i - b_d d_{i+W})^2, with a_i = <n_i, r_i> and b = <n_i, r_j> of the pair (i, j)."""

    a: Float[Array, "H W"]
    b_right: Float[Array, "H W-1"]
    b_down: Float[Array, "H-1 W"]
    mask_right: Float[Array, "H W-1"]
    mask_down: Float[Array, "H-1 W"]

    def cost(self, depth: Float[ArrayLike, "H W"]) -> Float[Array, ""]:
        """c_n(d) from the residuals (not d^T H d / 2, whose terms cancel to a small sum in float32)."""
        a = self.a
        right = a[:, :-1] * depth[:, :-1] - self.b_right * depth[:, 1:]
        down = a[:-1, :] * depth[:-1, :] - self.b_down * depth[1:, :]
        return jnp.sum(self.mask_right * right**2) + jnp.sum(self.mask_down * down**2)

    def hessian(self) -> Stencil:
        """H: a residual a_i d_i - b_ij d_j with mask m adds 2 m a_i^2 at (i, i), 2 m b_ij^2 at (j, j) and
        -2 m a_i b_ij at (i, j)."""
        a = self.a
        m_right, m_down = 2 * self.mask_right, 2 * self.mask_down
        centre = (
            pad_sides(m_right * a[:, :-1] ** 2, right=1)
            + pad_sides(m_right * self.b_right**2, left=1)
            + pad_sides(m_down * a[:-1, :] ** 2, bottom=1)
            + pad_sides(m_down * self.b_down**2, top=1)
        )
        return Stencil(centre, -m_right * a[:, :-1] * self.b_right, -m_down * a[:-1, :] * self.b_down)


class PreparedNormalRegulariser(AbstractRegulariser):
    """``NormalRegulariser.prepare(rays)``: lambda c_n with its coefficients along the rays computed once.

    The (H, W, 3) dot products of normals and rays are most of the cost of evaluating c_n; a solver
    evaluates it at every step along the same rays. Its ``rays`` arguments are ignored."""

    weight: Float[Array, ""]
    coefficients_: NormalCoefficients
    is_quadratic: ClassVar[bool] = True

    def cost(self, depth, rays):
        return self.weight * self.coefficients_.cost(depth)

    def gradient(self, depth, rays):
        return self.weight * self.coefficients_.hessian().mv(depth)  # c_n = d^T H d / 2

    def hessian(self, depth, rays):
        return _times(self.weight, self.coefficients_.hessian())

    def coupling(self, rays):
        # H is constant: computed once per solve, not at every Newton step.
        return _QuadraticCoupling(self.weight, self.coefficients_.hessian())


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


class TVRegulariser(AbstractRegulariser):
    """lambda c_tv(d): Charbonnier total variation (the paper's ablation), ``weight`` = lambda.

    Not quadratic: ``hessian`` is the Hessian of the half-quadratic majoriser at d (``tv_cost_majoriser``),
    positive semi-definite and tangent to c_tv there, so a Newton step on it descends.
    """

    weight: Float[Array, ""]
    is_quadratic: ClassVar[bool] = False
    paper_gd_step: ClassVar[float] = 0.05
    # The paper's lambda of its TV ablation: the default weight.
    paper_weight: ClassVar[float] = 1e2

    def __init__(self, weight: float | Float[ArrayLike, ""] = paper_weight):
        self.weight = as_weight(weight, "weight")

    def cost(self, depth, rays):
        return self.weight * tv_cost(depth)

    def gradient(self, depth, rays):
        return self.weight * jax.grad(tv_cost)(depth)

    def hessian(self, depth, rays):
        return _times(self.weight, tv_cost_majoriser(depth))


# Every regulariser the library offers (the tests run each solver with each).
REGULARISERS: tuple[type[AbstractRegulariser], ...] = (NoRegulariser, TVRegulariser, NormalRegulariser)
