"""TUM RGB-D reader: file lists, ground truth, association, pose interpolation, calibration, load_tum.

Layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats): ``rgb/<t>.png`` (8-bit),
``depth/<t>.png`` (16-bit, metres x 5000, 0 missing), ``rgb.txt`` / ``depth.txt`` (``timestamp filename``),
``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, the camera-to-world pose of the colour camera).
"""

from __future__ import annotations

import bisect
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float

from .._camera import Intrinsics
from .._config import FusionConfig
from ._frame import DataError, Frame, Sequence
from ._io import (
    check_max_frames,
    imread,
    read_numbers,
    read_rgbd,
    require_dir,
    require_file,
    resize_color,
    resize_depth,
    resize_max,
)

DEPTH_SCALE = 5000.0  # TUM depth PNG value / 5000 = metres
MAX_DT = 0.02  # seconds: TUM's associate.py default
# TUM writes quaternions with 4 decimals (norm error up to ~2e-4); anything past 1 % is not a rotation.
QUATERNION_ATOL = 1e-2

_DEFAULT_CONFIG = FusionConfig()  # frozen, so one shared default is safe


# --- quaternions (x, y, z, w order, as TUM writes them) -------------------------------------------


def quat_to_matrix(q: Float[np.ndarray, "4"]) -> Float[np.ndarray, "3 3"]:
    """Rotation matrix of a quaternion (qx, qy, qz, qw); normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "4"]:
    """Quaternion (qx, qy, qz, qw), qw >= 0, of a rotation matrix (Shepperd's method: stable at any angle)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    i = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
    if i == 0:
        w = np.sqrt(1.0 + tr) / 2
        q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w]
    elif i == 1:
        x = np.sqrt(1.0 + 2 * r[0, 0] - tr) / 2
        q = [x, (r[0, 1] + r[1, 0]) / (4 * x), (r[0, 2] + r[2, 0]) / (4 * x), (r[2, 1] - r[1, 2]) / (4 * x)]
    elif i == 2:
        y = np.sqrt(1.0 + 2 * r[1, 1] - tr) / 2
        q = [(r[0, 1] + r[1, 0]) / (4 * y), y, (r[1, 2] + r[2, 1]) / (4 * y), (r[0, 2] - r[2, 0]) / (4 * y)]
    else:
        z = np.sqrt(1.0 + 2 * r[2, 2] - tr) / 2
        q = [(r[0, 2] + r[2, 0]) / (4 * z), (r[1, 2] + r[2, 1]) / (4 * z), z, (r[1, 0] - r[0, 1]) / (4 * z)]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation from q0 (a=0) to q1 (a=1) along the shorter arc."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0:  # q and -q are the same rotation: take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly identical: lerp is exact to rounding and avoids 0/0
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(dot, 1.0))
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)


