"""COLMAP models through pycolmap: text or binary, every camera model, one camera per image.

``read_colmap_model(folder)`` reads what ``colmap mapper`` / ``pycolmap.incremental_mapping`` /
``colmap image_undistorter`` write (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``) with
pycolmap's own reader, and returns each registered image's camera-to-world pose, its camera and the ids
of the 3D points it observes (the covisibility that view selection reads, ``fusion_jax._views``).

COLMAP stores world-to-camera poses (``Image.cam_from_world``); here every pose is camera-to-world
[R^T | -R^T t], x right, y down, z forward. COLMAP puts the centre of the top-left pixel at (0.5, 0.5),
this library at (0, 0): cx = cx_colmap - 0.5 and cy = cy_colmap - 0.5.

Undistortion to a pinhole camera with the model's focal lengths and principal point: the OpenCV-family
models (``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV``) with ``cv2.initUndistortRectifyMap``
(as ``load_tum``); every other model COLMAP has (fisheye, FOV, thin-prism, division, ...) by mapping
each pinhole pixel's ray through the camera's own projection, ``pycolmap.Camera.img_from_cam``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float, Int

from .._camera import Intrinsics
from ._dvmvs import rigid_pose
from ._frame import DataError
from ._io import require_dir

# COLMAP parameter names of the models that OpenCV's undistortion covers -> OpenCV's k1 k2 p1 p2 k3-k6.
OPENCV_MODELS = {
    "SIMPLE_PINHOLE": (),
    "PINHOLE": (),
    "SIMPLE_RADIAL": ("k1",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
DISTORTION = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")  # OpenCV's order
MODEL_FILES = ("cameras", "images", "points3D")


@dataclasses.dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: its model name, image size and parameters (COLMAP's order and pixel convention)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @classmethod
    def from_pycolmap(cls, camera) -> ColmapCamera:
        return cls(camera.model.name, int(camera.width), int(camera.height), tuple(map(float, camera.params)))

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height, params=self.params)

    def intrinsics(self) -> Intrinsics:
        """The pinhole intrinsics the images are undistorted to, in this library's pixel convention."""
        cam = self.to_pycolmap()
        return Intrinsics(
            cam.focal_length_x, cam.focal_length_y, cam.principal_point_x - 0.5, cam.principal_point_y - 0.5
        )

    def distortion(self) -> np.ndarray | None:
        """OpenCV k1 k2 p1 p2 k3-k6 of an OpenCV-family model; None for the others (``undistort_maps``)."""
        if self.model not in OPENCV_MODELS:
            return None
        values = dict(zip(self._param_names(), self.params, strict=True))
        return np.array([values.get(name, 0.0) for name in DISTORTION])

    def _param_names(self) -> list[str]:
        # params_info is COLMAP's "f, cx, cy, k" string for the model.
        return [n.strip() for n in self.to_pycolmap().params_info.split(",")]

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray] | None:
        """cv2.remap maps from the pinhole image (``intrinsics``) into this camera's; None: it is one."""
        k = self.intrinsics()
        fx, fy, cx, cy = (float(v) for v in (k.fx, k.fy, k.cx, k.cy))
        dist = self.distortion()
        if dist is not None:
            if not np.any(dist != 0):
                return None
            km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
            return cv2.initUndistortRectifyMap(km, dist, None, km, (self.width, self.height), cv2.CV_32FC1)
        cam = self.to_pycolmap()
        if not cam.is_perspective():
            raise DataError(
                f"COLMAP camera model {self.model} is not a perspective camera (no pinhole image to "
                f"undistort it to)"
            )
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=-1)
        pix = np.asarray(cam.img_from_cam(rays), dtype=np.float64) - 0.5  # COLMAP's pixel corners -> centres
        pix = np.where(np.isfinite(pix), pix, -1.0e6)  # rays the model cannot image: out of the frame
        maps = pix.reshape(self.height, self.width, 2).astype(np.float32)
        return maps[..., 0], maps[..., 1]


@dataclasses.dataclass(frozen=True)
class ColmapImage:
    """A registered image: camera-to-world pose, its camera and the ids of the 3D points it observes."""

    name: str
    world_from_camera: Float[np.ndarray, "4 4"]
    camera: ColmapCamera
    point_ids: Int[np.ndarray, " P"]


