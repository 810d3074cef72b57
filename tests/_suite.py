"""Helpers for tests that run the CLIs as users do (see conftest.py for the suite's compiler settings)."""

import os


def user_env(**extra: str) -> dict[str, str]:
    """The environment for an end-to-end CLI run: the suite's, with the compiler as users have it."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_MOST_OPTIMIZATIONS"}
    env.update(extra)
    return env
