"""`python -m train.calibrate_scale CKPT`: fit the scale-adaptive prior (``fj.ScaleAdaptation``) on real
non-TUM data, and store it in the checkpoint's metadata (``scale_adaptation``).

The estimator (``fusion_jax/_scale.py``) has three values: sigma_0, the spread of a sequence's scale c
(log s) before any keyframe; sigma_u, how far a keyframe's own t = c + u strays from the sequence's c
(the network's error differs from view to view); and eta, the effective number of independent rays of a
keyframe's evidence. They are fitted where the truth is known and TUM is not: the calibration sources of
``train.calibrate_fusion`` (the HoloLens and 7-Scenes frames the network did not train on and, with
``--unseen-network``, another checkpoint of the lineage on a whole scene it never saw, as a user's scene
is).

1. Each source is mapped as ``make eval`` maps it (the keyframe policy, each frame's pose refined
   against its keyframe with ``fj.refine_pose``, the checkpoint's likelihood calibration, a provisional
   ``ScaleAdaptation()`` for the volumes' parallax weights). At the end of each keyframe its network
   distribution and its fused evidence under both of the estimator's evidence models (the
   calibration's, which the volume fuses, and the paper's untempered -SSD / T of every frame:
   ``ScaleAdaptation.evidence``) are kept at the rays the estimator samples (every ``--stride``-th in
   each direction; ``--cache`` stores them for a rerun), with the oracle
   t* = log(median GT depth / median network expected depth) (ground truth is read here, to fit; the
   method never reads it).
2. Each keyframe's data term D(t) = mean over rays of log sum_k q_t(k) L(k) is tabulated on a dense grid
   of t = log s, with q_t the network's own distribution (what ``ScaleAdaptation`` uses) and, for
   comparison, the calibration's tempered prior.
3. The sequence filter of ``ScaleAdaptation`` is replayed on those tables for every (eta, sigma_u) of a
   grid: posterior_k(t) proportional to exp(eta D_k(t)) N(t; c_k, var_k + sigma_u^2), then the
   sequence's belief (c, var) updated with the keyframe's evidence alone (``replay``).
   The score is the mean log predictive density of t* under each keyframe's posterior
   N(mean_k, std_k^2), each source counted once. Both evidence models are fitted; the better scored
   is stored (with q the network's own distribution). sigma_0 is the root mean square of the sequences' mean
   t* over the unseen-scene sources (all sources when there are none): a new scene's scale error.

The tables depend on the provisional volumes only through the parallax weights rho and the keyframe
schedule (both computed from the volume), not on the fitted values.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax.data import DataError, atomic_file
from fusion_jax.network import CheckpointError, PriorNetwork, save_checkpoint

from .calibrate_fusion import current_metadata, load_inputs

GRID = np.linspace(-np.log(4.0), np.log(4.0), 161)
ETAS = np.geomspace(1.0, 3000.0, 22)
# The estimator's evidence models (``ScaleAdaptation.evidence``) and the table each one's evidence is in.
EVIDENCE = {"volume": "evidence", "paper": "raw"}
KEYFRAME_STDS = np.array([0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4])


@functools.partial(jax.jit, static_argnums=(2,))
def _data_term(probabilities, evidence, config, likelihood):
    flat = fj.ScaleEstimate(0.0, 1e6)  # a flat prior: J is the data term alone (up to a constant)
    return fj.scale_log_posterior(
        jnp.asarray(GRID), probabilities, evidence, flat, config, likelihood=likelihood, evidence_weight=1.0
    )


def data_term(probabilities, evidence, config, likelihood) -> np.ndarray:
    """D(t) on GRID (the mean over the given rays), prior term excluded; q_t is ``likelihood``'s
    ``prior_log`` of the shifted network distribution (``PaperLikelihood``: the network's own, as
    ``ScaleAdaptation`` estimates it)."""
    return np.asarray(
        _data_term(jnp.asarray(probabilities), jnp.asarray(evidence), config, likelihood), np.float64
    )


def map_source(frames, network: PriorNetwork, likelihood, config, stride: int, log) -> list[dict]:
    """Map ``frames`` as ``make eval`` does (the keyframe policy, each frame's pose refined against its
    keyframe by ``fj.refine_pose`` before it is tested and fused); per finished keyframe: its network
    distribution, its fused evidence under each of the estimator's evidence models (``EVIDENCE``: the
    calibration's, which the volume fuses, and the paper's untempered -SSD / T of every frame) at every
    ``stride``-th ray in each direction (as the estimator samples them), and t*."""
    provisional = fj.ScaleAdaptation()
    out = []
    state, raw, kf = None, None, None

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

        def rays(x):
            return np.asarray(x[::stride, ::stride]).reshape(-1, config.num_bins)

        out.append(
            {
                "name": kf.name,
                "frames_fused": int(state.frames_fused),
                "oracle": oracle,
                "p": rays(p),
                "evidence": rays(state.evidence),
                "raw": rays(raw.evidence),
                "gt": np.asarray(gt[::stride, ::stride], np.float32).reshape(-1),
            }
        )

    def fuse(f, pose):
        # The raw chain fuses the same frames at the same poses with the paper's likelihood: its
        # evidence is the sum of the frames' -SSD / T.
        return (
            fj.add_frame(state, f.image, pose, f.intrinsics, config),
            fj.add_frame(raw, f.image, pose, f.intrinsics, config),
        )

    for i, f in enumerate(frames):
        if state is not None:
            pose = fj.refine_pose(state, f.image, f.pose, f.intrinsics, config)
            if int(state.frames_fused) < 1:
                state, raw = fuse(f, pose)
                continue
            fraction = fj.inlier_fraction(state, f.image, pose, f.intrinsics, config)
            if not fj.needs_new_keyframe(fraction, config):
                state, raw = fuse(f, pose)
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
        raw = fj.init_keyframe(f.image, f.pose, prior, config)
        kf = f
        if i % 50 == 0:
            log(f"  frame {i}/{len(frames)} {time.strftime('%H:%M:%S')}")
    finish()
    return out


def replay(data: list[np.ndarray], eta: float, sigma0: float, sigma_u: float) -> list[tuple[float, float]]:
    """The ScaleAdaptation filter on the tabulated data terms: each keyframe's posterior (mean, std).

    The same arithmetic as ``ScaleAdaptation.keyframe_prior`` / ``update_sequence`` on the grid: the
    keyframe's prior N(c, var_c + sigma_u^2), its posterior exp(eta D) x prior, the evidence alone by
    Gaussian division, and the conjugate update of the sequence's belief (c, var_c)."""
    c, var_c = 0.0, sigma0**2
    out = []
    spacing = GRID[1] - GRID[0]
    for d in data:
        m, v = c, var_c + sigma_u**2
        j = eta * d - 0.5 * np.square(GRID - m) / v
        w = np.exp(j - j.max())
        w /= w.sum()
        mean = float(np.sum(w * GRID))
        var = float(np.sum(w * np.square(GRID - mean)) + spacing**2 / 12)
        out.append((mean, float(np.sqrt(var))))
        precision = max(1.0 / var - 1.0 / v, 0.0)
        if precision > 0:
            evidence = (mean / var - m / v) / precision
            p_e = 1.0 / (1.0 / precision + sigma_u**2)
            c = (c / var_c + evidence * p_e) / (1.0 / var_c + p_e)
            var_c = 1.0 / (1.0 / var_c + p_e)
    return out


