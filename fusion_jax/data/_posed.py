"""Your own posed images: an image folder, the four pose formats, K.txt, and ``load_posed_images``.

Pose formats (every pose is returned camera-to-world, x right, y down, z forward, and checked rigid:
R^T R = I, det R = 1, last row 0 0 0 1, within 1e-3; errors name the file and line):

- ``tum``: a TUM trajectory, ``timestamp tx ty tz qx qy qz qw`` per line (camera-to-world; the
  quaternion's norm must be 1 within 1e-2, then it is normalised). Images are matched by the timestamps in
  their file names (``1305031102.175304.png``) when every stem is a number inside the trajectory's time
  span (+-0.02 s): translation interpolated linearly and rotation by slerp between the two nearest poses,
  which must be at most 0.1 s apart from the image. Otherwise by order: the i-th pose is the i-th image
  in sorted file-name order, and the counts must match.
- ``colmap``: a COLMAP text model folder (``cameras.txt``, ``images.txt``; ``points3D.txt`` is not read).
  ``images.txt`` holds world-to-camera poses ``QW QX QY QZ TX TY TZ`` (Hamilton, scalar first), so the
  camera-to-world pose is [R^T | -R^T t]. Images are matched by ``NAME`` (the path relative to the
  image folder, or else the file name). Intrinsics come from ``cameras.txt``: ``SIMPLE_PINHOLE``,
  ``PINHOLE``, and ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV``, which are undistorted with
  OpenCV before the crop (new camera matrix = K). COLMAP puts the centre of the top-left pixel at
  (0.5, 0.5), this library at (0, 0), so cx = cx_colmap - 0.5 and cy = cy_colmap - 0.5.
- ``matrices``: one flattened row-major 4x4 camera-to-world matrix per line, in sorted file-name order
  (``world_to_camera=True`` for the other convention); the counts must match.
- ``dvmvs``: a DeepVideoMVS folder as a whole (``images/``, ``poses.txt`` as ``matrices``, ``K.txt``).

Images (PNG / JPG, one size for all) are fitted to the keyframe resolution by a centre crop to its
aspect ratio and a resize, with the intrinsics following (``Fit`` in ``_dvmvs.py``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float
from tqdm import tqdm

from .._camera import Intrinsics
from .._config import FusionConfig
from ._dvmvs import Fit, list_images, read_camera_matrix, read_pose_lines, rigid_pose
from ._frame import DataError
from ._io import check_max_frames, read_color, require_dir, require_file
from ._tum import MAX_DT, interpolate_pose, pose_matrix

POSE_FORMATS = ("tum", "colmap", "matrices", "dvmvs")
QUATERNION_NORM_TOL = 1e-2  # TUM files store 4-6 decimals
TUM_MAX_GAP = 0.1  # s: an image's nearest trajectory pose must be this close to interpolate
COLMAP_MODELS = {  # model -> parameter names
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
DISTORTION = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")  # OpenCV's order

_DEFAULT_CONFIG = FusionConfig()  # frozen, so one shared default is safe

read_intrinsics = read_camera_matrix  # K.txt: a 3x3 matrix or fx fy cx cy


# --- quaternions ----------------------------------------------------------------------------------


def _unit_quaternion(q, where: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise DataError(f"{where}: quaternion norm is {norm:.4g}, need 1 (within {QUATERNION_NORM_TOL})")
    return q / norm


# --- TUM trajectories -----------------------------------------------------------------------------


def _lines(path: Path):
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line


def read_tum_trajectory(path: str | Path) -> tuple[Float[np.ndarray, " N"], Float[np.ndarray, "N 4 4"]]:
    """A TUM trajectory file: timestamps and camera-to-world poses, in file order."""
    path = require_file(Path(path), "trajectory file")
    times, poses = [], []
    for lineno, line in _lines(path):
        where = f"{path}:{lineno}"
        try:
            vals = np.array(line.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            vals = np.zeros(0)
        if vals.size != 8 or not np.all(np.isfinite(vals)):
            raise DataError(f"{where}: expected 'timestamp tx ty tz qx qy qz qw', got {line[:80]!r}")
        q = _unit_quaternion(vals[4:8], where)
        times.append(vals[0])
        poses.append(rigid_pose(pose_matrix(vals[1:4], q), where))
    if not poses:
        raise DataError(f"trajectory file has no poses: {path}")
    return np.array(times), np.stack(poses)


def _stem_times(paths: list[Path]) -> np.ndarray | None:
    try:
        return np.array([float(p.stem) for p in paths], dtype=np.float64)
    except ValueError:
        return None


def match_tum_trajectory(
    paths: list[Path], times: np.ndarray, poses: np.ndarray, source: Path
) -> tuple[list[np.ndarray | None], str]:
    """Each image's pose (None: none near its timestamp) and how they were matched ("timestamps", "order")."""
    stamps = _stem_times(paths)
    order = np.argsort(times, kind="stable")
    st, sp = times[order], poses[order]
    if stamps is not None and np.all((stamps >= st[0] - MAX_DT) & (stamps <= st[-1] + MAX_DT)):
        out = []
        for t in stamps:
            j = int(np.argmin(np.abs(st - t)))
            if abs(st[j] - t) > TUM_MAX_GAP:
                out.append(None)
            else:
                out.append(interpolate_pose(st, sp, float(np.clip(t, st[0], st[-1]))))
        return out, "timestamps"
    if len(poses) != len(paths):
        why = "are not timestamps" if stamps is None else "are not timestamps within its time span"
        raise DataError(
            f"{source} has {len(poses)} poses for {len(paths)} images (their names {why}, "
            f"so poses are matched by order)"
        )
    return list(poses), "order"


