"""Probabilistic scores of a depth probability volume against ground truth (pure functions, numpy).

On the valid ground-truth pixels i (depth g_i in (0.1, 12] m, as in ``metrics.valid_mask``), with p_ik the
volume, k_i the bin holding g_i, e_k the bin edges and d_k the bin depths:

- ``nll``: mean of -log p_{i k_i}, per bin (a discrete log loss in nats; uniform = log K).
- ``nll_density``: the same as a density in depth, -log(p_{i k_i} / (e_{k_i+1} - e_{k_i})) (nats, 1/m).
- ``nll_kde``: mean of -log f_i(g_i), f_i the Gaussian KDE of ``fusion_jax.kde_log_pdf`` (a density in 1/m).
- ``ece``: expected calibration error of the confidence c_i = max_k p_ik against the event
  "argmax bin = k_i", over 15 equal-width confidence bins B_b: ECE = sum_b |B_b| / N |acc(B_b) - conf(B_b)|.
- ``coverage50`` / ``coverage90``: the fraction of GT depths inside each ray's central 50 % / 90 % interval.
  The ray's CDF is F_i(g) = sum_{j<k} p_ij + p_ik (log g - log e_k) / (log e_{k+1} - log e_k) for g in
  bin k, i.e. each bin's mass is spread uniformly in log-depth (the bins are log-uniform). g_i is inside
  the central interval of mass c iff (1 - c) / 2 <= F_i(g_i) <= (1 + c) / 2 (F_i is continuous and
  non-decreasing, so this is the same as g_i lying between the interval's end points F_i^-1((1 -+ c) / 2)).
- ``ause_l1_rel``: area under the sparsification error of L1-rel. The pixels are ranked by an uncertainty
  (``fusion_jax.depth_std`` or ``entropy``); for each fraction f in 0, 0.02, ..., 0.98 the most uncertain
  f of them are removed and the mean L1-rel of the rest is recorded; the oracle removes the largest errors
  first. AUSE = trapezoidal area between the two curves over f (unnormalised: in units of L1-rel).

Per-map values come with sums (``probabilistic_sums``) so that keyframes can be pooled as in
``metrics.error_sums``.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

import fusion_jax as fj

from .metrics import valid_mask

ECE_BINS = 15
SPARSIFICATION_STEPS = np.arange(0.0, 1.0, 0.02)
PROBABILISTIC_METRICS = ("nll", "nll_density", "nll_kde", "ece", "coverage50", "coverage90", "ause_l1_rel")
_FLOOR = 1e-12


def _normalised(volume) -> np.ndarray:
    p = np.clip(np.asarray(volume, np.float64), 0.0, None)
    return p / np.maximum(p.sum(axis=-1, keepdims=True), 1e-300)


def _log_edges(config: fj.FusionConfig) -> np.ndarray:
    return np.log(np.asarray(fj.bin_edges(config), np.float64))


def gt_bins(gt, config: fj.FusionConfig) -> np.ndarray:
    """The bin index of each depth (``fusion_jax.depth_to_bin`` in float64, so edges do not wobble)."""
    e = _log_edges(config)
    k = np.searchsorted(e, np.log(np.clip(np.asarray(gt, np.float64), 1e-12, None)), side="right") - 1
    return np.clip(k, 0, config.num_bins - 1)


def nll_per_pixel(volume, gt, config: fj.FusionConfig, *, density: bool = False) -> np.ndarray:
    """-log p(bin of g) per pixel of ``volume[..., K]``, ``gt[...]``; a density in 1/m with ``density``."""
    return _nll(_normalised(volume), gt_bins(gt, config), config, density)


def _nll(p, k, config: fj.FusionConfig, density: bool) -> np.ndarray:
    """``nll_per_pixel`` of a normalised volume ``p`` and the GT bins ``k``."""
    pk = np.take_along_axis(p, k[..., None], axis=-1)[..., 0]
    out = -np.log(np.maximum(pk, _FLOOR))
    if density:
        edges = np.exp(_log_edges(config))
        out = out + np.log(np.diff(edges))[k]
    return out


def nll_kde_per_pixel(volume, gt, config: fj.FusionConfig) -> np.ndarray:
    """-log f(g) per pixel, f the KDE of ``fusion_jax.kde_log_pdf`` (a density in 1/m)."""
    p = np.asarray(volume, np.float32)
    g = np.asarray(gt, np.float32)
    return -np.asarray(fj.kde_log_pdf(p, g, config), np.float64)  # jit-compiled: once per shape


def cdf_at(volume, gt, config: fj.FusionConfig) -> np.ndarray:
    """F(g) per pixel: the ray's CDF, each bin's mass uniform in log-depth (0 below, 1 above the range)."""
    return _cdf(_normalised(volume), gt, gt_bins(gt, config), config)


def _cdf(p, gt, k, config: fj.FusionConfig) -> np.ndarray:
    """``cdf_at`` of a normalised volume ``p`` and the GT bins ``k``."""
    e = _log_edges(config)
    logg = np.log(np.clip(np.asarray(gt, np.float64), 1e-12, None))
    below = np.cumsum(p, axis=-1) - p  # sum_{j<k} p_j
    t = np.clip((logg - e[k]) / (e[k + 1] - e[k]), 0.0, 1.0)
    f = (
        np.take_along_axis(below, k[..., None], axis=-1)[..., 0]
        + t * np.take_along_axis(p, k[..., None], -1)[..., 0]
    )
    return np.clip(f, 0.0, 1.0)


def interval_hits(volume, gt, config: fj.FusionConfig, mass: float) -> np.ndarray:
    """Whether each GT depth lies in its ray's central interval holding ``mass`` of the probability."""
    f = cdf_at(volume, gt, config)
    return (f >= 0.5 * (1.0 - mass)) & (f <= 0.5 * (1.0 + mass))