def score(sources: dict[str, list[dict]], data: dict, eta: float, sigma0: float, sigma_u: float) -> dict:
    """Mean log predictive density of t* (each source once), and the RMS error of the mean."""
    per = {}
    for name, kfs in sources.items():
        post = replay(data[name], eta, sigma0, sigma_u)
        t = np.array([k["oracle"] for k in kfs])
        mean = np.array([p[0] for p in post])
        std = np.array([p[1] for p in post])
        lpd = -0.5 * np.square((t - mean) / std) - np.log(std) - 0.5 * np.log(2 * np.pi)
        per[name] = {
            "log_predictive": float(np.mean(lpd)),
            "rms_log_error": float(np.sqrt(np.mean(np.square(t - mean)))),
            "rms_log_error_unadapted": float(np.sqrt(np.mean(np.square(t)))),
            "mean_log_error": float(np.mean(mean - t)),
            "correlation": float(np.corrcoef(mean, t)[0, 1]) if len(t) > 2 and np.std(mean) > 0 else 0.0,
            "z_rms": float(np.sqrt(np.mean(np.square((t - mean) / std)))),
            "keyframes": len(kfs),
        }
    return {
        "log_predictive": float(np.mean([v["log_predictive"] for v in per.values()])),
        "per_source": per,
    }


