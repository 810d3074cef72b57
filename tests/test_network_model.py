"""DepthPriorNet architecture, the torchvision ResNet-50 loader and the normal convention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _networks import random_variables

from fusion_jax import Intrinsics
from fusion_jax.data import normals_from_depth
from fusion_jax.network import (
    DepthPriorNet,
    PretrainedError,
    load_efficientnet_lite0,
    load_torchvision_resnet50,
)
from fusion_jax.network._efficientnet import EfficientNetLite0Encoder
from fusion_jax.network._layers import imagenet_normalise
from fusion_jax.network._resnet import ResNetEncoder
from train._data import Augmentation, augment


def _zeros_like_abstract(tree):
    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), tree)


@pytest.mark.parametrize("backbone", ["resnet50", "resnet18", "efficientnet_lite0"])
def test_output_shapes_all_backbones(backbone):
    model = DepthPriorNet(backbone=backbone, num_bins=64)
    x = jnp.zeros((2, 192, 256, 3))
    out = jax.eval_shape(lambda: model.apply(model.init(jax.random.PRNGKey(0), x), x))
    assert out["logits"].shape == (2, 192, 256, 64)
    assert out["normals"].shape == (2, 192, 256, 3)
    assert out["boundary_logits"].shape == (2, 192, 256)


@pytest.mark.parametrize("depth, channels", [("resnet50", 2048), ("resnet18", 512)])
def test_resnet_encoder_output_stride_8(depth, channels):
    enc = ResNetEncoder(depth)
    x = jnp.zeros((1, 192, 256, 3))
    (f,) = jax.eval_shape(lambda: enc.apply(enc.init(jax.random.PRNGKey(0), x, False), x, False))
    assert f.shape == (1, 24, 32, channels)


def test_lite0_encoder_feature_strides():
    enc = EfficientNetLite0Encoder()
    x = jnp.zeros((1, 192, 256, 3))
    feats = jax.eval_shape(lambda: enc.apply(enc.init(jax.random.PRNGKey(0), x, False), x, False))
    assert [f.shape for f in feats] == [(1, 24, 32, 40), (1, 12, 16, 112), (1, 6, 8, 320)]


def test_forward_outputs_are_valid_and_image_normalised_inside():
    model = DepthPriorNet(
        backbone="efficientnet_lite0", num_bins=16, bottleneck_features=16, decoder_features=(8, 8, 8)
    )
    x = jax.random.uniform(jax.random.PRNGKey(1), (1, 48, 64, 3))
    v = random_variables(model, x.shape)  # no compiled model.init (threefry compiles slowly): _networks.py
    out = jax.jit(model.apply)(v, x)
    assert out["logits"].shape == (1, 48, 64, 16)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out["normals"]), axis=-1), 1.0, atol=1e-4)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in out.values())
    # ImageNet normalisation: the mean colour maps to zero.
    np.testing.assert_allclose(imagenet_normalise(jnp.array([0.485, 0.456, 0.406])), 0.0, atol=1e-6)


def test_unknown_backbone_raises():
    model = DepthPriorNet(backbone="vgg16")
    with pytest.raises(ValueError, match="unknown backbone 'vgg16'"):
        model.init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)))


def _torchvision_resnet50_state_dict(rng):
    """Names and shapes of torchvision.models.resnet50().state_dict(), random values (written out here)."""
    sd = {}

    def conv(name, o, i, k):
        sd[f"{name}.weight"] = rng.standard_normal((o, i, k, k)).astype(np.float32)

    def bn(name, c):
        sd[f"{name}.weight"] = rng.standard_normal(c).astype(np.float32)
        sd[f"{name}.bias"] = rng.standard_normal(c).astype(np.float32)
        sd[f"{name}.running_mean"] = rng.standard_normal(c).astype(np.float32)
        sd[f"{name}.running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
        sd[f"{name}.num_batches_tracked"] = np.array(7, np.int64)

    conv("conv1", 64, 3, 7)
    bn("bn1", 64)
    inp = 64
    for li, (n, w) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512), strict=True), start=1):
        for b in range(n):
            p = f"layer{li}.{b}"
            conv(f"{p}.conv1", w, inp, 1)
            bn(f"{p}.bn1", w)
            conv(f"{p}.conv2", w, w, 3)
            bn(f"{p}.bn2", w)
            conv(f"{p}.conv3", 4 * w, w, 1)
            bn(f"{p}.bn3", 4 * w)
            if b == 0:
                conv(f"{p}.downsample.0", 4 * w, inp, 1)
                bn(f"{p}.downsample.1", 4 * w)
            inp = 4 * w
    sd["fc.weight"] = rng.standard_normal((1000, 2048)).astype(np.float32)
    sd["fc.bias"] = np.zeros(1000, np.float32)
    return sd


@pytest.fixture(scope="module")
def resnet50_setup():
    model = DepthPriorNet(backbone="resnet50")
    x = jnp.zeros((1, 64, 64, 3))
    variables = _zeros_like_abstract(jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), x)))
    return variables, _torchvision_resnet50_state_dict(np.random.default_rng(0))


def test_load_torchvision_resnet50_places_values(resnet50_setup, tmp_path):
    variables, sd = resnet50_setup
    out = load_torchvision_resnet50(variables, sd)
    enc, stats = out["params"]["encoder"], out["batch_stats"]["encoder"]
    np.testing.assert_array_equal(enc["conv1"]["kernel"], sd["conv1.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(
        enc["layer3_4"]["conv2"]["kernel"], sd["layer3.4.conv2.weight"].transpose(2, 3, 1, 0)
    )
    np.testing.assert_array_equal(
        enc["layer4_0"]["downsample_0"]["kernel"], sd["layer4.0.downsample.0.weight"].transpose(2, 3, 1, 0)
    )
    np.testing.assert_array_equal(enc["layer2_1"]["bn3"]["scale"], sd["layer2.1.bn3.weight"])
    np.testing.assert_array_equal(enc["layer2_1"]["bn3"]["bias"], sd["layer2.1.bn3.bias"])
    np.testing.assert_array_equal(
        stats["layer1_0"]["downsample_1"]["mean"], sd["layer1.0.downsample.1.running_mean"]
    )
    np.testing.assert_array_equal(stats["bn1"]["var"], sd["bn1.running_var"])
    # The decoder is untouched and the input is not modified.
    assert np.all(out["params"]["depth_head"]["kernel"] == 0)
    assert np.all(variables["params"]["encoder"]["conv1"]["kernel"] == 0)
    # Same result from an .npz file.
    path = tmp_path / "r50.npz"
    np.savez(path, **sd)
    out2 = load_torchvision_resnet50(variables, path)
    np.testing.assert_array_equal(
        out2["params"]["encoder"]["layer4_2"]["conv3"]["kernel"],
        out["params"]["encoder"]["layer4_2"]["conv3"]["kernel"],
    )


def test_load_torchvision_resnet50_errors_name_the_key(resnet50_setup):
    variables, sd = resnet50_setup
    missing = dict(sd)
    del missing["layer3.2.bn2.running_var"]
    with pytest.raises(PretrainedError, match=r"layer3\.2\.bn2\.running_var"):
        load_torchvision_resnet50(variables, missing)
    bad = dict(sd)
    bad["layer2.0.conv2.weight"] = np.zeros((128, 64, 5, 5), np.float32)
    with pytest.raises(PretrainedError, match=r"layer2\.0\.conv2\.weight: shape \(5, 5, 64, 128\)"):
        load_torchvision_resnet50(variables, bad)
    with pytest.raises(PretrainedError, match="not found"):
        load_torchvision_resnet50(variables, "/nonexistent/r50.npz")


def test_load_efficientnet_lite0_layout():
    """The lukemelas-style Lite0 names land in the encoder; depthwise (C,1,k,k) -> (k,k,1,C)."""
    model = DepthPriorNet(backbone="efficientnet_lite0")
    x = jnp.zeros((1, 64, 64, 3))
    variables = _zeros_like_abstract(jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), x)))
    from fusion_jax.network._pretrained import efficientnet_lite0_mapping

    rng = np.random.default_rng(0)
    enc = variables["params"]["encoder"]
    sd = {}
    for key, kind, path, coll in efficientnet_lite0_mapping():
        node = enc if coll == "params" else variables["batch_stats"]["encoder"]
        for p in path:
            node = node[p]
        shape = (
            node.shape[::-1]
            if kind == "copy"
            else (node.shape[3], node.shape[2], node.shape[0], node.shape[1])
        )
        sd[key] = rng.standard_normal(shape).astype(np.float32)
    assert "_blocks.3._depthwise_conv.weight" in sd and sd["_blocks.3._depthwise_conv.weight"].shape == (
        144,
        1,
        5,
        5,
    )
    assert "_blocks.0._expand_conv.weight" not in sd  # expand ratio 1
    out = load_efficientnet_lite0(variables, sd)
    np.testing.assert_array_equal(
        out["params"]["encoder"]["block3"]["depthwise"]["conv"]["kernel"],
        sd["_blocks.3._depthwise_conv.weight"].transpose(2, 3, 1, 0),
    )
    np.testing.assert_array_equal(
        out["batch_stats"]["encoder"]["block15"]["project"]["bn"]["var"], sd["_blocks.15._bn2.running_var"]
    )


def _plane_depth(h, w, k, normal, offset):
    """z-depth of the plane n . X = -offset (offset > 0, facing the camera) seen through intrinsics k."""
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    rays = np.stack([(u - k[2]) / k[0], (v - k[3]) / k[1], np.ones_like(u)], -1)
    return (-offset / (rays @ normal)).astype(np.float32)


def test_normal_convention_on_a_known_plane_and_flip_augmentation():
    h, w = 48, 64
    k = (50.0, 50.0, (w - 1) / 2, (h - 1) / 2)  # centred principal point: the mirror image is exact
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    depth = _plane_depth(h, w, k, n_true, 2.0)
    assert depth.min() > 0
    normals, ok = normals_from_depth(depth, Intrinsics(*k))
    assert ok[1:-1, 1:-1].all()
    np.testing.assert_allclose(normals[ok], np.broadcast_to(n_true, normals[ok].shape), atol=1e-4)
    assert np.all(normals[ok][:, 2] < 0)  # faces the camera
    # Flipping the image is the mirrored scene: its normals are the flipped map with x negated.
    rng = np.random.default_rng(0)
    img = rng.random((h, w, 3)).astype(np.float32)
    _, d_f, n_f, _ = augment(img, depth, normals, np.zeros((h, w), np.float32), rng, Augmentation(flip=True))
    n_mirror, ok_m = normals_from_depth(np.ascontiguousarray(d_f), Intrinsics(*k))
    np.testing.assert_allclose(n_f[ok_m], n_mirror[ok_m], atol=1e-4)
    assert abs(n_f[ok_m][:, 0].mean() + n_true[0]) < 1e-4
