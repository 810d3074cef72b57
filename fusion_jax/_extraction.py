"""Depth extraction: ``extract_depth`` minimises c(d) = c_f(d) + lambda c_reg(d) over the depth map.

    c_f(d) = -sum_i log f_i(d_i)            (the KDE of each pixel's fused distribution)
    lambda c_reg(d)                          (an ``AbstractRegulariser``: ``_regularisers.py``)

from a start d_0 (``init``: the argmax or the expected depth of each ray) with an
``AbstractExtractionSolver`` (``_solvers.py``). The paper's system is the normal term with the prior's
normals and boundaries (``NormalRegulariser.from_prior``) and its rows are

    No Optimisation   NoRegulariser()         NoSolver()
    Smoothing only    NoRegulariser()         StencilNewton()
    TV                TVRegulariser()         StencilNewton()
    Normals           NormalRegulariser(...)  StencilNewton()   (the paper: PaperGD())
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_depths
from ._camera import Intrinsics, check_intrinsics
from ._checks import check_array
from ._compile import jit
from ._config import FusionConfig
from ._fusion import safe_log
from ._regularisers import AbstractRegulariser
from ._solvers import AbstractExtractionSolver, Extraction, ExtractionCost, StencilNewton

Init = Literal["argmax", "expected"]
INITS = ("argmax", "expected")
DEFAULT_SOLVER = StencilNewton()


def argmax_depth(probabilities: Float[ArrayLike, "H W K"], config: FusionConfig) -> Float[Array, "H W"]:
    """The depth of each ray's most probable bin."""
    return bin_depths(config)[jnp.argmax(probabilities, axis=-1)]


def expected_depth(probabilities: Float[ArrayLike, "H W K"], config: FusionConfig) -> Float[Array, "H W"]:
    """E[d] = sum_k p_k d_k (the paper's initialisation for the photometric-only volume)."""
    p = probabilities / jnp.sum(probabilities, axis=-1, keepdims=True)
    return jnp.sum(p * bin_depths(config), axis=-1)


def initial_depth(
    probabilities: Float[ArrayLike, "H W K"], config: FusionConfig, init: Init
) -> Float[Array, "H W"]:
    """The optimiser's starting point: ``argmax_depth`` or ``expected_depth``."""
    if init == "argmax":
        return argmax_depth(probabilities, config)
    if init == "expected":
        return expected_depth(probabilities, config)
    raise ValueError(f"init: got {init!r}, need one of {INITS}")


# The start in its own compilation, so that the solver's (seconds on XLA:CPU) is shared by both inits:
# ``python -m eval`` extracts the same kind of solve from the argmax and from the expected depth.
_initial_depth = jit(initial_depth)


def extraction_cost(
    probabilities: Float[ArrayLike, "H W K"],
    intrinsics: Intrinsics,
    config: FusionConfig,
    regulariser: AbstractRegulariser,
) -> ExtractionCost:
    """The cost c(d) ``extract_depth`` minimises for this volume, camera and regulariser (unchecked)."""
    h, w = config.shape
    rays = intrinsics.rays(h, w)
    return ExtractionCost(safe_log(probabilities, config), regulariser.prepare(rays), rays, config)


@jit
def _extract_depth(probabilities, depth0, intrinsics, config, regulariser, solver):
    cost = extraction_cost(probabilities, intrinsics, config, regulariser)
    # argmax is piecewise constant (zero derivative); the expected depth is smooth: NoSolver and the
    # unrolled PaperGD differentiate through it (see AbstractExtractionSolver.solve).
    return solver.solve(cost, depth0)


def extract_depth(
    probabilities: Float[ArrayLike, "H W K"],
    intrinsics: Intrinsics,
    config: FusionConfig,
    *,
    regulariser: AbstractRegulariser,
    solver: AbstractExtractionSolver = DEFAULT_SOLVER,
    init: Init = "argmax",
) -> Extraction:
    """The depth map of a probability volume: argmin_d c_f(d) + lambda c_reg(d) (module docstring).

    probabilities: (H, W, K) per-ray distributions over the config's bins (e.g. a keyframe's
    ``state.probabilities``); intrinsics: the keyframe camera's (the normal term needs its rays);
    regulariser: e.g. ``NormalRegulariser.from_prior(state.prior)``, ``TVRegulariser()``,
    ``NoRegulariser()``; solver: ``StencilNewton()`` (default), ``HierarchicalLBFGS()``, ``PaperGD()``,
    ``NoSolver()``; init: the start, ``"argmax"`` or ``"expected"``.

    Jit-compiled: once per config, solver setting and regulariser type; the regulariser's arrays
    and weight are traced (a sweep over lambda compiles once). Differentiable w.r.t. the volume, the
    regulariser's normals and weight and the intrinsics (see ``_solvers.py``).
    """
    if not isinstance(regulariser, AbstractRegulariser):
        raise ValueError(f"regulariser: need a fusion_jax.AbstractRegulariser, got {regulariser!r}")
    if not isinstance(solver, AbstractExtractionSolver):
        raise ValueError(f"solver: need a fusion_jax.AbstractExtractionSolver, got {solver!r}")
    if init not in INITS:
        raise ValueError(f"init: got {init!r}, need one of {INITS}")
    h, w = config.shape
    probabilities = check_array(probabilities, "probabilities", shape=(h, w, config.num_bins), finite=True)
    check_intrinsics(intrinsics)
    regulariser.check_shape((h, w))
    depth0 = _initial_depth(probabilities, config, init)
    return _extract_depth(probabilities, depth0, intrinsics, config, regulariser, solver)
