"""`python -m eval.colmap_reconstruction`: `fusion-jax reconstruct` on a real COLMAP model and with no
poses at all, scored against the HoloLens ground truth (results/reconstruction_colmap.json).

1. ``--frames`` consecutive HoloLens images (DeepVideoMVS folder ``dvmvs_000``) are copied into a
   temporary scene folder, and pycolmap's SfM (``fusion_jax.data.run_sfm``: SIFT, sequential matching,
   incremental mapping, one camera per image) writes a binary COLMAP model of them.
2. ``colmap``: ``fusion-jax reconstruct IMAGES --poses MODEL`` on that model (no conversion step).
3. ``pose_free``: ``fusion-jax reconstruct IMAGES`` with no poses (the command runs SfM itself).

Scores (the command sees no ground truth): keyframe L1-rel = median |s d - d_gt| / d_gt per keyframe
(mean over keyframes), after the one global scale s that best aligns SfM units to metres (the median of
d_gt / d over every valid keyframe pixel); the mesh's precision / recall / F-score at 5 cm against a
TSDF mesh of the ground-truth depth of the same keyframes (``fusion_jax.data._mesh.tsdf_mesh`` with the GT
poses), both sampled with ``POINTS`` points each (Open3D's uniform sampling): precision = the fraction of
the mesh's samples within 5 cm of the GT mesh's, recall the reverse.

- Alignment: the similarity SfM -> GT world of the poses of every frame the command used (``align_poses``):
  the rotation from the camera orientations, then scale and translation from the centres. A fit of the
  centres alone (Umeyama, the earlier record) leaves the rotation about the trajectory's long axis
  unconstrained: the 50 frames move along a short, nearly straight path, and the centre-only fit's
  median camera rotation error (the record's ``centre_only``: 3.4 degrees COLMAP model, 3.6 pose-free,
  against 1.0 and 0.8 here) moves a surface 2.5 m away by 15 cm, three times the threshold.
- Region: as the ScanNet-style 3D protocols, only predicted samples the ground truth observed count for
  precision: those that project onto a pixel with GT depth in at least one keyframe (the HoloLens depth
  sensor leaves part of the colour image without depth; ``observed_fraction`` is the share of the mesh's
  samples kept). No occlusion test: a surface behind the GT one still counts as an error.
  ``precision_all`` is the precision over all samples.
- Ceiling: ``gt_depth_on_these_poses`` is the same score for the GT depth (in model units, d_gt / s)
  meshed on the command's poses: what a perfect depth map would get with the SfM poses' errors.
- ``by_fused_max_std``: the mesh rebuilt from the command's depth and std maps with the surface where the
  fused std / depth is <= each value (the command's default is ``MESH_STD_FACTOR`` x --max-std).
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
from fusion_jax.data import atomic_file, load_dvmvs, read_colmap_model, run_sfm

from .metrics import depth_metrics

THRESHOLD_M = 0.05
POINTS = 200_000
FUSED_MAX_STDS = (0.1, 0.2, 0.3)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum || s R src + t - dst ||^2 (Umeyama 1991): kept for the record's
    ``centre_only`` diagnostic (the alignment of the earlier records)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / np.mean(np.sum(a**2, axis=1)))
    return s, r, md - s * r @ ms


def align_poses(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) taking camera-to-world poses ``src`` (N, 4, 4) onto ``dst``: R the rotation nearest to
    sum_i R_dst,i R_src,i^T (the chordal mean of the orientation differences), then s and t minimising
    sum || s R c_src,i + t - c_dst,i ||^2 over the camera centres."""
    m = np.einsum("nij,nkj->ik", dst[:, :3, :3], src[:, :3, :3])
    u, _, vt = np.linalg.svd(m)
    r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    cs, cd = src[:, :3, 3], dst[:, :3, 3]
    a, b = cs - cs.mean(0), cd - cd.mean(0)
    s = float(np.sum((a @ r.T) * b) / np.sum(a * a))
    return s, r, cd.mean(0) - s * r @ cs.mean(0)


