"""The ``fusion-jax`` console command: ``fusion-jax reconstruct IMAGES [--poses POSES] [options]``.

IMAGES is an image folder, a DeepVideoMVS folder or a video file. Without ``--poses`` (and not a
DeepVideoMVS folder) the poses come from pycolmap's structure from motion (``fusion_jax.data._sfm``).
Writes into ``--out`` (all at once, through ``atomic_dir``; an error or Ctrl-C leaves it unchanged; an
existing folder is replaced only with ``--overwrite``):

    depth/<stem>.npy           float32, the poses' units     depth/<stem>.png        uint16, units / 1000
    uncertainty/<stem>.npy     float32 std, same units       uncertainty/<stem>.png  uint16, units / 1000
    preview/<stem>.png         image | depth | std, coloured (turbo), with colour scales under them
    cloud.ply                  binary little-endian x y z, red green blue, confidence = 1 / (1 + std / depth)
    mesh.ply                   TSDF mesh of the keyframe depth maps, vertex colours (unless --no-mesh)
    recording.rrd              a rerun recording: cameras, images, depth, uncertainty, cloud, mesh
    sparse/                    the SfM model (COLMAP binary), when poses came from SfM
    frames/                    the video frames SfM used, when IMAGES is a video
    summary.json               frames, keyframes, points, timings, settings

Bad input gets ``error: <one line>`` on stderr and exit code 2; Ctrl-C exit code 130. An empty or
nearly empty cloud is a ``warning:`` line on stderr naming the reason and the option to change.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ._camera import Intrinsics
from ._config import FusionConfig
from ._likelihood import PaperLikelihood
from ._pose import NoPoseRefinement, RotationRefinement
from ._prior import uniform_prior
from ._reconstruct import PriorModel, keep_mask, point_cloud, reconstruct, shipped_network_prior
from ._regularisers import NormalRegulariser, TVRegulariser
from ._scale import FixedScale
from ._solvers import StencilNewton
from ._views import DEFAULT_REFERENCES, select_views
from .data import POSE_FORMATS, DataError, atomic_dir, list_images, load_posed_images
from .data._ply import write_ply
from .data._sfm import CAMERA_MODES, MATCHING, resolve_matching, run_sfm
from .data._video import is_video, video_frames

# std / depth: relative, so the same default holds for a model in metres or in COLMAP's arbitrary units.
DEFAULT_MAX_STD = 0.1
# The mesh's default: a voxel's fused std / depth <= this x --max-std. The TSDF averages the keyframes
# (inverse-variance weights), so it can keep what one pixel's std would drop from the cloud. Chosen on the
# HoloLens record (results/reconstruction_colmap.json mesh.by_fused_max_std, eval.colmap_reconstruction),
# not on TUM, when it was made at lambda 10: 0.2 kept 0.1's precision with three times its recall; 0.3
# added recall for a lower precision and more than twice the triangles (the record's sweep, rerun at the
# shipped settings, has the current numbers).
MESH_STD_FACTOR = 2.0
FEW_POINTS = 0.01  # a cloud with fewer than this fraction of the keyframe pixels gets a warning
GENERIC_FOLDERS = {"images", "image", "rgb", "color", "colour", "frames", "input", "imgs", "undistorted"}
VIEWS = ("auto", "sequence", "covisible")
BAR = 14  # preview: rows of colour scale under the depth and std panels


def _resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m or int(m[1]) < 8 or int(m[2]) < 8:
        raise argparse.ArgumentTypeError(f"--resolution must be WIDTHxHEIGHT (at least 8x8), got {text!r}")
    return int(m[1]), int(m[2])


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
        return value

    return parse


def _confidence(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a confidence in (0, 1), got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2 (not the usage dump); subcommands inherit it."""

    def error(self, message):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="fusion-jax", description="Dense keyframe depth from posed RGB images.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser(
        "reconstruct",
        help="depth, uncertainty, a point cloud and a mesh from images or a video",
        description="Keyframe depth and uncertainty maps, a fused point cloud, a TSDF mesh and a 3D view "
        "of PNG or JPG images or a video (centre-cropped to 4:3, resized to 256x192). Poses from a file, "
        "a COLMAP model, or structure from motion when none are given. No ground truth is used.",
    )
    r.add_argument(
        "images",
        nargs="+",
        help="image folder, video file, or (for --format dvmvs) the DeepVideoMVS folder; several: one scene "
        "each, into OUT/<scene name>, a relative --poses / --intrinsics taken from each (e.g. ../traj.txt)",
    )
    r.add_argument(
        "--poses",
        default=None,
        help="trajectory / matrices file or COLMAP model folder (text or binary); none: SfM with pycolmap",
    )
    r.add_argument(
        "--format",
        default=None,
        choices=POSE_FORMATS,
        help="pose format (default: dvmvs for a folder with images/, poses.txt and K.txt, colmap when "
        "--poses is a folder, otherwise tum or matrices by the numbers per line)",
    )
    r.add_argument(
        "--intrinsics", default=None, help="K.txt: a 3x3 matrix or 'fx fy cx cy' (original images)"
    )
    for name in ("fx", "fy", "cx", "cy"):
        r.add_argument(f"--{name}", type=float, default=None, help=f"{name} in pixels of the original images")
    r.add_argument(
        "--distortion",
        type=float,
        nargs="+",
        default=None,
        help="OpenCV k1 k2 p1 p2 [k3 [k4 k5 k6]]: undistort first",
    )
    r.add_argument(
        "--world-to-camera", action="store_true", help="--format matrices holds world-to-camera matrices"
    )
    r.add_argument(
        "--skip-unposed", action="store_true", help="leave out images with no pose (default: error)"
    )
    r.add_argument("--out", default=None, help="output folder (default: results/reconstruction/<scene>)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    r.add_argument(
        "--max-std",
        type=_positive(float),
        default=DEFAULT_MAX_STD,
        help=f"keep cloud points with std / depth <= this (relative; default {DEFAULT_MAX_STD})",
    )
    r.add_argument(
        "--views",
        default="auto",
        choices=VIEWS,
        help="keyframes and the frames each fuses: sequence (inlier policy, video-rate frames), covisible "
        "(shared 3D points of the COLMAP / SfM model, as multi-view stereo); auto: covisible for COLMAP "
        "and SfM input, sequence otherwise",
    )
    r.add_argument(
        "--references",
        type=_positive(int),
        default=DEFAULT_REFERENCES,
        help=f"--views covisible: frames fused per keyframe (default {DEFAULT_REFERENCES})",
    )
    r.add_argument(
        "--matching",
        default="auto",
        choices=MATCHING,
        help="SfM feature matching: auto is sequential for a video or many images, exhaustive otherwise",
    )
    r.add_argument(
        "--sfm-camera",
        default="auto",
        choices=CAMERA_MODES,
        help="SfM cameras: single (one for all: video), per-image, auto (COLMAP's: by size and EXIF)",
    )
    r.add_argument("--video-stride", type=_positive(int), default=None, help="video: every N-th frame")
    r.add_argument(
        "--video-fps", type=_positive(float), default=None, help="video: frames at this rate (per second)"
    )
    r.add_argument("--no-mesh", action="store_true", help="no mesh.ply")
    r.add_argument(
        "--voxel-size",
        type=_positive(float),
        default=None,
        help="mesh voxel, the poses' units (default: median keyframe depth / 128, 2 cm at 2.5 m)",
    )
    r.add_argument(
        "--mesh-min-confidence",
        type=_confidence,
        default=None,
        help="mesh: surface where the fused confidence 1 / (1 + std / depth) of the inverse-variance "
        f"weighted TSDF is >= this, in (0, 1) (default 1 / (1 + {MESH_STD_FACTOR:g} x --max-std))",
    )
    r.add_argument("--no-viewer", action="store_true", help="no recording.rrd (rerun 3D view)")
    r.add_argument("--prior", default="network", choices=("network", "uniform"), help="keyframe prior")
    r.add_argument(
        "--no-scale-adapt",
        action="store_true",
        help="keep the network's metric scale (the paper's prior); default: each keyframe estimates the "
        "prior's scale from its frames, so poses in any units work",
    )
    r.add_argument(
        "--no-pose-refinement",
        action="store_true",
        help="fuse every frame at its given pose (the paper's model); default with the network prior: "
        "where the camera barely translates, each frame's rotation relative to its keyframe is refined "
        "photometrically first (fusion_jax.refine_pose)",
    )
    r.add_argument(
        "--resolution", type=_resolution, default=(256, 192), help="keyframe WIDTHxHEIGHT (default 256x192)"
    )
    r.add_argument(
        "--max-frames",
        type=_positive(int),
        default=None,
        help="use only the first N images (video: frames after the stride), before SfM",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument(
        "--ray",
        default=None,
        metavar="auto|ADDRESS",
        help="each scene a Ray task: 'auto' (this machine's cluster, else a new local one) or a cluster "
        "address (HOST:6379, ray://HOST:10001); default: one after another in this process",
    )
    return p


def scene_name(images: str | Path) -> str:
    """The scene a path shows: a video's stem, a folder's name, or its parent's when the folder has a
    generic name (``scene/images``, ``scene/rgb``, ``scene/dense/images`` are all ``scene``)."""
    path = Path(images).resolve()
    if path.is_file():
        return path.stem
    parts = [p for p in path.parts if p not in ("/", "")]
    while len(parts) > 1 and (
        parts[-1].lower() in GENERIC_FOLDERS or parts[-1].lower() in ("dense", "sparse")
    ):
        parts.pop()
    return parts[-1] if parts else "scene"


def out_dir(args) -> Path:
    """--out, or results/reconstruction/<scene name> (``scene_name``)."""
    return Path(args.out) if args.out else Path("results") / "reconstruction" / scene_name(args.images)


def guess_format(images: Path, poses: str | None) -> str | None:
    """dvmvs / colmap / tum / matrices from the files (see ``--format``'s help); None: no poses (SfM)."""
    if poses is None:
        if images.is_dir() and all((images / n).exists() for n in ("images", "poses.txt", "K.txt")):
            return "dvmvs"
        return None
    p = Path(poses)
    if p.is_dir():
        return "colmap"
    if not p.is_file():
        raise DataError(f"pose file not found: {p}")
    for line in p.read_text(errors="replace").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            n = len(line.replace(",", " ").split())
            if n in (8, 16):
                return "tum" if n == 8 else "matrices"
            raise DataError(f"{p}: cannot tell the pose format ({n} numbers per line); give --format")
    raise DataError(f"pose file has no poses: {p}")


def _intrinsics(args) -> Intrinsics | str | None:
    given = [getattr(args, n) for n in ("fx", "fy", "cx", "cy")]
    if args.intrinsics is not None and any(v is not None for v in given):
        raise DataError("give --intrinsics or --fx --fy --cx --cy, not both")
    if args.intrinsics is not None:
        return args.intrinsics
    if any(v is not None for v in given):
        if any(v is None for v in given):
            raise DataError("--fx --fy --cx --cy: give all four")
        if not (given[0] > 0 and given[1] > 0):
            raise DataError(f"--fx and --fy must be positive, got {given[0]} and {given[1]}")
        return Intrinsics(*given)
    return None


def _png16(values: np.ndarray) -> np.ndarray:
    """Metres as uint16 millimetres (0 stays 0; clipped to 65.535 m)."""
    return np.clip(np.round(values * 1000.0), 0, 65535).astype(np.uint16)


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):  # OpenCV reports a failed write by its return value only
        raise OSError(f"could not write {path}")


