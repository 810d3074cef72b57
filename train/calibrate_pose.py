"""`python -m train.calibrate_pose`: fit the parallax below which a frame's rotation is refined (not on TUM).

``fj.RotationRefinement`` corrects a frame's rotation against its keyframe (``fusion_jax/_pose.py``).
Where the camera barely translates, a rotation error of a few tenths of a degree moves the warp as
much as the parallax does, and correcting it is what lets the cost volume see depth; where the
parallax is large, the error matters less and the alignment's own mistakes (occlusions, patches seen
at an angle, long epipolar segments) matter more. ``max_parallax`` is the parallax angle (baseline
over the network's typical depth, ``fusion_jax._pose.parallax_angle``) below which it refines.

For keyframe/frame pairs of the calibration sources (the held-out frames of HoloLens and 7-Scenes, as
``train.calibrate_fusion``; a TUM folder is refused), the score of a pose is the mean 3x3 patch SSD of
the two normalised images warped with the keyframe's ground-truth depth: the photometric consistency
of the pose, read from ground truth, on training data only. Each pair is scored at its given pose and
at the refined one; the fitted threshold minimises the mean score of "refine below the threshold,
keep the given pose above it" over all pairs. The report (``--report``) compares the alignment's
variants (``VARIANTS``: its weights, the network's distribution or the calibration's tempered prior; its
prior about the axis z x t; one or two rounds of its search), the lowest fitted score chosen, and gives
the scores per source; ``fj.RotationRefinement``'s default ``max_parallax`` is the fitted
value (a test checks they agree).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax._mapper import network_log
from fusion_jax._pose import parallax_angle
from fusion_jax.data import DataError, atomic_file
from fusion_jax.network import CheckpointError

from .calibrate_fusion import load_inputs


def pose_score(keyframe, frame, world_from_frame) -> float:
    """Mean 3x3 patch SSD over the keyframe pixels with ground-truth depth that land in the frame."""
    depth = jnp.asarray(keyframe.depth)
    reference_from_keyframe = fj.relative_pose(keyframe.pose, fj.as_pose(world_from_frame))
    ssd, ok = fj.patch_ssd(
        fj.normalise_image(keyframe.image),
        fj.normalise_image(frame.image),
        jnp.where(depth > 0, depth, 1.0),
        keyframe.intrinsics,
        reference_from_keyframe,
        frame.intrinsics,
    )
    m = ok & (depth > 0)
    return float(jnp.sum(jnp.where(m, ssd, 0.0)) / jnp.maximum(jnp.sum(m), 1))


# The alignment's variants compared (each with the search always run): its weights q (the network's own
# distribution, or the calibration's tempered prior), the prior width about the axis z x t (held
# tight, or as loose as about the other axes), and the search's grid rounds (two, or one: half the
# objective evaluations, 21 instead of 41, for a coarser minimum).
VARIANTS = {
    f"{weights} weights, {label}" + ("" if rounds == 2 else f", {rounds} round"): (weights, std, rounds)
    for weights in ("network", "prior")
    for label, std in (("held", 0.0003), ("free", 0.0175))
    for rounds in (2, 1)
}


def score_pairs(frames, network, likelihood, scale, config, every: int, gaps, log) -> list[dict]:
    """One row per (keyframe, keyframe + gap): its parallax angle, the score of the given pose and of
    each variant's refined pose."""
    refiners = {
        name: fj.RotationRefinement(
            max_parallax=float("inf"), parallax_std=std, weights=weights, rounds=rounds
        )
        for name, (weights, std, rounds) in VARIANTS.items()
    }
    rows = []
    for i in range(0, len(frames) - max(gaps), every):
        key = frames[i]
        prior = network.predict(key.image, key.intrinsics)
        state = fj.init_keyframe(key.image, key.pose, prior, config, calibration=likelihood, scale=scale)
        weights = network_log(state, config)  # what refine_pose's gate reads the depth from
        for g in gaps:
            f = frames[i + g]
            relative = fj.relative_pose(key.pose, f.pose)
            scores = {
                name: pose_score(
                    key, f, fj.refine_pose(state, f.image, f.pose, f.intrinsics, config, refinement=r)
                )
                for name, r in refiners.items()
            }
            rows.append(
                {
                    "keyframe": i,
                    "frame": i + g,
                    "parallax": float(parallax_angle(weights, relative, config)),
                    "given": pose_score(key, f, f.pose),
                    "refined": scores,
                }
            )
        log(f"  keyframe {i}: {len(rows)} pairs")
    return rows


