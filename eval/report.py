"""The report of an evaluation: Markdown tables, metrics.json and figures (written atomically)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import fusion_jax as fj  # noqa: E402
from fusion_jax.data import atomic_dir  # noqa: E402

from .provenance import code_record  # noqa: E402
from .run import EvaluationResult  # noqa: E402

ROW_NAMES = {
    "fusion": {
        "network": "Network-Only",
        "network_scaled": "Network-Only (scale-adapted)",
        "constant": "Constant prior (training histogram)",
        "photometric": "Photometric-Only",
        "fused": "Fused",
    },
    "regularisation": {
        "none": "No Optimisation",
        "smoothing": "Smoothing-Only",
        "tv": "Total Variation",
        "normals": "Normals + Occlusions",
    },
    "warping": {"off": "No Keyframe Warping", "on": "Keyframe Warping"},
}
TITLES = {
    "fusion": "Table 1: fusion",
    "regularisation": "Table 2: regularisation",
    "warping": "Table 3: keyframe warping",
}
# The paper's Table 1-3 rows (L1-rel, L2-rel, RMSE) for the sequences that have them, for comparison.
PAPER = {
    "fr1/rpy": {
        ("fusion", "network"): (0.242, 0.199, 0.577),
        ("fusion", "photometric"): (0.514, 0.577, 1.047),
        ("fusion", "fused"): (0.255, 0.212, 0.614),
        ("regularisation", "none"): (0.327, 0.434, 0.781),
        ("regularisation", "smoothing"): (0.320, 0.390, 0.755),
        ("regularisation", "tv"): (0.265, 0.231, 0.621),
        ("regularisation", "normals"): (0.255, 0.212, 0.614),
        ("warping", "off"): (0.297, 0.263, 0.654),
        ("warping", "on"): (0.255, 0.212, 0.614),
    },
    "fr1/xyz": {
        ("fusion", "network"): (0.241, 0.162, 0.432),
        ("fusion", "photometric"): (0.517, 0.403, 0.764),
        ("fusion", "fused"): (0.225, 0.137, 0.401),
        ("regularisation", "none"): (0.299, 0.303, 0.595),
        ("regularisation", "smoothing"): (0.296, 0.298, 0.590),
        ("regularisation", "tv"): (0.255, 0.212, 0.493),
        ("regularisation", "normals"): (0.225, 0.137, 0.401),
        ("warping", "off"): (0.315, 0.247, 0.521),
        ("warping", "on"): (0.225, 0.137, 0.401),
    },
}


def markdown_tables(result: EvaluationResult, sequence: str) -> str:
    """The paper's three tables for ``sequence`` and Table 4 (see ``tables_from_metrics``)."""
    return tables_from_metrics(metrics_json(result, sequence), heading="#")


