"""A persistent XLA compilation cache for the command-line tools, in the user's cache folder.

A run of ``python -m eval`` compiles about 150 programs (about 30 s of a 40-frame run on the 2-core
CPU), and without a cache every run pays them again. The commands (``fusion-jax``, ``python -m eval``,
``python -m eval.bench``, ``python -m train``) call ``enable_persistent_cache()`` first; the library
itself never changes JAX's global configuration (code that imports ``fusion_jax`` keeps its own).

    FUSION_JAX_CACHE=0           no persistent cache
    FUSION_JAX_CACHE_DIR=PATH    the cache folder (default $XDG_CACHE_HOME/fusion_jax/xla, else
                                 ~/.cache/fusion_jax/xla)
    JAX_COMPILATION_CACHE_DIR    JAX's own setting wins when set (the test suite sets a per-run cache)
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def cache_dir() -> Path | None:
    """The folder ``enable_persistent_cache`` uses, or None when it is turned off."""
    if os.environ.get("FUSION_JAX_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    explicit = os.environ.get("FUSION_JAX_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fusion_jax" / "xla"


def enable_persistent_cache() -> Path | None:
    """Point JAX's persistent compilation cache at ``cache_dir()`` (created 0755) and return it; None
    when it is off or JAX_COMPILATION_CACHE_DIR already chose one. A folder that cannot be created is
    one line on stderr, and the run goes on without a cache."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o755)
    except OSError as e:
        print(
            f"warning: no compilation cache ({path}: {e.strerror}); set FUSION_JAX_CACHE_DIR", file=sys.stderr
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Cache every program (JAX's default skips those under 1 s, most of ours). Even the ones that compile
    # in under 0.1 s pay off: a synthetic `python -m eval` has about 140 of them, which took 3.0 s to
    # compile and 0.2 s to read back, so a warm run took 21.4-22.8 s instead of 23.4-24.7 s with a 0.1 s
    # threshold (scratch timing at c467a87, 2 warm runs each), for 0.5 MB more cache.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
