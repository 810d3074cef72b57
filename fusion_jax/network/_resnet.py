"""Dilated ResNet-18/50 encoders (output stride 8) with torchvision parameter names.

As in DeepLab and torchvision's ``replace_stride_with_dilation=[False, True, True]``, layer3 and
layer4 keep stride 1 and dilate their 3x3 convolutions (2 and 4), so the encoder output is at 1/8 of
the input. No global pooling, no fc. Module names mirror the torchvision state dict (``conv1``,
``bn1``, ``layer3_1`` for ``layer3.1``, ``downsample_0``/``downsample_1``) so that
``load_torchvision_resnet50`` is a plain renaming.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Float

LAYERS = {"resnet18": (2, 2, 2, 2), "resnet50": (3, 4, 6, 3)}
WIDTHS = (64, 128, 256, 512)


def _conv(features, kernel, stride=1, dilation=1, name=None):
    pad = dilation * (kernel // 2)
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        kernel_dilation=(dilation, dilation),
        padding=[(pad, pad), (pad, pad)],
        use_bias=False,
        name=name,
    )


def _bn(train, name):
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


class BasicBlock(nn.Module):
    """ResNet-18 block: two 3x3 convs (torchvision names conv1/bn1/conv2/bn2)."""

    features: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    expansion = 1

    @nn.compact
    def __call__(self, x, train: bool):
        y = nn.relu(_bn(train, "bn1")(_conv(self.features, 3, self.stride, self.dilation, "conv1")(x)))
        y = _bn(train, "bn2")(_conv(self.features, 3, 1, self.dilation, "conv2")(y))
        if self.downsample:
            x = _bn(train, "downsample_1")(_conv(self.features, 1, self.stride, 1, "downsample_0")(x))
        return nn.relu(x + y)


class Bottleneck(nn.Module):
    """ResNet-50 block: 1x1, 3x3 (strided / dilated), 1x1 x4 (torchvision v1.5: stride on the 3x3)."""

    features: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    expansion = 4

    @nn.compact
    def __call__(self, x, train: bool):
        y = nn.relu(_bn(train, "bn1")(_conv(self.features, 1, 1, 1, "conv1")(x)))
        y = nn.relu(_bn(train, "bn2")(_conv(self.features, 3, self.stride, self.dilation, "conv2")(y)))
        y = _bn(train, "bn3")(_conv(self.features * 4, 1, 1, 1, "conv3")(y))
        if self.downsample:
            x = _bn(train, "downsample_1")(_conv(self.features * 4, 1, self.stride, 1, "downsample_0")(x))
        return nn.relu(x + y)


class ResNetEncoder(nn.Module):
    """Dilated ResNet trunk; returns the stride-8 layer4 features (512 or 2048 channels)."""

    depth: str = "resnet50"

    @nn.compact
    def __call__(self, x: Float[Array, "B H W 3"], train: bool) -> list[Float[Array, "B h w C"]]:
        block = Bottleneck if self.depth == "resnet50" else BasicBlock
        x = nn.relu(_bn(train, "bn1")(_conv(64, 7, 2, 1, "conv1")(x)))
        x = nn.max_pool(
            jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf), (3, 3), (2, 2)
        )
        in_ch = 64
        dilation = 1
        for li, (n, width) in enumerate(zip(LAYERS[self.depth], WIDTHS, strict=True)):
            stride = 2 if li == 1 else 1
            prev_dilation = dilation
            if li >= 2:  # replace the stride with dilation, as torchvision does
                dilation *= 2
            for bi in range(n):
                out_ch = width * block.expansion
                x = block(
                    width,
                    stride=stride if bi == 0 else 1,
                    dilation=prev_dilation if bi == 0 else dilation,
                    downsample=bi == 0 and (stride != 1 or in_ch != out_ch),
                    name=f"layer{li + 1}_{bi}",
                )(x, train)
                in_ch = out_ch
        return [x]