def confidence_and_correct(volume, gt, config: fj.FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """(max_k p_k, argmax bin == GT bin) per pixel."""
    return _confidence_and_correct(_normalised(volume), gt_bins(gt, config))


def _confidence_and_correct(p, k) -> tuple[np.ndarray, np.ndarray]:
    return p.max(axis=-1), np.argmax(p, axis=-1) == k


def reliability_sums(confidence, correct, bins: int = ECE_BINS) -> dict[str, np.ndarray]:
    """Per equal-width confidence bin: the count, the summed confidence and the number correct."""
    c = np.asarray(confidence, np.float64).ravel()
    b = np.clip((c * bins).astype(int), 0, bins - 1)
    return {
        "count": np.bincount(b, minlength=bins).astype(np.float64),
        "confidence": np.bincount(b, weights=c, minlength=bins),
        "correct": np.bincount(b, weights=np.asarray(correct, np.float64).ravel(), minlength=bins),
    }


def ece_from_sums(s: dict[str, np.ndarray]) -> float:
    """sum_b |B_b| / N |acc(B_b) - conf(B_b)| = sum_b |correct_b - confidence_b| / N."""
    n = float(np.sum(s["count"]))
    if n <= 0:
        return float("nan")
    return float(np.sum(np.abs(np.asarray(s["correct"]) - np.asarray(s["confidence"]))) / n)


def ece(volume, gt, config: fj.FusionConfig, bins: int = ECE_BINS) -> float:
    """Expected calibration error of the largest-bin confidence on the valid pixels."""
    m = valid_mask(np.asarray(gt))
    conf, correct = confidence_and_correct(np.asarray(volume)[m], np.asarray(gt)[m], config)
    return ece_from_sums(reliability_sums(conf, correct, bins))


def sparsification_curve(
    error: Float[np.ndarray, " N"], uncertainty: Float[np.ndarray, " N"], fractions=SPARSIFICATION_STEPS
) -> np.ndarray:
    """Mean error of the pixels left after removing the ``fractions`` with the highest uncertainty.

    Ties in the uncertainty are broken by position (a stable sort), so a constant uncertainty gives
    the mean error of an arbitrary but fixed subset."""
    e = np.asarray(error, np.float64).ravel()
    u = np.asarray(uncertainty, np.float64).ravel()
    n = e.size
    if n == 0:
        return np.full(len(fractions), np.nan)
    order = np.argsort(-u, kind="stable")  # most uncertain first
    kept_sorted = e[order][::-1]  # most certain first
    csum = np.cumsum(kept_sorted)
    keep = np.maximum(n - np.floor(np.asarray(fractions) * n).astype(int), 1)
    return csum[keep - 1] / keep


def ause(error, uncertainty, fractions=SPARSIFICATION_STEPS) -> tuple[float, np.ndarray, np.ndarray]:
    """(AUSE, the uncertainty's sparsification curve, the oracle's curve): trapezoidal area between them."""
    curve = sparsification_curve(error, uncertainty, fractions)
    oracle = sparsification_curve(error, error, fractions)
    gap, f = curve - oracle, np.asarray(fractions, np.float64)
    return float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(f))), curve, oracle  # trapezoidal rule


