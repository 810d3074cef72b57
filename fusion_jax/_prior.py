"""The single-view prior a keyframe starts from: a depth distribution, surface normals and boundaries."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_array, is_concrete
from ._config import FusionConfig


class Prior(eqx.Module):
    """What a single-view network (or any other source) predicts for one keyframe image.

    probabilities: per-pixel distribution over the K depth bins (each ray sums to 1).
    normals: camera-frame unit surface normals, oriented towards the camera (n . X < 0 for a visible
        point X; a fronto-parallel wall has n = (0, 0, -1)).
    boundaries: occlusion-boundary probability in [0, 1]; pixels above the normal term's threshold
        (``NormalRegulariser.threshold``, 0.4) get no pairwise regularisation.
    """

    probabilities: Float[Array, "H W K"]
    normals: Float[Array, "H W 3"]
    boundaries: Float[Array, "H W"]

    def __init__(self, probabilities, normals, boundaries):
        p = check_array(probabilities, "prior.probabilities", ndim=3, finite=True)
        h, w, _ = p.shape
        if is_concrete(p):
            if bool(jnp.any(p < 0)):
                raise ValueError("prior.probabilities: has negative values, need probabilities >= 0")
            sums = jnp.sum(p, axis=-1)
            if not bool(jnp.all(sums > 0)):
                y, x = (int(i[0]) for i in jnp.nonzero(sums <= 0))
                raise ValueError(
                    f"prior.probabilities: {int(jnp.sum(sums <= 0))} rays sum to 0 (e.g. pixel x={x}, "
                    f"y={y}); every ray needs some probability"
                )
        self.probabilities = p
        self.normals = check_array(normals, "prior.normals", shape=(h, w, 3), finite=True)
        self.boundaries = check_array(boundaries, "prior.boundaries", shape=(h, w), finite=True)


def uniform_prior(config: FusionConfig) -> Prior:
    """A flat distribution (photometric-only), fronto-parallel normals and no boundaries."""
    h, w = config.shape
    k = config.num_bins
    normals = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], jnp.float32), (h, w, 3))
    return Prior(jnp.full((h, w, k), 1.0 / k, jnp.float32), normals, jnp.zeros((h, w), jnp.float32))


def constant_prior(distribution: Float[ArrayLike, " K"], config: FusionConfig) -> Prior:
    """The same distribution at every pixel (e.g. the training set's mean histogram), no boundaries."""
    d = check_array(distribution, "distribution", shape=(config.num_bins,))
    d = jnp.clip(d, 0.0, None)
    d = d / jnp.maximum(d.sum(), 1e-12)
    base = uniform_prior(config)
    return Prior(jnp.broadcast_to(d, base.probabilities.shape), base.normals, base.boundaries)