# --- COLMAP text models ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ColmapCamera:
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def intrinsics(self) -> tuple[Intrinsics, np.ndarray]:
        """(pinhole intrinsics in this library's pixel convention, OpenCV distortion k1 k2 p1 p2 k3-k6)."""
        p = dict(zip(COLMAP_MODELS[self.model], self.params, strict=True))
        fx = p.get("fx", p.get("f"))
        fy = p.get("fy", p.get("f"))
        dist = np.array([p.get(name, 0.0) for name in DISTORTION])
        return Intrinsics(fx, fy, p["cx"] - 0.5, p["cy"] - 0.5), dist


def read_colmap_cameras(path: str | Path) -> dict[int, ColmapCamera]:
    """``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line."""
    path = require_file(Path(path), "COLMAP cameras file")
    cams = {}
    for lineno, line in _lines(path):
        where = f"{path}:{lineno}"
        parts = line.split()
        if len(parts) < 4:
            raise DataError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]', got {line[:80]!r}")
        model = parts[1]
        if model not in COLMAP_MODELS:
            raise DataError(
                f"{where}: camera model {model} is not supported; known: {', '.join(COLMAP_MODELS)} "
                f"(undistort the images with colmap image_undistorter for others)"
            )
        try:
            cam_id, width, height = int(parts[0]), int(parts[2]), int(parts[3])
            params = tuple(float(v) for v in parts[4:])
        except ValueError:
            raise DataError(
                f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]', got {line[:80]!r}"
            ) from None
        if len(params) != len(COLMAP_MODELS[model]):
            raise DataError(
                f"{where}: {model} takes {len(COLMAP_MODELS[model])} parameters "
                f"({' '.join(COLMAP_MODELS[model])}), got {len(params)}"
            )
        cams[cam_id] = ColmapCamera(model, width, height, params)
    if not cams:
        raise DataError(f"COLMAP cameras file has no cameras: {path}")
    return cams


def read_colmap_images(path: str | Path) -> dict[str, tuple[Float[np.ndarray, "4 4"], int]]:
    """``images.txt``: NAME -> (camera-to-world pose, CAMERA_ID).

    Two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (world-to-camera), then its
    2D points (possibly an empty line), which are skipped.
    """
    path = require_file(Path(path), "COLMAP images file")
    lines = path.read_text().splitlines()
    out = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        lineno = i + 1
        i += 1
        if not line or line.startswith("#"):
            continue
        i += 1  # the POINTS2D line that follows every image line
        where = f"{path}:{lineno}"
        parts = line.split()
        try:
            if len(parts) < 10:
                raise ValueError
            vals = np.array(parts[1:8], dtype=np.float64)
            cam_id = int(parts[8])
        except ValueError:
            raise DataError(
                f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {line[:80]!r}"
            ) from None
        if not np.all(np.isfinite(vals)):
            raise DataError(f"{where}: pose is not finite")
        qw, qx, qy, qz = _unit_quaternion(vals[:4], where)
        camera_from_world = pose_matrix(vals[4:7], np.array([qx, qy, qz, qw]))
        world_from_camera = np.eye(4)
        world_from_camera[:3, :3] = camera_from_world[:3, :3].T
        world_from_camera[:3, 3] = -camera_from_world[:3, :3].T @ vals[4:7]
        name = " ".join(parts[9:])  # COLMAP names may contain spaces
        out[name] = (rigid_pose(world_from_camera, where), cam_id)
    if not out:
        raise DataError(f"COLMAP images file has no images: {path}")
    return out


