"""Network variables for tests without compiling ``model.init``.

XLA:CPU takes seconds to compile the threefry draws of a jitted ``model.init`` (24 s for the tiny
backbone, most of a minute for EfficientNet-Lite0 on the 2-core test machine), and an eager init
compiles every draw separately. Tests that need some valid parameters, not flax's initialisers, take
the shapes from ``jax.eval_shape`` (nothing compiled) and He-scaled normal values from numpy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def random_variables(model, image_shape, seed=0) -> dict:
    """{"params", "batch_stats"} of ``model`` for (B, H, W, 3) images: He-normal kernels, small uniform
    biases, unit BatchNorm scales, zero running means and unit running variances."""
    image = jax.ShapeDtypeStruct(tuple(image_shape), np.float32)
    shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), image)
    rng = np.random.default_rng(seed)

    def value(path, s):
        name = jax.tree_util.keystr(path[-1:])
        if "kernel" in name:
            fan_in = int(np.prod(s.shape[:-1]))
            return jnp.asarray(rng.standard_normal(s.shape) * np.sqrt(2.0 / fan_in), s.dtype)
        if "bias" in name:  # nonzero: no output (a normal) is exactly zero where its ReLU inputs are
            return jnp.asarray(rng.uniform(-0.1, 0.1, s.shape), s.dtype)
        if "scale" in name or "var" in name:
            return jnp.ones(s.shape, s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    return {k: jax.tree_util.tree_map_with_path(value, shapes[k]) for k in ("params", "batch_stats")}


def tiny_checkpoint(path, **metadata):
    """A checkpoint of the tiny backbone (16 bins, 64x48, random variables) at ``path``, with
    ``metadata`` added to what loading it needs; returns the saved path."""
    from fusion_jax.network import DepthPriorNet, save_checkpoint

    model = DepthPriorNet(backbone="tiny", num_bins=16, bottleneck_features=16, decoder_features=(8, 8, 8))
    meta = {
        "backbone": "tiny",
        "num_bins": 16,
        "bottleneck_features": 16,
        "decoder_features": [8, 8, 8],
        "min_depth": 0.1,
        "max_depth": 12.0,
        "width": 64,
        "height": 48,
        **metadata,
    }
    return save_checkpoint(path, random_variables(model, (1, 48, 64, 3)), meta)
