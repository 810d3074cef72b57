"""train.calibrate_pose: the parallax threshold of the pose refinement, and its record."""

import json
from pathlib import Path

import pytest

import fusion_jax as fj
from train.calibrate_pose import fit_threshold, main, summary

ROOT = Path(__file__).resolve().parents[1]


def _rows(pairs):
    return [{"parallax": p, "given": g, "refined": {"v": r}} for p, g, r in pairs]


def test_threshold_separates_where_refining_helps_from_where_it_hurts():
    rows = _rows([(0.005, 2.0, 1.0), (0.01, 1.5, 1.0), (0.02, 1.2, 1.1), (0.04, 1.0, 1.6), (0.08, 2.0, 3.0)])
    threshold, score = fit_threshold(rows, "v")
    assert 0.02 < threshold < 0.04
    assert score == pytest.approx((1.0 + 1.0 + 1.1 + 1.0 + 2.0) / 5)
    s = summary(rows, "v", threshold)
    assert s["refined_fraction"] == pytest.approx(0.6)
    assert s["mean_fitted"] == pytest.approx(score)
    assert s["worse_than_given_when_refined"] == 0


def test_never_and_always_are_candidates():
    helps = _rows([(0.01, 2.0, 1.0), (0.5, 2.0, 1.0)])
    hurts = _rows([(0.01, 1.0, 2.0), (0.5, 1.0, 2.0)])
    assert fit_threshold(helps, "v")[0] == float("inf")
    assert fit_threshold(hurts, "v")[0] == 0.0


def test_the_default_is_the_recorded_fit():
    record = json.loads((ROOT / "results" / "pose_calibration.json").read_text())
    default, fitted = fj.RotationRefinement(), record["fitted"]
    assert default.max_parallax == pytest.approx(fitted["max_parallax"], rel=1e-6)
    assert default.parallax_std == pytest.approx(fitted["parallax_std"], rel=1e-6)
    assert default.weights == fitted["weights"]
    assert default.rounds == fitted["rounds"]
    assert fitted["variant"] in record["variants"]
    assert record["command"].startswith("python -m train.calibrate_pose")
    assert "tum" not in " ".join(record["per_source"]).lower()


@pytest.mark.parametrize("argv", [["--every", "0"], ["--gaps", "1,x"], ["--gaps", "0"]])
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--every" in err or "--gaps" in err