def read_colmap_model(
    folder: str | Path,
) -> tuple[dict[str, tuple[np.ndarray, int]], dict[int, ColmapCamera]]:
    """A COLMAP text model folder: (images.txt's NAME -> (camera-to-world, CAMERA_ID), cameras.txt)."""
    root = require_dir(Path(folder), "COLMAP model")
    if (root / "cameras.bin").is_file() and not (root / "cameras.txt").is_file():
        raise DataError(
            f"{root} holds a binary COLMAP model; convert it with "
            f"'colmap model_converter --output_type TXT' first"
        )
    cameras = read_colmap_cameras(root / "cameras.txt")
    images = read_colmap_images(root / "images.txt")
    for name, (_, cam_id) in images.items():
        if cam_id not in cameras:
            raise DataError(f"{root / 'images.txt'}: image {name} uses camera {cam_id}, not in cameras.txt")
    return images, cameras


# --- loading --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PosedImages:
    """Images fitted to the keyframe resolution, with camera-to-world poses and one set of intrinsics.

    images: (N, h, w, 3) float32 RGB in [0, 1]; poses: (N, 4, 4) float64 camera-to-world; intrinsics:
    of the fitted images; names: the image file stems; fit: the crop and resize applied;
    source_intrinsics: of the original (undistorted) images; matched_by: how poses were matched;
    dropped: images left out (only with ``skip_unposed``), by reason.
    """

    images: np.ndarray
    poses: np.ndarray
    intrinsics: Intrinsics
    names: list[str]
    paths: list[Path]
    fit: Fit
    source_intrinsics: Intrinsics
    distortion: np.ndarray
    matched_by: str
    dropped: dict[str, int]

    def __len__(self) -> int:
        return len(self.names)


def _relative_names(paths: list[Path], root: Path) -> list[str]:
    return [p.relative_to(root).as_posix() for p in paths]


def _colmap_poses(paths, root, model_dir):
    images, cameras = read_colmap_model(model_dir)
    by_file = {}
    for name in images:
        by_file.setdefault(Path(name).name, []).append(name)
    out, used, matched = [], set(), set()
    for rel, p in zip(_relative_names(paths, root), paths, strict=True):
        name = rel if rel in images else (by_file[p.name][0] if len(by_file.get(p.name, [])) == 1 else None)
        out.append(None if name is None else images[name])
        if name is not None:
            matched.add(name)
            used.add(images[name][1])
    if not used:
        raise DataError(f"no image of {root} is in the COLMAP model {model_dir} (matched by NAME)")
    extra = [n for n in images if n not in matched]
    if extra:
        raise DataError(
            f"{Path(model_dir) / 'images.txt'} has {len(images)} poses for {len(paths)} images: "
            f"{extra[0]} is not in {root}"
        )
    cams = {cameras[c] for c in used}
    intrinsics = {(c.model, c.params) for c in cams}
    if len(intrinsics) > 1:
        raise DataError(
            f"{Path(model_dir) / 'cameras.txt'}: the images use {len(intrinsics)} different cameras; "
            f"need one set of intrinsics"
        )
    return [None if v is None else v[0] for v in out], next(iter(cams))