def fit_threshold(rows: list[dict], variant: str) -> tuple[float, float]:
    """(threshold, mean score) of ``variant``: refine where parallax < threshold. Candidates: 0
    (never), +inf (always) and the midpoints between consecutive parallaxes; the lowest mean wins (the
    smaller threshold on a tie)."""
    par = np.array([r["parallax"] for r in rows])
    given = np.array([r["given"] for r in rows])
    refined = np.array([r["refined"][variant] for r in rows])
    order = np.sort(par)
    candidates = [0.0, *((order[1:] + order[:-1]) / 2), float("inf")]
    scores = [float(np.mean(np.where(par < c, refined, given))) for c in candidates]
    best = int(np.argmin(scores))
    return float(candidates[best]), scores[best]


def summary(rows, variant: str, threshold: float) -> dict:
    """Mean scores of the given poses, of ``variant`` always refined, and of the rule at ``threshold``."""
    par = np.array([r["parallax"] for r in rows])
    given = np.array([r["given"] for r in rows])
    refined = np.array([r["refined"][variant] for r in rows])
    use = par < threshold
    return {
        "pairs": len(rows),
        "mean_given": float(np.mean(given)),
        "mean_refined": float(np.mean(refined)),
        "mean_fitted": float(np.mean(np.where(use, refined, given))),
        "refined_fraction": float(np.mean(use)),
        "worse_than_given_when_refined": int(np.sum(use & (refined > 1.02 * given))),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.calibrate_pose", description=__doc__.splitlines()[0])
    p.add_argument(
        "checkpoint", nargs="?", default=None, help="network checkpoint (default: the shipped one)"
    )
    p.add_argument("--hololens", default="../shared/data/hololens/dvmvs_000")
    p.add_argument("--sevenscenes", default="../shared/data/7scenes/redkitchen_even500")
    p.add_argument("--unseen-network", action="append", default=[], metavar="CKPT")
    p.add_argument("--every", type=int, default=10, help="a keyframe every N frames (default 10)")
    p.add_argument("--gaps", default="1,2,3,5", help="frames after each keyframe to pair it with")
    p.add_argument("--report", default=None, help="write the JSON report here")
    args = p.parse_args(argv)
    try:
        gaps = [int(g) for g in args.gaps.split(",")]
    except ValueError:
        p.error(f"--gaps: need comma-separated positive integers, got {args.gaps!r}")
    if args.every < 1 or not gaps or min(gaps) < 1:
        p.error(f"--every and --gaps must be >= 1, got --every {args.every} --gaps {args.gaps}")
    if args.checkpoint is None:
        from fusion_jax.network import DEFAULT_CHECKPOINT

        args.checkpoint = str(DEFAULT_CHECKPOINT)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        _, network, config, sources = load_inputs(args)
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate_pose: error: {e}", file=sys.stderr)
        return 2
    from eval.provenance import command_line, provenance

    record = provenance(command_line("train.calibrate_pose", argv))
    per_source = {}
    for name, frames, net in sources:
        log(f"{name}: {len(frames)} frames")
        per_source[name] = score_pairs(
            frames, net, network.likelihood, network.scale_model, config, args.every, gaps, log
        )
    rows = [r for v in per_source.values() for r in v]
    if not rows:
        print("python -m train.calibrate_pose: error: no keyframe pairs in the sources", file=sys.stderr)
        return 2
    fits = {v: fit_threshold(rows, v) for v in VARIANTS}
    variant = min(fits, key=lambda v: fits[v][1])
    threshold = fits[variant][0]
    weights, std, rounds = VARIANTS[variant]
    report = {
        **record,
        "fitted": {
            "variant": variant,
            "weights": weights,
            "parallax_std": std,
            "rounds": rounds,
            "max_parallax": threshold,
        },
        "variants": {
            v: {"max_parallax": t, "mean_fitted": m, "overall": summary(rows, v, t)}
            for v, (t, m) in fits.items()
        },
        "every": args.every,
        "gaps": gaps,
        "overall": summary(rows, variant, threshold),
        "per_source": {n: summary(r, variant, threshold) for n, r in per_source.items()},
        "pairs": per_source,
        "minutes": (time.perf_counter() - t0) / 60,
    }
    for v, r in report["variants"].items():
        log(f"{v}: max_parallax {r['max_parallax']:.4g}: {json.dumps(r['overall'])}")
    log(f"fitted: {report['fitted']}")
    if args.report:
        with atomic_file(args.report) as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
