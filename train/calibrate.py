"""`python -m train.calibrate CKPT`: post-training calibration of a prior network, on held-out data.

Two numbers the fusion needs and the training losses do not give:

1. ``boundary_logit_offset``: the class-balanced boundary loss trains an uncalibrated probability
   (its optimum is inflated by the class weights, so most pixels score above the regulariser's 0.4
   threshold). The offset c is chosen so that, on training frames, the fraction of pixels with
   sigmoid(logit + c) > 0.4 equals the fraction of ground-truth boundary pixels (a monotone,
   rank-preserving recalibration). ``PriorNetwork.predict`` adds it.
2. ``lambda_normal``: the paper's lambda = 1e7 is for SharpNet's normals; how much the normal term can be
   trusted depends on the normals' error. lambda is chosen from a grid by the L1-rel of fused volumes
   (prior x 5 reference frames, with the checkpoint's fitted likelihood calibration if it has one) on a
   held-out synthetic scene (seed ``TUNING_SEED``: neither a training
   seed nor the evaluation default). The evaluation uses it for the "Normals + Occlusions" rows.

Both are written into the checkpoint's metadata (atomically, same file or --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

import fusion_jax as fj
from fusion_jax.data import (
    DEFAULT_EVAL_SEED,
    DataError,
    boundaries_from_depth,
    load_sevenscenes,
    load_tum,
    write_synthetic_sequence,
)
from fusion_jax.network import CheckpointError, PriorNetwork, load_checkpoint, save_checkpoint

TUNING_SEED = 1000
LAMBDA_GRID = (0.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7)


def boundary_offset(network: PriorNetwork, frames) -> tuple[float, float]:
    """(offset, ground-truth boundary fraction) matching the predicted mask's size to the truth."""
    logits, truth = [], []
    for f in frames:
        logits.append(np.asarray(network.outputs(f.image[None])["boundary_logits"][0]).ravel())
        gt = f.boundaries if f.boundaries is not None else boundaries_from_depth(f.depth)
        truth.append(np.asarray(gt).ravel() > 0.5)
    logits, truth = np.concatenate(logits), np.concatenate(truth)
    fraction = float(truth.mean())
    cut = float(np.quantile(logits, 1.0 - fraction))
    return float(np.log(0.4 / 0.6) - cut), fraction


def tune_lambda(
    network: PriorNetwork, frames, config: fj.FusionConfig, calibration: fj.AbstractLikelihood
) -> dict[float, float]:
    """Mean L1-rel of the fused normals-regularised depth for each lambda (0: no regulariser), on volumes
    fused with ``calibration`` (the likelihood model ``make eval`` uses)."""
    from eval.metrics import depth_metrics

    scores: dict[float, list[float]] = {lam: [] for lam in LAMBDA_GRID}
    for start in range(0, len(frames) - 5, 6):
        kf = frames[start]
        prior = network.predict(kf.image, kf.intrinsics)
        state = fj.init_keyframe(kf.image, kf.world_from_camera, prior, config, calibration=calibration)
        for f in frames[start + 1 : start + 6]:
            state = fj.add_frame(state, f.image, f.world_from_camera, kf.intrinsics, config)
        for lam in LAMBDA_GRID:
            # lambda is an array leaf of the regulariser: the whole grid runs one compiled extraction.
            if lam > 0:
                reg, solver = fj.NormalRegulariser.from_prior(state.prior, weight=lam), fj.StencilNewton()
            else:
                reg, solver = fj.NoRegulariser(), fj.NoSolver()
            depth = fj.extract_depth(
                state.probabilities, kf.intrinsics, config, regulariser=reg, solver=solver
            ).depth
            scores[lam].append(depth_metrics(np.asarray(depth), kf.depth)["l1_rel"])
    return {lam: float(np.mean(v)) for lam, v in scores.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="write here instead of updating the checkpoint in place")
    p.add_argument(
        "--sevenscenes",
        default="../shared/data/7scenes/redkitchen_even500",
        help="real frames for the boundary offset ('' for synthetic frames only)",
    )
    p.add_argument("--tuning-frames", type=int, default=18)
    args = p.parse_args(argv)
    assert TUNING_SEED != DEFAULT_EVAL_SEED
    try:
        ckpt = load_checkpoint(args.checkpoint)
        network = PriorNetwork(ckpt)
        config = fj.FusionConfig()
        network.check_config(config)
        train_frames = []
        if args.sevenscenes:
            if not Path(args.sevenscenes).is_dir():  # never fall back to synthetic frames without a word
                raise DataError(
                    f"--sevenscenes {args.sevenscenes}: no such folder (the boundary offset is fitted on "
                    "its frames; --sevenscenes '' fits it on synthetic frames only)"
                )
            train_frames += load_sevenscenes(args.sevenscenes, config=config, stride=25).frames
        else:
            note = "python -m train.calibrate: note: the boundary offset is fitted on synthetic frames only"
            print(note, file=sys.stderr)
        synthetic = write_synthetic_sequence(Path("data") / "synthetic_calib_seed0001", seed=1, num_frames=10)
        train_frames += load_tum(synthetic, config=config).frames
        tuning = write_synthetic_sequence(
            Path("data") / f"synthetic_tune_seed{TUNING_SEED}",
            seed=TUNING_SEED,
            num_frames=args.tuning_frames,
        )
        tuning_frames = load_tum(tuning, config=config).frames
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate: error: {e}", file=sys.stderr)
        return 2
    offset, fraction = boundary_offset(network, train_frames)
    meta = dict(ckpt.metadata, boundary_logit_offset=offset)
    network = PriorNetwork(dataclasses.replace(ckpt, metadata=meta))
    # On the volumes `make eval` fuses: with the fitted likelihood calibration when the checkpoint has one
    # (run train.calibrate_fusion first, then this again), else the paper's model.
    calibration = network.likelihood
    scores = tune_lambda(network, tuning_frames, config, calibration)
    best = min(scores, key=scores.get)
    meta["lambda_normal"] = best
    meta["calibration"] = {
        "boundary_fraction_train": fraction,
        "boundary_frames": len(train_frames),
        "boundary_sources": ([args.sevenscenes] if args.sevenscenes else []) + ["synthetic seed 1"],
        "lambda_grid_l1_rel": {str(k): v for k, v in scores.items()},
        "tuning_scene": f"synthetic seed {TUNING_SEED}, {len(tuning_frames)} frames",
        "volumes": (
            "fused with the fitted calibration"
            if network.fusion_calibration
            else "fused with the paper's model"
        ),
    }
    out = save_checkpoint(args.out or args.checkpoint, jax.tree.map(np.asarray, ckpt.variables), meta)
    print(
        json.dumps(
            {
                "checkpoint": str(out),
                "boundary_logit_offset": offset,
                "lambda_normal": best,
                "lambda_grid_l1_rel": scores,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