def pose_matrix(t: np.ndarray, q: np.ndarray) -> Float[np.ndarray, "4 4"]:
    """4x4 float64 homogeneous matrix from a translation and a quaternion (qx, qy, qz, qw)."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(q)
    m[:3, 3] = t
    return m


# --- text files -----------------------------------------------------------------------------------


def _data_lines(path: Path, what: str):
    require_file(path, what)
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line.split()


def read_tum_list(path: str | Path) -> tuple[Float[np.ndarray, " N"], list[str]]:
    """``rgb.txt`` / ``depth.txt``: timestamps (float64) and file names relative to the sequence folder."""
    path = Path(path)
    times, files = [], []
    for lineno, parts in _data_lines(path, "file list"):
        try:
            times.append(float(parts[0]))
            files.append(parts[1])
        except (ValueError, IndexError):
            raise DataError(
                f"{path}:{lineno}: expected 'timestamp filename', got {' '.join(parts)!r}"
            ) from None
    return np.array(times, dtype=np.float64), files


def read_groundtruth(path: str | Path) -> tuple[Float[np.ndarray, " N"], Float[np.ndarray, "N 4 4"]]:
    """``groundtruth.txt``: sorted timestamps and camera-to-world 4x4 float64 poses."""
    path = Path(path)
    rows = []
    for lineno, parts in _data_lines(path, "ground truth file"):
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = []
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise DataError(
                f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw', got {' '.join(parts)!r}"
            )
        norm = float(np.linalg.norm(vals[4:]))
        if abs(norm - 1.0) > QUATERNION_ATOL:  # normalising noise would make an arbitrary rotation
            raise DataError(
                f"{path}:{lineno}: quaternion norm is {norm:.6g}, need 1 (within {QUATERNION_ATOL})"
            )
        rows.append(vals)
    if not rows:
        raise DataError(f"ground truth file has no poses: {path}")
    arr = np.array(rows, dtype=np.float64)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    poses = np.stack([pose_matrix(r[1:4], r[4:8]) for r in arr])
    return arr[:, 0], poses


def associate(rgb_times, depth_times, max_dt: float = MAX_DT, offset: float = 0.0) -> list[tuple[int, int]]:
    """Index pairs (i_rgb, i_depth) exactly as TUM's associate.py: one-to-one, nearest pairs first.

    Candidates are the pairs with |t_rgb - (t_depth + offset)| < max_dt (``offset`` is associate.py's
    ``--offset``, added to the second stream's timestamps); they are taken in order of increasing |dt|,
    each frame at most once. Returned sorted by rgb index. Candidates are found by bisection (the
    quadratic all-pairs list of associate.py is too slow for long sequences; the result is the same).
    """
    a = np.asarray(rgb_times, dtype=np.float64)
    b = np.asarray(depth_times, dtype=np.float64) + float(offset)
    order_b = np.argsort(b, kind="stable")
    sb = b[order_b]
    cands = []
    for i, t in enumerate(a):
        lo = bisect.bisect_left(sb, t - max_dt)
        hi = bisect.bisect_right(sb, t + max_dt)
        for k in range(lo, hi):
            dt = abs(t - sb[k])
            if dt < max_dt:
                cands.append((dt, i, int(order_b[k])))
    cands.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def unmatched_reason(i: int, rgb_times, depth_times, pairs, rgb_files, max_dt: float = MAX_DT) -> str:
    """Why RGB frame ``i`` got no depth frame in ``associate``: none near enough, or the near ones taken."""
    t = float(rgb_times[i])
    dep = np.asarray(depth_times, dtype=np.float64)
    near = np.nonzero(np.abs(dep - t) < max_dt)[0]
    if near.size == 0:
        nearest = float(np.min(np.abs(dep - t))) if dep.size else float("inf")
        return f"no depth frame within {max_dt} s (the nearest is {nearest:.3f} s away)"
    owner = {j: k for k, j in pairs}
    j = int(near[np.argmin(np.abs(dep[near] - t))])
    k = owner[j]
    return (
        f"its nearest depth frame ({abs(dep[j] - t):.3f} s away) is paired with {rgb_files[k]}, "
        f"which is nearer ({abs(dep[j] - rgb_times[k]):.3f} s; associate.py pairs each depth frame once)"
    )


def interpolate_pose(gt_times, gt_poses, t: float) -> Float[np.ndarray, "4 4"] | None:
    """Camera-to-world pose at time t: translation linear, rotation slerp; None outside the gt time span."""
    times = np.asarray(gt_times, dtype=np.float64)
    poses = np.asarray(gt_poses, dtype=np.float64)
    if times.size == 0 or t < times[0] or t > times[-1]:
        return None
    j = int(np.searchsorted(times, t, side="left"))
    if times[j] == t:
        return poses[j].copy()
    i = j - 1
    a = (t - times[i]) / (times[j] - times[i])
    trans = (1 - a) * poses[i, :3, 3] + a * poses[j, :3, 3]
    q = slerp(matrix_to_quat(poses[i, :3, :3]), matrix_to_quat(poses[j, :3, :3]), a)
    return pose_matrix(trans, q)


# --- calibration ----------------------------------------------------------------------------------

# Factory calibrations of the colour cameras (TUM file-formats page): (fx, fy, cx, cy, k1, k2, p1, p2, k3).
TUM_CALIBRATIONS: dict[str, tuple[float, ...]] = {
    "freiburg1": (
        517.306408,
        516.469215,
        318.643040,
        255.313989,
        0.262383,
        -0.953104,
        -0.005358,
        0.002628,
        1.163314,
    ),
    "freiburg2": (
        520.908620,
        521.007327,
        325.141442,
        249.701764,
        0.231222,
        -0.784899,
        -0.003257,
        -0.000105,
        0.917205,
    ),
    "freiburg3": (535.4, 539.2, 320.1, 247.6, 0.0, 0.0, 0.0, 0.0, 0.0),
}


TUM_CALIBRATION_SIZE = (640, 480)  # the factory calibrations are for the full-size Kinect images


def calibration_for(path_or_name: str | Path) -> tuple[Intrinsics, np.ndarray, tuple[int, int] | None]:
    """(intrinsics, 5 OpenCV distortion coefficients k1 k2 p1 p2 k3, the (width, height) they are for).

    ``<folder>/intrinsics.txt`` wins when the folder exists and has one (the synthetic sequences): 4
    numbers ``fx fy cx cy``, optionally followed by the 5 distortion coefficients, optionally followed by
    the calibration's ``width height`` (4, 6, 9 or 11 numbers; without a size the calibration is taken
    to be for the images as they are). Otherwise the name must contain freiburg1/2/3 (or fr1/fr2/fr3),
    e.g. ``rgbd_dataset_freiburg1_xyz``: TUM's factory calibrations, for 640x480.
    """
    p = Path(path_or_name)
    own = p / "intrinsics.txt"
    if own.is_file():
        v = read_numbers(own, "intrinsics file")
        if v.size not in (4, 6, 9, 11) or not np.all(np.isfinite(v)):
            raise DataError(
                "intrinsics file must hold 'fx fy cx cy', optionally 5 distortion coefficients, optionally "
                f"'width height' (4, 6, 9 or 11 finite numbers), got {v.size}: {own}"
            )
        if not (v[0] > 0 and v[1] > 0):
            raise DataError(f"intrinsics file: fx and fy must be > 0, got fx={v[0]}, fy={v[1]}: {own}")
        size = None
        if v.size in (6, 11):
            if not (v[-2] >= 1 and v[-1] >= 1 and v[-2] == int(v[-2]) and v[-1] == int(v[-1])):
                raise DataError(f"intrinsics file: width and height must be positive integers: {own}")
            size = (int(v[-2]), int(v[-1]))
            v = v[:-2]
        dist = np.zeros(5) if v.size == 4 else v[4:]
        return Intrinsics(*v[:4]), dist, size
    name = p.name.lower()
    for key, cal in TUM_CALIBRATIONS.items():
        if key in name or f"fr{key[-1]}" in name:
            return Intrinsics(*cal[:4]), np.array(cal[4:], dtype=np.float64), TUM_CALIBRATION_SIZE
    raise DataError(
        f"cannot tell the TUM camera of {p.name!r}: need freiburg1/2/3 in its name or an intrinsics.txt"
    )


def calibration_at_size(
    k: Intrinsics, calibrated_size: tuple[int, int] | None, size: tuple[int, int], path: Path
) -> Intrinsics:
    """The intrinsics for images of ``size`` (width, height) from a calibration for ``calibrated_size``.

    An image of another size with the same aspect ratio is taken to be the calibrated image resized
    (e.g. 320x240 from 640x480): K is scaled with ``Intrinsics.scaled``. The distortion coefficients act
    on normalised coordinates (x / z, y / z), so they are unchanged by a resize. Another aspect ratio
    (a crop) cannot be told apart from a different camera: an error naming the file and both sizes.
    """
    if calibrated_size is None or tuple(size) == tuple(calibrated_size):
        return k
    (cw, ch), (w, h) = calibrated_size, size
    if abs(w / h - cw / ch) > 0.01 * cw / ch:
        raise DataError(
            f"image is {w}x{h} but the calibration is for {cw}x{ch}, another aspect ratio (a crop?): {path}"
        )
    return k.scaled(w / cw, h / ch)


def _intrinsics_tuple(k: Intrinsics) -> tuple[float, float, float, float]:
    return float(k.fx), float(k.fy), float(k.cx), float(k.cy)


class _Undistorter:
    """Remap tables for one camera (built once per sequence); new camera matrix = K: intrinsics kept."""

    def __init__(self, k: Intrinsics, dist: np.ndarray, width: int, height: int):
        self.active = bool(np.any(dist != 0))
        if self.active:
            fx, fy, cx, cy = _intrinsics_tuple(k)
            km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
            self.maps = cv2.initUndistortRectifyMap(km, dist, None, km, (width, height), cv2.CV_32FC1)
            self.size = (height, width)

    def _check(self, img, name):
        if img.shape[:2] != self.size:
            raise DataError(
                f"image is {img.shape[1]}x{img.shape[0]}, calibration is for "
                f"{self.size[1]}x{self.size[0]}: {name}"
            )

    def image(self, img, name):
        if not self.active:
            return img
        self._check(img, name)
        return cv2.remap(img, *self.maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def nearest(self, img, name):
        # Nearest for depth (and normals/boundaries): interpolating would invent depths across edges/holes.
        if not self.active:
            return img
        self._check(img, name)
        return cv2.remap(
            img, *self.maps, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )


def read_normals_png(path: Path) -> Float[np.ndarray, "H W 3"]:
    """Normals written by the synthetic generator: 16-bit RGB PNG of (n + 1) / 2 * 65535; (0,0,0) = none.

    Channel order in the file is R = n.x, G = n.y, B = n.z (cv2 reads BGR; we flip it back).
    """
    require_file(path, "normals image")
    raw = imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(f"unreadable or truncated normals PNG: {path}")
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise DataError(f"normals PNG must be 16-bit 3-channel: {path}")
    raw = raw[..., ::-1]
    n = raw.astype(np.float32) / 65535.0 * 2.0 - 1.0
    n[np.all(raw == 0, axis=-1)] = 0.0
    return n


def read_boundaries_png(path: Path) -> Float[np.ndarray, "H W"]:
    """8-bit boundary map (255 = boundary) as float32 in [0, 1]."""
    require_file(path, "boundaries image")
    raw = imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise DataError(f"unreadable, truncated or non-greyscale boundaries PNG: {path}")
    return raw.astype(np.float32) / float(np.iinfo(raw.dtype).max)


def resize_normals(normals: np.ndarray, index: np.ndarray, found: np.ndarray) -> np.ndarray:
    """Normals at the source pixels the depth resize chose (so normals and depth describe the same sample)."""
    n = normals.reshape(-1, 3)[index]
    n = np.where(found[..., None], n, 0.0)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 0.5, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)


def load_tum(
    path: str | Path,
    *,
    config: FusionConfig = _DEFAULT_CONFIG,
    max_frames: int | None = None,
    strict: bool = False,
    time_offset: float = 0.0,
) -> Sequence:
    """Read a TUM RGB-D sequence folder into undistorted, resized, posed frames.

    RGB and depth frames are associated as TUM's associate.py does (``associate``). An RGB frame left
    without a depth frame is skipped and counted as ``dropped["no_depth"]`` (every complete TUM
    sequence has a few), or with ``strict`` an error naming it and the real cause. An RGB frame outside
    the ground-truth time span is skipped (``"no_pose"``). ``time_offset`` (seconds, associate.py's
    ``--offset`` with groundtruth.txt as the second file) is added to the ground-truth timestamps: the
    pose of an RGB frame at time t is the trajectory at t - time_offset (a positive offset reads the
    motion capture earlier, for a camera whose timestamps lag its exposure). ``max_frames`` keeps the
    first N frames that survive. Intrinsics and distortion belong to the calibration's own image size;
    frames of another size are handled by ``calibration_at_size``.
    """
    max_frames = check_max_frames(max_frames)
    if isinstance(time_offset, bool) or not isinstance(time_offset, int | float | np.floating):
        raise DataError(f"time_offset must be a number of seconds, got {time_offset!r}")
    if not np.isfinite(time_offset):
        raise DataError(f"time_offset must be finite, got {time_offset!r}")
    root = require_dir(Path(path), "TUM sequence")
    rgb_t, rgb_f = read_tum_list(root / "rgb.txt")
    dep_t, dep_f = read_tum_list(root / "depth.txt")
    if not rgb_f:
        raise DataError(f"no frames listed in {root / 'rgb.txt'}")
    gt_t, gt_p = read_groundtruth(root / "groundtruth.txt")
    k, dist, calibrated_size = calibration_for(root)

    pairs = associate(rgb_t, dep_t, MAX_DT)
    if not pairs:
        raise DataError(f"no RGB frame has a depth frame within {MAX_DT} s, e.g. {root / rgb_f[0]}")
    dropped = {"no_depth": len(rgb_f) - len(pairs), "no_pose": 0}
    if dropped["no_depth"] and strict:
        first = sorted(set(range(len(rgb_f))) - {i for i, _ in pairs})[0]
        reason = unmatched_reason(first, rgb_t, dep_t, pairs, rgb_f)
        raise DataError(
            f"{root / rgb_f[first]}: {reason}; {dropped['no_depth']} RGB frames have no depth frame "
            "(without strict / --strict they are skipped)"
        )
    chosen = []
    for i, j in pairs:
        pose = interpolate_pose(gt_t + float(time_offset), gt_p, rgb_t[i])
        if pose is None:
            dropped["no_pose"] += 1
            continue
        chosen.append((i, j, pose))
    if not chosen:
        raise DataError(
            f"no RGB frame lies within the ground-truth time span of {root / 'groundtruth.txt'} "
            f"({len(pairs)} RGB frames with depth, time offset {time_offset} s)"
        )
    if max_frames is not None:
        chosen = chosen[:max_frames]

    has_targets = (root / "normals").is_dir() and (root / "boundaries").is_dir()
    w, h = config.width, config.height
    undist = None
    frames = []
    for i, j, pose in chosen:
        rgb_path, dep_path = root / rgb_f[i], root / dep_f[j]
        image, depth = read_rgbd(rgb_path, dep_path, DEPTH_SCALE)
        if undist is None:
            src_h, src_w = depth.shape
            k_src = calibration_at_size(k, calibrated_size, (src_w, src_h), rgb_path)
            undist = _Undistorter(k_src, dist, src_w, src_h)
            out_k = k_src.scaled(w / src_w, h / src_h)
        elif depth.shape != (src_h, src_w):
            raise DataError(
                f"frame size {depth.shape[1]}x{depth.shape[0]} differs from the first frame's "
                f"{src_w}x{src_h}: {dep_path}"
            )
        image = resize_color(undist.image(image, rgb_path), w, h)
        depth_r, index, found = resize_depth(undist.nearest(depth, dep_path), w, h)
        normals = boundaries = None
        if has_targets:
            stem = Path(rgb_f[i]).name
            n = undist.nearest(read_normals_png(root / "normals" / stem), root / "normals" / stem)
            normals = resize_normals(n, index, found)
            b = undist.nearest(read_boundaries_png(root / "boundaries" / stem), root / "boundaries" / stem)
            boundaries = resize_max(b, w, h)
        frames.append(
            Frame(
                image=np.clip(image, 0.0, 1.0).astype(np.float32),
                depth=depth_r,
                world_from_camera=pose,
                intrinsics=out_k,
                timestamp=float(rgb_t[i]),
                name=Path(rgb_f[i]).stem,
                normals=normals,
                boundaries=boundaries,
            )
        )
    return Sequence(name=root.name, frames=frames, dropped=dropped)