def tables_from_metrics(m: dict, heading: str = "#") -> str:
    """Tables 1-4 from a metrics.json dict (``metrics_json``), with the paper's rows beside ours where it
    has them. The README's results are rendered by this same function (``eval.readme``)."""
    sequence = m["sequence"]
    paper = PAPER.get(sequence, {})
    lines = [
        f"{heading} {sequence}: {m['keyframes']} keyframes, {m['frames']} frames, "
        f"wall time {m['wall_time_s']:.1f} s",
        "",
        f"Prior: `{m['prior']}`; normal-term weight lambda = {m['lambda_normal']:g}; "
        f"likelihood calibration: {m['calibration']}; prior scale: {m.get('scale_model', 'fixed')}; "
        f"pose refinement: {m.get('pose_refinement', 'none')}. "
        "Metrics are averaged over keyframes (pooled figures in metrics.json).",
        "",
    ]
    sc = m.get("scale") or {}
    if sc.get("correlation") is not None or sc.get("log_error_rms") is not None:
        corr = sc.get("correlation")
        lines += [
            "Prior scale (depth = s x the network's): the last keyframe's estimate s = "
            f"{sc['final_factor']:.3f}; "
            f"the oracle median ratio GT / network (a diagnostic from GT, never used) averages "
            f"{sc['oracle_median_ratio_mean']:.3f}; RMS log error of the per-keyframe estimates "
            f"{sc['log_error_rms']:.3f}, correlation with the oracle "
            + ("n/a" if corr is None else f"{corr:.2f}")
            + " (per keyframe in metrics.json).",
            "",
        ]
    if m.get("extraction"):
        lines += [f"The normal term's extraction: {m['extraction']}.", ""]
    if m.get("unconverged"):
        rows = ", ".join(f"{k} {v}{_stop_reasons(m, k)}" for k, v in m["unconverged"].items())
        lines += [f"Extractions that did not converge (keyframes per row, why where recorded): {rows}.", ""]
    if m.get("stopped_by_rule"):
        rows = ", ".join(f"{k} {v}" for k, v in m["stopped_by_rule"].items())
        lines += [
            f"Extractions stopped by the fitted step budget, as the rule says (keyframes per row): {rows}.",
            "",
        ]
    skipped = {
        f"{t}/{r}": v["nonfinite_maps"] for t in TITLES for r, v in m[t].items() if v.get("nonfinite_maps")
    }
    if skipped:
        rows = "; ".join(f"{k}: " + ", ".join(f"{s} {n}" for s, n in v.items()) for k, v in skipped.items())
        lines += [f"Keyframes left out of a probabilistic score (not finite there): {rows}.", ""]
    failed = {f"{t}/{r}": v["failed"] for t in TITLES for r, v in m[t].items() if v.get("failed")}
    if failed:
        rows = ", ".join(f"{k} {v}" for k, v in failed.items())
        lines += [f"Keyframes left out of the averages (no valid ground truth or a NaN metric): {rows}.", ""]
    for table in ("fusion", "regularisation", "warping"):
        lines += [f"{heading}# {TITLES[table]}", ""]
        head = "| System | L1-rel | L2-rel | RMSE | delta<1.25 | RMSE-log |"
        if paper:
            head += " paper L1-rel | paper L2-rel | paper RMSE |"
        lines += [head, "|" + "---|" * (head.count("|") - 1)]
        for row, v in m[table].items():
            line = f"| {ROW_NAMES[table][row]} | {_f(v['l1_rel'])} | {_f(v['l2_rel'])} | {_f(v['rmse'])} "
            line += f"| {_f(v['delta1'])} | {_f(v['rmse_log'])} |"
            if paper:
                ref = paper.get((table, row))
                line += " " + " | ".join(f"{x:.3f}" for x in ref) + " |" if ref else " - | - | - |"
            lines.append(line)
        lines.append("")
    lines += probabilistic_table(m, heading)
    return "\n".join(lines)


def _stop_reasons(m: dict, row: str) -> str:
    """Why the unconverged extractions of ``row`` stopped, e.g. ' (step cap 2, line search 1)', when the
    per-keyframe rows record it (``fj.stop_reason``); '' otherwise."""
    reasons: dict[str, int] = {}
    for k in m.get("per_keyframe", []):
        solve = k["rows"].get(row, {})
        stopped = not solve.get("converged", True) and not solve.get("stopped_by_rule", False)
        if stopped and solve.get("stop_reason"):
            reasons[solve["stop_reason"]] = reasons.get(solve["stop_reason"], 0) + 1
    return " (" + ", ".join(f"{r} {n}" for r, n in reasons.items()) + ")" if reasons else ""


def _f(x) -> str:
    """A metric to 3 decimals; a missing one (None in metrics.json, NaN here) as nan."""
    return "nan" if x is None else f"{x:.3f}"


def probabilistic_table(m: dict, heading: str = "#") -> list[str]:
    """Table 4: the GT likelihood, calibration and sparsification of every row (eval/probabilistic.py)."""
    k = m.get("num_bins") or 64
    lines = [
        f"{heading}# Table 4: probabilistic scores",
        "",
        f"NLL: -log p of the ground-truth bin (nats; uniform = log {k} = {np.log(k):.2f}), and as a density "
        "in 1/m (p / bin width) and under the KDE. ECE of the largest-bin confidence (15 bins). Coverage: "
        "GT inside the central 50 % / 90 % interval (nominal 0.5 / 0.9). AUSE of L1-rel, pixels ranked by "
        "std (and by entropy). Averaged over keyframes.",
    ]
    head = (
        "| System | NLL | NLL (1/m) | NLL KDE (1/m) | ECE | cov. 50 % | cov. 90 % | AUSE std | AUSE entropy |"
    )
    lines += ["", head, "|" + "---|" * (head.count("|") - 1)]
    keys = ("nll", "nll_density", "nll_kde", "ece", "coverage50", "coverage90", "ause_l1_rel")
    for table in ("fusion", "regularisation", "warping"):
        for row, v in m[table].items():
            if "nll" not in v:
                continue
            name = f"{TITLES[table].split(':')[0]}: {ROW_NAMES[table][row]}"
            vals = [v.get(key) for key in (*keys, "ause_l1_rel_entropy")]
            lines.append(f"| {name} | " + " | ".join(_f(x) for x in vals) + " |")
    lines.append("")
    return lines


