"""Your own posed images: an image folder, the four pose formats, K.txt, and ``load_posed_images``.

Pose formats (every pose is returned camera-to-world, x right, y down, z forward, and checked rigid:
R^T R = I, det R = 1, last row 0 0 0 1, within 1e-3; errors name the file and line):

- ``tum``: a TUM trajectory, ``timestamp tx ty tz qx qy qz qw`` per line (camera-to-world; the
  quaternion's norm must be 1 within 1e-2, then it is normalised). Images are matched by the timestamps in
  their file names (``1305031102.175304.png``) when every stem is a number inside the trajectory's time
  span (+-0.02 s): translation interpolated linearly and rotation by slerp between the two nearest poses,
  which must be at most 0.1 s apart from the image. Otherwise by order: the i-th pose is the i-th image
  in sorted file-name order, and the counts must match.
- ``colmap``: a COLMAP model folder, text or binary, read with pycolmap (``_colmap.py``; its
  ``sparse/0`` is found too). Images are matched by ``NAME`` (the path relative to the image folder, or
  else the file name); the folder may hold any subset of the model's images (the others are counted in
  ``dropped["not_in_folder"]``). Each image keeps its own camera (COLMAP's default is one camera per
  image, and ``colmap image_undistorter`` writes images of slightly different sizes): every camera model
  COLMAP has is undistorted to a pinhole camera before the crop, and each frame carries its own fitted
  intrinsics. COLMAP puts the centre of the top-left pixel at (0.5, 0.5), this library at (0, 0), so
  cx = cx_colmap - 0.5 and cy = cy_colmap - 0.5.
- ``matrices``: one flattened row-major 4x4 camera-to-world matrix per line, in sorted file-name order
  (``world_to_camera=True`` for the other convention); the counts must match.
- ``dvmvs``: a DeepVideoMVS folder as a whole (``images/``, ``poses.txt`` as ``matrices``, ``K.txt``).

Images (PNG / JPG; one size for all unless each has its own COLMAP camera) are fitted to the keyframe
resolution by a centre crop to its aspect ratio and a resize, with the intrinsics following (``Fit`` in
``_dvmvs.py``), frame by frame.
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
from ._colmap import ColmapCamera, read_colmap_model
from ._dvmvs import Fit, list_images, read_camera_matrix, read_pose_lines, rigid_pose
from ._frame import DataError
from ._io import check_max_frames, read_color, require_dir, require_file
from ._tum import MAX_DT, interpolate_pose, pose_matrix

POSE_FORMATS = ("tum", "colmap", "matrices", "dvmvs")
QUATERNION_NORM_TOL = 1e-2  # TUM files store 4-6 decimals
TUM_MAX_GAP = 0.1  # s: an image's nearest trajectory pose must be this close to interpolate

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


# --- loading --------------------------------------------------------------------------------------


def _shared(values: list, what: str):
    first = values[0]
    for v in values[1:]:
        if v != first:
            raise DataError(f"the frames have different {what}: use the per-frame list")
    return first


def _key(k: Intrinsics) -> tuple[float, ...]:
    return tuple(float(v) for v in (k.fx, k.fy, k.cx, k.cy))


@dataclasses.dataclass(frozen=True)
class PosedImages:
    """Images fitted to the keyframe resolution, with camera-to-world poses and each frame's intrinsics.

    images: (N, h, w, 3) float32 RGB in [0, 1]; poses: (N, 4, 4) float64 camera-to-world;
    frame_intrinsics: of each fitted image (a COLMAP model may have one camera per image, and images of
    different sizes); names: the image file stems; fits: each frame's crop and resize;
    frame_source_intrinsics: of each original (undistorted) image; distortions: each frame's OpenCV
    k1 k2 p1 p2 k3-k6 (zeros: none, or a non-OpenCV COLMAP model undistorted through pycolmap);
    matched_by: how poses were matched; dropped: images left out, by reason (``no_pose`` only with
    ``skip_unposed``; ``not_in_folder``: model images that are not in the folder);
    point_ids: for COLMAP input, the ids of the model's 3D points each frame observes, and
    points_xyz: those points' world positions by id (view selection, ``fusion_jax._views``).
    ``intrinsics`` / ``fit`` / ``source_intrinsics`` / ``distortion``: the one all frames share.
    """

    images: np.ndarray
    poses: np.ndarray
    frame_intrinsics: list[Intrinsics]
    names: list[str]
    paths: list[Path]
    fits: list[Fit]
    frame_source_intrinsics: list[Intrinsics]
    distortions: list[np.ndarray]
    matched_by: str
    dropped: dict[str, int]
    point_ids: list[np.ndarray] | None = None
    points_xyz: dict[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.names)

    @property
    def intrinsics(self) -> Intrinsics:
        _shared([_key(k) for k in self.frame_intrinsics], "intrinsics")
        return self.frame_intrinsics[0]

    @property
    def source_intrinsics(self) -> Intrinsics:
        _shared([_key(k) for k in self.frame_source_intrinsics], "source intrinsics")
        return self.frame_source_intrinsics[0]

    @property
    def fit(self) -> Fit:
        return _shared(self.fits, "crops (image sizes)")

    @property
    def distortion(self) -> np.ndarray:
        _shared([tuple(d) for d in self.distortions], "distortions")
        return self.distortions[0]

    @property
    def shared_intrinsics(self) -> bool:
        return len({_key(k) for k in self.frame_intrinsics}) == 1


def _relative_names(paths: list[Path], root: Path) -> list[str]:
    return [p.relative_to(root).as_posix() for p in paths]


def _colmap_poses(paths, root, model_dir):
    """Each image's ColmapImage (None: not registered), the model, and how many model images are not
    in the folder (skipped: a folder may hold any subset of a model's images)."""
    model = read_colmap_model(model_dir)
    images = model.images
    by_file = {}
    for name in images:
        by_file.setdefault(Path(name).name, []).append(name)
    out, matched = [], set()
    for rel, p in zip(_relative_names(paths, root), paths, strict=True):
        name = rel if rel in images else (by_file[p.name][0] if len(by_file.get(p.name, [])) == 1 else None)
        out.append(None if name is None else images[name])
        if name is not None:
            matched.add(name)
    if not matched:
        raise DataError(f"no image of {root} is in the COLMAP model {model.path} (matched by NAME)")
    return out, model, len(images) - len(matched)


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
    matched_by = "order"
    model = None
    dropped = {}
    if format == "colmap":
        per_image, model, not_in_folder = _colmap_poses(paths, root, poses)
        if not_in_folder:
            dropped["not_in_folder"] = not_in_folder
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
        where = poses if model is None else model.path
        raise DataError(
            f"{missing[0]}: no pose in {where} ({len(missing)} of {len(paths)} images have none; "
            f"pass skip_unposed / --skip-unposed to leave them out)"
        )
    if missing:
        dropped["no_pose"] = len(missing)
    chosen = [(p, m) for p, m in zip(paths, per_image, strict=True) if m is not None]
    if not chosen:
        raise DataError(f"no image of {root} has a pose in {poses}")
    if max_frames is not None:
        chosen = chosen[:max_frames]

    # One (intrinsics, distortion or COLMAP camera) for every frame, or each COLMAP image's own camera.
    dist = np.zeros(8)
    if isinstance(intrinsics, str | Path):
        k = read_camera_matrix(intrinsics)
    elif intrinsics is not None:
        k = intrinsics
    elif model is not None:
        k = None  # each image's own camera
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

    maps_of: dict = {}  # one undistortion map per camera (COLMAP) or for all (others)

    def camera_of(p, m, image):
        """(source intrinsics, distortion, remap maps or None) of one image."""
        h0, w0 = image.shape[:2]
        if k is None:
            cam: ColmapCamera = m.camera
            if (cam.width, cam.height) != (w0, h0):
                raise DataError(f"{p} is {w0}x{h0} but its COLMAP camera is {cam.width}x{cam.height}")
            if cam not in maps_of:
                d = cam.distortion()
                maps_of[cam] = (cam.intrinsics(), np.zeros(8) if d is None else d, cam.undistort_maps())
            return maps_of[cam]
        if (w0, h0) not in maps_of:
            if maps_of:
                (w1, h1), _ = next(iter(maps_of.items()))
                raise DataError(
                    f"images of mixed sizes: {p} is {w0}x{h0}, {chosen[0][0].name} is {w1}x{h1} "
                    f"(one set of intrinsics needs one size)"
                )
            maps = None
            if np.any(dist != 0):
                km = np.array([[float(k.fx), 0, float(k.cx)], [0, float(k.fy), float(k.cy)], [0, 0, 1]])
                maps = cv2.initUndistortRectifyMap(km, dist, None, km, (w0, h0), cv2.CV_32FC1)
            maps_of[(w0, h0)] = (k, dist, maps)
        return maps_of[(w0, h0)]

    out, fits, fitted_k, source_k, dists = [], [], [], [], []
    for p, m in tqdm(chosen, desc="images", unit="image", disable=not progress, leave=False):
        image = read_color(p)
        kk, dd, maps = camera_of(p, m, image)
        if maps is not None:
            image = cv2.remap(image, *maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        fit = Fit.centre_crop(image.shape[1], image.shape[0], config.width, config.height)
        out.append(fit.color(image))
        fits.append(fit)
        fitted_k.append(fit.intrinsics(kk))
        source_k.append(kk)
        dists.append(dd)
    point_ids = points_xyz = None
    if model is not None:
        point_ids = [m.point_ids for _, m in chosen]
        points_xyz = dict(zip(model.point_ids.tolist(), model.point_xyz, strict=True))
    return PosedImages(
        images=np.stack(out),
        poses=np.stack([m.world_from_camera if model is not None else m for _, m in chosen]),
        frame_intrinsics=fitted_k,
        names=[p.stem for p, _ in chosen],
        paths=[p for p, _ in chosen],
        fits=fits,
        frame_source_intrinsics=source_k,
        distortions=dists,
        matched_by=matched_by,
        dropped=dropped,
        point_ids=point_ids,
        points_xyz=points_xyz,
    )
