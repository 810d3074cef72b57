"""Depth-map error metrics (Eigen et al., NIPS 2014), on ground-truth pixels with depth in (0.1, 12] m."""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

METRICS = ("l1_rel", "l2_rel", "rmse", "delta1", "rmse_log")
MIN_DEPTH, MAX_DEPTH = 0.1, 12.0


def valid_mask(gt: Float[np.ndarray, "H W"]) -> Bool[np.ndarray, "H W"]:
    """Pixels whose ground truth lies in (0.1, 12] m (0 = missing in the sensor depth)."""
    return np.isfinite(gt) & (gt > MIN_DEPTH) & (gt <= MAX_DEPTH)


def error_sums(pred: Float[np.ndarray, "H W"], gt: Float[np.ndarray, "H W"]) -> dict[str, float]:
    """Error sums over the valid pixels (so maps can be pooled): n and the sums behind each metric."""
    m = valid_mask(gt)
    d = np.clip(np.asarray(pred, np.float64)[m], 1e-6, None)
    g = np.asarray(gt, np.float64)[m]
    return {
        "n": float(m.sum()),
        "abs_rel": float(np.sum(np.abs(d - g) / g)),
        "sq_rel": float(np.sum((d - g) ** 2 / g)),
        "sq": float(np.sum((d - g) ** 2)),
        "delta1": float(np.sum(np.maximum(d / g, g / d) < 1.25)),
        "sq_log": float(np.sum((np.log(d) - np.log(g)) ** 2)),
    }


def metrics_from_sums(s: dict[str, float]) -> dict[str, float]:
    """L1-rel = mean |d - d*| / d*, L2-rel = mean (d - d*)^2 / d*, RMSE, delta < 1.25, RMSE-log."""
    n = s["n"]
    if n <= 0:
        return {k: float("nan") for k in METRICS}
    return {
        "l1_rel": s["abs_rel"] / n,
        "l2_rel": s["sq_rel"] / n,
        "rmse": float(np.sqrt(s["sq"] / n)),
        "delta1": s["delta1"] / n,
        "rmse_log": float(np.sqrt(s["sq_log"] / n)),
    }


def depth_metrics(pred: Float[np.ndarray, "H W"], gt: Float[np.ndarray, "H W"]) -> dict[str, float]:
    """The five metrics of one depth map."""
    return metrics_from_sums(error_sums(pred, gt))


def average_metrics(per_map: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over the maps (keyframes) whose metrics are all finite.

    ``keyframes`` counts the maps averaged and ``failed`` the maps left out (no valid ground-truth pixel,
    or a non-finite metric): never dropped without a count.
    """
    rows = [m for m in per_map if all(np.isfinite(m[k]) for k in METRICS)]
    counts = {"keyframes": len(rows), "failed": len(per_map) - len(rows)}
    if not rows:
        return {**{k: float("nan") for k in METRICS}, **counts}
    return {**{k: float(np.mean([m[k] for m in rows])) for k in METRICS}, **counts}


def pooled_metrics(sums: list[dict[str, float]]) -> dict[str, float]:
    """The metrics over all valid pixels of all maps together."""
    total = {k: float(sum(s[k] for s in sums)) for k in ("n", "abs_rel", "sq_rel", "sq", "delta1", "sq_log")}
    return metrics_from_sums(total)
