"""Why an extraction stopped (``Extraction.result``, ``fj.stop_reason``), and _compile's fallback warning."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import fusion_jax as fj
from fusion_jax._solvers import ExtractionResult, _fixed_budget_result, _optimistix_result

CFG = fj.FusionConfig(width=8, height=6, num_bins=16)
K = fj.Intrinsics(8.0, 8.0, 3.5, 2.5)


@pytest.fixture(scope="module")
def volume():
    logits = np.random.default_rng(0).normal(size=(6, 8, 16)) * 3
    return np.asarray(jax.nn.softmax(logits, axis=-1), np.float32)


@pytest.mark.parametrize(
    "solver, reason",
    [
        (fj.StencilNewton(), "converged"),
        (fj.StencilNewton(max_steps=1), "step cap"),
        (fj.NoSolver(), "converged"),
        (fj.PaperGD(steps=2), "step cap"),
    ],
)
def test_stop_reason_of_each_solver(volume, solver, reason):
    e = fj.extract_depth(volume, K, CFG, regulariser=fj.TVRegulariser(), solver=solver)
    assert fj.stop_reason(e.result) == reason
    assert bool(e.converged) == (reason == "converged")


def test_a_fitted_budget_stop_is_the_rules_not_a_step_cap(volume):
    """StencilNewton(early_stop=True): reaching max_steps is the rule's stop ("budget"), not converged
    and not the step cap; one that converges before its budget says so; the evaluation counts a budget
    stop apart from the unconverged."""
    from eval.run import EvaluationResult

    reg = fj.TVRegulariser()
    capped = fj.extract_depth(volume, K, CFG, regulariser=reg, solver=fj.StencilNewton(max_steps=2))
    rule = fj.extract_depth(
        volume, K, CFG, regulariser=reg, solver=fj.StencilNewton(max_steps=2, early_stop=True)
    )
    assert fj.stop_reason(capped.result) == "step cap" and fj.stop_reason(rule.result) == "budget"
    assert not bool(rule.converged)
    np.testing.assert_array_equal(np.asarray(rule.depth), np.asarray(capped.depth))  # the same solve
    done = fj.extract_depth(volume, K, CFG, regulariser=reg, solver=fj.StencilNewton(early_stop=True))
    assert fj.stop_reason(done.result) == "converged" and bool(done.converged)

    class Keyframe:  # what EvaluationResult counts of a keyframe: its rows' solve records
        def __init__(self, **rows):
            self.solves = {("fusion", "fused"): rows}

    result = EvaluationResult(
        [
            Keyframe(converged=False, stop_reason="budget", stopped_by_rule=True),
            Keyframe(converged=False, stop_reason="step cap", stopped_by_rule=False),
            Keyframe(converged=True, stop_reason="converged", stopped_by_rule=False),
        ],
        frames=3,
        wall_time_s=0.0,
        prior="p",
    )
    assert result.unconverged() == {"fusion/fused": 1} and result.stopped_by_rule() == {"fusion/fused": 1}


def test_a_failing_line_search_is_not_a_step_cap():
    """A gradient pointing uphill: the backtracking search rejects every step until the budget runs out,
    which optimistix reports as the step cap; the extraction's result names the line search."""

    @jax.custom_jvp
    def f(y):
        return jnp.sum(y**2)

    @f.defjvp
    def f_jvp(primals, tangents):
        (y,), (t,) = primals, tangents
        return f(y), jnp.sum(-2 * y * t)  # the wrong sign

    bfgs = optx.BFGS(1e-6, 1e-6)
    sol = optx.minimise(lambda y, _: f(y), bfgs, jnp.ones(3), max_steps=15, throw=False)
    assert sol.result == optx.RESULTS.nonlinear_max_steps_reached
    assert fj.stop_reason(_optimistix_result(sol)) == "line search"
    ok = optx.minimise(lambda y, _: jnp.sum((y - 2) ** 4), bfgs, jnp.ones(3), max_steps=3, throw=False)
    assert fj.stop_reason(_optimistix_result(ok)) == "step cap"


def test_labels_of_every_cause():
    assert fj.stop_reason(_fixed_budget_result(jnp.asarray(False), jnp.asarray(jnp.nan))) == "divergence"
    assert fj.stop_reason(_fixed_budget_result(jnp.asarray(False), jnp.asarray(1.0))) == "step cap"
    assert fj.stop_reason(optx.RESULTS.nonlinear_divergence) == "divergence"
    assert fj.stop_reason(ExtractionResult.singular) == "linear solve"
    with pytest.raises(ValueError, match="not an optimistix result"):
        fj.stop_reason("converged")


def test_compile_warns_when_it_falls_back(monkeypatch):
    """Without JAX's trace_state_clean the weaker tracer test is used, with one warning saying so."""
    from jax._src import core

    from fusion_jax import _compile

    monkeypatch.delattr(core, "trace_state_clean")
    _compile._warn_fallback.cache_clear()
    with pytest.warns(RuntimeWarning, match="trace_state_clean"):
        assert _compile._inside_a_transformation((1.0,), {}) is False
    _compile._warn_fallback.cache_clear()
