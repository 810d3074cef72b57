"""python -m eval.scale_diagnostic: its figures on tables whose answer is known; the command end to end."""

import json

import numpy as np
import pytest

import fusion_jax as fj
from eval.scale_diagnostic import diagnose, main
from fusion_jax.data import write_synthetic_sequence
from train.calibrate_scale import GRID

CFG = fj.FusionConfig()
SHIFT = 6  # bins: the truth lies this far beyond the network's peak


def _table(rng, rays: int = 200) -> dict:
    """One keyframe: the network peaked at bin i per ray, the truth at bin i + SHIFT, and the untempered
    evidence peaked at the truth's bin (the volume's evidence flat)."""
    k = CFG.num_bins
    depths = np.asarray(fj.bin_depths(CFG))
    peak = rng.integers(10, k - 10 - SHIFT, size=rays)
    bins = np.arange(k)
    p = np.exp(-0.5 * np.square((bins[None] - peak[:, None]) / 0.7))
    p /= p.sum(-1, keepdims=True)
    truth = peak + SHIFT
    raw = -2.0 * np.square(bins[None] - truth[:, None]).astype(np.float64)
    expected = (p * depths).sum(-1)
    gt = depths[truth]
    return {
        "name": "k",
        "frames_fused": 3,
        "oracle": float(np.log(np.median(gt) / np.median(expected))),
        "p": p.astype(np.float32),
        "evidence": np.zeros_like(p, np.float32),
        "raw": raw.astype(np.float32),
        "gt": gt.astype(np.float32),
    }


def test_diagnose_reads_the_scale_the_tables_were_built_with():
    rng = np.random.default_rng(0)
    kfs = [_table(rng) for _ in range(3)]
    scale = fj.ScaleAdaptation(prior_std=0.3, keyframe_std=0.1, evidence_weight=50.0, evidence="paper")
    r = diagnose(kfs, scale, fj.PaperLikelihood(), CFG, "known")
    oracle = np.array([k["oracle"] for k in kfs])
    delta = float(np.log(fj.bin_depths(CFG)[1] / fj.bin_depths(CFG)[0]))
    np.testing.assert_allclose(oracle, SHIFT * delta, atol=0.02)
    # The untempered evidence names the truth's bin: alone it finds t* to a grid step, and the shipped
    # filter moves from 0 toward it; the flat volume evidence says nothing (its maximum is arbitrary).
    assert r["evidence_alone"]["paper"]["rms_log_error"] < (GRID[1] - GRID[0]) + 0.02
    assert r["shipped"]["rms_log_error"] < r["shipped"]["rms_log_error_unadapted"]
    per = r["per_keyframe"]
    assert len(per) == 3 and all(p["evidence_alone_paper"] in GRID for p in per)
    rms = np.sqrt(np.mean([(p["shipped_estimate"][0] - p["oracle_log_scale"]) ** 2 for p in per]))
    assert rms == pytest.approx(r["shipped"]["rms_log_error"], rel=1e-6)
    # Every ray is confident and right; the truth's bin ranks first.
    ph = r["photometric"]
    assert ph["confident_share"] == pytest.approx(1.0)
    assert abs(ph["confident_median_log_error"]) < 1e-6 and ph["gt_bin_rank_median"] == 0.0
    # At the oracle scale the prior's expected depth is (nearly) the truth: far below the unscaled.
    c = r["ceiling"]
    assert c["keyframe_oracle"]["network"]["l1_rel"] < 0.05 < c["unscaled"]["network"]["l1_rel"]
    assert c["sequence_oracle"]["network"]["l1_rel"] < 0.05


def test_command_end_to_end_and_bad_input(tmp_path, capsys):
    folder = write_synthetic_sequence(tmp_path / "scene", seed=3, num_frames=4, width=256, height=192)
    out = tmp_path / "diag.json"
    assert main([str(folder), "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["frames"] == 4 and r["keyframes"] == len(r["per_keyframe"]) >= 1
    assert r["command"].startswith("python -m eval.scale_diagnostic") and r["machine"]["cpu"]
    for key in ("unscaled", "shipped", "sequence_oracle", "keyframe_oracle"):
        assert np.isfinite(r["ceiling"][key]["network"]["l1_rel"])
    capsys.readouterr()
    assert main([str(tmp_path / "missing"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0] and "does not exist" in err[0]
    assert main([str(folder), "--frames", "1", "--out", str(out)]) == 2
    assert "--frames must be at least 2, got 1" in capsys.readouterr().err