def load_posed_images(
    images: str | Path,
    poses: str | Path | None = None,
    *,
    format: str,
    intrinsics: Intrinsics | str | Path | None = None,
    distortion=None,
    world_to_camera: bool = False,
    config: FusionConfig = _DEFAULT_CONFIG,
    skip_unposed: bool = False,
    max_frames: int | None = None,
    progress: bool = False,
) -> PosedImages:
    """Read an image folder and its poses (``format`` in POSE_FORMATS; see the module docstring).

    ``intrinsics`` (an ``Intrinsics`` of the original images, or a K.txt path) is needed for ``tum`` and
    ``matrices`` and overrides the model's for ``colmap`` / ``dvmvs``; ``distortion`` (OpenCV k1 k2 p1 p2
    [k3 [k4 k5 k6]]) undistorts the images first. An image with no pose is an error unless ``skip_unposed``
    (then it is dropped and counted). ``max_frames`` keeps the first N posed images.
    """
    if format not in POSE_FORMATS:
        raise DataError(f"unknown pose format {format!r}; known: {', '.join(POSE_FORMATS)}")
    if world_to_camera and format != "matrices":
        raise DataError(f"--world-to-camera applies to --format matrices only, not {format}")
    max_frames = check_max_frames(max_frames)
    root = Path(images)
    if format == "dvmvs":
        dv = require_dir(root, "DeepVideoMVS")
        root = dv / "images"
        poses = dv / "poses.txt" if poses is None else poses
    paths = list_images(root)
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        dup = next(s for s in stems if stems.count(s) > 1)
        raise DataError(f"{root}: two images share the stem {dup!r} (outputs are named after it)")
    if poses is None:
        raise DataError(f"--format {format} needs a pose file or folder (--poses)")
    poses = Path(poses)
    model_camera = None
    matched_by = "order"
    if format == "colmap":
        per_image, model_camera = _colmap_poses(paths, root, poses)
        matched_by = "name"
    elif format == "tum":
        per_image, matched_by = match_tum_trajectory(paths, *read_tum_trajectory(poses), poses)
    else:
        arr = read_pose_lines(poses, world_to_camera=world_to_camera)
        if len(arr) != len(paths):
            raise DataError(f"{poses} has {len(arr)} poses for {len(paths)} images in {root}")
        per_image = list(arr)
    missing = [p for p, m in zip(paths, per_image, strict=True) if m is None]
    if missing and not skip_unposed:
        raise DataError(
            f"{missing[0]}: no pose in {poses} ({len(missing)} of {len(paths)} images have none; "
            f"pass skip_unposed / --skip-unposed to leave them out)"
        )
    chosen = [(p, m) for p, m in zip(paths, per_image, strict=True) if m is not None]
    if not chosen:
        raise DataError(f"no image of {root} has a pose in {poses}")
    if max_frames is not None:
        chosen = chosen[:max_frames]

    dist = np.zeros(8)
    if isinstance(intrinsics, str | Path):
        k = read_camera_matrix(intrinsics)
    elif intrinsics is not None:
        k = intrinsics
    elif model_camera is not None:
        k, dist = model_camera.intrinsics()
    elif format == "dvmvs":
        k = read_camera_matrix(Path(images) / "K.txt")
    else:
        raise DataError(f"--format {format} needs intrinsics: --intrinsics K.txt or --fx --fy --cx --cy")
    if distortion is not None:
        d = np.asarray(distortion, dtype=np.float64).ravel()
        if d.size not in (4, 5, 8) or not np.all(np.isfinite(d)):
            raise DataError(
                f"distortion must be 4, 5 or 8 finite numbers (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {d.tolist()}"
            )
        dist = np.concatenate([d, np.zeros(8 - d.size)])

    fit = maps = None
    out = []
    for p, _ in tqdm(chosen, desc="images", unit="image", disable=not progress, leave=False):
        image = read_color(p)
        if fit is None:
            h0, w0 = image.shape[:2]
            if model_camera is not None and (model_camera.width, model_camera.height) != (w0, h0):
                raise DataError(
                    f"{p} is {w0}x{h0} but its COLMAP camera is {model_camera.width}x{model_camera.height}"
                )
            fit = Fit.centre_crop(w0, h0, config.width, config.height)
            if np.any(dist != 0):
                km = np.array([[float(k.fx), 0, float(k.cx)], [0, float(k.fy), float(k.cy)], [0, 0, 1]])
                maps = cv2.initUndistortRectifyMap(km, dist, None, km, (w0, h0), cv2.CV_32FC1)
        elif image.shape[:2] != (fit.source_height, fit.source_width):
            raise DataError(
                f"images of mixed sizes: {p} is {image.shape[1]}x{image.shape[0]}, "
                f"{chosen[0][0].name} is {fit.source_width}x{fit.source_height}"
            )
        if maps is not None:
            image = cv2.remap(image, *maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out.append(fit.color(image))
    return PosedImages(
        images=np.stack(out),
        poses=np.stack([m for _, m in chosen]),
        intrinsics=fit.intrinsics(k),
        names=[p.stem for p, _ in chosen],
        paths=[p for p, _ in chosen],
        fit=fit,
        source_intrinsics=k,
        distortion=dist,
        matched_by=matched_by,
        dropped={"no_pose": len(missing)} if missing else {},
    )
