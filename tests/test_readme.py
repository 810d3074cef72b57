"""The README's library example runs as written and does what it says."""

import re
from pathlib import Path

import jax
import numpy as np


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
