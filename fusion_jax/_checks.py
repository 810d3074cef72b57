"""Argument checks with one clear error: the argument's name, the shape or dtype it got and what it needs.

They run at trace time (shapes and dtypes are static); the finiteness check needs concrete values and is
skipped for tracers, so checked functions stay jit- and grad-friendly.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def check_array(
    x,
    name: str,
    *,
    shape: Sequence[int | None] | None = None,
    ndim: int | None = None,
    floating: bool = True,
    finite: bool = False,
):
    """Return ``x`` as a jax array after checking it; raise ValueError naming ``name`` otherwise."""
    if x is None:
        raise ValueError(f"{name}: got None, need an array")
    try:
        arr = jnp.asarray(x)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: cannot be read as an array ({e})") from None
    if floating and not jnp.issubdtype(arr.dtype, jnp.floating):
        raise ValueError(f"{name}: got dtype {arr.dtype}, need a floating dtype")
    if arr.size == 0:
        raise ValueError(f"{name}: got an empty array of shape {tuple(arr.shape)}")
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: got shape {tuple(arr.shape)}, need {ndim} dimensions")
    if shape is not None:
        want = tuple(shape)
        ok = arr.ndim == len(want) and all(w is None or w == g for w, g in zip(want, arr.shape, strict=False))
        if not ok:
            need = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
            raise ValueError(f"{name}: got shape {tuple(arr.shape)}, need {need}")
    if finite and not isinstance(arr, jax.core.Tracer):
        if not bool(np.all(np.isfinite(np.asarray(arr)))):
            raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    return arr
