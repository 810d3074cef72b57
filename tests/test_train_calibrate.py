"""Post-training calibration: the boundary offset matches the mask size to the truth, and predict uses it."""

import dataclasses

import numpy as np
import pytest
from _networks import tiny_checkpoint

from fusion_jax import FusionConfig
from fusion_jax.data import load_tum, write_synthetic_sequence
from fusion_jax.network import PriorNetwork, load_checkpoint
from train.calibrate import boundary_offset


@pytest.fixture(scope="module")
def network_and_frames(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calib")
    # Random variables, no compiled model.init: see _networks.py.
    path = tiny_checkpoint(tmp / "c.msgpack", steps=1, mean_bin_histogram=[1 / 16] * 16, validation={})
    cfg = FusionConfig(width=64, height=48, num_bins=16)
    frames = load_tum(write_synthetic_sequence(tmp / "seq", seed=3, num_frames=3), config=cfg).frames
    return path, frames


def test_boundary_offset_matches_mask_size_and_predict_applies_it(network_and_frames):
    path, frames = network_and_frames
    ckpt = load_checkpoint(path)
    net = PriorNetwork(ckpt)
    offset, fraction = boundary_offset(net, frames)
    assert 0.005 < fraction < 0.3
    logits = np.concatenate(
        [np.asarray(net.outputs(f.image[None])["boundary_logits"][0]).ravel() for f in frames]
    )
    masked = (1 / (1 + np.exp(-(logits + offset))) > 0.4).mean()
    assert abs(masked - fraction) < 0.01
    calibrated = PriorNetwork(
        dataclasses.replace(ckpt, metadata=dict(ckpt.metadata, boundary_logit_offset=offset))
    )
    b0 = np.asarray(net.predict(frames[0].image).boundaries)
    b1 = np.asarray(calibrated.predict(frames[0].image).boundaries)
    expected = 1 / (1 + np.exp(-(np.log(b0 / (1 - b0)) + offset)))
    np.testing.assert_allclose(b1, expected, atol=1e-4)


def test_fusion_calibration_uses_only_frames_the_network_never_trained_on(tmp_path):
    """The likelihood fit reads each folder's tail after the training split the checkpoint records."""
    from train.calibrate_fusion import held_out_frames

    (tmp_path / "kitchen").mkdir()
    frames = list(range(20))
    meta = {
        "training_data": [
            {"kind": "synthetic", "source": "16", "train_frames": 5, "val_frames": 1},
            {"kind": "7scenes", "source": str(tmp_path / "kitchen"), "train_frames": 18, "val_frames": 2},
        ]
    }
    assert held_out_frames(frames, tmp_path / "kitchen" / ".." / "kitchen", meta) == ([18, 19], 18)
    assert held_out_frames(frames, tmp_path / "corridor", meta) == (frames, 0)  # never trained on
    assert held_out_frames(frames, tmp_path / "kitchen", {}) == (frames, 0)


def test_held_out_split_does_not_depend_on_the_current_folder(tmp_path, monkeypatch):
    """A relative training_data source (as the shipped checkpoint records ``../shared/data/...``) names a
    folder relative to the repository root, wherever the command runs; an absolute ``path`` wins; a
    source that is missing is refused (which frames are held out is then unknown)."""
    import os

    from fusion_jax.data import DataError
    from train.calibrate_fusion import REPOSITORY, held_out_frames, trained_on

    kitchen = tmp_path / "kitchen"
    kitchen.mkdir()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    frames = list(range(20))
    relative = {"kind": "7scenes", "source": os.path.relpath(kitchen, REPOSITORY), "train_frames": 18}
    assert held_out_frames(frames, kitchen, {"training_data": [relative]}) == ([18, 19], 18)
    recorded = {"kind": "dvmvs", "source": "../moved/kitchen", "path": str(kitchen), "train_frames": 15}
    assert held_out_frames(frames, kitchen, {"training_data": [recorded]}) == (frames[15:], 15)
    gone = {"kind": "7scenes", "source": str(tmp_path / "gone"), "train_frames": 18}
    with pytest.raises(DataError, match="gone.*which is missing: cannot tell which frames"):
        held_out_frames(frames, kitchen, {"training_data": [gone, relative]})
    with pytest.raises(DataError, match="which is missing"):
        trained_on(kitchen, {"training_data": [gone]})


def test_boundary_calibration_refuses_a_missing_sevenscenes_folder(tmp_path, capsys):
    """train.calibrate fits the boundary offset on 7-Scenes frames: a missing folder is an error, not a
    silent fit on synthetic frames only."""
    from fusion_jax.network import DEFAULT_CHECKPOINT
    from train.calibrate import main

    path = DEFAULT_CHECKPOINT  # the shipped network (the config's 64 bins); the refusal comes before use
    missing = tmp_path / "no_redkitchen"
    assert main([str(path), "--sevenscenes", str(missing), "--out", str(tmp_path / "out.msgpack")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0] and "no such folder" in err[0], err
    assert not (tmp_path / "out.msgpack").exists()


def test_unseen_scene_sources_and_equal_shares(tmp_path):
    """--unseen-network adds only sequences that checkpoint never trained on, and the fit set takes an
    equal share of pixels from each source however many keyframes it has."""
    from train.calibrate_fusion import Samples, _fit_set, trained_on

    (tmp_path / "kitchen").mkdir()
    meta = {"training_data": [{"kind": "7scenes", "source": str(tmp_path / "kitchen"), "train_frames": 18}]}
    assert trained_on(tmp_path / "kitchen", meta)
    assert not trained_on(tmp_path / "corridor", meta)
    assert not trained_on(tmp_path / "kitchen", {"training_data": [{"kind": "synthetic", "source": "16"}]})

    def part(n, value):
        k = 4
        return Samples(
            np.full((n, k), value, np.float32),
            np.zeros((2, n, k), np.float32),
            np.ones((2, n, k), bool),
            np.ones((2, n, k), np.float32),
            np.zeros(n, np.int32),
            np.ones(n, np.float32),
        )

    parts = [part(100, 1.0)] * 9 + [part(100, 2.0)]  # a long source (900 px) and a short one (100 px)
    fit = _fit_set(parts, ["long"] * 9 + ["short"], 200)
    assert len(fit.gt) == 200 and fit.ssd.shape == (2, 200, 4) and fit.steps.shape == (2, 200, 4)
    assert np.sum(fit.prior[:, 0] == 1.0) == 100 and np.sum(fit.prior[:, 0] == 2.0) == 100
