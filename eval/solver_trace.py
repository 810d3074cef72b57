"""`python -m eval.solver_trace`: StencilNewton step by step on the bench volume, one line per step.

Prints the cost, the line search's step size, how many pixels the accepted step moved (by more than
0.1 mm and 1 mm), the largest and the RMS move, and whether optimistix's Cauchy test has stopped the
solve; at the end, where the pixels that still move are (the largest connected region, the share moving
away from the camera, their KDE curvature) and the cost of the paper's 100-step gradient descent.

The volume is the bench's (keyframe + 3 frames of the synthetic default) with the network prior and,
by default, the settings ``make eval`` uses with that network: its calibrated lambda_normal on volumes
fused with its likelihood calibration (``--paper`` for lambda 1e7 and the paper's likelihood).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import lineax as lx
import numpy as np

import fusion_jax as fj
from fusion_jax._fusion import safe_log
from fusion_jax.data import DEFAULT_EVAL_SEED, load_tum, write_synthetic_sequence

from .priors import NetworkPriorSource


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.solver_trace", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", default=None, help="prior network checkpoint (default: the shipped one)"
    )
    parser.add_argument("--steps", type=int, default=100, help="at most this many solver steps")
    parser.add_argument("--paper", action="store_true", help="lambda 1e7 and the paper's likelihood")
    args = parser.parse_args(argv)
    config = fj.FusionConfig()
    folder = write_synthetic_sequence(
        Path("data") / f"synthetic_seed{DEFAULT_EVAL_SEED}", seed=DEFAULT_EVAL_SEED, num_frames=40
    )
    frames = load_tum(folder, config=config, max_frames=4).frames
    kf, k = frames[0], frames[0].intrinsics
    source = NetworkPriorSource(config, args.checkpoint)
    cal = fj.PaperLikelihood() if args.paper else source.calibration
    lam = fj.NormalRegulariser.paper_weight
    if not args.paper and source.lambda_normal is not None:
        lam = source.lambda_normal
    state = fj.init_keyframe(kf.image, kf.pose, source(kf.image, k), config, calibration=cal)
    for f in frames[1:]:
        state = fj.add_frame(state, f.image, f.pose, k, config)
    print(f"lambda_normal = {lam:g}, likelihood: {'paper' if cal is None else 'calibrated'}")

    h, w = config.shape
    regulariser = fj.NormalRegulariser.from_prior(state.prior, weight=lam)
    rays = k.rays(h, w)
    cost = fj.ExtractionCost(safe_log(state.probabilities, config), regulariser.prepare(rays), rays, config)
    # The extraction's own optimistix solver (fj.StencilNewton().solve runs it to the end in one loop).
    solver = fj.StencilNewton().minimiser(cost)
    fn_args = cost
    tags = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})

    def fn(depth, c):
        return c(depth), None

    y = fj.argmax_depth(state.probabilities, config)
    f_struct = jax.eval_shape(lambda: fn(y, fn_args)[0])
    solver_state = solver.init(fn, y, fn_args, {}, f_struct, jax.eval_shape(lambda: None), tags)
    step = jax.jit(lambda y, s: solver.step(fn, y, fn_args, {}, s, tags)[:2])
    terminate = jax.jit(lambda y, s: solver.terminate(fn, y, fn_args, {}, s, tags)[0])
    print("step | cost | step size | moved > 0.1 mm | moved > 1 mm | max move (m) | rms move (m) | done")
    moved = np.zeros((h, w))
    for i in range(args.steps):
        y_new, solver_state = step(y, solver_state)
        moved = np.asarray(y_new - y)
        done = bool(terminate(y_new, solver_state))
        print(
            f"{i} | {float(solver_state.f_info.f):.6g} | {float(solver_state.search_state.step_size):.3g} | "
            f"{int((np.abs(moved) > 1e-4).sum())} | {int((np.abs(moved) > 1e-3).sum())} | "
            f"{np.abs(moved).max():.3g} | {np.sqrt(np.mean(moved**2)):.3g} | {done}"
        )
        y = y_new
        if done:
            break
    moving = np.abs(moved) > 1e-3
    if moving.any():
        import cv2

        count, labels = cv2.connectedComponents(moving.astype(np.uint8), connectivity=4)
        sizes = np.bincount(labels[moving])
        count -= 1  # label 0 is the background
        curvature = np.asarray(fj.kde_neg_log_pdf_curvature(cost.log_probabilities, y, config))[moving]
        curvature = curvature * config.kde_sigma**2
        print(
            f"still moving > 1 mm: {int(moving.sum())} pixels in {count} regions (largest {sizes.max()}), "
            f"{(moved[moving] > 0).mean():.0%} away from the camera; their KDE curvature x sigma^2 "
            f"(1: one Gaussian, < 0: between modes), 5/50/95 %: {np.percentile(curvature, [5, 50, 95])}"
        )
    gd, none = (
        fj.extract_depth(state.probabilities, k, config, regulariser=regulariser, solver=s)
        for s in (fj.PaperGD(), fj.NoSolver())
    )
    print(f"GD100 cost {float(gd.cost):.6g}; argmax cost {float(none.cost):.6g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
