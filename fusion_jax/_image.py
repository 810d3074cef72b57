"""Image operations as plain functions (dm_pix style): validity masks explicit, no hidden state."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, UInt


def normalise_image(image: Float[ArrayLike, "H W C"]) -> Float[Array, "H W C"]:
    """(I - mean) / std over the whole image (all channels), as DTAM-style costs need; std floored at 1e-6.

    Non-finite values (a dead pixel, a NaN passed under ``jit`` where the eager check cannot run) are
    left out of the mean and std and normalised to 0, the image mean: one bad pixel cannot spread NaN
    through the cost volume.
    """
    finite = jnp.isfinite(image)
    x = jnp.where(finite, image, 0.0)
    n = jnp.maximum(jnp.sum(finite), 1)
    mean = jnp.sum(x) / n
    var = jnp.sum(jnp.where(finite, (x - mean) ** 2, 0.0)) / n
    return jnp.where(finite, (x - mean) / jnp.maximum(jnp.sqrt(var), 1e-6), 0.0)


class BilinearTaps:
    """Where and how to interpolate: the flat index of the top-left tap (unsigned, see
    ``bilinear_taps``), the fractions, the validity."""

    def __init__(
        self, index: UInt[ArrayLike, "*shape"], fu, fv, valid: Bool[ArrayLike, "*shape"], width: int
    ):
        self.index, self.fu, self.fv, self.valid, self.width = index, fu, fv, valid, width

    def sample(self, plane: Float[ArrayLike, "H W"]) -> Float[Array, "*shape"]:
        """Interpolate one channel. Single-element gathers: on XLA:CPU a gather of (C,)-rows is several
        times slower than C scalar gathers, so channels are sampled one plane at a time."""
        flat = plane.reshape(-1)
        i, w, fu, fv = self.index, self.width, self.fu, self.fv
        top = flat[i] * (1 - fu) + flat[i + 1] * fu
        bottom = flat[i + w] * (1 - fu) + flat[i + w + 1] * fu
        return top * (1 - fv) + bottom * fv


def bilinear_taps(
    u: Float[ArrayLike, "*shape"], v: Float[ArrayLike, "*shape"], height: int, width: int
) -> BilinearTaps:
    """Bilinear taps at continuous pixel coordinates (u right, v down; pixel centres at integers).

    ``valid`` is True where (u, v) lies inside [0, W-1] x [0, H-1]; outside, coordinates are clamped
    (the values are finite but meaningless: callers must use the mask).
    """
    # A 1e-3 pixel tolerance so round-off at the border (an identity warp) does not drop border pixels.
    tol = 1e-3
    valid = (u >= -tol) & (u <= width - 1.0 + tol) & (v >= -tol) & (v <= height - 1.0 + tol)
    u = jnp.clip(jnp.where(jnp.isfinite(u), u, 0.0), 0.0, width - 1.0)
    v = jnp.clip(jnp.where(jnp.isfinite(v), v, 0.0), 0.0, height - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0.0, width - 2.0)
    v0 = jnp.clip(jnp.floor(v), 0.0, height - 2.0)
    # Unsigned: indexing with a signed array makes every gather first map negative indices to the end
    # (i < 0 -> i + n), a select per tap that these indices (clamped inside the image) never need. Bitwise
    # the same samples; on the 2-core machine the pose search ran 1.4x faster and the cost volume 1.08x
    # (interleaved in one process at 256x192x64, the bench pair; /tmp scratch timing at 98dadee).
    index = (v0 * width + u0).astype(jnp.uint32)
    return BilinearTaps(index, u - u0, v - v0, valid, width)


def box_sum_3x3(x: Float[ArrayLike, "H W *rest"]) -> Float[Array, "H W *rest"]:
    """Sum over each pixel's 3x3 neighbourhood (zero padding), over the first two axes."""
    h, w = x.shape[:2]
    xp = jnp.pad(x, [(1, 1), (1, 1)] + [(0, 0)] * (x.ndim - 2))
    rows = xp[0:h] + xp[1 : h + 1] + xp[2 : h + 2]
    return rows[:, 0:w] + rows[:, 1 : w + 1] + rows[:, 2 : w + 2]
