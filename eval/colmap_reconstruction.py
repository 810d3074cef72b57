"""`python -m eval.colmap_reconstruction`: `fusion-jax reconstruct` on a real COLMAP model and with no
poses at all, scored against the HoloLens ground truth (results/reconstruction_colmap.json).

1. ``--frames`` consecutive HoloLens images (DeepVideoMVS folder ``dvmvs_000``) are copied into a
   temporary scene folder, and pycolmap's SfM (``fusion_jax.data.run_sfm``: SIFT, sequential matching,
   incremental mapping, one camera per image) writes a binary COLMAP model of them.
2. ``colmap``: ``fusion-jax reconstruct IMAGES --poses MODEL`` on that model (no conversion step).
3. ``pose_free``: ``fusion-jax reconstruct IMAGES`` with no poses (the command runs SfM itself).

Scores (the command sees no ground truth): keyframe L1-rel = median |s d - d_gt| / d_gt per keyframe
(mean over keyframes), after the one global scale s that best aligns SfM units to metres (the median of
d_gt / d over every valid keyframe pixel); the mesh's precision / recall / F-score at 5 cm against a TSDF
mesh of the ground-truth depth of the same keyframes (``fusion_jax.data._mesh.tsdf_mesh`` with the GT
poses), after the similarity transform (Umeyama) from the SfM camera centres to the GT ones; both
meshes sampled with ``POINTS`` points each (Open3D's uniform sampling).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import fusion_jax as fj
from fusion_jax.data import Fit, atomic_file, load_dvmvs, read_colmap_model, read_intrinsics, run_sfm

from .metrics import depth_metrics

THRESHOLD_M = 0.05
POINTS = 200_000


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum || s R src + t - dst ||^2 (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / np.mean(np.sum(a**2, axis=1)))
    return s, r, md - s * r @ ms


def f_score(pred_pts: np.ndarray, gt_pts: np.ndarray, threshold: float) -> dict:
    from scipy.spatial import cKDTree

    p = float(np.mean(cKDTree(gt_pts).query(pred_pts)[0] < threshold))
    r = float(np.mean(cKDTree(pred_pts).query(gt_pts)[0] < threshold))
    return {"precision": p, "recall": r, "f_score": 0.0 if p + r == 0 else 2 * p * r / (p + r)}


def _sample(vertices, triangles, n: int) -> np.ndarray:
    from fusion_jax.data._mesh import _open3d

    o3d = _open3d()
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles)
    )
    return np.asarray(mesh.sample_points_uniformly(n).points)


def score(out: Path, dvmvs: Path, names: list[str]) -> dict:
    from fusion_jax.data._mesh import read_mesh_ply, tsdf_mesh

    summary = json.loads((out / "summary.json").read_text())
    width, height = summary["settings"]["resolution"]
    config = fj.FusionConfig(width=width, height=height)
    frames = {f.name: f for f in load_dvmvs(dvmvs, config=config).frames if f"{f.name}.jpg" in names}
    stems = [kf["stem"] for kf in summary["keyframes"]]
    depths = [np.load(out / "depth" / f"{s}.npy").astype(np.float64) for s in stems]
    gts = [frames[s].depth for s in stems]
    ratios = np.concatenate([g[g > 0] / d[g > 0] for d, g in zip(depths, gts, strict=True)])
    scale = float(np.median(ratios))
    per = [
        depth_metrics((scale * d).astype(np.float32), g)["l1_rel"] for d, g in zip(depths, gts, strict=True)
    ]
    result = {
        "frames": summary["frames"],
        "dropped": summary["dropped"],
        "views": summary["views"],
        "keyframes": len(stems),
        "frames_fused_per_keyframe": [kf["frames_fused"] for kf in summary["keyframes"]],
        "depth_scale_to_metres": scale,
        "keyframe_l1_rel_mean": float(np.mean(per)),
        "keyframe_l1_rel": [round(v, 4) for v in per],
        "points": summary["points"],
        "timings_s": summary["timings_s"],
    }
    # The SfM frame -> GT world: the similarity of the camera centres of every frame the command used.
    sfm_poses = _poses_of(out, summary)
    common = [s for s in sfm_poses if s in frames]
    src = np.stack([sfm_poses[s][:3, 3] for s in common])
    dst = np.stack([frames[s].world_from_camera[:3, 3] for s in common])
    s, r, t = umeyama(src, dst)
    result["similarity_scale"] = s
    result["camera_centre_rmse_m"] = float(np.sqrt(np.mean(np.sum((s * src @ r.T + t - dst) ** 2, axis=1))))
    if not (out / "mesh.ply").is_file():
        result["mesh"] = {"triangles": 0, "precision": 0.0, "recall": 0.0, "f_score": 0.0, "note": "no mesh"}
        return result
    vertices, triangles, _ = read_mesh_ply(out / "mesh.ply")
    vertices = s * np.asarray(vertices) @ r.T + t
    k = Fit.centre_crop(540, 360, width, height).intrinsics(read_intrinsics(dvmvs / "K.txt"))
    gv, gtri, _, _ = tsdf_mesh(
        gts,
        [frames[s].image for s in stems],
        [g > 0 for g in gts],
        [frames[s].world_from_camera for s in stems],
        [k] * len(stems),
        voxel_size=None,
        max_depth=config.max_depth,
    )
    result["mesh"] = {
        "vertices": len(vertices),
        "triangles": len(triangles),
        "gt_triangles": len(gtri),
        **f_score(_sample(vertices, triangles, POINTS), _sample(gv, gtri, POINTS), THRESHOLD_M),
        "threshold_m": THRESHOLD_M,
    }
    return result


def _poses_of(out: Path, summary: dict) -> dict[str, np.ndarray]:
    """Camera-to-world poses by stem of the model the run used (its sparse/ copy, or --poses)."""
    model_dir = out / "sparse" if (out / "sparse").is_dir() else Path(summary["poses"])
    model = read_colmap_model(model_dir)
    return {Path(name).stem: im.world_from_camera for name, im in model.images.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m eval.colmap_reconstruction", description=__doc__.splitlines()[0]
    )
    p.add_argument(
        "dvmvs", type=Path, help="the HoloLens DeepVideoMVS folder (shared/data/hololens/dvmvs_000)"
    )
    p.add_argument("--first", type=int, default=100, help="first frame index")
    p.add_argument("--frames", type=int, default=50, help="consecutive frames")
    p.add_argument("--json", type=Path, default=Path("results/reconstruction_colmap.json"))
    p.add_argument("--keep", type=Path, default=None, help="keep the scene and outputs here")
    args = p.parse_args(argv)
    names = sorted(q.name for q in (args.dvmvs / "images").iterdir())[args.first : args.first + args.frames]
    work = Path(tempfile.mkdtemp(prefix="colmap_eval_")) if args.keep is None else args.keep
    images = work / "hololens" / "images"
    images.mkdir(parents=True, exist_ok=True)
    for n in names:
        shutil.copy(args.dvmvs / "images" / n, images / n)
    t0 = time.perf_counter()
    model, registered = run_sfm(images, names, work / "sfm", matching="sequential", camera_mode="per-image")
    sfm_s = time.perf_counter() - t0
    fusion = [
        sys.executable,
        "-m",
        "fusion_jax.cli",
        "reconstruct",
        str(images),
        "--no-progress",
        "--overwrite",
    ]
    runs = {
        "colmap": [*fusion, "--poses", str(model), "--skip-unposed", "--out", str(work / "out_colmap")],
        "pose_free": [
            *fusion,
            "--matching",
            "sequential",
            "--sfm-camera",
            "per-image",
            "--out",
            str(work / "out_sfm"),
        ],
    }
    result = {
        "scene": f"hololens/dvmvs_000 frames {args.first}..{args.first + len(names) - 1}",
        "model": {
            "made_by": "pycolmap SfM (run_sfm: SIFT, sequential matching, incremental mapping), one camera "
            "per image, binary",
            "registered": registered,
            "cameras": len({im.camera for im in read_colmap_model(model).images.values()}),
            "seconds": round(sfm_s, 1),
        },
    }
    for name, cmd in runs.items():
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return 1
        out = Path(cmd[cmd.index("--out") + 1])
        result[name] = {
            "command": shlex.join(["fusion-jax", *cmd[3:]]),
            "stderr": proc.stderr.strip(),
            **score(out, args.dvmvs, names),
        }
    from .provenance import command_line, provenance

    result.update(provenance(command_line("eval.colmap_reconstruction", argv)))
    with atomic_file(args.json) as tmp:
        tmp.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
