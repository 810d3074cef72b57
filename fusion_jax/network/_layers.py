"""Shared building blocks: ImageNet normalisation, conv + BN + activation, bilinear resize."""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def imagenet_normalise(image: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """RGB in [0, 1] -> (x - mean) / std with the ImageNet statistics."""
    mean = jnp.asarray(IMAGENET_MEAN, image.dtype)
    std = jnp.asarray(IMAGENET_STD, image.dtype)
    return (image - mean) / std


def resize(x: Float[ArrayLike, "B h w C"], height: int, width: int) -> Float[Array, "B H W C"]:
    """Bilinear resize of an NHWC batch (antialiased when shrinking)."""
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), method="bilinear")


class ConvBN(nn.Module):
    """Conv (no bias) -> BatchNorm -> optional activation."""

    features: int
    kernel: int = 3
    stride: int = 1
    dilation: int = 1
    groups: int = 1
    act: Callable | None = nn.relu
    bn_eps: float = 1e-5
    bn_momentum: float = 0.9
    padding: str | int = "SAME"

    @nn.compact
    def __call__(self, x, train: bool):
        pad = self.padding
        if isinstance(pad, int):
            pad = [(pad, pad), (pad, pad)]
        x = nn.Conv(
            self.features,
            (self.kernel, self.kernel),
            strides=(self.stride, self.stride),
            kernel_dilation=(self.dilation, self.dilation),
            feature_group_count=self.groups,
            padding=pad,
            use_bias=False,
            name="conv",
        )(x)
        x = nn.BatchNorm(
            use_running_average=not train, momentum=self.bn_momentum, epsilon=self.bn_eps, name="bn"
        )(x)
        return self.act(x) if self.act is not None else x
