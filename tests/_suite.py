"""Helpers for tests that run the CLIs as users do (see conftest.py for the suite's compiler settings)."""

import contextlib
import os
import signal


def user_env(**extra: str) -> dict[str, str]:
    """The environment for an end-to-end CLI run: the suite's, with the compiler as users have it."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_MOST_OPTIMIZATIONS"}
    env.update(extra)
    return env


@contextlib.contextmanager
def sigint_for_children():
    """Start, inside this block, children that a test interrupts with SIGINT: Python's own handler is
    set meanwhile, and exec resets a handled signal to its default, so the child Python installs its
    KeyboardInterrupt handler. A suite started in the background of a shell without job control
    inherits SIGINT *ignored*, which exec keeps: such a child would never see the interrupt. (A
    ``preexec_fn`` would do the same in the child, but runs Python after fork in JAX's threaded process.)"""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