def metrics_json(result: EvaluationResult, sequence: str) -> dict:
    out = {t: result.table(t) for t in ("fusion", "regularisation", "warping")}
    out.update(
        keyframes=len(result.keyframes),
        frames=result.frames,
        prior=result.prior,
        lambda_normal=result.lambda_normal,
        calibration=result.calibration,
        scale_model=result.scale_model,
        pose_refinement=result.pose_refinement,
        scale=scale_summary(result),
        sequence=sequence,
        num_bins=u_bins(result.keyframes[0]) if result.keyframes else None,
        command=result.command,
        machine=result.machine,
        **code_record(),
        wall_time_s=result.wall_time_s,
        averaging="mean over keyframes of per-keyframe metrics; 'pooled' holds all valid pixels together",
        pooled={t: result.pooled(t) for t in ("fusion", "regularisation", "warping")},
        stage_times_s=result.stage_times_s,
        dropped=result.dropped,
        unconverged=result.unconverged(),
        stopped_by_rule=result.stopped_by_rule(),
        extraction=result.extraction,
        failed_keyframes=sum(
            1 for k in result.keyframes if any(not np.isfinite(m["l1_rel"]) for m in k.metrics.values())
        ),
        per_keyframe=[
            {
                "name": k.name,
                "index": k.index,
                "frames_fused": k.frames_fused,
                "fused_l1_rel": k.metrics[("fusion", "fused")]["l1_rel"],
                "scale": k.scale,
                "rows": {
                    f"{t}/{r}": {**k.metrics[(t, r)], **k.solves[(t, r)], **k.probabilistic.get((t, r), {})}
                    for (t, r) in k.metrics
                    if (t, r) in k.solves
                },
            }
            for k in result.keyframes
        ],
    )
    return json_safe(out)