def prior_scores(tables, estimates, likelihood, config) -> dict:
    """Per source: the network prior (the likelihood's calibrated prior of it) at the network's scale
    and at each keyframe's estimated scale, scored at the sampled rays with GT: L1-rel of its expected
    depth and the NLL of the GT bin (nats)."""
    depths = np.asarray(fj.bin_depths(config))
    out = {}
    for name, kfs in tables.items():
        rows = {"unadapted": {"l1_rel": [], "nll": []}, "adapted": {"l1_rel": [], "nll": []}}
        for k, (t, _) in zip(kfs, estimates[name], strict=True):
            gt = k["gt"]
            ok = (gt > config.min_depth) & (gt < config.max_depth)
            if ok.sum() < 10:
                continue
            gt_bin = np.asarray(fj.depth_to_bin(gt[ok], config))
            for label, factor in (("unadapted", 1.0), ("adapted", float(np.exp(t)))):
                p = fj.scale_depth_distribution(jnp.asarray(k["p"][ok]), factor, config)
                log_q = np.asarray(likelihood.prior_log(p, config))
                q = np.exp(log_q)
                expected = q @ depths
                rows[label]["l1_rel"].append(float(np.mean(np.abs(expected - gt[ok]) / gt[ok])))
                rows[label]["nll"].append(float(-np.mean(log_q[np.arange(len(gt_bin)), gt_bin])))
        out[name] = {label: {m: float(np.mean(v)) for m, v in r.items()} for label, r in rows.items()}
    return out


def _save_tables(path: Path, tables: dict[str, list[dict]]) -> None:
    arrays, index = {}, []
    for i, (name, kfs) in enumerate(tables.items()):
        for j, k in enumerate(kfs):
            arrays[f"p_{i}_{j}"], arrays[f"e_{i}_{j}"], arrays[f"g_{i}_{j}"] = k["p"], k["evidence"], k["gt"]
            arrays[f"r_{i}_{j}"] = k["raw"]
            index.append([name, k["name"], k["frames_fused"], k["oracle"]])
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, index=json.dumps(index), **arrays)


