"""Training data: --data parsing, synthetic seeds, deterministic augmented batches, prefetching."""

import numpy as np
import pytest

from fusion_jax import FusionConfig
from fusion_jax.data import DEFAULT_EVAL_SEED, DataError
from train._data import (
    REALISTIC_FIRST_SEED,
    Augmentation,
    BatchSampler,
    Prefetcher,
    SourceSpec,
    augment,
    load_source,
    mean_bin_histogram,
    synthetic_seeds,
    validation_batches,
    write_photos,
)

CFG = FusionConfig(num_bins=16, width=32, height=24)


def test_source_spec_parse():
    assert SourceSpec.parse("7scenes:../shared/data/7scenes/x:0.5") == SourceSpec(
        "7scenes", "../shared/data/7scenes/x", 0.5
    )
    assert SourceSpec.parse("synthetic:8") == SourceSpec("synthetic", "8", 1.0)
    assert SourceSpec.parse("scannet:/a:b") == SourceSpec("scannet", "/a:b", 1.0)  # non-numeric tail is path
    for bad in ("tum:/x", "7scenes", "7scenes:/x:0", "synthetic:abc:1", "synthetic:0"):
        with pytest.raises(ValueError):
            SourceSpec.parse(bad)


def test_synthetic_seeds_skip_eval_seed():
    seeds = synthetic_seeds(DEFAULT_EVAL_SEED + 5)
    assert DEFAULT_EVAL_SEED not in seeds and len(set(seeds)) == len(seeds) == DEFAULT_EVAL_SEED + 5


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    return load_source(SourceSpec("synthetic", "2", 1.0), CFG, synthetic_dir=d, synthetic_frames=5)


def test_load_source_split_and_targets(synth):
    assert len(synth.train) == 8 and len(synth.val) == 2  # last frame of each 5-frame sequence held out
    assert synth.val.names[0].endswith(synth.val.names[0].split("/")[-1])
    assert synth.train.images.dtype == np.uint8 and synth.train.images.shape == (8, 24, 32, 3)
    n = synth.train.normals.astype(np.float32)
    norm = np.linalg.norm(n, axis=-1)
    assert np.all((np.abs(norm - 1) < 1e-2) | (norm == 0)) and (norm > 0).mean() > 0.9
    hist = mean_bin_histogram([synth], CFG)
    assert hist.shape == (16,) and abs(hist.sum() - 1) < 1e-5 and hist.max() < 1


def test_batches_deterministic_and_augmented(synth):
    s = BatchSampler([synth], batch_size=3, seed=7)
    a, b, c = s.batch(5), s.batch(5), s.batch(6)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["image"], c["image"])
    assert a["image"].shape == (3, 24, 32, 3) and a["image"].min() >= 0 and a["image"].max() <= 1
    # Without augmentation the batch is exactly the stored frames; with it, flips negate normals' x.
    plain = BatchSampler([synth], batch_size=3, seed=7, augment=False).batch(5)
    depths = synth.train.depths
    flipped = 0
    for i in range(3):
        j = int(np.argmin([np.abs(d - plain["depth"][i]).sum() for d in depths]))
        np.testing.assert_array_equal(plain["depth"][i], depths[j])
        if np.array_equal(a["depth"][i], depths[j][:, ::-1]) and not np.array_equal(
            depths[j], depths[j][:, ::-1]
        ):
            flipped += 1
            np.testing.assert_allclose(
                a["normals"][i][..., 0], -synth.train.normals[j][:, ::-1, 0].astype(np.float32)
            )
    flips = [BatchSampler([synth], 1, 7).batch(t)["depth"][0] for t in range(20)]
    assert 0 < sum(any(np.array_equal(f, d[:, ::-1]) for d in depths) for f in flips) < 20


def test_prefetcher_in_order(synth):
    s = BatchSampler([synth], batch_size=2, seed=1)
    got = list(Prefetcher(s, start=3, stop=8, depth=3))
    assert [step for step, _ in got] == [3, 4, 5, 6, 7]
    np.testing.assert_array_equal(got[2][1]["image"], s.batch(5)["image"])


