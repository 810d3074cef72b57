"""Shared reader helpers: image/depth PNG decoding with one-line errors, and resizing to keyframe size.

Resizing rules (every reader uses them, so training and evaluation see the same data):

- colour: ``cv2.INTER_AREA`` (a box filter: the right anti-aliasing for a 2.5x or 5x reduction).
- depth: *nearest valid sample*. Each target pixel's footprint in the source image is the box of side
  1/s around its centre (centres map as u' = (u + 1/2) s - 1/2, as ``Intrinsics.scaled``). Among the
  valid source pixels whose centres lie in the footprint, the one nearest the target centre is taken
  (ties go to the first in row-major order); 0 (missing) when none is valid. This never averages across
  an occlusion edge (no "flying" depths between foreground and background, which INTER_AREA or a mean
  would make), every value is a real measurement, and a hole in the sensor depth does not punch a hole
  in the output when a valid neighbour is within the footprint.
- per-pixel targets that belong to a depth sample (normals) take the source pixel the depth rule chose;
  boundaries take the maximum over the footprint (a thin edge survives downsampling).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Bool, Float, Int

from ._frame import DataError


def check_max_frames(max_frames) -> int | None:
    """None or a positive int (bools are rejected: ``True`` is not a frame count)."""
    if max_frames is None:
        return None
    if isinstance(max_frames, bool) or not isinstance(max_frames, int | np.integer) or max_frames <= 0:
        raise DataError(f"max_frames must be a positive int or None, got {max_frames!r}")
    return int(max_frames)


def check_stride(stride) -> int:
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride <= 0:
        raise DataError(f"stride must be a positive int, got {stride!r}")
    return int(stride)


def require_dir(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{what} folder not found: {path}")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DataError(f"{what} not found: {path}")
    return path


@contextlib.contextmanager
def _stderr_captured():
    """Capture what C libraries write to file descriptor 2 (libpng's "libpng error: Read Error" on a
    truncated file) so that our one-line DataError is the only thing the user sees. Yields a callable
    returning the captured text."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lambda: (sink.seek(0), sink.read().decode(errors="replace"))[1]
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def imread(path: Path, flags: int) -> np.ndarray | None:
    """``cv2.imread`` without the decoder's own messages on stderr; None when unreadable or truncated.

    OpenCV's PNG and JPEG decoders print to the process's stderr on a damaged file and may still return
    a partly decoded image (JPEG); any decoder message is therefore treated as a failed read.
    """
    with _stderr_captured() as captured:
        img = cv2.imread(str(path), flags)
        noise = captured()
    if img is not None and ("error" in noise.lower() or "premature end" in noise.lower()):
        return None
    return img


def read_color(path: Path) -> Float[np.ndarray, "H W 3"]:
    """An 8-bit colour image as float32 RGB in [0, 1]."""
    require_file(path, "colour image")
    img = imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"unreadable or truncated image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def read_rgbd(
    color_path: Path, depth_path: Path, scale: float
) -> tuple[Float[np.ndarray, "H W 3"], Float[np.ndarray, "H W"]]:
    """A registered colour image and depth PNG (``read_color``, ``read_depth_png``) of the same size."""
    image = read_color(color_path)
    depth = read_depth_png(depth_path, scale)
    if image.shape[:2] != depth.shape:
        raise DataError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but colour is "
            f"{image.shape[1]}x{image.shape[0]}: {depth_path}"
        )
    return image, depth


def read_depth_png(path: Path, scale: float, invalid: tuple[int, ...] = (0,)) -> Float[np.ndarray, "H W"]:
    """A 16-bit single-channel depth PNG as float32 metres (raw / scale), 0 where raw is in ``invalid``."""
    require_file(path, "depth image")
    raw = imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(f"unreadable or truncated depth PNG: {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        ch = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(
            f"depth PNG must be 16-bit single-channel, got {raw.dtype} with {ch} channel(s): {path}"
        )
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    return depth


def read_numbers(path: Path, what: str) -> np.ndarray:
    """All whitespace-separated numbers of a small text file (matrices, intrinsics)."""
    require_file(path, what)
    try:
        return np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise DataError(f"{what} is not a list of numbers: {path}") from None


def read_pose_matrix(path: Path) -> Float[np.ndarray, "4 4"]:
    """A row-major 4x4 camera-to-world matrix (may contain inf/nan: callers drop those frames)."""
    vals = read_numbers(path, "pose file")
    if vals.size != 16:
        raise DataError(f"pose file must hold 16 numbers (a 4x4 matrix), got {vals.size}: {path}")
    return vals.reshape(4, 4)


def pose_is_valid(m: np.ndarray) -> bool:
    """Finite with a rigid last row (ScanNet writes -inf where tracking failed)."""
    return bool(np.all(np.isfinite(m)) and np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6))


