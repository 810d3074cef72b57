"""The single-file checkpoint: round trip, clear errors, and PriorNetwork predictions."""

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest
from _networks import random_variables

from fusion_jax import FusionConfig, Intrinsics, Prior, scale_depth_distribution
from fusion_jax.network import (
    DEFAULT_CHECKPOINT,
    CheckpointError,
    DepthPriorNet,
    PriorNetwork,
    load_checkpoint,
    save_checkpoint,
)

# The tiny backbone: these tests are about the file (round trip, errors, predictions), not a backbone;
# the shipped EfficientNet-Lite0 checkpoint is loaded below and predicts in test_reconstruct / test_eval.
ARCH = {
    "backbone": "tiny",
    "num_bins": 16,
    "bottleneck_features": 16,
    "decoder_features": [8, 8, 8],
}


@pytest.fixture(scope="module")
def tiny():
    model = DepthPriorNet(backbone="tiny", num_bins=16, bottleneck_features=16, decoder_features=(8, 8, 8))
    v = random_variables(model, (1, 48, 64, 3))  # no compiled model.init: see _networks.py
    hist = np.linspace(1.0, 2.0, 16)
    meta = ARCH | {
        "min_depth": 0.1,
        "max_depth": 12.0,
        "width": 64,
        "height": 48,
        "steps": 3,
        "mean_bin_histogram": list(hist / hist.sum()),
        "validation": {"l1_rel_expected": 0.5},
    }
    return model, v, meta


def test_round_trip(tiny, tmp_path):
    _, v, meta = tiny
    path = save_checkpoint(tmp_path / "c.msgpack", v, meta)
    assert [p.name for p in tmp_path.iterdir()] == ["c.msgpack"]  # no temp file left behind
    ck = load_checkpoint(path)
    assert ck.metadata["backbone"] == "tiny" and ck.metadata["steps"] == 3
    assert ck.metadata["decoder_features"] == (8, 8, 8)
    a = jax.tree_util.tree_leaves_with_path(v)
    b = dict(jax.tree_util.tree_leaves_with_path(ck.variables))
    assert len(a) == len(b)
    for k, x in a:
        np.testing.assert_array_equal(b[k], x)


def test_missing_and_truncated(tiny, tmp_path):
    _, v, meta = tiny
    with pytest.raises(CheckpointError, match="checkpoint not found: .*nope.msgpack"):
        load_checkpoint(tmp_path / "nope.msgpack")
    path = save_checkpoint(tmp_path / "c.msgpack", v, meta)
    raw = path.read_bytes()
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="cut.msgpack is truncated or corrupt") as e:
        load_checkpoint(cut)
    assert "\n" not in str(e.value) and isinstance(e.value, ValueError)
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"\x93\x01\x02\x03")
    with pytest.raises(CheckpointError, match="not a fusion_jax prior-network checkpoint"):
        load_checkpoint(junk)


def test_other_architecture(tiny, tmp_path):
    _, v, meta = tiny
    path = save_checkpoint(tmp_path / "c.msgpack", v, meta | {"backbone": "resnet18"})
    with pytest.raises(CheckpointError, match="backbone resnet18 in file, tiny expected"):
        load_checkpoint(path, expected={"backbone": "tiny"})
    # Without an expectation the recorded architecture is checked against the parameters themselves.
    with pytest.raises(CheckpointError, match="in file is not in the resnet18 model|missing from file"):
        load_checkpoint(path)
    path = save_checkpoint(tmp_path / "d.msgpack", v, meta | {"decoder_features": [8, 8, 4]})
    with pytest.raises(
        CheckpointError,
        match=r"params boundary_head/kernel has shape \(1, 1, 8, 1\) in file, "
        r"\(1, 1, 4, 1\) expected",
    ):
        load_checkpoint(path)