def probabilistic_sums(volume, gt, config: fj.FusionConfig) -> dict:
    """Sums over the valid pixels of one map (poolable): n, the NLL sums, interval hits, reliability bins."""
    gt = np.asarray(gt)
    m = valid_mask(gt)
    # The KDE on the whole map (one shape per sequence: one compilation), then its valid pixels.
    nll_kde = nll_kde_per_pixel(volume, np.where(m, gt, 1.0), config)[m]
    # Normalised (float64) and binned once for all the sums below: a quarter of the work of calling
    # the public per-pixel functions, each of which normalises its volume again.
    p, g = _normalised(np.asarray(volume)[m]), gt[m]
    k = gt_bins(g, config)
    conf, correct = _confidence_and_correct(p, k)
    f = _cdf(p, g, k, config)
    return {
        "n": float(m.sum()),
        "nll": float(np.sum(_nll(p, k, config, density=False))),
        "nll_density": float(np.sum(_nll(p, k, config, density=True))),
        "nll_kde": float(np.sum(nll_kde)),
        "coverage50": float(np.sum((f >= 0.25) & (f <= 0.75))),
        "coverage90": float(np.sum((f >= 0.05) & (f <= 0.95))),
        "reliability": {k: v.tolist() for k, v in reliability_sums(conf, correct).items()},
    }


def probabilistic_from_sums(s: dict) -> dict[str, float]:
    """nll, nll_density, nll_kde, ece, coverage50, coverage90 from (pooled) ``probabilistic_sums``."""
    n = s["n"]
    if n <= 0:
        return {k: float("nan") for k in PROBABILISTIC_METRICS if k != "ause_l1_rel"}
    out = {k: s[k] / n for k in ("nll", "nll_density", "nll_kde", "coverage50", "coverage90")}
    out["ece"] = ece_from_sums({k: np.asarray(v) for k, v in s["reliability"].items()})
    return out


def pool_probabilistic_sums(sums: list[dict]) -> dict:
    """Add up ``probabilistic_sums`` of several maps."""
    out = {
        k: float(sum(s[k] for s in sums))
        for k in ("n", "nll", "nll_density", "nll_kde", "coverage50", "coverage90")
    }
    out["reliability"] = {
        k: np.sum([np.asarray(s["reliability"][k]) for s in sums], axis=0).tolist()
        for k in ("count", "confidence", "correct")
    }
    return out


def l1_rel_errors(depth, gt) -> np.ndarray:
    """|d - g| / g on the valid pixels (flattened, in ``valid_mask`` order)."""
    gt = np.asarray(gt)
    m = valid_mask(gt)
    g = gt[m].astype(np.float64)
    return np.abs(np.asarray(depth, np.float64)[m] - g) / g


def probabilistic_metrics(
    volume, gt, config: fj.FusionConfig, depth=None, uncertainty=None
) -> dict[str, float]:
    """All scores of one map; ``ause_l1_rel`` needs the extracted ``depth`` (default: the std of the volume
    as the ``uncertainty`` map)."""
    out = probabilistic_from_sums(probabilistic_sums(volume, gt, config))
    if depth is not None:
        if uncertainty is None:
            uncertainty = np.asarray(fj.depth_std(np.asarray(volume, np.float32), config))
        m = valid_mask(np.asarray(gt))
        out["ause_l1_rel"] = ause(l1_rel_errors(depth, gt), np.asarray(uncertainty)[m])[0]
    return out


def average_probabilistic(per_map: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each probabilistic score over maps (keyframes), skipping maps where it is not finite;
    ``nonfinite_maps``: how many maps each score skipped (only the scores that skipped any)."""
    keys = [k for k in PROBABILISTIC_METRICS + ("ause_l1_rel_entropy",) if all(k in m for m in per_map)]
    out, skipped = {}, {}
    for k in keys:
        v = [m[k] for m in per_map if np.isfinite(m[k])]
        out[k] = float(np.mean(v)) if v else float("nan")
        if len(v) < len(per_map):
            skipped[k] = len(per_map) - len(v)
    out["nonfinite_maps"] = skipped
    return out


def volume_scores(volume, gt, config: fj.FusionConfig) -> dict:
    """What every row on one volume shares: its sums, its std and entropy maps (H, W)."""
    p = np.asarray(volume, np.float32)
    return {
        "sums": probabilistic_sums(p, gt, config),
        "std": np.asarray(fj.depth_std(p, config)),
        "entropy": np.asarray(fj.entropy(p)),
    }


def row_scores(scores: dict, depth, gt) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """A row's scores (its volume's ``volume_scores`` and its extracted ``depth``) and its sparsification
    curves (by std, by entropy, the oracle's)."""
    out = probabilistic_from_sums(scores["sums"])
    m = valid_mask(np.asarray(gt))
    err = l1_rel_errors(depth, gt)
    out["ause_l1_rel"], by_std, oracle = ause(err, scores["std"][m])
    out["ause_l1_rel_entropy"], by_entropy, _ = ause(err, scores["entropy"][m])
    return out, {"std": by_std, "entropy": by_entropy, "oracle": oracle}
