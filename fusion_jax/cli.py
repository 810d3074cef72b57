"""The ``fusion-jax`` console command: ``fusion-jax reconstruct IMAGES --poses POSES [options]``.

Writes into ``--out`` (all at once, through ``atomic_dir``; an error or Ctrl-C leaves it unchanged):

    depth/<stem>.npy           float32 metres            depth/<stem>.png        uint16 millimetres
    uncertainty/<stem>.npy     float32 std, metres       uncertainty/<stem>.png  uint16 millimetres
    preview/<stem>.png         image | depth | std, coloured (turbo; near = red, certain = dark)
    cloud.ply                  binary little-endian x y z, red green blue, confidence = 1 / (1 + std)
    summary.json               frames, keyframes, points, timings, settings

Bad input gets ``error: <one line>`` on stderr and exit code 2; Ctrl-C exit code 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ._camera import Intrinsics
from ._config import FusionConfig
from ._prior import uniform_prior
from ._reconstruct import keep_mask, point_cloud, reconstruct, shipped_network_prior
from ._regularisers import NormalRegulariser, TVRegulariser
from .data import POSE_FORMATS, DataError, atomic_dir, load_posed_images
from .data._ply import write_ply

DEFAULT_MAX_STD = 0.3  # metres: keeps ~70 % of the HoloLens keyframe pixels (eval.score_reconstruction)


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
        help="depth, uncertainty and a point cloud from a folder of posed images",
        description="Keyframe depth and uncertainty maps and a fused point cloud of posed PNG or JPG "
        "images (centre-cropped to 4:3, resized to 256x192). No ground truth is used.",
    )
    r.add_argument(
        "images",
        nargs="+",
        help="image folder (for --format dvmvs: the DeepVideoMVS folder); several: one scene each, "
        "into OUT/<folder name>, a relative --poses / --intrinsics taken from each (e.g. ../traj.txt)",
    )
    r.add_argument("--poses", default=None, help="trajectory / matrices file or COLMAP text model folder")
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
    r.add_argument("--out", default=None, help="output folder (default: results/reconstruction/<name>)")
    r.add_argument(
        "--max-std",
        type=_positive(float),
        default=DEFAULT_MAX_STD,
        help=f"keep cloud points with depth std <= this, metres (default {DEFAULT_MAX_STD})",
    )
    r.add_argument("--prior", default="network", choices=("network", "uniform"), help="keyframe prior")
    r.add_argument(
        "--resolution", type=_resolution, default=(256, 192), help="keyframe WIDTHxHEIGHT (default 256x192)"
    )
    r.add_argument(
        "--max-frames", type=_positive(int), default=None, help="use only the first N posed images"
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


def out_dir(args) -> Path:
    """--out, or results/reconstruction/<name of the image (or DeepVideoMVS) folder>."""
    return (
        Path(args.out) if args.out else Path("results") / "reconstruction" / Path(args.images).resolve().name
    )


def guess_format(images: Path, poses: str | None) -> str:
    """dvmvs / colmap / tum / matrices from the files (see ``--format``'s help)."""
    if poses is None:
        if all((images / n).exists() for n in ("images", "poses.txt", "K.txt")):
            return "dvmvs"
        raise DataError(f"{images}: give --poses (and --format), or a DeepVideoMVS folder")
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


def write_outputs(tmp: Path, result, posed, xyz, rgb, conf, max_std: float) -> None:
    """Every file of the output folder into ``tmp`` (the atomic_dir's temporary folder)."""
    for sub in ("depth", "uncertainty", "preview"):
        (tmp / sub).mkdir()
    config = result.config
    for kf in result.keyframes:
        stem = posed.names[kf.index]
        np.save(tmp / "depth" / f"{stem}.npy", kf.depth)
        np.save(tmp / "uncertainty" / f"{stem}.npy", kf.std)
        _imwrite(tmp / "depth" / f"{stem}.png", _png16(kf.depth))
        _imwrite(tmp / "uncertainty" / f"{stem}.png", _png16(kf.std))
        image = cv2.cvtColor(np.round(posed.images[kf.index] * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        depth = _colour(kf.depth, config.min_depth, config.max_depth, reverse=True)
        std = _colour(np.maximum(kf.std, 1e-3), 1e-2, 3.0, reverse=False)
        std[~keep_mask(kf, config, max_std)] //= 3  # dim what the cloud leaves out
        _imwrite(tmp / "preview" / f"{stem}.png", np.concatenate([image, depth, std], axis=1))
    write_ply(tmp / "cloud.ply", xyz, rgb, conf)


def run_reconstruct(args) -> int:
    start = time.perf_counter()
    images = Path(args.images)
    fmt = args.format or guess_format(images, args.poses)
    width, height = args.resolution
    config = FusionConfig(width=width, height=height)
    posed = load_posed_images(
        images,
        args.poses,
        format=fmt,
        intrinsics=_intrinsics(args),
        distortion=args.distortion,
        world_to_camera=args.world_to_camera,
        config=config,
        skip_unposed=args.skip_unposed,
        max_frames=args.max_frames,
        # Only on a terminal (tqdm clears it there): a captured stderr holds just the error line.
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    if len(posed) < 2:
        raise DataError(f"{images}: need at least 2 posed images, got {len(posed)}")
    out = out_dir(args)
    loaded = time.perf_counter()

    if args.prior == "network":
        from .network import CheckpointError

        try:
            prior, config, weight, calibration = shipped_network_prior(None)
        except CheckpointError as e:
            raise DataError(str(e)) from None
        config = dataclasses.replace(config, width=width, height=height)
        # The normal term on each keyframe's predicted normals, with the network's calibrated weight.
        regulariser, init = "normals", "argmax"
        make_regulariser = functools.partial(NormalRegulariser.from_prior, weight=weight)
    else:
        calibration = None  # the fitted likelihoods belong to the network's prior: the paper's model here
        uniform = uniform_prior(config)

        def prior(image, intrinsics):
            return uniform

        # Uniform normals carry no information: TV from the expected depth (as photometric-only).
        regulariser, init = "tv", "expected"
        make_regulariser = TVRegulariser()
        weight = float(make_regulariser.weight)
    result = reconstruct(
        posed.images,
        posed.poses,
        posed.intrinsics,
        prior,
        config,
        regulariser=make_regulariser,
        init=init,
        calibration=calibration,
        progress=not args.no_progress,
    )
    if not result.keyframes:
        raise DataError(f"{images}: no keyframe fused a frame")
    mapped = time.perf_counter()
    xyz, rgb, conf = point_cloud(result, posed.images, posed.poses, posed.intrinsics, max_std=args.max_std)
    k = posed.intrinsics
    summary = {
        "images": str(images),
        "poses": None if args.poses is None else str(args.poses),
        "format": fmt,
        "matched_by": posed.matched_by,
        "frames": len(posed),
        "dropped": posed.dropped,
        "keyframes": [
            {
                "index": kf.index,
                "stem": posed.names[kf.index],
                "frames_fused": kf.frames_fused,
                "converged": kf.converged,
                "median_depth_m": float(np.median(kf.depth)),
                "median_std_m": float(np.median(kf.std)),
                "points": int(keep_mask(kf, result.config, args.max_std).sum()),
            }
            for kf in result.keyframes
        ],
        "points": len(xyz),
        "timings_s": {},
        "settings": {
            "prior": args.prior,
            "regulariser": regulariser,
            "regulariser_weight": weight,
            "likelihood_calibration": "paper" if calibration is None else calibration.to_dict(),
            "init": init,
            "max_std_m": args.max_std,
            "confidence": "1 / (1 + std_m)",
            "resolution": [width, height],
            "fit": "centre crop to the keyframe aspect ratio, then resize",
            "crop_box": [posed.fit.x0, posed.fit.y0, posed.fit.crop_width, posed.fit.crop_height],
            "source_size": [posed.fit.source_width, posed.fit.source_height],
            "intrinsics": [float(v) for v in (k.fx, k.fy, k.cx, k.cy)],
            "distortion": posed.distortion.tolist(),
            "config": dataclasses.asdict(result.config),
        },
    }
    with atomic_dir(out) as tmp:
        write_outputs(tmp, result, posed, xyz, rgb, conf, args.max_std)
        done = time.perf_counter()
        summary["timings_s"] = {
            "load": round(loaded - start, 3),
            "reconstruct": round(mapped - loaded, 3),
            "write": round(done - mapped, 3),
            "total": round(done - start, 3),
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"done: {len(result.keyframes)} keyframes from {len(posed)} frames, {len(xyz)} points "
        f"in {summary['timings_s']['total']:.1f} s; results in {out}/"
    )
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if len(args.images) > 1 or args.ray is not None:
        from .cluster import reconstruct_folders

        return reconstruct_folders(args)
    args.images = args.images[0]
    return reconstruct_one(args)


def reconstruct_one(args) -> int:
    """One scene folder (``args.images``): the exit code, its errors on stderr."""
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
