"""`python -m train.calibrate_scale CKPT`: fit the scale-adaptive prior (``fj.ScaleAdaptation``) on real
non-TUM data, and store it in the checkpoint's metadata (``scale_adaptation``).

The estimator (``fusion_jax/_scale.py``) has three values: sigma_0, the width of log s for a sequence's
first keyframe; sigma_d, how far log s drifts from one keyframe to the next; and eta, the effective number
of independent rays of a keyframe's evidence. They are fitted where the truth is known and TUM is not:
the calibration sources of ``train.calibrate_fusion`` (the HoloLens and 7-Scenes frames the network did
not train on and, with ``--unseen-network``, another checkpoint of the lineage on a whole scene it never
saw, as a user's scene is).

1. Each source is mapped as ``make eval`` maps it (the keyframe policy, the checkpoint's likelihood
   calibration, a provisional ``ScaleAdaptation()`` for the volumes' parallax weights). At the end of
   each keyframe its data term D(t) = mean over rays of log sum_k q_t(k) L(k) is tabulated on a dense
   grid of t = log s, with the oracle t* = log(median GT depth / median network expected depth) (ground
   truth is read here, to fit; the method never reads it).
2. The sequence filter of ``ScaleAdaptation`` is replayed on those tables for every (eta, sigma_d) of a
   grid: posterior_k(t) proportional to exp(eta D_k(t)) N(t; m_k, s_k^2), then m, s handed over with
   the drift. The score is the mean log predictive density of t* under each keyframe's posterior
   N(mean_k, std_k^2), each source counted once. sigma_0 is the root mean square of the sequences' mean
   t* over the unseen-scene sources (all sources when there are none): a new scene's scale error.

The tables depend on the provisional volumes only through the parallax weights rho and the keyframe
schedule (both computed from the volume), not on the fitted values.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax.data import DataError, atomic_file
from fusion_jax.network import CheckpointError, PriorNetwork, load_checkpoint, save_checkpoint

from .calibrate_fusion import load_sources

GRID = np.linspace(-np.log(4.0), np.log(4.0), 161)
ETAS = np.geomspace(1.0, 3000.0, 22)
DRIFTS = np.array([0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3])


def _data_term(probabilities, evidence, config, likelihood, stride: int) -> np.ndarray:
    """D(t) on GRID (mean over every ``stride``-th ray in each direction), prior term excluded."""
    p = jnp.asarray(probabilities)[::stride, ::stride]
    e = jnp.asarray(evidence)[::stride, ::stride]
    flat = fj.ScaleEstimate(0.0, 1e6)  # a flat prior: J is the data term alone (up to a constant)
    j = fj.scale_log_posterior(
        jnp.asarray(GRID), p, e, flat, config, likelihood=likelihood, evidence_weight=1.0
    )
    return np.asarray(j, np.float64)


def map_source(frames, network: PriorNetwork, likelihood, config, stride: int, log) -> list[dict]:
    """Map ``frames`` with the eval's keyframe policy; per finished keyframe: its D(t) table and t*."""
    provisional = fj.ScaleAdaptation()
    out = []
    state, kf = None, None

    def finish():
        if state is None or int(state.frames_fused) < 1:
            return
        gt = kf.depth
        net = np.asarray(fj.expected_depth(state.prior.probabilities, config))
        ok = (gt > 0) & np.isfinite(gt)
        if ok.sum() < 100:
            return
        oracle = float(np.log(np.median(gt[ok]) / np.median(net[ok])))
        p = state.prior.probabilities / jnp.sum(state.prior.probabilities, -1, keepdims=True)
        out.append(
            {
                "name": kf.name,
                "frames_fused": int(state.frames_fused),
                "oracle": oracle,
                "data": _data_term(p, state.evidence, config, likelihood, stride),
            }
        )

    for i, f in enumerate(frames):
        if state is not None and int(state.frames_fused) >= 1:
            fraction = fj.inlier_fraction(state, f.image, f.pose, f.intrinsics, config)
            if not fj.needs_new_keyframe(fraction, config):
                state = fj.add_frame(state, f.image, f.pose, f.intrinsics, config)
                continue
        elif state is not None:
            state = fj.add_frame(state, f.image, f.pose, f.intrinsics, config)
            continue
        finish()
        prior = network.predict(f.image, f.intrinsics)
        state = fj.init_keyframe(
            f.image,
            f.pose,
            prior,
            config,
            previous=state,
            intrinsics=f.intrinsics,
            calibration=likelihood,
            scale=provisional,
        )
        kf = f
        if i % 50 == 0:
            log(f"  frame {i}/{len(frames)} {time.strftime('%H:%M:%S')}")
    finish()
    return out


def replay(keyframes: list[dict], eta: float, sigma0: float, drift: float) -> list[tuple[float, float]]:
    """The ScaleAdaptation filter on the tabulated data terms: each keyframe's posterior (mean, std)."""
    m, s = 0.0, sigma0
    out = []
    spacing = GRID[1] - GRID[0]
    for k in keyframes:
        j = eta * k["data"] - 0.5 * np.square((GRID - m) / s)
        w = np.exp(j - j.max())
        w /= w.sum()
        mean = float(np.sum(w * GRID))
        std = float(np.sqrt(np.sum(w * np.square(GRID - mean)) + spacing**2 / 12))
        out.append((mean, std))
        m, s = mean, float(np.hypot(std, drift))
    return out


