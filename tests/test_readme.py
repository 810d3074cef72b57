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
