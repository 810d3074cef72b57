"""The README: its library example runs as written, and its results are generated, not typed."""

import re
from pathlib import Path

import jax
import numpy as np
import pytest


@pytest.mark.slow
def test_readme_library_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## Library example", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    depth = np.asarray(scope["depth"])
    assert depth.shape == (48, 64) and np.all(np.isfinite(depth))
    # 2 px of disparity at f = 54 px and a 0.1 m baseline: 2.7 m.
    assert abs(float(np.median(depth)) - 2.7) < 0.3
    g = float(jax.grad(scope["loss"])(-0.1))
    assert np.isfinite(g) and g != 0.0


def test_readme_results_are_generated_from_the_results_json():
    """The README's results block is exactly what eval.readme renders from results/*.json: a table typed
    or edited by hand (or a stale one after a new run) fails here."""
    from eval.readme import main

    assert main(["--check"]) == 0


def test_readme_generator_needs_its_markers(tmp_path, capsys):
    from eval.readme import main

    (tmp_path / "README.md").write_text("# no markers\n")
    (tmp_path / "results").mkdir()
    assert main(["--readme", str(tmp_path / "README.md"), "--results", str(tmp_path / "results")]) == 2
    assert "lacks the markers" in capsys.readouterr().err


def test_bench_median_column_judges_the_target_on_the_median():
    from eval.provenance import provenance
    from eval.readme import bench_section

    key = "photometric_vs_homography_sweep"  # target <= 0.25
    runs = [
        (f"bench_run{i}", {**provenance("python -m eval.bench"), key: v})
        for i, v in enumerate([0.2, 0.3, 0.4], start=1)
    ]
    for _, r in runs:
        r["targets"] = {key: {"max": 0.25, "value": r[key], "met": r[key] <= 0.25}}
    lines = bench_section(runs)
    header = next(line for line in lines if line.startswith("| measure"))
    assert header.endswith("| median |")
    row = next(line for line in lines if line.startswith("| photometric update / warpPerspective"))
    assert row.endswith("| 0.300, **missed** |")  # the median 0.3 misses, though run 1 met it
    assert "| 0.200, met |" in row
    two = next(line for line in bench_section(runs[:2]) if line.startswith("| measure"))
    assert "median" not in two
