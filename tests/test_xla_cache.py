"""The commands' persistent compilation cache: in the user's cache folder, movable, and off on request."""

import os
import subprocess
import sys
from pathlib import Path

from fusion_jax.data._xla_cache import cache_dir

# A process that enables the cache as the commands do and compiles one program.
_PROGRAM = """
from fusion_jax.data._xla_cache import enable_persistent_cache
import jax, jax.numpy as jnp
print(enable_persistent_cache())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
print(float(jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)(jnp.ones((64, 64))).sum()))
"""


def _run(env_overrides: dict, tmp_path: Path) -> subprocess.CompletedProcess:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "FUSION_JAX_CACHE"))
    }
    env.update(HOME=str(tmp_path / "home"), **env_overrides)
    return subprocess.run(
        [sys.executable, "-c", _PROGRAM], env=env, capture_output=True, text=True, timeout=120, check=True
    )


def test_cache_is_in_the_user_cache_folder_and_filled(tmp_path):
    xdg = tmp_path / "xdg"
    out = _run({"XDG_CACHE_HOME": str(xdg)}, tmp_path)
    folder = xdg / "fusion_jax" / "xla"
    assert out.stdout.splitlines()[0] == str(folder)
    assert folder.is_dir() and any(folder.iterdir())  # the compiled program was written there


def test_cache_moves_and_turns_off(tmp_path, monkeypatch):
    moved = tmp_path / "elsewhere"
    _run({"FUSION_JAX_CACHE_DIR": str(moved)}, tmp_path)
    assert moved.is_dir() and any(moved.iterdir())
    off = _run({"FUSION_JAX_CACHE": "0", "XDG_CACHE_HOME": str(tmp_path / "x")}, tmp_path)
    assert off.stdout.splitlines()[0] == "None" and not (tmp_path / "x").exists()
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.delenv("FUSION_JAX_CACHE_DIR", raising=False)
    monkeypatch.delenv("FUSION_JAX_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "h"))
    assert cache_dir() == tmp_path / "h" / ".cache" / "fusion_jax" / "xla"
