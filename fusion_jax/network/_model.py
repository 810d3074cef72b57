"""DepthPriorNet: a single-image network predicting log-depth bin logits, normals and boundaries.

Architecture (Laidlow et al., ICRA 2020, Sec. IV-A):
  encoder with output stride 8
    * resnet50 / resnet18: dilated layer3/layer4 (no global pooling), see ``_resnet.py``;
    * efficientnet_lite0: the stride-8, -16 and -32 block outputs are bilinearly upsampled to
      stride 8, concatenated and fused by a 1x1 conv (cheaper than dilating the last stages);
    * tiny: three strided convs, for tests and smoke runs (not a real prior);
  -> 1x1 + 3x3 conv bottleneck at stride 8
  -> three upsample blocks, each: bilinear x2, concat with the input image resized to that size,
     two 3x3 conv + BN + ReLU (stride 8 -> 4 -> 2 -> 1, i.e. back to the input resolution)
  -> 1x1 heads: K depth logits (softmax over the log-uniform bins), 3 normal channels
     (L2-normalised), 1 boundary logit (sigmoid = occlusion-boundary probability).
Input: RGB in [0, 1]; ImageNet mean/std normalisation happens inside the model.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._efficientnet import EfficientNetLite0Encoder
from ._layers import ConvBN, imagenet_normalise, resize
from ._resnet import ResNetEncoder

BACKBONES = ("resnet50", "resnet18", "efficientnet_lite0", "tiny")


class TinyEncoder(nn.Module):
    """Three strided 3x3 conv layers (16/32/64 channels) to stride 8: for tests and smoke runs only."""

    @nn.compact
    def __call__(self, x: Float[Array, "B H W 3"], train: bool) -> list[Float[Array, "B h w C"]]:
        for i, f in enumerate((16, 32, 64)):
            x = ConvBN(f, 3, 2, name=f"conv{i}")(x, train)
        return [x]


class DepthPriorNet(nn.Module):
    """The prior network; ``__call__(image, train)`` returns {"logits", "normals", "boundary_logits"}.

    image: (B, H, W, 3) float32 RGB in [0, 1]. Outputs are at (H, W): logits (B, H, W, num_bins),
    normals (B, H, W, 3) unit vectors in the camera frame (x right, y down, z forward; facing the
    camera, so n.z < 0 for a surface seen head-on), boundary_logits (B, H, W).
    """

    backbone: str = "efficientnet_lite0"
    num_bins: int = 64
    bottleneck_features: int = 128
    decoder_features: tuple[int, int, int] = (64, 32, 16)

    def setup(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; expected one of {', '.join(BACKBONES)}")
        if self.backbone == "efficientnet_lite0":
            self.encoder = EfficientNetLite0Encoder()
        elif self.backbone == "tiny":
            self.encoder = TinyEncoder()
        else:
            self.encoder = ResNetEncoder(self.backbone)
        self.fuse = ConvBN(self.bottleneck_features, 1)
        self.bottleneck = ConvBN(self.bottleneck_features, 3)
        self.up = [
            (ConvBN(f, 3, name=f"up{i}_conv1"), ConvBN(f, 3, name=f"up{i}_conv2"))
            for i, f in enumerate(self.decoder_features)
        ]
        self.depth_head = nn.Conv(self.num_bins, (1, 1))
        self.normal_head = nn.Conv(3, (1, 1))
        self.boundary_head = nn.Conv(1, (1, 1))

    def __call__(self, image: Float[Array, "B H W 3"], train: bool = False) -> dict[str, Array]:
        _, h, w, _ = image.shape
        x = imagenet_normalise(image)
        feats = self.encoder(x, train)
        h8, w8 = -(-h // 8), -(-w // 8)
        feats = [f if f.shape[1:3] == (h8, w8) else resize(f, h8, w8) for f in feats]
        y = self.fuse(jnp.concatenate(feats, axis=-1), train)
        y = self.bottleneck(y, train)
        for i, (c1, c2) in enumerate(self.up):
            s = 2 ** (2 - i)  # target stride 4, 2, 1
            th, tw = (h, w) if s == 1 else (-(-h // s), -(-w // s))
            y = resize(y, th, tw)
            y = jnp.concatenate([y, resize(x, th, tw) if s > 1 else x], axis=-1)
            y = c2(c1(y, train), train)
        normals = self.normal_head(y)
        normals = normals / jnp.sqrt(jnp.sum(normals**2, axis=-1, keepdims=True) + 1e-12)
        return {
            "logits": self.depth_head(y),
            "normals": normals,
            "boundary_logits": self.boundary_head(y)[..., 0],
        }