def score(sources: dict[str, list[dict]], eta: float, sigma0: float, drift: float) -> dict:
    """Mean log predictive density of t* (each source once), and the RMS error of the mean."""
    per = {}
    for name, kfs in sources.items():
        post = replay(kfs, eta, sigma0, drift)
        t = np.array([k["oracle"] for k in kfs])
        mean = np.array([p[0] for p in post])
        std = np.array([p[1] for p in post])
        lpd = -0.5 * np.square((t - mean) / std) - np.log(std) - 0.5 * np.log(2 * np.pi)
        per[name] = {
            "log_predictive": float(np.mean(lpd)),
            "rms_log_error": float(np.sqrt(np.mean(np.square(t - mean)))),
            "rms_log_error_unadapted": float(np.sqrt(np.mean(np.square(t)))),
            "z_rms": float(np.sqrt(np.mean(np.square((t - mean) / std)))),
            "keyframes": len(kfs),
        }
    return {
        "log_predictive": float(np.mean([v["log_predictive"] for v in per.values()])),
        "per_source": per,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.calibrate_scale", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="write here instead of updating the checkpoint in place")
    p.add_argument("--hololens", default="../shared/data/hololens/dvmvs_000")
    p.add_argument("--sevenscenes", default="../shared/data/7scenes/redkitchen_even500")
    p.add_argument("--unseen-network", action="append", default=[], metavar="CKPT")
    p.add_argument(
        "--stride", type=int, default=4, help="ray subsampling of the data term (as the estimator)"
    )
    p.add_argument("--report", default=None, help="also write the JSON report here")
    p.add_argument("--dry-run", action="store_true", help="fit and report, but do not write the checkpoint")
    args = p.parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        ckpt = load_checkpoint(args.checkpoint)
        network = PriorNetwork(ckpt)
        config = fj.FusionConfig()
        network.check_config(config)
        unseen = []
        for path in args.unseen_network:
            other = PriorNetwork(load_checkpoint(path))
            other.check_config(config)
            unseen.append((Path(path).name, other))
        sources = load_sources(args, config, network, unseen)
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate_scale: error: {e}", file=sys.stderr)
        return 2
    likelihood = network.likelihood  # the pipeline's calibration, whichever network gives the prior
    tables = {}
    for name, frames, net in sources:
        log(f"{name}: {len(frames)} frames")
        tables[name] = map_source(frames, net, likelihood, config, args.stride, log)
        t = [k["oracle"] for k in tables[name]]
        log(f"  {len(t)} keyframes, oracle scale {np.exp(np.mean(t)):.3f} (log std {np.std(t):.3f})")
    unseen_names = [n for n in tables if "unseen" in n] or list(tables)
    sigma0 = float(np.sqrt(np.mean([np.mean([k["oracle"] for k in tables[n]]) ** 2 for n in unseen_names])))
    sigma0 = max(sigma0, 0.05)
    grid = {(eta, d): score(tables, eta, sigma0, d) for eta in ETAS for d in DRIFTS}
    (eta, drift), best = max(grid.items(), key=lambda kv: kv[1]["log_predictive"])
    fitted = fj.ScaleAdaptation(prior_std=sigma0, drift_std=drift, evidence_weight=eta)
    fixed = score(tables, 1e-9, 1e-3, 1e-3)  # no adaptation: every posterior at t = 0
    log(f"fitted {fitted.to_dict()}: log predictive {best['log_predictive']:.3f}")
    for name, v in best["per_source"].items():
        log(
            f"  {name}: RMS log error {v['rms_log_error']:.3f} (unadapted {v['rms_log_error_unadapted']:.3f})"
        )
    from eval.provenance import command_line, provenance

    record = provenance(command_line("train.calibrate_scale", argv))
    report = {
        **record,
        "fitted": fitted.to_dict(),
        "score": best,
        "unadapted_score": fixed,
        "sigma0_from": unseen_names,
        "grid": [
            {"evidence_weight": float(e), "drift_std": float(d), "log_predictive": v["log_predictive"]}
            for (e, d), v in grid.items()
        ],
        "keyframes": {
            n: [
                {
                    "name": k["name"],
                    "oracle_log_scale": k["oracle"],
                    "frames_fused": k["frames_fused"],
                    "estimate": replay(kfs, eta, sigma0, drift)[i],
                }
                for i, k in enumerate(kfs)
            ]
            for n, kfs in tables.items()
        },
        "minutes": (time.perf_counter() - t0) / 60,
    }
    if args.report:
        with atomic_file(args.report) as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
    if not args.dry_run:
        meta = dict(ckpt.metadata)
        meta["scale_adaptation"] = {
            **fitted.to_dict(),
            "fit": {"sources": list(tables), "command": record["command"], "commit": record.get("commit")},
        }
        out = save_checkpoint(args.out or args.checkpoint, jax.tree.map(np.asarray, ckpt.variables), meta)
        log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