@dataclasses.dataclass(frozen=True)
class ColmapModel:
    """A COLMAP model: registered images by NAME, and the 3D points (ids and world positions)."""

    path: Path
    images: dict[str, ColmapImage]
    point_ids: Int[np.ndarray, " M"]
    point_xyz: Float[np.ndarray, "M 3"]
    unregistered: int  # images of the model without a pose


def quiet_colmap() -> None:
    """COLMAP's glog lines off stderr (fatal only: pycolmap raises its errors as exceptions, which
    become one DataError line), so a failed run leaves one line there."""
    import pycolmap

    pycolmap.logging.minloglevel = 3  # glog: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL
    pycolmap.logging.stderrthreshold = 3


def _has_model(root: Path) -> bool:
    return all((root / f"{n}.bin").is_file() or (root / f"{n}.txt").is_file() for n in ("cameras", "images"))


def find_model(folder: Path) -> Path:
    """``folder`` when it holds a model, else its only ``sparse/<n>`` or ``<n>`` sub-model (as COLMAP lays
    out its output); a DataError naming what is there otherwise."""
    root = require_dir(Path(folder), "COLMAP model")
    if _has_model(root):
        return root
    candidates = [p for base in (root, root / "sparse") if base.is_dir() for p in sorted(base.iterdir())]
    models = [p for p in candidates if p.is_dir() and _has_model(p)]
    if len(models) == 1:
        return models[0]
    if models:
        raise DataError(
            f"{root} holds {len(models)} COLMAP models ({', '.join(str(m) for m in models[:3])}); pass one"
        )
    raise DataError(f"{root} holds no COLMAP model (cameras.bin/.txt and images.bin/.txt)")


def world_from_camera(cam_from_world, where: str) -> Float[np.ndarray, "4 4"]:
    """Camera-to-world 4x4 of a pycolmap ``Rigid3d`` (world-to-camera), checked rigid."""
    m = np.eye(4)
    m[:3, :] = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise DataError(f"{where}: pose is not finite")
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return rigid_pose(out, where)


def read_colmap_model(folder: str | Path) -> ColmapModel:
    """A COLMAP model folder (text or binary; see ``find_model``) read with pycolmap."""
    import pycolmap

    root = find_model(Path(folder))
    quiet_colmap()
    try:
        rec = pycolmap.Reconstruction(str(root))
    except Exception as e:  # pycolmap raises RuntimeError / ValueError with COLMAP's own message
        first = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise DataError(f"{root}: not a readable COLMAP model ({first})") from None
    images, unregistered = {}, 0
    for image in rec.images.values():
        if not image.has_pose:
            unregistered += 1
            continue
        where = f"{root}: image {image.name}"
        ids = np.array([p.point3D_id for p in image.points2D if p.has_point3D()], dtype=np.int64)
        images[image.name] = ColmapImage(
            image.name,
            world_from_camera(image.cam_from_world(), where),
            ColmapCamera.from_pycolmap(rec.cameras[image.camera_id]),
            ids,
        )
    if not images:
        raise DataError(f"{root}: the COLMAP model has no registered images")
    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    xyz = np.array([rec.points3D[i].xyz for i in point_ids], dtype=np.float64).reshape(-1, 3)
    return ColmapModel(root, images, point_ids, xyz, unregistered)


def write_colmap_model(
    folder: str | Path,
    names: list[str],
    poses: Float[np.ndarray, "N 4 4"],
    cameras: list[ColmapCamera],
    *,
    text: bool = False,
) -> Path:
    """A COLMAP model of camera-to-world ``poses`` written by pycolmap's own writer (binary, or text),
    one camera per image and no points: what tests and conversions need, in COLMAP's own format."""
    import pycolmap

    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    for i, (name, pose, cam) in enumerate(zip(names, poses, cameras, strict=True), start=1):
        camera = cam.to_pycolmap()
        camera.camera_id = i
        rec.add_camera_with_trivial_rig(camera)
        c2w = np.asarray(pose, dtype=np.float64)
        r = c2w[:3, :3].T
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c2w[:3, 3])
        image = pycolmap.Image(name=name, camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    (rec.write_text if text else rec.write)(str(root))
    return root
