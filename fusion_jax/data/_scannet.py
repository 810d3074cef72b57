"""ScanNet reader for the exported layout (``export_sens`` / ``reader.py`` of ScanNet).

``color/N.jpg`` (1296x968), ``depth/N.png`` (640x480, mm, 0 missing), ``pose/N.txt`` (c2w 4x4; -inf or
nan where tracking failed), ``intrinsic/intrinsic_color.txt`` and ``intrinsic/intrinsic_depth.txt`` (4x4).

Colour and depth differ in resolution; each is resized to the keyframe size with its own intrinsics and the
output uses the *depth* camera's intrinsics (depth is what the geometry is measured in). ScanNet's depth is
registered to colour, so the two scaled cameras normally agree up to rounding; when the scaled colour camera
differs from the scaled depth camera by more than half a pixel anywhere in the image, the resized colour is
additionally resampled (bilinear, an affine map: both are pinhole, same centre) into the depth camera.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .._camera import Intrinsics
from .._config import FusionConfig
from ._frame import DataError, Frame, Sequence
from ._io import (
    check_max_frames,
    check_stride,
    read_color,
    read_depth_png,
    require_dir,
    require_file,
    resize_color,
    resize_depth,
    select_posed_frames,
)
from ._sevenscenes import read_intrinsics_file

FRAME_RATE = 30.0  # Hz: ScanNet frame N was taken at about N / 30 s

_DEFAULT_CONFIG = FusionConfig()  # frozen, so one shared default is safe


def _k(k: Intrinsics) -> np.ndarray:
    return np.array([[float(k.fx), 0, float(k.cx)], [0, float(k.fy), float(k.cy)], [0, 0, 1]])


def _colour_to_depth_affine(kc: Intrinsics, kd: Intrinsics, w: int, h: int) -> np.ndarray | None:
    """2x3 map from output (depth-camera) pixels to colour pixels, or None when under half a pixel off."""
    a = (_k(kc) @ np.linalg.inv(_k(kd)))[:2]
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], dtype=np.float64)
    err = np.abs(corners @ a.T - corners[:, :2]).max()
    return None if err < 0.5 else a


def load_scannet(
    path: str | Path,
    *,
    config: FusionConfig = _DEFAULT_CONFIG,
    max_frames: int | None = None,
    stride: int = 1,
) -> Sequence:
    """Read an exported ScanNet scene folder into posed frames at keyframe resolution.

    Frames lacking a depth PNG ("no_depth") or a pose file ("no_pose"), or with an invalid pose
    ("invalid_pose": -inf/nan), are dropped and counted.
    """
    max_frames = check_max_frames(max_frames)
    stride = check_stride(stride)
    root = require_dir(Path(path), "ScanNet scene")
    cdir = require_dir(root / "color", "ScanNet colour")
    kc = read_intrinsics_file(
        require_file(root / "intrinsic" / "intrinsic_color.txt", "colour intrinsics file")
    )
    kd = read_intrinsics_file(
        require_file(root / "intrinsic" / "intrinsic_depth.txt", "depth intrinsics file")
    )
    colours = sorted(
        (
            (int(p.stem), p)
            for p in cdir.iterdir()
            if p.stem.isdigit() and p.suffix.lower() in (".jpg", ".png")
        ),
        key=lambda x: x[0],
    )
    if not colours:
        raise DataError(f"no N.jpg colour images in {cdir}")
    colours = colours[::stride]

    chosen, dropped = select_posed_frames(
        colours,
        lambda idx, _: (root / "depth" / f"{idx}.png", root / "pose" / f"{idx}.txt"),
        max_frames,
        root,
    )

    w, h = config.width, config.height
    frames = []
    for idx, cpath, dpath, pose in chosen:
        image = read_color(cpath)
        depth = read_depth_png(dpath, 1000.0)
        kd_out = kd.scaled(w / depth.shape[1], h / depth.shape[0])
        kc_out = kc.scaled(w / image.shape[1], h / image.shape[0])
        image = resize_color(image, w, h)
        affine = _colour_to_depth_affine(kc_out, kd_out, w, h)
        if affine is not None:
            image = cv2.warpAffine(
                image,
                affine,
                (w, h),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
        frames.append(
            Frame(
                image=np.clip(image, 0.0, 1.0),
                depth=resize_depth(depth, w, h)[0],
                world_from_camera=pose,
                intrinsics=kd_out,
                timestamp=idx / FRAME_RATE,
                name=str(idx),
            )
        )
    return Sequence(name=root.name, frames=frames, dropped=dropped)