def _load_tables(path: Path) -> dict[str, list[dict]]:
    z = np.load(path)
    tables: dict[str, list[dict]] = {}
    for name, kf, fused, oracle in json.loads(str(z["index"])):
        i = list(dict.fromkeys([*tables, name])).index(name)
        j = len(tables.setdefault(name, []))
        tables[name].append(
            {
                "name": kf,
                "frames_fused": fused,
                "oracle": oracle,
                "p": z[f"p_{i}_{j}"],
                "evidence": z[f"e_{i}_{j}"],
                "raw": z[f"r_{i}_{j}"],
                **({"gt": z[f"g_{i}_{j}"]} if f"g_{i}_{j}" in z else {}),
            }
        )
    return tables


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.calibrate_scale", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="write here instead of updating the checkpoint in place")
    p.add_argument("--hololens", default="../shared/data/hololens/dvmvs_000")
    p.add_argument("--sevenscenes", default="../shared/data/7scenes/redkitchen_even500")
    p.add_argument("--unseen-network", action="append", default=[], metavar="CKPT")
    p.add_argument(
        "--stride", type=int, default=6, help="ray subsampling of the data term (as the estimator)"
    )
    p.add_argument("--report", default=None, help="also write the JSON report here")
    p.add_argument("--cache", default=None, help="an .npz for the keyframe tables (reused when present)")
    p.add_argument("--dry-run", action="store_true", help="fit and report, but do not write the checkpoint")
    args = p.parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        ckpt, network, config, sources = load_inputs(args)
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate_scale: error: {e}", file=sys.stderr)
        return 2
    likelihood = network.likelihood  # the pipeline's calibration, whichever network gives the prior
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():  # resume: mapping the sources is the slow part
        tables = _load_tables(cache)
        log(f"keyframe tables from {cache}")
    else:
        tables = {}
        for name, frames, net in sources:
            log(f"{name}: {len(frames)} frames")
            tables[name] = map_source(frames, net, likelihood, config, args.stride, log)
        if cache is not None:
            _save_tables(cache, tables)
    for name, kfs in tables.items():
        t = [k["oracle"] for k in kfs]
        log(f"{name}: {len(t)} keyframes, oracle scale {np.exp(np.mean(t)):.3f} (log std {np.std(t):.3f})")
    unseen_names = [n for n in tables if "unseen" in n] or list(tables)
    sigma0 = float(np.sqrt(np.mean([np.mean([k["oracle"] for k in tables[n]]) ** 2 for n in unseen_names])))
    sigma0 = max(sigma0, 0.05)
    # The estimator's q_t: the network's own distribution (what ScaleAdaptation uses), and for
    # comparison the tempered prior of the likelihood calibration; its evidence: the calibration's (what
    # the volume fuses) or the paper's untempered frames (ScaleAdaptation.evidence).
    priors = {"network": fj.PaperLikelihood(), "calibrated prior": likelihood}
    fits = {}
    for (q, model), evidence in itertools.product(priors.items(), EVIDENCE):
        label = f"q {q}, evidence {evidence}"
        data = {
            n: [data_term(k["p"], k[EVIDENCE[evidence]], config, model) for k in kfs]
            for n, kfs in tables.items()
        }
        grid = {(eta, u): score(tables, data, eta, sigma0, u) for eta in ETAS for u in KEYFRAME_STDS}
        (eta, sigma_u), best = max(grid.items(), key=lambda kv: kv[1]["log_predictive"])
        fits[label] = {
            "q": q,
            "evidence": evidence,
            "eta": eta,
            "sigma_u": sigma_u,
            "best": best,
            "grid": grid,
            "data": data,
        }
        log(
            f"{label}: eta {eta:.3g}, keyframe std {sigma_u:.3g}: log predictive {best['log_predictive']:.3f}"
        )
        for name, v in best["per_source"].items():
            log(
                f"  {name}: RMS log error {v['rms_log_error']:.3f} (unadapted "
                f"{v['rms_log_error_unadapted']:.3f}), mean error {v['mean_log_error']:+.3f}, "
                f"correlation {v['correlation']:.2f}"
            )
    # q stays the network's own (ScaleAdaptation.estimate says why); the evidence is the better scored.
    chosen = max((f for f in fits.values() if f["q"] == "network"), key=lambda f: f["best"]["log_predictive"])
    eta, sigma_u, best, data = chosen["eta"], chosen["sigma_u"], chosen["best"], chosen["data"]
    fitted = fj.ScaleAdaptation(
        prior_std=sigma0, keyframe_std=sigma_u, evidence_weight=eta, evidence=chosen["evidence"]
    )
    fixed = score(tables, data, 1e-9, 1e-3, 1e-3)  # no adaptation: every posterior at t = 0
    log(f"stored {fitted.to_dict()}")
    estimates = {n: replay(data[n], eta, sigma0, sigma_u) for n in tables}
    priors = (
        prior_scores(tables, estimates, likelihood, config)
        if all("gt" in k for v in tables.values() for k in v)
        else {}
    )
    for name, v in priors.items():
        log(
            f"  {name}: prior L1-rel {v['unadapted']['l1_rel']:.3f} -> {v['adapted']['l1_rel']:.3f}, "
            f"NLL {v['unadapted']['nll']:.3f} -> {v['adapted']['nll']:.3f}"
        )
    from eval.provenance import command_line, provenance

    record = provenance(command_line("train.calibrate_scale", argv))
    report = {
        **record,
        "fitted": fitted.to_dict(),
        "score": best,
        "unadapted_score": fixed,
        "prior_scores": priors,
        "sigma0_from": unseen_names,
        "variants": {
            label: {
                "q": f["q"],
                "evidence": f["evidence"],
                "evidence_weight": float(f["eta"]),
                "keyframe_std": float(f["sigma_u"]),
                "score": f["best"],
                "grid": [
                    {
                        "evidence_weight": float(e),
                        "keyframe_std": float(d),
                        "log_predictive": v["log_predictive"],
                    }
                    for (e, d), v in f["grid"].items()
                ],
            }
            for label, f in fits.items()
        },
        "keyframes": {
            n: [
                {
                    "name": k["name"],
                    "oracle_log_scale": k["oracle"],
                    "frames_fused": k["frames_fused"],
                    "estimate": replay(data[n], eta, sigma0, sigma_u)[i],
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
        # The checkpoint's metadata as it is now (another fit, e.g. train.calibrate_fusion --warp-only, may
        # have written its own key since this one was loaded): only scale_adaptation changes.
        meta = current_metadata(args.out or args.checkpoint, ckpt)
        meta["scale_adaptation"] = {
            **fitted.to_dict(),
            "fit": {"sources": list(tables), "command": record["command"], "commit": record.get("commit")},
        }
        out = save_checkpoint(args.out or args.checkpoint, jax.tree.map(np.asarray, ckpt.variables), meta)
        log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
