"""DeepVideoMVS reader (``load_dvmvs``) and the image-fitting geometry every posed-image reader shares.

Layout (ardaduz/deep-video-mvs ``sample-data``): ``images/<stem>.{png,jpg}`` (8-bit colour),
``depth/<stem>.png`` (uint16 millimetres, 0 = invalid, registered to the colour image), ``poses.txt`` (one
flattened row-major 4x4 camera-to-world matrix per line, in sorted file-name order), ``K.txt`` (the 3x3
intrinsics of the images; no distortion).

Fitting an image of any size to the keyframe resolution w x h: **centre crop to the target aspect ratio
w / h, then resize** (no padding: a padded border is textureless, matches every depth in the photometric
cost and is out of the network's training distribution). A W x H source with W / H > w / h loses
x0 = (W - W_c) / 2 columns on each side, W_c = round(H w / h); otherwise y0 rows, H_c = round(W h / w).
The intrinsics follow exactly: the crop shifts the principal point, cx' = cx - x0, cy' = cy - y0, then
``Intrinsics.scaled(w / W_c, h / H_c)`` maps pixel centres of the resize. E.g. DVMVS's 540x360 keeps
the central 480x360 and scales it by 8/15.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from jaxtyping import Float

from .._camera import Intrinsics
from .._checks import check_rigid
from .._config import FusionConfig
from ._frame import DataError, Frame, Sequence
from ._io import (
    check_max_frames,
    read_rgbd,
    require_dir,
    require_file,
    resize_color,
    resize_depth,
)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DVMVS_DEPTH_SCALE = 1000.0  # uint16 millimetres
RIGID_ATOL = 1e-3  # |R^T R - I|, |det R - 1| and the last row: HoloLens/COLMAP files store ~6 decimals

_DEFAULT_CONFIG = FusionConfig()  # frozen, so one shared default is safe


# --- image folders and fitting ---------------------------------------------------------------------


def list_images(folder: str | Path) -> list[Path]:
    """The PNG / JPG files of a folder (not recursive), in sorted file-name order."""
    root = require_dir(Path(folder), "image")
    paths = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise DataError(f"no PNG or JPG images in {root}")
    return paths


@dataclasses.dataclass(frozen=True)
class Fit:
    """How a W x H source becomes w x h: the centre crop box (x0, y0, width, height), then a resize."""

    source_width: int
    source_height: int
    x0: int
    y0: int
    crop_width: int
    crop_height: int
    width: int
    height: int

    @classmethod
    def centre_crop(cls, source_width: int, source_height: int, width: int, height: int) -> Fit:
        """Centre crop of the source to the aspect ratio width / height (see the module docstring)."""
        if source_width * height > width * source_height:  # too wide: crop columns
            cw, ch = min(source_width, round(source_height * width / height)), source_height
        else:  # too tall (or exact): crop rows
            cw, ch = source_width, min(source_height, round(source_width * height / width))
        return cls(
            source_width,
            source_height,
            (source_width - cw) // 2,
            (source_height - ch) // 2,
            cw,
            ch,
            width,
            height,
        )

    def crop(self, image: np.ndarray) -> np.ndarray:
        if image.shape[:2] != (self.source_height, self.source_width):
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]}, "
                f"fit is for {self.source_width}x{self.source_height}"
            )
        return image[self.y0 : self.y0 + self.crop_height, self.x0 : self.x0 + self.crop_width]

    def color(self, image: Float[np.ndarray, "H W 3"]) -> Float[np.ndarray, "h w 3"]:
        """Crop, then INTER_AREA resize; float32 in [0, 1]."""
        out = resize_color(np.ascontiguousarray(self.crop(image)), self.width, self.height)
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def depth(self, depth: Float[np.ndarray, "H W"]) -> Float[np.ndarray, "h w"]:
        """Crop, then the nearest-valid-sample resize of ``_io.resize_depth`` (0 = missing)."""
        return resize_depth(np.ascontiguousarray(self.crop(depth)), self.width, self.height)[0]

    def intrinsics(self, k: Intrinsics) -> Intrinsics:
        """K of the fitted image: cx - x0, cy - y0, then scaled by (w / W_c, h / H_c)."""
        cropped = Intrinsics(k.fx, k.fy, k.cx - self.x0, k.cy - self.y0)
        return cropped.scaled(self.width / self.crop_width, self.height / self.crop_height)


# --- poses ----------------------------------------------------------------------------------------


def rigid_pose(m: np.ndarray, where: str) -> Float[np.ndarray, "4 4"]:
    """A finite 4x4 rigid transform (``fusion_jax._checks.check_rigid``: R^T R = I, det R = 1, last row
    0 0 0 1), as a DataError starting with ``where`` (file:line) otherwise.

    Returns it with R replaced by the nearest rotation (SVD), so rounding in the file does not
    accumulate.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        raise DataError(f"{where}: pose is not a 4x4 matrix")
    try:
        check_rigid(m, f"{where}: pose")
    except ValueError as e:
        raise DataError(str(e)) from None
    u, _, vt = np.linalg.svd(m[:3, :3])
    out = np.eye(4)
    out[:3, :3] = u @ vt
    out[:3, 3] = m[:3, 3]
    return out


