import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _suite import SUITE_XLA_FLAG, suite_env  # noqa: E402

# The real data: ../shared/data beside the repository, or FUSION_SHARED_DATA (.ci/run sets it when it
# runs the suite in a fresh clone elsewhere). A fresh user machine has neither: those tests skip.
SHARED_DATA = Path(
    os.environ.get("FUSION_SHARED_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data"
)

# The suite is bound by XLA compilation (one optimistix program per solver x regulariser x
# transformation, most on 8x6 images), not by running what it compiles. So, for the suite only:
# - one persistent compilation cache for the whole run, shared by the xdist workers and the CLI
#   subprocesses (which compile the same programs again), created empty and removed at the end, so
#   nothing outside the repository and ../shared is read;
# - XLA's optimisation passes off (JAX's own `jax_disable_most_optimizations`) and XLA:CPU's older
#   elemental code generator instead of its MLIR fusion emitters (`SUITE_XLA_FLAG`): both change speed
#   and float rounding, not what a program computes. test_core_solver.py alone compiled some 1200 small
#   programs (each eager jnp call on a new shape is one): the flag cut the cost of each from about 50 to
#   28 ms on a 2-core AMD EPYC. The CLI subprocesses inherit both (tests/_suite.py suite_env); the
#   calibration fits turn the optimisations back on around one program run many times
#   (`optimised_compiler`).
# - no Python frames in the compiled programs' source locations (`JAX_TRACEBACK_IN_LOCATIONS_LIMIT=0`,
#   default 100; debug metadata only, never what a program computes): lowering turns each equation's
#   traceback into a location, and a test's stack is deep (pytest's frames, and under the suite's type
#   checking a wrapper per call). test_core_gradients.py took 76 s instead of 89-95 s with it (2-core
#   AMD EPYC, one process).
# A variable already set by whoever runs pytest wins (the XLA flag is added to XLA_FLAGS).
_SUITE_ENV = {
    "JAX_DISABLE_MOST_OPTIMIZATIONS": "1",
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_TRACEBACK_IN_LOCATIONS_LIMIT": "0",
}


def pytest_configure(config):
    if hasattr(config, "workerinput"):  # an xdist worker: it inherited the controller's environment
        return
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        cache = tempfile.mkdtemp(prefix="fusion_jax_suite_xla_")
        config._fusion_jax_cache = cache
        os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
    for key, value in _SUITE_ENV.items():
        os.environ.setdefault(key, value)
    # The workers and the CLI subprocesses (some 25 Python processes) write bytecode caches into the
    # clone, as Python does by default: with PYTHONDONTWRITEBYTECODE set, each of them compiled the
    # package's sources again (about 0.5 s of a 4 s import of fusion_jax, eval and train).
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    # The flag is added to XLA_FLAGS (suite_env), unless whoever runs pytest set a value of it.
    if SUITE_XLA_FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = suite_env(SUITE_XLA_FLAG)["XLA_FLAGS"]
    # jax may already be imported (a plugin): its config reads the environment only once.
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
    jax.config.update(
        "jax_disable_most_optimizations", os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] not in ("", "0")
    )
    jax.config.update("jax_traceback_in_locations_limit", int(os.environ["JAX_TRACEBACK_IN_LOCATIONS_LIMIT"]))


def pytest_collection_modifyitems(config, items):
    """The tests marked slow first (a stable sort: the rest keep their order). xdist hands tests out in
    this order as workers free up, so the longest start at once instead of leaving one worker running
    them alone at the end of the run."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_unconfigure(config):
    cache = getattr(config, "_fusion_jax_cache", None)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)


@pytest.fixture
def shared_data():
    """../shared/data, or a skip with the reason when this machine has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} absent")
    return SHARED_DATA