def select_posed_frames(colours, paths_for, max_frames: int | None, root: Path):
    """The colour frames that have a depth file and a valid pose file, and what was dropped (and why).

    ``colours`` is a list of (index, colour path); ``paths_for(index, colour_path)`` gives the frame's
    (depth path, pose path). Returns ([(index, colour path, depth path, pose)], dropped counts); a
    folder where no frame has depth, or none a valid pose, is a DataError.
    """
    dropped = {"no_depth": 0, "no_pose": 0, "invalid_pose": 0}
    chosen = []
    for idx, cpath in colours:
        dpath, ppath = paths_for(idx, cpath)
        if not dpath.is_file():
            dropped["no_depth"] += 1
            continue
        if not ppath.is_file():
            dropped["no_pose"] += 1
            continue
        pose = read_pose_matrix(ppath)
        if not pose_is_valid(pose):
            dropped["invalid_pose"] += 1
            continue
        chosen.append((idx, cpath, dpath, pose))
        if max_frames is not None and len(chosen) == max_frames:
            break
    if dropped["no_depth"] == len(colours):
        raise DataError(f"no colour frame has a depth PNG, e.g. {colours[0][1]}")
    if not chosen:
        raise DataError(f"no frame of {root} has a valid pose file")
    return chosen, dropped


def resize_color(image: np.ndarray, width: int, height: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


@functools.lru_cache(maxsize=16)
def _footprint(src_h: int, src_w: int, dst_h: int, dst_w: int):
    """Candidate source pixels for each target pixel: flat indices (C, h, w), squared distance, in-box."""

    def axis(n_src, n_dst):
        s = n_dst / n_src
        centre = (np.arange(n_dst) + 0.5) / s - 0.5  # target centre in source pixel coordinates
        half = 0.5 / s
        lo = np.ceil(centre - half - 1e-9).astype(np.int64)
        width = int(np.ceil(2 * half)) + 1
        idx = lo[:, None] + np.arange(width)[None, :]  # (n_dst, width)
        inside = (idx <= centre[:, None] + half + 1e-9) & (idx >= 0) & (idx < n_src)
        # A footprint narrower than a pixel (upsampling) may hold no centre: fall back to the nearest pixel.
        nearest = np.clip(np.round(centre).astype(np.int64), 0, n_src - 1)
        empty = ~inside.any(axis=1)
        idx[empty, 0] = nearest[empty]
        inside[empty, 0] = True
        idx = np.clip(idx, 0, n_src - 1)
        dist = (idx - centre[:, None]) ** 2
        return idx, dist, inside

    yi, yd, yin = axis(src_h, dst_h)
    xi, xd, xin = axis(src_w, dst_w)
    # Candidates are all (row candidate, column candidate) pairs: shape (Cy*Cx, dst_h, dst_w).
    flat = (yi.T[:, None, :, None] * src_w + xi.T[None, :, None, :]).reshape(-1, dst_h, dst_w)
    dist = (yd.T[:, None, :, None] + xd.T[None, :, None, :]).reshape(-1, dst_h, dst_w)
    inside = (yin.T[:, None, :, None] & xin.T[None, :, None, :]).reshape(-1, dst_h, dst_w)
    # Sort candidates by distance so the first valid one is the nearest (stable: row-major tie-break).
    order = np.argsort(dist, axis=0, kind="stable")
    take = functools.partial(np.take_along_axis, indices=order, axis=0)
    return take(flat), take(inside)


def nearest_valid_index(
    valid: Bool[np.ndarray, "H W"], width: int, height: int
) -> tuple[Int[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
    """For each target pixel the flat source index of the nearest valid pixel in its footprint, and found."""
    flat, inside = _footprint(valid.shape[0], valid.shape[1], height, width)
    ok = inside & valid.reshape(-1)[flat]
    first = np.argmax(ok, axis=0)  # first True along the distance-sorted candidates
    found = np.take_along_axis(ok, first[None], axis=0)[0]
    index = np.take_along_axis(flat, first[None], axis=0)[0]
    return index, found


def resize_depth(
    depth: Float[np.ndarray, "H W"], width: int, height: int
) -> tuple[Float[np.ndarray, "h w"], Int[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
    """Nearest-valid-sample depth resize (see the module docstring); also the chosen indices, for normals."""
    index, found = nearest_valid_index(depth > 0, width, height)
    out = np.where(found, depth.reshape(-1)[index], 0.0).astype(np.float32)
    return out, index, found


def resize_max(values: Float[np.ndarray, "H W"], width: int, height: int) -> Float[np.ndarray, "h w"]:
    """The maximum over each target pixel's footprint (for boundary maps)."""
    flat, inside = _footprint(values.shape[0], values.shape[1], height, width)
    v = np.where(inside, values.reshape(-1)[flat], -np.inf)
    return v.max(axis=0).astype(np.float32)
