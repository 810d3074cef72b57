"""The value types every reader returns: a posed RGB-D frame at keyframe resolution, and a sequence."""

from __future__ import annotations

import dataclasses
import functools

import jaxlie
import numpy as np

from .._camera import Intrinsics, as_pose


class DataError(ValueError):
    """Bad or missing input data; the message is one line naming the file or value and what is wrong.

    CLIs print ``str(error)`` and exit with code 2.
    """


@dataclasses.dataclass(frozen=True)
class Frame:
    """One posed RGB-D frame, already undistorted and resized to the keyframe resolution (W x H).

    image: (H, W, 3) float32 RGB in [0, 1].
    depth: (H, W) float32 metres, 0 where missing.
    world_from_camera: (4, 4) float64 camera-to-world pose (x right, y down, z forward).
    intrinsics: pinhole intrinsics of the resized image.
    normals / boundaries: optional ground truth (camera-frame unit normals facing the camera, n.z < 0
    for a surface seen head-on; occlusion-boundary probability in [0, 1]), e.g. from the synthetic generator.
    """

    image: np.ndarray
    depth: np.ndarray
    world_from_camera: np.ndarray
    intrinsics: Intrinsics
    timestamp: float
    name: str
    normals: np.ndarray | None = None
    boundaries: np.ndarray | None = None

    @functools.cached_property
    def pose(self) -> jaxlie.SE3:
        """``world_from_camera`` as a ``jaxlie.SE3``, converted (and checked) once: the mapper's functions
        take either, and a matrix would be converted again by every call."""
        return as_pose(self.world_from_camera, f"{self.name}: world_from_camera")


@dataclasses.dataclass(frozen=True)
class Sequence:
    """An ordered list of frames with where they came from and what the reader dropped (and why)."""

    name: str
    frames: list[Frame]
    dropped: dict[str, int] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)
