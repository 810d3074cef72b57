"""Dataset readers and the synthetic sequence generator (I/O lives here, not in the core).

Every reader returns a ``Sequence`` of ``Frame`` at ``config.width x config.height`` (default 256x192):
colour resized with INTER_AREA, depth with the nearest *valid* source sample of each target pixel's
footprint (no averaging across edges; see ``_io.py``), intrinsics scaled with ``Intrinsics.scaled``.
Bad input raises ``DataError`` with a one-line message naming the file or value.
"""

from ._atomic import atomic_dir, atomic_file
from ._colmap import ColmapCamera, ColmapImage, ColmapModel, read_colmap_model, write_colmap_model
from ._download import TUM_SEQUENCES, TumSequence, resolve_tum_sequence
from ._dvmvs import Fit, load_dvmvs, read_pose_lines
from ._frame import DataError, Frame, Sequence
from ._posed import (
    POSE_FORMATS,
    PosedImages,
    list_images,
    load_posed_images,
    read_intrinsics,
    read_tum_trajectory,
)
from ._scannet import load_scannet
from ._sevenscenes import load_sevenscenes
from ._sfm import run_sfm
from ._synthetic import DEFAULT_EVAL_SEED, write_synthetic_sequence
from ._targets import boundaries_from_depth, normals_from_depth
from ._tum import (
    TUM_CALIBRATIONS,
    associate,
    calibration_at_size,
    calibration_for,
    interpolate_pose,
    load_tum,
    read_groundtruth,
    read_tum_list,
)
from ._video import is_video, video_frames

__all__ = [
    "POSE_FORMATS",
    "ColmapCamera",
    "Fit",
    "PosedImages",
    "list_images",
    "load_dvmvs",
    "load_posed_images",
    "ColmapImage",
    "ColmapModel",
    "is_video",
    "read_colmap_model",
    "run_sfm",
    "video_frames",
    "write_colmap_model",
    "read_intrinsics",
    "read_pose_lines",
    "read_tum_trajectory",
    "DEFAULT_EVAL_SEED",
    "TUM_CALIBRATIONS",
    "TUM_SEQUENCES",
    "DataError",
    "Frame",
    "Sequence",
    "TumSequence",
    "associate",
    "atomic_dir",
    "atomic_file",
    "boundaries_from_depth",
    "calibration_at_size",
    "calibration_for",
    "interpolate_pose",
    "load_scannet",
    "load_sevenscenes",
    "load_tum",
    "normals_from_depth",
    "read_groundtruth",
    "read_tum_list",
    "resolve_tum_sequence",
    "write_synthetic_sequence",
]
