"""Microsoft 7-Scenes reader: ``frame-XXXXXX.color.{png,jpg}``, ``.depth.png`` (mm), ``.pose.txt`` (c2w 4x4).

Colour and depth are treated as registered with one set of intrinsics (585/585/320/240 unless
``camera-intrinsics.txt`` says otherwise); in the original 7-Scenes they are not perfectly registered,
which is a known limitation of the dataset, not corrected here.
"""

from __future__ import annotations

import re
from pathlib import Path

from .._camera import Intrinsics
from .._config import FusionConfig
from ._frame import DataError, Frame, Sequence
from ._io import (
    check_max_frames,
    check_stride,
    read_color,
    read_depth_png,
    read_numbers,
    require_dir,
    resize_color,
    resize_depth,
    select_posed_frames,
)

SEVENSCENES_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
FRAME_RATE = 30.0  # Hz: the frame number / 30 is the timestamp (7-Scenes has no per-frame times)
_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")

_DEFAULT_CONFIG = FusionConfig()  # frozen, so one shared default is safe


def read_intrinsics_file(path: Path) -> Intrinsics:
    """A 3x3 (or 4x4) camera matrix, or ``fx fy cx cy``."""
    v = read_numbers(path, "intrinsics file")
    if v.size in (9, 16):
        m = v.reshape(3, 3) if v.size == 9 else v.reshape(4, 4)[:3, :3]
        return Intrinsics(m[0, 0], m[1, 1], m[0, 2], m[1, 2])
    if v.size == 4:
        return Intrinsics(*v)
    raise DataError(f"intrinsics file must hold a 3x3 matrix or 'fx fy cx cy', got {v.size} numbers: {path}")


def load_sevenscenes(
    path: str | Path,
    *,
    config: FusionConfig = _DEFAULT_CONFIG,
    max_frames: int | None = None,
    stride: int = 1,
) -> Sequence:
    """Read a 7-Scenes sequence folder (every ``stride``-th frame, at most ``max_frames``) into posed frames.

    Frames without a depth PNG are dropped ("no_depth"), without a pose file ("no_pose") or with a
    non-finite pose ("invalid_pose"). Depth 0 and 65535 are missing.
    """
    max_frames = check_max_frames(max_frames)
    stride = check_stride(stride)
    root = require_dir(Path(path), "7-Scenes sequence")
    colours = sorted(
        ((int(m.group(1)), p) for p in root.iterdir() if (m := _COLOR.match(p.name))), key=lambda x: x[0]
    )
    if not colours:
        raise DataError(f"no frame-XXXXXX.color.png/jpg files in {root}")
    colours = colours[::stride]
    kfile = root / "camera-intrinsics.txt"
    k = read_intrinsics_file(kfile) if kfile.is_file() else Intrinsics(*SEVENSCENES_INTRINSICS)

    def paths_for(idx, cpath):
        stem = cpath.name.split(".")[0]
        return root / f"{stem}.depth.png", root / f"{stem}.pose.txt"

    chosen, dropped = select_posed_frames(colours, paths_for, max_frames, root)

    w, h = config.width, config.height
    frames = []
    for idx, cpath, dpath, pose in chosen:
        stem = cpath.name.split(".")[0]
        image = read_color(cpath)
        depth = read_depth_png(dpath, 1000.0, invalid=(0, 65535))
        if image.shape[:2] != depth.shape:
            raise DataError(
                f"depth is {depth.shape[1]}x{depth.shape[0]} but colour is "
                f"{image.shape[1]}x{image.shape[0]}: {dpath}"
            )
        src_h, src_w = depth.shape
        frames.append(
            Frame(
                image=resize_color(image, w, h),
                depth=resize_depth(depth, w, h)[0],
                world_from_camera=pose,
                intrinsics=k.scaled(w / src_w, h / src_h),
                timestamp=idx / FRAME_RATE,
                name=stem,
            )
        )
    return Sequence(name=root.name, frames=frames, dropped=dropped)
