"""Argument checks with one clear error: the argument's name, the shape or dtype it got and what it needs.

They run at trace time (shapes and dtypes are static); the value checks (finite, rigid, positive) need
concrete values and are skipped for tracers, so checked functions stay jit-, grad- and vmap-friendly:
called eagerly (the usual entry), a bad value is one ``ValueError`` naming the argument; under a
transformation the core's numerics keep volumes free of NaN (see ``normalise_image`` and ``fuse``).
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


def is_concrete(x) -> bool:
    """True when every leaf of ``x`` holds a value (no tracer): value checks can run."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


# Tolerances for "rigid": a float32 rotation is orthonormal to ~1e-6; 1e-3 admits poses written with
# 4-6 decimals (TUM files) and refuses anything with a scale or shear (a 0.1 % scale error is 1e-3).
RIGID_ATOL = 1e-3


def check_rigid(matrix: np.ndarray, name: str) -> None:
    """A 4x4 rigid transform: R^T R = I and det R = 1 (to RIGID_ATOL), last row 0 0 0 1, finite."""
    m = np.asarray(matrix, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    r = m[:3, :3]
    err = float(np.max(np.abs(r.T @ r - np.eye(3))))
    det = float(np.linalg.det(r))
    if err > RIGID_ATOL or abs(det - 1.0) > RIGID_ATOL:
        raise ValueError(
            f"{name} is not rigid (max |R^T R - I| = {err:.3g}, det R = {det:.4g}; need a rotation: "
            "orthonormal with det 1)"
        )
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_ATOL):
        raise ValueError(f"{name}'s last row must be 0 0 0 1, got {np.array2string(m[3], precision=4)}")


def check_unit_quaternion(q: np.ndarray, name: str, atol: float = RIGID_ATOL) -> None:
    """A quaternion of norm 1 (to ``atol``): one far from it is not a rotation, normalising it would
    turn noise into a rotation (a norm-1e-8 quaternion becomes an arbitrary, often 180-degree, turn)."""
    q = np.asarray(q, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: contains non-finite values (NaN or inf)")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > atol:
        raise ValueError(f"{name}: quaternion norm is {norm:.6g}, need 1 (within {atol:g})")


def check_weight(value, name: str, *, positive: bool = False) -> None:
    """A finite number >= 0 (> 0 with ``positive``); bools are not weights."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name}: must be a number, got {value!r}")
    ok = np.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValueError(f"{name}: must be finite and {'> 0' if positive else '>= 0'}, got {value!r}")


def as_weight(value, name: str):
    """A weight as a float scalar array: a pytree leaf, so a jitted function traces it (a sweep over its
    values compiles once). A concrete value must be a finite number >= 0 (``check_weight``); a traced
    one (a weight built inside ``jit`` or ``vmap``) cannot be checked and is taken as it is."""
    if isinstance(value, jax.core.Tracer):
        return value
    if isinstance(value, jax.Array | np.ndarray):
        if value.shape != () or not np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_:
            raise ValueError(f"{name}: must be a number, got an array of shape {value.shape} ({value.dtype})")
        value = value.item()
    check_weight(value, name)
    return jnp.asarray(value, jnp.result_type(float))


def check_count(value, name: str) -> None:
    """An int >= 0 (a step budget); bools and floats are not counts."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}: must be an int, got {value!r}")
    if value < 0:
        raise ValueError(f"{name}: must be >= 0, got {value!r}")