def _colour(values: np.ndarray, lo: float, hi: float, reverse: bool) -> np.ndarray:
    t = np.clip((np.log(values) - np.log(lo)) / (np.log(hi) - np.log(lo)), 0, 1)
    t = 1 - t if reverse else t
    return cv2.applyColorMap(np.round(t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def _scale_bar(width: int, lo: float, hi: float, reverse: bool, unit: str) -> np.ndarray:
    """A BAR-row colour scale of ``_colour`` (log from lo at the left to hi at the right), labelled."""
    values = np.exp(np.linspace(np.log(lo), np.log(hi), width))[None, :].repeat(BAR // 2, axis=0)
    bar = np.zeros((BAR, width, 3), np.uint8)
    bar[: BAR // 2] = _colour(values, lo, hi, reverse)
    font, scale = cv2.FONT_HERSHEY_PLAIN, 0.6
    left, right = f"{lo:g}", f"{hi:g} {unit}"
    (rw, _), _ = cv2.getTextSize(right, font, scale, 1)
    cv2.putText(bar, left, (1, BAR - 1), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, right, (max(width - rw - 1, 0), BAR - 1), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return bar


STD_RANGE = (1e-3, 1.0)  # preview colour scale of std / depth


def preview(image: np.ndarray, kf, config: FusionConfig, max_std: float) -> np.ndarray:
    """image | depth | std / depth (turbo, log scales; near = red, certain = dark), pixels the cloud leaves
    out dimmed, with a labelled colour scale under the depth and std panels."""
    bgr = cv2.cvtColor(np.round(image * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    depth = _colour(kf.depth, config.min_depth, config.max_depth, reverse=True)
    relative = np.maximum(kf.std / np.maximum(kf.depth, 1e-12), STD_RANGE[0])
    std = _colour(relative, *STD_RANGE, reverse=False)
    std[~keep_mask(kf, config, max_std)] //= 3
    w = config.width
    bars = np.concatenate(
        [
            np.zeros((BAR, w, 3), np.uint8),
            _scale_bar(w, config.min_depth, config.max_depth, True, "depth"),
            _scale_bar(w, *STD_RANGE, False, "std/d"),
        ],
        axis=1,
    )
    return np.concatenate([np.concatenate([bgr, depth, std], axis=1), bars], axis=0)


def write_outputs(tmp: Path, result, posed, xyz, rgb, conf, max_std: float, unit: float = 1.0) -> None:
    """The keyframe maps, previews and cloud into ``tmp`` (the atomic_dir's temporary folder). ``unit``:
    the poses' units per unit of the mapped depths (``pose_unit_scale``); maps are written in the poses'
    units."""
    for sub in ("depth", "uncertainty", "preview"):
        (tmp / sub).mkdir()
    config = result.config
    for kf in result.keyframes:
        stem = posed.names[kf.index]
        depth, std = (kf.depth * unit).astype(np.float32), (kf.std * unit).astype(np.float32)
        np.save(tmp / "depth" / f"{stem}.npy", depth)
        np.save(tmp / "uncertainty" / f"{stem}.npy", std)
        _imwrite(tmp / "depth" / f"{stem}.png", _png16(depth))
        _imwrite(tmp / "uncertainty" / f"{stem}.png", _png16(std))
        _imwrite(tmp / "preview" / f"{stem}.png", preview(posed.images[kf.index], kf, config, max_std))
    write_ply(tmp / "cloud.ply", xyz, rgb, conf)


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def cloud_warning(result, points: int, max_std: float) -> str | None:
    """The reason an empty or nearly empty cloud is so, and the option to change; None if it is not."""
    config = result.config
    total = sum(kf.depth.size for kf in result.keyframes)
    if points >= FEW_POINTS * total:
        return None
    lo, hi = config.min_depth * (1 + 1e-4), config.max_depth * (1 - 1e-4)
    depth = np.concatenate([kf.depth.ravel() for kf in result.keyframes])
    std = np.concatenate([kf.std.ravel() for kf in result.keyframes])
    outside = ~((depth > lo) & (depth < hi))
    uncertain = ~outside & (std > max_std * depth)
    reasons = []
    if outside.mean() > 0.5:
        reasons.append(
            f"{outside.mean():.0%} of the depths are at the ends of the depth range "
            f"{config.min_depth:g}-{config.max_depth:g} (the poses' units may not be metres: give poses "
            f"in metres)"
        )
    if uncertain.sum() > 0:
        reasons.append(f"{uncertain.mean():.0%} have std / depth > {max_std:g} (raise --max-std)")
    return f"the cloud has {points} of {total} keyframe pixels: " + "; ".join(reasons or ["no pixel kept"])


def _intrinsics_list(k: Intrinsics) -> list[float]:
    return [float(v) for v in (k.fx, k.fy, k.cx, k.cy)]


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out} is a file")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise DataError(f"{out} exists; pass --overwrite to replace it, or --out another folder")


def _structure_from_motion(args, images: Path, work: Path) -> dict:
    """Poses by SfM: the image folder, model and settings the load needs (``run_reconstruct``)."""
    video = is_video(images)
    if video:
        image_dir = work / "frames"
        names, rate = video_frames(
            images, image_dir, stride=args.video_stride, fps=args.video_fps, max_frames=args.max_frames
        )
    else:
        image_dir = images
        names = [p.name for p in list_images(images)][: args.max_frames]
        rate = None
    matching = resolve_matching(args.matching, len(names), video)
    camera = args.sfm_camera if args.sfm_camera != "auto" or not video else "single"
    t0 = time.perf_counter()
    model, registered = run_sfm(image_dir, names, work / "sfm", matching=matching, camera_mode=camera)
    return {
        "image_dir": image_dir,
        "model": model,
        "video": video,
        "record": {
            "images": len(names),
            "registered": registered,
            "matching": matching,
            "camera_mode": camera,
            "video_fps": rate,
            "seconds": round(time.perf_counter() - t0, 3),
        },
    }


def run_reconstruct(args) -> int:
    start = time.perf_counter()
    images = Path(args.images)
    out = out_dir(args)
    _check_out(out, args.overwrite)
    if not images.exists():
        raise DataError(f"not found: {images}")
    video = is_video(images)
    if video and args.poses is not None:
        raise DataError(f"{images} is a video: its poses come from SfM, so give no --poses")
    if (args.video_stride or args.video_fps) and not video:
        raise DataError(f"--video-stride / --video-fps apply to a video file, and {images} is not one")
    fmt = args.format or (None if video else guess_format(images, args.poses))
    width, height = args.resolution
    config = FusionConfig(width=width, height=height)
    with tempfile.TemporaryDirectory(prefix="fusion_jax_sfm_") as work:
        sfm = _structure_from_motion(args, images, Path(work)) if fmt is None else None
        posed = load_posed_images(
            images if sfm is None else sfm["image_dir"],
            args.poses if sfm is None else sfm["model"],
            format=fmt or "colmap",
            intrinsics=_intrinsics(args),
            distortion=args.distortion,
            world_to_camera=args.world_to_camera,
            config=config,
            skip_unposed=args.skip_unposed or sfm is not None,
            max_frames=args.max_frames,
            # Only on a terminal (tqdm clears it there): a captured stderr holds just the error line.
            progress=not args.no_progress and sys.stderr.isatty(),
        )
        if sfm is not None:  # frames SfM did not register are skipped and counted
            unregistered = sfm["record"]["images"] - sfm["record"]["registered"]
            posed = dataclasses.replace(
                posed, dropped={"unregistered_by_sfm": unregistered} if unregistered else {}
            )
        if len(posed) < 2:
            raise DataError(f"{images}: need at least 2 posed images, got {len(posed)}")
        return _reconstruct_and_write(args, images, out, fmt or "sfm", posed, sfm, config, start)


def _views(args, fmt: str, posed):
    """(the --views mode used, the view plans or None)."""
    has_points = posed.point_ids is not None and any(len(p) for p in posed.point_ids)
    mode = args.views
    if mode == "auto":
        mode = "covisible" if fmt in ("colmap", "sfm") and has_points else "sequence"
    if mode == "sequence":
        return mode, None
    if not has_points:
        raise DataError("--views covisible needs a COLMAP or SfM model with 3D points; use --views sequence")
    plans = select_views(posed.poses, posed.point_ids, posed.points_xyz, references=args.references)
    if not plans:
        raise DataError(
            "--views covisible: no two frames share triangulated 3D points in the model; use --views sequence"
        )
    return mode, plans


def pose_unit_scale(posed, prior, config: FusionConfig, frames: int = 10) -> float | None:
    """Pose units per metre of the network's depth, from a model's sparse 3D points (COLMAP or SfM
    input): the median over up to ``frames`` frames of (median camera-frame depth of the points the frame
    observes) / (median expected depth of the network's prior for it). None without points.

    COLMAP's units are arbitrary (a model in units of about 1/11 m put the scene beyond the last depth
    bin, 12 units): the poses are divided by this factor before mapping, so depths fall inside the bins
    and the scale-adaptive prior only refines the scale, and the outputs are scaled back."""
    if posed.point_ids is None or posed.points_xyz is None:
        return None
    from ._extraction import expected_depth

    ratios = []
    for i in np.unique(np.linspace(0, len(posed) - 1, frames).round().astype(int)):
        ids = [int(j) for j in posed.point_ids[i] if int(j) in posed.points_xyz]
        if len(ids) < 10:
            continue
        world = np.stack([posed.points_xyz[j] for j in ids])
        pose = np.asarray(posed.poses[i], np.float64)
        z = ((world - pose[:3, 3]) @ pose[:3, :3])[:, 2]
        z = z[z > 0]
        if len(z) < 10:
            continue
        p = prior(np.asarray(posed.images[i], np.float32), posed.frame_intrinsics[i])
        net = float(np.median(np.asarray(expected_depth(p.probabilities, config))))
        ratios.append(float(np.median(z)) / net)
    return float(np.median(ratios)) if ratios else None


def _scale_record(result, model: PriorModel, unit: float) -> dict:
    """The prior's scale over the sequence: the last keyframe's estimate s (depth = s x the network's
    metric depth in the mapped units) with its log std, and metres per pose unit = 1 / (unit s), where
    ``unit`` is the poses' units per mapped unit (``pose_unit_scale``; 1 when the poses were mapped as
    they are)."""
    if isinstance(model.scale, FixedScale) or not result.keyframes:
        return {"adaptive": False, "pose_units_per_mapped_unit": unit}
    last = result.keyframes[-1]
    return {
        "adaptive": True,
        "sequence": last.scale,
        "log_std": last.scale_log_std,
        "pose_units_per_mapped_unit": unit,
        "metres_per_pose_unit": 1.0 / (unit * last.scale),
        "note": "depth = scale x the network's metric depth (mapped units); metres per pose unit = "
        "1 / (pose_units_per_mapped_unit x scale)",
    }


def _reconstruct_and_write(args, images, out, fmt, posed, sfm, config, start) -> int:
    width, height = config.width, config.height
    loaded = time.perf_counter()
    if args.prior == "network":
        from .network import CheckpointError

        try:
            model, config = shipped_network_prior(None)
        except CheckpointError as e:
            raise DataError(str(e)) from None
        if args.no_scale_adapt:
            model = dataclasses.replace(model, scale=FixedScale())
        config = dataclasses.replace(config, width=width, height=height)
        # The normal term on each keyframe's predicted normals, with the network's calibrated weight.
        regulariser, init = "normals", "argmax"
        weight = model.lambda_normal
        make_regulariser = functools.partial(NormalRegulariser.from_prior, weight=weight)
        solver = model.solver  # the stopping rule fitted with that weight
    else:
        uniform = uniform_prior(config)

        def prior(image, intrinsics):
            return uniform

        # The fitted likelihood and scale belong to the network's prior: the paper's model here.
        model = PriorModel(prior, "uniform")

        # Uniform normals carry no information: TV from the expected depth (as photometric-only).
        regulariser, init = "tv", "expected"
        make_regulariser = TVRegulariser()
        weight = float(make_regulariser.weight)
        solver = StencilNewton()
    views, plans = _views(args, fmt, posed)
    # The alignment weighs depths by the network's distribution: with the uniform prior it has nothing
    # to weigh them by (a pixel would match anywhere along its epipolar segment), so it is off there.
    refinement = (
        NoPoseRefinement() if args.no_pose_refinement or args.prior != "network" else RotationRefinement()
    )
    # A model with sparse points (COLMAP, SfM) is mapped in the network's units, and written back in its
    # own: its poses are divided by the pose units per metre its points give (pose_unit_scale).
    unit = (pose_unit_scale(posed, model.prior, config) if args.prior == "network" else None) or 1.0
    original = posed
    if unit != 1.0:
        poses = np.array(posed.poses, np.float64)
        poses[:, :3, 3] /= unit
        posed = dataclasses.replace(posed, poses=poses)
    result = reconstruct(
        posed.images,
        posed.poses,
        posed.frame_intrinsics,
        model,
        config,
        regulariser=make_regulariser,
        init=init,
        solver=solver,
        views=plans,
        pose_refinement=refinement,
        progress=not args.no_progress,
    )
    if not result.keyframes:
        raise DataError(f"{images}: no keyframe fused a frame")
    mapped = time.perf_counter()
    ks = posed.frame_intrinsics
    xyz, rgb, conf = point_cloud(result, posed.images, posed.poses, ks, max_relative_std=args.max_std)
    warning = cloud_warning(result, len(xyz), args.max_std)
    mesh = None
    mesh_record = None
    if not args.no_mesh:
        from .data._mesh import inverse_variance_weights, tsdf_mesh, weight_threshold

        min_conf = args.mesh_min_confidence or 1.0 / (1.0 + MESH_STD_FACTOR * args.max_std)
        # Every pixel inside the depth range, weighted by its inverse relative variance: the confident
        # ones dominate where keyframes overlap, and the surface is kept where the fused confidence is
        # >= min_conf (fusion_jax.data._mesh).
        weights = [
            inverse_variance_weights(kf.depth, kf.std, keep_mask(kf, result.config, float("inf")))
            for kf in result.keyframes
        ]
        if not any((w > 0).any() for w in weights):
            _warn("no keyframe pixel lies inside the depth range: no mesh")
        else:
            vertices, triangles, colours, voxel = tsdf_mesh(
                [kf.depth for kf in result.keyframes],
                [posed.images[kf.index] for kf in result.keyframes],
                weights,
                [posed.poses[kf.index] for kf in result.keyframes],
                [ks[kf.index] for kf in result.keyframes],
                min_weight=weight_threshold(min_conf),
                voxel_size=None if args.voxel_size is None else args.voxel_size / unit,  # mapped units
                max_depth=result.config.max_depth,
            )
            # In the poses' own units, as the cloud below.
            mesh = (vertices * unit, triangles, colours) if len(triangles) else None  # no empty mesh.ply
            mesh_record = {
                "vertices": len(vertices),
                "triangles": len(triangles),
                "voxel_size": voxel * unit,
                "min_confidence": min_conf,
            }
            if not len(triangles):
                _warn(f"the mesh has no triangle (voxel {voxel:.3g}): change --voxel-size or the threshold")
    meshed = time.perf_counter()
    shared = posed.shared_intrinsics
    names = posed.names
    summary = {
        "images": str(images),
        "poses": None if args.poses is None else str(args.poses),
        "format": fmt,
        "matched_by": posed.matched_by,
        "frames": len(posed),
        "dropped": posed.dropped,
        "views": views,
        "sfm": None if sfm is None else sfm["record"],
        "keyframes": [
            {
                "index": kf.index,
                "stem": names[kf.index],
                "frames_fused": kf.frames_fused,
                "references": [names[r] for r in kf.references],
                "converged": kf.converged,
                "stop_reason": kf.stop_reason,
                "median_depth": float(np.median(kf.depth)) * unit,
                "median_std": float(np.median(kf.std)) * unit,
                "scale": kf.scale,
                "scale_log_std": kf.scale_log_std,
                "points": int(keep_mask(kf, result.config, args.max_std).sum()),
                "intrinsics": _intrinsics_list(ks[kf.index]),
            }
            for kf in result.keyframes
        ],
        "points": len(xyz),
        "scale": _scale_record(result, model, unit),
        "mesh": mesh_record,
        "warning": warning,
        "timings_s": {},
        "settings": {
            "prior": args.prior,
            "regulariser": regulariser,
            "regulariser_weight": weight,
            "solver": {"name": type(solver).__name__, **dataclasses.asdict(solver)},
            "likelihood_calibration": "paper"
            if isinstance(model.likelihood, PaperLikelihood)
            else model.likelihood.to_dict(),
            "scale_model": "fixed" if isinstance(model.scale, FixedScale) else model.scale.to_dict(),
            "init": init,
            "pose_refinement": repr(refinement),
            "max_relative_std": args.max_std,
            "confidence": "1 / (1 + std / depth)",
            "resolution": [width, height],
            "fit": "centre crop to the keyframe aspect ratio, then resize",
            "crop_box": [[f.x0, f.y0, f.crop_width, f.crop_height] for f in posed.fits][0]
            if len(set(posed.fits)) == 1
            else "per frame",
            "source_size": [posed.fits[0].source_width, posed.fits[0].source_height]
            if len(set(posed.fits)) == 1
            else "per frame",
            "intrinsics": _intrinsics_list(ks[0]) if shared else "per frame (see keyframes)",
            "distortion": posed.distortions[0].tolist()
            if len({tuple(d) for d in posed.distortions}) == 1
            else "per frame",
            "config": dataclasses.asdict(result.config),
        },
    }
    with atomic_dir(out) as tmp:
        write_outputs(tmp, result, original, xyz * unit, rgb, conf, args.max_std, unit)
        if mesh is not None:
            from .data._mesh import write_mesh_ply

            write_mesh_ply(tmp / "mesh.ply", *mesh)
        if not args.no_viewer:
            from .data._viewer import write_recording

            keyframes = [
                {
                    "stem": names[kf.index],
                    "pose": original.poses[kf.index],
                    "intrinsics": ks[kf.index],
                    "image": posed.images[kf.index],
                    "depth": kf.depth * unit,
                    "std": kf.std * unit,
                }
                for kf in result.keyframes
            ]
            write_recording(tmp / "recording.rrd", keyframes, (xyz * unit, rgb), mesh)
        if sfm is not None:
            shutil.copytree(sfm["model"], tmp / "sparse")
            if sfm["video"]:
                shutil.copytree(sfm["image_dir"], tmp / "frames")
        done = time.perf_counter()
        summary["timings_s"] = {
            "load": round(loaded - start, 3),
            "reconstruct": round(mapped - loaded, 3),
            "mesh": round(meshed - mapped, 3),
            "write": round(done - meshed, 3),
            "total": round(done - start, 3),
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if warning:
        _warn(warning)
    print(
        f"done: {len(result.keyframes)} keyframes from {len(posed)} frames, {len(xyz)} points "
        f"in {summary['timings_s']['total']:.1f} s; results in {out}/"
    )
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .data._xla_cache import enable_persistent_cache

    enable_persistent_cache()
    if len(args.images) > 1 or args.ray is not None:
        from .cluster import reconstruct_folders

        return reconstruct_folders(args)
    args.images = args.images[0]
    return reconstruct_one(args)


def reconstruct_one(args) -> int:
    """One scene (``args.images``): the exit code, its errors on stderr."""
    out = out_dir(args)
    try:
        return run_reconstruct(args)
    except (DataError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        lead = "" if args.no_progress else "\n"  # off the progress bar's line
        print(f"{lead}error: interrupted; {out} unchanged", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