def rotation_errors_deg(r: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The angle between R R_src,i and R_dst,i per pose, degrees."""
    rel = np.einsum("ij,njk,nlk->nil", r, src[:, :3, :3], dst[:, :3, :3])
    cos = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def observed(points: np.ndarray, valids, poses, intrinsics) -> np.ndarray:
    """Which world points project onto a pixel with ground truth (``valids[i]``) in at least one view
    (nearest pixel; pixel centres at integer coordinates, as ``Intrinsics``)."""
    seen = np.zeros(len(points), bool)
    for valid, pose, k in zip(valids, poses, intrinsics, strict=True):
        cam = (points - pose[:3, 3]) @ pose[:3, :3]
        z = cam[:, 2]
        zs = np.where(z > 0, z, 1.0)
        u = np.rint(float(k.fx) * cam[:, 0] / zs + float(k.cx))
        v = np.rint(float(k.fy) * cam[:, 1] / zs + float(k.cy))
        h, w = valid.shape
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        i = np.nonzero(inside)[0]
        seen[i[valid[v[i].astype(int), u[i].astype(int)]]] = True
    return seen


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
    from fusion_jax.cli import MESH_STD_FACTOR
    from fusion_jax.data._mesh import inverse_variance_weights, read_mesh_ply, tsdf_mesh, weight_threshold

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
    # The SfM frame -> GT world: the similarity of the poses of every frame the command used.
    sfm_poses = _poses_of(out, summary)
    common = [s for s in sfm_poses if s in frames]
    src = np.stack([sfm_poses[s] for s in common])
    dst = np.stack([frames[s].world_from_camera for s in common])
    s, r, t = align_poses(src, dst)
    centre_err = s * src[:, :3, 3] @ r.T + t - dst[:, :3, 3]
    result["similarity_scale"] = s
    result["camera_centre_rmse_m"] = float(np.sqrt(np.mean(np.sum(centre_err**2, axis=1))))
    result["rotation_error_deg_median"] = float(np.median(rotation_errors_deg(r, src, dst)))
    cs, cr, _ = umeyama(src[:, :3, 3], dst[:, :3, 3])
    result["centre_only"] = {  # the earlier records' alignment, for comparison
        "similarity_scale": cs,
        "rotation_error_deg_median": float(np.median(rotation_errors_deg(cr, src, dst))),
    }
    if not (out / "mesh.ply").is_file():
        result["mesh"] = {"triangles": 0, "precision": 0.0, "recall": 0.0, "f_score": 0.0, "note": "no mesh"}
        return result

    def to_gt(v):
        return s * np.asarray(v) @ r.T + t

    valids = [g > 0 for g in gts]
    gt_poses = [frames[x].world_from_camera for x in stems]
    gt_ks = [frames[x].intrinsics for x in stems]
    images = [frames[x].image for x in stems]
    gv, gtri, _, _ = tsdf_mesh(
        gts, images, valids, gt_poses, gt_ks, min_weight=0.5, voxel_size=None, max_depth=config.max_depth
    )
    gt_pts = _sample(gv, gtri, POINTS)

    def scores(vertices, triangles) -> dict:
        if not len(triangles):
            return {"triangles": 0, "precision": 0.0, "recall": 0.0, "f_score": 0.0}
        pts = _sample(to_gt(vertices), triangles, POINTS)
        seen = observed(pts, valids, gt_poses, gt_ks)
        return {
            "triangles": len(triangles),
            **f_score(pts[seen], gt_pts, THRESHOLD_M),
            "observed_fraction": float(seen.mean()),
            "precision_all": f_score(pts, gt_pts, THRESHOLD_M)["precision"],
        }

    vertices, triangles, _ = read_mesh_ply(out / "mesh.ply")
    # The same TSDF from the command's own maps (model units), for the ceiling and the threshold sweep.
    unit = summary["scale"].get("pose_units_per_mapped_unit", 1.0)
    lo, hi = (
        summary["settings"]["config"]["min_depth"] * unit,
        summary["settings"]["config"]["max_depth"] * unit,
    )
    stds = [np.load(out / "uncertainty" / f"{x}.npy").astype(np.float64) for x in stems]
    ks = [fj.Intrinsics(*kf["intrinsics"][:4]) for kf in summary["keyframes"]]
    poses = [sfm_poses[x] for x in stems]
    weights = [
        inverse_variance_weights(d, sd, (d > lo) & (d < hi)) for d, sd in zip(depths, stds, strict=True)
    ]

    def rebuilt(ds, ws, min_weight):
        v, tri, _, _ = tsdf_mesh(ds, images, ws, poses, ks, min_weight=min_weight, max_depth=hi)
        return scores(v, tri)

    result["mesh"] = {
        "vertices": len(vertices),
        **scores(vertices, triangles),
        "gt_triangles": len(gtri),
        "threshold_m": THRESHOLD_M,
        "default_fused_max_std": MESH_STD_FACTOR * summary["settings"]["max_relative_std"],
        "gt_depth_on_these_poses": rebuilt([g / s for g in gts], valids, 0.5),
        "by_fused_max_std": {
            str(m): rebuilt(depths, weights, weight_threshold(1.0 / (1.0 + m))) for m in FUSED_MAX_STDS
        },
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