def read_pose_lines(path: str | Path, *, world_to_camera: bool = False) -> Float[np.ndarray, "N 4 4"]:
    """One flattened row-major 4x4 matrix per line (blank and ``#`` lines skipped), checked rigid.

    Camera-to-world unless ``world_to_camera`` (then each is inverted). Errors name the file and line.
    """
    path = require_file(Path(path), "pose file")
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{lineno}"
        try:
            vals = np.array(line.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise DataError(
                f"{where}: expected 16 numbers (a flattened 4x4 matrix), got {line[:60]!r}"
            ) from None
        if vals.size != 16:
            raise DataError(f"{where}: expected 16 numbers (a flattened 4x4 matrix), got {vals.size}")
        m = rigid_pose(vals.reshape(4, 4), where)
        poses.append(np.linalg.inv(m) if world_to_camera else m)
    if not poses:
        raise DataError(f"pose file has no poses: {path}")
    return np.stack(poses)


def read_camera_matrix(path: str | Path) -> Intrinsics:
    """``K.txt``: a 3x3 camera matrix (or the 3x3 block of a 4x4), or the four numbers ``fx fy cx cy``."""
    path = require_file(Path(path), "intrinsics file")
    try:
        v = np.array(path.read_text().replace(",", " ").split(), dtype=np.float64)
    except ValueError:
        raise DataError(f"intrinsics file is not a list of numbers: {path}") from None
    if v.size in (9, 16):
        m = v.reshape(3, 3) if v.size == 9 else v.reshape(4, 4)[:3, :3]
        fx, fy, cx, cy = m[0, 0], m[1, 1], m[0, 2], m[1, 2]
    elif v.size == 4:
        fx, fy, cx, cy = v
    else:
        raise DataError(
            f"intrinsics file must hold a 3x3 matrix or 'fx fy cx cy', got {v.size} numbers: {path}"
        )
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise DataError(f"intrinsics file has a non-positive or non-finite focal length: {path}")
    return Intrinsics(fx, fy, cx, cy)


# --- the DVMVS folder -------------------------------------------------------------------------------


def load_dvmvs(
    path: str | Path, *, config: FusionConfig = _DEFAULT_CONFIG, max_frames: int | None = None
) -> Sequence:
    """Read a DeepVideoMVS folder into posed RGB-D frames at ``config``'s resolution (crop, then resize).

    Every image needs a pose line (the counts must match) and a depth PNG of the same size; all images
    must have one size. Depth is uint16 millimetres, 0 missing. ``max_frames`` keeps the first N.
    """
    max_frames = check_max_frames(max_frames)
    root = require_dir(Path(path), "DeepVideoMVS")
    images = list_images(root / "images")
    poses = read_pose_lines(root / "poses.txt")
    if len(poses) != len(images):
        raise DataError(
            f"{root / 'poses.txt'} has {len(poses)} poses for {len(images)} images in {root / 'images'}"
        )
    k = read_camera_matrix(root / "K.txt")
    n = len(images) if max_frames is None else min(max_frames, len(images))
    w, h = config.width, config.height
    fit = None
    frames = []
    for i in range(n):
        cpath = images[i]
        dpath = root / "depth" / f"{cpath.stem}.png"
        image, depth = read_rgbd(cpath, dpath, DVMVS_DEPTH_SCALE)
        if fit is None:
            fit = Fit.centre_crop(image.shape[1], image.shape[0], w, h)
            out_k = fit.intrinsics(k)
        elif image.shape[:2] != (fit.source_height, fit.source_width):
            raise DataError(
                f"image is {image.shape[1]}x{image.shape[0]}, the first is "
                f"{fit.source_width}x{fit.source_height}: {cpath}"
            )
        frames.append(
            Frame(
                image=fit.color(image),
                depth=fit.depth(depth),
                world_from_camera=poses[i],
                intrinsics=out_k,
                timestamp=float(i),
                name=cpath.stem,
            )
        )
    return Sequence(name=root.name, frames=frames, dropped={})
