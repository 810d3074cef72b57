"""`python -m eval.scale_diagnostic SEQ_FOLDER`: can a sequence's own evidence tell the prior's metric scale?

A diagnostic that reads ground truth, to explain the scale-adapted rows of ``python -m eval`` on a
sequence; never a method and never a fit (nothing here feeds a volume or a checkpoint). The sequence is
tabulated exactly as ``python -m train.calibrate_scale`` tabulates its non-TUM sources
(``map_source``: the keyframe policy, refined poses, the checkpoint's likelihood calibration; per
keyframe the network's distribution, both evidence sums at the estimator's rays, ground truth and the
oracle t* = log(median GT / median network expected depth)), and scored with the same functions:

- ``shipped``: the checkpoint's fitted ``ScaleAdaptation`` replayed on the tables (``score``): its RMS log
  error against t*, the unadapted prior's (t = 0), correlation, log predictive density, as the
  calibration reports them for each non-TUM source (README, "The prior's scale");
- ``evidence_alone``: for each evidence model ("volume": the fused, tempered frames; "paper": every
  frame's untempered -SSD / T), the t that maximises the data term D(t) with no prior at all;
- ``photometric``: how right the untempered evidence is where it is confident: the share of rays whose
  normalised evidence puts more than half its mass within one bin of its best (end bins left out), the
  median log(its depth / GT) there, and the median rank of the GT bin by the evidence over all valid
  rays (0: the evidence's best bin; 31.5: chance);
- ``ceiling``: what the scale alone can do for the prior (``prior_scores``: L1-rel of the network's own
  expected depth and the NLL of the GT bin, at the rays): unscaled, at one scale for the whole sequence
  (the mean t*: the best a perfect sequence estimate gives) and at each keyframe's own t* (the best a
  perfect per-keyframe estimate gives), beside the shipped estimates.

Writes ``--out`` (default results/scale_diagnostic.json) with its provenance; ``python -m eval.readme``
renders it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import fusion_jax as fj
from fusion_jax.data import DataError, atomic_file, load_tum
from fusion_jax.network import CheckpointError, PriorNetwork
from train.calibrate_scale import EVIDENCE, GRID, data_term, map_source, prior_scores, replay, score

from .provenance import command_line, provenance

CONFIDENT_MASS = 0.5  # a ray is confident where its normalised evidence holds this within one bin


def _agreement(estimates, oracle) -> dict:
    estimates, oracle = np.asarray(estimates), np.asarray(oracle)
    return {
        "rms_log_error": float(np.sqrt(np.mean(np.square(estimates - oracle)))),
        "mean_log_error": float(np.mean(estimates - oracle)),
        "correlation": float(np.corrcoef(estimates, oracle)[0, 1])
        if len(oracle) > 2 and np.std(estimates) > 0
        else None,
    }


def photometric(kfs: list[dict], config: fj.FusionConfig) -> dict:
    """The untempered evidence at the tabulated rays against GT (module docstring)."""
    depths = np.asarray(fj.bin_depths(config))
    share, error, rank = [], [], []
    for k in kfs:
        gt, raw = k["gt"], np.asarray(k["raw"], np.float64)
        ok = (gt > config.min_depth) & (gt < config.max_depth)
        lik = np.exp(raw - raw.max(-1, keepdims=True))
        lik /= lik.sum(-1, keepdims=True)
        best = lik.argmax(-1)
        bins = lik.shape[-1]
        near = np.clip(best[:, None] + np.arange(-1, 2), 0, bins - 1)
        mass = np.take_along_axis(lik, near, -1).sum(-1)
        confident = ok & (mass > CONFIDENT_MASS) & (best > 0) & (best < bins - 1)
        share.append(float(confident.sum() / max(ok.sum(), 1)))
        if confident.any():
            error.append(float(np.median(np.log(depths[best[confident]] / gt[confident]))))
        gt_bin = np.asarray(fj.depth_to_bin(np.where(ok, gt, 1.0), config))
        above = raw > np.take_along_axis(raw, gt_bin[:, None], -1)
        rank.append(float(np.median(above.sum(-1)[ok])))
    return {
        "confident_share": float(np.mean(share)),
        "confident_median_log_error": float(np.mean(error)) if error else None,
        "gt_bin_rank_median": float(np.mean(rank)),
        "per_keyframe_confident_median_log_error": error,
    }


def diagnose(kfs: list[dict], scale: fj.ScaleAdaptation, likelihood, config, name: str) -> dict:
    """Every figure of the module docstring for one tabulated sequence."""
    oracle = np.array([k["oracle"] for k in kfs])
    data = {
        model: [data_term(k["p"], k[EVIDENCE[model]], config, fj.PaperLikelihood()) for k in kfs]
        for model in EVIDENCE
    }
    eta, sigma0, sigma_u = (float(x) for x in (scale.evidence_weight, scale.prior_std, scale.keyframe_std))
    shipped = data[scale.evidence]
    posterior = replay(shipped, eta, sigma0, sigma_u)
    alone = {model: [float(GRID[int(np.argmax(d))]) for d in ds] for model, ds in data.items()}
    tables = {name: kfs}
    estimates = {
        "unscaled": [(0.0, 0.0)] * len(kfs),
        "shipped": posterior,
        "sequence_oracle": [(float(oracle.mean()), 0.0)] * len(kfs),
        "keyframe_oracle": [(float(t), 0.0) for t in oracle],
    }
    ceiling = {}
    for label, values in estimates.items():
        own = prior_scores(tables, {name: values}, fj.PaperLikelihood(), config)[name]["adapted"]
        calibrated = prior_scores(tables, {name: values}, likelihood, config)[name]["adapted"]
        ceiling[label] = {"network": own, "calibrated_prior": calibrated}
    return {
        "keyframes": len(kfs),
        "oracle_mean": float(oracle.mean()),
        "oracle_std": float(oracle.std()),
        "shipped": score(tables, {name: shipped}, eta, sigma0, sigma_u)["per_source"][name],
        "evidence_alone": {model: _agreement(v, oracle) for model, v in alone.items()},
        "photometric": photometric(kfs, config),
        "ceiling": ceiling,
        "per_keyframe": [
            {
                "name": k["name"],
                "frames_fused": k["frames_fused"],
                "oracle_log_scale": k["oracle"],
                "shipped_estimate": list(post),
                **{f"evidence_alone_{model}": alone[model][i] for model in EVIDENCE},
            }
            for i, (k, post) in enumerate(zip(kfs, posterior, strict=True))
        ],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.scale_diagnostic", description=__doc__.splitlines()[0])
    p.add_argument("path", help="a TUM-layout sequence folder (rgb/, depth/, rgb.txt, groundtruth.txt)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--checkpoint", default=None, help="network checkpoint (default: the shipped one)")
    p.add_argument("--stride", type=int, default=6, help="ray subsampling (as the estimator and the fit)")
    p.add_argument("--out", default="results/scale_diagnostic.json")
    args = p.parse_args(argv)

    def fail(message: str) -> int:
        print(f"python -m eval.scale_diagnostic: error: {message}", file=sys.stderr)
        return 2

    if args.frames is not None and args.frames < 2:
        return fail(f"--frames must be at least 2, got {args.frames}")
    if args.stride < 1:
        return fail(f"--stride must be at least 1, got {args.stride}")
    from fusion_jax.data._xla_cache import enable_persistent_cache

    enable_persistent_cache()
    config = fj.FusionConfig()
    folder = Path(args.path)
    try:
        if not folder.is_dir():
            raise DataError(f"sequence folder {folder} does not exist")
        sequence = load_tum(folder, config=config, max_frames=args.frames)
        network = PriorNetwork.from_checkpoint(args.checkpoint)
        network.check_config(config)
        scale = network.scale_model
    except (CheckpointError, DataError, OSError, ValueError) as e:
        return fail(str(e))
    if not isinstance(scale, fj.ScaleAdaptation):
        return fail("the checkpoint has no fitted scale adaptation to diagnose")
    likelihood = network.likelihood
    kfs = map_source(sequence.frames, network, likelihood, config, args.stride, lambda _: None)
    if not kfs:
        return fail(f"{folder}: no keyframe fused a frame with ground truth")
    name = folder.name
    out = {
        **provenance(command_line("eval.scale_diagnostic", argv)),
        "sequence": name,
        "frames": len(sequence.frames),
        "scale_model": scale.to_dict(),
        **diagnose(kfs, scale, likelihood, config, name),
    }
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out_path) as tmp:
        tmp.write_text(json.dumps(out, indent=1) + "\n")
    summary = {k: out[k] for k in ("keyframes", "shipped", "evidence_alone", "ceiling")}
    print(json.dumps(summary, indent=1))
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
