"""The validation tests once more without the suite's runtime type checking, as users run the library.

Under jaxtyping + beartype (pyproject's addopts) a wrong argument type is refused by the type checker
before our own check runs, so those cases of ``test_core_validation.py`` would pass with our check
deleted; here only our one-line ValueErrors count (its ``refused`` fixture).
"""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_validation_uninstrumented(request):
    if not request.config.getoption("--jaxtyping-packages", default=None):
        pytest.skip("this run is itself uninstrumented: test_core_validation.py ran as it is")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "tests/test_core_validation.py", "-o", "addopts=", "-p", "no:xdist"]
        + ["-p", "no:cacheprovider", "-p", "no:dash", "-p", "no:typeguard", "-q"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "failed" not in r.stdout
