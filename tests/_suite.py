"""Helpers for tests that run the CLIs in child processes (conftest.py has the suite's compiler settings)."""

import contextlib
import os
import signal

# XLA:CPU's elemental emitter instead of the MLIR fusion emitters: compiles small programs in about half
# the time (conftest.py sets it for the suite).
SUITE_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"


def suite_env(xla_flags: str = "", **extra: str) -> dict[str, str]:
    """The suite's environment for a child process, its ``XLA_FLAGS`` extended (not replaced) by
    ``xla_flags``."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags}".strip()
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


@contextlib.contextmanager
def optimised_compiler():
    """XLA's optimisation passes back on inside this block (the suite turns them off, conftest.py): for
    one compiled program run many times, where their compile time is repaid (a calibration fit's Adam
    step: 1 ms instead of 59 ms, for 4 s of compile instead of 1.5 s)."""
    import jax

    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", old)