def test_prior_network_predict(tiny, tmp_path):
    _, v, meta = tiny
    net = PriorNetwork.from_checkpoint(save_checkpoint(tmp_path / "c.msgpack", v, meta))
    image = np.random.default_rng(0).random((48, 64, 3)).astype(np.float32)
    prior = net.predict(image)
    assert isinstance(prior, Prior)
    assert prior.probabilities.shape == (48, 64, 16)
    np.testing.assert_allclose(np.asarray(prior.probabilities.sum(-1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(prior.normals), axis=-1), 1.0, atol=1e-4)
    b = np.asarray(prior.boundaries)
    assert b.min() >= 0 and b.max() <= 1
    assert net.config == FusionConfig(num_bins=16, width=64, height=48)
    const = net.constant_prior()
    np.testing.assert_allclose(np.asarray(const.probabilities[3, 5]), net.mean_distribution, rtol=1e-6)
    # Our check, or first the suite's runtime shape checking (jaxtyping + beartype) as a TypeError.
    with pytest.raises((ValueError, TypeError), match=r"image must be \(H, W, 3\)|image"):
        net.predict(image[..., 0])
    with pytest.raises(CheckpointError, match="num_bins=16"):
        net.check_config(FusionConfig())


def test_canonical_focal_network_needs_intrinsics_and_rescales(tiny, tmp_path):
    """A network trained for a canonical focal f_c: its distribution over d_c = d f_c / f_x is mapped to
    metres by the image's focal length, so a camera of twice f_c sees everything twice as far."""
    _, v, meta = tiny
    plain = PriorNetwork.from_checkpoint(save_checkpoint(tmp_path / "p.msgpack", v, meta))
    net = PriorNetwork.from_checkpoint(
        save_checkpoint(tmp_path / "c.msgpack", v, meta | {"canonical_focal": 50.0})
    )
    assert plain.canonical_focal is None and net.canonical_focal == 50.0
    image = np.random.default_rng(1).random((48, 64, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="intrinsics: .*focal length of 50 px"):
        net.predict(image)
    raw = np.asarray(plain.predict(image).probabilities)
    same = np.asarray(net.predict(image, Intrinsics(50.0, 50.0, 32.0, 24.0)).probabilities)
    np.testing.assert_allclose(same, raw, atol=1e-6)  # f_x = f_c: unchanged
    # A half-size image with its half-size intrinsics is the same camera: fx is read at the net's width.
    half = np.asarray(net.predict(image, Intrinsics(100.0, 100.0, 32.0, 24.0)).probabilities)
    np.testing.assert_allclose(half, np.asarray(scale_depth_distribution(raw, 2.0, net.config)), atol=1e-6)
    assert np.abs(half - raw).max() > 1e-3


def test_shipped_checkpoint_loads():
    assert DEFAULT_CHECKPOINT.is_file(), f"shipped checkpoint missing: {DEFAULT_CHECKPOINT}"
    assert DEFAULT_CHECKPOINT.stat().st_size < 30 * 2**20
    ck = load_checkpoint(DEFAULT_CHECKPOINT, expected={"backbone": "efficientnet_lite0", "num_bins": 64})
    m = ck.metadata
    assert (m["width"], m["height"], m["min_depth"], m["max_depth"]) == (256, 192, 0.1, 12.0)
    hist = np.asarray(m["mean_bin_histogram"])
    assert hist.shape == (64,) and abs(hist.sum() - 1) < 1e-4
    assert m["steps"] > 0 and "l1_rel_expected" in m["validation"]
    assert all(d["kind"] != "tum" for d in m["training_data"])


def test_shape_table_holds_the_shipped_architecture_as_traced(tmp_path):
    """The stored parameter shapes (fusion_jax/assets/architecture_shapes.json) are what model.init gives
    for the model code as it is: a stale entry (model code edited, table not rewritten) fails here, and
    the writer rewrites it."""
    from fusion_jax.network import _checkpoint
    from fusion_jax.network._checkpoint import (
        MODEL_SOURCES,
        SHAPES_TABLE,
        _shapes_table,
        architecture_args,
        architecture_key,
        traced_architecture_shapes,
    )
    from train.architecture_shapes import main

    args = architecture_args(load_checkpoint(DEFAULT_CHECKPOINT).metadata)
    table = _shapes_table()
    key = architecture_key(*args)
    assert key in table, f"{SHAPES_TABLE} has no {key!r}: rerun python -m train.architecture_shapes"
    assert table[key] == traced_architecture_shapes(*args)
    # The key holds the digest of the model's source files (an edited model misses and is traced).
    digest = hashlib.sha256()
    for name in MODEL_SOURCES:
        digest.update((Path(_checkpoint.__file__).parent / name).read_bytes())
    assert key.endswith(f"code={digest.hexdigest()[:16]}")
    out = tmp_path / "shapes.json"
    assert main(["--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert list(written) == [key]
    assert {c: {k: tuple(v) for k, v in s.items()} for c, s in written[key].items()} == table[key]


def test_stored_fusion_calibration_is_read_once_for_every_user(tiny, tmp_path):
    """PriorNetwork.fusion_calibration: None without one; the values without the fit's records beside
    them; an unknown or out-of-range field is an error, not silently dropped."""
    _, v, meta = tiny
    plain = PriorNetwork.from_checkpoint(save_checkpoint(tmp_path / "p.msgpack", v, meta))
    assert plain.fusion_calibration is None
    stored = {
        "prior_temperature": 1.5,
        "warp_weight": 0.25,
        "model": "m",
        "fit": {"steps": 3},
        "warp_fit": {},
    }
    net = PriorNetwork.from_checkpoint(
        save_checkpoint(tmp_path / "c.msgpack", v, meta | {"fusion_calibration": stored})
    )
    cal = net.fusion_calibration
    assert float(cal.prior_temperature) == 1.5 and float(cal.warp_weight) == 0.25
    for bad in ({"tempreature": 1.0}, {"prior_temperature": -1.0}):
        broken = PriorNetwork.from_checkpoint(
            save_checkpoint(tmp_path / "b.msgpack", v, meta | {"fusion_calibration": bad})
        )
        with pytest.raises(ValueError):
            _ = broken.fusion_calibration