def json_safe(x):
    """``x`` with numpy and JAX scalars and arrays as Python numbers and lists, and every non-finite
    float (NaN, +-inf: a metric with no valid pixel) as None, so that ``json.dumps`` writes standard
    JSON (``null``) and strings are left as they are."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if x is None or isinstance(x, str | bool):
        return x
    if isinstance(x, int | np.integer | np.bool_):
        return bool(x) if isinstance(x, np.bool_) else int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if hasattr(x, "__array__"):  # numpy and JAX arrays
        a = np.asarray(x)
        return json_safe(a.item() if a.ndim == 0 else a.tolist())
    raise TypeError(f"metrics.json: cannot serialise {type(x).__name__} {x!r}")


def scale_summary(result: EvaluationResult) -> dict:
    """The prior's scale over the sequence: the last keyframe's estimate (the sequence's), and the
    correlation over keyframes of the estimated log scale with the oracle's (a diagnostic from GT)."""
    rows = [k.scale for k in result.keyframes if k.scale.get("oracle_median_ratio")]
    out = {"final_factor": result.keyframes[-1].scale["factor"] if result.keyframes else None}
    if len(rows) >= 3:
        est = np.log([r["factor"] for r in rows])
        oracle = np.log([r["oracle_median_ratio"] for r in rows])
        out["oracle_median_ratio_mean"] = float(np.exp(np.mean(oracle)))
        out["log_error_rms"] = float(np.sqrt(np.mean(np.square(est - oracle))))
        ok = np.std(est) > 0 and np.std(oracle) > 0
        out["correlation"] = float(np.corrcoef(est, oracle)[0, 1]) if ok else None
    return out


def u_bins(k) -> int:
    """K, the number of depth bins of a keyframe result's volumes."""
    return int(next(iter(k.volumes.values())).shape[-1])


def _depth_figure(result: EvaluationResult, keyframe_index: int, path: Path):
    k = result.keyframes[keyframe_index]
    cols = [
        ("Network", ("argmax", "network"), ("fusion", "network")),
        ("Photometric", ("argmax", "photometric"), ("fusion", "photometric")),
        ("Fused", ("argmax", "fused"), ("fusion", "fused")),
        ("Fused, TV", None, ("regularisation", "tv")),
        ("Fused, no warping", None, ("warping", "off")),
    ]
    valid = k.gt > 0.1
    lo, hi = np.percentile(k.gt[valid], [2, 98]) if valid.any() else (0.5, 5.0)
    fig, axes = plt.subplots(4, len(cols) + 1, figsize=(3.1 * (len(cols) + 1), 10.4))
    axes[0, 0].imshow(np.clip(k.image, 0, 1))
    axes[0, 0].set_title(f"keyframe {k.name}")
    im = axes[1, 0].imshow(np.where(valid, k.gt, np.nan), vmin=lo, vmax=hi, cmap="viridis")
    axes[1, 0].set_title("ground truth")
    for j, (title, top, bottom) in enumerate(cols, start=1):
        if top is not None:
            axes[0, j].imshow(k.depths[top], vmin=lo, vmax=hi, cmap="viridis")
            axes[0, j].set_title(f"{title}: argmax")
        l1 = k.metrics[bottom]["l1_rel"]
        axes[1, j].imshow(k.depths[bottom], vmin=lo, vmax=hi, cmap="viridis")
        axes[1, j].set_title(f"{title}: optimised\nL1-rel {l1:.3f}")
    # Uncertainty beside the depth: each volume's std (m) and entropy (nats).
    std_hi = max((float(np.nanpercentile(u["std"], 98)) for u in k.uncertainty.values()), default=1.0)
    ims = {}
    for j, (title, top, _) in enumerate(cols, start=1):
        u = k.uncertainty.get(top[1]) if top is not None else None
        if u is None:
            continue
        ims["std"] = axes[2, j].imshow(u["std"], vmin=0.0, vmax=max(std_hi, 1e-3), cmap="magma")
        axes[2, j].set_title(f"{title}: std (m)")
        ims["entropy"] = axes[3, j].imshow(
            u["entropy"], vmin=0.0, vmax=float(np.log(u_bins(k))), cmap="magma"
        )
        axes[3, j].set_title(f"{title}: entropy (nats)")
    for ax in axes.ravel():
        ax.axis("off")
    fig.colorbar(im, ax=axes[:2], shrink=0.6, label="depth (m)")
    for name, row in (("std", 2), ("entropy", 3)):
        if name in ims:
            fig.colorbar(
                ims[name], ax=axes[row], shrink=0.8, label="std (m)" if name == "std" else "entropy (nats)"
            )
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _pdf_figure(result: EvaluationResult, config: fj.FusionConfig, path: Path):
    k = max(result.keyframes, key=lambda r: r.frames_fused)
    pixels = k.pixels
    d = np.geomspace(config.min_depth, config.max_depth, 600).astype(np.float32)
    rows = [
        ("network", "tab:red", "Network"),
        ("photometric", "tab:green", "Photometric"),
        ("fused", "tab:blue", "Fused"),
    ]
    # Every curve's density on the depth grid from one compiled KDE call (run op by op, 12 calls took
    # seconds).
    volumes = np.stack([[k.volumes[name][j] for j in range(len(pixels))] for name, _, _ in rows])
    grid = np.broadcast_to(volumes[:, :, None, :], volumes.shape[:2] + (len(d), volumes.shape[-1]))
    densities = np.asarray(fj.kde_pdf(grid, np.broadcast_to(d, grid.shape[:-1]), config))
    fig, axes = plt.subplots(3, len(pixels), figsize=(3.2 * len(pixels), 6.6), sharex=True)
    for j, (y, x) in enumerate(pixels):
        for i, (_, colour, label) in enumerate(rows):
            f = densities[i, j]
            ax = axes[i, j]
            ax.plot(d, f, color=colour)
            ax.axvline(float(k.gt[y, x]), color="k", ls="--", lw=1)
            ax.set_xscale("log")
            if j == 0:
                ax.set_ylabel(f"{label}\ndensity")
            if i == 0:
                ax.set_title(f"pixel {'ABCD'[j]} ({x}, {y}), gt {k.gt[y, x]:.2f} m")
        axes[-1, j].set_xlabel("depth (m)")
    fig.suptitle(f"KDE depth densities at keyframe {k.name} after {k.frames_fused} reference frames")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


VOLUME_STYLE = {
    "network": ("tab:red", "Network"),
    "photometric": ("tab:green", "Photometric"),
    "fused": ("tab:blue", "Fused"),
}


def _reliability_figure(result: EvaluationResult, path: Path):
    """Accuracy against confidence (pooled over keyframes) of each volume's largest bin, and the diagonal."""
    from .probabilistic import ece_from_sums, pool_probabilistic_sums

    fig, ax = plt.subplots(figsize=(6.2, 4.6))
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1, label="calibrated")
    for volume, (colour, label) in VOLUME_STYLE.items():
        sums = [k.probabilistic_sums[volume] for k in result.keyframes if volume in k.probabilistic_sums]
        if not sums:
            continue
        pooled = pool_probabilistic_sums(sums)["reliability"]
        count = np.asarray(pooled["count"])
        ok = count > 0
        acc = np.asarray(pooled["correct"])[ok] / count[ok]
        conf = np.asarray(pooled["confidence"])[ok] / count[ok]
        e = ece_from_sums({k: np.asarray(v) for k, v in pooled.items()})
        ax.plot(conf, acc, "o-", color=colour, ms=3, label=f"{label} (ECE {e:.3f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence (largest bin probability)")
    ax.set_ylabel("accuracy (GT in that bin)")
    ax.set_title("reliability, all keyframes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _sparsification_figure(result: EvaluationResult, path: Path):
    """Mean L1-rel of the remaining pixels against the fraction removed (by std, and the oracle)."""
    from .probabilistic import SPARSIFICATION_STEPS

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for row, (colour, label) in VOLUME_STYLE.items():
        key = ("fusion", row)
        curves = [k.sparsification[key] for k in result.keyframes if key in k.sparsification]
        if not curves:
            continue
        by_std = np.nanmean([c["std"] for c in curves], axis=0)
        oracle = np.nanmean([c["oracle"] for c in curves], axis=0)
        a = np.nanmean(
            [k.probabilistic[key]["ause_l1_rel"] for k in result.keyframes if key in k.probabilistic]
        )
        ax.plot(SPARSIFICATION_STEPS, by_std, color=colour, label=f"{label}, by std (AUSE {a:.3f})")
        ax.plot(SPARSIFICATION_STEPS, oracle, color=colour, ls=":", label=f"{label}, oracle")
    ax.set_xlabel("fraction of pixels removed (most uncertain first)")
    ax.set_ylabel("L1-rel of the remaining pixels")
    ax.set_title("sparsification (mean over keyframes)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write_report(
    result: EvaluationResult, sequence: str, config: fj.FusionConfig, out_dir: Path, *, figures: bool = True
) -> Path:
    """Write tables.md, metrics.json and (``figures``) the figures into ``out_dir`` atomically
    (``atomic_dir``)."""
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        (tmp / "tables.md").write_text(markdown_tables(result, sequence) + "\n")
        metrics = json.dumps(metrics_json(result, sequence), indent=1, allow_nan=False)
        (tmp / "metrics.json").write_text(metrics + "\n")
        if figures and result.keyframes:
            picks = sorted({0, len(result.keyframes) // 2, len(result.keyframes) - 1})
            for j in picks:
                _depth_figure(result, j, tmp / f"depth_keyframe{j:02d}.png")
            _pdf_figure(result, config, tmp / "pdfs.png")
            _reliability_figure(result, tmp / "reliability.png")
            _sparsification_figure(result, tmp / "sparsification.png")
    return out_dir


def combined_table(metrics: list[dict]) -> str:
    """One row per sequence (metrics.json dicts, ``metrics_json``): Table 1's L1-rel of each input and the
    fused system's L1-rel, L2-rel and RMSE, with the paper's Fused row beside where it has the sequence."""
    head = (
        "| Sequence | Frames | Keyframes | Network L1-rel | Photometric L1-rel | Fused L1-rel | Fused L2-rel "
        "| Fused RMSE | paper Fused L1-rel | paper L2-rel | paper RMSE | wall time (s) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for m in metrics:
        fusion = m["fusion"]
        ref = PAPER.get(m["sequence"], {}).get(("fusion", "fused"))
        paper = " | ".join(f"{x:.3f}" for x in ref) if ref else "- | - | -"
        lines.append(
            f"| {m['sequence']} | {m['frames']} | {m['keyframes']} | {_f(fusion['network']['l1_rel'])} "
            f"| {_f(fusion['photometric']['l1_rel'])} | {_f(fusion['fused']['l1_rel'])} "
            f"| {_f(fusion['fused']['l2_rel'])} | {_f(fusion['fused']['rmse'])} | {paper} "
            f"| {m['wall_time_s']:.1f} |"
        )
    return "\n".join(lines)
