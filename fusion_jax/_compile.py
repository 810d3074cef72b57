"""``jit``: ``equinox.filter_jit`` for the core's entry points, without XLA:CPU's YNNPACK fusions.

XLA:CPU (jaxlib 0.10) hands reductions to experimental YNNPACK fusions, which keep the KDE's sums over
the 64 bins out of the loops that compute their terms: every term is written to memory and read back.
On the 2-core benchmark machine the depth extraction ran 1.4x slower with them (161-168 ms against
111-116 ms) and the paper's gradient descent 1.7-3.7x slower, with the slow case varying from process
to process. The option is passed per compilation, so it changes nothing outside the functions
decorated here; other backends, and XLA versions without the option, compile as usual.
"""

from __future__ import annotations

import functools
import warnings

import equinox as eqx
import jax

_NO_YNN_FUSIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def _compiler_options() -> dict[str, str] | None:
    if jax.default_backend() != "cpu":
        return None
    try:  # XLA versions before YNNPACK fusions reject the option: nothing to switch off there
        jax.jit(lambda x: x + 1, compiler_options=_NO_YNN_FUSIONS).lower(1.0).compile()
    except (RuntimeError, ValueError):
        return None
    return _NO_YNN_FUSIONS


def _inside_a_transformation(args, kwargs) -> bool:
    """Whether a JAX trace (an outer ``jit``, ``grad``, ``vmap``) is active, whatever the arguments are.

    Looking only at our own arguments is not enough: a user's ``jax.jit(lambda x: extract(state, ...))``
    may pass nothing but closed-over constants. JAX has no public "is a trace active" query; its own
    ``trace_state_clean`` (stable since jax 0.4.36) answers it. A JAX without it gets the tracer test on
    the arguments, which misses the closed-over case, and a warning that says so (``_warn_fallback``).
    """
    try:
        from jax._src import core as _core

        clean = _core.trace_state_clean
    except (ImportError, AttributeError):  # a JAX without it: fall back on the arguments, not silently
        _warn_fallback()
        return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((args, kwargs)))
    return not clean()


@functools.cache
def _warn_fallback() -> None:
    """Once per process: the tracer test is a weaker check than the one this JAX lacks."""
    warnings.warn(
        f"fusion_jax: jax {jax.__version__} has no jax._src.core.trace_state_clean; a fusion_jax function "
        "called inside jax.jit/grad/vmap with only closed-over arrays may compile with top-level options "
        "and fail",
        RuntimeWarning,
        stacklevel=4,
    )


def jit(fun):
    """``eqx.filter_jit(fun)``, compiled with the options above (chosen at the first call).

    JAX takes compiler options only for a top-level compilation: called inside another transformation
    (``jax.grad``, an outer ``jax.jit``, ``jax.vmap``), the function compiles as a plain ``filter_jit``.
    """
    plain = eqx.filter_jit(fun)

    @functools.cache
    def top_level():
        return eqx.filter_jit(fun, compiler_options=_compiler_options())

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        return (plain if _inside_a_transformation(args, kwargs) else top_level())(*args, **kwargs)

    return wrapper
