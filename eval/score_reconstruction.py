"""`python -m eval.score_reconstruction OUT DVMVS`: score a `fusion-jax reconstruct` folder with GT depth.

The command itself never sees ground truth; this reads its ``depth/<stem>.npy`` keyframe maps, the
DeepVideoMVS folder's GT depth through ``load_dvmvs`` (same crop and resize as the command, at the
resolution its summary.json records) and prints the metrics of ``eval.metrics`` (mean over keyframes and
pooled over all their valid pixels), the PLY's point count and the command's wall time, as JSON.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

import fusion_jax as fj
from fusion_jax.data import DataError, atomic_file, load_dvmvs

from .metrics import average_metrics, depth_metrics, error_sums, pooled_metrics
from .provenance import provenance


def ply_vertex_count(path: Path) -> int:
    """The ``element vertex N`` of a PLY header."""
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("ascii", "replace").strip()
            if line.startswith("element vertex"):
                return int(line.split()[2])
            if line == "end_header":
                break
    raise DataError(f"no vertex element in {path}")


def score(out: Path, dvmvs: Path, max_stds: tuple[float, ...] = (0.1, 0.2, 0.3, 0.5, 1.0)) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    width, height = summary["settings"]["resolution"]
    frames = load_dvmvs(dvmvs, config=fj.FusionConfig(width=width, height=height)).frames
    gt = {f.name: f.depth for f in frames}
    per, sums = [], []
    kept = {m: [] for m in max_stds}
    for kf in summary["keyframes"]:
        depth = np.load(out / "depth" / f"{kf['stem']}.npy")
        std = np.load(out / "uncertainty" / f"{kf['stem']}.npy")
        g = gt[kf["stem"]]
        per.append(depth_metrics(depth, g))
        sums.append(error_sums(depth, g))
        for m in max_stds:  # the cloud's filter (std <= max_std) applied to the scored pixels
            kept[m].append(error_sums(depth, np.where(std <= m, g, 0.0)))
    n_all = sum(s["n"] for s in sums)
    return {
        "keyframes": len(per),
        "frames": summary["frames"],
        "mean_over_keyframes": average_metrics(per),
        "pooled": pooled_metrics(sums),
        "by_max_std": {
            str(m): {
                "kept_fraction": sum(s["n"] for s in kept[m]) / max(n_all, 1),
                "l1_rel": pooled_metrics(kept[m])["l1_rel"],
            }
            for m in max_stds
        },
        "l1_rel_per_keyframe": [round(m["l1_rel"], 4) for m in per],
        "ply_points": ply_vertex_count(out / "cloud.ply"),
        "summary_points": summary["points"],
        "command_total_s": summary["timings_s"]["total"],
        "timings_s": summary["timings_s"],
    }


def _settings(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text()).get("settings", {})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m eval.score_reconstruction", description=__doc__.splitlines()[0]
    )
    p.add_argument("out", help="the output folder of fusion-jax reconstruct")
    p.add_argument("dvmvs", help="the DeepVideoMVS folder it was run on (for its GT depth)")
    p.add_argument("--json", type=Path, default=None, help="also write the result here (results/*.json)")
    args = p.parse_args(argv)
    try:
        result = score(Path(args.out), Path(args.dvmvs))
    except (DataError, OSError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result["command"] = shlex.join(["python", "-m", "eval.score_reconstruction", *(argv or sys.argv[1:])])
    result["reconstruction"] = {"images": str(args.dvmvs), "settings": _settings(Path(args.out))}
    result.update(provenance(result["command"]))  # command, machine, commit, dirty, versions
    if args.json is not None:
        with atomic_file(args.json) as tmp:
            tmp.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
