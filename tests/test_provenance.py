"""Every results/*.json names its command, machine and code; the README refuses one that does not."""

import json
import math
import subprocess

import numpy as np
import pytest

from eval.bench import TARGETS, target_verdicts
from eval.probabilistic import average_probabilistic
from eval.provenance import ROOT, missing_provenance, provenance
from eval.readme import BEGIN, END, main, render
from eval.report import json_safe


def test_provenance_names_the_checkout_and_the_libraries():
    r = provenance("python -m eval.bench")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    assert r["commit"] == head.strip() and isinstance(r["dirty"], bool)
    assert r["machine"]["cpu"] and r["machine"]["cpu_count"] >= 1
    assert all(r["versions"][k] for k in ("jax", "equinox", "optimistix", "lineax"))
    assert missing_provenance(r) == []
    assert missing_provenance({k: v for k, v in r.items() if k != "commit"}) == ["commit"]
    assert missing_provenance(dict(r, dirty=None, commit="unknown")) == ["commit", "dirty"]


def _bench(**extra) -> dict:
    return {
        **provenance("python -m eval.bench"),
        "resolution": "8x6x4",
        "prior": "uniform",
        "extraction_ms": 1.0,
        "extraction_steps": 100,
        "extraction_stop": "step cap",
        **extra,
    }


def _readme(tmp_path):
    (tmp_path / "README.md").write_text(f"# x\n\n{BEGIN}\n{END}\n")
    return ["--readme", str(tmp_path / "README.md"), "--results", str(tmp_path / "results")]


def test_readme_refuses_a_record_without_provenance(tmp_path, capsys):
    (tmp_path / "results").mkdir()
    record = _bench()
    del record["commit"]
    (tmp_path / "results" / "bench_a.json").write_text(json.dumps(record))
    assert main(_readme(tmp_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "results/bench_a.json (no commit)" in err[0], err


def test_readme_shows_provenance_stop_reasons_and_targets(tmp_path):
    (tmp_path / "results").mkdir()
    r = _bench(photometric_vs_homography_sweep=0.3, extraction_calibrated_vs_gd100=0.1)
    r["targets"] = target_verdicts(r)
    assert r["targets"]["photometric_vs_homography_sweep"]["met"] is False
    assert r["targets"]["extraction_calibrated_vs_gd100"]["met"] is True
    (tmp_path / "results" / "bench_a.json").write_text(json.dumps(r))
    block = render(tmp_path / "results")
    assert f"commit {r['commit'][:10]}" in block and f"optimistix {r['versions']['optimistix']}" in block
    assert "| its steps | 100 (step cap) |" in block
    assert f"(target <= {TARGETS['photometric_vs_homography_sweep']:g}) | 0.300, **missed** |" in block
    assert "| 0.100, met |" in block


def test_metrics_json_writes_non_finite_as_null_and_keeps_strings():
    record = {"prior": "NaN-trained net", "l1": float("nan"), "x": np.float32(np.inf), "n": np.int64(3)}
    out = json_safe(record)
    assert out == {"prior": "NaN-trained net", "l1": None, "x": None, "n": 3}
    text = json.dumps(json_safe({"a": [np.array([1.0, np.nan])], "b": np.bool_(True)}), allow_nan=False)
    assert json.loads(text) == {"a": [[1.0, None]], "b": True}


def test_probabilistic_average_counts_the_maps_it_skips():
    out = average_probabilistic([{"nll": 1.0}, {"nll": float("nan")}, {"nll": 3.0}])
    assert out["nll"] == pytest.approx(2.0) and out["nonfinite_maps"] == {"nll": 1}
    assert average_probabilistic([{"nll": 1.0}])["nonfinite_maps"] == {}
    assert math.isnan(average_probabilistic([{"nll": float("inf")}])["nll"])