def test_unusable_sources(tmp_path):
    with pytest.raises(DataError, match="evaluation only"):
        load_source(SourceSpec("7scenes", str(tmp_path / "tum" / "fr1_desk")), CFG)
    for kind in ("dvmvs", "scannet"):  # every real-folder kind refuses TUM, by folder or sequence name
        with pytest.raises(DataError, match="evaluation only"):
            load_source(SourceSpec(kind, str(tmp_path / "rgbd_dataset_freiburg1_xyz")), CFG)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="empty"):
        load_source(SourceSpec("7scenes", str(tmp_path / "empty")), CFG)


def test_zoom_crop_is_a_longer_focal_and_canonical_depth(synth):
    """A zoom s crops 1/s of the frame and resizes it back (a camera of focal s f); with a canonical
    focal every depth target becomes d f_c / (s f), in training and validation alike."""
    h, w = 24, 32
    ramp = np.broadcast_to(np.arange(w, dtype=np.float32), (h, w))
    img = np.repeat(ramp[..., None] / w, 3, axis=-1)
    rng = np.random.default_rng(0)
    out, d, n, b = augment(
        img, ramp + 1.0, np.zeros((h, w, 3), np.float32), ramp * 0, rng, Augmentation(zoom=2.0)
    )
    assert out.shape == img.shape and d.shape == (h, w)
    # Twice the focal length: the ramp's slope halves, and depth values are only resampled (nearest).
    assert np.median(np.diff(out[h // 2, :, 0])) == pytest.approx(0.5 / w, rel=0.05)
    assert set(np.unique(d)) <= set(np.unique(ramp + 1.0))
    fx = float(synth.train.focals[0])
    assert synth.train.focals.shape == (8,) and fx == pytest.approx(525.0 * 32 / 640, rel=1e-3)
    plain = BatchSampler([synth], batch_size=3, seed=7, augment=False).batch(5)
    canon = BatchSampler([synth], batch_size=3, seed=7, augment=False, canonical_focal=2 * fx).batch(5)
    np.testing.assert_allclose(canon["depth"], 2 * plain["depth"], rtol=1e-6)
    (val, nv), *_ = list(validation_batches([synth], 2, canonical_focal=fx / 2))
    (val0, _), *_ = list(validation_batches([synth], 2))
    np.testing.assert_allclose(val["depth"], val0["depth"] / 2, rtol=1e-6)
    assert nv == 2
    draws = [Augmentation.draw(np.random.default_rng(i)) for i in range(200)]
    assert 0.3 < np.mean([a.zoom > 1 for a in draws]) < 0.7 and max(a.zoom for a in draws) <= 1.35
    assert 0.1 < np.mean([a.blur_sigma > 0 for a in draws]) < 0.4


def test_dvmvs_source_holds_out_its_tail(shared_data):
    """The HoloLens folder (DeepVideoMVS layout) as a training source, with its own focal length."""
    src = load_source(
        SourceSpec.parse(f"dvmvs:{shared_data / 'hololens' / 'dvmvs_000'}:1.0"), CFG, max_frames=10
    )
    assert (len(src.train), len(src.val)) == (9, 1)
    assert src.train.names[0].startswith("dvmvs_000/")
    assert np.all(src.train.focals > 0) and np.ptp(src.train.focals) == 0
    assert (src.train.depths > 0).mean() > 0.5


def test_realistic_rooms_textured_with_training_frames_only(shared_data, tmp_path):
    """realistic:N rooms take their photos from every 10th *training* frame of the real sources."""
    kitchen = load_source(
        SourceSpec("7scenes", str(shared_data / "7scenes" / "redkitchen_even500")), CFG, max_frames=20
    )
    photos = write_photos([kitchen], tmp_path / "photos")
    assert [p.stem for p in photos] == [n.replace("/", "__") for n in kitchen.train.names[::10]]
    held_out = {n.replace("/", "__") for n in kitchen.val.names}
    assert held_out and not held_out & {p.stem for p in photos}
    with pytest.raises(DataError, match="needs real training frames"):
        load_source(SourceSpec.parse("realistic:1"), CFG, synthetic_dir=tmp_path)
    room = load_source(
        SourceSpec.parse("realistic:1:0.5"), CFG, synthetic_dir=tmp_path, synthetic_frames=4, photos=photos
    )
    assert len(room.train) == 3 and room.train.names[0].startswith(f"seed{REALISTIC_FIRST_SEED:04d}")
    # Kinect-like holes (a large share at 32x24, where the 1-2 px bands at depth jumps are wide)
    assert 0 < (room.train.depths == 0).mean() < 0.9
