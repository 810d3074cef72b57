"""train.calibrate_extraction: every budget from one loop, the rule's selection, and its metadata."""

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from _networks import tiny_checkpoint
from _scenes import Plane, look_pose

import fusion_jax as fj
from fusion_jax.network import PriorNetwork, load_checkpoint
from train.calibrate_extraction import (
    Volume,
    candidates,
    rule_solver,
    score_grid,
    select,
    store_rule,
)

CFG = fj.FusionConfig(width=32, height=24, num_bins=16)
K = fj.Intrinsics(28.0, 28.0, 15.5, 11.5)


def _volume(seed: int, source: str) -> Volume:
    """A textured plane fused from a uniform prior with 2 frames, and its exact depth."""
    plane = Plane([0.2, -0.1, -1.0], -2.5, seed=seed)
    poses = [look_pose([0.0, 0.0, 0.0]), look_pose([0.12, 0.0, 0.0]), look_pose([-0.1, 0.06, 0.0])]
    rendered = [plane.render(p, K, CFG.height, CFG.width) for p in poses]
    image, depth, normals = rendered[0]
    uniform = fj.uniform_prior(CFG).probabilities
    prior = fj.Prior(uniform, jnp.asarray(normals), jnp.zeros(CFG.shape))
    state = fj.init_keyframe(image, poses[0], prior, CFG)
    for (img, _, _), pose in zip(rendered[1:], poses[1:], strict=True):
        state = fj.add_frame(state, img, pose, K, CFG)
    return Volume(source, f"kf{seed}", np.asarray(state.probabilities), state.prior, K, depth, seed % 2 == 1)


@pytest.fixture(scope="module")
def volumes():
    return [_volume(0, "a"), _volume(1, "a"), _volume(2, "b")]


def test_iterates_are_the_solves_of_each_budget(volumes):
    """StencilNewton.iterates: the iterate after b steps of one loop is what a solve with max_steps = b
    returns (steps and convergence too), for a budget it reaches and one beyond convergence."""
    v = volumes[0]
    reg = fj.NormalRegulariser.from_prior(v.prior, weight=10.0)
    cost = fj.extraction_cost(v.probabilities, K, CFG, reg)
    budgets = (1, 3, 400)
    depths, steps, converged = fj.StencilNewton().iterates(
        cost, fj.argmax_depth(v.probabilities, CFG), budgets
    )
    for i, b in enumerate(budgets):
        e = fj.extract_depth(v.probabilities, K, CFG, regulariser=reg, solver=fj.StencilNewton(max_steps=b))
        np.testing.assert_allclose(np.asarray(depths[i]), np.asarray(e.depth), atol=2e-3)
        assert abs(int(steps[i]) - int(e.steps)) <= (1 if b == 400 else 0)  # float32 at the last step
        assert bool(converged[i]) == bool(e.converged) == (b == 400)
    with pytest.raises(ValueError, match="budgets"):
        fj.StencilNewton().iterates(cost, depths[0], ())


def test_the_fit_picks_the_best_eligible_rule_and_the_cheaper_of_a_tie(volumes):
    grid = score_grid(volumes, CFG, (10.0, 1e4), (1, 4, 1000))
    rows = candidates(grid, volumes)
    assert len(rows) == 6 and len(grid["argmax"]) == 3
    assert all(r["all_converged"] for r in rows if r["max_steps"] == 1000)
    # A solve to convergence out-minimises 100 steps of gradient descent.
    assert all(r["below_gd100"] for r in rows if r["max_steps"] == 1000)
    chosen = select(rows, tie=0.0)
    eligible = [r for r in rows if r["below_gd100"]]
    assert chosen["l1_rel"] == min(r["l1_rel"] for r in eligible)
    # Each source counts once: source "a" (two volumes) and "b" (one).
    r = rows[0]
    lam, b = r["lambda_normal"], r["max_steps"]
    per = grid["lambdas"][lam]["budgets"][b]["l1_rel"]
    assert r["l1_rel"] == pytest.approx(0.5 * (np.mean(per[:2]) + per[2]))
    assert r["l1_rel_tail"] == pytest.approx(per[1])  # the tail: kf1 of source "a" alone

    def row(l1, steps, eligible=True):
        return {"l1_rel": l1, "mean_steps": steps, "below_gd100": eligible, "max_steps": int(steps)}

    made = [row(0.100, 50), row(0.1015, 8), row(0.090, 4, eligible=False)]
    assert select(made, tie=0.002)["mean_steps"] == 8  # within the tie: the cheaper
    assert select(made, tie=0.001)["mean_steps"] == 50  # outside it: the better
    with pytest.raises(ValueError, match="GD100"):
        select([row(0.1, 4, eligible=False)])
    assert rule_solver(row(0.1, 8)).early_stop and not rule_solver(row(0.1, 1000)).early_stop
    assert {rule_solver(row(0.1, b), cg_steps=2).cg_steps for b in (8, 1000)} == {2}


def test_the_rule_round_trips_through_the_checkpoint(tmp_path):
    """store_rule writes extraction + lambda_normal beside the rest of the metadata; PriorNetwork reads
    the solver back; a rule fitted at another lambda than the checkpoint's does not apply."""
    path = tiny_checkpoint(tmp_path / "c.msgpack", lambda_normal=100.0, scale_adaptation={"prior_std": 0.3})
    plain = PriorNetwork.from_checkpoint(path)
    assert dataclasses.asdict(plain.extraction_solver) == dataclasses.asdict(fj.StencilNewton())
    rule = fj.StencilNewton(max_steps=8, cg_steps=3, early_stop=True)
    store_rule(path, load_checkpoint(path), 10.0, rule, {"l1_rel": 0.1})
    net = PriorNetwork.from_checkpoint(path)
    assert net.lambda_normal == 10.0 and net.metadata["scale_adaptation"] == {"prior_std": 0.3}
    assert net.metadata["extraction"]["fit"] == {"l1_rel": 0.1}
    assert dataclasses.asdict(net.extraction_solver) == dataclasses.asdict(rule)
    stale = PriorNetwork(
        dataclasses.replace(load_checkpoint(path), metadata=net.metadata | {"lambda_normal": 30.0})
    )
    with pytest.warns(RuntimeWarning, match="fitted at lambda_normal = 10"):
        assert not stale.extraction_solver.early_stop
    broken = PriorNetwork(
        dataclasses.replace(load_checkpoint(path), metadata=net.metadata | {"extraction": {"max_steps": 8}})
    )
    with warnings.catch_warnings(), pytest.raises(ValueError, match="extraction"):
        warnings.simplefilter("error")
        _ = broken.extraction_solver
